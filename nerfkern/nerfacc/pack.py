"""nerfacc's ``pack``: ``pack_info(ray_indices, n_rays=None)`` (sorted ``ray_indices``, as in nerfacc)."""

from nerfkern.pack import pack_info

__all__ = ["pack_info"]
