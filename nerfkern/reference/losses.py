"""Reference twin of the distortion loss (pure torch, dtype-generic, no Warp, no validation)."""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from nerfkern.reference._segments import Rows, packed_info_of


def _exclusive_cumsum(x: Tensor) -> Tensor:
    return torch.cat([torch.zeros_like(x[..., :1]), torch.cumsum(x, -1)[..., :-1]], -1)


def distortion_loss(weights: Tensor, t_starts: Tensor, t_ends: Tensor, packed_info: Optional[Tensor] = None,
                    ray_indices: Optional[Tensor] = None, n_rays: Optional[int] = None) -> Tensor:
    """Twin of :func:`nerfkern.distortion_loss`, the O(N) prefix-sum form per ray (padded rows):
    ``L = 2 sum_i w_i (m_i W_<i - M_<i) + 1/3 sum_i w_i^2 delta_i``; torch autograd gives the
    gradients."""
    info = packed_info_of(packed_info, ray_indices, n_rays)
    if info is not None:
        rows = Rows(info, weights.shape[0])
        weights, t_starts, t_ends = rows.to_rows(weights), rows.to_rows(t_starts), rows.to_rows(t_ends)
    m = (t_starts + t_ends) * 0.5
    cross = weights * (m * _exclusive_cumsum(weights) - _exclusive_cumsum(weights * m))
    return 2.0 * cross.sum(-1) + (weights * weights * (t_ends - t_starts)).sum(-1) * (1.0 / 3.0)
