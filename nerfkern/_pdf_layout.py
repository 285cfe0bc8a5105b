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


def packed_outputs(counts: Tensor) -> Tuple[Tensor, Tensor, int, int]:
    """``(samples_info, edges_info, n_samples, n_edges)`` for ``counts[r]`` samples per ray:
    ray ``r`` gets ``counts[r]`` samples and ``counts[r] + 1`` edges (none when the count is
    0), packed in ray order. One host sync (the totals)."""
    counts = counts.to(torch.int64)
    edge_counts = torch.where(counts > 0, counts + 1, torch.zeros_like(counts))
    s_starts = torch.cumsum(counts, 0) - counts
    e_starts = torch.cumsum(edge_counts, 0) - edge_counts
    n_samples = int(counts.sum()) if counts.numel() else 0
    n_edges = int(edge_counts.sum()) if counts.numel() else 0
    return torch.stack([s_starts, counts], -1), torch.stack([e_starts, edge_counts], -1), n_samples, n_edges


def packed_fields(info: Tensor, total: int, edges: bool):
    """``ray_indices`` (and for edges ``is_left``, ``is_right``) of a packed output layout."""
    n_rays = info.shape[0]
    ray_indices = torch.repeat_interleave(torch.arange(n_rays, device=info.device), info[:, 1], output_size=total)
    if not edges:
        return ray_indices
    pos = torch.arange(total, device=info.device) - info[ray_indices, 0]
    counts = info[ray_indices, 1]
    return ray_indices, pos < counts - 1, pos > 0
