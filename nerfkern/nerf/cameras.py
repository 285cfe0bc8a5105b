"""Pinhole cameras and ray generation for the NeRF demo (pure torch / numpy).

Conventions (used by every module in :mod:`nerfkern.nerf`)
----------------------------------------------------------
* **Pose format.** A pose is a *camera-to-world* matrix ``c2w`` of shape ``[4, 4]``
  (or ``[3, 4]``): ``c2w[:3, :3]`` is the rotation whose *columns* are the camera's
  x, y, z axes expressed in world coordinates, ``c2w[:3, 3]`` is the camera centre in
  world coordinates.  This is the ``transform_matrix`` stored in Blender-synthetic
  ``transforms_*.json`` files.
* **Camera axes: OpenGL / Blender.** The camera looks along its **-z** axis, **+y** is
  up in the image and **+x** is right.  (COLMAP / OpenCV cameras look along +z with +y
  down; convert them with :func:`opencv_to_opengl`.)
* **Pixels.** Pixel ``(i, j)`` is column ``i`` (``0 <= i < width``, left to right) and
  row ``j`` (``0 <= j < height``, top to bottom).  Its centre sits at continuous image
  coordinates ``(u, v) = (i + 0.5, j + 0.5)``; the image spans ``[0, width] x [0, height]``.
  The principal point ``(cx, cy)`` defaults to the image centre ``(width / 2, height / 2)``.
* **Ray directions.** For pixel coordinates ``(u, v)`` the camera-space direction is::

      d_cam = ((u - cx) / fx, -(v - cy) / fy, -1)

  i.e. **not normalised**: its camera-space z component is exactly -1.  The world-space
  direction is ``d = R @ d_cam`` and the origin is ``o = c2w[:3, 3]``.
  A point on the ray is ``x(t) = o + t * d``.  With these un-normalised directions the
  ray parameter ``t`` **equals the z-depth** of ``x(t)`` (its distance along the
  optical axis), so near/far planes such as the Blender defaults ``near=2, far=6`` are
  z-depth planes and a NeRF's expected depth ``sum_i w_i t_i`` is a z-depth map, exactly
  as in the original NeRF code.  The Euclidean distance from the camera centre is
  ``t * ||d||``.
* **Unit directions.** The NeRF MLP's view-direction input must be a unit vector: use
  ``d / ||d||`` (:func:`normalize_directions`, or ``get_rays(..., normalize=True)``).  If
  you march along unit directions instead, ``t`` is the Euclidean distance and z-depth
  bounds must be converted: ``t_unit = t_z * ||d||``.
* **Ray order.** Rays are flattened row-major: ray ``k = j * width + i`` belongs to pixel
  ``(i, j)``, so ``rgb_image.reshape(-1, 3)[k]`` is its colour.
"""

from __future__ import annotations

import math
from typing import Sequence, Tuple, Union

import numpy as np
import torch

from nerfkern._checks import check_bool, check_int, check_real

__all__ = [
    "BLENDER_NEAR",
    "BLENDER_FAR",
    "get_rays",
    "normalize_directions",
    "focal_from_fov",
    "fov_from_focal",
    "opencv_to_opengl",
    "opengl_to_opencv",
    "look_at",
    "world_to_pixel",
    "near_far_from_poses",
    "ndc_rays",
]

#: Near bound (z-depth) used for the Blender synthetic scenes (cameras at radius ~4).
BLENDER_NEAR: float = 2.0
#: Far bound (z-depth) used for the Blender synthetic scenes (cameras at radius ~4).
BLENDER_FAR: float = 6.0

ArrayLike = Union[torch.Tensor, np.ndarray, Sequence]


# ----------------------------------------------------------------------------- helpers
def _focal_pair(focal, name: str = "focal") -> Tuple[float, float]:
    """Accept ``f`` or ``(fx, fy)``; return ``(fx, fy)`` as floats."""
    if isinstance(focal, torch.Tensor) or isinstance(focal, np.ndarray):
        if focal.ndim == 0:
            focal = float(focal)
        else:
            focal = [float(v) for v in focal.reshape(-1)]
    if isinstance(focal, (list, tuple)):
        if len(focal) != 2:
            raise ValueError(f"{name} must be a number or a pair (fx, fy), got {len(focal)} values")
        return (check_real(f"{name}[0]", focal[0], gt=0, finite=True),
                check_real(f"{name}[1]", focal[1], gt=0, finite=True))
    f = check_real(name, focal, gt=0, finite=True)
    return f, f


