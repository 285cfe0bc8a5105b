"""Reference twin of the positional encoding (pure torch, dtype-generic, no Warp, no validation)."""

from __future__ import annotations

import torch
from torch import Tensor


def positional_encoding(x: Tensor, num_freqs: int, include_input: bool = True) -> Tensor:
    """Twin: ``[x, sin(2^0 pi x), cos(2^0 pi x), ..., sin(2^{L-1} pi x), cos(2^{L-1} pi x)]``.

    The article's concatenation of ``2L + 1`` tensors of shape ``[..., D]``, with one
    difference that makes it accurate at high frequencies: the argument ``2^k x`` (exact)
    is reduced exactly to ``r = 2^k x - 2 round(2^k x / 2)`` in ``[-1, 1]`` before
    ``sin(pi r)`` (``round`` has zero gradient, so autograd still differentiates
    ``sin(2^k pi x)``).

    Args:
        x: ``[..., D]`` float tensor. Differentiable.
        num_freqs: ``L``.
        include_input: prepend ``x``.

    Returns:
        ``[..., D * (2L + include_input)]``.
    """
    out = [x] if include_input else []
    for k in range(num_freqs):
        y = x * float(2.0**k)
        r = y - 2.0 * torch.round(y * 0.5)
        a = torch.pi * r
        out.append(torch.sin(a))
        out.append(torch.cos(a))
    return torch.cat(out, dim=-1)
