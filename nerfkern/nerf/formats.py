"""Dataset formats of real captures, read into the one dataset type the trainer consumes
(:class:`~nerfkern.nerf.data.NeRFDataset`), and the scene normalisation.

Formats (:func:`detect_format` picks one from the files of a folder, in this order):

* ``"blender"``: ``transforms_{train,val,test}.json`` (:func:`~nerfkern.nerf.data.load_blender`);
* ``"nerfstudio"``: one ``transforms.json`` (:func:`load_nerfstudio`);
* ``"colmap"``: a COLMAP sparse model (``sparse/0/``, ``sparse/`` or the folder itself) and
  ``images/`` (:func:`load_colmap`);
* ``"llff"``: ``poses_bounds.npy`` and ``images/`` (:func:`load_llff`).

Every loader returns OpenGL camera-to-world poses (cameras look down -z, +y up), per-image
intrinsics ``(fx, fy, cx, cy)`` and, for distorted cameras, the lens parameters: rays are
cast through the lens undistortion, never by resampling the images.

**Splits.** When every image sits in a ``train/``, ``val/`` or ``test/`` sub-folder (or, for
nerfstudio, the JSON lists ``train_filenames`` / ``val_filenames`` / ``test_filenames``),
those are the splits. Otherwise every 8th image in name order (the first included) is held
out as ``test`` (and ``val``), the others are ``train``, as the LLFF and Mip-NeRF 360
evaluations do; ``"all"`` is every image.

**Normalisation** (:func:`normalization_transform`; ``normalize=``): ``"none"``; ``"poses"``
(nerfstudio's ``auto_orient_and_center_poses`` with ``method="up"``, ``center_method="poses"``,
then its auto-scale: centre on the mean camera position, rotate the mean camera up vector onto
+z, scale so that the largest camera coordinate is 1); ``"llff"`` (the original NeRF code's
forward-facing recentring: scale by ``1 / (0.75 * min bound)``, then map the average camera
onto the identity). ``"auto"``: ``"none"`` for Blender, ``"llff"`` for LLFF, ``"poses"``
otherwise. The transform is computed from all images of the capture (every split gets the
same one) and returned as :attr:`NeRFDataset.transform`; passing it back as ``transform=``
reuses it exactly (the trainer stores it in the run's ``config.json``).

**Bounds.** COLMAP: each image's near/far are the 0.1 / 99.9 percentiles of the z-depths of
the points it observes; the dataset's ``near`` is 0.9 times the smallest, ``far`` 1.1 times
the largest; the scene box (``aabb``) is the 1-99 percentile box of the points grown by 10 %
per side. LLFF: ``0.9 *`` the smallest and the largest of the file's bounds (NDC: 0 and 1).
Without points or bounds: ``near = 0.01 r``, ``far = 4 r`` with ``r`` the largest camera
distance from the origin after normalisation. All scale with the normalisation.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np
import torch

from nerfkern._checks import check_bool, check_int

from . import colmap as _colmap
from .data import NeRFDataset, _block_mean, _read_image, _read_json, load_blender

__all__ = ["FORMATS", "NORMALIZATIONS", "detect_format", "load_dataset", "load_colmap", "load_nerfstudio",
           "load_llff", "normalization_transform", "apply_transform", "split_indices"]

#: The dataset formats, in :func:`detect_format`'s order.
FORMATS = ("blender", "nerfstudio", "colmap", "llff")
#: The scene normalisations.
NORMALIZATIONS = ("auto", "none", "poses", "llff")
_SPLITS = ("train", "val", "test")
_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".JPG", ".JPEG", ".PNG")
_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV <-> OpenGL camera axes


# ----------------------------------------------------------------------------- detection
def detect_format(root) -> str:
    """The format of the dataset folder ``root`` (see the module docstring).

    Raises:
        FileNotFoundError: ``root`` is not a directory.
        ValueError: no known format's files are there (the message lists what was looked for).
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset root {root} is not a directory")
    if (root / "transforms_train.json").is_file():
        return "blender"
    if (root / "transforms.json").is_file():
        return "nerfstudio"
    if _colmap.find_model(root) is not None:
        return "colmap"
    if (root / "poses_bounds.npy").is_file():
        return "llff"
    raise ValueError(f"{root}: no dataset found: expected transforms_train.json (Blender), transforms.json "
                     "(nerfstudio), sparse/0/cameras.bin|txt (COLMAP) or poses_bounds.npy (LLFF)")


