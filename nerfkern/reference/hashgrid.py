"""Reference twin of the hash-grid encoding (pure torch, vectorised, no Warp, no validation)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

_PRIMES = (1, 2654435761, 805459861)


def level_resolutions(n_levels: int, base_resolution: int, per_level_scale: float) -> list:
    """``floor(base_resolution * per_level_scale ** l)`` in float64 (the op's expression)."""
    return [math.floor(base_resolution * per_level_scale ** level) for level in range(n_levels)]


def hash_grid_encoding(x: Tensor, table: Tensor, base_resolution: int, per_level_scale: float, *,
                       deterministic: bool = True) -> Tensor:
    """Twin: the Instant-NGP encoding of :func:`nerfkern.hash_grid_encoding`, all levels at once.

    ``p = clamp(x, 0, 1) * N_l`` (``[N, L, 3]``), ``i0 = min(floor(p), N_l - 1)``,
    ``f = p - i0``; for each corner ``c = dx + 2 dy + 4 dz`` (in that order) the row is the
    dense index ``vx + vy (N_l+1) + vz (N_l+1)^2`` where ``(N_l+1)^3 <= T`` and otherwise
    ``(vx * 1 ^ vy * 2654435761 ^ vz * 805459861) & (T - 1)`` (int64 products: their low 32
    bits are the uint32 products), the weight ``wx * (wy * wz)``. One ``index_select`` gathers
    the ``8 N L`` rows (its backward is one ``index_add``); the output accumulates
    ``w_c * table[l, row_c]`` over ``c = 0 .. 7`` in that order. Autograd differentiates through ``f`` (and the
    clamp) and through the gathers. ``deterministic`` is accepted for the op's signature;
    the twin's table gradient is torch's indexing backward.

    Args:
        x: ``[N, 3]`` float tensor (finite). Differentiable.
        table: ``[L, T, F]``. Differentiable.
        base_resolution, per_level_scale: as the op.

    Returns:
        ``[N, L * F]``.
    """
    n_levels, table_size, n_features = table.shape
    device = x.device
    res_list = level_resolutions(n_levels, base_resolution, per_level_scale)
    res = torch.tensor(res_list, dtype=x.dtype, device=device)  # [L]
    res_i = torch.tensor(res_list, dtype=torch.int64, device=device)
    p = x.clamp(0.0, 1.0)[:, None, :] * res[None, :, None]  # [N, L, 3]
    i0 = torch.minimum(torch.floor(p.detach()), (res - 1)[None, :, None])
    f = p - i0
    g = 1.0 - f
    i0 = i0.to(torch.int64)
    side = res_i + 1
    dense = (side.clamp(max=4096) ** 3 <= table_size)[None, :]  # [1, L]
    strides = torch.stack([torch.ones_like(side), side, side * side], -1)  # [L, 3]
    primes = torch.tensor(_PRIMES, dtype=torch.int64, device=device)
    level_base = (torch.arange(n_levels, device=device) * table_size)[None, :]  # [1, L]
    corners = torch.tensor([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], device=device)  # [8, 3]
    v = i0[:, :, None, :] + corners  # [N, L, 8, 3]
    dense_row = (v * strides[None, :, None, :]).sum(-1)
    h = v * primes
    hash_row = (h[..., 0] ^ h[..., 1] ^ h[..., 2]) & (table_size - 1)
    rows = torch.where(dense[..., None], dense_row, hash_row) + level_base[..., None]  # [N, L, 8]
    flat = table.reshape(n_levels * table_size, n_features)
    vals = flat.index_select(0, rows.reshape(-1)).reshape(*rows.shape, n_features).unbind(2)  # 8 x [N, L, F]
    is_one = corners == 1
    out = None
    for c in range(8):
        w = torch.where(is_one[c], f, g)  # [N, L, 3]
        w = w[..., 0] * (w[..., 1] * w[..., 2])
        term = w[..., None] * vals[c]
        out = term if out is None else out + term
    return out.reshape(x.shape[0], n_levels * n_features)
