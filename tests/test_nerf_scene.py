"""Tests for the built-in scene: objects (nerfkern.nerf.shapes), analytic ray tracer
(nerfkern.nerf.tracing), cameras and writer (nerfkern.nerf.scene), conventions."""

import hashlib
import json
import math

import numpy as np
import pytest
import torch
from PIL import Image

from nerfkern.nerf import scene
from nerfkern.nerf.cameras import BLENDER_FAR, BLENDER_NEAR, focal_from_fov, get_rays, world_to_pixel
from nerfkern.nerf.data import load_blender
from nerfkern.nerf.scene import CAMERA_ANGLE_X, CAMERA_RADIUS, ensure_scene, make_scene, scene_cameras
from nerfkern.nerf.shapes import OBJECT_NAMES, describe_scene
from nerfkern.nerf.tracing import LIGHT_DIR, intersect_objects, render_analytic, render_view

OBJ = {d["name"]: d for d in describe_scene()}


def _hash_tree(root):
    h = hashlib.sha256()
    for p in sorted(q for q in root.rglob("*") if q.is_file()):
        h.update(p.relative_to(root).as_posix().encode())
        h.update(p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    """Anti-aliased scene: 32x32, 6 train / 2 val / 3 test views."""
    return make_scene(tmp_path_factory.mktemp("scene_ss3"), n_train=6, n_val=2, n_test=3, size=32, supersample=3)


@pytest.fixture(scope="module")
def sharp_scene(tmp_path_factory):
    """One ray per pixel centre (supersample=1): stored pixels equal the analytic render."""
    return make_scene(tmp_path_factory.mktemp("scene_ss1"), n_train=3, n_val=1, n_test=2, size=20, supersample=1)


# ----------------------------------------------------------------------------- tracer
def test_ray_through_sphere_centre_hits_at_expected_distance():
    c, r = np.array(OBJ["sphere"]["center"]), OBJ["sphere"]["radius"]
    direction = np.array([0.3, -0.2, -1.0])
    direction /= np.linalg.norm(direction)
    # Start 3 units from the centre, on the side the red sphere is unoccluded from above.
    o = c - 3.0 * direction
    for scale in (1.0, 2.5):  # t is measured in units of rays_d
        rgb, alpha, t = render_analytic(o[None], scale * direction[None])
        assert alpha[0] == 1.0
        assert t[0] == pytest.approx((3.0 - r) / scale, abs=1e-12)
        # Hit point is on the sphere; the first object hit is the sphere.
        p = o + t[0] * scale * direction
        assert np.linalg.norm(p - c) == pytest.approx(r, abs=1e-12)
    ts = intersect_objects(o[None], direction[None])
    assert np.argmin(ts[0]) == OBJECT_NAMES.index("sphere")


def test_box_and_cylinder_intersections():
    box = OBJ["checker"]
    c, half, yaw = np.array(box["center"]), np.array(box["half_extents"]), box["yaw"]
    ax = np.array([math.cos(yaw), math.sin(yaw), 0.0])  # box's local x axis in world
    o = c + 5.0 * ax
    t = intersect_objects(o[None], -ax[None])[0, OBJECT_NAMES.index("checker")]
    assert t == pytest.approx(5.0 - half[0], abs=1e-12)
    o = c + np.array([0.0, 0.0, 5.0])
    t = intersect_objects(o[None], np.array([[0.0, 0.0, -1.0]]))[0, OBJECT_NAMES.index("checker")]
    assert t == pytest.approx(5.0 - half[2], abs=1e-12)

    cyl = OBJ["cylinder"]
    cxy, r = np.array(cyl["center_xy"]), cyl["radius"]
    k = OBJECT_NAMES.index("cylinder")
    mid_z = 0.5 * (cyl["z0"] + cyl["z1"])
    o = np.array([cxy[0] + 4.0, cxy[1], mid_z])  # side hit
    assert intersect_objects(o[None], np.array([[-1.0, 0.0, 0.0]]))[0, k] == pytest.approx(4.0 - r, abs=1e-12)
    o = np.array([cxy[0] + 0.1, cxy[1], 3.0])  # top cap hit
    assert intersect_objects(o[None], np.array([[0.0, 0.0, -1.0]]))[0, k] == pytest.approx(3.0 - cyl["z1"], abs=1e-12)
    o = np.array([cxy[0] + 4.0, cxy[1], cyl["z1"] + 0.05])  # passes just above
    assert np.isinf(intersect_objects(o[None], np.array([[-1.0, 0.0, 0.0]]))[0, k])


def test_miss_and_types():
    o = np.array([[0.0, 0.0, 4.0]])
    rgb, alpha, t = render_analytic(o, np.array([[0.0, 0.0, 1.0]]))  # looking away
    assert alpha[0] == 0.0 and np.isinf(t[0]) and np.all(rgb == 0.0)
    rgb, alpha, t = render_analytic(o, np.array([[0.0, 0.0, 1.0]]), background=1.0)
    assert np.all(rgb == 1.0)
    ro = torch.tensor([[0.0, 0.0, 4.0]] * 2, dtype=torch.float32).reshape(1, 2, 3)
    rd = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]], dtype=torch.float32).reshape(1, 2, 3)
    rgb, alpha, t = render_analytic(ro, rd)
    assert rgb.shape == (1, 2, 3) and alpha.shape == (1, 2) and t.shape == (1, 2)
    assert rgb.dtype == torch.float32 and alpha.tolist() == [[1.0, 0.0]]
    with pytest.raises(ValueError, match="rays_d"):
        render_analytic(np.zeros((2, 3)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="zero"):
        render_analytic(np.zeros((1, 3)), np.zeros((1, 3)))
    with pytest.raises(TypeError, match="both"):
        render_analytic(torch.zeros(1, 3), np.ones((1, 3)))


def _render_point(p, normal, view_dir):
    """Colour of surface point p seen along -view_dir from just outside the surface."""
    o = p + 0.02 * view_dir
    rgb, alpha, t = render_analytic(o[None], -view_dir[None])
    assert alpha[0] == 1.0 and t[0] == pytest.approx(0.02, abs=1e-9)  # hits p itself
    return rgb[0]


def test_specular_is_view_dependent_and_diffuse_is_not():
    # A point on the red sphere facing the light: mirror view -> highlight.
    c, r = np.array(OBJ["sphere"]["center"]), OBJ["sphere"]["radius"]
    n = LIGHT_DIR + np.array([0.0, 0.0, 0.3])
    n /= np.linalg.norm(n)
    p = c + r * n
    mirror = 2.0 * np.dot(n, LIGHT_DIR) * n - LIGHT_DIR
    other = n + 0.9 * np.cross(n, [0.0, 0.0, 1.0])
    other /= np.linalg.norm(other)
    c_mirror, c_other = _render_point(p, n, mirror), _render_point(p, n, other)
    assert np.all(c_mirror > 0.75)  # white highlight on red: all channels bright
    assert np.all(c_mirror[1:] - c_other[1:] > 0.3)  # (red saturates in both)
    # The matte ball looks the same from two directions.
    c, r = np.array(OBJ["ball"]["center"]), OBJ["ball"]["radius"]
    n = np.array([0.2, 0.3, 1.0])
    n /= np.linalg.norm(n)
    p = c + r * n
    v2 = n + 0.6 * np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(_render_point(p, n, n), _render_point(p, n, v2 / np.linalg.norm(v2)), atol=1e-9)


def test_checker_has_several_cycles_across_a_face():
    box = OBJ["checker"]
    c, half, yaw = np.array(box["center"]), np.array(box["half_extents"]), box["yaw"]
    ax = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    ay = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    # Rays straight down onto the top face, along the box's local x axis.
    s = np.linspace(-0.95 * half[0], 0.95 * half[0], 400)
    targets = c + s[:, None] * ax + 0.1 * half[1] * ay + np.array([0.0, 0.0, half[2]])
    o = targets + np.array([0.0, 0.0, 1.0])
    rgb, alpha, t = render_analytic(o, np.tile([0.0, 0.0, -1.0], (len(s), 1)))
    assert np.all(alpha == 1.0)
    np.testing.assert_allclose(t, 1.0, atol=1e-12)  # all hit the top face
    blue = rgb[:, 2] > rgb[:, 0]
    transitions = int(np.count_nonzero(blue[1:] != blue[:-1]))
    assert transitions >= 5, transitions
    assert rgb.min() >= 0.0 and rgb.max() <= 1.0


# ----------------------------------------------------------------------------- cameras
def test_scene_cameras_layout():
    cams = scene_cameras(100, 10, 20, seed=0)
    assert {k: v.shape for k, v in cams.items()} == {"train": (100, 4, 4), "val": (10, 4, 4), "test": (20, 4, 4)}
    allp = np.concatenate(list(cams.values()))
    centres = allp[:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(centres, axis=1), CAMERA_RADIUS)
    assert np.all(centres[:, 2] > 0.0)  # upper hemisphere
    for c2w in allp[::7]:  # every camera looks at the origin
        uv, z = world_to_pixel(np.zeros(3), c2w, 10, 10, 8.0)
        np.testing.assert_allclose(uv.numpy(), [5.0, 5.0], atol=1e-9)
    unit = centres / CAMERA_RADIUS
    ang = np.degrees(np.arccos(np.clip(unit @ unit.T, -1, 1)))
    np.fill_diagonal(ang, 180.0)
    assert ang.min() >= 3.0  # no duplicated views, in particular test vs train
    # Deterministic; the seed matters.
    again = scene_cameras(100, 10, 20, seed=0)
    assert all(np.array_equal(cams[k], again[k]) for k in cams)
    assert not np.allclose(scene_cameras(100, 10, 20, seed=1)["test"], cams["test"])
    with pytest.raises(ValueError, match="n_test"):
        scene_cameras(5, 1, 0)
    with pytest.raises(ValueError, match="fewer views"):
        scene_cameras(3000, 1, 1)


def test_default_framing_coverage_occlusion_and_bounds():
    """Coverage 25-50%, objects overlap from most views, all hits inside the cube/bounds."""
    cams = scene_cameras(100, 10, 20)["train"][::10]
    size = 32
    f = focal_from_fov(size, CAMERA_ANGLE_X)
    coverage, occluding_views = [], 0
    visible = np.zeros(len(OBJECT_NAMES), dtype=int)
    for c2w in cams:
        o, d = get_rays(size, size, f, torch.from_numpy(c2w))
        ts = intersect_objects(o.numpy(), d.numpy())
        hits = np.isfinite(ts)
        coverage.append(hits.any(axis=1).mean())
        if (hits.sum(axis=1) >= 2).mean() > 0.01:  # a ray passes through >= 2 objects
            occluding_views += 1
        first = np.argmin(ts, axis=1)[hits.any(axis=1)]
        visible += np.bincount(first, minlength=len(OBJECT_NAMES)) > 0
        t = ts.min(axis=1)
        t = t[np.isfinite(t)]
        assert t.min() > BLENDER_NEAR and t.max() < BLENDER_FAR
        p = (o.numpy() + ts.min(axis=1, keepdims=True) * d.numpy())[hits.any(axis=1)]
        assert np.abs(p).max() <= 1.2
    assert 0.25 <= np.mean(coverage) <= 0.5, np.mean(coverage)
    assert occluding_views >= 0.8 * len(cams)
    assert np.all(visible >= len(cams) // 2), dict(zip(OBJECT_NAMES, visible))


# ----------------------------------------------------------------------------- writer
def test_make_scene_layout(small_scene):
    root = small_scene
    for split, n in (("train", 6), ("val", 2), ("test", 3)):
        meta = json.loads((root / f"transforms_{split}.json").read_text())
        assert meta["camera_angle_x"] == CAMERA_ANGLE_X
        assert len(meta["frames"]) == n
        for k, fr in enumerate(meta["frames"]):
            assert fr["file_path"] == f"./{split}/r_{k}"
            assert np.array(fr["transform_matrix"]).shape == (4, 4)
            img = Image.open(root / f"{split}/r_{k}.png")
            assert img.mode == "RGBA" and img.size == (32, 32)
            arr = np.asarray(img)
            assert arr[..., 3].min() == 0 and arr[..., 3].max() == 255
            assert np.all(arr[arr[..., 3] == 0] == 0)
            assert 0 < np.count_nonzero((arr[..., 3] > 0) & (arr[..., 3] < 255))  # AA edges
            depth = np.load(root / f"{split}/r_{k}_depth.npy")
            assert depth.shape == (32, 32) and depth.dtype == np.float32
            assert np.array_equal(np.isfinite(depth), arr[..., 3] > 0)


def test_make_scene_is_deterministic(tmp_path):
    kw = dict(n_train=2, n_val=1, n_test=1, size=16, supersample=2)
    a = make_scene(tmp_path / "a", **kw)
    b = make_scene(tmp_path / "b", workers=1, **kw)
    assert _hash_tree(a) == _hash_tree(b)
    c = make_scene(tmp_path / "c", seed=1, **kw)
    assert _hash_tree(a) != _hash_tree(c)


def test_ensure_scene_generates_only_when_missing(tmp_path, monkeypatch):
    kw = dict(n_train=2, n_val=1, n_test=1, size=12, supersample=1)
    root = ensure_scene(tmp_path / "s", **kw)
    assert (root / "transforms_train.json").is_file()
    calls = []
    real = scene.make_scene
    monkeypatch.setattr(scene, "make_scene", lambda *a, **k: calls.append(a) or real(*a, **k))
    assert ensure_scene(tmp_path / "s", **kw) == root
    assert calls == []  # complete scene with the same parameters: nothing regenerated
    (root / "transforms_val.json").unlink()
    ensure_scene(tmp_path / "s", **kw)
    assert len(calls) == 1 and (root / "transforms_val.json").is_file()
    ensure_scene(tmp_path / "s", **dict(kw, size=8))  # other parameters: regenerate
    assert len(calls) == 2
    assert Image.open(root / "train/r_0.png").size == (8, 8)


def test_make_scene_errors(tmp_path):
    with pytest.raises(ValueError, match="size"):
        make_scene(tmp_path, size=0)
    with pytest.raises(TypeError, match="supersample"):
        make_scene(tmp_path, supersample=1.5)
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="out_dir"):
        make_scene(tmp_path / "file", n_train=1, n_val=1, n_test=1, size=2)


# ----------------------------------------------------------------------------- conventions
def _textbook_rays(h, w, focal, c2w):
    """Blender/OpenGL pinhole rays written out independently of nerfkern (as in the
    original NeRF code, plus the half-pixel offset to pixel centres)."""
    i, j = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5, indexing="xy")
    dirs = np.stack([(i - 0.5 * w) / focal, -(j - 0.5 * h) / focal, -np.ones_like(i)], axis=-1)
    rays_d = np.sum(dirs[..., None, :] * c2w[:3, :3], axis=-1)
    rays_o = np.broadcast_to(c2w[:3, 3], rays_d.shape)
    return rays_o.reshape(-1, 3), rays_d.reshape(-1, 3)


