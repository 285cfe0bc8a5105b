"""Torch-only pieces of ``importance_sampling`` shared by the op and its reference twin (no
Warp here): the per-ray jitter draw and the layouts of the packed outputs.

Sharing the jitter draw lets the twin reproduce the op exactly from the same generator state.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor


def draw_jitter(n_rays: int, stratified: bool, generator: Optional[torch.Generator], dtype: torch.dtype,
                device: torch.device) -> Tensor:
    """One ``b ~ U[0, 1)`` per ray (``torch.rand(n_rays, generator=generator)``) when
    ``stratified``, else an empty tensor (the kernels then use ``b = 0.5``)."""
    if not stratified:
        return torch.empty((0,), dtype=dtype, device=device)
    return torch.rand((n_rays,), generator=generator, dtype=dtype, device=device)


def packed_outputs(counts: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """``(samples_info, edges_info, totals)`` for ``counts[r]`` samples per ray: ray ``r`` gets
    ``counts[r]`` samples and ``counts[r] + 1`` edges (none when the count is 0), packed in ray
    order; ``totals`` = int64 ``[n_samples, n_edges]`` (still on the device: read it once)."""
    counts = counts.to(torch.int64)
    edge_counts = torch.where(counts > 0, counts + 1, torch.zeros_like(counts))
    s_ends, e_ends = torch.cumsum(counts, 0), torch.cumsum(edge_counts, 0)
    totals = torch.stack([s_ends[-1], e_ends[-1]]) if counts.numel() else counts.new_zeros(2)
    return (torch.stack([s_ends - counts, counts], -1), torch.stack([e_ends - edge_counts, edge_counts], -1), totals)


def packed_fields(info: Tensor, total: int, edges: bool):
    """``ray_indices`` (and for edges ``is_left``, ``is_right``) of a packed output layout in
    ray order (a search of each position among the rays' ends: no host sync)."""
    ends = info[:, 0] + info[:, 1]
    pos = torch.arange(total, device=info.device)
    ray_indices = torch.searchsorted(ends, pos, right=True)
    if not edges:
        return ray_indices
    rel = pos - info[ray_indices, 0]
    counts = info[ray_indices, 1]
    return ray_indices, rel < counts - 1, rel > 0
