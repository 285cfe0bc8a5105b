"""COLMAP sparse models: a reader and a writer of COLMAP's documented text and binary formats
(numpy only).

A model is a folder holding ``cameras``, ``images`` and ``points3D``, each as ``.txt`` or
``.bin``:

* ``cameras``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]``;
* ``images``: two lines per image, ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` then its
  2-D points as ``X Y POINT3D_ID`` triples (``-1``: unmatched). ``(q, t)`` is the
  **world-to-camera** transform ``x_cam = R(q) x_world + t`` in OpenCV camera axes (+x right,
  +y down, +z forward);
* ``points3D``: ``POINT3D_ID X Y Z R G B ERROR TRACK[]`` with the track as
  ``IMAGE_ID POINT2D_IDX`` pairs.

The binary files hold the same records little-endian: ``uint64`` counts; a camera is
``int32 id, int32 model_id, uint64 width, uint64 height, float64 params[]``; an image
``int32 id, float64 qvec[4], float64 tvec[3], int32 camera_id``, its name NUL-terminated,
``uint64`` point count and ``(float64 x, float64 y, int64 point3D_id)`` per point; a point
``uint64 id, float64 xyz[3], uint8 rgb[3], float64 error, uint64`` track length and
``(int32 image_id, int32 point2D_idx)`` per track element.

Image coordinates put the centre of the top-left pixel at ``(0.5, 0.5)``, as
:func:`nerfkern.nerf.cameras.get_rays` does.

:data:`CAMERA_MODELS` lists the models this module reads and writes with their parameters;
:data:`SUPPORTED_MODELS` those whose rays nerfkern can cast. Every malformed entry raises
``ValueError`` naming the file and the entry (line or record).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Dict, List, Optional, Sequence, Tuple

import numpy as np

__all__ = ["CAMERA_MODELS", "SUPPORTED_MODELS", "Camera", "Image", "Points3D", "ColmapModel", "read_model",
           "write_model", "find_model", "qvec_to_rotmat", "rotmat_to_qvec", "camera_distortion", "model_from_cameras"]

#: COLMAP camera models: name -> (model id, parameter names), from COLMAP's ``models.h``.
CAMERA_MODELS: Dict[str, Tuple[int, Tuple[str, ...]]] = {
    "SIMPLE_PINHOLE": (0, ("f", "cx", "cy")),
    "PINHOLE": (1, ("fx", "fy", "cx", "cy")),
    "SIMPLE_RADIAL": (2, ("f", "cx", "cy", "k")),
    "RADIAL": (3, ("f", "cx", "cy", "k1", "k2")),
    "OPENCV": (4, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")),
    "OPENCV_FISHEYE": (5, ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")),
    "FULL_OPENCV": (6, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")),
    "FOV": (7, ("fx", "fy", "cx", "cy", "omega")),
    "SIMPLE_RADIAL_FISHEYE": (8, ("f", "cx", "cy", "k")),
    "RADIAL_FISHEYE": (9, ("f", "cx", "cy", "k1", "k2")),
    "THIN_PRISM_FISHEYE": (10, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1")),
}
_MODEL_BY_ID = {mid: name for name, (mid, _) in CAMERA_MODELS.items()}
#: The models whose rays nerfkern casts (pinhole, radial-tangential and fisheye distortion).
SUPPORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "OPENCV_FISHEYE",
                    "FULL_OPENCV")


@dataclass
class Camera:
    """One COLMAP camera: ``id``, ``model`` (a :data:`CAMERA_MODELS` name), ``width``,
    ``height`` and ``params`` (float64, in the model's order)."""

    id: int
    model: str
    width: int
    height: int
    params: np.ndarray

    def intrinsics(self) -> Tuple[float, float, float, float]:
        """``(fx, fy, cx, cy)`` in pixels."""
        p = self.params
        if CAMERA_MODELS[self.model][1][0] == "f":
            return float(p[0]), float(p[0]), float(p[1]), float(p[2])
        return float(p[0]), float(p[1]), float(p[2]), float(p[3])


@dataclass
class Image:
    """One registered image: ``id``, ``qvec`` ``(qw, qx, qy, qz)`` and ``tvec`` of the
    world-to-camera transform (OpenCV axes), ``camera_id``, ``name`` (relative to the images
    folder), its 2-D points ``xys`` ``[K, 2]`` and their ``point3D_ids`` ``[K]`` (-1: none)."""

    id: int
    qvec: np.ndarray
    tvec: np.ndarray
    camera_id: int
    name: str
    xys: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    point3D_ids: np.ndarray = field(default_factory=lambda: np.zeros((0,), dtype=np.int64))

    def world_to_camera(self) -> np.ndarray:
        """``[4, 4]`` float64 world-to-camera matrix (OpenCV axes)."""
        m = np.eye(4)
        m[:3, :3] = qvec_to_rotmat(self.qvec)
        m[:3, 3] = self.tvec
        return m


@dataclass
class Points3D:
    """The sparse points: ``ids`` ``[P]`` int64, ``xyz`` ``[P, 3]`` float64, ``rgb`` ``[P, 3]``
    uint8, ``error`` ``[P]`` float64, and each point's ``tracks`` (``[L, 2]`` int64 rows
    ``(image_id, point2D_idx)``)."""

    ids: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray
    error: np.ndarray
    tracks: List[np.ndarray] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @staticmethod
    def empty() -> "Points3D":
        return Points3D(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0), [])


