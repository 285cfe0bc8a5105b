"""Reference twin of :func:`nerfkern.volrend.rendering` (pure torch, no Warp): nerfacc's
formulas on the reference ops, every extra computed eagerly."""

from __future__ import annotations

from typing import Callable, Dict, Optional, Tuple

import torch
from torch import Tensor

from nerfkern.reference.rendering import accumulate_along_rays, render_weight_from_alpha, render_weight_from_density

__all__ = ["rendering"]


def rendering(
    t_starts: Tensor,
    t_ends: Tensor,
    ray_indices: Optional[Tensor] = None,
    n_rays: Optional[int] = None,
    rgb_sigma_fn: Optional[Callable] = None,
    rgb_alpha_fn: Optional[Callable] = None,
    render_bkgd: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor, Tensor, Dict]:
    """Twin of :func:`nerfkern.volrend.rendering`: weights from the reference ops, then
    ``accumulate_along_rays`` for colours, opacities and depths (as nerfacc writes it)."""
    if rgb_sigma_fn is None and rgb_alpha_fn is None:
        raise ValueError("At least one of `rgb_sigma_fn` and `rgb_alpha_fn` should be specified.")
    fn = rgb_sigma_fn if rgb_sigma_fn is not None else rgb_alpha_fn
    if t_starts.numel() != 0:
        rgbs, values = fn(t_starts, t_ends, ray_indices)
    else:
        rgbs, values = t_starts.new_empty((*t_starts.shape, 3)), t_starts.new_empty(t_starts.shape)
    if ray_indices is not None and n_rays is None:
        n_rays = int(ray_indices.max()) + 1 if ray_indices.numel() else 0
    if rgb_sigma_fn is not None:
        weights, trans, alphas = render_weight_from_density(t_starts, t_ends, values, ray_indices=ray_indices,
                                                            n_rays=n_rays)
        extras = {"weights": weights, "alphas": alphas, "trans": trans, "sigmas": values, "rgbs": rgbs}
    else:
        weights, trans = render_weight_from_alpha(values, ray_indices=ray_indices, n_rays=n_rays)
        extras = {"weights": weights, "trans": trans, "rgbs": rgbs, "alphas": values}
    colors = accumulate_along_rays(weights, rgbs, ray_indices=ray_indices, n_rays=n_rays)
    opacities = accumulate_along_rays(weights, None, ray_indices=ray_indices, n_rays=n_rays)
    depths = accumulate_along_rays(weights, ((t_starts + t_ends) * 0.5)[..., None], ray_indices=ray_indices,
                                   n_rays=n_rays)
    depths = depths / opacities.clamp_min(torch.finfo(t_starts.dtype).eps)
    if render_bkgd is not None:
        colors = colors + render_bkgd * (1.0 - opacities)
    return colors, opacities, depths, extras
