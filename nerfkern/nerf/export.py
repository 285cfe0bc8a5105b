"""The built-in scenes written in every supported format, so the loaders of real captures can be
tested (and demonstrated) without a download.

* :func:`export_colmap` - a Blender-format scene (the built-in one, :func:`~nerfkern.nerf.scene.make_scene`)
  as a COLMAP capture: ``images/{split}/r_{k}.png`` (the same files) and ``sparse/0/`` in
  COLMAP's text or binary format (OpenCV axes, world-to-camera quaternions, one ``PINHOLE``
  camera), with sparse points: surface points of the built-in scene seen by the training
  views, each with its colour and its track (the views that see it, unoccluded);
* :func:`export_nerfstudio` - the same scene as a nerfstudio ``transforms.json``
  (``camera_model`` ``OPENCV``, zero distortion, ``train/val/test_filenames``);
* :func:`make_distorted_scene` - the built-in scene rendered through OpenCV's
  radial-tangential distortion model (every sub-pixel ray cast from its distorted image
  position through the undistortion), written as COLMAP (``OPENCV`` camera) and
  nerfstudio captures;
* :func:`make_forward_facing_scene` - the built-in scene (on the ground, under the sky of
  :mod:`nerfkern.nerf.scene360`) seen from cameras on a small plane facing it, written as an
  LLFF capture (``poses_bounds.npy`` + ``images/``).

The unbounded 360-degree scene has its own module, :mod:`nerfkern.nerf.scene360`.

Every writer is deterministic (identical arguments, identical bytes).
"""

from __future__ import annotations

import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np
import torch
from PIL import Image as PILImage

from nerfkern._checks import check_int, check_real

from . import colmap as _colmap
from .colmap import model_from_cameras as colmap_model_from_cameras
from .cameras import focal_from_fov, get_rays, look_at
from .data import _read_json, distorted_rays, resolve_image_path
from .io import write_json
from .scene import CAMERA_ANGLE_X, scene_cameras
from .scene360 import _render_view as render_env
from .tracing import intersect_objects, render_analytic, render_view

__all__ = ["export_colmap", "export_nerfstudio", "make_distorted_scene", "make_forward_facing_scene",
           "colmap_model_from_cameras", "DEFAULT_DISTORTION"]

#: The distortion of :func:`make_distorted_scene`: OpenCV's ``k1, k2, p1, p2`` (barrel,
#: about 6 % at the image corner, with a small tangential part).
DEFAULT_DISTORTION: Tuple[float, float, float, float] = (-0.12, 0.03, 0.002, -0.0015)
_SPLITS = ("train", "val", "test")


def _blender_frames(src: Path):
    """``{split: (camera_angle_x, [(file Path, c2w [4, 4]), ...])}`` of a Blender-format folder."""
    out = {}
    for split in _SPLITS:
        p = src / f"transforms_{split}.json"
        if not p.is_file():
            continue
        meta = _read_json(p)
        frames = [(resolve_image_path(src, f["file_path"]), np.array(f["transform_matrix"], dtype=np.float64))
                  for f in meta["frames"]]
        out[split] = (float(meta["camera_angle_x"]), frames)
    if not out:
        raise FileNotFoundError(f"{src}: no transforms_{{train,val,test}}.json (expected a Blender-format scene)")
    return out


