"""The 3DGS training loss: ``(1 - ssim_lambda) * L1 + ssim_lambda * (1 - SSIM)``.

The SSIM is :func:`nerfkern.nerf.metrics.ssim_tensor`'s (Gaussian window of 11 taps, sigma
1.5, valid region, the separable blur as two banded matrix products). Of its five blurred
maps (``mu_x, mu_y, E[x^2], E[y^2], E[xy]``) two depend on the ground truth alone: a
:class:`SSIMTarget` blurs them once per image, and the loss blurs only the three maps of the
prediction, so the blur's forward and backward products run over 3 of the 5 maps. The sums are
:func:`~nerfkern.nerf.metrics.ssim_tensor`'s: the loss and its gradient are bitwise its own on
100x100 RGB images (the built-in scene's) in float32 and float64; a matrix product over fewer
maps may take another kernel path in the BLAS and round differently elsewhere (one-channel
images in float64, by about 1e-18).
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from ..metrics import _band_matrix, _ssim_from_moments

__all__ = ["SSIMTarget", "splat_loss"]

_WIN, _SIGMA, _K1, _K2, _RANGE = 11, 1.5, 0.01, 0.03, 1.0


def _blur(stack: Tensor) -> Tensor:
    """``[k, H, W]`` maps -> their valid Gaussian blurs ``[k, H - 10, W - 10]``
    (``rows @ (x @ cols^T)``, as :func:`~nerfkern.nerf.metrics.ssim_tensor`)."""
    h, w = stack.shape[-2], stack.shape[-1]
    rows = _band_matrix(h, _WIN, _SIGMA, stack.dtype, stack.device)
    cols = rows if w == h else _band_matrix(w, _WIN, _SIGMA, stack.dtype, stack.device)
    return rows @ (stack @ cols.T)


class SSIMTarget:
    """A ground-truth image ``[H, W, C]`` and its blurred ``mu_y`` and ``E[y^2]`` (no
    gradient), for :func:`splat_loss`: made once per training image, reused every time that
    image is drawn."""

    def __init__(self, gt: Tensor) -> None:
        if gt.ndim != 3:
            raise ValueError(f"gt must have shape [H, W, C], got {list(gt.shape)}")
        if min(gt.shape[0], gt.shape[1]) < _WIN:
            raise ValueError(f"images of size {gt.shape[0]}x{gt.shape[1]} are smaller than win_size={_WIN}")
        self.gt = gt
        with torch.no_grad():
            y = gt.permute(2, 0, 1)
            c = gt.shape[-1]
            self.mu_y, self.e_yy = _blur(torch.cat([y, y * y], dim=0)).unsqueeze(1).split(c, dim=0)


def _ssim(pred: Tensor, target: SSIMTarget) -> Tensor:
    """Mean SSIM of ``pred`` against ``target`` (the formula and order of operations of
    :func:`nerfkern.nerf.metrics.ssim_tensor`)."""
    c = pred.shape[-1]
    x = pred.permute(2, 0, 1)
    y = target.gt.permute(2, 0, 1)
    mu_x, e_xx, e_xy = _blur(torch.cat([x, x * x, x * y], dim=0)).unsqueeze(1).split(c, dim=0)
    return _ssim_from_moments(mu_x, target.mu_y, e_xx, target.e_yy, e_xy, _RANGE, _K1, _K2)


def splat_loss(pred: Tensor, gt: Tensor, ssim_lambda: float = 0.2,
               target: Optional[SSIMTarget] = None) -> Tuple[Tensor, Tensor]:
    """``(loss, mse)`` of ``pred`` against ``gt`` (``[H, W, 3]``); SSIM as
    :func:`nerfkern.nerf.metrics.ssim` (Gaussian window, valid region), differentiable (the
    value and gradient of :func:`~nerfkern.nerf.metrics.ssim_tensor`); ``target`` an
    :class:`SSIMTarget` of ``gt`` to reuse (made here when None); ``mse`` without a
    gradient (for reporting)."""
    if pred.shape != gt.shape or pred.ndim != 3:
        raise ValueError(f"pred and gt must both have shape [H, W, C], got {list(pred.shape)} and {list(gt.shape)}")
    diff = pred - gt
    l1 = diff.abs().mean()
    with torch.no_grad():  # reported, not differentiated
        mse = (diff * diff).mean()
    if ssim_lambda == 0:
        return l1, mse
    if target is None:
        target = SSIMTarget(gt)
    elif target.gt.shape != gt.shape:
        raise ValueError(f"target is an SSIMTarget of a {list(target.gt.shape)} image, gt is {list(gt.shape)}")
    d_ssim = 1.0 - _ssim(pred, target)
    return (1.0 - ssim_lambda) * l1 + ssim_lambda * d_ssim, mse