def test_loader_and_get_rays_reproduce_stored_pixels_exactly(sharp_scene):
    """supersample=1 stores the pixel-centre render: rays built from the loaded poses
    with the textbook Blender convention must reproduce every pixel and depth."""
    meta = json.loads((sharp_scene / "transforms_train.json").read_text())
    assert meta["camera_angle_x"] == CAMERA_ANGLE_X
    for split in ("train", "test"):
        ds = load_blender(sharp_scene, split, dtype=torch.float64, load_depth=True)
        assert ds.focal == pytest.approx(0.5 * ds.width / math.tan(0.5 * CAMERA_ANGLE_X))
        rays = [_textbook_rays(ds.height, ds.width, ds.focal, p.numpy()) for p in ds.poses]
        o = np.stack([r[0] for r in rays])
        d = np.stack([r[1] for r in rays])
        o_nk, d_nk = ds.rays()  # nerfkern's get_rays agrees with the textbook rays
        np.testing.assert_allclose(o_nk.numpy(), o, atol=1e-12)
        np.testing.assert_allclose(d_nk.numpy(), d, atol=1e-12)
        rgb, alpha, depth = (torch.from_numpy(a) for a in render_analytic(o, d, background=1.0))
        n = len(ds)
        rgb = rgb.reshape(n, ds.height, ds.width, 3)
        alpha = alpha.reshape(n, ds.height, ds.width)
        depth = depth.reshape(n, ds.height, ds.width)
        assert torch.equal(alpha, ds.alphas)
        assert (rgb - ds.images).abs().max() <= 0.5 / 255 + 1e-9
        hit = alpha > 0
        torch.testing.assert_close(ds.depths[hit], depth[hit], rtol=1e-6, atol=0)
        assert torch.all(torch.isinf(ds.depths[~hit]))
        # Power check: a vertically flipped or transposed image would not match.
        assert (rgb - ds.images.flip(1)).abs().max() > 0.2
        assert (rgb - ds.images.transpose(1, 2)).abs().max() > 0.2


