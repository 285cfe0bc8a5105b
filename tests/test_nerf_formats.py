"""The data layer for real captures: COLMAP (text, binary), nerfstudio, LLFF; exports of the
built-in scene; the camera conventions, proved by training.

The COLMAP fixtures are written by this file's own writer (``_write_colmap``: struct and
string formatting after COLMAP's documented formats), not by nerfkern's, and their expected
poses come from axis-angle rotations, not from nerfkern's quaternion code.
"""

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from nerfkern import cli
from nerfkern.nerf import colmap
from nerfkern.nerf.cameras import get_rays, opengl_to_opencv
from nerfkern.nerf.config import make_config
from nerfkern.nerf.data import load_blender
from nerfkern.nerf.export import (export_colmap, export_nerfstudio, forward_facing_cameras, make_distorted_scene,
                                  make_forward_facing_scene)
from nerfkern.nerf.formats import detect_format, load_colmap, load_dataset, load_llff, load_nerfstudio
from nerfkern.nerf.shapes import scene_aabb
from nerfkern.nerf.train import evaluate_run, train


def _quiet(*_):
    pass


# ----------------------------------------------------------------------------- an independent COLMAP writer
_MODEL_IDS = {"SIMPLE_PINHOLE": 0, "PINHOLE": 1, "SIMPLE_RADIAL": 2, "RADIAL": 3, "OPENCV": 4, "OPENCV_FISHEYE": 5,
              "FOV": 7}


