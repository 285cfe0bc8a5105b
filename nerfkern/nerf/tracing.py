"""Ray tracing and shading of the built-in scene (vectorised numpy, float64).

:func:`render_analytic` traces one ray per entry exactly; :func:`render_view` renders an
anti-aliased camera view; :func:`intersect_objects` gives every object's hit distance.

Shading: ``albedo * (ambient + diffuse * max(0, n.l) * lit) + ks * max(0, n.h)^p * lit``
with a fixed directional light ``l`` (:data:`LIGHT_DIR`), ``h = normalize(l + v)``,
``v`` the unit direction towards the camera, ``lit`` a hard shadow term from a shadow
ray, and the result clipped to ``[0, 1]``.  Only the specular term depends on the view.

Pixel values (:func:`render_view`): each pixel averages ``supersample x supersample``
sub-pixel rays on a regular grid (sub-ray ``a`` at ``i + (a + 0.5) / supersample``; for
odd ``supersample`` the middle sub-ray is the pixel centre).  The colour is the mean colour
of the sub-rays that hit, alpha the fraction that hit, and depth the mean **z-depth**
(``t`` along the un-normalised :func:`~nerfkern.nerf.cameras.get_rays` directions) of the
sub-rays that hit (``inf`` where none does).
"""

from __future__ import annotations

from typing import Tuple

import numpy as np
import torch

from nerfkern._checks import check_int, check_real

from .cameras import get_rays
from .shapes import BOUND_RADIUS, OBJECTS, dot_rows

__all__ = ["LIGHT_DIR", "intersect_objects", "render_analytic", "render_view"]

#: Unit vector pointing *towards* the directional light (world coordinates).
LIGHT_DIR: np.ndarray = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])
LIGHT_DIR.setflags(write=False)

_AMBIENT = 0.3
_DIFFUSE = 0.7
_SHADOW_EPS = 1e-6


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
    if np.any(dot_rows(d, d) == 0.0):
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
    b = dot_rows(oc, d)
    c = dot_rows(oc, oc) - radius * radius
    disc = b * b - dot_rows(d, d) * c
    return (disc >= 0.0) & ((c <= 0.0) | (b < 0.0))


def _all_t(o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``[M, n_objects]`` hit distances (``inf`` where an object is missed)."""
    t = np.full((len(o), len(OBJECTS)), np.inf)
    m = np.nonzero(_sphere_mask(o, d, np.zeros(3), BOUND_RADIUS))[0]
    if len(m) == 0:
        return t
    om, dm = o[m], d[m]
    for k, obj in enumerate(OBJECTS):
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
    for k, ob in enumerate(OBJECTS):
        sel = obj[idx] == k
        if np.any(sel):
            normal[sel] = ob.shape.normal(p[sel])
            albedo[sel] = ob.albedo_at(p[sel])
            ks[sel] = ob.ks
            shin[sel] = ob.shininess
    ndl = dot_rows(normal, np.broadcast_to(LIGHT_DIR, normal.shape))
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
    ndh = np.clip(dot_rows(normal, half), 0.0, None)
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
    return restore(_all_t(o, d), (len(OBJECTS),))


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
        >>> from nerfkern.nerf.shapes import describe_scene
        >>> c = np.array(describe_scene()[0]["center"])   # centre of the red sphere
        >>> o = c + np.array([0.0, 0.0, 4.0])     # straight above it
        >>> rgb, a, t = render_analytic(o[None], np.array([[0.0, 0.0, -1.0]]))
        >>> float(a[0]), round(float(t[0]), 12)   # hits the top of the sphere (r = 0.55)
        (1.0, 3.45)
    """
    if background is not None:
        background = check_real("background", background)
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
    s = check_int("supersample", supersample, ge=1)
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

