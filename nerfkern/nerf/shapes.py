"""The built-in scene's objects: ray-intersectable primitives and their materials (numpy, float64).

Primitives (each with ``intersect(o, d) -> t [M]``, the first hit at ``t > 0`` or ``inf``,
and ``normal(p) -> [M, 3]`` unit outward normals):

* :class:`Sphere` (``center``, ``radius``);
* :class:`Box` (``center``, half extents ``half``, ``yaw`` radians about world z);
* :class:`Cylinder` (vertical axis through ``center_xy``, ``radius``, capped at ``z0``, ``z1``).

A :class:`SceneObject` pairs a primitive with a material (``albedo``, Blinn-Phong ``ks`` and
``shininess``, an optional 3-D checker). :data:`OBJECTS` is the scene (world z is up,
everything inside the cube ``|x|, |y|, |z| <= 1.2``):

============  ========  =====================================================
name          shape     material
============  ========  =====================================================
``sphere``    sphere    glossy red, Blinn-Phong specular highlight (view-dependent)
``checker``   box       yellow/blue 3-D checker in the box's own (yawed) frame,
                        cell 0.132 (7 x 5 x 9 cells across the faces): high frequency
``cylinder``  cylinder  matte green, vertical axis, capped
``ball``      sphere    matte orange, small, partly hidden behind the box
============  ========  =====================================================

(exact parameters: :func:`describe_scene`; their bounding box: :func:`scene_aabb`).
"""

from __future__ import annotations

import math
from typing import List, Tuple

import numpy as np

__all__ = ["T_MIN", "Sphere", "Box", "Cylinder", "SceneObject", "OBJECTS", "OBJECT_NAMES", "BOUND_RADIUS",
           "describe_scene", "scene_aabb", "dot_rows"]

#: Smallest ray parameter that counts as a hit (rays start on surfaces for shadows).
T_MIN = 1e-9