def test_loader_and_get_rays_match_antialiased_images(small_scene):
    """With 3x3 supersampling the centre ray matches wherever the pixel is uniform.

    Fully covered pixels off the high-frequency checker box are smooth (shading varies
    slowly), so the pixel-centre render must match them closely except at the few that
    straddle an occlusion or shadow edge.
    """
    ds = load_blender(small_scene, "train", load_depth=True)
    o, d = ds.rays()
    rgb, alpha, depth = render_analytic(o, d, background=1.0)
    rgb = rgb.reshape(ds.images.shape)
    alpha = alpha.reshape(ds.alphas.shape)
    depth = depth.reshape(ds.alphas.shape)
    # Alpha coverage agrees except near silhouettes.
    assert (alpha.round() == ds.alphas.round()).float().mean() > 0.95
    first = intersect_objects(o, d).argmin(-1).reshape(ds.alphas.shape)
    smooth = (ds.alphas == 1.0) & (alpha == 1.0) & (first != OBJECT_NAMES.index("checker"))
    assert smooth.sum() > 500
    err = (rgb - ds.images).abs().amax(-1)[smooth]
    assert err.median() < 0.005 and torch.quantile(err, 0.75) < 0.02, (err.median(), torch.quantile(err, 0.75))
    for wrong_image in (ds.images.flip(1), ds.images.flip(2), ds.images.transpose(1, 2)):
        wrong = (rgb - wrong_image).abs().amax(-1)[smooth]
        assert wrong.median() > 0.1
    # Depth maps hold the mean sub-ray z-depth: close to the centre ray's z-depth.
    assert (ds.depths[smooth] - depth[smooth]).abs().median() < 0.005