def split_indices(names: Sequence[str], split: str) -> List[int]:
    """Indices of ``names`` (image paths, in the dataset's order) in ``split``: by their
    ``train/``, ``val/``, ``test/`` folder when every name has one, else every 8th name in
    sorted order is ``test`` / ``val`` and the rest ``train``; ``"all"``: every index."""
    n = len(names)
    if split == "all":
        return list(range(n))
    firsts = [Path(nm).parts[0] if len(Path(nm).parts) > 1 else "" for nm in names]
    if n and all(f in _SPLITS for f in firsts):
        return [k for k in range(n) if firsts[k] == split]
    order = sorted(range(n), key=lambda k: names[k])
    held = {order[k] for k in range(0, n, 8)}
    if split in ("test", "val"):
        return sorted(held)
    if split == "train":
        return [k for k in range(n) if k not in held]
    return []


# ----------------------------------------------------------------------------- normalisation
def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation taking unit vector ``a`` onto unit vector ``b`` (Rodrigues)."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1.0 + 1e-8:  # opposite: a half turn about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1.0 + c)


def normalization_transform(poses: np.ndarray, method: str, bounds: Optional[np.ndarray] = None) -> np.ndarray:
    """The ``[4, 4]`` similarity ``T`` (``T[:3, :3] = s R``) of a normalisation method over
    OpenGL camera-to-world ``poses [N, 4, 4]`` (see the module docstring); ``bounds`` are the
    LLFF near/far values (``"llff"`` only)."""
    poses = np.asarray(poses, dtype=np.float64)
    if method == "none":
        return np.eye(4)
    centres = poses[:, :3, 3]
    if method == "poses":
        centre = centres.mean(axis=0)
        up = poses[:, :3, 1].mean(axis=0)
        rot = _rotation_between(up, np.array([0.0, 0.0, 1.0])) if np.linalg.norm(up) > 1e-9 else np.eye(3)
        t = np.eye(4)
        t[:3, :3], t[:3, 3] = rot, -rot @ centre
        extent = float(np.abs((centres - centre) @ rot.T).max()) if len(poses) > 1 else 0.0
        s = 1.0 / extent if extent > 1e-12 else 1.0
        return np.diag([s, s, s, 1.0]) @ t
    if method == "llff":
        s = 1.0 if bounds is None or not np.all(np.isfinite(bounds)) or bounds.min() <= 0 \
            else 1.0 / (0.75 * float(bounds.min()))
        z = poses[:, :3, 2].sum(axis=0)
        z /= np.linalg.norm(z)
        y_up = poses[:, :3, 1].sum(axis=0)
        x = np.cross(y_up, z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        avg = np.eye(4)
        avg[:3, 0], avg[:3, 1], avg[:3, 2], avg[:3, 3] = x, y, z, s * centres.mean(axis=0)
        return np.linalg.inv(avg) @ np.diag([s, s, s, 1.0])
    raise ValueError(f"normalize must be one of {list(NORMALIZATIONS)}, got {method!r}")


def _transform_matrix(transform) -> np.ndarray:
    """A stored transform (12 numbers, the rows of ``[3, 4]``) as ``[4, 4]``; ValueError otherwise."""
    arr = np.asarray(transform, dtype=np.float64).reshape(-1)
    if arr.shape != (12,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"transform must be 12 finite numbers (the rows of a 3x4 similarity), got {transform!r}")
    t = np.eye(4)
    t[:3] = arr.reshape(3, 4)
    det = float(np.linalg.det(t[:3, :3]))
    s = math.copysign(abs(det) ** (1.0 / 3.0), det) if det else 0.0
    if s <= 0 or not np.allclose(t[:3, :3].T @ t[:3, :3] / (s * s), np.eye(3), atol=1e-6):
        raise ValueError(f"transform must be a similarity (a positive scale times a rotation), got {transform!r}")
    return t


def apply_transform(transform: np.ndarray, poses: np.ndarray, points: Optional[np.ndarray] = None):
    """``(poses', points', s)``: camera-to-world ``poses [N, 4, 4]`` and ``points [P, 3]`` under
    the similarity ``transform [4, 4]``; the rotation blocks stay orthonormal (the scale ``s``
    moves the centres only)."""
    s = float(np.cbrt(np.linalg.det(transform[:3, :3])))
    rot = transform[:3, :3] / s
    out = poses.copy()
    out[:, :3, :3] = rot @ poses[:, :3, :3]
    out[:, :3, 3] = poses[:, :3, 3] @ transform[:3, :3].T + transform[:3, 3]
    pts = None if points is None else points @ transform[:3, :3].T + transform[:3, 3]
    return out, pts, s


def _check_rotation(rot: np.ndarray, where: str) -> None:
    if not (np.allclose(rot.T @ rot, np.eye(3), atol=1e-3) and np.linalg.det(rot) > 0):
        raise ValueError(f"{where}: the rotation block of the pose is not a rotation (orthonormal with det +1): "
                         f"{np.round(rot, 6).tolist()}")


# ----------------------------------------------------------------------------- assembling
class _Frames:
    """What a format's parser collects over all images before the split is taken."""

    def __init__(self, root: Path, fmt: str):
        self.root, self.format = root, fmt
        self.names: List[str] = []          # image path relative to the images folder / root
        self.paths: List[Path] = []         # full-resolution image files
        self.poses: List[np.ndarray] = []   # OpenGL c2w, float64
        self.intr: List[Tuple[float, float, float, float]] = []
        self.sizes: List[Tuple[int, int]] = []  # (width, height) of the camera
        self.dist: List[np.ndarray] = []    # 8 values
        self.fisheye: List[bool] = []
        self.masks: List[Optional[Path]] = []
        self.where: List[str] = []          # the entry that defines each image, for messages
        self.bounds: Optional[np.ndarray] = None   # [N, 2] z-depth bounds (LLFF)
        self.points: Optional[np.ndarray] = None
        self.point_colors: Optional[np.ndarray] = None
        self.point_depths: Optional[List[np.ndarray]] = None  # per image: ids of observed points

    def add(self, name, path, c2w, intr, size, dist=None, fisheye=False, mask=None, where=""):
        self.names.append(name)
        self.paths.append(path)
        self.poses.append(c2w)
        self.intr.append(intr)
        self.sizes.append(size)
        self.dist.append(np.zeros(8) if dist is None else np.asarray(dist, dtype=np.float64))
        self.fisheye.append(bool(fisheye))
        self.masks.append(mask)
        self.where.append(where)


def _downscaled_path(path: Path, images_dir: Path, k: int) -> Optional[Path]:
    """``images_{k}/<same relative path>`` beside ``images_dir`` if that file exists."""
    try:
        rel = path.relative_to(images_dir)
    except ValueError:
        return None
    cand = images_dir.with_name(f"{images_dir.name}_{k}") / rel
    return cand if cand.is_file() else None


def _load_image_set(fr: _Frames, idx: List[int], downscale: int, white_background: bool, dtype,
                    images_dir: Optional[Path]):
    """Images (composited), alphas, masks of the frames ``idx`` and their per-image intrinsics
    scale; checks each image's size against its camera's."""
    n = len(idx)
    images = alphas = masks = None
    scales = []
    size0 = None
    for out_k, k in enumerate(idx):
        path = fr.paths[k]
        if not path.is_file():
            raise FileNotFoundError(f"{fr.where[k]}: image file {path} not found")
        cam_w, cam_h = fr.sizes[k]
        small = _downscaled_path(path, images_dir, downscale) if (downscale > 1 and images_dir) else None
        rgb, alpha = _read_image(small or path)
        h, w = rgb.shape[:2]
        if small is None:
            if (w, h) != (cam_w, cam_h):
                raise ValueError(f"{path}: image size {w}x{h} does not match its camera's {cam_w}x{cam_h} "
                                 f"({fr.where[k]})")
            if downscale > 1:
                if h % downscale or w % downscale:
                    raise ValueError(f"{path}: downscale={downscale} does not divide the image size {w}x{h} "
                                     f"(width x height), and there is no {images_dir.name}_{downscale}/ folder")
        else:
            if abs(w - cam_w / downscale) > 1 or abs(h - cam_h / downscale) > 1:
                raise ValueError(f"{small}: image size {w}x{h} is not its camera's {cam_w}x{cam_h} / {downscale} "
                                 f"({fr.where[k]})")
        rgb = rgb * alpha[..., None] + (1.0 - alpha[..., None]) if white_background else rgb * alpha[..., None]
        if small is None and downscale > 1:
            rgb, alpha = _block_mean(rgb, downscale), _block_mean(alpha, downscale)
        hh, ww = rgb.shape[:2]
        scales.append((ww / cam_w, hh / cam_h))
        mask = None
        if fr.masks[k] is not None:
            mp = fr.masks[k]
            small_m = _downscaled_path(mp, mp.parent, downscale) if downscale > 1 else None
            if not mp.is_file():
                raise FileNotFoundError(f"{fr.where[k]}: mask file {mp} not found")
            m_rgb, m_a = _read_image(small_m or mp)
            m = m_rgb.mean(axis=-1) * m_a
            if m.shape == (cam_h, cam_w) and downscale > 1:
                m = _block_mean(m, downscale)
            mask = m
            if m.shape != (hh, ww):
                raise ValueError(f"{mp}: mask size {m.shape[1]}x{m.shape[0]} does not match the image's {ww}x{hh}")
        if images is None:
            size0 = (hh, ww)
            images = torch.empty((n, hh, ww, 3), dtype=dtype)
            alphas = torch.empty((n, hh, ww), dtype=dtype)
        elif (hh, ww) != size0:
            raise ValueError(f"{path} ({fr.where[k]}): image size {ww}x{hh} differs from {size0[1]}x{size0[0]} of "
                             f"{fr.paths[idx[0]]} ({fr.where[idx[0]]}): images of different sizes in one split are "
                             f"not supported (the dataset's images are one [N, H, W, 3] tensor; resize them to one size)")
        if mask is not None:
            if masks is None:
                masks = torch.ones((n, hh, ww), dtype=dtype)
            masks[out_k] = torch.from_numpy(m)
        images[out_k] = torch.from_numpy(rgb)
        alphas[out_k] = torch.from_numpy(alpha)
    return images, alphas, masks, scales


def _camera_bounds(poses: np.ndarray) -> Tuple[float, float]:
    r = float(np.linalg.norm(poses[:, :3, 3], axis=1).max()) if len(poses) else 1.0
    r = max(r, 1e-6)
    return 0.01 * r, 4.0 * r


def _assemble(fr: _Frames, split: str, downscale: int, white_background: bool, dtype, normalize: str,
              transform, ndc: bool, images_dir: Optional[Path], split_of=None) -> NeRFDataset:
    n_all = len(fr.names)
    if n_all == 0:
        raise ValueError(f"{fr.root}: the dataset has no images")
    poses = np.stack(fr.poses)
    if transform is not None:
        t = _transform_matrix(transform)
    else:
        method = normalize
        if method == "auto":
            method = "llff" if fr.format == "llff" else "poses"
        t = normalization_transform(poses, method, None if fr.bounds is None else fr.bounds)
    poses, points, s = apply_transform(t, poses, fr.points)
    idx = split_of(split) if split_of is not None else split_indices(fr.names, split)
    if not idx:
        raise ValueError(f"{fr.root}: split {split!r} has no images ({n_all} images in all; splits: train, val, "
                         "test by folder, else every 8th image held out; or 'all')")

    # near / far / box in the normalised world
    aabb = None
    if ndc:
        near, far = 0.0, 1.0
    elif fr.bounds is not None:
        near, far = 0.9 * float(fr.bounds.min()) * s, float(fr.bounds.max()) * s
    elif points is not None and len(points) > 0:
        nears, fars = [], []
        for k in range(n_all):
            ids = fr.point_depths[k] if fr.point_depths is not None else None
            pts = points if ids is None or len(ids) == 0 else points[ids]
            z = -(pts - poses[k, :3, 3]) @ poses[k, :3, 2]  # OpenGL: in front is -z
            z = z[z > 0]
            if len(z):
                nears.append(np.percentile(z, 0.1))
                fars.append(np.percentile(z, 99.9))
        if nears:
            near, far = 0.9 * float(min(nears)), 1.1 * float(max(fars))
        else:
            near, far = _camera_bounds(poses)
        lo, hi = np.percentile(points, 1, axis=0), np.percentile(points, 99, axis=0)
        pad = 0.1 * np.maximum(hi - lo, 1e-6)
        aabb = tuple(float(v) for v in np.concatenate([lo - pad, hi + pad]))
    else:
        near, far = _camera_bounds(poses)
    if not near < far:
        far = near * 4.0 + 1e-6

    images, alphas, masks, scales = _load_image_set(fr, idx, downscale, white_background, dtype, images_dir)
    h, w = images.shape[1:3]
    intr = np.array([fr.intr[k] for k in idx], dtype=np.float64)
    sc = np.array(scales)
    intr[:, 0] *= sc[:, 0]
    intr[:, 2] *= sc[:, 0]
    intr[:, 1] *= sc[:, 1]
    intr[:, 3] *= sc[:, 1]
    dist = np.stack([fr.dist[k] for k in idx])
    fish = np.array([fr.fisheye[k] for k in idx])
    sel_poses = torch.from_numpy(poses[idx]).to(dtype)
    focal = float(intr[0, 0])
    return NeRFDataset(
        images=images, alphas=alphas, poses=sel_poses, height=int(h), width=int(w), focal=focal,
        near=float(near), far=float(far),
        file_names=[fr.names[k] for k in idx],
        camera_angle_x=2.0 * math.atan(0.5 * w / focal), split=split, root=fr.root, aabb=aabb,
        intrinsics=torch.from_numpy(intr),
        distortion=torch.from_numpy(dist) if np.any(dist != 0) else None,
        fisheye=torch.from_numpy(fish) if np.any(fish) else None,
        masks=masks,
        points=None if points is None else torch.from_numpy(points),
        point_colors=None if fr.point_colors is None else torch.from_numpy(fr.point_colors),
        ndc=ndc, transform=tuple(float(v) for v in t[:3].reshape(-1)), format=fr.format)


def _common_args(root, split, downscale, white_background, dtype, normalize):
    if not isinstance(root, (str, Path)):
        raise TypeError(f"root must be a str or pathlib.Path, got {type(root).__name__}")
    if not isinstance(split, str) or not split:
        raise TypeError(f"split must be a non-empty str, got {split!r}")
    check_int("downscale", downscale, ge=1)
    check_bool("white_background", white_background)
    if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise TypeError(f"dtype must be a floating torch.dtype, got {dtype!r}")
    if normalize not in NORMALIZATIONS:
        raise ValueError(f"normalize must be one of {list(NORMALIZATIONS)}, got {normalize!r}")
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset root {root} does not exist or is not a directory")
    return root


# ----------------------------------------------------------------------------- COLMAP
def load_colmap(root, split: str = "train", downscale: int = 1, white_background: bool = True,
                dtype: torch.dtype = torch.float32, *, normalize: str = "auto", transform=None,
                images: str = "images", model: Optional[str] = None) -> NeRFDataset:
    """Load a COLMAP capture: the sparse model (:func:`nerfkern.nerf.colmap.find_model`, or
    ``root / model``) and the images under ``root / images`` (``images_{downscale}/`` when it
    exists, else box-averaged in memory), in image-id order.

    Each image's world-to-camera ``(q, t)`` becomes the camera-to-world ``[R^T | -R^T t]``,
    converted from OpenCV to OpenGL axes (``c2w @ diag(1, -1, -1, 1)``). Camera models:
    :data:`nerfkern.nerf.colmap.SUPPORTED_MODELS`. The sparse points are kept
    (:attr:`NeRFDataset.points`) and set ``near``, ``far`` and ``aabb`` (module docstring).

    Raises:
        FileNotFoundError: no model, a missing image (naming the file and the image entry).
        ValueError: malformed model files, an unsupported camera model, an image whose size
            is not its camera's, a bad split (each naming the file and the entry).
    """
    root = _common_args(root, split, downscale, white_background, dtype, normalize)
    folder = root / model if model is not None else _colmap.find_model(root)
    if folder is None or not folder.is_dir():
        raise FileNotFoundError(f"{root}: no COLMAP sparse model (cameras.bin or cameras.txt in {root}, "
                                f"{root / 'sparse' / '0'} or {root / 'sparse'})")
    m = _colmap.read_model(folder)
    ext = ".bin" if (folder / "cameras.bin").is_file() else ".txt"
    images_dir = root / images
    fr = _Frames(root, "colmap")
    id_to_row = {int(pid): row for row, pid in enumerate(m.points.ids)}
    observed = []
    for im in sorted(m.images.values(), key=lambda im: im.id):
        cam = m.cameras[im.camera_id]
        where = f"{folder / ('images' + ext)}: image {im.id} ({im.name}), camera {cam.id}"
        try:
            kind, params = _colmap.camera_distortion(cam)
        except ValueError as exc:
            raise ValueError(f"{folder / ('cameras' + ext)}: {exc}") from None
        w2c = im.world_to_camera()
        c2w = np.eye(4)
        c2w[:3, :3] = w2c[:3, :3].T
        c2w[:3, 3] = -w2c[:3, :3].T @ w2c[:3, 3]
        c2w = c2w @ _FLIP
        dist = np.zeros(8)
        dist[:len(params)] = params
        fr.add(im.name, images_dir / im.name, c2w, cam.intrinsics(), (cam.width, cam.height), dist,
               kind == "fisheye", None, where)
        observed.append(np.array([id_to_row[int(p)] for p in im.point3D_ids if int(p) in id_to_row], dtype=np.int64))
    if len(m.points):
        fr.points, fr.point_colors, fr.point_depths = m.points.xyz.copy(), m.points.rgb.copy(), observed
    return _assemble(fr, split, downscale, white_background, dtype, normalize, transform, False, images_dir)


# ----------------------------------------------------------------------------- nerfstudio
_NS_MODELS = {"SIMPLE_PINHOLE": "pinhole", "PINHOLE": "pinhole", "SIMPLE_RADIAL": "opencv", "RADIAL": "opencv",
              "OPENCV": "opencv", "OPENCV_FISHEYE": "fisheye"}
_NS_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "k3", "k4", "p1", "p2", "camera_model")


