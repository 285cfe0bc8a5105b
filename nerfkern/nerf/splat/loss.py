"""The 3DGS training loss: ``(1 - ssim_lambda) * L1 + ssim_lambda * (1 - SSIM)``."""

from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor

from ..metrics import ssim_tensor

__all__ = ["splat_loss"]


def splat_loss(pred: Tensor, gt: Tensor, ssim_lambda: float = 0.2) -> Tuple[Tensor, Tensor]:
    """``(loss, mse)`` of ``pred`` against ``gt`` (``[H, W, 3]``); SSIM as
    :func:`nerfkern.nerf.metrics.ssim` (Gaussian window, valid region), differentiable
    (:func:`~nerfkern.nerf.metrics.ssim_tensor`); ``mse`` without a gradient (for reporting)."""
    diff = pred - gt
    l1 = diff.abs().mean()
    with torch.no_grad():  # reported, not differentiated
        mse = (diff * diff).mean()
    if ssim_lambda == 0:
        return l1, mse
    d_ssim = 1.0 - ssim_tensor(pred, gt)
    return (1.0 - ssim_lambda) * l1 + ssim_lambda * d_ssim, mse
