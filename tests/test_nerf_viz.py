"""Tests for nerfkern.nerf.viz (PNG export, depth colouring, grids, training curves)."""

import numpy as np
import pytest
import torch
from PIL import Image

from nerfkern.nerf.viz import colorize_depth, plot_training_curve, save_png, side_by_side


def test_save_png_round_trip(tmp_path):
    img = np.array([[[0.0, 0.5, 1.0], [1.2, -0.1, 0.25]]])
    path = save_png(tmp_path / "sub" / "a.png", img)
    back = np.asarray(Image.open(path))
    np.testing.assert_array_equal(back, [[[0, 128, 255], [255, 0, 64]]])
    grey = save_png(tmp_path / "g.png", torch.tensor([[0.0, 1.0]]))
    assert Image.open(grey).mode == "L"
    rgba = save_png(tmp_path / "r.png", np.ones((2, 2, 4)) * 0.5)
    assert Image.open(rgba).mode == "RGBA"
    with pytest.raises(ValueError, match="img"):
        save_png(tmp_path / "x.png", np.zeros((2, 2, 2)))
    with pytest.raises(TypeError, match="img"):
        save_png(tmp_path / "x.png", [[0.0]])


def test_colorize_depth():
    depth = np.array([[2.0, 4.0, 6.0, np.inf], [1.0, 7.0, 3.0, 5.0]])
    rgb = colorize_depth(depth, 2.0, 6.0)
    assert rgb.shape == (2, 4, 3) and rgb.dtype == np.float32
    assert rgb.min() >= 0 and rgb.max() <= 1
    np.testing.assert_array_equal(rgb[0, 3], [1.0, 1.0, 1.0])  # miss -> background
    np.testing.assert_allclose(rgb[1, 0], rgb[0, 0])  # clipped below near
    np.testing.assert_allclose(rgb[1, 1], rgb[0, 2])  # clipped above far
    assert np.abs(rgb[0, 0] - rgb[0, 2]).max() > 0.5  # near and far distinguishable
    # viridis is perceptually ordered: luminance increases with depth.
    lum = rgb[0, :3] @ np.array([0.2126, 0.7152, 0.0722])
    assert lum[0] < lum[1] < lum[2]
    alpha = np.array([[1.0, 0.0, 0.5, 1.0], [1.0, 1.0, 1.0, 1.0]])
    blended = colorize_depth(torch.tensor(depth), 2.0, 6.0, alpha=alpha, background=0.0)
    np.testing.assert_array_equal(blended[0, 1], [0, 0, 0])
    np.testing.assert_allclose(blended[0, 2], 0.5 * rgb[0, 2], atol=1e-6)
    with pytest.raises(ValueError, match="near"):
        colorize_depth(depth, 6.0, 2.0)
    with pytest.raises(ValueError, match="cmap"):
        colorize_depth(depth, 2.0, 6.0, cmap="not-a-map")
    with pytest.raises(ValueError, match="depth"):
        colorize_depth(np.zeros((2, 2, 3)), 2.0, 6.0)


def test_side_by_side():
    a = np.zeros((4, 3, 3))
    b = np.full((2, 5), 0.5)
    out = side_by_side(a, b, gap=2)
    assert out.shape == (4, 3 + 2 + 5, 3)
    assert np.all(out[:, :3] == 0.0)
    assert np.all(out[:, 3:5] == 1.0)  # gap
    assert np.all(out[:2, 5:] == 0.5) and np.all(out[2:, 5:] == 1.0)  # padded
    assert side_by_side(a).shape == (4, 3, 3)
    with pytest.raises(ValueError, match="at least one"):
        side_by_side()
    with pytest.raises(ValueError, match="gap"):
        side_by_side(a, gap=-1)


def test_plot_training_curve(tmp_path):
    steps = np.arange(1, 51)
    loss = 1.0 / steps
    path = plot_training_curve(tmp_path / "plots" / "curve.png", steps, loss, psnr=10 * np.log10(steps),
                               val_steps=[10, 50], val_psnr=[8.0, 15.0], title="demo")
    img = Image.open(path)
    assert img.size[0] > 400 and img.size[1] > 200
    arr = np.asarray(img.convert("L"))
    assert arr.min() < 100  # something was drawn
    only_loss = plot_training_curve(tmp_path / "loss.png", torch.arange(5), torch.rand(5))
    assert Image.open(only_loss).size[0] < img.size[0]
    with pytest.raises(ValueError, match="same length"):
        plot_training_curve(tmp_path / "x.png", [1, 2], [1.0])
    with pytest.raises(ValueError, match="together"):
        plot_training_curve(tmp_path / "x.png", [1, 2], [1.0, 0.5], val_steps=[1])
