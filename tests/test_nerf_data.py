"""Tests for nerfkern.nerf.data.load_blender (Blender synthetic format loader)."""

import json

import numpy as np
import pytest
import torch
from PIL import Image

from nerfkern.nerf.cameras import focal_from_fov, get_rays
from nerfkern.nerf.data import BlenderDataset, load_blender
from nerfkern.nerf.scene import make_scene

ANGLE = 0.6911112070083618


def _pose(k):
    p = np.eye(4)
    p[:3, 3] = [0.1 * k, -0.2, 4.0]
    return p


def _write_dataset(root, images, split="train", file_paths=None, meta_extra=None, matrices=None):
    """Write uint8 images ([H, W, 4] or [H, W, 3]) and a transforms json."""
    root.mkdir(parents=True, exist_ok=True)
    (root / split).mkdir(exist_ok=True)
    frames = []
    for k, img in enumerate(images):
        Image.fromarray(img).save(root / split / f"r_{k}.png")
        fp = f"./{split}/r_{k}" if file_paths is None else file_paths[k]
        mat = _pose(k).tolist() if matrices is None else matrices[k]
        frames.append({"file_path": fp, "rotation": 0.0, "transform_matrix": mat})
    meta = {"camera_angle_x": ANGLE, "frames": frames}
    meta.update(meta_extra or {})
    (root / f"transforms_{split}.json").write_text(json.dumps(meta))
    return root


def _rgba(h=4, w=6, seed=0):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, size=(h, w, 4), dtype=np.uint8)
    img[0, 0, 3] = 0
    img[0, 1, 3] = 255
    return img


def test_round_trip_compositing_and_metadata(tmp_path):
    imgs = [_rgba(seed=0), _rgba(seed=1)]
    root = _write_dataset(tmp_path / "ds", imgs)
    ds = load_blender(root, "train", dtype=torch.float64)
    assert isinstance(ds, BlenderDataset) and len(ds) == 2
    assert ds.images.shape == (2, 4, 6, 3) and ds.images.dtype == torch.float64
    assert ds.alphas.shape == (2, 4, 6) and ds.poses.shape == (2, 4, 4)
    assert (ds.height, ds.width) == (4, 6)
    assert ds.focal == pytest.approx(focal_from_fov(6, ANGLE))
    assert (ds.near, ds.far) == (2.0, 6.0)  # Blender defaults when the json has none
    assert ds.file_names == ["train/r_0.png", "train/r_1.png"]
    assert ds.camera_angle_x == ANGLE and ds.split == "train" and ds.depths is None
    for k, img in enumerate(imgs):
        rgb, a = img[..., :3] / 255.0, img[..., 3:] / 255.0
        np.testing.assert_allclose(ds.images[k].numpy(), rgb * a + (1 - a), atol=1e-12)
        np.testing.assert_allclose(ds.alphas[k].numpy(), a[..., 0], atol=1e-12)
        np.testing.assert_array_equal(ds.poses[k].numpy(), _pose(k))
    assert torch.all(ds.images[:, 0, 0] == 1.0)  # fully transparent -> white
    black = load_blender(root, "train", white_background=False, dtype=torch.float64)
    rgb, a = imgs[0][..., :3] / 255.0, imgs[0][..., 3:] / 255.0
    np.testing.assert_allclose(black.images[0].numpy(), rgb * a, atol=1e-12)
    f32 = load_blender(root)
    assert f32.images.dtype == torch.float32 and f32.poses.dtype == torch.float32
    o, d = f32.rays(1)
    o_ref, d_ref = get_rays(4, 6, f32.focal, f32.poses[1])
    assert torch.equal(o, o_ref) and torch.equal(d, d_ref)
    assert f32.rays()[0].shape == (2, 24, 3)


def test_file_path_with_png_extension_and_rgb_images(tmp_path):
    rgb = np.full((4, 4, 3), 128, dtype=np.uint8)
    root = _write_dataset(tmp_path / "ds", [rgb, rgb], file_paths=["train/r_0.png", "./train/r_1"])
    ds = load_blender(root)
    assert torch.all(ds.alphas == 1.0)
    torch.testing.assert_close(ds.images, torch.full((2, 4, 4, 3), 128 / 255.0))


def test_near_far_from_json(tmp_path):
    root = _write_dataset(tmp_path / "ds", [_rgba()], meta_extra={"near": 0.5, "far": 3.0})
    ds = load_blender(root)
    assert (ds.near, ds.far) == (0.5, 3.0)
    _write_dataset(tmp_path / "bad", [_rgba()], meta_extra={"near": 3.0, "far": 1.0})
    with pytest.raises(ValueError, match="near"):
        load_blender(tmp_path / "bad")