@dataclass
class ColmapModel:
    """A sparse model: ``cameras`` and ``images`` by id, the ``points``."""

    cameras: Dict[int, Camera]
    images: Dict[int, Image]
    points: Points3D


# ----------------------------------------------------------------------------- rotations
def qvec_to_rotmat(qvec) -> np.ndarray:
    """The rotation of a unit quaternion ``(qw, qx, qy, qz)`` (Hamilton convention, COLMAP's)."""
    w, x, y, z = (float(v) for v in qvec)
    return np.array([
        [1 - 2 * y * y - 2 * z * z, 2 * x * y - 2 * w * z, 2 * z * x + 2 * w * y],
        [2 * x * y + 2 * w * z, 1 - 2 * x * x - 2 * z * z, 2 * y * z - 2 * w * x],
        [2 * z * x - 2 * w * y, 2 * y * z + 2 * w * x, 1 - 2 * x * x - 2 * y * y],
    ])


def rotmat_to_qvec(rot) -> np.ndarray:
    """The unit quaternion ``(qw, qx, qy, qz)`` with ``qw >= 0`` of a rotation matrix (the
    eigenvector method, stable for every angle)."""
    r = np.asarray(rot, dtype=np.float64)
    rxx, ryx, rzx, rxy, ryy, rzy, rxz, ryz, rzz = r.flat
    k = np.array([
        [rxx - ryy - rzz, 0, 0, 0],
        [ryx + rxy, ryy - rxx - rzz, 0, 0],
        [rzx + rxz, rzy + ryz, rzz - rxx - ryy, 0],
        [ryz - rzy, rzx - rxz, rxy - ryx, rxx + ryy + rzz],
    ]) / 3.0
    vals, vecs = np.linalg.eigh(k)
    q = vecs[[3, 0, 1, 2], np.argmax(vals)]
    return -q if q[0] < 0 else q


# ----------------------------------------------------------------------------- helpers
def camera_distortion(cam: Camera) -> Tuple[str, np.ndarray]:
    """The lens model of a camera for ray casting: ``("none" | "opencv" | "fisheye", params)``
    with ``params`` in the order of :func:`nerfkern.nerfacc.cameras.opencv_lens_undistortion`
    (``k1, k2, p1, p2, k3, k4, k5, k6``, 8 values) or of the fisheye undistortion
    (``k1, k2, k3, k4``)."""
    p = cam.params
    m = cam.model
    if m in ("SIMPLE_PINHOLE", "PINHOLE"):
        return "none", np.zeros(0)
    if m == "SIMPLE_RADIAL":
        return "opencv", np.array([p[3], 0, 0, 0, 0, 0, 0, 0], dtype=np.float64)
    if m == "RADIAL":
        return "opencv", np.array([p[3], p[4], 0, 0, 0, 0, 0, 0], dtype=np.float64)
    if m == "OPENCV":
        return "opencv", np.concatenate([p[4:8], np.zeros(4)])
    if m == "FULL_OPENCV":
        return "opencv", np.asarray(p[4:12], dtype=np.float64)
    if m == "OPENCV_FISHEYE":
        return "fisheye", np.asarray(p[4:8], dtype=np.float64)
    raise ValueError(f"camera {cam.id}: model {m} is not supported (supported: {', '.join(SUPPORTED_MODELS)})")


