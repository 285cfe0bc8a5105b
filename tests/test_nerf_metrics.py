"""Tests for nerfkern.nerf.metrics (PSNR, SSIM against scikit-image)."""

import math

import numpy as np
import pytest
import torch

skm = pytest.importorskip("skimage.metrics")
ndi = pytest.importorskip("scipy.ndimage")

from nerfkern.nerf.metrics import gaussian_window, mse_to_psnr, psnr, ssim  # noqa: E402


def _sk_ssim(a, b, data_range=1.0):
    kw = dict(gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=data_range)
    if a.ndim == 3:
        kw["channel_axis"] = -1
    return skm.structural_similarity(np.asarray(a, np.float64), np.asarray(b, np.float64), **kw)


def _structured(h, w, seed):
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    checker = ((np.floor(x * 8) + np.floor(y * 8)) % 2)
    grad = x * 0.7 + y * 0.3
    rings = 0.5 + 0.5 * np.sin(30 * np.hypot(x - 0.4, y - 0.6))
    img = np.stack([checker, grad, rings], axis=-1)
    distorted = np.clip(ndi.gaussian_filter(img, sigma=(1.0, 1.0, 0)) + 0.03 * rng.standard_normal(img.shape), 0, 1)
    return img, distorted


def test_psnr_known_values():
    gt = np.zeros((4, 5, 3))
    assert psnr(gt + 0.1, gt) == pytest.approx(20.0)
    assert psnr(gt + 0.01, gt) == pytest.approx(40.0)
    assert psnr(gt + 0.2, gt, data_range=2.0) == pytest.approx(20.0)
    assert psnr(gt, gt) == math.inf
    t = torch.rand(6, 7, 3, generator=torch.Generator().manual_seed(0))
    g = torch.rand(6, 7, 3, generator=torch.Generator().manual_seed(1))
    mse = float(((t.double() - g.double()) ** 2).mean())
    assert psnr(t, g) == pytest.approx(-10 * math.log10(mse), rel=1e-12)
    assert psnr(t.numpy(), g.numpy()) == psnr(t, g)
    assert mse_to_psnr(torch.tensor(0.001)) == pytest.approx(30.0)
    assert mse_to_psnr(0.0) == math.inf
    with pytest.raises(ValueError, match="same shape"):
        psnr(np.zeros((2, 2)), np.zeros((2, 3)))
    with pytest.raises(TypeError, match="pred"):
        psnr([0.0], np.zeros(1))
    with pytest.raises(ValueError, match="mse"):
        mse_to_psnr(-1.0)
    with pytest.raises(ValueError, match="data_range"):
        psnr(gt, gt, data_range=0.0)
    with pytest.raises(ValueError, match="exactly one"):
        mse_to_psnr(torch.zeros(2))


def test_gaussian_window_matches_scipy():
    w = gaussian_window(11, 1.5)
    impulse = np.zeros(21)
    impulse[10] = 1.0
    ref = ndi.gaussian_filter1d(impulse, sigma=1.5, truncate=3.5)[5:16]
    np.testing.assert_allclose(w.numpy(), ref, atol=1e-15)
    assert float(w.sum()) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="win_size"):
        gaussian_window(10)


@pytest.mark.parametrize("seed, shape", [(0, (32, 32, 3)), (1, (23, 41, 3)), (2, (11, 11, 3)), (3, (40, 17))])
def test_ssim_matches_skimage_random(seed, shape):
    rng = np.random.default_rng(seed)
    a = rng.random(shape)
    b = np.clip(a + 0.2 * rng.standard_normal(shape), 0, 1)
    ref = _sk_ssim(a, b)
    assert ssim(a, b) == pytest.approx(ref, abs=1e-10)
    assert ssim(torch.from_numpy(a), torch.from_numpy(b)) == pytest.approx(ref, abs=1e-10)
    # Unrelated images: far from 1, still matched.
    c = rng.random(shape)
    assert ssim(a, c) == pytest.approx(_sk_ssim(a, c), abs=1e-10)
    assert ssim(a, c) < 0.2


@pytest.mark.parametrize("seed", [0, 1])
def test_ssim_matches_skimage_structured(seed):
    img, distorted = _structured(48, 64, seed)
    ref = _sk_ssim(img, distorted)
    assert 0.3 < ref < 0.99
    assert ssim(distorted, img) == pytest.approx(ref, abs=1e-10)  # symmetric
    # float32 torch inputs: compared with skimage on the same float32 values.
    a32, b32 = torch.from_numpy(img).float(), torch.from_numpy(distorted).float()
    assert ssim(a32, b32) == pytest.approx(_sk_ssim(a32.numpy(), b32.numpy()), abs=1e-6)
    # Constant regions and a different data range.
    flat = np.full_like(img, 0.5)
    assert ssim(flat, img) == pytest.approx(_sk_ssim(flat, img), abs=1e-10)
    assert ssim(2 * img, 2 * distorted, data_range=2.0) == pytest.approx(_sk_ssim(2 * img, 2 * distorted, 2.0), abs=1e-10)


def test_ssim_identity_and_errors():
    img, _ = _structured(20, 20, 0)
    assert ssim(img, img) == pytest.approx(1.0, abs=1e-12)
    with pytest.raises(ValueError, match="win_size"):
        ssim(np.zeros((10, 20, 3)), np.zeros((10, 20, 3)))
    with pytest.raises(ValueError, match="same shape"):
        ssim(np.zeros((20, 20, 3)), np.zeros((20, 20, 1)))
    with pytest.raises(ValueError, match=r"\[H, W\]"):
        ssim(np.zeros((2, 20, 20, 3)), np.zeros((2, 20, 20, 3)))
    with pytest.raises(TypeError, match="gt"):
        ssim(np.zeros((20, 20)), "image")