def test_downscale_is_area_average(tmp_path):
    imgs = [_rgba(8, 12, seed=3)]
    root = _write_dataset(tmp_path / "ds", imgs)
    full = load_blender(root, dtype=torch.float64)
    half = load_blender(root, downscale=2, dtype=torch.float64)
    assert (half.height, half.width) == (4, 6)
    assert half.focal == pytest.approx(full.focal / 2)
    expected = full.images.reshape(1, 4, 2, 6, 2, 3).mean(dim=(2, 4))
    torch.testing.assert_close(half.images, expected)
    torch.testing.assert_close(half.alphas, full.alphas.reshape(1, 4, 2, 6, 2).mean(dim=(2, 4)))
    quarter = load_blender(root, downscale=4)
    assert quarter.images.shape == (1, 2, 3, 3)
    with pytest.raises(ValueError, match="downscale=3 does not divide"):
        load_blender(root, downscale=3)  # 12 % 3 == 0 but 8 % 3 != 0


def test_load_depth_from_generated_scene(tmp_path):
    root = make_scene(tmp_path / "scene", n_train=2, n_val=1, n_test=1, size=16, supersample=1)
    ds = load_blender(root, "val", load_depth=True)
    assert ds.depths.shape == (1, 16, 16)
    assert torch.equal(torch.isfinite(ds.depths), ds.alphas > 0)
    half = load_blender(root, "val", downscale=2, load_depth=True)
    assert half.depths.shape == (1, 8, 8)
    assert torch.equal(torch.isfinite(half.depths), half.alphas > 0)
    (root / "val" / "r_0_depth.npy").unlink()
    with pytest.raises(FileNotFoundError, match="r_0_depth.npy"):
        load_blender(root, "val", load_depth=True)


# ----------------------------------------------------------------------------- errors
def test_missing_root_and_json(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_blender(tmp_path / "nope")
    (tmp_path / "file").write_text("x")
    with pytest.raises(FileNotFoundError, match="not a directory"):
        load_blender(tmp_path / "file")
    root = _write_dataset(tmp_path / "ds", [_rgba()])
    with pytest.raises(FileNotFoundError, match="transforms_test.json"):
        load_blender(root, "test")


@pytest.mark.parametrize(
    "text, match",
    [
        ("{not json", "invalid JSON"),
        ("[1, 2]", "JSON object"),
        (json.dumps({"frames": []}), "camera_angle_x"),
        (json.dumps({"camera_angle_x": 0.7}), "'frames'"),
        (json.dumps({"camera_angle_x": 0.7, "frames": []}), "non-empty"),
        (json.dumps({"camera_angle_x": "wide", "frames": [{}]}), "camera_angle_x"),
        (json.dumps({"camera_angle_x": 4.0, "frames": [{}]}), "camera_angle_x"),
        (json.dumps({"camera_angle_x": 0.7, "frames": [5]}), r"frames\[0\]"),
        (json.dumps({"camera_angle_x": 0.7, "frames": [{"transform_matrix": np.eye(4).tolist()}]}), "file_path"),
        (json.dumps({"camera_angle_x": 0.7, "frames": [{"file_path": "./train/r_0"}]}), "transform_matrix"),
        (json.dumps({"camera_angle_x": 0.7, "frames": [{"file_path": 3, "transform_matrix": np.eye(4).tolist()}]}),
         "file_path"),
    ],
)
def test_bad_json_content(tmp_path, text, match):
    root = _write_dataset(tmp_path / "ds", [_rgba()])
    (root / "transforms_train.json").write_text(text)
    with pytest.raises(ValueError, match=match) as info:
        load_blender(root)
    assert "transforms_train.json" in str(info.value)


@pytest.mark.parametrize(
    "matrix, match",
    [
        (np.eye(4)[:3].tolist(), r"shape \[4, 4\], got \[3, 4\]"),
        (np.eye(3).tolist(), r"got \[3, 3\]"),
        ([[1, 2, 3, 4]] * 3 + [[1, 2, 3]], "4x4"),
        ([["a"] * 4] * 4, "4x4"),
        ((np.eye(4) * np.nan).tolist(), "non-finite"),
        ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]], "last row"),
        ((np.diag([1.0, 1.0, 2.0, 1.0])).tolist(), "not a rotation"),
        ((np.diag([1.0, -1.0, 1.0, 1.0])).tolist(), "not a rotation"),
    ],
)
def test_bad_matrices(tmp_path, matrix, match):
    root = _write_dataset(tmp_path / "ds", [_rgba(), _rgba()], matrices=[np.eye(4).tolist(), matrix])
    with pytest.raises(ValueError, match=match) as info:
        load_blender(root)
    assert "frames[1]" in str(info.value)


