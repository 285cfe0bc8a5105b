"""Reference twins of the ``pdf`` ops (pure torch, dtype-generic, no Warp, no validation).

Written from the definitions with ``torch.searchsorted`` / ``gather`` on padded per-ray rows
(packed inputs are padded with ``+inf`` past the searched range, so a right-search counts
exactly the ray's own entries).
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple, Union

import torch
from torch import Tensor

from nerfkern._pdf_layout import draw_jitter, packed_fields, packed_outputs
from nerfkern.data_specs import RayIntervals, RaySamples
from nerfkern.reference._segments import Rows, packed_info_of

__all__ = ["importance_sampling", "searchsorted_segments", "pdf_loss", "interlevel_loss"]

_Spec = Union[RayIntervals, RaySamples]


def _spec_rows(spec, fill: float, n_rays: Optional[int] = None):
    """``(rows [n_rays, width], counts [n_rays], Rows or None, lead shape or None)``."""
    vals = spec.vals
    info = packed_info_of(spec.packed_info, spec.ray_indices if spec.packed_info is None else None,
                          n_rays if spec.packed_info is None else None)
    if info is None:
        rows = vals.reshape(-1, vals.shape[-1])
        counts = torch.full((rows.shape[0],), rows.shape[1], dtype=torch.int64, device=vals.device)
        return rows, counts, None, tuple(vals.shape[:-1]), None
    r = Rows(info, vals.shape[0])
    return r.to_rows(vals, fill), info[:, 1], r, None, info


def _search_rows(key_rows: Tensor, counts: Tensor, q_rows: Tensor) -> Tensor:
    """``p``: per row, the number of the first ``count - 1`` keys that are ``<= q`` (nerfacc's
    upper bound over ``[0, last)``), in ``[0, max(count - 1, 0)]``."""
    width = key_rows.shape[1]
    last = (counts - 1).clamp_min(0)
    pos = torch.arange(width, device=key_rows.device)
    search = torch.where(pos[None, :] < last[:, None], key_rows, torch.full_like(key_rows, float("inf")))
    p = torch.searchsorted(search.contiguous(), q_rows.contiguous(), right=True)
    return torch.minimum(p, last[:, None])


@torch.no_grad()
def importance_sampling(intervals: RayIntervals, cdfs: Tensor, n_intervals_per_ray: Union[Tensor, int],
                        stratified: bool = False, *, generator: Optional[torch.Generator] = None
                        ) -> Tuple[RayIntervals, RaySamples]:
    """Twin of :func:`nerfkern.importance_sampling`, on padded rows with ``torch.searchsorted``."""
    vals = intervals.vals
    v_rows, m, _, lead, _ = _spec_rows(intervals, 0.0)
    c_rows, _, _, _, _ = _spec_rows(RayIntervals(cdfs, intervals.packed_info, intervals.ray_indices), 0.0)
    n_rays = v_rows.shape[0]
    dtype, device = vals.dtype, vals.device
    bias = draw_jitter(n_rays, stratified, generator, dtype, device)
    b = bias[:, None] if stratified else torch.full((n_rays, 1), 0.5, dtype=dtype, device=device)
    packed = isinstance(n_intervals_per_ray, Tensor)
    n_per = (n_intervals_per_ray.to(torch.int64) if packed
             else torch.full((n_rays,), n_intervals_per_ray, dtype=torch.int64, device=device))
    width = int(n_per.max()) if packed and n_rays > 0 else (0 if packed else n_intervals_per_ray)
    has = m > 0
    last = (m - 1).clamp_min(0)
    if v_rows.shape[1] == 0:  # no edges at all
        v_rows = torch.zeros((n_rays, 1), dtype=dtype, device=device)
        c_rows = torch.zeros((n_rays, 1), dtype=dtype, device=device)
    t_min, t_max = v_rows[:, :1], v_rows.gather(1, last[:, None])
    c0, cl = c_rows[:, :1], c_rows.gather(1, last[:, None])
    step = (cl - c0) / n_per.clamp_min(1)[:, None].to(dtype)
    k = torch.arange(width, device=device, dtype=dtype)
    u = c0 + (k[None, :] + b) * step
    p = _search_rows(c_rows, m, u)
    p0, p1 = (p - 1).clamp_min(0), p
    c_lo, c_hi = c_rows.gather(1, p0), c_rows.gather(1, p1)
    t_lo, t_hi = v_rows.gather(1, p0), v_rows.gather(1, p1)
    flat = c_hi - c_lo < 1e-10
    scaling = (t_hi - t_lo) / torch.where(flat, torch.ones_like(c_hi), c_hi - c_lo)
    s = torch.where(flat, (t_lo + t_hi) * 0.5, torch.minimum(torch.maximum((u - c_lo) * scaling + t_lo, t_lo), t_hi))
    s = torch.where(has[:, None], s, torch.zeros_like(s))
    # edges [n_rays, width + 1]
    e = torch.zeros((n_rays, width + 1), dtype=dtype, device=device)
    if width >= 2:
        e[:, 0] = torch.maximum(s[:, 0] - (s[:, 1] - s[:, 0]) * 0.5, t_min[:, 0])
        e[:, 1:width] = (s[:, 1:] + s[:, :-1]) * 0.5
        i_last = (n_per - 1).clamp(1, width - 1)[:, None]
        s_l, s_l2 = s.gather(1, i_last), s.gather(1, i_last - 1)
        e_last = torch.minimum(s_l + (s_l - s_l2) * 0.5, t_max)
        e.scatter_(1, (i_last + 1), e_last)
    one = n_per == 1
    if width >= 1:
        e[:, 0] = torch.where(one, t_min[:, 0], e[:, 0])
        e[:, 1] = torch.where(one, t_max[:, 0], e[:, 1])
    e = torch.where(has[:, None], e, torch.zeros_like(e))
    if not packed:
        out_lead = lead if lead is not None else (n_rays,)
        return (RayIntervals(vals=e.reshape(*out_lead, width + 1)), RaySamples(vals=s.reshape(*out_lead, width)))
    s_info, e_info, totals = packed_outputs(n_per)
    n_s, n_e = totals.tolist()
    pos = torch.arange(width + 1, device=device)
    samples = s[pos[None, :width] < n_per[:, None]]
    edges = e[(pos[None, :] <= n_per[:, None]) & (n_per[:, None] > 0)]
    ray_e, is_left, is_right = packed_fields(e_info, n_e, edges=True)
    return (RayIntervals(vals=edges, packed_info=e_info, ray_indices=ray_e, is_left=is_left, is_right=is_right),
            RaySamples(vals=samples, packed_info=s_info, ray_indices=packed_fields(s_info, n_s, edges=False)))


@torch.no_grad()
def searchsorted_segments(sorted_sequence: _Spec, values: _Spec) -> Tuple[Tensor, Tensor]:
    """Twin of :func:`nerfkern.searchsorted_segments`: ``torch.searchsorted(right=True)`` over
    each ray's first ``count - 1`` keys, ``ids_left = max(p - 1, 0)``, ``ids_right = p``."""
    k_rows, counts, _, _, k_info = _spec_rows(sorted_sequence, float("inf"))
    n_rays = k_rows.shape[0]
    q_rows, _, q_r, _, _ = _spec_rows(values, 0.0, n_rays)
    if q_r is None:
        q_rows = q_rows.reshape(n_rays, -1)
    p = _search_rows(k_rows, counts, q_rows)
    left, right = (p - 1).clamp_min(0), p
    if q_r is None:
        return left.reshape(values.vals.shape), right.reshape(values.vals.shape)
    base = k_info[:, :1] if k_info is not None else (torch.arange(n_rays, device=p.device) * k_rows.shape[1])[:, None]
    return q_r.from_rows(left + base), q_r.from_rows(right + base)


