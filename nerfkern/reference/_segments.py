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

from nerfkern.reference.pack import pack_info


def packed_info_of(packed_info: Optional[Tensor], ray_indices: Optional[Tensor], n_rays: Optional[int]):
    """The packed layout as ``packed_info`` (None when the input is batched)."""
    if packed_info is not None:
        return packed_info
    if ray_indices is not None:
        return pack_info(ray_indices, n_rays)
    return None


class Rows:
    """Gather/scatter between a packed ``[n_samples, ...]`` buffer and padded per-ray rows.

    Built once per call (one host sync for the widest ray); each direction is then a single
    gather, so the reference stays fast enough to be a fair benchmark baseline.
    """

    def __init__(self, packed_info: Tensor, n_samples: int):
        starts, counts = packed_info[:, 0], packed_info[:, 1]
        n_rays = packed_info.shape[0]
        width = int(counts.max()) if n_rays > 0 else 0
        pos = torch.arange(width, device=packed_info.device)
        mask = pos[None, :] < counts[:, None]
        # padding slots gather from an extra "fill" element appended at index n_samples
        self.gather_index = torch.where(mask, starts[:, None] + pos[None, :], torch.full_like(mask, n_samples, dtype=torch.int64))
        # each sample's slot in the flattened rows; samples outside every ray read an extra zero slot
        self.scatter_index = torch.full((n_samples,), n_rays * width, dtype=torch.int64, device=packed_info.device)
        flat_slot = torch.arange(n_rays * width, device=packed_info.device).reshape(n_rays, width)
        self.scatter_index[self.gather_index[mask]] = flat_slot[mask]
        self.shape = (n_rays, width)

    def to_rows(self, x: Tensor, fill: float = 0.0) -> Tensor:
        """``[n_samples, ...]`` -> ``[n_rays, width, ...]``, padded with ``fill``."""
        x_ext = torch.cat([x, x.new_full((1, *x.shape[1:]), fill)])
        return x_ext[self.gather_index]

    def from_rows(self, rows: Tensor) -> Tensor:
        """``[n_rays, width, ...]`` -> ``[n_samples, ...]`` (samples outside every ray get 0)."""
        flat = rows.reshape(self.shape[0] * self.shape[1], *rows.shape[2:])
        return torch.cat([flat, flat.new_zeros((1, *flat.shape[1:]))])[self.scatter_index]