def _axis_angle(axis, angle):
    """(R, q) of a rotation by ``angle`` about ``axis``: Rodrigues' formula and the half-angle quaternion."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    rot = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k
    q = np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * a])
    return rot, q


def _write_colmap(folder: Path, cameras, images, points, binary: bool):
    """cameras: [(id, model, w, h, params)]; images: [(id, q, t, cam_id, name, [(x, y, pid)])];
    points: [(id, xyz, rgb, err, [(image_id, idx)])]."""
    folder.mkdir(parents=True, exist_ok=True)
    if binary:
        with open(folder / "cameras.bin", "wb") as f:
            f.write(struct.pack("<Q", len(cameras)))
            for cid, model, w, h, params in cameras:
                f.write(struct.pack("<iiQQ", cid, _MODEL_IDS[model], w, h) + struct.pack(f"<{len(params)}d", *params))
        with open(folder / "images.bin", "wb") as f:
            f.write(struct.pack("<Q", len(images)))
            for iid, q, t, cid, name, pts2d in images:
                f.write(struct.pack("<i", iid) + struct.pack("<4d", *q) + struct.pack("<3d", *t) + struct.pack("<i", cid))
                f.write(name.encode() + b"\0" + struct.pack("<Q", len(pts2d)))
                for x, y, pid in pts2d:
                    f.write(struct.pack("<ddq", x, y, pid))
        with open(folder / "points3D.bin", "wb") as f:
            f.write(struct.pack("<Q", len(points)))
            for pid, xyz, rgb, err, track in points:
                f.write(struct.pack("<Q", pid) + struct.pack("<3d", *xyz) + bytes(rgb) + struct.pack("<d", err))
                f.write(struct.pack("<Q", len(track)) + b"".join(struct.pack("<ii", *e) for e in track))
        return
    (folder / "cameras.txt").write_text("# a comment\n" + "".join(
        f"{cid} {model} {w} {h} {' '.join(str(p) for p in params)}\n" for cid, model, w, h, params in cameras))
    lines = ["# Image list with two lines of data per image:"]
    for iid, q, t, cid, name, pts2d in images:
        lines.append(f"{iid} {' '.join(repr(float(v)) for v in q)} {' '.join(repr(float(v)) for v in t)} {cid} {name}")
        lines.append(" ".join(f"{x} {y} {pid}" for x, y, pid in pts2d))
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    (folder / "points3D.txt").write_text("".join(
        f"{pid} {xyz[0]} {xyz[1]} {xyz[2]} {rgb[0]} {rgb[1]} {rgb[2]} {err} "
        f"{' '.join(f'{a} {b}' for a, b in track)}\n" for pid, xyz, rgb, err, track in points))


_W, _H = 16, 12
_CAMERAS = [
    (1, "SIMPLE_PINHOLE", _W, _H, [14.0, 8.0, 6.0]),
    (2, "PINHOLE", _W, _H, [14.0, 15.0, 7.5, 6.5]),
    (3, "SIMPLE_RADIAL", _W, _H, [14.0, 8.0, 6.0, -0.05]),
    (4, "RADIAL", _W, _H, [14.0, 8.0, 6.0, -0.05, 0.01]),
    (5, "OPENCV", _W, _H, [14.0, 15.0, 8.0, 6.0, -0.05, 0.01, 0.001, -0.002]),
    (6, "OPENCV_FISHEYE", _W, _H, [14.0, 15.0, 8.0, 6.0, 0.02, -0.01, 0.003, -0.001]),
]
_EXPECTED_DIST = {1: [0] * 8, 2: [0] * 8, 3: [-0.05] + [0] * 7, 4: [-0.05, 0.01] + [0] * 6,
                  5: [-0.05, 0.01, 0.001, -0.002, 0, 0, 0, 0], 6: [0.02, -0.01, 0.003, -0.001, 0, 0, 0, 0]}


def _fixture_capture(root: Path, binary: bool, cameras=_CAMERAS, images_override=None):
    rng = np.random.default_rng(3)
    images, expected = [], {}
    for k, cam in enumerate(cameras):
        rot, q = _axis_angle(rng.normal(size=3), rng.uniform(0.2, 3.0))
        t = rng.normal(size=3)
        name = f"img_{k}.png"
        images.append((k + 1, q, t, cam[0], name, [(3.5, 4.5, 1), (1.0, 2.0, -1)]))
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = rot.T, -rot.T @ t
        expected[name] = (c2w @ np.diag([1.0, -1.0, -1.0, 1.0]), cam)
        (root / "images").mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.full((_H, _W, 3), 40 * k, np.uint8)).save(root / "images" / name)
    if images_override is not None:
        images = images_override(images)
    points = [(1, [0.1, 0.2, 3.0], [255, 0, 10], 0.7, [(1, 0), (2, 0)]), (2, [-0.5, 0.3, 2.0], [1, 2, 3], 1.5, [])]
    _write_colmap(root / "sparse" / "0", cameras, images, points, binary)
    return expected


@pytest.mark.parametrize("binary", [False, True], ids=["text", "binary"])
def test_colmap_reader_and_loader_on_an_independent_writer(tmp_path, binary):
    expected = _fixture_capture(tmp_path, binary)
    model = colmap.read_model(tmp_path / "sparse" / "0")
    assert sorted(model.cameras) == [1, 2, 3, 4, 5, 6]
    for cid, name, w, h, params in _CAMERAS:
        cam = model.cameras[cid]
        assert (cam.model, cam.width, cam.height) == (name, w, h) and cam.params.tolist() == params
    assert model.images[1].point3D_ids.tolist() == [1, -1] and model.images[1].xys.tolist() == [[3.5, 4.5], [1, 2]]
    assert model.points.ids.tolist() == [1, 2] and model.points.rgb.tolist() == [[255, 0, 10], [1, 2, 3]]
    assert model.points.tracks[0].tolist() == [[1, 0], [2, 0]] and model.points.tracks[1].shape == (0, 2)
    assert model.points.error.tolist() == [0.7, 1.5]

    ds = load_colmap(tmp_path, "all", normalize="none", dtype=torch.float64)
    assert ds.format == "colmap" and len(ds) == 6 and (ds.height, ds.width) == (_H, _W)
    for k, name in enumerate(ds.file_names):
        c2w, cam = expected[name]
        np.testing.assert_allclose(ds.poses[k].numpy(), c2w, atol=1e-12)
        p = cam[4]
        fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if cam[1].startswith("SIMPLE") or cam[1] == "RADIAL" else p[:4]
        assert ds.intrinsics[k].tolist() == pytest.approx([fx, fy, cx, cy])
        assert ds.distortion[k].tolist() == pytest.approx(_EXPECTED_DIST[cam[0]])
        assert bool(ds.fisheye[k]) == (cam[1] == "OPENCV_FISHEYE")
    np.testing.assert_allclose(ds.points.numpy(), [[0.1, 0.2, 3.0], [-0.5, 0.3, 2.0]])
    # rays: a pinhole camera's ray through (u, v) projects back to (u, v); a distorted one's to the
    # undistorted position, which the OpenCV model distorts back onto (u, v)
    o, d = ds.rays(4)  # OPENCV
    c2w, cam = expected[ds.file_names[4]]
    fx, fy, cx, cy, k1, k2, p1, p2 = cam[4]
    cam_d = (d - o * 0) @ torch.from_numpy(c2w[:3, :3])  # OpenGL camera space
    x, y = (cam_d[:, 0] / -cam_d[:, 2]).numpy(), (-cam_d[:, 1] / -cam_d[:, 2]).numpy()
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    j, i = np.meshgrid(np.arange(_H), np.arange(_W), indexing="ij")
    np.testing.assert_allclose(fx * xd + cx, (i + 0.5).reshape(-1), atol=1e-6)
    np.testing.assert_allclose(fy * yd + cy, (j + 0.5).reshape(-1), atol=1e-6)


@pytest.mark.parametrize("binary", [False, True], ids=["text", "binary"])
def test_pycolmap_agrees_where_installed(tmp_path, binary):
    pycolmap = pytest.importorskip("pycolmap", reason="pycolmap (the optional extra nerfkern[colmap]) is not installed")
    expected = _fixture_capture(tmp_path, binary)
    ours = colmap.read_model(tmp_path / "sparse" / "0")
    rec = pycolmap.Reconstruction(str(tmp_path / "sparse" / "0"))
    assert sorted(rec.images) == sorted(ours.images) and sorted(rec.cameras) == sorted(ours.cameras)
    for iid, im in rec.images.items():
        cfw = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        np.testing.assert_allclose(np.asarray(cfw.matrix()), ours.images[iid].world_to_camera()[:3], atol=1e-9)
        assert im.name == ours.images[iid].name
    for cid, cam in rec.cameras.items():
        np.testing.assert_allclose(np.asarray(cam.params), ours.cameras[cid].params)
    assert len(expected) == len(rec.images) and sorted(rec.points3D) == ours.points.ids.tolist()
    for row, pid in enumerate(ours.points.ids.tolist()):
        np.testing.assert_allclose(np.asarray(rec.points3D[pid].xyz), ours.points.xyz[row])
        assert np.asarray(rec.points3D[pid].color).tolist() == ours.points.rgb[row].tolist()


def _error(tmp_path, exc, match, binary=False, **kw):
    expected_dir = tmp_path / ("b" if binary else "t")
    _fixture_capture(expected_dir, binary, **kw)
    with pytest.raises(exc, match=match):
        load_colmap(expected_dir, "all")


def test_cli_names_match_the_configuration():
    from nerfkern.nerf.config import DATA_FORMATS, NORMALIZATIONS
    from nerfkern.nerf.formats import FORMATS
    from nerfkern.nerf.formats import NORMALIZATIONS as LOADER_NORMALIZATIONS

    assert cli.FORMAT_NAMES == DATA_FORMATS == ("auto",) + FORMATS
    assert cli.NORMALIZE_NAMES == NORMALIZATIONS == LOADER_NORMALIZATIONS


def test_colmap_bad_input_names_the_file_and_the_entry(tmp_path):
    cams = [list(c) for c in _CAMERAS]
    cams[2][1] = "FANCY"
    with pytest.raises(ValueError, match=r"cameras\.txt: line 4 \(camera 3\): unknown camera model 'FANCY'"):
        _fixture_capture(tmp_path / "a", False, cameras=[tuple(c) for c in cams])
        colmap.read_model(tmp_path / "a" / "sparse" / "0")
    _error(tmp_path / "b", ValueError, r"cameras\.bin: camera 2: model FOV is not supported", binary=True,
           cameras=[_CAMERAS[0], (2, "FOV", _W, _H, [14.0, 14.0, 8.0, 6.0, 0.1])] + _CAMERAS[2:])

    def bad_q(images):
        iid, q, t, cid, name, p = images[1]
        images[1] = (iid, 1.5 * q, t, cid, name, p)
        return images

    _error(tmp_path / "c", ValueError, r"images\.txt: line 4 \(image 2\): the quaternion .* not a rotation",
           images_override=bad_q)
    _error(tmp_path / "c2", ValueError, r"images\.bin: image record 1 \(image 2\): the quaternion .* not a rotation",
           binary=True, images_override=bad_q)
    cams = [_CAMERAS[0], (2, "PINHOLE", _W + 2, _H, [14.0, 15.0, 7.5, 6.5])] + _CAMERAS[2:]
    _error(tmp_path / "d", ValueError, r"img_1\.png: image size 16x12 does not match its camera's 18x12 .*image 2 "
                                       r"\(img_1\.png\), camera 2", cameras=cams)
    root = tmp_path / "e"
    _fixture_capture(root, True)
    (root / "images" / "img_3.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"image 4 \(img_3\.png\).*img_3\.png not found"):
        load_colmap(root, "all")
    raw = (root / "sparse" / "0" / "images.bin").read_bytes()
    (root / "sparse" / "0" / "images.bin").write_bytes(raw[:-5])
    with pytest.raises(ValueError, match=r"images\.bin: image record 5 \(image 6\): file ends early"):
        load_colmap(root, "all")
    with pytest.raises(FileNotFoundError, match="no COLMAP sparse model"):
        load_colmap(tmp_path, "all")
    with pytest.raises(ValueError, match="no dataset found"):
        detect_format(tmp_path)


def test_nerfstudio_intrinsics_masks_and_bad_frames(tmp_path):
    for k in range(3):
        (tmp_path / "images").mkdir(exist_ok=True)
        Image.fromarray(np.full((_H, _W, 3), 50 * k, np.uint8)).save(tmp_path / "images" / f"f{k}.png")
    mask = np.zeros((_H, _W), np.uint8)
    mask[:, : _W // 2] = 255
    Image.fromarray(mask).save(tmp_path / "mask0.png")
    poses = [np.eye(4) for _ in range(3)]
    for k, p in enumerate(poses):
        p[:3, 3] = [k, 0, 4]
    meta = {"camera_model": "OPENCV_FISHEYE", "fl_x": 14.0, "fl_y": 15.0, "cx": 8.0, "cy": 6.0, "w": _W, "h": _H,
            "k1": 0.01, "k2": 0.0, "k3": 0.0, "k4": 0.001,
            "applied_transform": [[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0]],
            "frames": [{"file_path": f"images/f{k}.png", "transform_matrix": poses[k].tolist()} for k in range(3)]}
    meta["frames"][1]["mask_path"] = "mask0.png"
    meta["frames"][2].update({"fl_x": 20.0, "camera_model": "PINHOLE"})
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    assert detect_format(tmp_path) == "nerfstudio" == cli._detect_format(tmp_path)
    ds = load_nerfstudio(tmp_path, "all", normalize="none")
    assert ds.intrinsics[:, 0].tolist() == [14.0, 14.0, 20.0] and ds.intrinsics[2, 1] == 15.0
    assert ds.fisheye.tolist() == [True, True, False] and ds.distortion[2].abs().max() == 0
    assert ds.distortion[0, :4].tolist() == pytest.approx([0.01, 0.0, 0.0, 0.001])
    assert ds.masks is not None and ds.masks[1].mean() == pytest.approx(0.5) and ds.masks[0].min() == 1
    # the trainer leaves the masked-out pixels out (train split: frames 1 and 2; frame 0 is held out)
    from nerfkern.nerf.train import Trainer

    trainer = Trainer(tmp_path, make_config("tiny", steps=1, threads=1), out_dir=tmp_path / "runs", name="m",
                      log=_quiet)
    assert trainer.rays_o.shape[0] == 2 * _W * _H - _W * _H // 2
    # a fisheye camera is no pinhole even without distortion: its rays bend away from the pinhole's
    o, d = ds.rays(0)
    o_p, d_p = get_rays(_H, _W, (14.0, 15.0), ds.poses[0], 8.0, 6.0)
    assert float((d[:, :2] / -d[:, 2:] - d_p[:, :2] / -d_p[:, 2:]).abs().max()) > 1e-3
    # normalised: centred on the cameras, the largest camera coordinate 1
    dn = load_nerfstudio(tmp_path, "all")
    assert dn.poses[:, :3, 3].mean(0).abs().max() < 1e-6 and dn.poses[:, :3, 3].abs().max() == pytest.approx(1.0)
    for change, match in [
        (lambda m: m["frames"][1].update(transform_matrix=(np.diag([1.0, 2.0, 1.0, 1.0])).tolist()),
         r"transforms\.json: frames\[1\] \(images/f1\.png\): the rotation block of transform_matrix is not a rotation"),
        (lambda m: m["frames"][2].update(camera_model="EQUIDISTANT"), r"frames\[2\]: unknown camera_model"),
        (lambda m: m.pop("fl_x"), r"frames\[0\]: missing 'fl_x'"),
        (lambda m: m["frames"][1].update(file_path="images/nope.png"), r"frames\[1\].*nope\.png not found"),
        (lambda m: m.update(applied_transform=[[1, 0]]), "'applied_transform' must be a 3x4 array"),
    ]:
        bad = json.loads(json.dumps(meta))
        change(bad)
        (tmp_path / "transforms.json").write_text(json.dumps(bad))
        with pytest.raises((ValueError, FileNotFoundError), match=match):
            load_nerfstudio(tmp_path, "all")


# ----------------------------------------------------------------------------- exports of the built-in scene
@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    from nerfkern.nerf.scene import make_scene

    base = tmp_path_factory.mktemp("captures")
    blender = make_scene(base / "blender", n_train=16, n_val=1, n_test=2, size=32, supersample=2)
    out = {"blender": blender, "colmap_bin": export_colmap(blender, base / "colmap_bin", ext=".bin"),
           "colmap_txt": export_colmap(blender, base / "colmap_txt", ext=".txt"),
           "nerfstudio": export_nerfstudio(blender, base / "nerfstudio"),
           "distorted": make_distorted_scene(base / "distorted", n_train=16, n_val=1, n_test=2, size=32, supersample=2),
           "llff": make_forward_facing_scene(base / "llff", n_views=10, size=32, supersample=1)}
    # the article's mistake: COLMAP's OpenCV camera-to-world poses written into a transforms file unconverted
    wrong = export_nerfstudio(blender, base / "wrong")
    meta = json.loads((wrong / "transforms.json").read_text())
    for f in meta["frames"]:
        f["transform_matrix"] = opengl_to_opencv(np.array(f["transform_matrix"])).tolist()
    (wrong / "transforms.json").write_text(json.dumps(meta))
    out["wrong"] = wrong
    return out


def test_exports_give_the_blender_rays_and_images(captures):
    ref = {s: load_blender(captures["blender"], s) for s in ("train", "test")}
    for name, fmt in (("colmap_bin", "colmap"), ("colmap_txt", "colmap"), ("nerfstudio", "nerfstudio")):
        assert detect_format(captures[name]) == fmt == cli._detect_format(captures[name])
        for split in ("train", "test"):
            ds = load_dataset(captures[name], split, normalize="none")
            assert ds.format == fmt and len(ds) == len(ref[split])
            assert torch.equal(ds.images, ref[split].images)
            o, d = ds.rays()
            o_ref, d_ref = ref[split].rays()
            torch.testing.assert_close(o, o_ref, rtol=0, atol=1e-6)
            torch.testing.assert_close(d, d_ref, rtol=0, atol=1e-6)
    ds = load_colmap(captures["colmap_bin"], "train", normalize="none")
    box = np.array(scene_aabb(margin=0.05))
    pts = ds.points.numpy()
    assert len(pts) > 100 and np.all(pts >= box[:3] - 1e-6) and np.all(pts <= box[3:] + 1e-6)
    assert 0 < ds.near < 4.0 - 1.2 and ds.far > 4.0 + 0.5  # the points lie between the cameras' near and far sides


def test_normalisation_is_a_similarity_stored_and_reused(captures):
    """nerfstudio's auto-orient-and-centre over all the capture's cameras, applied to every split."""
    raw = load_colmap(captures["colmap_txt"], "all", normalize="none", dtype=torch.float64)
    ds = load_colmap(captures["colmap_txt"], "all", dtype=torch.float64)
    centres = ds.poses[:, :3, 3]
    assert centres.abs().max() == pytest.approx(1.0) and centres.mean(0).abs().max() < 1e-9
    up = ds.poses[:, :3, 1].mean(0)
    torch.testing.assert_close(up / up.norm(), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), atol=1e-9, rtol=0)
    t = torch.tensor(ds.transform, dtype=torch.float64).reshape(3, 4)
    s = float(torch.linalg.det(t[:, :3])) ** (1 / 3)
    o, d = ds.rays()
    o_raw, d_raw = raw.rays()
    torch.testing.assert_close(o, o_raw @ t[:, :3].T + t[:, 3], atol=1e-9, rtol=0)
    torch.testing.assert_close(d, d_raw @ (t[:, :3] / s).T, atol=1e-9, rtol=0)
    assert ds.near == pytest.approx(raw.near * s) and ds.far == pytest.approx(raw.far * s)
    test = load_colmap(captures["colmap_txt"], "test", transform=ds.transform, dtype=torch.float64)
    assert test.transform == ds.transform
    assert load_colmap(captures["colmap_txt"], "test").transform == pytest.approx(ds.transform)
    assert load_colmap(captures["colmap_txt"], "train").transform == pytest.approx(ds.transform)
    # a Blender dataset normalised the same way: the same similarity of its rays, bounds and box scaled
    b_raw = load_dataset(captures["blender"], "train", dtype=torch.float64)
    b = load_dataset(captures["blender"], "train", normalize="poses", dtype=torch.float64)
    assert b_raw.transform is None and b.transform == pytest.approx(ds.transform, abs=1e-9)
    tb = torch.tensor(b.transform, dtype=torch.float64).reshape(3, 4)
    torch.testing.assert_close(b.rays()[0], b_raw.rays()[0] @ tb[:, :3].T + tb[:, 3], atol=1e-9, rtol=0)
    assert (b.near, b.far) == pytest.approx((2.0 * s, 6.0 * s))
    with pytest.raises(ValueError, match="transform must be a similarity"):
        load_colmap(captures["colmap_txt"], "test", transform=[1, 0, 0, 0, 0, 2, 0, 0, 0, 0, 1, 0])


@pytest.fixture(scope="module")
def runs(captures, tmp_path_factory):
    """Trained runs: the built-in scene from its Blender files, from its distorted export and
    from the wrong-convention transforms file, all with the same settings."""
    out_dir = tmp_path_factory.mktemp("runs")
    res = {}
    for name, kw in (("blender", {}), ("distorted", dict(format="colmap", normalize="none")),
                     ("wrong", dict(normalize="none"))):
        box = None if name == "wrong" else scene_aabb()  # no box: nothing hides where the wrong rays go
        cfg = make_config("tiny", steps=200, threads=1, aabb=box, near=2.0, far=6.0, **kw)
        res[name] = train(captures[name], cfg, out_dir=out_dir, name=name, progress=False, log=_quiet)
    return res


def test_blender_and_colmap_export_train_alike(captures, tmp_path):
    """Same rays, same pixels, same order: the same training to the last bit, so the same PSNR."""
    psnr = {}
    for name in ("blender", "colmap_bin"):
        kw = {} if name == "blender" else dict(normalize="none")
        cfg = make_config("tiny", steps=20, threads=1, aabb=scene_aabb(), near=2.0, far=6.0, log_every=1, **kw)
        r = train(captures[name], cfg, out_dir=tmp_path, name=name, progress=False, log=_quiet)
        psnr[name] = (r.metrics["psnr_mean"], [h["loss"] for h in r.history])
    assert psnr["blender"][1] == pytest.approx(psnr["colmap_bin"][1], rel=1e-6)
    assert psnr["blender"][0] == pytest.approx(psnr["colmap_bin"][0], abs=1e-4)
    cfg = json.loads((tmp_path / "colmap_bin" / "config.json").read_text())
    assert cfg["data"]["format"] == "colmap"


def test_distorted_export_trains_like_the_undistorted_scene(runs):
    good, dist = runs["blender"].metrics["psnr_mean"], runs["distorted"].metrics["psnr_mean"]
    assert good > 14.0 and abs(dist - good) < 0.5, (good, dist)


def test_the_wrong_convention_fails_with_grey_images(runs, captures):
    """OpenCV poses read as OpenGL: every camera looks away from the scene, the views disagree,
    and the network settles on their average: flat, greyish images far below the right PSNR."""
    good, bad = runs["blender"], runs["wrong"]
    assert bad.metrics["psnr_mean"] < good.metrics["psnr_mean"] - 5.0, (good.metrics["psnr_mean"],
                                                                          bad.metrics["psnr_mean"])
    ds = load_dataset(captures["wrong"], "test", normalize="none")
    o, d = ds.rays(0)
    with torch.no_grad():
        pred = bad.model.render_rays_chunked(o, d, chunk=4096).rgb
    gt_std = float(ds.images[0].reshape(-1, 3).std(0).mean())
    assert float(pred.std(0).mean()) < 0.5 * gt_std, (float(pred.std(0).mean()), gt_std)


def test_metrics_report_rendering_speed(runs):
    m = runs["blender"].metrics
    assert m["fps"] > 0 and m["render_s"] > 0 and m["resolution"] == [32, 32]
    saved = json.loads((runs["blender"].run_dir / "metrics.json").read_text())
    assert saved["fps"] == m["fps"]


def test_eval_and_resume_reuse_the_stored_normalisation(captures, tmp_path):
    cfg = make_config("tiny", steps=6, threads=1)
    first = train(captures["colmap_txt"], cfg, out_dir=tmp_path, name="run", progress=False, log=_quiet, stop_at=3,
                  evaluate_after=False)
    stored = json.loads((first.run_dir / "config.json").read_text())["data"]
    assert stored["format"] == "colmap" and len(stored["transform"]) == 12 and stored["normalize"] == "auto"
    done = train(captures["colmap_txt"], cfg, out_dir=tmp_path, name="run", resume=True, progress=False, log=_quiet)
    assert json.loads((done.run_dir / "config.json").read_text())["data"]["transform"] == stored["transform"]
    again = evaluate_run(done.run_dir, captures["colmap_txt"], log=_quiet)
    assert again["psnr_mean"] == pytest.approx(done.metrics["psnr_mean"], abs=1e-6)
    assert (done.run_dir / "eval" / "metrics.json").is_file()


def test_llff_forward_facing_export_and_ndc(captures, tmp_path):
    root = captures["llff"]
    assert detect_format(root) == "llff" == cli._detect_format(root)
    ds = load_llff(root, "all", normalize="none", dtype=torch.float64)
    np.testing.assert_allclose(ds.poses.numpy(), forward_facing_cameras(10), atol=1e-12)
    bounds = np.load(root / "poses_bounds.npy")[:, 15:]
    assert ds.near == pytest.approx(0.9 * bounds.min()) and ds.far == pytest.approx(bounds.max())
    assert len(load_llff(root, "test")) == 2 and len(load_llff(root, "train")) == 8  # every 8th image held out
    # the "llff" normalisation: the average camera is the identity, the nearest bound 1 / 0.75
    dn = load_llff(root, "all", dtype=torch.float64)
    assert dn.poses[:, :3, 3].mean(0).abs().max() < 1e-9 and dn.near == pytest.approx(0.9 / 0.75)
    # NDC: a world point at z-depth t on a pixel's ray lands on that pixel's NDC ray, at
    # NDC t = 1 - near / z (0 at the near plane, -> 1 at infinity)
    dd = load_llff(root, "all", ndc=True, dtype=torch.float64)
    assert (dd.near, dd.far) == (0.0, 1.0)
    o, d = dn.rays(3)
    o_ndc, d_ndc = dd.rays(3)
    f, w, h = dn.focal, dn.width, dn.height
    for depth in (1.5, 3.0, 30.0):
        x = o + depth * d  # world points (the mean camera looks down -z)
        z = x[:, 2]
        proj = torch.stack([-f / (w / 2) * x[:, 0] / z, -f / (h / 2) * x[:, 1] / z, 1 + 2 / z], -1)
        t = (proj[:, 2] - o_ndc[:, 2]) / d_ndc[:, 2]
        torch.testing.assert_close(o_ndc + t[:, None] * d_ndc, proj, atol=1e-9, rtol=0)
        assert float(t.min()) > 0 and float(t.max()) < 1
    rc = cli.main(["train", "--data", str(root), "--ndc", "--preset", "tiny", "--steps", "3", "--threads", "1",
                   "--eval-views", "1", "--out", str(tmp_path), "--name", "ndc", "--no-progress"])
    assert rc == 0
    assert json.loads((tmp_path / "ndc" / "config.json").read_text())["data"]["ndc"] is True
    assert cli.main(["eval", "--run", str(tmp_path / "ndc"), "--data", str(root)]) == 0
    with pytest.raises(ValueError, match="ndc=True needs the 'llff' normalisation"):
        load_llff(root, ndc=True, normalize="poses")
    with pytest.raises(ValueError, match="ndc=True needs an LLFF"):
        load_dataset(captures["blender"], "train", ndc=True)


def test_llff_bad_input(tmp_path):
    (tmp_path / "images").mkdir()
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(tmp_path / "images" / "a.png")
    np.save(tmp_path / "poses_bounds.npy", np.zeros((1, 12)))
    with pytest.raises(ValueError, match=r"poses_bounds\.npy: expected an array of shape \[N, 17\]"):
        load_llff(tmp_path)
    np.save(tmp_path / "poses_bounds.npy", np.zeros((2, 17)))
    with pytest.raises(ValueError, match=r"2 poses but 1 images"):
        load_llff(tmp_path)
    row = np.concatenate([np.array([[0, 2, 0, 0, 4], [1, 0, 0, 0, 4], [0, 0, 1, 0, 5]], float).reshape(-1), [1, 2]])
    np.save(tmp_path / "poses_bounds.npy", row[None])
    with pytest.raises(ValueError, match=r"row 0 \(a\.png\): the rotation block of the pose is not a rotation"):
        load_llff(tmp_path, "all")


def test_unbounded_360_scene_is_deterministic_cached_and_exported(tmp_path):
    from nerfkern.nerf.scene360 import GROUND_Z, SKY_RADIUS, ensure_unbounded_scene, make_unbounded_scene

    kw = dict(n_train=6, n_val=1, n_test=1, size=24, supersample=1)
    a = make_unbounded_scene(tmp_path / "a", **kw)
    b = ensure_unbounded_scene(tmp_path / "b", **kw)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file()) and len(files) > 20
    assert all((a / f).read_bytes() == (b / f).read_bytes() for f in files)
    stamp = (b / "nerfkern_scene.json").stat().st_mtime_ns
    ensure_unbounded_scene(tmp_path / "b", **kw)  # current: nothing is rendered again
    assert (b / "nerfkern_scene.json").stat().st_mtime_ns == stamp
    ds = load_dataset(a, "train", load_depth=True)
    assert ds.aabb is None and bool(torch.isfinite(ds.depths).all()), "every pixel hits something"
    assert float(ds.alphas.min()) == 1.0
    cm = load_dataset(a, "train", format="colmap", normalize="none")
    assert torch.equal(cm.images, ds.images)
    torch.testing.assert_close(cm.rays()[1], ds.rays()[1], atol=1e-6, rtol=0)
    pts = cm.points.numpy()
    assert np.linalg.norm(pts, axis=1).max() < SKY_RADIUS and np.any(np.abs(pts[:, 2] - GROUND_Z) < 1e-6)
    # the views see the sky (blue above) and the ground (below)
    img = ds.images[0]
    assert float(img[0, :, 2].mean()) > float(img[0, :, 0].mean()) and float(img[-1].std()) > 0