def find_model(root) -> Optional[Path]:
    """The sparse-model folder under a capture ``root``: the first of ``root``,
    ``root/sparse/0``, ``root/sparse``, ``root/colmap/sparse/0`` that holds ``cameras.bin``
    or ``cameras.txt``; None when none does."""
    root = Path(root)
    for cand in (root, root / "sparse" / "0", root / "sparse", root / "colmap" / "sparse" / "0"):
        if (cand / "cameras.bin").is_file() or (cand / "cameras.txt").is_file():
            return cand
    return None


class _Bad(ValueError):
    pass


def _num(kind, text: str, path: Path, where: str, what: str):
    try:
        v = kind(text)
    except ValueError:
        raise ValueError(f"{path}: {where}: {what} must be {'an integer' if kind is int else 'a number'}, "
                         f"got {text!r}") from None
    if kind is float and not np.isfinite(v):
        raise ValueError(f"{path}: {where}: {what} must be finite, got {text!r}")
    return v


def _data_lines(path: Path):
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not valid UTF-8 text ({exc})") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if s.startswith("#"):
            continue
        yield lineno, s


def _check_camera(path: Path, where: str, cam_id: int, model: str, width: int, height: int, params) -> Camera:
    if model not in CAMERA_MODELS:
        raise ValueError(f"{path}: {where}: unknown camera model {model!r} (COLMAP's models: "
                         f"{', '.join(CAMERA_MODELS)})")
    names = CAMERA_MODELS[model][1]
    if len(params) != len(names):
        raise ValueError(f"{path}: {where}: model {model} takes {len(names)} parameters ({' '.join(names)}), "
                         f"got {len(params)}")
    if width < 1 or height < 1:
        raise ValueError(f"{path}: {where}: width and height must be >= 1, got {width}x{height}")
    params = np.asarray(params, dtype=np.float64)
    if not np.all(np.isfinite(params)):
        raise ValueError(f"{path}: {where}: parameters must be finite, got {params.tolist()}")
    if params[0] <= 0 or (names[1] == "fy" and params[1] <= 0):
        raise ValueError(f"{path}: {where}: focal lengths must be > 0, got {params.tolist()}")
    return Camera(cam_id, model, width, height, params)


def _check_qvec(path: Path, where: str, qvec: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(qvec))
    if not np.isfinite(n) or abs(n - 1.0) > 1e-3:
        raise ValueError(f"{path}: {where}: the quaternion (QW QX QY QZ) {qvec.tolist()} has norm {n:.6g}, "
                         "not 1: not a rotation")
    return qvec / n


# ----------------------------------------------------------------------------- text
def _read_cameras_text(path: Path) -> Dict[int, Camera]:
    cams = {}
    for lineno, s in _data_lines(path):
        if not s:
            continue
        parts = s.split()
        where = f"line {lineno}"
        if len(parts) < 4:
            raise ValueError(f"{path}: {where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], got {s!r}")
        cam_id = _num(int, parts[0], path, where, "CAMERA_ID")
        where = f"line {lineno} (camera {cam_id})"
        cams[cam_id] = _check_camera(path, where, cam_id, parts[1], _num(int, parts[2], path, where, "WIDTH"),
                                     _num(int, parts[3], path, where, "HEIGHT"),
                                     [_num(float, p, path, where, "PARAMS") for p in parts[4:]])
    return cams


def _read_images_text(path: Path) -> Dict[int, Image]:
    images = {}
    lines = [(n, s) for n, s in _data_lines(path)]
    # strip trailing blank lines; an image with no 2-D points has an empty second line
    k = 0
    while k < len(lines):
        lineno, s = lines[k]
        if not s:
            k += 1
            continue
        parts = s.split()
        where = f"line {lineno}"
        if len(parts) < 10:
            raise ValueError(f"{path}: {where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {s!r}")
        img_id = _num(int, parts[0], path, where, "IMAGE_ID")
        where = f"line {lineno} (image {img_id})"
        vals = [_num(float, p, path, where, "QW QX QY QZ TX TY TZ") for p in parts[1:8]]
        cam_id = _num(int, parts[8], path, where, "CAMERA_ID")
        name = " ".join(parts[9:])
        qvec = _check_qvec(path, where, np.array(vals[:4]))
        pts = lines[k + 1][1].split() if k + 1 < len(lines) else []
        if len(pts) % 3:
            raise ValueError(f"{path}: line {lines[k + 1][0]} (points of image {img_id}): expected X Y POINT3D_ID "
                             f"triples, got {len(pts)} values")
        arr = np.array([_num(float, p, path, f"line {lines[k + 1][0]}", "X Y POINT3D_ID") for p in pts],
                       dtype=np.float64).reshape(-1, 3)
        images[img_id] = Image(img_id, qvec, np.array(vals[4:]), cam_id, name, arr[:, :2].copy(),
                               arr[:, 2].astype(np.int64))
        k += 2
    return images


