"""Reference twin of the scene contraction (pure torch, no Warp, no validation)."""

from __future__ import annotations

import math

import torch
from torch import Tensor


def contract(x: Tensor, order=float("inf")) -> Tensor:
    """Twin: Mip-NeRF 360's contraction ``x`` if ``|x| < 1`` else ``(2 - 1/|x|) x / |x|``, with
    ``|x|`` the L-inf norm (``order=inf``) or the L2 norm (``2``, ``None``); see
    :func:`nerfkern.contract` (the same subgradient at L-inf ties: torch's ``amax``; the same
    limits for infinite coordinates).

    Written as ``(2 - 1/c) x / c`` with ``c = max(|x|, 1)``, which is ``x`` inside the unit ball.
    Points with ``max_k |x_k| >= 1`` are first divided by a power of two ``S <= max_k |x_k|``
    (exact), so that no square and no norm overflows: with ``w = x / S``,
    ``c / S = max(|w|, 1/S)`` and the result is ``(2 - 1/c) w / (c / S)``.

    Args:
        x: ``[..., 3]`` float tensor. Differentiable.
        order: ``float("inf")``, ``2`` or ``None``.

    Returns:
        ``[..., 3]``.
    """
    norm = (lambda v: v.abs().amax(-1, keepdim=True)) if order == math.inf else (
        lambda v: torch.linalg.vector_norm(v, dim=-1, keepdim=True))
    m = x.abs().amax(-1, keepdim=True)
    infinite = torch.isinf(m)
    big = (m >= 1) & ~infinite
    _, e = torch.frexp(torch.where(big, m, torch.ones_like(m)))
    scale = torch.ldexp(torch.ones_like(m), e - 1)  # 2^floor(log2 m) where m >= 1, else 1
    w = torch.where(infinite, torch.zeros_like(x), x) / scale  # the branch below sees finite points only
    cs = torch.maximum(norm(w), 1.0 / scale)  # max(|x|, 1) / scale
    y = (2.0 - 1.0 / cs / scale) * (w / cs)
    v = torch.where(torch.isinf(x), torch.sign(x), torch.zeros_like(x))  # the infinite coordinates' directions
    boundary = 2.0 * v / torch.where(infinite, norm(v), torch.ones_like(m))
    return torch.where(infinite, boundary, y)