def _surface_points(poses: Sequence[np.ndarray], size: int, focal: float, stride: int, intrinsics=None,
                    distortion=None):
    """Points of the built-in scene seen by ``poses``: the hit of every ``stride``-th pixel
    centre, merged over views, with the views that see each point unoccluded (its track).

    Returns ``(xyz [P, 3], rgb [P, 3] uint8, tracks [P] of [(image index, uv)])``."""
    xyz, rgb = [], []
    for c2w in poses:
        o, d = get_rays(size, size, focal, torch.from_numpy(c2w))
        o, d = o.numpy().reshape(size, size, 3)[::stride, ::stride], d.numpy().reshape(size, size, 3)[::stride, ::stride]
        o, d = o.reshape(-1, 3), d.reshape(-1, 3)
        col, alpha, depth = render_analytic(o, d)
        hit = alpha > 0
        xyz.append(o[hit] + depth[hit, None] * d[hit])
        rgb.append(col[hit])
    xyz = np.concatenate(xyz)
    rgb = np.round(np.clip(np.concatenate(rgb), 0, 1) * 255).astype(np.uint8)
    # visibility: a point is seen by a view if it projects inside the image, in front, unoccluded
    tracks: List[List[Tuple[int, np.ndarray]]] = [[] for _ in range(len(xyz))]
    for k, c2w in enumerate(poses):
        rel = xyz - c2w[:3, 3]
        cam = rel @ c2w[:3, :3]  # OpenGL camera coordinates
        z = -cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = size / 2.0 + focal * cam[:, 0] / z
            v = size / 2.0 - focal * cam[:, 1] / z
        inside = (z > 1e-6) & (u >= 0) & (u < size) & (v >= 0) & (v < size)
        idx = np.nonzero(inside)[0]
        if len(idx) == 0:
            continue
        dirs = rel[idx]
        t = intersect_objects(np.broadcast_to(c2w[:3, 3], dirs.shape).copy(), dirs).min(axis=1)
        seen = idx[t > 1.0 - 1e-6]
        for p in seen:
            tracks[p].append((k, np.array([u[p], v[p]])))
    return xyz, rgb, tracks


def _copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)


def export_colmap(src, out_dir, *, ext: str = ".bin", point_stride: int = 4) -> Path:
    """Write the Blender-format built-in scene at ``src`` as a COLMAP capture in ``out_dir``::

        images/{train,val,test}/r_{k}.png      the same image files
        sparse/0/cameras.{bin|txt}             one PINHOLE camera (fx = fy, cx = W/2, cy = H/2)
        sparse/0/images.{bin|txt}              world-to-camera (OpenCV axes), names as above
        sparse/0/points3D.{bin|txt}            surface points with colours and tracks

    The points are the scene hits of every ``point_stride``-th pixel of the training views
    (the analytic tracer of :mod:`nerfkern.nerf.tracing`), each tracked in the views that see
    it unoccluded. The split folders make :func:`nerfkern.nerf.formats.load_colmap` take the
    same splits as the Blender files. Returns ``Path(out_dir)``.
    """
    src, out = Path(src), Path(out_dir)
    point_stride = check_int("point_stride", point_stride, ge=1)
    frames = _blender_frames(src)
    names, poses, size, focal = [], [], None, None
    for split, (angle, fl) in frames.items():
        for k, (path, c2w) in enumerate(fl):
            with PILImage.open(path) as im:
                w, h = im.size
            if size is None:
                size, focal = (w, h), focal_from_fov(w, angle)
            elif (w, h) != size:
                raise ValueError(f"{path}: image size {w}x{h} differs from {size[0]}x{size[1]}")
            name = f"{split}/{path.name}"
            _copy(path, out / "images" / name)
            names.append(name)
            poses.append(c2w)
    train_poses = [c for n, c in zip(names, poses) if n.startswith("train/")]
    if size[0] != size[1]:
        raise ValueError(f"{src}: export_colmap expects the square images of the built-in scene")
    pts = _surface_points(train_poses, size[0], focal, point_stride)
    # the tracks index the training views; map them onto the order of `names`
    train_index = [k for k, n in enumerate(names) if n.startswith("train/")]
    pts = (pts[0], pts[1], [[(train_index[k], uv) for k, uv in tr] for tr in pts[2]])
    model = colmap_model_from_cameras(names, poses, size[0], size[1], [focal, focal, size[0] / 2.0, size[1] / 2.0],
                                      "PINHOLE", pts)
    _colmap.write_model(model, out / "sparse" / "0", ext)
    return out


def _ns_meta(names, poses, width, height, fx, fy, cx, cy, dist=(0.0, 0.0, 0.0, 0.0)) -> dict:
    k1, k2, p1, p2 = dist
    meta = {"camera_model": "OPENCV", "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": width, "h": height,
            "k1": k1, "k2": k2, "p1": p1, "p2": p2,
            "frames": [{"file_path": n, "transform_matrix": [[float(v) for v in row] for row in c]}
                       for n, c in zip(names, poses)]}
    for split in _SPLITS:
        meta[f"{split}_filenames"] = [n for n in names if n.split("/")[1] == split]
    return meta


