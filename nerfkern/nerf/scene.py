"""A built-in procedural test scene, rendered analytically, written in the Blender format.

The demo needs no download: :func:`make_scene` ray-traces a small fixed scene with a
vectorised numpy ray tracer and writes it exactly like the Blender synthetic datasets
(``transforms_{train,val,test}.json`` plus RGBA PNGs under ``train/``, ``val/``,
``test/``), so :func:`nerfkern.nerf.data.load_blender` reads it like a real dataset.

The scene (world z is up, everything inside the cube ``|x|, |y|, |z| <= 1.2``):

============  ========  =====================================================
name          shape     material
============  ========  =====================================================
``sphere``    sphere    glossy red, Blinn-Phong specular highlight (view-dependent)
``checker``   box       yellow/blue 3-D checker in the box's own (yawed) frame,
                        cell 0.132 (7 x 5 x 9 cells across the faces): high frequency
``cylinder``  cylinder  matte green, vertical axis, capped
``ball``      sphere    matte orange, small, partly hidden behind the box
============  ========  =====================================================

(exact parameters: :func:`describe_scene`).  From most views some object partly
occludes another, and the box and the ball receive hard shadows.

Shading: ``albedo * (ambient + diffuse * max(0, n.l) * lit) + ks * max(0, n.h)^p * lit``
with a fixed directional light ``l`` (:data:`LIGHT_DIR`), ``h = normalize(l + v)``,
``v`` the unit direction towards the camera, ``lit`` a hard shadow term from a shadow
ray, and the result clipped to ``[0, 1]``.  Only the specular term depends on the view.

Cameras (:func:`scene_cameras`) sit on the upper hemisphere at radius
:data:`CAMERA_RADIUS` = 4 looking at the origin (OpenGL convention, world +z up), with
``camera_angle_x`` = :data:`CAMERA_ANGLE_X`; so the Blender bounds ``near=2, far=6``
contain all content.  Training views follow a Fibonacci spiral (uniform coverage);
val/test views are drawn from a seeded RNG and kept at least 3 degrees away from every
training view and from each other.

Pixel values: each pixel averages ``supersample x supersample`` sub-pixel rays on a
regular grid (sub-ray ``a`` at ``i + (a + 0.5) / supersample``; for odd ``supersample``
the middle sub-ray is the pixel centre).  Stored (straight, non-premultiplied) RGB is the
mean colour of the sub-rays that hit, alpha is the fraction that hit, so compositing on
white ``rgb * a + (1 - a)`` gives the average of the sub-ray colours over a white
background.  Pixels nothing covers have RGBA ``(0, 0, 0, 0)``.  Depth maps
(``r_{k}_depth.npy``, float32 ``[H, W]``) hold the mean **z-depth** (``t`` along the
un-normalised :func:`~nerfkern.nerf.cameras.get_rays` directions) of the sub-rays that
hit, and ``inf`` where none does.
"""

from __future__ import annotations

import json
import math
import numbers
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np
import torch
from PIL import Image

from nerfkern import _checks as V

from .cameras import BLENDER_FAR, BLENDER_NEAR, focal_from_fov, get_rays, look_at

__all__ = [
    "CAMERA_ANGLE_X",
    "CAMERA_RADIUS",
    "LIGHT_DIR",
    "OBJECT_NAMES",
    "SCENE_VERSION",
    "make_scene",
    "ensure_scene",
    "render_analytic",
    "render_view",
    "intersect_objects",
    "scene_cameras",
    "describe_scene",
]

#: Horizontal field of view of every camera (radians), as in the Blender scenes.
CAMERA_ANGLE_X: float = 0.6911112070083618
#: Distance of every camera from the origin.
CAMERA_RADIUS: float = 4.0
#: Unit vector pointing *towards* the directional light (world coordinates).
LIGHT_DIR: np.ndarray = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])
LIGHT_DIR.setflags(write=False)
#: Bumped whenever the scene's content changes (stored in the marker file).
SCENE_VERSION: int = 1