def _as_pose_tensor(c2w, name: str, dtype=None) -> torch.Tensor:
    """Convert ``c2w`` to a floating tensor of shape ``[..., 3|4, 4]`` (validated)."""
    if isinstance(c2w, torch.Tensor):
        t = c2w
        if dtype is not None:
            t = t.to(dtype)
        elif not t.is_floating_point():
            t = t.to(torch.float32)
    else:
        try:
            arr = np.asarray(c2w)
        except Exception as exc:  # pragma: no cover - exotic inputs
            raise TypeError(f"{name} must be a torch.Tensor or array-like, got {type(c2w).__name__}") from exc
        if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number)):
            raise TypeError(f"{name} must be numeric, got dtype {arr.dtype}")
        t = torch.as_tensor(arr, dtype=dtype if dtype is not None else torch.float32)
    if t.ndim not in (2, 3) or t.shape[-1] != 4 or t.shape[-2] not in (3, 4):
        raise ValueError(
            f"{name} must have shape [4, 4], [3, 4], [N, 4, 4] or [N, 3, 4], got {list(t.shape)}"
        )
    return t


# ----------------------------------------------------------------------------- rays
def get_rays(
    height: int,
    width: int,
    focal,
    c2w: ArrayLike,
    cx: float | None = None,
    cy: float | None = None,
    *,
    normalize: bool = False,
    dtype: torch.dtype | None = None,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Generate one ray per pixel centre of a pinhole camera (OpenGL/Blender axes).

    Args:
        height, width: image size in pixels (positive ints).
        focal: focal length in pixels, a number ``f`` or a pair ``(fx, fy)``.
        c2w: camera-to-world pose(s), ``[4, 4]`` / ``[3, 4]`` for one camera or
            ``[N, 4, 4]`` / ``[N, 3, 4]`` for a batch (torch tensor, numpy array or nested
            lists).  Only the top three rows are used.
        cx, cy: principal point in pixels (default ``width / 2``, ``height / 2``).
        normalize: if ``False`` (default) directions have camera-space z component
            exactly -1, so the ray parameter ``t`` is the z-depth (use this for sampling
            between near/far and for depth maps).  If ``True``, directions are unit
            vectors and ``t`` is the Euclidean distance.
        dtype: output dtype.  Default: the dtype of a floating ``c2w`` tensor, otherwise
            ``torch.float32``.

    Returns:
        ``(rays_o, rays_d)``, each ``[H*W, 3]`` for one camera or ``[N, H*W, 3]`` for a
        batch, on ``c2w``'s device.  Ray ``k = j * width + i`` passes through the centre
        ``(i + 0.5, j + 0.5)`` of pixel column ``i``, row ``j``; its camera-space direction
        is ``((i + 0.5 - cx) / fx, -(j + 0.5 - cy) / fy, -1)`` (before normalisation).

    Raises:
        TypeError / ValueError naming the offending argument.

    Example:
        >>> import torch
        >>> o, d = get_rays(2, 2, 1.0, torch.eye(4))
        >>> o.shape, d.shape
        (torch.Size([4, 3]), torch.Size([4, 3]))
        >>> d[0].tolist()   # top-left pixel: left (-x) and up (+y), looking down -z
        [-0.5, 0.5, -1.0]
    """
    height = check_int("height", height, ge=1)
    width = check_int("width", width, ge=1)
    fx, fy = _focal_pair(focal)
    cx = width / 2.0 if cx is None else check_real("cx", cx, finite=True)
    cy = height / 2.0 if cy is None else check_real("cy", cy, finite=True)
    check_bool("normalize", normalize)
    if dtype is not None and not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise TypeError(f"dtype must be a floating torch.dtype, got {dtype!r}")
    pose = _as_pose_tensor(c2w, "c2w", dtype)
    out_dtype, device = pose.dtype, pose.device

    # Pixel-centre grid, row-major (j = row, i = column).
    j, i = torch.meshgrid(
        torch.arange(height, dtype=out_dtype, device=device),
        torch.arange(width, dtype=out_dtype, device=device),
        indexing="ij",
    )
    dirs = torch.stack(
        [(i + 0.5 - cx) / fx, -(j + 0.5 - cy) / fy, -torch.ones_like(i)], dim=-1
    ).reshape(-1, 3)  # [H*W, 3], camera space

    rot = pose[..., :3, :3]  # [3,3] or [N,3,3]
    rays_d = dirs @ rot.transpose(-1, -2)  # d_world = R @ d_cam
    rays_o = pose[..., :3, 3].unsqueeze(-2).expand(rays_d.shape)
    if normalize:
        rays_d = rays_d / torch.linalg.vector_norm(rays_d, dim=-1, keepdim=True)
    return rays_o.contiguous(), rays_d.contiguous()


def normalize_directions(rays_d: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Return ``(unit_d, norm)`` with ``unit_d = rays_d / norm``.

    Args:
        rays_d: ``[..., 3]`` floating tensor (e.g. the un-normalised output of
            :func:`get_rays`).

    Returns:
        ``unit_d`` ``[..., 3]`` (the NeRF MLP's view-direction input) and ``norm``
        ``[..., 1]``.  A z-depth ``t_z`` along ``rays_d`` corresponds to the Euclidean
        distance ``t_z * norm`` along ``unit_d``.

    Example:
        >>> import torch
        >>> u, n = normalize_directions(torch.tensor([[3.0, 0.0, -4.0]]))
        >>> u.tolist(), n.tolist()
        ([[0.6000000238418579, 0.0, -0.800000011920929]], [[5.0]])
    """
    if not isinstance(rays_d, torch.Tensor):
        raise TypeError(f"rays_d must be a torch.Tensor, got {type(rays_d).__name__}")
    if rays_d.ndim < 1 or rays_d.shape[-1] != 3:
        raise ValueError(f"rays_d must have shape [..., 3], got {list(rays_d.shape)}")
    if not rays_d.is_floating_point():
        raise TypeError(f"rays_d must be floating point, got {rays_d.dtype}")
    norm = torch.linalg.vector_norm(rays_d, dim=-1, keepdim=True)
    return rays_d / norm, norm


# ----------------------------------------------------------------------------- intrinsics
def focal_from_fov(width: float, camera_angle_x: float) -> float:
    """Focal length in pixels from the horizontal field of view.

    ``focal = 0.5 * width / tan(0.5 * camera_angle_x)`` (``camera_angle_x`` in radians,
    the full horizontal angle, as stored in Blender ``transforms_*.json``).

    Example:
        >>> round(focal_from_fov(800, 0.6911112070083618), 3)
        1111.111
    """
    width = check_real("width", width, gt=0, finite=True)
    angle = check_real("camera_angle_x", camera_angle_x, gt=0, lt=math.pi)
    return 0.5 * width / math.tan(0.5 * angle)


def fov_from_focal(width: float, focal: float) -> float:
    """Inverse of :func:`focal_from_fov`: ``2 * atan(0.5 * width / focal)`` in radians."""
    width = check_real("width", width, gt=0, finite=True)
    focal = check_real("focal", focal, gt=0, finite=True)
    return 2.0 * math.atan(0.5 * width / focal)


# ----------------------------------------------------------------------------- conventions
def _flip_yz(c2w, name: str):
    if isinstance(c2w, torch.Tensor):
        out = c2w.clone()
    elif isinstance(c2w, np.ndarray):
        out = c2w.copy()
    else:
        raise TypeError(f"{name} must be a torch.Tensor or numpy.ndarray, got {type(c2w).__name__}")
    if out.ndim < 2 or out.shape[-2] not in (3, 4) or out.shape[-1] not in (3, 4):
        raise ValueError(
            f"{name} must have shape [..., 4, 4], [..., 3, 4] or [..., 3, 3], got {list(out.shape)}"
        )
    out[..., :3, 1] = -out[..., :3, 1]
    out[..., :3, 2] = -out[..., :3, 2]
    return out


def opencv_to_opengl(c2w):
    """Convert camera-to-world pose(s) from OpenCV/COLMAP to OpenGL/Blender axes.

    OpenCV cameras look along +z with +y down the image; OpenGL cameras look along -z
    with +y up.  The two camera frames differ by a 180 degree rotation about the camera
    x axis, so the conversion negates the camera's y and z axes, i.e. columns 1 and 2 of
    the rotation block: ``c2w_gl = c2w_cv @ diag(1, -1, -1, 1)``.  The camera centre is
    unchanged.  (COLMAP stores world-to-camera poses: invert them to ``c2w`` first.)

    Args:
        c2w: ``[..., 4, 4]``, ``[..., 3, 4]`` or ``[..., 3, 3]`` torch tensor or numpy
            array.

    Returns:
        A new array/tensor of the same type, shape and dtype.  The operation is its own
        inverse; :func:`opengl_to_opencv` is provided for readability.

    Example:
        >>> import numpy as np
        >>> opencv_to_opengl(np.eye(4))[:3, :3].diagonal().tolist()
        [1.0, -1.0, -1.0]
    """
    return _flip_yz(c2w, "c2w")


def opengl_to_opencv(c2w):
    """Convert camera-to-world pose(s) from OpenGL/Blender to OpenCV/COLMAP axes.

    Exactly the inverse of :func:`opencv_to_opengl` (which is an involution: negate
    columns 1 and 2 of the rotation).  Same argument and return conventions.
    """
    return _flip_yz(c2w, "c2w")


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenGL camera-to-world matrix of a camera at ``eye`` looking at ``target``.

    The camera's -z axis points from ``eye`` towards ``target``; its +y axis is the
    projection of ``up`` (default world +z, as in Blender) onto the image plane.

    Args:
        eye, target, up: length-3 sequences / arrays (world coordinates).

    Returns:
        ``[4, 4]`` float64 numpy array.

    Raises:
        ValueError: if ``eye == target`` or ``up`` is parallel to the viewing direction.

    Example:
        >>> look_at([0.0, 0.0, 4.0], up=[0.0, 1.0, 0.0])[:3].tolist()
        [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 4.0]]
    """
    vecs = []
    for name, v in (("eye", eye), ("target", target), ("up", up)):
        a = np.asarray(v, dtype=np.float64)
        if a.shape != (3,):
            raise ValueError(f"{name} must have shape [3], got {list(a.shape)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be finite, got {a.tolist()}")
        vecs.append(a)
    eye_a, target_a, up_a = vecs
    back = eye_a - target_a  # camera +z axis (camera looks along -z)
    n = np.linalg.norm(back)
    if n == 0.0:
        raise ValueError("eye and target must differ")
    z = back / n
    x = np.cross(up_a, z)
    nx = np.linalg.norm(x)
    if nx < 1e-9 * max(1.0, np.linalg.norm(up_a)):
        raise ValueError(f"up {up_a.tolist()} is parallel to the viewing direction")
    x = x / nx
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, y, z, eye_a
    return c2w


def world_to_pixel(
    points: ArrayLike,
    c2w: ArrayLike,
    height: int,
    width: int,
    focal,
    cx: float | None = None,
    cy: float | None = None,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Project world points into an OpenGL/Blender pinhole camera (inverse of get_rays).

    Args:
        points: ``[..., 3]`` world coordinates.
        c2w: one pose, ``[4, 4]`` or ``[3, 4]`` (same conventions as :func:`get_rays`).
        height, width, focal, cx, cy: as in :func:`get_rays`.

    Returns:
        ``(uv, z)``: ``uv`` ``[..., 2]`` continuous image coordinates ``(u, v)`` with
        pixel ``(i, j)`` covering ``[i, i+1) x [j, j+1)`` (so its centre is
        ``(i + 0.5, j + 0.5)``), and ``z`` ``[...]`` the z-depth (positive in front of the
        camera; ``uv`` is meaningless where ``z <= 0``).  The ray of
        :func:`get_rays` through ``uv`` reaches the point at ``t = z``.
        dtype/device follow ``c2w`` as in :func:`get_rays`.
    """
    height = check_int("height", height, ge=1)
    width = check_int("width", width, ge=1)
    fx, fy = _focal_pair(focal)
    cx = width / 2.0 if cx is None else check_real("cx", cx, finite=True)
    cy = height / 2.0 if cy is None else check_real("cy", cy, finite=True)
    pose = _as_pose_tensor(c2w, "c2w")
    if pose.ndim != 2:
        raise ValueError(f"c2w must be a single pose [4, 4] or [3, 4], got {list(pose.shape)}")
    pts = torch.as_tensor(points, dtype=pose.dtype, device=pose.device)
    if pts.ndim < 1 or pts.shape[-1] != 3:
        raise ValueError(f"points must have shape [..., 3], got {list(pts.shape)}")
    rot, centre = pose[:3, :3], pose[:3, 3]
    p_cam = (pts - centre) @ rot  # R^T (p - o), row-vector form
    z = -p_cam[..., 2]
    u = cx + fx * p_cam[..., 0] / z
    v = cy - fy * p_cam[..., 1] / z
    return torch.stack([u, v], dim=-1), z


