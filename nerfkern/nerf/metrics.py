"""Image quality metrics: PSNR and SSIM (pure torch, numpy or torch inputs).

Both metrics compute in float64 whatever the input dtype and return Python floats;
they are evaluation metrics, not differentiable losses.
"""

from __future__ import annotations

import functools
import math
from typing import Callable, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F

from nerfkern._checks import check_int, check_real

__all__ = ["psnr", "mse_to_psnr", "ssim", "ssim_tensor", "gaussian_window"]


def _to_float64(x, name: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x.detach()
    elif isinstance(x, np.ndarray):
        if not (np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer)
                or x.dtype == np.bool_):
            raise TypeError(f"{name} must be a real numeric array, got dtype {x.dtype}")
        t = torch.from_numpy(np.ascontiguousarray(x))
    else:
        raise TypeError(f"{name} must be a torch.Tensor or numpy.ndarray, got {type(x).__name__}")
    if t.is_complex():
        raise TypeError(f"{name} must be real, got {t.dtype}")
    return t.to("cpu", torch.float64)


def _pair(pred, gt) -> Tuple[torch.Tensor, torch.Tensor]:
    p = _to_float64(pred, "pred")
    g = _to_float64(gt, "gt")
    if p.shape != g.shape:
        raise ValueError(f"pred and gt must have the same shape, got {list(p.shape)} and {list(g.shape)}")
    if p.numel() == 0:
        raise ValueError("pred and gt must not be empty")
    return p, g


def mse_to_psnr(mse, data_range: float = 1.0) -> float:
    """``10 * log10(data_range**2 / mse)``; ``inf`` for ``mse == 0``.

    Accepts a Python number or a one-element tensor/array (e.g. a training loss).

    Example:
        >>> mse_to_psnr(0.01)
        20.0
    """
    r = check_real("data_range", data_range, gt=0, finite=True)
    if isinstance(mse, (torch.Tensor, np.ndarray)):
        count = mse.size if isinstance(mse, np.ndarray) else mse.numel()
        if count != 1:
            raise ValueError(f"mse must hold exactly one value, got shape {list(mse.shape)}")
        mse = float(mse.reshape(-1)[0].item())
    mse = check_real("mse", mse, ge=0)
    if mse == 0.0:
        return math.inf
    return 10.0 * math.log10(r * r / mse)


def psnr(pred, gt, data_range: float = 1.0) -> float:
    """Peak signal-to-noise ratio in dB over all elements.

    ``PSNR = 10 * log10(data_range**2 / mean((pred - gt)**2))`` (``inf`` for identical
    inputs), computed in float64.

    Args:
        pred, gt: arrays/tensors of the same shape (any shape, e.g. ``[H, W, 3]`` or a
            batch ``[N, H, W, 3]``, which gives the PSNR of the pooled MSE, not the mean of
            per-image PSNRs).
        data_range: value range of the data (1 for images in ``[0, 1]``).

    Example:
        >>> import numpy as np
        >>> round(psnr(np.full((4, 4, 3), 0.5), np.full((4, 4, 3), 0.6)), 6)
        20.0
    """
    p, g = _pair(pred, gt)
    return mse_to_psnr(float(torch.mean((p - g) ** 2)), data_range)


