"""Per-ray sampling bounds: the dataset's ``[near, far]``, clipped to an axis-aligned scene box.

A box is ``(xmin, ymin, zmin, xmax, ymax, zmax)`` (:func:`check_aabb` validates one, on
the host, once). :func:`clip_to_box` clips with the slab test of the op
:func:`nerfkern.ray_aabb_intersect` (or its twin), in ``t`` along the given (un-normalised)
directions. A ray that misses the box gets the empty interval ``t_near == t_far``, so it
can be rendered with every other ray: its sample intervals all have zero length, its
weights are exactly 0 and its colour is the background. No step of it depends on the data
(no host synchronisation).
"""

from __future__ import annotations

from typing import NamedTuple, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

from nerfkern._checks import check_real

__all__ = ["RayBounds", "check_aabb", "clip_to_box", "full_bounds"]


class RayBounds(NamedTuple):
    """Sampling interval of each ray: ``near [R] <= far [R]``; ``hit [R]`` (bool) is False
    where the interval is empty (``near == far``: the ray misses the box)."""

    near: Tensor
    far: Tensor
    hit: Tensor


def check_aabb(name: str, aabb) -> Tuple[float, ...]:
    """``aabb`` as 6 finite floats ``(xmin, ymin, zmin, xmax, ymax, zmax)`` with min < max on
    every axis; ``TypeError``/``ValueError`` naming ``name`` otherwise."""
    if isinstance(aabb, (Tensor, np.ndarray)) and aabb.ndim == 1:
        values = aabb.tolist()
    elif isinstance(aabb, Sequence) and not isinstance(aabb, (str, bytes)):
        values = list(aabb)
    else:
        raise TypeError(f"{name} must be 6 numbers (xmin, ymin, zmin, xmax, ymax, zmax), got {type(aabb).__name__}")
    if len(values) != 6:
        raise ValueError(f"{name} must be 6 numbers (xmin, ymin, zmin, xmax, ymax, zmax), got {len(values)} values")
    box = tuple(check_real(f"{name}[{k}]", v, finite=True) for k, v in enumerate(values))
    if not all(lo < hi for lo, hi in zip(box[:3], box[3:])):
        raise ValueError(f"{name} must have min < max on every axis (xmin, ymin, zmin, xmax, ymax, zmax), "
                         f"got {list(box)}")
    return box


def full_bounds(rays_o: Tensor, near: float, far: float) -> RayBounds:
    """``[near, far]`` for every ray of ``rays_o [R, 3]`` (no box)."""
    r = rays_o.shape[0]
    return RayBounds(rays_o.new_full((r,), near), rays_o.new_full((r,), far),
                     torch.ones(r, dtype=torch.bool, device=rays_o.device))


def clip_to_box(rays_o: Tensor, rays_d: Tensor, aabbs: Tensor, near: float, far: float, intersect) -> RayBounds:
    """Clip ``[near, far]`` to the segment of each ray inside one axis-aligned box.

    Args:
        rays_o, rays_d: ``[R, 3]`` (``t`` is measured along ``rays_d`` as given, e.g. z-depth).
        aabbs: ``[1, 6]`` box ``(xmin, ymin, zmin, xmax, ymax, zmax)`` in ``rays_o``'s dtype
            and device, checked by the caller (:func:`check_aabb`).
        near, far: global bounds (``0 <= near < far``).
        intersect: the slab test, :func:`nerfkern.ray_aabb_intersect` or its twin (the
            backend's ``ops.ray_aabb_intersect``).

    Returns:
        :class:`RayBounds` ``(t_near [R], t_far [R], hit [R])`` with
        ``near <= t_near < t_far <= far`` where ``hit``; where the ray misses the box (or the
        box lies outside ``[near, far]``), ``hit`` is False and ``t_near == t_far``.
    """
    t_min, t_max, _ = intersect(rays_o, rays_d, aabbs, near_plane=near, far_plane=far, miss_value=near)
    t_near, t_far = t_min[:, 0], t_max[:, 0]
    hit = t_far > t_near
    t_near = torch.where(hit, t_near, t_far.clamp(min=near, max=far))
    t_far = torch.where(hit, t_far, t_near)
    return RayBounds(t_near, t_far, hit)