def near_far_from_poses(
    poses: ArrayLike,
    scene_radius: float,
    center=(0.0, 0.0, 0.0),
    *,
    height: int | None = None,
    width: int | None = None,
    focal=None,
    min_near: float = 1e-3,
) -> Tuple[float, float]:
    """Conservative near/far bounds for a scene inside a sphere, seen from ``poses``.

    With camera distances ``r_k = ||o_k - center||`` to the centre of a bounding sphere of
    radius ``scene_radius``, every scene point lies at Euclidean distance in
    ``[min_k r_k - scene_radius, max_k r_k + scene_radius]`` from some camera.  These are
    the bounds for ``t`` along **unit** directions.  Along :func:`get_rays`' default
    un-normalised directions ``t`` is the z-depth, which is never larger than the
    distance (so ``far`` stays valid) but can be smaller by the factor
    ``cos(theta_max)`` at the image corner; pass ``height``, ``width`` and ``focal`` to
    scale ``near`` by that factor (assuming a centred principal point) so both bounds
    are valid z-depth bounds.

    For the Blender synthetic scenes the customary values are simply
    :data:`BLENDER_NEAR` = 2 and :data:`BLENDER_FAR` = 6.

    Args:
        poses: ``[N, 4, 4]`` / ``[N, 3, 4]`` (or a single ``[4, 4]``) camera-to-world.
        scene_radius: radius of a sphere around ``center`` containing all content.
        center: length-3 centre of that sphere.
        height, width, focal: optional intrinsics (all three or none).
        min_near: lower clamp for ``near`` (cameras inside the sphere).

    Returns:
        ``(near, far)`` as Python floats with ``0 < near < far``.
    """
    radius = check_real("scene_radius", scene_radius, gt=0, finite=True)
    min_near = check_real("min_near", min_near, gt=0, finite=True)
    pose = _as_pose_tensor(poses, "poses", torch.float64)
    centres = pose[..., :3, 3].reshape(-1, 3)
    c = torch.as_tensor(np.asarray(center, dtype=np.float64))
    if c.shape != (3,):
        raise ValueError(f"center must have shape [3], got {list(c.shape)}")
    dist = torch.linalg.vector_norm(centres - c, dim=-1)
    near = float(dist.min()) - radius
    far = float(dist.max()) + radius
    given = [v is not None for v in (height, width, focal)]
    if any(given):
        if not all(given):
            raise ValueError("height, width and focal must be given together")
        h = check_int("height", height, ge=1)
        w = check_int("width", width, ge=1)
        fx, fy = _focal_pair(focal)
        tan2 = (0.5 * w / fx) ** 2 + (0.5 * h / fy) ** 2
        near = near / math.sqrt(1.0 + tan2)
    return max(near, min_near), far