def pdf_loss(t_starts: Tensor, t_ends: Tensor, weights: Tensor, key_vals: Tensor, key_cdfs: Tensor,
             packed_info: Optional[Tensor] = None, key_packed_info: Optional[Tensor] = None,
             eps: float = 1e-7) -> Tensor:
    """Twin of :func:`nerfkern.pdf_loss`: nerfacc's ``_pdf_loss`` (search, gather, clip) by autograd."""
    k_spec = RaySamples(key_vals.detach(), key_packed_info)
    if key_packed_info is None:
        k_spec = RaySamples(key_vals.detach().reshape(-1, key_vals.shape[-1]))
    k_rows, counts, _, _, _ = _spec_rows(k_spec, float("inf"))
    c_rows, _, _, _, _ = _spec_rows(RaySamples(key_cdfs, key_packed_info) if key_packed_info is not None
                                    else RaySamples(key_cdfs.reshape(-1, key_cdfs.shape[-1])), 0.0)
    n_rays = k_rows.shape[0]
    if packed_info is None:
        rows = [x.reshape(n_rays, -1) for x in (t_starts.detach(), t_ends.detach(), weights)]
        q_r = None
    else:
        q_r = Rows(packed_info, weights.shape[0])
        rows = [q_r.to_rows(x, 0.0) for x in (t_starts.detach(), t_ends.detach(), weights)]
    qs, qe, w = rows
    lo = (_search_rows(k_rows, counts, qs) - 1).clamp_min(0)
    hi = _search_rows(k_rows, counts, qe)
    if c_rows.shape[1] == 0:
        w_outer = torch.zeros_like(w)
    else:
        w_outer = c_rows.gather(1, hi) - c_rows.gather(1, lo)
        w_outer = torch.where((counts > 0)[:, None], w_outer, torch.zeros_like(w_outer))
    loss = torch.clip(w - w_outer, min=0) ** 2 / (w + eps)
    return loss.reshape(weights.shape) if q_r is None else q_r.from_rows(loss)


