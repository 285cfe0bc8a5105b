"""Reference twins of the Gaussian splatting projection ops (pure torch, dtype-generic, no
validation), following gsplat 1.5.3's ``_torch_impl`` with its CUDA kernels' culling rules
(see :mod:`nerfkern.splat_projection`)."""

from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
from torch import Tensor

# the tile binning's twins live beside the rasterization's (one definition of the tile box)
from nerfkern.reference.splat_raster import isect_offset_encode, isect_tiles  # noqa: F401

ALPHA_THRESHOLD = 1.0 / 255.0


def _quat_to_rotmat(quats: Tensor) -> Tensor:
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    r = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)
    return r.reshape(quats.shape[:-1] + (3, 3))


def _triu(m: Tensor) -> Tensor:
    f = m.reshape(m.shape[:-2] + (9,))
    return (f[..., [0, 1, 2, 4, 5, 8]] + f[..., [0, 3, 6, 4, 7, 8]]) / 2.0


def quat_scale_to_covar_preci(quats: Tensor, scales: Tensor, compute_covar: bool = True,
                              compute_preci: bool = True, triu: bool = False
                              ) -> Tuple[Optional[Tensor], Optional[Tensor]]:
    """Twin: ``R diag(s)^2 R^T`` and ``R diag(s)^-2 R^T`` (gsplat's ``_quat_scale_to_covar_preci``)."""
    r = _quat_to_rotmat(quats)
    covars = precis = None
    if compute_covar:
        m = r * scales[..., None, :]
        covars = m @ m.transpose(-1, -2)
        covars = _triu(covars) if triu else covars
    if compute_preci:
        p = r / scales[..., None, :]
        precis = p @ p.transpose(-1, -2)
        precis = _triu(precis) if triu else precis
    return covars, precis


def _sym(c6: Tensor) -> Tensor:
    a, b, c, d, e, f = c6.unbind(-1)
    return torch.stack([a, b, c, b, d, e, c, e, f], -1).reshape(c6.shape[:-1] + (3, 3))


def fully_fused_projection(means: Tensor, covars: Optional[Tensor], quats: Optional[Tensor],
                           scales: Optional[Tensor], viewmats: Tensor, Ks: Tensor, width: int, height: int,
                           eps2d: float = 0.3, near_plane: float = 0.01, far_plane: float = 1e10,
                           radius_clip: float = 0.0, packed: bool = False, sparse_grad: bool = False,
                           calc_compensations: bool = False, camera_model: str = "pinhole",
                           opacities: Optional[Tensor] = None) -> tuple:
    """Twin of :func:`nerfkern.fully_fused_projection` (pinhole): world-to-camera, EWA
    projection with gsplat's fov clamp, eps2d blur, conics, compensations, radii and culling;
    culled entries 0."""
    if covars is None:
        cov3 = quat_scale_to_covar_preci(quats, scales, True, False)[0]
    else:
        cov3 = _sym(covars)
    rot = viewmats[..., :3, :3]  # [..., C, 3, 3]
    t = viewmats[..., :3, 3]
    p = torch.einsum("...cij,...nj->...cni", rot, means) + t[..., None, :]  # [..., C, N, 3]
    v = torch.einsum("...cij,...njk,...clk->...cnil", rot, cov3, rot)
    x, y, z = p.unbind(-1)
    depth_ok = (z >= near_plane) & (z <= far_plane)
    zs = torch.where(depth_ok, z, torch.ones_like(z))
    fx, fy = Ks[..., 0, 0, None], Ks[..., 1, 1, None]
    cx, cy = Ks[..., 0, 2, None], Ks[..., 1, 2, None]
    tan_fovx, tan_fovy = 0.5 * width / fx, 0.5 * height / fy
    lim_x_pos = (width - cx) / fx + 0.3 * tan_fovx
    lim_x_neg = cx / fx + 0.3 * tan_fovx
    lim_y_pos = (height - cy) / fy + 0.3 * tan_fovy
    lim_y_neg = cy / fy + 0.3 * tan_fovy
    tx = zs * torch.minimum(lim_x_pos, torch.maximum(-lim_x_neg, x / zs))
    ty = zs * torch.minimum(lim_y_pos, torch.maximum(-lim_y_neg, y / zs))
    o = torch.zeros_like(zs)
    jac = torch.stack([fx / zs, o, -fx * tx / zs**2, o, fy / zs, -fy * ty / zs**2], -1).reshape(zs.shape + (2, 3))
    s = jac @ v @ jac.transpose(-1, -2)
    det_orig = s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] * s[..., 1, 0]
    a = s[..., 0, 0] + eps2d
    d = s[..., 1, 1] + eps2d
    det = a * d - s[..., 0, 1] * s[..., 1, 0]
    ok = depth_ok & (det > 0)
    dets = torch.where(ok, det, torch.ones_like(det))
    comp = torch.sqrt(torch.clamp(det_orig / dets, min=0.0))
    extend = torch.full_like(z, 3.33)
    if opacities is not None:
        op = opacities.detach()[..., None, :].expand_as(z)
        if calc_compensations:
            op = op * comp.detach()
        ok = ok & (op >= ALPHA_THRESHOLD)
        ops = torch.where(ok, op, torch.ones_like(op))
        extend = torch.minimum(extend, torch.sqrt(2.0 * torch.log(ops / ALPHA_THRESHOLD)))
    rx = torch.ceil(extend * torch.sqrt(torch.where(ok, a, torch.ones_like(a)).detach()))
    ry = torch.ceil(extend * torch.sqrt(torch.where(ok, d, torch.ones_like(d)).detach()))
    ok = ok & ~((rx <= radius_clip) & (ry <= radius_clip))
    u = fx * x / zs + cx
    w = fy * y / zs + cy
    ud, wd = u.detach(), w.detach()
    ok = ok & ~((ud + rx <= 0) | (ud - rx >= width) | (wd + ry <= 0) | (wd - ry >= height))
    zero = torch.zeros_like(z)
    radii = torch.where(ok[..., None], torch.stack([rx, ry], -1).clamp(max=2147483520.0),
                        torch.zeros_like(rx)[..., None]).to(torch.int32)
    means2d = torch.where(ok[..., None], torch.stack([u, w], -1), zero[..., None])
    depths = torch.where(ok, z, zero)
    conics = torch.where(ok[..., None], torch.stack([d / dets, -s[..., 0, 1] / dets, a / dets], -1), zero[..., None])
    comps = torch.where(ok, comp, zero) if calc_compensations else None
    if packed:
        ids = ok.reshape((math.prod(ok.shape[:-2]),) + ok.shape[-2:]).nonzero()
        return (ids[:, 0], ids[:, 1], ids[:, 2], radii[ok], means2d[ok], depths[ok], conics[ok],
                comps[ok] if calc_compensations else None)
    return radii, means2d, depths, conics, comps


