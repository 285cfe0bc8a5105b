"""nerfacc's ``grid``: ``ray_aabb_intersect`` and ``traverse_grids`` (nerfkern's ops, nerfacc's
signatures and results)."""

from nerfkern.grid import ray_aabb_intersect, traverse_grids

__all__ = ["ray_aabb_intersect", "traverse_grids"]
