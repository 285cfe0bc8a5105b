"""Reference twins of the segmented scans (pure torch, dtype-generic)."""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from nerfkern.reference._segments import Rows, packed_info_of


def _rowwise(inputs: Tensor, packed_info: Optional[Tensor], indices: Optional[Tensor], fn) -> Tensor:
    info = packed_info_of(packed_info, indices, None)
    if info is None:
        return fn(inputs)
    rows = Rows(info, inputs.shape[0])
    return rows.from_rows(fn(rows.to_rows(inputs)))


def _exclusive(x: Tensor, identity: float, scan) -> Tensor:
    shifted = torch.cat([torch.full_like(x[..., :1], identity), x[..., :-1]], dim=-1)
    return scan(shifted, dim=-1)


def inclusive_sum(inputs: Tensor, packed_info: Optional[Tensor] = None, indices: Optional[Tensor] = None) -> Tensor:
    """Twin of :func:`nerfkern.inclusive_sum`: ``torch.cumsum`` along each ray."""
    return _rowwise(inputs, packed_info, indices, lambda x: torch.cumsum(x, dim=-1))


def exclusive_sum(inputs: Tensor, packed_info: Optional[Tensor] = None, indices: Optional[Tensor] = None) -> Tensor:
    """Twin of :func:`nerfkern.exclusive_sum`: cumsum of the inputs shifted right by one."""
    return _rowwise(inputs, packed_info, indices, lambda x: _exclusive(x, 0.0, torch.cumsum))


def inclusive_prod(inputs: Tensor, packed_info: Optional[Tensor] = None, indices: Optional[Tensor] = None) -> Tensor:
    """Twin of :func:`nerfkern.inclusive_prod`: ``torch.cumprod`` along each ray."""
    return _rowwise(inputs, packed_info, indices, lambda x: torch.cumprod(x, dim=-1))


def exclusive_prod(inputs: Tensor, packed_info: Optional[Tensor] = None, indices: Optional[Tensor] = None) -> Tensor:
    """Twin of :func:`nerfkern.exclusive_prod`: cumprod of the inputs shifted right by one."""
    return _rowwise(inputs, packed_info, indices, lambda x: _exclusive(x, 1.0, torch.cumprod))
