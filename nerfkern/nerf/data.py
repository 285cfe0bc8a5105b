"""The one dataset type of every format (:class:`NeRFDataset`: images, OpenGL poses, per-image
intrinsics, lens distortion, masks, sparse points, bounds; the other formats' loaders are in
:mod:`nerfkern.nerf.formats`) and the loader of the Blender synthetic NeRF dataset format.

A dataset root contains ``transforms_{split}.json`` files (``split`` is usually
``train``, ``val`` or ``test``) of the form::

    {
        "camera_angle_x": 0.6911112070083618,          # horizontal FOV, radians
        "near": 2.0, "far": 6.0,                       # optional z-depth bounds (default 2, 6)
        "aabb": [xmin, ymin, zmin, xmax, ymax, zmax],  # optional scene box
        "frames": [
            {"file_path": "./train/r_0",                 # relative to root, no extension
             "transform_matrix": [[...4 numbers...], ...4 rows...]},   # OpenGL c2w
            ...
        ]
    }

and RGBA PNG images at ``root / (file_path + ".png")``.  The poses are camera-to-world
matrices in the OpenGL/Blender camera convention of :mod:`nerfkern.nerf.cameras`, so
``get_rays(ds.height, ds.width, ds.focal, ds.poses[k])`` gives the rays of image ``k``
(ray ``j * width + i`` <-> ``ds.images[k, j, i]``).  The built-in scene of
:mod:`nerfkern.nerf.scene` is written in this format, with its bounding box as ``aabb``;
the loader returns the box as :attr:`BlenderDataset.aabb`, so the scene's bounds travel
with the dataset.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError

from nerfkern._checks import check_bool, check_int, check_real

from .bounds import check_aabb
from .cameras import BLENDER_FAR, BLENDER_NEAR, focal_from_fov, get_rays

__all__ = ["NeRFDataset", "BlenderDataset", "load_blender", "resolve_image_path", "depth_path", "has_depth_maps",
           "distorted_rays"]


@dataclass
class NeRFDataset:
    """One split of a dataset, fully loaded in memory: what the trainer and the evaluation
    consume, whatever the format on disk (Blender, COLMAP, nerfstudio, LLFF; see
    :mod:`nerfkern.nerf.formats`).

    Attributes:
        images: ``[N, H, W, 3]`` RGB in ``[0, 1]`` (``dtype`` of :func:`load_blender`),
            composited on white (``rgb * a + (1 - a)``) or black (``rgb * a``).
        alphas: ``[N, H, W]`` alpha (coverage) in ``[0, 1]``, 1 for images without alpha.
        poses: ``[N, 4, 4]`` OpenGL camera-to-world matrices (same dtype as ``images``).
        height, width: image size in pixels after downscaling.
        focal: focal length in pixels after downscaling (``0.5 * width / tan(0.5 *
            camera_angle_x)``); the principal point is the image centre. For datasets with
            per-image intrinsics, the first image's ``fx``.
        near, far: z-depth bounds for ray sampling (``near``/``far`` keys of the JSON if
            present, else 2 and 6, the customary Blender values).
        file_names: the image file of each frame, relative to the root (as resolved).
        camera_angle_x: horizontal field of view in radians.
        split: the split name.
        root: the dataset root.
        depths: ``[N, H, W]`` z-depth maps (``inf`` where empty) when loaded with
            ``load_depth=True`` (``{file_path}_depth.npy`` files, as written by
            :func:`nerfkern.nerf.scene.make_scene`), else ``None``.
        aabb: the scene's axis-aligned box ``(xmin, ymin, zmin, xmax, ymax, zmax)`` from
            the JSON's ``aabb`` key, ``None`` when it has none.
        intrinsics: ``[N, 4]`` float64 ``(fx, fy, cx, cy)`` per image in pixels (after
            downscaling), or None: ``(focal, focal, width / 2, height / 2)`` for all.
        distortion: ``[N, 8]`` float64 lens parameters per image, or None (pinhole): OpenCV's
            ``k1, k2, p1, p2, k3, k4, k5, k6`` (radial-tangential), or, where ``fisheye`` is
            True, ``k1, k2, k3, k4`` (OpenCV's fisheye model) followed by zeros.
        fisheye: ``[N]`` bool (with ``distortion``), or None (no fisheye image).
        masks: ``[N, H, W]`` in ``[0, 1]`` (0: the pixel is not trained on), or None.
        points: ``[P, 3]`` float64 sparse points (world coordinates, after normalisation),
            or None; ``point_colors`` ``[P, 3]`` uint8 beside them.
        ndc: the rays are the original NeRF code's normalised device coordinates
            (forward-facing scenes; ``near = 0``, ``far = 1``).
        transform: the normalisation applied to the format's world (12 numbers: the rows of
            a ``[3, 4]`` similarity ``x -> A x + b``, ``A = s R``), or None (none applied).
        format: the format read (``"blender"``, ``"colmap"``, ``"nerfstudio"``, ``"llff"``).
    """

    images: torch.Tensor
    alphas: torch.Tensor
    poses: torch.Tensor
    height: int
    width: int
    focal: float
    near: float
    far: float
    file_names: List[str]
    camera_angle_x: float
    split: str
    root: Path
    depths: Optional[torch.Tensor] = field(default=None)
    aabb: Optional[Tuple[float, ...]] = None
    intrinsics: Optional[torch.Tensor] = None
    distortion: Optional[torch.Tensor] = None
    fisheye: Optional[torch.Tensor] = None
    masks: Optional[torch.Tensor] = None
    points: Optional[torch.Tensor] = None
    point_colors: Optional[torch.Tensor] = None
    ndc: bool = False
    transform: Optional[Tuple[float, ...]] = None
    format: str = "blender"

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def rays(self, index: int | None = None, *, normalize: bool = False) -> Tuple[torch.Tensor, torch.Tensor]:
        """Rays of frame ``index`` (``[H*W, 3]`` each) or of all frames (``[N, H*W, 3]``).

        Pinhole cameras with one shared focal length go through
        :func:`nerfkern.nerf.cameras.get_rays` (see there for the direction convention,
        un-normalised by default); per-image intrinsics pass ``(fx, fy)`` and ``(cx, cy)``
        to it per image. Distorted cameras cast the ray of each pixel centre through the lens
        undistortion of :mod:`nerfkern.nerfacc.cameras` (Newton's method, float64): the
        pixel's normalised OpenCV coordinates ``((u - cx) / fx, (v - cy) / fy)`` are
        undistorted to ``(x, y)`` and the OpenGL camera-space direction is ``(x, -y, -1)``.
        With ``ndc``, the rays are then mapped by :func:`nerfkern.nerf.cameras.ndc_rays`.
        """
        if index is not None:
            return self._rays_of(int(index), normalize)
        if self.intrinsics is None and self.distortion is None and not self.ndc:
            return get_rays(self.height, self.width, self.focal, self.poses, normalize=normalize)
        pairs = [self._rays_of(k, normalize) for k in range(len(self))]
        return torch.stack([p[0] for p in pairs]), torch.stack([p[1] for p in pairs])

    def _rays_of(self, k: int, normalize: bool) -> Tuple[torch.Tensor, torch.Tensor]:
        pose = self.poses[k]
        if self.intrinsics is None:
            fx = fy = self.focal
            cx, cy = self.width / 2.0, self.height / 2.0
        else:
            fx, fy, cx, cy = (float(v) for v in self.intrinsics[k])
        dist = torch.zeros(8, dtype=torch.float64) if self.distortion is None else self.distortion[k]
        fish = self.fisheye is not None and bool(self.fisheye[k])
        if not fish and not bool(dist.abs().max() > 0):
            o, d = get_rays(self.height, self.width, (fx, fy), pose, cx, cy)
        else:  # a fisheye lens is not a pinhole even with zero coefficients
            o, d = distorted_rays(self.height, self.width, (fx, fy, cx, cy), dist, pose, fisheye=fish)
        if self.ndc:
            from .cameras import ndc_rays

            o, d = ndc_rays(self.height, self.width, fx, 1.0, o, d)
        if normalize:
            d = d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)
        return o, d


#: The Blender loader's name for :class:`NeRFDataset` (the one dataset type of every format).
BlenderDataset = NeRFDataset


def distorted_rays(height: int, width: int, intrinsics, distortion: torch.Tensor, c2w: torch.Tensor, *,
                   fisheye: bool = False) -> Tuple[torch.Tensor, torch.Tensor]:
    """Rays ``([H*W, 3], [H*W, 3])`` of the pixel centres of a distorted camera (OpenGL axes,
    camera-space z = -1, row-major like :func:`~nerfkern.nerf.cameras.get_rays`).

    ``intrinsics`` is ``(fx, fy, cx, cy)``; ``distortion`` holds OpenCV's ``k1, k2, p1, p2,
    k3, k4, k5, k6`` (``fisheye=False``) or ``k1, k2, k3, k4`` (``fisheye=True``, further
    entries ignored). The distorted normalised coordinates of each pixel are undistorted with
    :func:`nerfkern.nerfacc.cameras.opencv_lens_undistortion` (or its fisheye twin) in
    float64; the result has ``c2w``'s dtype.
    """
    from nerfkern.nerfacc.cameras import opencv_lens_undistortion, opencv_lens_undistortion_fisheye

    fx, fy, cx, cy = (float(v) for v in intrinsics)
    j, i = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64),
                          indexing="ij")
    uv = torch.stack([(i + 0.5 - cx) / fx, (j + 0.5 - cy) / fy], dim=-1).reshape(-1, 2)
    params = distortion.to(torch.float64)
    if fisheye:
        xy = opencv_lens_undistortion_fisheye(uv, params[:4].contiguous(), eps=1e-12, iters=50)
    else:
        xy = opencv_lens_undistortion(uv, params[:8].contiguous(), eps=1e-12, iters=50)
    dirs = torch.stack([xy[:, 0], -xy[:, 1], -torch.ones_like(xy[:, 0])], dim=-1)
    pose = c2w.to(torch.float64)
    rays_d = dirs @ pose[:3, :3].T
    rays_o = pose[:3, 3].expand(rays_d.shape)
    return rays_o.to(c2w.dtype).contiguous(), rays_d.to(c2w.dtype).contiguous()


def resolve_image_path(root: Path, file_path: str) -> Path:
    """Image file of a frame: ``root / file_path`` plus ``.png`` unless it already ends
    in ``.png`` (any case).  If the ``.png`` path does not exist but ``root / file_path``
    itself is an existing file (e.g. a ``.jpg``), that file is used.

    Raises:
        FileNotFoundError: naming every path tried.
    """
    base = Path(root) / file_path
    candidates = [base] if base.name.lower().endswith(".png") else [base.with_name(base.name + ".png"), base]
    for cand in candidates:
        if cand.is_file():
            return cand
    tried = " or ".join(str(c) for c in candidates)
    raise FileNotFoundError(f"image file for file_path={file_path!r} not found: tried {tried}")


def depth_path(root: Path, file_path: str) -> Path:
    """The depth map of a frame: ``root / file_path`` (without a ``.png`` suffix) + ``_depth.npy``."""
    p = Path(root) / file_path
    if p.name.lower().endswith(".png"):
        p = p.with_name(p.name[:-4])
    return p.with_name(p.name + "_depth.npy")


def has_depth_maps(root, split: str = "test") -> bool:
    """Whether the first frame of ``transforms_{split}.json`` under ``root`` has a depth map
    (:func:`depth_path`); False when the file cannot be read."""
    root = Path(root)
    try:
        meta = json.loads((root / f"transforms_{split}.json").read_text(encoding="utf-8"))
        first = meta["frames"][0]["file_path"]
        return depth_path(root, first).is_file()
    except (OSError, ValueError, KeyError, IndexError, TypeError, AttributeError):
        return False


def _json_real(json_path: Path, key: str, value, **bounds) -> float:
    """A number of the JSON file checked with :func:`nerfkern._checks.check_real`; any
    failure is a ``ValueError`` naming the file and the key (bad file content)."""
    try:
        return check_real(f"{json_path}: {key!r}", value, **bounds)
    except TypeError as exc:
        raise ValueError(str(exc)) from None


def _read_json(path: Path) -> dict:
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not valid UTF-8 text ({exc})") from exc
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: invalid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from exc
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: expected a JSON object at top level, got {type(meta).__name__}")
    return meta


def _read_matrix(value, where: str) -> np.ndarray:
    try:
        mat = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: transform_matrix must be a 4x4 array of numbers ({exc})") from exc
    if mat.shape != (4, 4):
        raise ValueError(f"{where}: transform_matrix must have shape [4, 4], got {list(mat.shape)}")
    if not np.all(np.isfinite(mat)):
        raise ValueError(f"{where}: transform_matrix contains non-finite values")
    if not np.allclose(mat[3], [0.0, 0.0, 0.0, 1.0], atol=1e-5):
        raise ValueError(f"{where}: transform_matrix last row must be [0, 0, 0, 1], got {mat[3].tolist()}")
    rot = mat[:3, :3]
    if not (np.allclose(rot.T @ rot, np.eye(3), atol=1e-3) and np.linalg.det(rot) > 0):
        raise ValueError(f"{where}: the rotation block of transform_matrix is not a rotation (orthonormal with "
                         f"det +1): {np.round(rot, 6).tolist()}")
    return mat


def _read_image(path: Path) -> Tuple[np.ndarray, np.ndarray]:
    """Return (rgb [H,W,3], alpha [H,W]) as float64 in [0, 1]."""
    try:
        with Image.open(path) as img:
            img.load()
            mode = img.mode
            if mode in ("I;16", "I;16B", "I;16L", "I"):
                gray = np.asarray(img, dtype=np.float64) / 65535.0
                rgb, alpha = np.repeat(gray[..., None], 3, axis=-1), np.ones(gray.shape)
            elif mode in ("RGBA", "RGB", "L", "LA", "P", "PA", "1", "RGBa", "La"):
                arr = np.asarray(img.convert("RGBA"), dtype=np.float64) / 255.0
                rgb, alpha = arr[..., :3], arr[..., 3]
            else:
                raise ValueError(f"{path}: unsupported image mode {mode!r}")
    except (UnidentifiedImageError, OSError) as exc:
        if isinstance(exc, FileNotFoundError):
            raise
        raise ValueError(f"{path}: cannot read image ({exc})") from exc
    return rgb, alpha


def _block_mean(x: np.ndarray, k: int) -> np.ndarray:
    """Average non-overlapping k x k blocks of the first two axes (exact box filter)."""
    h, w = x.shape[:2]
    return x.reshape(h // k, k, w // k, k, *x.shape[2:]).mean(axis=(1, 3))


def _block_mean_finite(x: np.ndarray, k: int) -> np.ndarray:
    """Mean over the finite values of each k x k block; inf where a block has none."""
    h, w = x.shape
    blocks = x.reshape(h // k, k, w // k, k)
    finite = np.isfinite(blocks)
    count = finite.sum(axis=(1, 3))
    total = np.where(finite, blocks, 0.0).sum(axis=(1, 3))
    return np.where(count > 0, total / np.maximum(count, 1), np.inf)


def load_blender(
    root,
    split: str = "train",
    downscale: int = 1,
    white_background: bool = True,
    dtype: torch.dtype = torch.float32,
    *,
    load_depth: bool = False,
) -> BlenderDataset:
    """Load one split of a Blender-synthetic-format dataset.

    Args:
        root: dataset directory (str or path).
        split: reads ``root / f"transforms_{split}.json"``.
        downscale: positive integer factor; every image size must be divisible by it.
            Images are reduced by exact ``downscale x downscale`` box (area) averaging in
            float, after compositing (which is linear, so this equals averaging the
            premultiplied colour and the alpha).  ``focal`` is divided by ``downscale``.
        white_background: composite RGBA onto white (``rgb * a + (1 - a)``, default, as
            for the Blender scenes) or, if ``False``, onto black (``rgb * a``).
        dtype: floating torch dtype of ``images``, ``alphas``, ``poses`` and ``depths``.
        load_depth: also load ``{file_path}_depth.npy`` z-depth maps (block-averaged over
            finite values when downscaling).

    Returns:
        A :class:`BlenderDataset`.

    Raises:
        FileNotFoundError: missing root, JSON file, image or depth file (the message
            names the path).
        ValueError: invalid JSON, missing/invalid keys (``aabb``, if present, must be 6
            finite numbers with min < max per axis), a ``transform_matrix`` that is not
            4x4 with last row ``[0, 0, 0, 1]`` and a rotation block, unreadable images, images of different
            sizes, or a ``downscale`` that does not divide the image size (the message
            names the file and what is wrong).
        TypeError: arguments of the wrong type.
    """
    if not isinstance(root, (str, Path)):
        raise TypeError(f"root must be a str or pathlib.Path, got {type(root).__name__}")
    if not isinstance(split, str) or not split:
        raise TypeError(f"split must be a non-empty str, got {split!r}")
    downscale = check_int("downscale", downscale, ge=1)
    check_bool("white_background", white_background)
    if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise TypeError(f"dtype must be a floating torch.dtype, got {dtype!r}")
    check_bool("load_depth", load_depth)

    root = Path(root)
    if not root.exists():
        raise FileNotFoundError(f"dataset root {root} does not exist")
    if not root.is_dir():
        raise FileNotFoundError(f"dataset root {root} is not a directory")
    json_path = root / f"transforms_{split}.json"
    if not json_path.is_file():
        raise FileNotFoundError(f"{json_path} not found (no split {split!r} in {root})")
    meta = _read_json(json_path)

    if "camera_angle_x" not in meta:
        raise ValueError(f"{json_path}: missing key 'camera_angle_x'")
    angle = _json_real(json_path, "camera_angle_x", meta["camera_angle_x"], gt=0.0, lt=math.pi)
    if "frames" not in meta:
        raise ValueError(f"{json_path}: missing key 'frames'")
    frames = meta["frames"]
    if not isinstance(frames, list) or not frames:
        raise ValueError(f"{json_path}: 'frames' must be a non-empty list")
    bounds = {key: _json_real(json_path, key, meta.get(key, default), ge=0.0, finite=True)
              for key, default in (("near", BLENDER_NEAR), ("far", BLENDER_FAR))}
    if not bounds["near"] < bounds["far"]:
        raise ValueError(f"{json_path}: 'near' ({bounds['near']}) must be smaller than 'far' ({bounds['far']})")
    aabb = None
    if meta.get("aabb") is not None:
        try:
            aabb = check_aabb(f"{json_path}: 'aabb'", meta["aabb"])
        except TypeError as exc:
            raise ValueError(str(exc)) from None

    n = len(frames)
    images = alphas = depths = None  # allocated once the image size is known
    poses, names = [], []
    full_size = None
    for idx, frame in enumerate(frames):
        where = f"{json_path}: frames[{idx}]"
        if not isinstance(frame, dict):
            raise ValueError(f"{where} must be an object, got {type(frame).__name__}")
        for key in ("file_path", "transform_matrix"):
            if key not in frame:
                raise ValueError(f"{where}: missing key {key!r}")
        file_path = frame["file_path"]
        if not isinstance(file_path, str) or not file_path:
            raise ValueError(f"{where}: 'file_path' must be a non-empty string, got {file_path!r}")
        poses.append(_read_matrix(frame["transform_matrix"], where))
        img_path = resolve_image_path(root, file_path)
        rgb, alpha = _read_image(img_path)
        size = rgb.shape[:2]
        if full_size is None:
            full_size = size
            if size[0] % downscale or size[1] % downscale:
                raise ValueError(
                    f"{img_path}: downscale={downscale} does not divide the image size "
                    f"{size[1]}x{size[0]} (width x height)"
                )
            height, width = size[0] // downscale, size[1] // downscale
            images = torch.empty((n, height, width, 3), dtype=dtype)
            alphas = torch.empty((n, height, width), dtype=dtype)
            if load_depth:
                depths = torch.empty((n, height, width), dtype=dtype)
        elif size != full_size:
            raise ValueError(
                f"{img_path}: image size {size[1]}x{size[0]} (width x height) differs from "
                f"{full_size[1]}x{full_size[0]} of {names[0]}"
            )
        if white_background:
            rgb = rgb * alpha[..., None] + (1.0 - alpha[..., None])
        else:
            rgb = rgb * alpha[..., None]
        if downscale > 1:
            rgb, alpha = _block_mean(rgb, downscale), _block_mean(alpha, downscale)
        images[idx] = torch.from_numpy(rgb)
        alphas[idx] = torch.from_numpy(alpha)
        names.append(img_path.relative_to(root).as_posix())
        if load_depth:
            dpath = depth_path(root, file_path)
            if not dpath.is_file():
                raise FileNotFoundError(f"depth file {dpath} not found (load_depth=True)")
            try:
                depth = np.load(dpath, allow_pickle=False).astype(np.float64)
            except ValueError as exc:
                raise ValueError(f"{dpath}: cannot read depth map ({exc})") from exc
            if depth.shape != full_size:
                raise ValueError(f"{dpath}: depth shape {list(depth.shape)} != image shape {list(full_size)}")
            if downscale > 1:
                depth = _block_mean_finite(depth, downscale)
            depths[idx] = torch.from_numpy(depth)

    return NeRFDataset(
        images=images,
        alphas=alphas,
        poses=torch.from_numpy(np.stack(poses)).to(dtype),
        height=height,
        width=width,
        focal=focal_from_fov(full_size[1], float(angle)) / downscale,
        near=bounds["near"],
        far=bounds["far"],
        file_names=names,
        camera_angle_x=float(angle),
        split=split,
        root=root,
        depths=depths,
        aabb=aabb,
    )