def export_nerfstudio(src, out_dir) -> Path:
    """Write the Blender-format scene at ``src`` as a nerfstudio capture in ``out_dir``:
    ``images/{split}/r_{k}.png`` and ``transforms.json`` (shared ``OPENCV`` intrinsics with zero
    distortion, OpenGL camera-to-world ``transform_matrix`` per frame, ``train_filenames``,
    ``val_filenames``, ``test_filenames``). Returns ``Path(out_dir)``."""
    src, out = Path(src), Path(out_dir)
    frames = _blender_frames(src)
    names, poses, size, focal = [], [], None, None
    for split, (angle, fl) in frames.items():
        for path, c2w in fl:
            with PILImage.open(path) as im:
                w, h = im.size
            if size is None:
                size, focal = (w, h), focal_from_fov(w, angle)
            name = f"images/{split}/{path.name}"
            _copy(path, out / name)
            names.append(name)
            poses.append(c2w)
    write_json(out / "transforms.json", _ns_meta(names, poses, size[0], size[1], focal, focal, size[0] / 2.0,
                                                  size[1] / 2.0), indent=2)
    return out


def _to_uint8(x: np.ndarray) -> np.ndarray:
    return np.round(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def _render_distorted(c2w: np.ndarray, size: int, focal: float, dist: np.ndarray, supersample: int):
    """RGBA of one view through the distortion: sub-ray ``(a, b)`` of pixel ``(i, j)`` starts at
    the distorted image point ``(i + (a + 0.5) / s, j + (b + 0.5) / s)``."""
    s = supersample
    pose = torch.from_numpy(c2w)
    cols, hits = [], []
    for b in range(s):
        for a in range(s):
            off_x, off_y = (a + 0.5) / s - 0.5, (b + 0.5) / s - 0.5
            o, d = distorted_rays(size, size, (focal, focal, size / 2.0 - off_x, size / 2.0 - off_y),
                                  torch.from_numpy(dist), pose)
            rgb, alpha, _ = render_analytic(o.numpy(), d.numpy())
            cols.append(rgb)
            hits.append(alpha)
    rgb, hit = np.stack(cols), np.stack(hits)
    n_hit = hit.sum(axis=0)
    mean = (rgb * hit[..., None]).sum(axis=0) / np.maximum(n_hit, 1)[..., None]
    alpha = n_hit / float(s * s)
    rgba = np.concatenate([_to_uint8(mean.reshape(size, size, 3)), _to_uint8(alpha.reshape(size, size))[..., None]],
                          axis=-1)
    rgba[rgba[..., 3] == 0] = 0
    return rgba


def make_distorted_scene(out_dir, n_train: int = 100, n_val: int = 10, n_test: int = 20, size: int = 100,
                         seed: int = 0, supersample: int = 3, distortion: Sequence[float] = DEFAULT_DISTORTION,
                         workers: Optional[int] = None) -> Path:
    """The built-in scene (cameras of :func:`~nerfkern.nerf.scene.scene_cameras`) rendered
    through OpenCV's radial-tangential distortion ``distortion = (k1, k2, p1, p2)`` and written
    as a COLMAP capture (``sparse/0/*.txt`` with one ``OPENCV`` camera, no points) and a
    nerfstudio ``transforms.json`` (``camera_model`` ``OPENCV``) over the same
    ``images/{split}/r_{k}.png`` (RGBA). Returns ``Path(out_dir)``."""
    out = Path(out_dir)
    size = check_int("size", size, ge=1)
    supersample = check_int("supersample", supersample, ge=1)
    dist4 = [check_real(f"distortion[{k}]", v, finite=True) for k, v in enumerate(distortion)]
    if len(dist4) != 4:
        raise ValueError(f"distortion must be (k1, k2, p1, p2), got {len(dist4)} values")
    dist8 = np.array(dist4 + [0.0] * 4)
    workers = min(2, os.cpu_count() or 1) if workers is None else check_int("workers", workers, ge=1)
    cams = scene_cameras(n_train, n_val, n_test, seed)
    focal = focal_from_fov(size, CAMERA_ANGLE_X)
    names, poses = [], []
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for split, ps in cams.items():
            (out / "images" / split).mkdir(parents=True, exist_ok=True)
            for k, rgba in enumerate(pool.map(lambda c: _render_distorted(c, size, focal, dist8, supersample), ps)):
                PILImage.fromarray(rgba).save(out / "images" / split / f"r_{k}.png", format="PNG")
                names.append(f"{split}/r_{k}.png")
                poses.append(ps[k])
    k1, k2, p1, p2 = dist4
    model = colmap_model_from_cameras(names, poses, size, size, [focal, focal, size / 2.0, size / 2.0, k1, k2, p1, p2],
                                      "OPENCV")
    _colmap.write_model(model, out / "sparse" / "0", ".txt")
    write_json(out / "transforms.json", _ns_meta([f"images/{n}" for n in names], poses, size, size, focal, focal,
                                                  size / 2.0, size / 2.0, dist4), indent=2)
    return out


def forward_facing_cameras(n: int = 20, distance: float = 4.0, spread: Tuple[float, float] = (1.0, 0.6),
                           seed: int = 0) -> np.ndarray:
    """``[n, 4, 4]`` OpenGL camera-to-world poses on a small plane facing the built-in scene, as
    LLFF captures are: centres on a jittered grid ``spread`` wide (x) and high (z) at
    ``y = -distance`` (around height 0.5), all with the same orientation, looking along +y
    (world +z up)."""
    n = check_int("n", n, ge=1)
    rng = np.random.default_rng(check_int("seed", seed, ge=0))
    cols = int(np.ceil(np.sqrt(n * spread[0] / spread[1])))
    rows = int(np.ceil(n / cols))
    base = look_at([0.0, -distance, 0.5], target=[0.0, 0.0, 0.5])
    out = []
    for k in range(n):
        r, c = divmod(k, cols)
        x = (c + 0.5) / cols - 0.5 + rng.uniform(-0.15, 0.15) / cols
        z = (r + 0.5) / rows - 0.5 + rng.uniform(-0.15, 0.15) / rows
        p = base.copy()
        p[:3, 3] = [x * spread[0], -distance, 0.5 + z * spread[1]]
        out.append(p)
    return np.stack(out)


def make_forward_facing_scene(out_dir, n_views: int = 20, size: int = 64, supersample: int = 2,
                              seed: int = 0, workers: Optional[int] = None, environment: bool = True) -> Path:
    """The built-in scene seen from :func:`forward_facing_cameras`, written as an LLFF capture::

        images/img_{k:03d}.png     RGB
        poses_bounds.npy           [n_views, 17] float64

    With ``environment`` (default) the objects stand on the ground plane under the sky of
    :mod:`nerfkern.nerf.scene360`, so every pixel sees something, as in a real capture;
    otherwise they are composited on white.

    Each row of ``poses_bounds.npy`` is the ``[3, 5]`` matrix ``[down, right, backward, centre,
    (height, width, focal)]`` flattened row-major, then the view's near and far z-depths (the
    smallest and largest depth it sees, times 0.9 and 1.1). Every 8th image (from the first)
    is the test split of :func:`nerfkern.nerf.formats.load_llff`. Returns ``Path(out_dir)``."""
    out = Path(out_dir)
    size = check_int("size", size, ge=1)
    supersample = check_int("supersample", supersample, ge=1)
    workers = min(2, os.cpu_count() or 1) if workers is None else check_int("workers", workers, ge=1)
    poses = forward_facing_cameras(n_views, seed=seed)
    focal = focal_from_fov(size, CAMERA_ANGLE_X * 1.3)
    (out / "images").mkdir(parents=True, exist_ok=True)
    rows = []
    if environment:
        def render(c):
            rgb, depth = render_env(c, size, focal, supersample)
            return rgb, np.ones(depth.shape), depth
    else:
        def render(c):
            return render_view(c, size, size, focal, supersample)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for k, (rgb, alpha, depth) in enumerate(pool.map(render, poses)):
            img = rgb * alpha[..., None] + (1.0 - alpha[..., None])
            PILImage.fromarray(_to_uint8(img)).save(out / "images" / f"img_{k:03d}.png", format="PNG")
            fin = depth[np.isfinite(depth)]
            near = 0.9 * float(fin.min()) if len(fin) else 1.0
            far = 1.1 * float(fin.max()) if len(fin) else 10.0
            c2w = poses[k]
            m = np.stack([-c2w[:3, 1], c2w[:3, 0], c2w[:3, 2], c2w[:3, 3], [size, size, focal]], axis=1)
            rows.append(np.concatenate([m.reshape(-1), [near, far]]))
    np.save(out / "poses_bounds.npy", np.stack(rows))
    return out