def test_render_view_supersample_consistency():
    c2w = scene_cameras(4, 1, 1)["train"][1]
    f = focal_from_fov(12, CAMERA_ANGLE_X)
    rgb1, a1, d1 = render_view(c2w, 12, 12, f, supersample=1)
    o, d = get_rays(12, 12, f, torch.from_numpy(c2w))
    rgb, a, t = render_analytic(o.numpy(), d.numpy())
    np.testing.assert_array_equal(rgb1.reshape(-1, 3), rgb)
    np.testing.assert_array_equal(a1.reshape(-1), a)
    # Odd supersampling contains the pixel centre: coverage 1 pixels always have a hit there.
    rgb3, a3, d3 = render_view(c2w, 12, 12, f, supersample=3)
    assert np.all(a1[a3 == 1.0] == 1.0) and np.all(a1[a3 == 0.0] == 0.0)
    assert set(np.unique(np.round(a3 * 9)).tolist()) <= set(range(10))
    with pytest.raises(ValueError, match="supersample"):
        render_view(c2w, 4, 4, f, supersample=0)


def test_ensure_scene_regenerates_an_older_scene_with_identical_images(tmp_path, monkeypatch):
    """A scene written before the transforms recorded the box (marker version 1, no "aabb")
    is regenerated; the images and depth maps come out byte-identical, the box is added."""
    from nerfkern.nerf.scene import SCENE_VERSION, scene_is_current
    from nerfkern.nerf.shapes import scene_aabb

    kw = dict(n_train=2, n_val=1, n_test=1, size=12, supersample=2)
    root = ensure_scene(tmp_path / "s", **kw)
    assert scene_is_current(root, **kw) and SCENE_VERSION >= 2
    images = {p.relative_to(root): p.read_bytes() for p in root.rglob("*") if p.suffix in (".png", ".npy")}
    marker = root / "nerfkern_scene.json"
    info = json.loads(marker.read_text())
    marker.write_text(json.dumps(dict(info, version=1)))
    for split in ("train", "val", "test"):
        path = root / f"transforms_{split}.json"
        meta = json.loads(path.read_text())
        del meta["aabb"]
        path.write_text(json.dumps(meta))
    assert load_blender(root).aabb is None and not scene_is_current(root, **kw)
    calls = []
    real = scene.make_scene
    monkeypatch.setattr(scene, "make_scene", lambda *a, **k: calls.append(a) or real(*a, **k))
    ensure_scene(root, **kw)
    assert len(calls) == 1 and scene_is_current(root, **kw)
    assert load_blender(root).aabb == scene_aabb()
    assert {p.relative_to(root): p.read_bytes() for p in root.rglob("*") if p.suffix in (".png", ".npy")} == images


def test_scene_aabb_contains_every_object():
    """The recorded box holds every surface point the tracer can hit (sampled from many rays)."""
    from nerfkern.nerf.shapes import scene_aabb

    box = np.array(scene_aabb())
    rng = np.random.default_rng(0)
    eye = rng.normal(size=(20000, 3))
    eye = 4.0 * eye / np.linalg.norm(eye, axis=1, keepdims=True)
    target = rng.uniform(-1.2, 1.2, size=(20000, 3))
    _, alpha, t = render_analytic(eye, target - eye)
    p = (eye + t[:, None] * (target - eye))[alpha > 0]
    assert len(p) > 2000
    assert np.all(p >= box[:3] + 0.05 - 1e-9) and np.all(p <= box[3:] - 0.05 + 1e-9)  # inside the ungrown box
    for k in range(3):  # and the box is tight: some hit reaches within 0.05 of each face
        assert p[:, k].min() < box[k] + 0.1 and p[:, k].max() > box[3 + k] - 0.1