def _read_points_text(path: Path) -> Points3D:
    ids, xyz, rgb, err, tracks = [], [], [], [], []
    for lineno, s in _data_lines(path):
        if not s:
            continue
        parts = s.split()
        where = f"line {lineno}"
        if len(parts) < 8 or (len(parts) - 8) % 2:
            raise ValueError(f"{path}: {where}: expected POINT3D_ID X Y Z R G B ERROR TRACK[] (image, point2D "
                             f"pairs), got {len(parts)} values")
        ids.append(_num(int, parts[0], path, where, "POINT3D_ID"))
        where = f"line {lineno} (point {ids[-1]})"
        xyz.append([_num(float, p, path, where, "X Y Z") for p in parts[1:4]])
        c = [_num(int, p, path, where, "R G B") for p in parts[4:7]]
        if not all(0 <= v <= 255 for v in c):
            raise ValueError(f"{path}: {where}: R G B must be in [0, 255], got {c}")
        rgb.append(c)
        err.append(_num(float, parts[7], path, where, "ERROR"))
        tracks.append(np.array([_num(int, p, path, where, "TRACK") for p in parts[8:]], dtype=np.int64).reshape(-1, 2))
    if not ids:
        return Points3D.empty()
    return Points3D(np.array(ids, np.int64), np.array(xyz), np.array(rgb, np.uint8), np.array(err), tracks)


def _fmt(v: float) -> str:
    return repr(float(v))


def _write_text(model: ColmapModel, folder: Path) -> None:
    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             f"# Number of cameras: {len(model.cameras)}"]
    for cam in model.cameras.values():
        lines.append(" ".join([str(cam.id), cam.model, str(cam.width), str(cam.height)]
                              + [_fmt(p) for p in cam.params]))
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {len(model.images)}"]
    for im in model.images.values():
        lines.append(" ".join([str(im.id)] + [_fmt(v) for v in im.qvec] + [_fmt(v) for v in im.tvec]
                              + [str(im.camera_id), im.name]))
        lines.append(" ".join(f"{_fmt(x)} {_fmt(y)} {int(p)}" for (x, y), p in zip(im.xys, im.point3D_ids)))
    (folder / "images.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
    pts = model.points
    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
             f"# Number of points: {len(pts)}"]
    for k in range(len(pts)):
        track = pts.tracks[k] if k < len(pts.tracks) else np.zeros((0, 2), np.int64)
        lines.append(" ".join([str(int(pts.ids[k]))] + [_fmt(v) for v in pts.xyz[k]]
                              + [str(int(v)) for v in pts.rgb[k]] + [_fmt(pts.error[k])]
                              + [str(int(v)) for v in track.reshape(-1)]))
    (folder / "points3D.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")


# ----------------------------------------------------------------------------- binary
def _unpack(f: BinaryIO, fmt: str, path: Path, where: str):
    size = struct.calcsize(fmt)
    data = f.read(size)
    if len(data) != size:
        raise ValueError(f"{path}: {where}: file ends early (truncated)")
    return struct.unpack(fmt, data)


def _read_cameras_binary(path: Path) -> Dict[int, Camera]:
    cams = {}
    with open(path, "rb") as f:
        (n,) = _unpack(f, "<Q", path, "header")
        for rec in range(n):
            cam_id, model_id, width, height = _unpack(f, "<iiQQ", path, f"camera record {rec}")
            where = f"camera record {rec} (camera {cam_id})"
            if model_id not in _MODEL_BY_ID:
                raise ValueError(f"{path}: {where}: unknown camera model id {model_id} (COLMAP's: 0-10)")
            model = _MODEL_BY_ID[model_id]
            params = _unpack(f, f"<{len(CAMERA_MODELS[model][1])}d", path, where)
            cams[cam_id] = _check_camera(path, where, cam_id, model, width, height, params)
        if f.read(1):
            raise ValueError(f"{path}: trailing bytes after {n} camera records")
    return cams


