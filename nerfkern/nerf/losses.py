"""The training loss, computed in one place from a model's typed outputs.

:class:`NeRFLoss` turns :class:`~nerfkern.nerf.model.ModelOutputs` and the target colours into
:class:`LossTerms`::

    mse        = MSE(final pass, target)                                  (what PSNR reports)
    total      = mse
               + coarse_weight     * MSE(coarse pass, target)             (hierarchical sampler with a fine pass)
               + distortion_weight * mean(distortion_loss(final pass))     (Mip-NeRF 360, in units of far - near)
               + opacity_weight    * mean(final opacity)                   (L1, against floaters)
               + interlevel_weight * interlevel(proposal levels, final weights)   (proposal sampler, its update steps)

Each term is computed only when its weight is > 0 (and, for the coarse and interlevel terms,
when the outputs have it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor, nn

from nerfkern.estimators.prop_net import levels_loss

from . import backend as B
from .config import LossConfig
from .renderer import PassResult
from .rays import Rays

__all__ = ["LossTerms", "NeRFLoss", "distortion"]


@dataclass(frozen=True)
class LossTerms:
    """The loss of one batch: ``total`` (what is back-propagated), ``mse`` (the final pass's)
    and each weighted term's unweighted value (None when it is off or absent)."""

    total: Tensor
    mse: Tensor
    coarse_mse: Optional[Tensor] = None
    distortion: Optional[Tensor] = None
    opacity: Optional[Tensor] = None
    interlevel: Optional[Tensor] = None


def distortion(final: PassResult, rays: Rays, distortion_loss) -> Tensor:
    """Per-ray distortion loss ``[R]`` of a pass, with the intervals measured in units of each
    ray's ``far - near`` (``distortion_loss``: the backend's op)."""
    s = final.samples
    span = (rays.far - rays.near).clamp_min(1e-12)
    if s.packed:
        ri = s.ray_indices
        lo, span = rays.near[ri], span[ri]
        return distortion_loss(final.weights, (s.t_starts - lo) / span, (s.t_ends - lo) / span, ray_indices=ri,
                               n_rays=s.n_rays)
    lo, span = rays.near[:, None], span[:, None]
    return distortion_loss(final.weights, ((s.t_starts - lo) / span).contiguous(),
                           ((s.t_ends - lo) / span).contiguous())


class NeRFLoss(B.UsesOps, nn.Module):
    """The weighted training loss (module docstring) of a :class:`~nerfkern.nerf.config.LossConfig`."""

    def __init__(self, cfg: Optional[LossConfig] = None, backend: str = "warp") -> None:
        super().__init__()
        cfg = LossConfig() if cfg is None else cfg
        if not isinstance(cfg, LossConfig):
            raise TypeError(f"cfg must be a LossConfig, got {type(cfg).__name__}")
        cfg.validate()
        self.cfg = cfg
        self.ops = B.ops(backend)

    def forward(self, out, target: Tensor) -> LossTerms:
        """:class:`LossTerms` of ``out`` (:class:`~nerfkern.nerf.model.ModelOutputs`) against
        ``target [R, 3]``."""
        cfg, final = self.cfg, out.final
        mse = torch.mean((final.rgb - target) ** 2)
        total, terms = mse, {}
        if out.coarse is not None and cfg.coarse_weight > 0:
            terms["coarse_mse"] = torch.mean((out.coarse.rgb - target) ** 2)
            total = total + cfg.coarse_weight * terms["coarse_mse"]
        if cfg.distortion_weight > 0:
            terms["distortion"] = distortion(final, out.rays, self.ops.distortion_loss).mean()
            total = total + cfg.distortion_weight * terms["distortion"]
        if cfg.opacity_weight > 0:
            terms["opacity"] = final.acc.mean()
            total = total + cfg.opacity_weight * terms["opacity"]
        if out.proposal_levels and cfg.interlevel_weight > 0:
            w = final.weights.detach()
            trans = 1.0 - (torch.cumsum(w, dim=-1) - w)
            with torch.enable_grad():
                terms["interlevel"] = levels_loss(list(out.proposal_levels), trans, self.ops.pdf_loss)
            total = total + cfg.interlevel_weight * terms["interlevel"]
        return LossTerms(total=total, mse=mse, **terms)