def dot_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of ``a [M, 3]`` and ``b [M, 3]`` -> ``[M]``."""
    return np.einsum("ij,ij->i", a, b)


class Sphere:
    """Sphere of ``radius`` around ``center``."""

    def __init__(self, center, radius):
        self.center = np.asarray(center, dtype=np.float64)
        self.radius = float(radius)
        self.bound = float(np.linalg.norm(self.center) + self.radius)
        self.cull = None  # the exact test is as cheap as a bounding-sphere test

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        oc = o - self.center
        a = dot_rows(d, d)
        b = dot_rows(oc, d)
        c = dot_rows(oc, oc) - self.radius**2
        disc = b * b - a * c
        hit = disc >= 0.0
        sq = np.sqrt(np.where(hit, disc, 0.0))
        t0 = (-b - sq) / a
        t1 = (-b + sq) / a
        t = np.where(t0 > T_MIN, t0, np.where(t1 > T_MIN, t1, np.inf))
        return np.where(hit, t, np.inf)

    def normal(self, p: np.ndarray) -> np.ndarray:
        return (p - self.center) / self.radius


class Box:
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
        hit = (t_enter <= t_exit) & (t_exit > T_MIN)
        t = np.where(t_enter > T_MIN, t_enter, t_exit)
        return np.where(hit, t, np.inf)

    def normal(self, p: np.ndarray) -> np.ndarray:
        lp = self.to_local(p)
        dev = np.abs(np.abs(lp) - self.half)  # distance to each pair of faces
        axis = np.argmin(dev, axis=1)
        n_local = np.zeros_like(lp)
        rows = np.arange(len(lp))
        n_local[rows, axis] = np.sign(lp[rows, axis])
        return n_local @ self.rot.T


class Cylinder:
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
                good = ok & (t > T_MIN) & (z >= self.z0) & (z <= self.z1)
                best = np.where(good & (t < best), t, best)
            for zc in (self.z0, self.z1):
                t = (zc - oz) / dz
                px, py = ox + t * dx, oy + t * dy
                good = (dz != 0.0) & (t > T_MIN) & (px * px + py * py <= self.radius**2)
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


class SceneObject:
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


#: The scene's objects, in this order.
OBJECTS: Tuple[SceneObject, ...] = (
    SceneObject("sphere", Sphere((0.46, 0.42, 0.02), 0.55), (0.85, 0.12, 0.1), ks=0.7, shininess=48.0),
    SceneObject(
        "checker",
        # Half extents 3.5, 2.5 and 4.5 checker cells (see SceneObject.albedo_at).
        Box((-0.33, -0.165, -0.13), (0.462, 0.33, 0.594), math.radians(25.0)),
        (0.5, 0.5, 0.5),
        checker=(0.132, (0.96, 0.84, 0.22), (0.12, 0.28, 0.78)),
    ),
    SceneObject("cylinder", Cylinder((0.5, -0.68), 0.24, -0.79, 0.55), (0.2, 0.68, 0.3)),
    SceneObject("ball", Sphere((-0.6, 0.68, -0.46), 0.33), (0.98, 0.55, 0.12)),
)

#: Names of the scene's objects, in the column order of :func:`nerfkern.nerf.tracing.intersect_objects`.
OBJECT_NAMES: Tuple[str, ...] = tuple(obj.name for obj in OBJECTS)
#: Radius of a sphere around the origin that contains every object.
BOUND_RADIUS = max(obj.shape.bound for obj in OBJECTS) + 1e-6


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
    for obj in OBJECTS:
        sh = obj.shape
        d = {"name": obj.name, "albedo": obj.albedo.tolist(), "ks": obj.ks, "shininess": obj.shininess}
        if isinstance(sh, Sphere):
            d.update(type="sphere", center=sh.center.tolist(), radius=sh.radius)
        elif isinstance(sh, Box):
            d.update(type="box", center=sh.center.tolist(), half_extents=sh.half.tolist(),
                     yaw=math.atan2(sh.rot[1, 0], sh.rot[0, 0]))
        else:
            d.update(type="cylinder", center_xy=sh.cxy.tolist(), radius=sh.radius, z0=sh.z0, z1=sh.z1)
        if obj.checker is not None:
            d["checker"] = {"cell": obj.checker[0], "colors": [list(obj.checker[1]), list(obj.checker[2])]}
        out.append(d)
    return out


def scene_aabb(margin: float = 0.05) -> Tuple[float, ...]:
    """The axis-aligned bounding box of the scene's objects, grown by ``margin`` on every side.

    Computed from :func:`describe_scene` (spheres, the yawed box, the capped cylinder), so it
    follows the scene's definition. Returns ``(xmin, ymin, zmin, xmax, ymax, zmax)``.
    """
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for obj in describe_scene():
        if obj["type"] == "sphere":
            c, r = np.asarray(obj["center"]), obj["radius"]
            a, b = c - r, c + r
        elif obj["type"] == "box":
            c, h, yaw = np.asarray(obj["center"]), np.asarray(obj["half_extents"]), obj["yaw"]
            cs, sn = abs(math.cos(yaw)), abs(math.sin(yaw))
            ext = np.array([cs * h[0] + sn * h[1], sn * h[0] + cs * h[1], h[2]])
            a, b = c - ext, c + ext
        elif obj["type"] == "cylinder":
            cxy, r = np.asarray(obj["center_xy"]), obj["radius"]
            a = np.array([cxy[0] - r, cxy[1] - r, obj["z0"]])
            b = np.array([cxy[0] + r, cxy[1] + r, obj["z1"]])
        else:  # pragma: no cover - describe_scene lists only these
            raise ValueError(f"unknown object type {obj['type']!r}")
        lo, hi = np.minimum(lo, a), np.maximum(hi, b)
    return tuple(float(v) for v in np.concatenate([lo - margin, hi + margin]))