def _lossfun_outer(t, w, t_env, w_env, eps):
    """nerfstudio's ``lossfun_outer`` (its ``outer`` written out)."""
    cy1 = torch.cat([torch.zeros_like(w_env[..., :1]), torch.cumsum(w_env, dim=-1)], dim=-1)
    t1_starts, t1_ends = t_env[..., :-1].contiguous(), t_env[..., 1:].contiguous()
    idx_lo = torch.searchsorted(t1_starts, t[..., :-1].contiguous(), side="right") - 1
    idx_lo = torch.clamp(idx_lo, min=0, max=w_env.shape[-1] - 1)
    idx_hi = torch.searchsorted(t1_ends, t[..., 1:].contiguous(), side="right")
    idx_hi = torch.clamp(idx_hi, min=0, max=w_env.shape[-1] - 1)
    w_outer = torch.take_along_dim(cy1[..., 1:], idx_hi, dim=-1) - torch.take_along_dim(cy1[..., :-1], idx_lo, dim=-1)
    return torch.clip(w - w_outer, min=0) ** 2 / (w + eps)


def interlevel_loss(weights_list: Sequence[Tensor], sdist_list: Sequence[Tensor]) -> Tensor:
    """Twin of :func:`nerfkern.interlevel_loss`: nerfstudio's code, on tensors."""
    def squeeze(w, s):
        return w[..., 0] if w.dim() == s.dim() + 1 and w.shape[-1] == 1 else w

    c = sdist_list[-1].detach()
    w = squeeze(weights_list[-1], c).detach()
    loss = torch.zeros((), dtype=c.dtype, device=c.device)
    for sdist, weights in zip(sdist_list[:-1], weights_list[:-1]):
        loss = loss + torch.mean(_lossfun_outer(c, w, sdist, squeeze(weights, sdist), 1e-7))
    return loss
