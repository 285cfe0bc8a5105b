"""nerfacc's ``cameras``: OpenCV lens undistortion (radial-tangential and fisheye), by Newton's
method, vectorised in torch (float32/float64, CPU and CUDA). Not differentiable, as in nerfacc.

Each point iterates until its own step is below ``eps`` (or ``iters`` steps), as nerfacc's
CUDA kernels do per thread; converged points stop updating.
"""

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from nerfkern import _checks as C

__all__ = ["opencv_lens_undistortion", "opencv_lens_undistortion_fisheye"]


def _check(uv: Tensor, params: Tensor, eps, iters, counts) -> None:
    C.check_floats(uv=uv, params=params)
    if uv.dim() < 1 or uv.shape[-1] != 2:
        raise ValueError(f"uv must be [..., 2], got {C.shape_str(uv)}")
    if params.dim() < 1 or params.shape[-1] not in counts:
        raise ValueError(f"params must be [..., N] with N in {list(counts)}, got {C.shape_str(params)}")
    C.check_real("eps", eps, ge=0.0)
    C.check_int("iters", iters, ge=0)


@torch.no_grad()
def opencv_lens_undistortion(uv: Tensor, params: Tensor, eps: float = 1e-6, iters: int = 10) -> Tensor:
    """Invert OpenCV's radial-tangential distortion ``{k1, k2, p1, p2, k3, k4, k5, k6}``
    (``N`` = 0, 1, 2, 4 or 8 parameters, zero-padded; ``N = 0`` returns ``uv``).

    Newton's method on ``f(x) = distort(x) - uv`` from ``x = uv``: a point stops when the
    Jacobian's determinant is below ``eps`` or both steps are below ``eps``.

    Args:
        uv: ``[..., 2]`` distorted normalised coordinates.
        params: ``[..., N]`` or ``[N]``.

    Returns:
        ``[..., 2]`` undistorted coordinates.
    """
    _check(uv, params, eps, iters, (0, 1, 2, 4, 8))
    if params.shape[-1] == 0:
        return uv
    if params.shape[-1] < 8:
        params = F.pad(params, (0, 8 - params.shape[-1]), "constant", 0.0)
    params = torch.broadcast_to(params, uv.shape[:-1] + (8,))
    k1, k2, p1, p2, k3, k4, k5, k6 = torch.unbind(params, dim=-1)
    xd, yd = torch.unbind(uv, dim=-1)
    x, y = xd.clone(), yd.clone()
    active = torch.ones_like(x, dtype=torch.bool)
    for _ in range(iters):
        r = x * x + y * y
        alpha = 1.0 + r * (k1 + r * (k2 + r * k3))
        beta = 1.0 + r * (k4 + r * (k5 + r * k6))
        d = alpha / beta
        fx = d * x + 2 * p1 * x * y + p2 * (r + 2 * x * x) - xd
        fy = d * y + 2 * p2 * x * y + p1 * (r + 2 * y * y) - yd
        alpha_r = k1 + r * (2.0 * k2 + r * (3.0 * k3))
        beta_r = k4 + r * (2.0 * k5 + r * (3.0 * k6))
        d_r = (alpha_r * beta - alpha * beta_r) / (beta * beta)
        d_x, d_y = 2.0 * x * d_r, 2.0 * y * d_r
        fx_x = d + d_x * x + 2.0 * p1 * y + 6.0 * p2 * x
        fx_y = d_y * x + 2.0 * p1 * x + 2.0 * p2 * y
        fy_x = d_x * y + 2.0 * p2 * y + 2.0 * p1 * x
        fy_y = d + d_y * y + 2.0 * p2 * x + 6.0 * p1 * y
        det = fx_y * fy_x - fx_x * fy_y
        active = active & (det.abs() >= eps)
        safe = torch.where(active, det, torch.ones_like(det))
        dx = torch.where(active, (fx * fy_y - fy * fx_y) / safe, torch.zeros_like(x))
        dy = torch.where(active, (fy * fx_x - fx * fy_x) / safe, torch.zeros_like(y))
        x, y = x + dx, y + dy
        active = active & ~((dx.abs() < eps) & (dy.abs() < eps))
        if not bool(active.any()):
            break
    return torch.stack([x, y], dim=-1)


@torch.no_grad()
def opencv_lens_undistortion_fisheye(uv: Tensor, params: Tensor, eps: float = 1e-6, iters: int = 10) -> Tensor:
    """Invert OpenCV's fisheye distortion ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3
    theta^6 + k4 theta^8)`` (``params`` ``[..., 4]`` or ``[4]``): Newton's method on ``theta``
    from ``theta_d = clamp(|uv|, 0, pi/2)``, then ``uv * tan(theta) / theta_d``. Points with
    ``theta_d <= eps`` map to ``(0, 0)`` (scale 0, as nerfacc's kernel); points whose Newton
    iteration flips the sign of ``theta`` keep ``uv`` (nerfacc leaves them unwritten)."""
    _check(uv, params, eps, iters, (4,))
    params = torch.broadcast_to(params, uv.shape[:-1] + (4,))
    k1, k2, k3, k4 = torch.unbind(params.to(torch.float64), dim=-1)
    u, v = torch.unbind(uv, dim=-1)
    theta_d = torch.sqrt(u * u + v * v).clamp(-math.pi / 2, math.pi / 2).to(torch.float64)
    theta = theta_d.clone()
    active = theta_d.abs() > eps
    for _ in range(iters):
        t2 = theta * theta
        t4 = t2 * t2
        t6, t8 = t4 * t2, t4 * t4
        fix = (theta * (1 + k1 * t2 + k2 * t4 + k3 * t6 + k4 * t8) - theta_d) / (
            1 + 3 * k1 * t2 + 5 * k2 * t4 + 7 * k3 * t6 + 9 * k4 * t8)
        theta = torch.where(active, theta - fix, theta)
        active = active & ~(fix.abs() < eps)
        if not bool(active.any()):
            break
    big = theta_d.abs() > eps
    scale = torch.where(big, torch.tan(theta) / torch.where(big, theta_d, torch.ones_like(theta_d)),
                        torch.zeros_like(theta))
    flipped = ((theta_d < 0) & (theta > 0)) | ((theta_d > 0) & (theta < 0))
    out = uv * scale.to(uv.dtype)[..., None]
    return torch.where(flipped[..., None], uv, out)