def gaussian_window(win_size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Normalised 1-D Gaussian ``exp(-x^2 / (2 sigma^2))`` on ``x = -r..r``, float64.

    ``r = (win_size - 1) // 2``; identical to the kernel of
    ``scipy.ndimage.gaussian_filter(sigma=1.5, truncate=3.5)`` used by scikit-image.
    """
    win_size = check_int("win_size", win_size, ge=1)
    if win_size % 2 == 0:
        raise ValueError(f"win_size must be odd, got {win_size}")
    sigma = check_real("sigma", sigma, gt=0, finite=True)
    r = (win_size - 1) // 2
    x = torch.arange(-r, r + 1, dtype=torch.float64)
    w = torch.exp(-0.5 * (x / sigma) ** 2)
    return w / w.sum()


def ssim(
    pred,
    gt,
    data_range: float = 1.0,
    win_size: int = 11,
    sigma: float = 1.5,
    k1: float = 0.01,
    k2: float = 0.03,
) -> float:
    """Structural similarity (Wang et al. 2004) with a Gaussian window, as scikit-image.

    Matches ``skimage.metrics.structural_similarity(pred, gt, gaussian_weights=True,
    sigma=1.5, use_sample_covariance=False, data_range=1.0, channel_axis=-1)`` (to ~1e-12
    in float64).  Per channel, with ``mu``/``sigma`` the Gaussian-weighted local means,
    variances and covariance (separable ``win_size``-tap window, :func:`gaussian_window`)::

        S = (2 mu_x mu_y + C1) (2 sigma_xy + C2) / ((mu_x^2 + mu_y^2 + C1) (sigma_x^2 + sigma_y^2 + C2))
        C1 = (k1 * data_range)^2,  C2 = (k2 * data_range)^2

    ``S`` is averaged over the pixels whose window lies fully inside the image (as
    scikit-image, which crops ``(win_size - 1) // 2`` pixels from each border, so the
    padding mode never matters), then over channels.

    Args:
        pred, gt: ``[H, W]`` or ``[H, W, C]`` (channels last) arrays/tensors of the same
            shape, numpy or torch, any real dtype (computed in float64).  ``H`` and ``W``
            must be at least ``win_size``.
        data_range, win_size, sigma, k1, k2: as in the formula.

    Returns:
        The mean SSIM as a Python float (1.0 for identical images).
    """
    r = check_real("data_range", data_range, gt=0, finite=True)
    k1 = check_real("k1", k1, ge=0, finite=True)
    k2 = check_real("k2", k2, ge=0, finite=True)
    window = gaussian_window(win_size, sigma)
    p, g = _pair(pred, gt)
    if p.ndim == 2:
        p, g = p[..., None], g[..., None]
    elif p.ndim != 3:
        raise ValueError(f"pred and gt must have shape [H, W] or [H, W, C], got {list(p.shape)}")
    h, w, _ = p.shape
    if h < win_size or w < win_size:
        raise ValueError(f"images of size {h}x{w} are smaller than win_size={win_size}")

    return float(_ssim_valid(p, g, window.to(p.dtype), r, k1, k2))


def ssim_tensor(pred: torch.Tensor, gt: torch.Tensor, data_range: float = 1.0, win_size: int = 11,
                sigma: float = 1.5, k1: float = 0.01, k2: float = 0.03) -> torch.Tensor:
    """:func:`ssim` of two ``[H, W, C]`` tensors as a differentiable 0-d tensor, in their dtype
    (a training loss: ``1 - ssim_tensor(pred, gt)`` is D-SSIM). The separable window is applied
    as two matrix products with banded ``[H - 2r, H]`` and ``[W - 2r, W]`` matrices (the same
    sums as :func:`ssim`'s convolutions, so the same value up to float rounding; forward and
    backward several times cheaper than the convolutions on the CPU at 100x100)."""
    if pred.shape != gt.shape or pred.ndim != 3:
        raise ValueError(f"pred and gt must both have shape [H, W, C], got {list(pred.shape)} and {list(gt.shape)}")
    if min(pred.shape[0], pred.shape[1]) < win_size:
        raise ValueError(f"images of size {pred.shape[0]}x{pred.shape[1]} are smaller than win_size={win_size}")
    h, w = pred.shape[0], pred.shape[1]
    rows = _band_matrix(h, win_size, float(sigma), pred.dtype, pred.device)
    cols = rows if w == h else _band_matrix(w, win_size, float(sigma), pred.dtype, pred.device)

    def blur(stack: torch.Tensor) -> torch.Tensor:  # [5C, 1, H, W] -> [5C, 1, H-2r, W-2r]
        return (rows @ (stack[:, 0] @ cols.T)).unsqueeze(1)

    return _ssim_valid(pred, gt, None, float(data_range), float(k1), float(k2), blur=blur)


@functools.lru_cache(maxsize=8)
def _band_matrix(n: int, win_size: int, sigma: float, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``[n - win_size + 1, n]``: row ``i`` holds :func:`gaussian_window` at columns
    ``i .. i + win_size - 1``, so ``M @ x`` is the valid correlation of ``x``'s columns
    with the window (the same sums as the convolution, in a matrix product)."""
    w = gaussian_window(win_size, sigma).to(dtype)
    m = n - win_size + 1
    idx = torch.arange(m)[:, None] + torch.arange(win_size)[None, :]
    band = torch.zeros(m, n, dtype=dtype).scatter_(1, idx, w.expand(m, win_size))
    return band.to(device)


def _ssim_valid(p: torch.Tensor, g: torch.Tensor, window: Optional[torch.Tensor], r: float, k1: float, k2: float,
                blur: Optional[Callable[[torch.Tensor], torch.Tensor]] = None) -> torch.Tensor:
    """Mean SSIM over the valid region of ``[H, W, C]`` images (the formula of :func:`ssim`);
    the local means by ``blur`` (``[5C, 1, H, W]`` -> valid region) when given, else one
    valid separable convolution with ``window``."""
    c = p.shape[-1]
    # [C, 1, H, W] -> five maps stacked along the batch axis, one valid separable blur.
    x = p.permute(2, 0, 1).unsqueeze(1)
    y = g.permute(2, 0, 1).unsqueeze(1)
    stack = torch.cat([x, y, x * x, y * y, x * y], dim=0)
    if blur is None:
        kx = window.view(1, 1, 1, -1)
        ky = window.view(1, 1, -1, 1)
        filt = F.conv2d(F.conv2d(stack, kx), ky)  # [5C, 1, H-2r, W-2r]
    else:
        filt = blur(stack)
    mu_x, mu_y, e_xx, e_yy, e_xy = filt.split(c, dim=0)
    return _ssim_from_moments(mu_x, mu_y, e_xx, e_yy, e_xy, r, k1, k2)


def _ssim_from_moments(mu_x: torch.Tensor, mu_y: torch.Tensor, e_xx: torch.Tensor, e_yy: torch.Tensor,
                       e_xy: torch.Tensor, r: float, k1: float, k2: float) -> torch.Tensor:
    """Mean SSIM from the blurred maps ``[C, 1, H', W']`` (local means, second moments), the
    channels' means averaged."""
    var_x = e_xx - mu_x * mu_x
    var_y = e_yy - mu_y * mu_y
    cov = e_xy - mu_x * mu_y
    c1 = (k1 * r) ** 2
    c2 = (k2 * r) ** 2
    s_map = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2))
    return s_map.mean(dim=(1, 2, 3)).mean()
