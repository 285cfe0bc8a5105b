"""Reference twins of the sampling ops (pure torch, dtype-generic, no Warp, no validation).

Written from the definitions with torch's own primitives (``torch.searchsorted``,
``torch.cumsum``, ``torch.sort``), so they double as a readable specification.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from nerfkern._strata import draw_u
from nerfkern.reference._segments import Rows


def _rows(x: Tensor, info: Optional[Tensor], fill: float):
    """``x`` as per-ray rows ``[n_rays, width]`` plus per-ray counts (batched: ``x.reshape(-1, n)``)."""
    if info is None:
        rows = x.reshape(-1, x.shape[-1])
        return rows, torch.full((rows.shape[0],), rows.shape[1], dtype=torch.int64, device=x.device), None
    r = Rows(info, x.shape[0])
    return r.to_rows(x, fill), info[:, 1], r


def searchsorted(sorted_sequence: Tensor, values: Tensor, side: str = "left", packed_info: Optional[Tensor] = None,
                 values_packed_info: Optional[Tensor] = None) -> Tensor:
    """Twin of :func:`nerfkern.searchsorted`: ``torch.searchsorted`` row by row.

    Packed rows are padded with ``+inf`` and the result clamped to the ray's count, which
    gives the ray-relative index of the unpadded row for every value (``inf`` and NaN included).
    """
    from nerfkern.data_specs import RayIntervals, RaySamples

    if isinstance(sorted_sequence, (RayIntervals, RaySamples)):
        from nerfkern.reference.pdf import searchsorted_segments

        return searchsorted_segments(sorted_sequence, values)
    if packed_info is None and values_packed_info is None:
        return torch.searchsorted(sorted_sequence, values, side=side)
    seq_rows, counts, _ = _rows(sorted_sequence, packed_info, float("inf"))
    val_rows, _, vrows = _rows(values, values_packed_info, 0.0)
    idx = torch.searchsorted(seq_rows.contiguous(), val_rows.contiguous(), side=side)
    idx = torch.minimum(idx, counts[:, None])
    if vrows is None:
        return idx.reshape(values.shape)
    return vrows.from_rows(idx)


@torch.no_grad()
def sample_pdf(bins: Tensor, weights: Tensor, n_samples: int, *, stratified: bool = False, u: Optional[Tensor] = None,
               generator: Optional[torch.Generator] = None, padding: float = 0.0) -> Tensor:
    """Twin of :func:`nerfkern.sample_pdf`: the same inverse CDF with ``torch.searchsorted``.

    ``w = max(weights + padding, 0)`` (bin widths if these sum to 0), ``P`` its cumsum,
    ``x = u * P_S``, bin ``i = min(searchsorted(P_<S, x, right) - 1, last positive bin)``,
    ``t = clamp(bins_i + clamp((x - P_i) / w_i, 0, 1) (bins_{i+1} - bins_i), bins_i, bins_{i+1})``.
    """
    batch = tuple(weights.shape[:-1])
    n_bins = weights.shape[-1]
    if u is None:
        u = draw_u(batch, n_samples, stratified, generator, bins.dtype, bins.device)
    u = u.expand(*batch, u.shape[-1])
    w = (weights + padding).clamp_min(0)
    widths = (bins[..., 1:] - bins[..., :-1]).clamp_min(0)
    total = torch.cumsum(w, -1)[..., -1:]
    w = torch.where(total > 0, w, widths)
    cum = torch.cumsum(w, -1)
    total = cum[..., -1:]
    lows = torch.cat([torch.zeros_like(cum[..., :1]), cum[..., :-1]], -1)  # P_i, i < S
    x = u * total
    i = (torch.searchsorted(lows.contiguous(), x.contiguous(), side="right") - 1).clamp_min(0)
    arange = torch.arange(n_bins, device=w.device)
    last = torch.where(w > 0, arange, torch.zeros_like(arange)).amax(-1, keepdim=True)
    i = torch.minimum(i, last)
    lo, wi = torch.gather(lows, -1, i), torch.gather(w, -1, i)
    f = torch.where(wi > 0, ((x - lo) / torch.where(wi > 0, wi, torch.ones_like(wi))).clamp(0, 1), torch.zeros_like(x))
    b_lo, b_hi = torch.gather(bins, -1, i), torch.gather(bins, -1, i + 1)
    t = torch.minimum(torch.maximum(b_lo + f * (b_hi - b_lo), b_lo), b_hi)
    return torch.where(total > 0, t, bins[..., :1].expand_as(t))


def sample_pdf_inverse_cdf(t_coarse: Tensor, weights: Tensor, num_fine_samples: int, *, stratified: bool = True,
                           generator: Optional[torch.Generator] = None, padding: float = 1e-5) -> Tensor:
    """Twin of :func:`nerfkern.sample_pdf_inverse_cdf`: :func:`sample_pdf` on the midpoint bins
    ``(t_{i} + t_{i+1}) / 2`` with the interior weights ``weights[..., 1:-1]``."""
    mids = 0.5 * (t_coarse[..., 1:] + t_coarse[..., :-1])
    return sample_pdf(mids.detach(), weights[..., 1:-1].detach(), num_fine_samples, stratified=stratified,
                      generator=generator, padding=padding)


def merge_sorted(a: Tensor, b: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """Twin of :func:`nerfkern.merge_sorted`: a stable ``torch.sort`` of ``cat([a, b], -1)`` and
    the inverse permutation split into the positions of ``a``'s and ``b``'s elements."""
    merged, order = torch.sort(torch.cat([a, b], -1), dim=-1, stable=True)
    slots = torch.arange(order.shape[-1], device=order.device).expand_as(order)
    where = torch.empty_like(order).scatter_(-1, order, slots)
    return merged, where[..., : a.shape[-1]], where[..., a.shape[-1]:]
