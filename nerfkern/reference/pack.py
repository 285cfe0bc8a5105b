"""Reference twin of :func:`nerfkern.pack_info` (pure torch)."""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor


def pack_info(ray_indices: Tensor, n_rays: Optional[int] = None) -> Tensor:
    """Twin of :func:`nerfkern.pack_info` (sorted ``ray_indices``): ``(start, count)`` per ray."""
    if n_rays is None:
        n_rays = int(ray_indices.max()) + 1 if ray_indices.numel() > 0 else 0
    counts = torch.bincount(ray_indices, minlength=n_rays)[:n_rays]
    starts = torch.cumsum(counts, 0) - counts
    return torch.stack([starts, counts], dim=-1)