def test_missing_image_file(tmp_path):
    root = _write_dataset(tmp_path / "ds", [_rgba(), _rgba()])
    (root / "train" / "r_1.png").unlink()
    with pytest.raises(FileNotFoundError, match="r_1.png"):
        load_blender(root)


def test_corrupt_image_file(tmp_path):
    root = _write_dataset(tmp_path / "ds", [_rgba()])
    (root / "train" / "r_0.png").write_bytes(b"not a png at all")
    with pytest.raises(ValueError, match="r_0.png"):
        load_blender(root)


def test_mixed_image_sizes(tmp_path):
    root = _write_dataset(tmp_path / "ds", [_rgba(4, 6), _rgba(4, 8)])
    with pytest.raises(ValueError, match=r"r_1.png: image size 8x4 .* differs from 6x4"):
        load_blender(root)


@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        (dict(downscale=0), ValueError, "downscale"),
        (dict(downscale=1.5), TypeError, "downscale"),
        (dict(downscale=True), TypeError, "downscale"),
        (dict(split=3), TypeError, "split"),
        (dict(white_background="yes"), TypeError, "white_background"),
        (dict(dtype=torch.int64), TypeError, "dtype"),
        (dict(load_depth=1), TypeError, "load_depth"),
    ],
)
def test_bad_arguments(tmp_path, kwargs, exc, match):
    root = _write_dataset(tmp_path / "ds", [_rgba()])
    with pytest.raises(exc, match=match):
        load_blender(root, **kwargs)
    with pytest.raises(TypeError, match="root"):
        load_blender(123)


# ------------------------------------------------------------------------- scene box


def test_aabb_travels_with_the_dataset(tmp_path):
    """The scene writer records the box in every transforms JSON; the loader returns it."""
    from nerfkern.nerf.shapes import scene_aabb

    root = make_scene(tmp_path / "scene", n_train=2, n_val=1, n_test=1, size=8, supersample=1)
    for split in ("train", "val", "test"):
        meta = json.loads((root / f"transforms_{split}.json").read_text())
        assert meta["aabb"] == list(scene_aabb())
        ds = load_blender(root, split)
        assert ds.aabb == scene_aabb() and isinstance(ds.aabb, tuple)
    box = [-1, -2.5, -0.5, 1, 2.5, 0.5]
    assert load_blender(_write_dataset(tmp_path / "box", [_rgba()], meta_extra={"aabb": box})).aabb == tuple(
        float(v) for v in box)
    assert load_blender(_write_dataset(tmp_path / "none", [_rgba()])).aabb is None  # a real Blender scene has none
    assert load_blender(_write_dataset(tmp_path / "null", [_rgba()], meta_extra={"aabb": None})).aabb is None


@pytest.mark.parametrize(
    "aabb, match",
    [
        ([0, 0, 0, 1, 1], "6 numbers"),
        ([0, 0, 0, 1, 1, 1, 1], "6 numbers"),
        ([0, 0, 1, 1, 1, 0], "min < max"),
        ([0, 0, 0, 0, 1, 1], "min < max"),
        ([0, 0, "a", 1, 1, 1], r"'aabb'\[2\] must be a real number"),
        ([0, 0, 0, 1, 1, float("inf")], "finite"),
        ([0, 0, 0, 1, 1, True], "real number"),
        ("box", "6 numbers"),
        ({"min": [0, 0, 0]}, "6 numbers"),
    ],
)
def test_bad_aabb_in_json(tmp_path, aabb, match):
    root = _write_dataset(tmp_path / "ds", [_rgba()], meta_extra={"aabb": aabb})
    with pytest.raises(ValueError, match=match) as info:
        load_blender(root)
    assert "transforms_train.json" in str(info.value) and "aabb" in str(info.value)


def test_has_depth_maps(tmp_path):
    from nerfkern.nerf.data import has_depth_maps

    root = make_scene(tmp_path / "scene", n_train=1, n_val=1, n_test=1, size=4, supersample=1)
    assert has_depth_maps(root) and has_depth_maps(root, "train")
    no_depth = make_scene(tmp_path / "nodepth", n_train=1, n_val=1, n_test=1, size=4, supersample=1, write_depth=False)
    assert not has_depth_maps(no_depth)
    assert not has_depth_maps(tmp_path / "missing")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "transforms_test.json").write_text("[]")
    assert not has_depth_maps(tmp_path / "bad")
