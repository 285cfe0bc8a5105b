"""Reference twins of the volume-rendering ops (pure torch, dtype-generic, no Warp).

Written for clarity: definitional formulas, per-ray scans over padded rows. Same names,
signatures and semantics as the ops in :mod:`nerfkern.rendering`; no input validation.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from nerfkern._outputs import RenderOutput
from nerfkern.reference._segments import Rows, packed_info_of
from nerfkern.reference.scan import exclusive_prod, exclusive_sum


def _tau(t_starts: Tensor, t_ends: Tensor, sigmas: Tensor) -> Tensor:
    delta = t_ends - t_starts
    return torch.where(delta > 0, sigmas, torch.zeros_like(sigmas)) * delta


def render_transmittance_from_density(
    t_starts: Tensor,
    t_ends: Tensor,
    sigmas: Tensor,
    packed_info: Optional[Tensor] = None,
    ray_indices: Optional[Tensor] = None,
    n_rays: Optional[int] = None,
    prefix_trans: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor]:
    """Twin: ``T_i = exp(-sum_{j<i} tau_j)``, ``alpha_i = -expm1(-tau_i)``."""
    info = packed_info_of(packed_info, ray_indices, n_rays)
    tau = _tau(t_starts, t_ends, sigmas)
    trans = torch.exp(-exclusive_sum(tau, info))
    if prefix_trans is not None:
        trans = trans * prefix_trans
    return trans, -torch.expm1(-tau)


def render_transmittance_from_alpha(
    alphas: Tensor,
    packed_info: Optional[Tensor] = None,
    ray_indices: Optional[Tensor] = None,
    n_rays: Optional[int] = None,
    prefix_trans: Optional[Tensor] = None,
) -> Tensor:
    """Twin: ``T_i = prod_{j<i} (1 - alpha_j)``."""
    trans = exclusive_prod(1.0 - alphas, packed_info_of(packed_info, ray_indices, n_rays))
    return trans * prefix_trans if prefix_trans is not None else trans


def render_weight_from_density(
    t_starts: Tensor,
    t_ends: Tensor,
    sigmas: Tensor,
    packed_info: Optional[Tensor] = None,
    ray_indices: Optional[Tensor] = None,
    n_rays: Optional[int] = None,
    prefix_trans: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor, Tensor]:
    """Twin: ``(T_i alpha_i, T_i, alpha_i)``."""
    trans, alphas = render_transmittance_from_density(t_starts, t_ends, sigmas, packed_info, ray_indices, n_rays,
                                                      prefix_trans)
    return trans * alphas, trans, alphas


def render_weight_from_alpha(
    alphas: Tensor,
    packed_info: Optional[Tensor] = None,
    ray_indices: Optional[Tensor] = None,
    n_rays: Optional[int] = None,
    prefix_trans: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor]:
    """Twin: ``(T_i alpha_i, T_i)``."""
    trans = render_transmittance_from_alpha(alphas, packed_info, ray_indices, n_rays, prefix_trans)
    return trans * alphas, trans


@torch.no_grad()
def render_visibility_from_alpha(
    alphas: Tensor,
    packed_info: Optional[Tensor] = None,
    ray_indices: Optional[Tensor] = None,
    n_rays: Optional[int] = None,
    early_stop_eps: float = 1e-4,
    alpha_thre: float = 0.0,
    prefix_trans: Optional[Tensor] = None,
) -> Tensor:
    """Twin: ``T_i >= early_stop_eps`` and (if ``alpha_thre > 0``) ``alpha_i >= alpha_thre``."""
    trans = render_transmittance_from_alpha(alphas, packed_info, ray_indices, n_rays, prefix_trans)
    vis = trans >= early_stop_eps
    return vis & (alphas >= alpha_thre) if alpha_thre > 0 else vis


@torch.no_grad()
def render_visibility_from_density(
    t_starts: Tensor,
    t_ends: Tensor,
    sigmas: Tensor,
    packed_info: Optional[Tensor] = None,
    ray_indices: Optional[Tensor] = None,
    n_rays: Optional[int] = None,
    early_stop_eps: float = 1e-4,
    alpha_thre: float = 0.0,
    prefix_trans: Optional[Tensor] = None,
) -> Tensor:
    """Twin of the density visibility mask."""
    trans, alphas = render_transmittance_from_density(t_starts, t_ends, sigmas, packed_info, ray_indices, n_rays,
                                                      prefix_trans)
    vis = trans >= early_stop_eps
    return vis & (alphas >= alpha_thre) if alpha_thre > 0 else vis


def accumulate_along_rays(
    weights: Tensor,
    values: Optional[Tensor] = None,
    ray_indices: Optional[Tensor] = None,
    n_rays: Optional[int] = None,
    packed_info: Optional[Tensor] = None,
) -> Tensor:
    """Twin: ``out_r = sum_{i in r} w_i v_i`` (per ray, over padded rows when packed)."""
    src = weights[..., None] if values is None else weights[..., None] * values
    info = packed_info_of(packed_info, ray_indices, n_rays)
    if info is None:
        return src.sum(dim=-2)
    return Rows(info, weights.shape[0]).to_rows(src).sum(dim=1)


def volume_render(
    t_starts: Tensor,
    t_ends: Tensor,
    sigmas: Tensor,
    rgbs: Tensor,
    packed_info: Optional[Tensor] = None,
    ray_indices: Optional[Tensor] = None,
    n_rays: Optional[int] = None,
    background: Optional[Tensor] = None,
    early_stop_eps: float = 0.0,
) -> RenderOutput:
    """Twin of :func:`nerfkern.volume_render`: the formulas on ``[n_rays, n_samples]`` rows
    (packed inputs are padded into rows; padding has zero length, so zero weight)."""
    info = packed_info_of(packed_info, ray_indices, n_rays)
    if info is None:
        colors, opacities, depths, weights = _render_rows(t_starts, t_ends, sigmas, rgbs, early_stop_eps)
    else:
        rows = Rows(info, sigmas.shape[0])
        colors, opacities, depths, w = _render_rows(rows.to_rows(t_starts), rows.to_rows(t_ends),
                                                    rows.to_rows(sigmas), rows.to_rows(rgbs), early_stop_eps)
        weights = rows.from_rows(w)
    if background is not None:
        colors = colors + background * (1.0 - opacities)
    return RenderOutput(colors, opacities, depths, weights)


def _render_rows(t_starts, t_ends, sigmas, rgbs, early_stop_eps):
    tau = _tau(t_starts, t_ends, sigmas)
    trans = torch.exp(-torch.cumsum(torch.cat([torch.zeros_like(tau[:, :1]), tau[:, :-1]], dim=-1), dim=-1))
    weights = trans * -torch.expm1(-tau)
    if early_stop_eps > 0:
        weights = torch.where(trans >= early_stop_eps, weights, torch.zeros_like(weights))
    colors = (weights[..., None] * rgbs).sum(dim=-2)
    opacities = weights.sum(dim=-1, keepdim=True)
    depths = (weights * (t_starts + t_ends) * 0.5).sum(dim=-1, keepdim=True)
    return colors, opacities, depths, weights


def volume_render_quadrature(
    rgb: Tensor, sigma: Tensor, t_vals: Tensor, white_background: bool = False
) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """Twin of :func:`nerfkern.volume_render_quadrature` (exact transmittance, last interval 1e10)."""
    dists = torch.cat([t_vals[:, 1:] - t_vals[:, :-1], torch.full_like(t_vals[:, :1], 1e10)], dim=-1)
    tau = sigma[..., 0] * dists
    alpha = -torch.expm1(-tau)
    trans = torch.exp(-torch.cumsum(torch.cat([torch.zeros_like(tau[:, :1]), tau[:, :-1]], dim=-1), dim=-1))
    weights = trans * alpha
    rgb_map = (weights[..., None] * rgb).sum(dim=-2)
    acc_map = weights.sum(dim=-1)
    if white_background:
        rgb_map = rgb_map + (1.0 - acc_map[..., None])
    return rgb_map, (weights * t_vals).sum(dim=-1), acc_map, weights