# gsplat's basis (Sloan, "Efficient Spherical Harmonic Evaluation"), its literals
def _sh_bases(nb: int, d: Tensor) -> Tensor:
    x, y, z = d.unbind(-1)
    out = [torch.full_like(x, 0.2820947917738781)]
    if nb > 1:
        a = -0.48860251190292
        out += [a * y, -a * z, a * x]
    if nb > 4:
        z2 = z * z
        tb = -1.092548430592079 * z
        ta = 0.5462742152960395
        c1 = x * x - y * y
        s1 = 2 * x * y
        out += [ta * s1, tb * y, 0.9461746957575601 * z2 - 0.3153915652525201, tb * x, ta * c1]
    if nb > 9:
        tc = -2.285228997322329 * z2 + 0.4570457994644658
        tb = 1.445305721320277 * z
        ta = -0.5900435899266435
        c2 = x * c1 - y * s1
        s2 = x * s1 + y * c1
        out += [ta * s2, tb * s1, tc * y, z * (1.865881662950577 * z2 - 1.119528997770346), tc * x, tb * c1,
                ta * c2]
    if nb > 16:
        td = z * (-4.683325804901025 * z2 + 2.007139630671868)
        tc = 3.31161143515146 * z2 - 0.47308734787878
        tb = -1.770130769779931 * z
        ta = 0.6258357354491763
        c3 = x * c2 - y * s2
        s3 = x * s2 + y * c2
        out += [ta * s3, tb * s2, tc * s1, td * y,
                1.984313483298443 * z2 * (1.865881662950577 * z2 - 1.119528997770346)
                + -1.006230589874905 * (0.9461746957575601 * z2 - 0.3153915652525201),
                td * x, tc * c1, tb * c2, ta * c3]
    return torch.stack(out, -1)


def spherical_harmonics(degrees_to_use: int, dirs: Tensor, coeffs: Tensor, masks: Optional[Tensor] = None) -> Tensor:
    """Twin: gsplat's ``_spherical_harmonics`` (normalised dirs, its basis), 0 where masked."""
    nb = (degrees_to_use + 1) ** 2
    if masks is not None:
        dirs = torch.where(masks[..., None], dirs, torch.ones_like(dirs))
    d = dirs / dirs.norm(dim=-1, keepdim=True)
    colors = (_sh_bases(nb, d)[..., None] * coeffs[..., :nb, :]).sum(-2)
    if masks is not None:
        colors = torch.where(masks[..., None], colors, torch.zeros_like(colors))
    return colors