def ndc_rays(height: int, width: int, focal: float, near: float, rays_o: torch.Tensor,
             rays_d: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """The original NeRF code's normalised device coordinates for forward-facing scenes.

    The cameras look down -z (OpenGL axes, poses recentred so the mean camera is the
    identity); space between the plane ``z = -near`` and infinity maps onto the NDC cube
    ``[-1, 1]^3``. Each ray is first moved to the plane ``z = -near``
    (``o <- o + t_n d`` with ``t_n = -(near + o_z) / d_z``), then::

        o' = (-f / (W / 2) * o_x / o_z,  -f / (H / 2) * o_y / o_z,  1 + 2 near / o_z)
        d' = (-f / (W / 2) * (d_x / d_z - o_x / o_z),
              -f / (H / 2) * (d_y / d_z - o_y / o_z),  -2 near / o_z)

    so that ``t`` in ``[0, 1]`` along ``d'`` spans the plane at ``near`` to infinity.

    Args:
        height, width, focal: the camera (pixels).
        near: the near plane (> 0), 1 in the original code after its scene scaling.
        rays_o, rays_d: ``[..., 3]`` world rays.

    Returns:
        ``(rays_o, rays_d)`` in NDC, same shape and dtype.
    """
    height = check_int("height", height, ge=1)
    width = check_int("width", width, ge=1)
    focal = check_real("focal", focal, gt=0, finite=True)
    near = check_real("near", near, gt=0, finite=True)
    t = -(near + rays_o[..., 2]) / rays_d[..., 2]
    o = rays_o + t[..., None] * rays_d
    ax, ay = -focal / (0.5 * width), -focal / (0.5 * height)
    o_new = torch.stack([ax * o[..., 0] / o[..., 2], ay * o[..., 1] / o[..., 2], 1.0 + 2.0 * near / o[..., 2]], -1)
    d_new = torch.stack([ax * (rays_d[..., 0] / rays_d[..., 2] - o[..., 0] / o[..., 2]),
                         ay * (rays_d[..., 1] / rays_d[..., 2] - o[..., 1] / o[..., 2]),
                         -2.0 * near / o[..., 2]], -1)
    return o_new.contiguous(), d_new.contiguous()
