"""What flows from the rays to the renderer: :class:`Rays` (a batch of rays with their sampling
bounds) and :class:`Samples` (where along them a field is evaluated).

Conventions (all samplers): ``t`` is a z-depth along the un-normalised directions of
:func:`nerfkern.nerf.cameras.get_rays` (camera-space z = -1), ``[t_start, t_end]`` is a
sample's interval and its optical depth is ``sigma * sigma_scale * (t_end - t_start)``, where
``sigma_scale = |d|`` turns z-depth lengths into Euclidean ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple, Union

from torch import Tensor

__all__ = ["Rays", "Samples"]


@dataclass(frozen=True)
class Rays:
    """``R`` rays: ``origins [R, 3]``, ``directions [R, 3]`` (un-normalised), their sampling
    bounds ``near [R] <= far [R]`` (z-depths) and ``hit [R]`` (False: the ray misses the scene
    box and ``near == far``)."""

    origins: Tensor
    directions: Tensor
    near: Tensor
    far: Tensor
    hit: Tensor

    @property
    def n_rays(self) -> int:
        return self.origins.shape[0]


@dataclass(frozen=True)
class Samples:
    """Sample intervals of ``R`` rays, batched (``[R, n]``) or packed (``[N]`` with
    ``ray_indices``), and where a field is evaluated for them.

    Attributes:
        t_starts, t_ends: the intervals (z-depths), ``[R, n]`` or ``[N]``.
        positions: the points a field is evaluated at, ``[R, n, 3]`` or ``[N, 3]`` (None when
            the sampler returns the field's outputs itself).
        directions: the viewing directions there, ``[R, 1, 3]`` (broadcast over a ray's
            samples) or ``[N, 3]``.
        sigma_scale: ``|d|`` per ray (``[R, 1]``) or per sample (``[N]``).
        n_rays: ``R``.
        ray_indices: packed layouts: int64 ``[N]``, sorted; None when batched.
        t: batched layouts: the sample points ``[R, n]`` the intervals belong to (None when
            the sampler placed intervals, not points).
        edges: batched layouts with contiguous intervals: ``[R, n + 1]``
            (``t_starts = edges[:, :-1]``, ``t_ends = edges[:, 1:]``).
        encoding: the sampler's field's position encoding at ``positions``, ``[N, E]`` (or a
            tuple of such tensors, rows per position), computed while sampling (without
            gradients) and handed on, so that the final pass need not compute it again
            (:meth:`~nerfkern.nerf.fields.NGPField.density_and_encoding`); None: the field
            encodes the positions itself.
        ray_directions: packed layouts: the rays' directions ``[R, 3]`` when ``directions``
            are their rows (``directions == ray_directions[ray_indices]``), so that a field
            can work once per ray (:meth:`~nerfkern.nerf.fields.NGPField.forward`'s
            ``ray_indices``); None otherwise.
    """

    t_starts: Tensor
    t_ends: Tensor
    positions: Optional[Tensor]
    directions: Tensor
    sigma_scale: Tensor
    n_rays: int
    ray_indices: Optional[Tensor] = None
    t: Optional[Tensor] = None
    edges: Optional[Tensor] = None
    encoding: Optional[Union[Tensor, Tuple[Tensor, ...]]] = None
    ray_directions: Optional[Tensor] = None

    @property
    def packed(self) -> bool:
        return self.ray_indices is not None

    @property
    def count(self) -> int:
        """How many samples (a shape: no host synchronisation)."""
        return self.t_starts.numel()
