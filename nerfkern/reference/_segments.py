"""Per-ray views of packed buffers for the pure-torch reference (no Warp).

A packed scan must run ray by ray: subtracting a global cumsum loses precision with the
position in the buffer. ``to_rows`` gathers each ray's samples into a padded row of a
``[n_rays, max_count, ...]`` tensor (padding at the end of each row, so it never affects a
prefix scan), and ``from_rows`` scatters the rows back.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor


def pack_info(ray_indices: Tensor, n_rays: Optional[int] = None) -> Tensor:
    """Reference twin of :func:`nerfkern.pack_info` (sorted ``ray_indices``)."""
    if n_rays is None:
        n_rays = int(ray_indices.max()) + 1 if ray_indices.numel() > 0 else 0
    counts = torch.bincount(ray_indices, minlength=n_rays)[:n_rays]
    starts = torch.cumsum(counts, 0) - counts
    return torch.stack([starts, counts], dim=-1)


def packed_info_of(packed_info: Optional[Tensor], ray_indices: Optional[Tensor], n_rays: Optional[int]):
    """The packed layout as ``packed_info`` (None when the input is batched)."""
    if packed_info is not None:
        return packed_info
    if ray_indices is not None:
        return pack_info(ray_indices, n_rays)
    return None


class Rows:
    """Gather/scatter between a packed ``[n_samples, ...]`` buffer and padded per-ray rows."""

    def __init__(self, packed_info: Tensor, n_samples: int):
        starts, counts = packed_info[:, 0], packed_info[:, 1]
        width = int(counts.max()) if counts.numel() > 0 else 0
        pos = torch.arange(width, device=packed_info.device)
        self.mask = pos[None, :] < counts[:, None]
        self.index = torch.where(self.mask, starts[:, None] + pos[None, :], torch.zeros_like(starts)[:, None])
        self.n_samples = n_samples

    def to_rows(self, x: Tensor, fill: float = 0.0) -> Tensor:
        """``[n_samples, ...]`` -> ``[n_rays, width, ...]``, padded with ``fill``."""
        if x.shape[0] == 0:
            return x.new_full((*self.index.shape, *x.shape[1:]), fill)
        rows = x[self.index]
        mask = self.mask.reshape(*self.mask.shape, *([1] * (x.dim() - 1)))
        return torch.where(mask, rows, torch.full_like(rows, fill))

    def from_rows(self, rows: Tensor) -> Tensor:
        """``[n_rays, width, ...]`` -> ``[n_samples, ...]`` (samples outside every ray get 0)."""
        out = rows.new_zeros((self.n_samples, *rows.shape[2:]))
        return out.index_put((self.index[self.mask],), rows[self.mask])
