"""Result types of the grid marching (nerfacc 0.5.3's ``data_specs``), shared by the Warp ops
and their reference twins (torch only, no Warp import here).

Both describe a packed buffer of per-ray values with nerfacc's fields. As in nerfacc,
``traverse_grids`` fills every field it computes; the others stay ``None``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

__all__ = ["RayIntervals", "RaySamples"]


@dataclass
class RaySamples:
    """Samples along rays (nerfacc's ``RaySamples``).

    Attributes:
        vals: float ``[n_samples]`` (flattened) or ``[n_rays, n_samples]`` (batched): the
            sample positions along the rays (for ``traverse_grids``: interval midpoints).
        packed_info: int64 ``[n_rays, 2]`` rows of (start, count) of each ray's samples, for
            flattened ``vals``.
        ray_indices: int64 ``[n_samples]``, the ray of each sample, for flattened ``vals``.
        is_valid: bool ``[n_samples]``, which entries hold a sample (all True, except in the
            over-allocated buffers of ``traverse_grids(..., over_allocate=True)``).
    """

    vals: torch.Tensor
    packed_info: Optional[torch.Tensor] = None
    ray_indices: Optional[torch.Tensor] = None
    is_valid: Optional[torch.Tensor] = None

    @property
    def device(self) -> torch.device:
        return self.vals.device


@dataclass
class RayIntervals:
    """Intervals along rays, as their edges (nerfacc's ``RayIntervals``).

    Each interval has a left and a right edge; consecutive intervals that touch share one
    edge, which is then both a left and a right edge. So the intervals are
    ``(vals[is_left], vals[is_right])``, in order.

    Attributes:
        vals: float ``[n_edges]`` (flattened) or ``[n_rays, n_edges]`` (batched): the edges.
        packed_info: int64 ``[n_rays, 2]`` rows of (start, count) of each ray's edges.
        ray_indices: int64 ``[n_edges]``, the ray of each edge.
        is_left: bool ``[n_edges]``, whether each edge starts an interval.
        is_right: bool ``[n_edges]``, whether each edge ends an interval.
    """

    vals: torch.Tensor
    packed_info: Optional[torch.Tensor] = None
    ray_indices: Optional[torch.Tensor] = None
    is_left: Optional[torch.Tensor] = None
    is_right: Optional[torch.Tensor] = None

    @property
    def device(self) -> torch.device:
        return self.vals.device
