"""The built-in unbounded 360-degree scene: the objects of :mod:`nerfkern.nerf.shapes` on a ground
plane that reaches the horizon, under a textured sky, seen from a ring of cameras looking
inward (like the Mip-NeRF 360 captures). Analytic ray tracing, deterministic, numpy float64.

* **Ground**: the plane ``z =`` :data:`GROUND_Z` (the objects' lowest point), a two-tone
  checker of cell 0.4 that fades into its mean colour between radius 4 and 12 (so the far
  ground does not alias), lit like the objects (:data:`~nerfkern.nerf.tracing.LIGHT_DIR`,
  hard shadows of the objects).
* **Sky**: a sphere of radius :data:`SKY_RADIUS` around the origin, unlit, its colour a function
  of the direction from the origin: a horizon-to-zenith gradient with azimuthal bands and a
  few soft "clouds". It is far but at a finite distance, so it keeps a finite depth.
* Every ray from a camera inside the sky sphere and above the ground hits something: there
  is no background and alpha is 1 everywhere.

:func:`make_unbounded_scene` writes the views in the Blender format (RGB PNGs, no
transparency, depth maps) and as a COLMAP capture (``images/``, ``sparse/0`` in binary with
the surface points of the objects and the ground that the training views see). The JSON
records ``near``/``far`` (0.05 and ``SKY_RADIUS * 1.5``) and no ``aabb``.

``appearance=s > 0`` gives the training and validation views a per-image exposure and white
balance, as a handheld capture's auto-exposure gives them (:func:`appearance_factors`): the
linear colour of view ``k`` is multiplied by ``exp(s z_k) exp(0.3 s w_k)`` (one exposure
factor, three white-balance factors; ``z_k``, ``w_k`` standard normal, drawn from ``seed``)
and clipped to ``[0, 1]``. The test views keep the scene's own colours, so a test score
measures the shared scene, not a guess of each test view's exposure.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Dict

import numpy as np
import torch
from PIL import Image

from nerfkern._checks import check_int

from . import colmap as _colmap
from .cameras import focal_from_fov, get_rays, look_at
from .io import write_json
from .shapes import dot_rows
from .tracing import LIGHT_DIR, _all_t, _shade

__all__ = ["GROUND_Z", "SKY_RADIUS", "CAMERA_ANGLE_X_360", "render_unbounded", "unbounded_cameras",
           "make_unbounded_scene", "ensure_unbounded_scene", "unbounded_scene_is_current", "appearance_factors"]

#: Height of the ground plane (the lowest point of the objects).
GROUND_Z: float = -0.79
#: Radius of the sky sphere around the origin.
SKY_RADIUS: float = 40.0
#: Horizontal field of view of the ring cameras (radians).
CAMERA_ANGLE_X_360: float = 1.0
_RING_RADIUS = 3.2
_AMBIENT, _DIFFUSE = 0.3, 0.7
_GROUND_A, _GROUND_B = np.array([0.42, 0.5, 0.33]), np.array([0.62, 0.6, 0.5])
_MARKER = "nerfkern_scene.json"
_VERSION = 1


def _ground_albedo(p: np.ndarray) -> np.ndarray:
    cell = 0.4
    parity = (np.floor(p[:, 0] / cell) + np.floor(p[:, 1] / cell)).astype(np.int64) % 2 == 0
    check = np.where(parity[:, None], _GROUND_A, _GROUND_B)
    r = np.hypot(p[:, 0], p[:, 1])
    fade = np.clip((r - 4.0) / 8.0, 0.0, 1.0)
    fade = fade * fade * (3 - 2 * fade)
    return check * (1 - fade[:, None]) + 0.5 * (_GROUND_A + _GROUND_B) * fade[:, None]


def _sky_colour(u: np.ndarray) -> np.ndarray:
    """Colour of the sky in unit direction ``u [M, 3]`` (from the origin)."""
    elev = np.clip(u[:, 2], -1.0, 1.0)
    az = np.arctan2(u[:, 1], u[:, 0])
    h = np.clip(elev, 0.0, 1.0) ** 0.5
    horizon, zenith = np.array([0.88, 0.9, 0.93]), np.array([0.3, 0.5, 0.88])
    col = horizon * (1 - h[:, None]) + zenith * h[:, None]
    bands = 0.06 * np.cos(6.0 * az) * (1 - h)
    clouds = np.clip(np.sin(3.0 * az + 1.3) * np.sin(11.0 * elev + 0.5) - 0.35, 0.0, None) * 0.5
    col = col + bands[:, None] * np.array([1.0, 0.6, 0.2]) + clouds[:, None]
    return np.clip(col, 0.0, 1.0)


def render_unbounded(o: np.ndarray, d: np.ndarray):
    """Trace rays ``o, d [M, 3]`` (numpy float64) through the unbounded scene.

    Returns ``(rgb [M, 3], t [M])``: the colour and the ray parameter of the first hit
    (objects, ground or sky; ``inf`` only for rays that leave the sky sphere from outside)."""
    t_obj = _all_t(o, d)
    obj = np.argmin(t_obj, axis=1)
    t = t_obj[np.arange(len(o)), obj]
    obj = np.where(np.isfinite(t), obj, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_g = (GROUND_Z - o[:, 2]) / d[:, 2]
    t_g = np.where((d[:, 2] != 0) & (t_g > 1e-9), t_g, np.inf)
    p_g = o + np.where(np.isfinite(t_g), t_g, 0.0)[:, None] * d
    t_g = np.where(dot_rows(p_g, p_g) < SKY_RADIUS ** 2, t_g, np.inf)
    a, b, c = dot_rows(d, d), dot_rows(o, d), dot_rows(o, o) - SKY_RADIUS ** 2
    disc = b * b - a * c
    t_s = np.where(disc >= 0, (-b + np.sqrt(np.maximum(disc, 0.0))) / a, np.inf)
    t_s = np.where(t_s > 1e-9, t_s, np.inf)
    kind = np.where(obj >= 0, 0, 2)  # 0 object, 1 ground, 2 sky
    ground = t_g < np.minimum(t, t_s)
    kind = np.where(ground, 1, np.where((obj >= 0) & (t <= t_s), 0, 2))
    t_final = np.where(kind == 0, t, np.where(kind == 1, t_g, t_s))
    rgb = np.zeros((len(o), 3))
    sel = kind == 0
    if np.any(sel):
        rgb[sel] = _shade(o[sel], d[sel], t[sel], obj[sel])
    sel = np.nonzero(kind == 1)[0]
    if len(sel):
        p = o[sel] + t_g[sel, None] * d[sel]
        lit = np.full(len(sel), LIGHT_DIR[2] > 0)
        so = p + 1e-6 * np.array([0.0, 0.0, 1.0])
        blocked = np.isfinite(_all_t(so, np.ascontiguousarray(np.broadcast_to(LIGHT_DIR, so.shape))).min(axis=1))
        lit &= ~blocked
        shade = _AMBIENT + _DIFFUSE * max(float(LIGHT_DIR[2]), 0.0) * lit
        rgb[sel] = np.clip(_ground_albedo(p) * shade[:, None], 0.0, 1.0)
    sel = np.nonzero(kind == 2)[0]
    if len(sel):
        p = o[sel] + t_s[sel, None] * d[sel]
        rgb[sel] = _sky_colour(p / np.linalg.norm(p, axis=1, keepdims=True))
    return rgb, np.where(np.isfinite(t_final), t_final, np.inf)


def unbounded_cameras(n_train: int = 60, n_val: int = 5, n_test: int = 10, seed: int = 0) -> Dict[str, np.ndarray]:
    """Deterministic ring cameras: training views evenly spaced in azimuth around the origin at
    radius 3.2, heights alternating between -0.25 and 0.45, looking at ``(0, 0, -0.3)``;
    val/test views at azimuths between them (seeded jitter) and heights drawn in that range.
    Returns ``{"train", "val", "test"}`` ``[n, 4, 4]`` OpenGL camera-to-world matrices."""
    counts = [check_int(name, v, ge=1) for name, v in (("n_train", n_train), ("n_val", n_val), ("n_test", n_test))]
    rng = np.random.default_rng(check_int("seed", seed, ge=0))
    phi0 = rng.uniform(0, 2 * math.pi)
    target = np.array([0.0, 0.0, -0.3])
    out = {}
    n = counts[0]
    az = phi0 + 2 * math.pi * np.arange(n) / n
    heights = np.where(np.arange(n) % 2 == 0, -0.25, 0.45)
    out["train"] = np.stack([look_at([_RING_RADIUS * math.cos(a), _RING_RADIUS * math.sin(a), z], target)
                             for a, z in zip(az, heights)])
    for split, m in (("val", counts[1]), ("test", counts[2])):
        a = phi0 + 2 * math.pi * (rng.integers(0, n, size=m) + rng.uniform(0.3, 0.7, size=m)) / n
        z = rng.uniform(-0.25, 0.45, size=m)
        out[split] = np.stack([look_at([_RING_RADIUS * math.cos(x), _RING_RADIUS * math.sin(x), h], target)
                               for x, h in zip(a, z)])
    return out


def _render_view(c2w: np.ndarray, size: int, focal: float, supersample: int):
    s = supersample
    pose = torch.from_numpy(c2w)
    cols, ts = [], []
    for b in range(s):
        for a in range(s):
            off_x, off_y = (a + 0.5) / s - 0.5, (b + 0.5) / s - 0.5
            o, d = get_rays(size, size, focal, pose, cx=size / 2.0 - off_x, cy=size / 2.0 - off_y)
            rgb, t = render_unbounded(o.numpy(), d.numpy())
            cols.append(rgb)
            ts.append(t)
    rgb = np.mean(cols, axis=0).reshape(size, size, 3)
    depth = np.mean(ts, axis=0).reshape(size, size)
    return rgb, depth


def _params(**kw) -> dict:
    if not kw.get("appearance"):  # the scenes written before the option existed stay current
        kw.pop("appearance", None)
    return dict(kw)


def appearance_factors(n: int, strength: float, seed: int = 0) -> np.ndarray:
    """``[n, 3]`` per-view colour factors: view ``k``'s exposure ``exp(s z_k)`` times its white
    balance ``exp(0.3 s w_k)`` per channel (``z``, ``w`` standard normal from ``seed``; all ones
    for ``strength == 0``)."""
    strength = float(strength)
    if not (math.isfinite(strength) and strength >= 0):
        raise ValueError(f"appearance must be a finite number >= 0, got {strength!r}")
    rng = np.random.default_rng([seed, 360])
    z, w = rng.standard_normal(n), rng.standard_normal((n, 3))
    return np.exp(strength * z)[:, None] * np.exp(0.3 * strength * w)


def make_unbounded_scene(out_dir, n_train: int = 60, n_val: int = 5, n_test: int = 10, size: int = 64,
                         seed: int = 0, supersample: int = 2, point_stride: int = 4, workers: int | None = None,
                         appearance: float = 0.0) -> Path:
    """Render the unbounded scene and write it (deterministic: identical arguments, identical
    bytes) under ``out_dir``::

        transforms_{train,val,test}.json, {split}/r_{k}.png, {split}/r_{k}_depth.npy   Blender format
        images/{split}/r_{k}.png                                                       the same images
        sparse/0/{cameras,images,points3D}.bin                                         COLMAP (PINHOLE)
        nerfkern_scene.json                                                            marker, last

    ``point_stride``: every that-many-th pixel of the training views gives a sparse point
    (objects and ground; the sky gives none, as in real captures). ``appearance``: the strength
    of the training and validation views' per-image exposure and white balance (module
    docstring; 0: none), whose factors go to ``appearance.json``. Returns ``Path(out_dir)``.
    Use :func:`ensure_unbounded_scene` to regenerate only when the parameters change."""
    n_train, n_val, n_test = (check_int(k, v, ge=1) for k, v in (("n_train", n_train), ("n_val", n_val),
                                                                  ("n_test", n_test)))
    size = check_int("size", size, ge=1)
    supersample = check_int("supersample", supersample, ge=1)
    point_stride = check_int("point_stride", point_stride, ge=1)
    workers = min(2, os.cpu_count() or 1) if workers is None else check_int("workers", workers, ge=1)
    if isinstance(appearance, bool) or not isinstance(appearance, (int, float)):
        raise TypeError(f"appearance must be a number, got {type(appearance).__name__}")
    factors = {"train": appearance_factors(n_train, appearance, seed),
               "val": appearance_factors(n_val, appearance, seed + 1), "test": np.ones((n_test, 3))}
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    marker = root / _MARKER
    if marker.exists():
        marker.unlink()
    cams = unbounded_cameras(n_train, n_val, n_test, seed)
    focal = focal_from_fov(size, CAMERA_ANGLE_X_360)
    names, poses = [], []
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for split, ps in cams.items():
            (root / split).mkdir(exist_ok=True)
            (root / "images" / split).mkdir(parents=True, exist_ok=True)
            frames = []
            for k, (rgb, depth) in enumerate(pool.map(lambda c: _render_view(c, size, focal, supersample), ps)):
                rgb = rgb * factors[split][k] if appearance else rgb
                img = Image.fromarray(np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8))
                img.save(root / split / f"r_{k}.png", format="PNG")
                img.save(root / "images" / split / f"r_{k}.png", format="PNG")
                np.save(root / split / f"r_{k}_depth.npy", depth.astype(np.float32))
                frames.append({"file_path": f"./{split}/r_{k}", "rotation": 0.0,
                               "transform_matrix": [[float(v) for v in row] for row in ps[k]]})
                names.append(f"{split}/r_{k}.png")
                poses.append(ps[k])
            write_json(root / f"transforms_{split}.json", {"camera_angle_x": CAMERA_ANGLE_X_360, "near": 0.05,
                                                           "far": 1.5 * SKY_RADIUS, "frames": frames}, indent=4)
    # sparse points: objects and ground seen by the training views (every point_stride-th pixel)
    xyz, rgb, tracks = [], [], []
    train_idx = [k for k, n in enumerate(names) if n.startswith("train/")]
    for k in train_idx:
        o, d = get_rays(size, size, focal, torch.from_numpy(poses[k]))
        o = o.numpy().reshape(size, size, 3)[::point_stride, ::point_stride].reshape(-1, 3)
        d = d.numpy().reshape(size, size, 3)[::point_stride, ::point_stride].reshape(-1, 3)
        col, t = render_unbounded(o, d)
        p = o + t[:, None] * d
        keep = np.linalg.norm(p, axis=1) < 0.99 * SKY_RADIUS
        for q, c in zip(p[keep], col[keep]):
            xyz.append(q)
            rgb.append(c)
            tracks.append([(k, _project(poses[k], q, size, focal))])
    pts = (np.array(xyz).reshape(-1, 3), np.round(np.clip(np.array(rgb).reshape(-1, 3), 0, 1) * 255).astype(np.uint8),
           tracks)
    model = _colmap.model_from_cameras(names, poses, size, size, [focal, focal, size / 2.0, size / 2.0], "PINHOLE", pts)
    _colmap.write_model(model, root / "sparse" / "0", ".bin")
    if appearance:
        write_json(root / "appearance.json", {"strength": float(appearance),
                                              "factors": {k: v.tolist() for k, v in factors.items()}}, indent=1)
    write_json(marker, {"generator": "nerfkern.nerf.scene360", "version": _VERSION,
                        "params": _params(n_train=n_train, n_val=n_val, n_test=n_test, size=size, seed=seed,
                                          supersample=supersample, point_stride=point_stride,
                                          appearance=appearance)},
               indent=4, sort_keys=True)
    return root


def _project(c2w: np.ndarray, p: np.ndarray, size: int, focal: float) -> np.ndarray:
    cam = (p - c2w[:3, 3]) @ c2w[:3, :3]
    return np.array([size / 2.0 + focal * cam[0] / -cam[2], size / 2.0 - focal * cam[1] / -cam[2]])


def unbounded_scene_is_current(out_dir, **params) -> bool:
    """Whether ``out_dir`` holds the unbounded scene of these parameters (those of
    :func:`make_unbounded_scene`, defaults filled in; ``workers`` excluded) and this module's version."""
    import inspect
    import json

    sig = inspect.signature(make_unbounded_scene)
    full = {k: v.default for k, v in sig.parameters.items() if k not in ("out_dir", "workers")}
    full.update({k: v for k, v in params.items() if k != "workers"})
    full = _params(**full)
    marker = Path(out_dir) / _MARKER
    try:
        info = json.loads(marker.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        info = None
    return info == {"generator": "nerfkern.nerf.scene360", "version": _VERSION, "params": full}


def ensure_unbounded_scene(out_dir, **params) -> Path:
    """``Path(out_dir)``, rendering the unbounded scene there first unless
    :func:`unbounded_scene_is_current`."""
    root = Path(out_dir)
    if unbounded_scene_is_current(root, **params):
        return root
    return make_unbounded_scene(root, **params)