_AMBIENT = 0.3
_DIFFUSE = 0.7
_T_MIN = 1e-9
_SHADOW_EPS = 1e-6
_MARKER = "nerfkern_scene.json"
_ELEV_Z_RANGE = (0.05, 0.97)  # range of the camera direction's z (elevation ~3..76 deg)
_MIN_VIEW_SEPARATION_DEG = 3.0


# ----------------------------------------------------------------------------- geometry
def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


class _Sphere:
    def __init__(self, center, radius):
        self.center = np.asarray(center, dtype=np.float64)
        self.radius = float(radius)
        self.bound = float(np.linalg.norm(self.center) + self.radius)
        self.cull = None  # the exact test is as cheap as a bounding-sphere test

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        oc = o - self.center
        a = _dot(d, d)
        b = _dot(oc, d)
        c = _dot(oc, oc) - self.radius**2
        disc = b * b - a * c
        hit = disc >= 0.0
        sq = np.sqrt(np.where(hit, disc, 0.0))
        t0 = (-b - sq) / a
        t1 = (-b + sq) / a
        t = np.where(t0 > _T_MIN, t0, np.where(t1 > _T_MIN, t1, np.inf))
        return np.where(hit, t, np.inf)

    def normal(self, p: np.ndarray) -> np.ndarray:
        return (p - self.center) / self.radius