def _read_images_binary(path: Path) -> Dict[int, Image]:
    images = {}
    with open(path, "rb") as f:
        (n,) = _unpack(f, "<Q", path, "header")
        for rec in range(n):
            vals = _unpack(f, "<i7di", path, f"image record {rec}")
            img_id, cam_id = vals[0], vals[8]
            where = f"image record {rec} (image {img_id})"
            name = bytearray()
            while True:
                c = f.read(1)
                if not c:
                    raise ValueError(f"{path}: {where}: file ends inside the image name")
                if c == b"\x00":
                    break
                name += c
            (npts,) = _unpack(f, "<Q", path, where)
            raw = f.read(24 * npts)
            if len(raw) != 24 * npts:
                raise ValueError(f"{path}: {where}: file ends early (truncated)")
            rec_arr = np.frombuffer(raw, dtype=np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")]))
            qvec = _check_qvec(path, where, np.array(vals[1:5]))
            try:
                name_s = name.decode("utf-8")
            except UnicodeDecodeError:
                raise ValueError(f"{path}: {where}: the image name is not UTF-8") from None
            images[img_id] = Image(img_id, qvec, np.array(vals[5:8]), cam_id, name_s,
                                   np.stack([rec_arr["x"], rec_arr["y"]], axis=1).astype(np.float64),
                                   rec_arr["id"].astype(np.int64))
        if f.read(1):
            raise ValueError(f"{path}: trailing bytes after {n} image records")
    return images


def _read_points_binary(path: Path) -> Points3D:
    ids, xyz, rgb, err, tracks = [], [], [], [], []
    with open(path, "rb") as f:
        (n,) = _unpack(f, "<Q", path, "header")
        for rec in range(n):
            vals = _unpack(f, "<Q3d3BdQ", path, f"point record {rec}")
            where = f"point record {rec} (point {vals[0]})"
            ids.append(vals[0])
            xyz.append(vals[1:4])
            rgb.append(vals[4:7])
            err.append(vals[7])
            raw = f.read(8 * vals[8])
            if len(raw) != 8 * vals[8]:
                raise ValueError(f"{path}: {where}: file ends early (truncated)")
            tracks.append(np.frombuffer(raw, dtype="<i4").reshape(-1, 2).astype(np.int64))
        if f.read(1):
            raise ValueError(f"{path}: trailing bytes after {n} point records")
    if not ids:
        return Points3D.empty()
    xyz_a = np.array(xyz, dtype=np.float64)
    if not np.all(np.isfinite(xyz_a)):
        raise ValueError(f"{path}: point coordinates must be finite")
    return Points3D(np.array(ids, np.int64), xyz_a, np.array(rgb, np.uint8), np.array(err), tracks)


def _write_binary(model: ColmapModel, folder: Path) -> None:
    with open(folder / "cameras.bin", "wb") as f:
        f.write(struct.pack("<Q", len(model.cameras)))
        for cam in model.cameras.values():
            f.write(struct.pack("<iiQQ", cam.id, CAMERA_MODELS[cam.model][0], cam.width, cam.height))
            f.write(struct.pack(f"<{len(cam.params)}d", *[float(p) for p in cam.params]))
    with open(folder / "images.bin", "wb") as f:
        f.write(struct.pack("<Q", len(model.images)))
        for im in model.images.values():
            f.write(struct.pack("<i7di", im.id, *[float(v) for v in im.qvec], *[float(v) for v in im.tvec],
                                im.camera_id))
            f.write(im.name.encode("utf-8") + b"\x00")
            f.write(struct.pack("<Q", len(im.point3D_ids)))
            for (x, y), p in zip(im.xys, im.point3D_ids):
                f.write(struct.pack("<ddq", float(x), float(y), int(p)))
    pts = model.points
    with open(folder / "points3D.bin", "wb") as f:
        f.write(struct.pack("<Q", len(pts)))
        for k in range(len(pts)):
            track = pts.tracks[k] if k < len(pts.tracks) else np.zeros((0, 2), np.int64)
            f.write(struct.pack("<Q3d3BdQ", int(pts.ids[k]), *[float(v) for v in pts.xyz[k]],
                                *[int(v) for v in pts.rgb[k]], float(pts.error[k]), len(track)))
            f.write(np.ascontiguousarray(track, dtype="<i4").tobytes())


# ----------------------------------------------------------------------------- public
def read_model(folder, ext: Optional[str] = None) -> ColmapModel:
    """Read the sparse model in ``folder``: ``cameras``, ``images``, ``points3D`` as
    ``.bin`` (preferred when both exist) or ``.txt``; ``ext`` (``".bin"`` / ``".txt"``) forces
    one. A missing ``points3D`` file gives no points.

    Raises:
        FileNotFoundError: no ``cameras`` or ``images`` file (naming the folder).
        ValueError: a malformed entry (naming the file and the line or record), an unknown
            camera model, a quaternion that is not a unit quaternion (not a rotation), an
            image whose camera is not in ``cameras``.
    """
    folder = Path(folder)
    if ext is None:
        ext = ".bin" if (folder / "cameras.bin").is_file() else ".txt"
    if ext not in (".bin", ".txt"):
        raise ValueError(f"ext must be '.bin' or '.txt', got {ext!r}")
    for name in ("cameras", "images"):
        if not (folder / f"{name}{ext}").is_file():
            raise FileNotFoundError(f"{folder / (name + ext)} not found (a COLMAP sparse model needs cameras, "
                                    "images and points3D)")
    binary = ext == ".bin"
    cameras = (_read_cameras_binary if binary else _read_cameras_text)(folder / f"cameras{ext}")
    images_path = folder / f"images{ext}"
    images = (_read_images_binary if binary else _read_images_text)(images_path)
    for im in images.values():
        if im.camera_id not in cameras:
            raise ValueError(f"{images_path}: image {im.id} ({im.name}): camera {im.camera_id} is not in "
                             f"{folder / ('cameras' + ext)}")
    pts_path = folder / f"points3D{ext}"
    points = (_read_points_binary if binary else _read_points_text)(pts_path) if pts_path.is_file() \
        else Points3D.empty()
    return ColmapModel(cameras, images, points)


def write_model(model: ColmapModel, folder, ext: str = ".bin") -> Path:
    """Write ``model`` into ``folder`` (created) as ``cameras``, ``images``, ``points3D`` in
    COLMAP's text (``ext=".txt"``) or binary (``".bin"``) format. Returns ``Path(folder)``."""
    if ext not in (".bin", ".txt"):
        raise ValueError(f"ext must be '.bin' or '.txt', got {ext!r}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (_write_binary if ext == ".bin" else _write_text)(model, folder)
    return folder


def _w2c_opencv(c2w_gl: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """``(qvec, tvec)`` of COLMAP's world-to-camera transform of an OpenGL camera-to-world pose."""
    c2w = np.asarray(c2w_gl, dtype=np.float64) @ np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL -> OpenCV axes
    rot = c2w[:3, :3].T
    return rotmat_to_qvec(rot), -rot @ c2w[:3, 3]


def model_from_cameras(names: Sequence[str], poses: Sequence[np.ndarray], width: int, height: int,
                              params: Sequence[float], model: str = "PINHOLE", points=None) -> ColmapModel:
    """A :class:`ColmapModel` of one shared camera (``model``,
    ``params``) and images ``names`` at OpenGL camera-to-world ``poses`` (ids from 1 in this
    order); ``points`` ``(xyz [P, 3], rgb [P, 3] uint8, tracks)``
    (each point's track a list of ``(image index, uv)``; points without one are dropped) become ``points3D`` and each image's 2-D points."""
    cam = Camera(1, model, int(width), int(height), np.asarray(params, dtype=np.float64))
    obs: Dict[int, List[Tuple[np.ndarray, int]]] = {k: [] for k in range(len(names))}
    ids, xyz_l, rgb_l, tracks_l = [], [], [], []
    if points is not None:
        xyz, rgb, tracks = points
        pid = 0
        for p in range(len(xyz)):
            if not tracks[p]:
                continue
            pid += 1
            tr = []
            for k, uv in tracks[p]:
                tr.append((k + 1, len(obs[k])))
                obs[k].append((uv, pid))
            ids.append(pid)
            xyz_l.append(xyz[p])
            rgb_l.append(rgb[p])
            tracks_l.append(np.array(tr, dtype=np.int64).reshape(-1, 2))
    images = {}
    for k, (name, c2w) in enumerate(zip(names, poses)):
        q, t = _w2c_opencv(np.asarray(c2w, dtype=np.float64))
        xys = np.array([uv for uv, _ in obs[k]]).reshape(-1, 2)
        pids = np.array([p for _, p in obs[k]], dtype=np.int64)
        images[k + 1] = Image(k + 1, q, t, 1, name, xys, pids)
    if ids:
        pts = Points3D(np.array(ids, np.int64), np.array(xyz_l), np.array(rgb_l, np.uint8),
                               np.full(len(ids), 0.5), tracks_l)
    else:
        pts = Points3D.empty()
    return ColmapModel({1: cam}, images, pts)
