"""nerfacc's ``volrend``: transmittance, weights, visibility, accumulation and the callback
``rendering``, with nerfacc's signatures, on nerfkern's fused kernels.

``accumulate_along_rays`` takes ``ray_indices`` in any order, as nerfacc's ``index_add``
does (sorted ones run on nerfkern's kernel; others on ``index_add``).
"""

from typing import Optional

import torch
from torch import Tensor

from nerfkern import rendering as _r
from nerfkern.volrend import rendering

__all__ = ["rendering", "render_transmittance_from_alpha", "render_transmittance_from_density",
           "render_weight_from_alpha", "render_weight_from_density", "render_visibility_from_alpha",
           "render_visibility_from_density", "accumulate_along_rays", "accumulate_along_rays_"]


def render_transmittance_from_alpha(alphas: Tensor, packed_info: Optional[Tensor] = None,
                                    ray_indices: Optional[Tensor] = None, n_rays: Optional[int] = None,
                                    prefix_trans: Optional[Tensor] = None) -> Tensor:
    return _r.render_transmittance_from_alpha(alphas, packed_info, ray_indices, n_rays, prefix_trans)


def render_transmittance_from_density(t_starts: Tensor, t_ends: Tensor, sigmas: Tensor,
                                      packed_info: Optional[Tensor] = None, ray_indices: Optional[Tensor] = None,
                                      n_rays: Optional[int] = None, prefix_trans: Optional[Tensor] = None):
    return _r.render_transmittance_from_density(t_starts, t_ends, sigmas, packed_info, ray_indices, n_rays,
                                                prefix_trans)


def render_weight_from_alpha(alphas: Tensor, packed_info: Optional[Tensor] = None,
                             ray_indices: Optional[Tensor] = None, n_rays: Optional[int] = None,
                             prefix_trans: Optional[Tensor] = None):
    return _r.render_weight_from_alpha(alphas, packed_info, ray_indices, n_rays, prefix_trans)


def render_weight_from_density(t_starts: Tensor, t_ends: Tensor, sigmas: Tensor, packed_info: Optional[Tensor] = None,
                               ray_indices: Optional[Tensor] = None, n_rays: Optional[int] = None,
                               prefix_trans: Optional[Tensor] = None):
    return _r.render_weight_from_density(t_starts, t_ends, sigmas, packed_info, ray_indices, n_rays, prefix_trans)


def render_visibility_from_alpha(alphas: Tensor, packed_info: Optional[Tensor] = None,
                                 ray_indices: Optional[Tensor] = None, n_rays: Optional[int] = None,
                                 early_stop_eps: float = 1e-4, alpha_thre: float = 0.0,
                                 prefix_trans: Optional[Tensor] = None) -> Tensor:
    return _r.render_visibility_from_alpha(alphas, packed_info, ray_indices, n_rays, early_stop_eps, alpha_thre,
                                           prefix_trans)


def render_visibility_from_density(t_starts: Tensor, t_ends: Tensor, sigmas: Tensor,
                                   packed_info: Optional[Tensor] = None, ray_indices: Optional[Tensor] = None,
                                   n_rays: Optional[int] = None, early_stop_eps: float = 1e-4,
                                   alpha_thre: float = 0.0, prefix_trans: Optional[Tensor] = None) -> Tensor:
    return _r.render_visibility_from_density(t_starts, t_ends, sigmas, packed_info, ray_indices, n_rays,
                                             early_stop_eps, alpha_thre, prefix_trans)


def _sorted(ray_indices: Tensor) -> bool:
    return ray_indices.numel() < 2 or bool((ray_indices[1:] >= ray_indices[:-1]).all())


def accumulate_along_rays(weights: Tensor, values: Optional[Tensor] = None, ray_indices: Optional[Tensor] = None,
                          n_rays: Optional[int] = None) -> Tensor:
    """nerfacc's ``accumulate_along_rays``: ``sum_i w_i v_i`` per ray (``sum_i w_i`` without
    values); batched ``[..., n]`` weights, or packed with ``ray_indices`` (any order) and ``n_rays``."""
    if ray_indices is not None and isinstance(ray_indices, Tensor) and not _sorted(ray_indices):
        if n_rays is None:
            n_rays = int(ray_indices.max()) + 1 if ray_indices.numel() else 0
        src = weights[..., None] if values is None else weights[..., None] * values
        out = torch.zeros((n_rays, src.shape[-1]), dtype=src.dtype, device=src.device)
        return out.index_add(0, ray_indices, src)
    return _r.accumulate_along_rays(weights, values, ray_indices, n_rays)


def accumulate_along_rays_(weights: Tensor, values: Optional[Tensor] = None, ray_indices: Optional[Tensor] = None,
                           outputs: Optional[Tensor] = None) -> None:
    """nerfacc's in-place ``accumulate_along_rays_``: adds ``w v`` (or ``w``) into ``outputs``."""
    if values is None:
        values = weights[..., None]
    else:
        values = values * weights[..., None]
    if ray_indices is None:
        outputs.add_(values.sum(dim=-2))
    else:
        outputs.index_add_(0, ray_indices, values)