class _Box:
    """Box with half extents ``half`` rotated by ``yaw`` radians about world z."""

    def __init__(self, center, half, yaw):
        self.center = np.asarray(center, dtype=np.float64)
        self.half = np.asarray(half, dtype=np.float64)
        c, s = math.cos(yaw), math.sin(yaw)
        # Columns: the box's local axes in world coordinates.
        self.rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        self.bound = float(np.linalg.norm(self.center) + np.linalg.norm(self.half))
        self.cull = (self.center, float(np.linalg.norm(self.half)) + 1e-6)

    def to_local(self, p: np.ndarray) -> np.ndarray:
        return (p - self.center) @ self.rot

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        lo = self.to_local(o)
        ld = d @ self.rot
        t_enter = np.full(len(o), -np.inf)
        t_exit = np.full(len(o), np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            for k in range(3):
                inv = 1.0 / ld[:, k]
                ta = (-self.half[k] - lo[:, k]) * inv
                tb = (self.half[k] - lo[:, k]) * inv
                # fmin/fmax ignore the NaN of 0 * inf (ray in a slab's boundary plane).
                t_enter = np.fmax(t_enter, np.fmin(ta, tb))
                t_exit = np.fmin(t_exit, np.fmax(ta, tb))
        hit = (t_enter <= t_exit) & (t_exit > _T_MIN)
        t = np.where(t_enter > _T_MIN, t_enter, t_exit)
        return np.where(hit, t, np.inf)

    def normal(self, p: np.ndarray) -> np.ndarray:
        lp = self.to_local(p)
        dev = np.abs(np.abs(lp) - self.half)  # distance to each pair of faces
        axis = np.argmin(dev, axis=1)
        n_local = np.zeros_like(lp)
        rows = np.arange(len(lp))
        n_local[rows, axis] = np.sign(lp[rows, axis])
        return n_local @ self.rot.T


class _Cylinder:
    """Capped cylinder with a vertical axis through ``(cx, cy)``, spanning ``z0..z1``."""

    def __init__(self, center_xy, radius, z0, z1):
        self.cxy = np.asarray(center_xy, dtype=np.float64)
        self.radius = float(radius)
        self.z0, self.z1 = float(z0), float(z1)
        self.bound = float(
            math.hypot(np.linalg.norm(self.cxy) + self.radius, max(abs(z0), abs(z1)))
        )
        self.cull = (
            np.array([self.cxy[0], self.cxy[1], 0.5 * (self.z0 + self.z1)]),
            math.hypot(self.radius, 0.5 * (self.z1 - self.z0)) + 1e-6,
        )

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        ox, oy, oz = o[:, 0] - self.cxy[0], o[:, 1] - self.cxy[1], o[:, 2]
        dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
        best = np.full(len(o), np.inf)
        a = dx * dx + dy * dy
        b = ox * dx + oy * dy
        c = ox * ox + oy * oy - self.radius**2
        disc = b * b - a * c
        ok = (disc >= 0.0) & (a > 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            sq = np.sqrt(np.where(ok, disc, 0.0))
            for sign in (-1.0, 1.0):
                t = (-b + sign * sq) / a
                z = oz + t * dz
                good = ok & (t > _T_MIN) & (z >= self.z0) & (z <= self.z1)
                best = np.where(good & (t < best), t, best)
            for zc in (self.z0, self.z1):
                t = (zc - oz) / dz
                px, py = ox + t * dx, oy + t * dy
                good = (dz != 0.0) & (t > _T_MIN) & (px * px + py * py <= self.radius**2)
                best = np.where(good & (t < best), t, best)
        return best

    def normal(self, p: np.ndarray) -> np.ndarray:
        qx, qy = p[:, 0] - self.cxy[0], p[:, 1] - self.cxy[1]
        r = np.sqrt(qx * qx + qy * qy)
        dev_side = np.abs(r - self.radius)
        dev_bot = np.abs(p[:, 2] - self.z0)
        dev_top = np.abs(p[:, 2] - self.z1)
        which = np.argmin(np.stack([dev_side, dev_bot, dev_top], axis=1), axis=1)
        safe_r = np.where(r > 0.0, r, 1.0)
        n = np.stack([qx / safe_r, qy / safe_r, np.zeros_like(r)], axis=1)
        n[which == 1] = (0.0, 0.0, -1.0)
        n[which == 2] = (0.0, 0.0, 1.0)
        return n


class _Object:
    def __init__(self, name, shape, albedo, ks=0.0, shininess=1.0, checker=None):
        self.name = name
        self.shape = shape
        self.albedo = np.asarray(albedo, dtype=np.float64)
        self.ks = float(ks)
        self.shininess = float(shininess)
        self.checker = checker  # (cell, colour_a, colour_b) or None

    def albedo_at(self, p: np.ndarray) -> np.ndarray:
        if self.checker is None:
            return np.broadcast_to(self.albedo, p.shape)
        cell, col_a, col_b = self.checker
        # Half extents are odd multiples of cell / 2, so faces sit mid-cell and the
        # parity never flickers from rounding on a face.
        idx = np.floor(self.shape.to_local(p) / cell).astype(np.int64).sum(axis=1)
        return np.where((idx % 2 == 0)[:, None], np.asarray(col_a), np.asarray(col_b))


_OBJECTS: Tuple[_Object, ...] = (
    _Object("sphere", _Sphere((0.46, 0.42, 0.02), 0.55), (0.85, 0.12, 0.1), ks=0.7, shininess=48.0),
    _Object(
        "checker",
        # Half extents 3.5, 2.5 and 4.5 checker cells (see _Object.albedo_at).
        _Box((-0.33, -0.165, -0.13), (0.462, 0.33, 0.594), math.radians(25.0)),
        (0.5, 0.5, 0.5),
        checker=(0.132, (0.96, 0.84, 0.22), (0.12, 0.28, 0.78)),
    ),
    _Object("cylinder", _Cylinder((0.5, -0.68), 0.24, -0.79, 0.55), (0.2, 0.68, 0.3)),
    _Object("ball", _Sphere((-0.6, 0.68, -0.46), 0.33), (0.98, 0.55, 0.12)),
)

#: Names of the scene's objects, in the column order of :func:`intersect_objects`.
OBJECT_NAMES: Tuple[str, ...] = tuple(obj.name for obj in _OBJECTS)
_BOUND_RADIUS = max(obj.shape.bound for obj in _OBJECTS) + 1e-6


def describe_scene() -> List[dict]:
    """Geometry and material of every object, in :data:`OBJECT_NAMES` order.

    Returns a list of plain dicts (fresh copies) with ``name``, ``type`` (``"sphere"``,
    ``"box"`` or ``"cylinder"``), ``albedo`` (unused where a ``checker`` is given),
    ``ks``, ``shininess`` and, per type:
    sphere ``center``, ``radius``; box ``center``, ``half_extents``, ``yaw`` (radians
    about world z) and ``checker`` (``cell``, ``colors``); cylinder ``center_xy``,
    ``radius``, ``z0``, ``z1``.
    """
    out = []
    for obj in _OBJECTS:
        sh = obj.shape
        d = {"name": obj.name, "albedo": obj.albedo.tolist(), "ks": obj.ks, "shininess": obj.shininess}
        if isinstance(sh, _Sphere):
            d.update(type="sphere", center=sh.center.tolist(), radius=sh.radius)
        elif isinstance(sh, _Box):
            d.update(type="box", center=sh.center.tolist(), half_extents=sh.half.tolist(),
                     yaw=math.atan2(sh.rot[1, 0], sh.rot[0, 0]))
        else:
            d.update(type="cylinder", center_xy=sh.cxy.tolist(), radius=sh.radius, z0=sh.z0, z1=sh.z1)
        if obj.checker is not None:
            d["checker"] = {"cell": obj.checker[0], "colors": [list(obj.checker[1]), list(obj.checker[2])]}
        out.append(d)
    return out


# ----------------------------------------------------------------------------- tracing
def _to_numpy_rays(rays_o, rays_d):
    """Validate and flatten rays; return float64 numpy arrays and a restore function."""
    is_torch = isinstance(rays_o, torch.Tensor)
    if is_torch != isinstance(rays_d, torch.Tensor):
        raise TypeError("rays_o and rays_d must both be torch tensors or both be numpy arrays")
    if is_torch:
        out_dtype = rays_o.dtype if rays_o.is_floating_point() else torch.float32
        device = rays_o.device
        o = rays_o.detach().to("cpu", torch.float64).numpy()
        d = rays_d.detach().to("cpu", torch.float64).numpy()
    else:
        o = np.asarray(rays_o, dtype=np.float64)
        d = np.asarray(rays_d, dtype=np.float64)
    for name, a in (("rays_o", o), ("rays_d", d)):
        if a.ndim < 1 or a.shape[-1] != 3:
            raise ValueError(f"{name} must have shape [..., 3], got {list(a.shape)}")
    if o.shape != d.shape:
        raise ValueError(f"rays_o and rays_d must have the same shape, got {list(o.shape)} and {list(d.shape)}")
    if not np.all(np.isfinite(o)) or not np.all(np.isfinite(d)):
        raise ValueError("rays_o and rays_d must be finite")
    lead = o.shape[:-1]
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    if np.any(_dot(d, d) == 0.0):
        raise ValueError("rays_d must not contain zero vectors")

    def restore(a: np.ndarray, trailing: Tuple[int, ...] = ()):
        a = a.reshape(lead + trailing)
        if is_torch:
            return torch.from_numpy(np.ascontiguousarray(a)).to(device=device, dtype=out_dtype)
        return a

    return o, d, restore


def _sphere_mask(o: np.ndarray, d: np.ndarray, center, radius: float) -> np.ndarray:
    """Rays that intersect the sphere (``center``, ``radius``) at some ``t > 0``."""
    oc = o - center
    b = _dot(oc, d)
    c = _dot(oc, oc) - radius * radius
    disc = b * b - _dot(d, d) * c
    return (disc >= 0.0) & ((c <= 0.0) | (b < 0.0))


def _all_t(o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``[M, n_objects]`` hit distances (``inf`` where an object is missed)."""
    t = np.full((len(o), len(_OBJECTS)), np.inf)
    m = np.nonzero(_sphere_mask(o, d, np.zeros(3), _BOUND_RADIUS))[0]
    if len(m) == 0:
        return t
    om, dm = o[m], d[m]
    for k, obj in enumerate(_OBJECTS):
        if obj.shape.cull is None:
            t[m, k] = obj.shape.intersect(om, dm)
        else:
            sub = np.nonzero(_sphere_mask(om, dm, *obj.shape.cull))[0]
            if len(sub):
                t[m[sub], k] = obj.shape.intersect(om[sub], dm[sub])
    return t


def _trace(o: np.ndarray, d: np.ndarray):
    t_all = _all_t(o, d)
    obj = np.argmin(t_all, axis=1)
    t = t_all[np.arange(len(o)), obj]
    obj = np.where(np.isfinite(t), obj, -1)
    return t, obj


def _shade(o: np.ndarray, d: np.ndarray, t: np.ndarray, obj: np.ndarray) -> np.ndarray:
    """Colour of the first hit (zeros where ``obj == -1``)."""
    rgb = np.zeros((len(o), 3))
    hit = obj >= 0
    if not np.any(hit):
        return rgb
    idx = np.nonzero(hit)[0]
    p = o[idx] + t[idx, None] * d[idx]
    view = -d[idx] / np.linalg.norm(d[idx], axis=1, keepdims=True)
    normal = np.empty_like(p)
    albedo = np.empty_like(p)
    ks = np.empty(len(idx))
    shin = np.ones(len(idx))
    for k, ob in enumerate(_OBJECTS):
        sel = obj[idx] == k
        if np.any(sel):
            normal[sel] = ob.shape.normal(p[sel])
            albedo[sel] = ob.albedo_at(p[sel])
            ks[sel] = ob.ks
            shin[sel] = ob.shininess
    ndl = _dot(normal, np.broadcast_to(LIGHT_DIR, normal.shape))
    lit = ndl > 0.0
    if np.any(lit):
        li = np.nonzero(lit)[0]
        so = p[li] + _SHADOW_EPS * normal[li]
        sd = np.broadcast_to(LIGHT_DIR, so.shape)
        blocked = np.isfinite(_all_t(so, np.ascontiguousarray(sd)).min(axis=1))
        lit[li[blocked]] = False
    lit_f = lit.astype(np.float64)
    half = LIGHT_DIR + view
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    ndh = np.clip(_dot(normal, half), 0.0, None)
    spec = ks * ndh**shin * lit_f
    diffuse = _DIFFUSE * np.clip(ndl, 0.0, None) * lit_f
    rgb[idx] = np.clip(albedo * (_AMBIENT + diffuse[:, None]) + spec[:, None], 0.0, 1.0)
    return rgb


def intersect_objects(rays_o, rays_d):
    """Per-object hit distances of rays against every object of the scene.

    Args:
        rays_o, rays_d: ``[..., 3]`` origins and directions (numpy or torch; directions
            need not be unit length).

    Returns:
        ``[..., len(OBJECT_NAMES)]`` ray parameters ``t`` of the first intersection with
        each object (``o + t * d`` on its surface, ``t > 0``), ``inf`` where the ray misses
        that object.  Column order follows :data:`OBJECT_NAMES`.  Numpy float64 for numpy
        input; a tensor with the input's dtype/device for torch input.
    """
    o, d, restore = _to_numpy_rays(rays_o, rays_d)
    return restore(_all_t(o, d), (len(_OBJECTS),))


def render_analytic(rays_o, rays_d, background: float | None = None):
    """Ray-trace the built-in scene exactly (one ray per entry, no anti-aliasing).

    Args:
        rays_o, rays_d: ``[..., 3]`` origins and directions, numpy arrays or torch
            tensors (both the same kind).  Directions need not be normalised; shading uses
            the unit direction, and ``depth`` is measured in units of ``rays_d``.
        background: if given, composite misses onto this grey level
            (``rgb = rgb * alpha + background * (1 - alpha)``); if ``None`` the colour of a
            miss is 0.

    Returns:
        ``(rgb [..., 3], alpha [...], depth [...])``: ``rgb`` in ``[0, 1]``, ``alpha`` 1
        for a hit and 0 for a miss, ``depth`` the ray parameter ``t`` of the nearest hit
        (``hit = o + t * d``; the z-depth for :func:`~nerfkern.nerf.cameras.get_rays`'
        un-normalised directions) and ``inf`` for a miss.  Numpy float64 for numpy
        input; tensors with the input's dtype/device for torch input.

    Example:
        >>> import numpy as np
        >>> c = np.array(describe_scene()[0]["center"])   # centre of the red sphere
        >>> o = c + np.array([0.0, 0.0, 4.0])     # straight above it
        >>> rgb, a, t = render_analytic(o[None], np.array([[0.0, 0.0, -1.0]]))
        >>> float(a[0]), round(float(t[0]), 12)   # hits the top of the sphere (r = 0.55)
        (1.0, 3.45)
    """
    if background is not None:
        if isinstance(background, bool) or not isinstance(background, numbers.Real):
            raise TypeError(f"background must be a real number or None, got {type(background).__name__}")
    o, d, restore = _to_numpy_rays(rays_o, rays_d)
    t, obj = _trace(o, d)
    rgb = _shade(o, d, t, obj)
    alpha = (obj >= 0).astype(np.float64)
    if background is not None:
        rgb = rgb * alpha[:, None] + float(background) * (1.0 - alpha[:, None])
    return restore(rgb, (3,)), restore(alpha), restore(t)


def render_view(c2w, height: int, width: int, focal: float, supersample: int = 3):
    """Render one anti-aliased view of the scene.

    Each pixel averages a regular ``supersample x supersample`` grid of sub-pixel rays
    (sub-ray ``(a, b)`` at image coordinates ``(i + (a + 0.5) / s, j + (b + 0.5) / s)``),
    generated with :func:`~nerfkern.nerf.cameras.get_rays` (OpenGL camera, principal
    point at the image centre).

    Args:
        c2w: ``[4, 4]`` or ``[3, 4]`` camera-to-world pose (numpy or torch).
        height, width: image size in pixels.
        focal: focal length in pixels.
        supersample: sub-rays per pixel side (positive int; 1 = pixel centres only).

    Returns:
        ``(rgb [H, W, 3], alpha [H, W], depth [H, W])`` float64 numpy arrays: ``rgb`` is
        the straight (non-premultiplied) mean colour of the sub-rays that hit (0 where
        none hit), ``alpha`` the fraction of sub-rays that hit, ``depth`` the mean z-depth
        of the sub-rays that hit (``inf`` where none hit).
    """
    if isinstance(supersample, bool) or not isinstance(supersample, numbers.Integral):
        raise TypeError(f"supersample must be an int, got {type(supersample).__name__}")
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    s = int(supersample)
    pose = torch.as_tensor(np.asarray(c2w.cpu() if isinstance(c2w, torch.Tensor) else c2w, dtype=np.float64))
    origins, dirs = [], []
    for b in range(s):
        for a in range(s):
            off_x = (a + 0.5) / s - 0.5
            off_y = (b + 0.5) / s - 0.5
            ro, rd = get_rays(height, width, focal, pose, cx=width / 2.0 - off_x, cy=height / 2.0 - off_y)
            origins.append(ro.numpy())
            dirs.append(rd.numpy())
    o = np.concatenate(origins)
    d = np.concatenate(dirs)
    t, obj = _trace(o, d)
    rgb = _shade(o, d, t, obj).reshape(s * s, height, width, 3)
    hit = (obj >= 0).reshape(s * s, height, width)
    t = np.where(hit, t.reshape(s * s, height, width), 0.0)
    n_hit = hit.sum(axis=0)
    denom = np.maximum(n_hit, 1)
    rgb_mean = rgb.sum(axis=0) / denom[..., None]
    alpha = n_hit / float(s * s)
    depth = np.where(n_hit > 0, t.sum(axis=0) / denom, np.inf)
    return rgb_mean, alpha, depth


# ----------------------------------------------------------------------------- cameras
def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles (degrees) between unit vectors a [M, 3] and b [K, 3] -> [M, K]."""
    return np.degrees(np.arccos(np.clip(a @ b.T, -1.0, 1.0)))


def scene_cameras(n_train: int = 100, n_val: int = 10, n_test: int = 20, seed: int = 0) -> Dict[str, np.ndarray]:
    """Deterministic camera poses of the built-in scene.

    Training cameras lie on a Fibonacci spiral over the band ``z / r`` in
    ``[0.05, 0.97]`` of the upper hemisphere (elevation ~3 to ~76 degrees) with an azimuth
    offset drawn from ``seed``; val and test cameras are uniform random directions in the
    same band (``numpy.random.default_rng(seed)``), rejected if closer than 3 degrees to any
    earlier camera.  All sit at distance :data:`CAMERA_RADIUS` and look at the origin with
    world +z up (OpenGL convention).

    Returns:
        ``{"train": [n_train, 4, 4], "val": [n_val, 4, 4], "test": [n_test, 4, 4]}`` float64
        camera-to-world matrices.
    """
    counts = {}
    for name, v, lo in (("n_train", n_train, 1), ("n_val", n_val, 1), ("n_test", n_test, 1)):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral):
            raise TypeError(f"{name} must be an int, got {type(v).__name__}")
        if v < lo:
            raise ValueError(f"{name} must be >= {lo}, got {v}")
        counts[name] = int(v)
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    z_lo, z_hi = _ELEV_Z_RANGE
    n = counts["n_train"]
    golden = math.pi * (3.0 - math.sqrt(5.0))
    phi0 = rng.uniform(0.0, 2.0 * math.pi)
    k = np.arange(n)
    z = z_lo + (z_hi - z_lo) * (k + 0.5) / n
    phi = phi0 + golden * k
    rxy = np.sqrt(1.0 - z * z)
    dirs = [np.stack([rxy * np.cos(phi), rxy * np.sin(phi), z], axis=1)]
    taken = dirs[0]
    for name in ("n_val", "n_test"):
        chosen: List[np.ndarray] = []
        attempts = 0
        while len(chosen) < counts[name]:
            attempts += 1
            if attempts > 1000 * (counts[name] + 10):
                raise ValueError(
                    f"cannot place {counts[name]} {name[2:]} views at least "
                    f"{_MIN_VIEW_SEPARATION_DEG} degrees from the other views; use fewer views"
                )
            zz = rng.uniform(z_lo, z_hi)
            pp = rng.uniform(0.0, 2.0 * math.pi)
            r = math.sqrt(1.0 - zz * zz)
            v = np.array([[r * math.cos(pp), r * math.sin(pp), zz]])
            if _angle_deg(v, taken).min() >= _MIN_VIEW_SEPARATION_DEG:
                chosen.append(v[0])
                taken = np.concatenate([taken, v])
        dirs.append(np.stack(chosen))
    out = {}
    for split, dset in zip(("train", "val", "test"), dirs):
        out[split] = np.stack([look_at(CAMERA_RADIUS * v) for v in dset])
    return out


# ----------------------------------------------------------------------------- writing
def _to_uint8(x: np.ndarray) -> np.ndarray:
    return np.round(np.clip(x, 0.0, 1.0) * 255.0).astype(np.uint8)


def _params(n_train, n_val, n_test, size, seed, supersample) -> dict:
    return {
        "n_train": n_train, "n_val": n_val, "n_test": n_test,
        "size": size, "seed": seed, "supersample": supersample,
    }


def make_scene(
    out_dir,
    n_train: int = 100,
    n_val: int = 10,
    n_test: int = 20,
    size: int = 100,
    seed: int = 0,
    supersample: int = 3,
    write_depth: bool = True,
    workers: int | None = None,
) -> Path:
    """Render the built-in scene and write it in the Blender synthetic format.

    Writes, under ``out_dir`` (created if needed; existing files of the same names are
    overwritten, nothing is deleted)::

        transforms_train.json  transforms_val.json  transforms_test.json
        train/r_{k}.png  val/r_{k}.png  test/r_{k}.png     RGBA, 8 bit, size x size
        {split}/r_{k}_depth.npy                            float32 z-depth, inf = miss
        nerfkern_scene.json                                marker (parameters), last

    Each ``transforms_*.json`` holds ``camera_angle_x`` (:data:`CAMERA_ANGLE_X`) and
    ``frames`` with ``file_path`` (``"./{split}/r_{k}"``, no extension), ``rotation`` (0)
    and the 4x4 OpenGL camera-to-world ``transform_matrix``, like the Blender files, plus
    ``near``/``far`` (2 and 6).  The output is deterministic: identical arguments give
    identical bytes.

    Args:
        out_dir: target directory.
        n_train, n_val, n_test: number of views per split (each >= 1).
        size: image height and width in pixels (>= 1).
        seed: seeds the camera placement (see :func:`scene_cameras`).
        supersample: sub-rays per pixel side for anti-aliasing and alpha coverage.
        write_depth: also write the ``_depth.npy`` ground-truth depth maps.
        workers: threads rendering views in parallel (numpy releases the GIL); default
            ``min(2, os.cpu_count())``.  The output does not depend on it.

    Returns:
        ``Path(out_dir)``.
    """
    n_train = V.check_int("n_train", n_train, ge=1)
    n_val = V.check_int("n_val", n_val, ge=1)
    n_test = V.check_int("n_test", n_test, ge=1)
    size = V.check_int("size", size, ge=1)
    seed = V.check_int("seed", seed, ge=0)
    supersample = V.check_int("supersample", supersample, ge=1)
    if not isinstance(write_depth, bool):
        raise TypeError(f"write_depth must be a bool, got {type(write_depth).__name__}")
    workers = min(2, os.cpu_count() or 1) if workers is None else V.check_int("workers", workers, ge=1)
    root = Path(out_dir)
    if root.exists() and not root.is_dir():
        raise ValueError(f"out_dir {root} exists and is not a directory")
    root.mkdir(parents=True, exist_ok=True)
    marker = root / _MARKER
    if marker.exists():
        marker.unlink()  # an interrupted regeneration must not look complete
    focal = focal_from_fov(size, CAMERA_ANGLE_X)
    cams = scene_cameras(n_train, n_val, n_test, seed)

    def render(c2w):
        return render_view(c2w, size, size, focal, supersample)

    with ThreadPoolExecutor(max_workers=workers) as pool:
        for split, poses in cams.items():
            _write_split(root, split, poses, pool.map(render, poses), write_depth)
    info = {"generator": "nerfkern.nerf.scene", "version": SCENE_VERSION,
            "params": _params(n_train, n_val, n_test, size, seed, supersample),
            "write_depth": write_depth}
    _write_text(marker, json.dumps(info, indent=4, sort_keys=True) + "\n")
    return root


def _write_split(root: Path, split: str, poses: np.ndarray, renders, write_depth: bool) -> None:
    (root / split).mkdir(exist_ok=True)
    frames = []
    for k, (c2w, (rgb, alpha, depth)) in enumerate(zip(poses, renders)):
        rgba = np.concatenate([_to_uint8(rgb), _to_uint8(alpha)[..., None]], axis=-1)
        rgba[rgba[..., 3] == 0] = 0
        Image.fromarray(rgba).save(root / split / f"r_{k}.png", format="PNG")
        if write_depth:
            np.save(root / split / f"r_{k}_depth.npy", depth.astype(np.float32))
        frames.append({
            "file_path": f"./{split}/r_{k}",
            "rotation": 0.0,
            "transform_matrix": [[float(v) for v in row] for row in c2w],
        })
    meta = {"camera_angle_x": CAMERA_ANGLE_X, "near": BLENDER_NEAR, "far": BLENDER_FAR, "frames": frames}
    _write_text(root / f"transforms_{split}.json", json.dumps(meta, indent=4) + "\n")


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def ensure_scene(
    out_dir,
    n_train: int = 100,
    n_val: int = 10,
    n_test: int = 20,
    size: int = 100,
    seed: int = 0,
    supersample: int = 3,
    write_depth: bool = True,
    workers: int | None = None,
) -> Path:
    """Return ``Path(out_dir)``, generating the scene there first unless it is complete.

    The scene counts as present when the marker file ``nerfkern_scene.json`` (written last
    by :func:`make_scene`) records the same parameters and :data:`SCENE_VERSION`, and all
    three ``transforms_*.json`` exist.  Otherwise :func:`make_scene` is called with the
    given arguments (overwriting an incomplete or outdated scene).  ``workers`` only
    affects speed, so it is not part of the comparison.
    """
    root = Path(out_dir)
    marker = root / _MARKER
    wanted = {"generator": "nerfkern.nerf.scene", "version": SCENE_VERSION,
              "params": _params(n_train, n_val, n_test, size, seed, supersample),
              "write_depth": write_depth}
    if marker.is_file() and all((root / f"transforms_{s}.json").is_file() for s in ("train", "val", "test")):
        try:
            info = json.loads(marker.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            info = None
        if info == wanted:
            return root
    return make_scene(root, n_train, n_val, n_test, size, seed, supersample, write_depth, workers)