def _ns_number(json_path: Path, where: str, key: str, value, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{json_path}: {where}: {key!r} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise ValueError(f"{json_path}: {where}: {key!r} must be > 0, got {value!r}")
    return float(value)


def load_nerfstudio(root, split: str = "train", downscale: int = 1, white_background: bool = True,
                    dtype: torch.dtype = torch.float32, *, normalize: str = "auto", transform=None) -> NeRFDataset:
    """Load a nerfstudio capture: ``root / "transforms.json"``.

    Intrinsics ``fl_x``, ``fl_y``, ``cx``, ``cy``, ``w``, ``h``, the distortion ``k1``-``k4``,
    ``p1``, ``p2`` and ``camera_model`` (``OPENCV``, ``OPENCV_FISHEYE``, also ``PINHOLE``,
    ``SIMPLE_PINHOLE``, ``SIMPLE_RADIAL``, ``RADIAL``; default ``OPENCV``) are read at the top
    level and may be overridden per frame. Each frame has ``file_path`` (relative to ``root``)
    and the OpenGL camera-to-world ``transform_matrix``; ``mask_path`` (0: ignore the pixel)
    is optional. The sparse points (:attr:`NeRFDataset.points`: the scene box, near/far, a
    splatting model's start) come from ``ply_file_path`` when the JSON has it (a PLY file
    relative to ``root``, :func:`nerfkern.nerf.pointcloud.read_points_ply`; ``ns-process-data``
    writes it in the poses' world, ``applied_transform`` already applied, so it is read as it
    is; points without colours get grey), else from a COLMAP model beside the file
    (``colmap/sparse/0`` or ``sparse/0``), to which ``applied_transform`` (``[3, 4]``, the
    transform nerfstudio applied to the COLMAP world; checked) is applied, so they sit in the
    poses' world. Either way they then take the normalisation of the poses. Downscaling reads
    ``images_{k}/`` beside the image folder when present.
    """
    root = _common_args(root, split, downscale, white_background, dtype, normalize)
    json_path = root / "transforms.json"
    if not json_path.is_file():
        raise FileNotFoundError(f"{json_path} not found")
    meta = _read_json(json_path)
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise ValueError(f"{json_path}: 'frames' must be a non-empty list")
    applied = None
    if "applied_transform" in meta:
        try:
            applied = np.array(meta["applied_transform"], dtype=np.float64)
        except (TypeError, ValueError):
            applied = None
        if applied is None or applied.shape != (3, 4) or not np.all(np.isfinite(applied)):
            raise ValueError(f"{json_path}: 'applied_transform' must be a 3x4 array of numbers")
    fr = _Frames(root, "nerfstudio")
    image_dirs = set()
    for k, frame in enumerate(frames):
        where = f"frames[{k}]"
        if not isinstance(frame, dict):
            raise ValueError(f"{json_path}: {where} must be an object")
        vals = {key: frame.get(key, meta.get(key)) for key in _NS_KEYS}
        model = vals["camera_model"] or "OPENCV"
        if model not in _NS_MODELS:
            raise ValueError(f"{json_path}: {where}: unknown camera_model {model!r} (supported: "
                             f"{', '.join(_NS_MODELS)})")
        for key in ("fl_x", "fl_y", "w", "h"):
            if vals[key] is None and not (key == "fl_y" and vals["fl_x"] is not None):
                raise ValueError(f"{json_path}: {where}: missing {key!r} (at the top level or in the frame)")
        fx = _ns_number(json_path, where, "fl_x", vals["fl_x"], True)
        fy = _ns_number(json_path, where, "fl_y", vals["fl_y"] if vals["fl_y"] is not None else fx, True)
        wv = _ns_number(json_path, where, "w", vals["w"], True)
        hv = _ns_number(json_path, where, "h", vals["h"], True)
        if wv != int(wv) or hv != int(hv):
            raise ValueError(f"{json_path}: {where}: 'w' and 'h' must be whole numbers of pixels")
        cx = _ns_number(json_path, where, "cx", vals["cx"]) if vals["cx"] is not None else wv / 2.0
        cy = _ns_number(json_path, where, "cy", vals["cy"]) if vals["cy"] is not None else hv / 2.0
        d = {key: _ns_number(json_path, where, key, vals[key]) if vals[key] is not None else 0.0
             for key in ("k1", "k2", "k3", "k4", "p1", "p2")}
        kind = _NS_MODELS[model]
        if kind == "fisheye":
            dist = [d["k1"], d["k2"], d["k3"], d["k4"], 0, 0, 0, 0]
        elif kind == "opencv":
            if d["k4"] != 0.0:
                raise ValueError(f"{json_path}: {where}: 'k4' is a parameter of OPENCV_FISHEYE, not {model}")
            dist = [d["k1"], d["k2"], d["p1"], d["p2"], d["k3"], 0, 0, 0]
        else:
            dist = None
        fp = frame.get("file_path")
        if not isinstance(fp, str) or not fp:
            raise ValueError(f"{json_path}: {where}: 'file_path' must be a non-empty string, got {fp!r}")
        if "transform_matrix" not in frame:
            raise ValueError(f"{json_path}: {where}: missing key 'transform_matrix'")
        from .data import _read_matrix

        c2w = _read_matrix(frame["transform_matrix"], f"{json_path}: {where} ({fp})")
        mp = frame.get("mask_path")
        if mp is not None and (not isinstance(mp, str) or not mp):
            raise ValueError(f"{json_path}: {where}: 'mask_path' must be a non-empty string, got {mp!r}")
        path = root / fp
        image_dirs.add(path.parent)
        fr.add(Path(fp).as_posix(), path, c2w,
               (fx, fy, cx, cy), (int(wv), int(hv)), dist, kind == "fisheye", None if mp is None else root / mp,
               f"{json_path}: {where} ({fp})")
    ply = meta.get("ply_file_path")
    if ply is not None and (not isinstance(ply, str) or not ply):
        raise ValueError(f"{json_path}: 'ply_file_path' must be a non-empty string, got {ply!r}")
    model_dir = None if ply is not None else (
        _colmap.find_model(root / "colmap") or (_colmap.find_model(root) if (root / "sparse").is_dir() else None))
    if ply is not None:  # written in the poses' world (applied_transform included), as ns-process-data does
        from .pointcloud import read_points_ply

        ply_path = root / ply
        if not ply_path.is_file():
            raise FileNotFoundError(f"{json_path}: 'ply_file_path' names {ply_path}, which does not exist")
        xyz, rgb = read_points_ply(ply_path)
        if len(xyz):
            fr.points = xyz
            fr.point_colors = rgb if rgb is not None else np.full((len(xyz), 3), 128, dtype=np.uint8)
    if model_dir is not None:
        pts = _colmap.read_model(model_dir).points
        if len(pts):
            xyz = pts.xyz
            if applied is not None:
                xyz = xyz @ applied[:, :3].T + applied[:, 3]
            fr.points, fr.point_colors = xyz, pts.rgb.copy()
    split_of = None
    lists = {s: meta.get(f"{s}_filenames") for s in _SPLITS}
    if any(v is not None for v in lists.values()):
        by_name = {}
        for k, frame in enumerate(frames):
            by_name[str(Path(frame["file_path"]))] = k

        def _split_of(s):
            if s == "all":
                return list(range(len(frames)))
            names = lists.get(s if s != "val" or lists.get("val") is not None else "test")
            if names is None:
                return []
            out = []
            for nm in names:
                key = str(Path(nm))
                if key not in by_name:
                    raise ValueError(f"{json_path}: '{s}_filenames' names {nm!r}, which no frame's file_path is")
                out.append(by_name[key])
            return out

        split_of = _split_of
    images_dir = image_dirs.pop() if len(image_dirs) == 1 else None
    return _assemble(fr, split, downscale, white_background, dtype, normalize, transform, False, images_dir,
                     split_of)


# ----------------------------------------------------------------------------- LLFF
def load_llff(root, split: str = "train", downscale: int = 1, white_background: bool = True,
              dtype: torch.dtype = torch.float32, *, normalize: str = "auto", transform=None,
              ndc: bool = False) -> NeRFDataset:
    """Load an LLFF forward-facing capture: ``root / "poses_bounds.npy"`` (``[N, 17]``: a
    ``[3, 5]`` matrix per image, row-major, whose columns are the camera's down, right and
    backward axes, its centre and ``(height, width, focal)``; then the image's near and far
    depth bounds) and the images of ``root / "images"`` in name order (``images_{k}/`` when
    downscaling, if present).

    The axes are turned into OpenGL's (right, up, backward) as the original NeRF code does.
    ``ndc=True`` gives its normalised-device-coordinate rays (:func:`~nerfkern.nerf.cameras.ndc_rays`
    with the near plane at 1, after the ``"llff"`` normalisation), ``near = 0``, ``far = 1``.
    """
    root = _common_args(root, split, downscale, white_background, dtype, normalize)
    check_bool("ndc", ndc)
    if ndc and transform is None and normalize not in ("auto", "llff"):
        raise ValueError(f"ndc=True needs the 'llff' normalisation (the mean camera looking down -z, the nearest "
                         f"bound at 1 / 0.75), got normalize={normalize!r}")
    path = root / "poses_bounds.npy"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found")
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise ValueError(f"{path}: cannot read ({exc})") from None
    if arr.ndim != 2 or arr.shape[1] != 17 or arr.shape[0] == 0:
        raise ValueError(f"{path}: expected an array of shape [N, 17], got {list(arr.shape)}")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{path}: contains non-finite values")
    images_dir = root / "images"
    if not images_dir.is_dir():
        raise FileNotFoundError(f"{images_dir} not found (LLFF images)")
    files = sorted(p for p in images_dir.iterdir() if p.suffix in _IMAGE_EXTS)
    if len(files) != len(arr):
        raise ValueError(f"{path}: {len(arr)} poses but {len(files)} images in {images_dir}")
    fr = _Frames(root, "llff")
    bounds = arr[:, 15:17]
    for k, (row, f) in enumerate(zip(arr, files)):
        where = f"{path}: row {k} ({f.name})"
        m = row[:15].reshape(3, 5)
        hh, ww, focal = m[:, 4]
        if focal <= 0 or hh < 1 or ww < 1:
            raise ValueError(f"{where}: height, width, focal must be positive, got {m[:, 4].tolist()}")
        if not 0 < bounds[k, 0] < bounds[k, 1]:
            raise ValueError(f"{where}: the bounds must satisfy 0 < near < far, got {bounds[k].tolist()}")
        rot = np.stack([m[:, 1], -m[:, 0], m[:, 2]], axis=1)
        _check_rotation(rot, where)
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = rot, m[:, 3]
        fr.add(f.name, f, c2w, (focal, focal, ww / 2.0, hh / 2.0), (int(round(ww)), int(round(hh))), None, False,
               None, where)
    fr.bounds = bounds
    return _assemble(fr, split, downscale, white_background, dtype, normalize, transform, ndc, images_dir)


# ----------------------------------------------------------------------------- dispatch
def load_dataset(root, split: str = "train", *, format: str = "auto", downscale: int = 1,
                 white_background: bool = True, dtype: torch.dtype = torch.float32, load_depth: bool = False,
                 normalize: str = "auto", transform=None, ndc: bool = False) -> NeRFDataset:
    """Load one split of the dataset at ``root`` in ``format`` (``"auto"``: :func:`detect_format`).

    ``normalize`` / ``transform`` as in the module docstring (Blender: ``"auto"`` is
    ``"none"``); ``ndc`` (LLFF only) the NDC rays; ``load_depth`` (Blender only) its depth maps.
    Returns a :class:`~nerfkern.nerf.data.NeRFDataset` whose ``format`` is the format read
    and whose ``transform`` is the normalisation applied (None: none).
    """
    if format not in ("auto",) + FORMATS:
        raise ValueError(f"format must be one of {['auto', *FORMATS]}, got {format!r}")
    if normalize not in NORMALIZATIONS:
        raise ValueError(f"normalize must be one of {list(NORMALIZATIONS)}, got {normalize!r}")
    check_bool("ndc", ndc)
    fmt = detect_format(root) if format == "auto" else format
    if ndc and fmt != "llff":
        raise ValueError(f"ndc=True needs an LLFF (forward-facing) dataset, got format {fmt!r}")
    if fmt == "blender":
        ds = load_blender(root, split, downscale=downscale, white_background=white_background, dtype=dtype,
                          load_depth=load_depth)
        method = "none" if normalize == "auto" else normalize
        if transform is None and method == "none":
            return ds
        t = _transform_matrix(transform) if transform is not None else _blender_transform(Path(root), method)
        poses, _, s = apply_transform(t, ds.poses.to(torch.float64).numpy(), None)
        ds.poses = torch.from_numpy(poses).to(dtype)
        ds.near, ds.far = ds.near * s, ds.far * s
        if ds.depths is not None:
            ds.depths = ds.depths * s
        if ds.aabb is not None:  # the box of the transformed corners
            lo, hi = np.array(ds.aabb[:3]), np.array(ds.aabb[3:])
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            c = corners @ t[:3, :3].T + t[:3, 3]
            ds.aabb = tuple(float(v) for v in np.concatenate([c.min(0), c.max(0)]))
        ds.transform = tuple(float(v) for v in t[:3].reshape(-1))
        return ds
    if load_depth:
        raise ValueError(f"load_depth=True needs a Blender-format dataset (depth maps), got format {fmt!r}")
    if fmt == "colmap":
        return load_colmap(root, split, downscale, white_background, dtype, normalize=normalize, transform=transform)
    if fmt == "nerfstudio":
        return load_nerfstudio(root, split, downscale, white_background, dtype, normalize=normalize,
                               transform=transform)
    return load_llff(root, split, downscale, white_background, dtype, normalize=normalize, transform=transform,
                     ndc=ndc)


def _blender_transform(root: Path, method: str) -> np.ndarray:
    """The normalisation of a Blender dataset over the poses of all its splits."""
    poses = []
    for s in _SPLITS:
        p = root / f"transforms_{s}.json"
        if p.is_file():
            meta = _read_json(p)
            poses += [np.array(f["transform_matrix"], dtype=np.float64) for f in meta.get("frames", [])]
    return normalization_transform(np.stack(poses), method)
