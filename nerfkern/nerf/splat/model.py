"""The Gaussians: parameters, initialisation and rendering.

Parameters (gsplat's names and activations): ``means [N, 3]``, ``scales [N, 3]`` (log),
``quats [N, 4]`` (wxyz, unnormalised), ``opacities [N]`` (logit), ``sh0 [N, 1, 3]`` and
``shN [N, K - 1, 3]`` (spherical-harmonics coefficients, ``K = (sh_degree + 1)^2``).
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Optional, Tuple

import torch
from torch import Tensor, nn

from nerfkern._scalars import check_int, check_real

__all__ = ["GaussianModel", "camera_matrices", "view_camera", "knn_mean_distance", "rgb_to_sh"]

#: The degree-0 spherical-harmonics constant.
SH_C0 = 0.28209479177387814


def rgb_to_sh(rgb: Tensor) -> Tensor:
    """The degree-0 coefficient whose colour (``SH_C0 * c + 0.5``) is ``rgb``."""
    return (rgb - 0.5) / SH_C0


def knn_mean_distance(points: Tensor, k: int = 3, chunk: int = 2048) -> Tensor:
    """The mean distance of each of ``points [N, 3]`` to its ``k`` nearest other points."""
    n = points.shape[0]
    k = min(k, n - 1)
    if k < 1:
        return torch.ones(n, dtype=points.dtype)
    out = []
    for i in range(0, n, chunk):
        d = torch.cdist(points[i:i + chunk], points)
        out.append(d.topk(k + 1, dim=1, largest=False).values[:, 1:].mean(dim=1))
    return torch.cat(out)


def camera_matrices(c2w_opengl: Tensor, focal, width: int, height: int, principal=None) -> Tuple[Tensor, Tensor]:
    """``(viewmat [4, 4], K [3, 3])`` for the rasterizer (OpenCV world-to-camera) from an
    OpenGL camera-to-world pose (the Blender convention) and a pinhole: ``focal`` one focal
    length or ``(fx, fy)``, ``principal`` ``(cx, cy)`` (default: the image centre)."""
    c2w = c2w_opengl.to(torch.float32).clone()
    c2w[:3, 1:3] = -c2w[:3, 1:3]  # OpenGL (x right, y up, z back) -> OpenCV (y down, z forward)
    viewmat = torch.linalg.inv(c2w)
    fx, fy = (focal, focal) if isinstance(focal, (int, float)) else focal
    cx, cy = (width / 2.0, height / 2.0) if principal is None else principal
    K = torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return viewmat, K


def view_camera(ds, index: int) -> Tuple[Tensor, Tensor]:
    """:func:`camera_matrices` of frame ``index`` of a dataset (its per-image intrinsics where
    it has them). Raises ``ValueError`` for what the rasterizer's pinhole cannot render: lens
    distortion, fisheye cameras, NDC rays."""
    where = f"frame {index} of {ds.root}"
    if getattr(ds, "ndc", False):
        raise ValueError(f"3D Gaussian splatting renders pinhole cameras, not NDC rays ({where}): train without --ndc")
    if ds.fisheye is not None and bool(ds.fisheye[index]):
        raise ValueError(f"3D Gaussian splatting renders pinhole cameras; {where} is a fisheye camera")
    if ds.distortion is not None and bool((ds.distortion[index] != 0).any()):
        raise ValueError(f"3D Gaussian splatting renders pinhole cameras; {where} has lens distortion")
    if ds.intrinsics is None:
        return camera_matrices(ds.poses[index], ds.focal, ds.width, ds.height)
    fx, fy, cx, cy = (float(v) for v in ds.intrinsics[index])
    return camera_matrices(ds.poses[index], (fx, fy), ds.width, ds.height, principal=(cx, cy))


class GaussianModel(nn.Module):
    """``N`` 3D Gaussians (see the module docstring), in ``self.params`` (a ``ParameterDict``
    that the densification strategy resizes).

    Build with :meth:`from_points` (a points array, e.g. COLMAP's, with optional colours) or
    :meth:`random_in_box`."""

    PARAM_NAMES = ("means", "scales", "quats", "opacities", "sh0", "shN")

    def __init__(self, means: Tensor, scales: Tensor, quats: Tensor, opacities: Tensor, sh0: Tensor, shN: Tensor,
                 *, sh_degree: int, tile_size: int = 16, background: Tuple[float, float, float] = (1.0, 1.0, 1.0),
                 aabb=None) -> None:
        super().__init__()
        self.sh_degree = check_int("sh_degree", sh_degree, ge=0, le=4)
        self.tile_size = check_int("tile_size", tile_size, ge=1)
        self.params = nn.ParameterDict({n: nn.Parameter(t.contiguous()) for n, t in zip(
            self.PARAM_NAMES, (means, scales, quats, opacities, sh0, shN))})
        self.register_buffer("background", torch.tensor(background, dtype=torch.float32))
        self.aabb = aabb
        self.active_sh_degree = 0

    # ------------------------------------------------------------------ init
    @classmethod
    def from_points(cls, points, colors=None, *, sh_degree: int = 3, init_opacity: float = 0.1,
                    init_scale: float = 1.0, **kw) -> "GaussianModel":
        """One Gaussian per point of ``points [N, 3]``: isotropic, of radius ``init_scale``
        times the mean distance to its 3 nearest neighbours, opacity ``init_opacity``, colour
        ``colors [N, 3]`` in ``[0, 1]`` (random without)."""
        pts = torch.as_tensor(points, dtype=torch.float32)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 1:
            raise ValueError(f"points must have shape [N, 3] with N >= 1, got {list(pts.shape)}")
        if not bool(torch.isfinite(pts).all()):
            raise ValueError("points must be finite")
        n = pts.shape[0]
        if colors is None:
            rgb = torch.rand(n, 3)
        else:
            rgb = torch.as_tensor(colors, dtype=torch.float32)
            if rgb.shape != (n, 3):
                raise ValueError(f"colors must have shape [{n}, 3], got {list(rgb.shape)}")
        init_opacity = check_real("init_opacity", init_opacity, gt=0, lt=1)
        init_scale = check_real("init_scale", init_scale, gt=0, finite=True)
        sh_degree = check_int("sh_degree", sh_degree, ge=0, le=4)
        dist = knn_mean_distance(pts).clamp_min(1e-7)
        scales = torch.log(dist * init_scale)[:, None].repeat(1, 3)
        quats = torch.rand(n, 4)
        opacities = torch.logit(torch.full((n,), init_opacity))
        k = (sh_degree + 1) ** 2
        sh0 = rgb_to_sh(rgb)[:, None, :]
        shN = torch.zeros(n, k - 1, 3)
        return cls(pts, scales, quats, opacities, sh0, shN, sh_degree=sh_degree, **kw)

    @classmethod
    def random_in_box(cls, n: int, aabb, **kw) -> "GaussianModel":
        """``n`` Gaussians at uniformly random points of the box ``aabb`` (6 numbers)."""
        n = check_int("init_points", n, ge=1)
        box = torch.as_tensor(aabb, dtype=torch.float32).reshape(-1)
        if box.numel() != 6 or not bool((box[3:] > box[:3]).all()):
            raise ValueError(f"aabb must be 6 numbers (min then max, max > min), got {aabb!r}")
        pts = box[:3] + torch.rand(n, 3) * (box[3:] - box[:3])
        return cls.from_points(pts, aabb=tuple(float(v) for v in box), **kw)

    # ------------------------------------------------------------------ state
    @property
    def num_gaussians(self) -> int:
        return int(self.params["means"].shape[0])

    def extra_repr(self) -> str:
        return f"gaussians={self.num_gaussians}, sh_degree={self.sh_degree}"

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # the count changes during training: take the checkpoint's sizes
        for name in self.PARAM_NAMES:
            key = f"{prefix}params.{name}"
            if key in state_dict:
                self.params[name] = nn.Parameter(torch.empty_like(state_dict[key]))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def set_sh_degree_for_step(self, step: int, interval: int) -> int:
        """The active SH degree: one band more every ``interval`` steps, up to ``sh_degree``."""
        self.active_sh_degree = min(step // interval, self.sh_degree)
        return self.active_sh_degree

    # ------------------------------------------------------------------ render
    def render(self, viewmat: Tensor, K: Tensor, width: int, height: int, *, sh_degree: Optional[int] = None,
               absgrad: bool = False, depth: bool = False):
        """Rasterize into one camera: ``(rgb [H, W, 3], alpha [H, W, 1], depth [H, W, 1] or None,
        meta)`` on the model's background; ``meta`` as gsplat's (``means2d`` keeps its gradient)."""
        from nerfkern.gsplat import rasterization
        from nerfkern.gsplat.rendering import render_trusted

        p = self.params
        degree = self.active_sh_degree if sh_degree is None else sh_degree
        mode = "RGB+ED" if depth else "RGB"
        if not torch.is_grad_enabled():  # the same images, without the checks and the backward's state
            img, alpha, meta = render_trusted(p["means"], p["quats"], torch.exp(p["scales"]),
                                              torch.sigmoid(p["opacities"]), p["sh0"], p["shN"], viewmat, K, width,
                                              height, sh_degree=degree, tile_size=self.tile_size, render_mode=mode)
        else:
            colors = torch.cat([p["sh0"], p["shN"]], dim=1)
            img, alpha, meta = rasterization(
                p["means"], p["quats"], torch.exp(p["scales"]), torch.sigmoid(p["opacities"]), colors,
                viewmat[None], K[None], width, height, sh_degree=degree, packed=False, absgrad=absgrad,
                tile_size=self.tile_size, backgrounds=None, render_mode=mode)
        img, alpha = img[0], alpha[0]
        d = img[..., 3:4] if depth else None
        rgb = img[..., :3] + (1.0 - alpha) * self.background
        return rgb, alpha, d, meta

    @torch.no_grad()
    def render_view(self, ds, index: int) -> SimpleNamespace:
        """View ``index`` of a :class:`~nerfkern.nerf.data.BlenderDataset` as the evaluation
        reads a NeRF's outputs: ``rgb [H*W, 3]``, ``acc [H*W]``, ``depth [H*W]`` (accumulated)."""
        viewmat, K = view_camera(ds, index)
        rgb, alpha, d, _ = self.render(viewmat, K, ds.width, ds.height, depth=True)
        acc = alpha.reshape(-1)
        return SimpleNamespace(rgb=rgb.reshape(-1, 3), acc=acc, depth=d.reshape(-1) * acc)
