"""3D Gaussian splatting projection ops with gsplat 1.5.3's names, arguments and returns
(pinhole camera): covariances from quaternions and scales, the fused EWA projection (dense and
packed layouts), view-dependent colour from spherical harmonics, and the binning of projected
Gaussians into tiles (``isect_tiles``, ``isect_offset_encode``). Torch custom ops over Warp
kernels, with hand-written backward kernels."""

from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
from torch import Tensor

from nerfkern import _checks as C
from nerfkern._launch import arr, empty_output, launch, launch_elementwise, scalar
from nerfkern._op import KernelOp
from nerfkern.kernels import splat_projection as K
from nerfkern.kernels import splat_raster as KR

__all__ = ["quat_scale_to_covar_preci", "fully_fused_projection", "spherical_harmonics", "isect_tiles",
           "isect_offset_encode"]

_CAMERA_MODELS = ("pinhole", "ortho", "fisheye", "ftheta")


def _flat(t: Tensor) -> Tensor:
    return arr(t.reshape(-1))


# ------------------------------------------------------------------ quat_scale_to_covar_preci


def _qsc_forward(quats: Tensor, scales: Tensor, compute_covar: int, compute_preci: int,
                 triu: int) -> Tuple[Tensor, Tensor]:
    n = quats.shape[0]
    k = 6 if triu else 9
    covars = empty_output((n, k) if compute_covar else (0,), quats.dtype, quats.device)
    precis = empty_output((n, k) if compute_preci else (0,), quats.dtype, quats.device)
    launch(K.quat_scale_to_covar_preci_fwd_kernel, n,
           [_flat(quats), _flat(scales), compute_covar, compute_preci, triu, _flat(covars), _flat(precis)],
           quats.device, n)
    return covars, precis


def _qsc_backward(saved, grads, needs) -> dict:
    quats, scales = saved.quats, saved.scales
    n = quats.shape[0]
    gq = empty_output(quats.shape, quats.dtype, quats.device)
    gs = empty_output(scales.shape, scales.dtype, scales.device)
    gc, gp = grads.covars, grads.precis
    launch(K.quat_scale_to_covar_preci_bwd_kernel, n,
           [_flat(quats), _flat(scales), _flat(gc), _flat(gp), int(gc.numel() > 0), int(gp.numel() > 0),
            saved.triu, _flat(gq), _flat(gs)], quats.device, n)
    return {"quats": gq, "scales": gs}


_quat_scale_to_covar_preci = KernelOp(
    "quat_scale_to_covar_preci", _qsc_forward, outputs=("covars", "precis"), backward=_qsc_backward,
    differentiable=("quats", "scales"), save=("quats", "scales"), optional_grads=("covars", "precis"))


def _check_quats_scales(quats: Tensor, scales: Tensor, batch: tuple, qname: str = "quats",
                        sname: str = "scales", positive: bool = False) -> None:
    if tuple(quats.shape) != batch + (4,):
        raise ValueError(f"{qname} must have shape [..., 4] matching the batch, got {C.shape_str(quats)}")
    if tuple(scales.shape) != batch + (3,):
        raise ValueError(f"{sname} must have shape {list(batch + (3,))}, got {C.shape_str(scales)}")
    checks = C.ValueChecks()
    if quats.numel():
        checks.require((quats.square().sum(-1) > 0).all(), f"{qname} must be non-zero quaternions (w, x, y, z)")
        if positive:
            checks.require((scales > 0).all(), f"{sname} must be positive (the precision divides by them)")
        else:
            checks.require((scales >= 0).all(), f"{sname} must be non-negative")
    checks.run()


def quat_scale_to_covar_preci(quats: Tensor, scales: Tensor, compute_covar: bool = True,
                              compute_preci: bool = True, triu: bool = False
                              ) -> Tuple[Optional[Tensor], Optional[Tensor]]:
    """Covariance and precision matrices of Gaussians from quaternions and scales (gsplat's
    ``quat_scale_to_covar_preci``)::

        R = R(q / |q|)  (q = (w, x, y, z), not necessarily normalised)
        covar = R diag(s)^2 R^T,   preci = R diag(s)^-2 R^T = covar^-1

    Args:
        quats: ``[..., 4]`` float32 or float64, non-zero (``w`` first). Differentiable.
        scales: ``[..., 3]``, same dtype and device, non-negative (positive when
            ``compute_preci``). Differentiable.
        compute_covar, compute_preci: which outputs to compute (``None`` in place of the other).
        triu: return the upper triangles ``[..., 6]`` (xx, xy, xz, yy, yz, zz) instead of ``[..., 3, 3]``.

    Returns:
        ``(covars, precis)``: each ``[..., 3, 3]`` (``[..., 6]`` with ``triu``) or ``None``.

    Example:
        >>> q = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
        >>> s = torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
        >>> c, p = quat_scale_to_covar_preci(q, s, triu=True)
        >>> c.tolist(), p.tolist()[0][3]
        ([[1.0, 0.0, 0.0, 4.0, 0.0, 9.0]], 0.25)
    """
    C.check_floats(quats=quats, scales=scales)
    compute_covar = C.check_bool("compute_covar", compute_covar)
    compute_preci = C.check_bool("compute_preci", compute_preci)
    triu = C.check_bool("triu", triu)
    if quats.dim() < 1:
        raise ValueError(f"quats must have shape [..., 4], got {C.shape_str(quats)}")
    batch = tuple(quats.shape[:-1])
    _check_quats_scales(quats, scales, batch, positive=compute_preci)
    n = math.prod(batch)
    if n > C.INT32_MAX // 9:
        raise ValueError("quat_scale_to_covar_preci: too many Gaussians for one call; split it")
    covars, precis = _quat_scale_to_covar_preci(quats.reshape(n, 4).contiguous(), scales.reshape(n, 3).contiguous(),
                                                int(compute_covar), int(compute_preci), int(triu))
    tail = (6,) if triu else (3, 3)
    return (covars.reshape(batch + tail) if compute_covar else None,
            precis.reshape(batch + tail) if compute_preci else None)


# ------------------------------------------------------------------ fully_fused_projection


#: the projection's work per (camera, Gaussian) pair in samples, for splitting a CPU launch
#: over threads (a pair costs about as much as 16 samples of the per-sample kernels)
_PROJ_WORK = 16


def _proj_forward(means: Tensor, covars: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, viewmats: Tensor,
                  Ks: Tensor, width: int, height: int, eps2d: float, near_plane: float, far_plane: float,
                  radius_clip: float, calc_compensations: int) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    # radii last: a float output first lets torch's opcheck sum the outputs
    b, n = means.shape[0], means.shape[1]
    c = viewmats.shape[1]
    dt, dev = means.dtype, means.device
    radii = empty_output((b, c, n, 2), torch.int32, dev)
    means2d = empty_output((b, c, n, 2), dt, dev)
    depths = empty_output((b, c, n), dt, dev)
    conics = empty_output((b, c, n, 3), dt, dev)
    comps = empty_output((b, c, n) if calc_compensations else (0,), dt, dev)
    launch(K.fully_fused_projection_fwd_kernel, b * c * n,
           [_flat(means), _flat(covars), _flat(quats), _flat(scales), _flat(opacities), _flat(viewmats), _flat(Ks),
            c, n, width, height, scalar(eps2d, dt), scalar(near_plane, dt), scalar(far_plane, dt),
            scalar(radius_clip, dt), int(covars.dim() > 1), int(opacities.dim() > 1), calc_compensations,
            _flat(radii), _flat(means2d), _flat(depths), _flat(conics), _flat(comps)], dev, b * c * n * _PROJ_WORK)
    return means2d, depths, conics, comps, radii


def _proj_backward(saved, grads, needs) -> dict:
    means, covars, quats, scales, viewmats = saved.means, saved.covars, saved.quats, saved.scales, saved.viewmats
    b, n = means.shape[0], means.shape[1]
    c = viewmats.shape[1]
    dt, dev = means.dtype, means.device
    use_covars = covars.dim() > 1
    g_means = empty_output(means.shape, dt, dev)
    g_covars = empty_output(covars.shape if use_covars else (0,), dt, dev)
    g_quats = empty_output((0,) if use_covars else quats.shape, dt, dev)
    g_scales = empty_output((0,) if use_covars else scales.shape, dt, dev)
    want_vm = bool(needs.viewmats)
    part = empty_output((b, c, n, 12) if want_vm else (0,), dt, dev)
    gcomp = grads.compensations
    launch(K.fully_fused_projection_bwd_kernel, b * n,
           [_flat(means), _flat(covars), _flat(quats), _flat(scales), _flat(viewmats), _flat(saved.Ks),
            _flat(saved.radii), _flat(saved.conics), _flat(saved.compensations), _flat(grads.means2d),
            _flat(grads.depths), _flat(grads.conics), _flat(gcomp), c, n, saved.width, saved.height,
            scalar(saved.eps2d, dt), int(use_covars), int(gcomp.numel() > 0 and saved.compensations.numel() > 0),
            int(want_vm), _flat(g_means), _flat(g_covars), _flat(g_quats), _flat(g_scales), _flat(part)],
           dev, b * c * n)
    out = {"means": g_means}
    if use_covars:
        out["covars"] = g_covars
    else:
        out["quats"], out["scales"] = g_quats, g_scales
    if want_vm:
        g_vm = torch.zeros(viewmats.shape, dtype=dt, device=dev)
        g_vm[:, :, :3, :] = part.reshape(b, c, n, 3, 4).sum(2)
        out["viewmats"] = g_vm
    return out


_fully_fused_projection = KernelOp(
    "fully_fused_projection", _proj_forward, outputs=("means2d", "depths", "conics", "compensations", "radii"),
    backward=_proj_backward, differentiable=("means", "covars", "quats", "scales", "viewmats"),
    differentiable_outputs=("means2d", "depths", "conics", "compensations"),
    save=("means", "covars", "quats", "scales", "viewmats", "Ks", "radii", "conics", "compensations"),
    optional_grads=("compensations",))


def _check_camera_model(camera_model) -> None:
    if not isinstance(camera_model, str):
        raise TypeError(f"camera_model must be a str, got {type(camera_model).__name__}")
    if camera_model not in _CAMERA_MODELS:
        raise ValueError(f"camera_model must be one of {_CAMERA_MODELS}, got {camera_model!r}")
    if camera_model != "pinhole":
        raise NotImplementedError(f"camera_model={camera_model!r} is not implemented (only 'pinhole')")


def fully_fused_projection(means: Tensor, covars: Optional[Tensor], quats: Optional[Tensor],
                           scales: Optional[Tensor], viewmats: Tensor, Ks: Tensor, width: int, height: int,
                           eps2d: float = 0.3, near_plane: float = 0.01, far_plane: float = 1e10,
                           radius_clip: float = 0.0, packed: bool = False, sparse_grad: bool = False,
                           calc_compensations: bool = False, camera_model: str = "pinhole",
                           opacities: Optional[Tensor] = None) -> tuple:
    """Project 3D Gaussians into pinhole cameras (gsplat 1.5.3's ``fully_fused_projection``).

    For Gaussian ``n`` and camera ``c`` (``viewmats[c] = [[R, t], [0, 1]]`` world-to-camera,
    ``Ks[c] = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``)::

        p = R mean + t,  V = R covar R^T,  depth = p_z
        means2d = (fx p_x / p_z + cx, fy p_y / p_z + cy)
        S = J V J^T + eps2d I   (J the EWA Jacobian at p, with p_x / p_z and p_y / p_z clamped
                                 to 1.3x the field of view, as gsplat does)
        conics = S^-1 as (a, b, c) of [[a, b], [b, c]]
        compensations = sqrt(max(0, det(S - eps2d I) / det(S)))
        radii = (ceil(e sqrt(S_00)), ceil(e sqrt(S_11))), e = 3.33, or with ``opacities``
                min(3.33, sqrt(2 ln(o / (1/255)))) (o times the compensation when computed)

    A Gaussian is culled in a camera (radii 0, and there every other output 0) when
    ``depth < near_plane`` or ``depth > far_plane``, ``det(S) <= 0``, ``o < 1/255``, both radii
    ``<= radius_clip``, or its box ``means2d +- radii`` lies outside ``[0, width] x [0, height]``.

    Args:
        means: ``[..., N, 3]`` float32 or float64. Differentiable.
        covars: ``[..., N, 6]`` upper triangles (xx, xy, xz, yy, yz, zz), or ``None`` to use
            ``quats`` and ``scales``. Differentiable.
        quats, scales: ``[..., N, 4]`` (wxyz, non-zero) and ``[..., N, 3]`` (non-negative),
            used when ``covars`` is ``None``. Differentiable.
        viewmats: ``[..., C, 4, 4]``. Differentiable (rows 0-2; the last row gets gradient 0).
        Ks: ``[..., C, 3, 3]`` (not differentiated).
        width, height: image size in pixels (ints >= 1).
        eps2d, near_plane, far_plane, radius_clip: as above.
        packed: return the kept (camera, Gaussian) pairs only, in row-major order.
        sparse_grad: not implemented (``NotImplementedError`` when True).
        calc_compensations: compute ``compensations`` (``None`` otherwise).
        camera_model: ``"pinhole"`` (others raise ``NotImplementedError``).
        opacities: ``[..., N]`` or ``None`` (not differentiated).

    Returns:
        ``packed=False``: ``(radii, means2d, depths, conics, compensations)``: int32
        ``[..., C, N, 2]``, ``[..., C, N, 2]``, ``[..., C, N]``, ``[..., C, N, 3]``,
        ``[..., C, N]`` or ``None``.
        ``packed=True``: ``(batch_ids, camera_ids, gaussian_ids, radii, means2d, depths, conics,
        compensations)``: int64 ``[nnz]`` x3 (flattened batch index, camera, Gaussian),
        int32 ``[nnz, 2]``, ``[nnz, 2]``, ``[nnz]``, ``[nnz, 3]``, ``[nnz]`` or ``None``.

    Example:
        >>> means = torch.tensor([[0.0, 0.0, 2.0]], dtype=torch.float64)
        >>> quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
        >>> scales = torch.full((1, 3), 0.1, dtype=torch.float64)
        >>> K = torch.tensor([[[100.0, 0.0, 32.0], [0.0, 100.0, 32.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
        >>> radii, m2d, depths, conics, _ = fully_fused_projection(
        ...     means, None, quats, scales, torch.eye(4, dtype=torch.float64)[None], K, 64, 64)
        >>> radii.tolist(), m2d.tolist(), depths.tolist(), round(conics[0, 0, 0].item(), 6)
        ([[[17, 17]]], [[[32.0, 32.0]]], [[2.0]], 0.039526)
    """
    C.check_floats(means=means, covars=covars, quats=quats, scales=scales, viewmats=viewmats, Ks=Ks,
                   opacities=opacities)
    _check_camera_model(camera_model)
    width = C.check_int("width", width, ge=1)
    height = C.check_int("height", height, ge=1)
    eps2d = C.check_real("eps2d", eps2d, ge=0.0)
    near_plane = C.check_real("near_plane", near_plane)
    far_plane = C.check_real("far_plane", far_plane)
    radius_clip = C.check_real("radius_clip", radius_clip)
    packed = C.check_bool("packed", packed)
    sparse_grad = C.check_bool("sparse_grad", sparse_grad)
    calc_compensations = C.check_bool("calc_compensations", calc_compensations)
    if sparse_grad:
        raise NotImplementedError("sparse_grad=True is not implemented (the gradients are dense)")
    if means.dim() < 2 or means.shape[-1] != 3:
        raise ValueError(f"means must have shape [..., N, 3], got {C.shape_str(means)}")
    batch = tuple(means.shape[:-2])
    n = means.shape[-2]
    if viewmats.dim() != len(batch) + 3 or tuple(viewmats.shape[:len(batch)]) != batch or \
            tuple(viewmats.shape[-2:]) != (4, 4):
        raise ValueError(f"viewmats must have shape [..., C, 4, 4] (batch {list(batch)}), got "
                         f"{C.shape_str(viewmats)}")
    c = viewmats.shape[-3]
    if tuple(Ks.shape) != batch + (c, 3, 3):
        raise ValueError(f"Ks must have shape {list(batch + (c, 3, 3))} (3x3 per camera), got {C.shape_str(Ks)}")
    b = math.prod(batch)
    dev = means.device
    none = means.new_empty((0,))
    if covars is not None:
        if tuple(covars.shape) != batch + (n, 6):
            raise ValueError(f"covars must have shape {list(batch + (n, 6))} (upper triangles), got "
                             f"{C.shape_str(covars)}")
        covars_f, quats_f, scales_f = covars.reshape(b, n, 6).contiguous(), none, none
    else:
        if quats is None or scales is None:
            raise ValueError("covars is None: quats and scales are both required")
        _check_quats_scales(quats, scales, batch + (n,))
        covars_f, quats_f, scales_f = none, quats.reshape(b, n, 4).contiguous(), scales.reshape(b, n, 3).contiguous()
    if opacities is not None:
        if tuple(opacities.shape) != batch + (n,):
            raise ValueError(f"opacities must have shape {list(batch + (n,))}, got {C.shape_str(opacities)}")
        opac_f = opacities.detach().reshape(b, n).contiguous()
    else:
        opac_f = none
    for name, t in (("covars", covars), ("quats", quats), ("scales", scales), ("viewmats", viewmats), ("Ks", Ks),
                    ("opacities", opacities)):
        if t is not None:
            C.check_device(name, t, dev, "means")
    if b * c * n * 12 > C.INT32_MAX:
        raise ValueError("fully_fused_projection: too many (camera, Gaussian) pairs for one call; split it")
    means2d, depths, conics, comps, radii = _fully_fused_projection(
        means.reshape(b, n, 3).contiguous(), covars_f, quats_f, scales_f, opac_f, viewmats.reshape(b, c, 4, 4)
        .contiguous(), Ks.detach().reshape(b, c, 3, 3).contiguous(), width, height, eps2d, near_plane, far_plane,
        radius_clip, int(calc_compensations))
    if packed:
        flat = (radii > 0).all(-1).reshape(-1).nonzero().reshape(-1)  # the one read of the output size
        # flat row gathers (row-major order, as nonzero gives): no further host syncs
        b_ids, rest = flat // (c * n), flat % (c * n)

        def rows(t, k):
            return t.reshape(b * c * n, k).index_select(0, flat)

        return (b_ids, rest // n, rest % n, rows(radii, 2), rows(means2d, 2), rows(depths, 1).reshape(-1),
                rows(conics, 3), rows(comps, 1).reshape(-1) if calc_compensations else None)
    out = batch + (c, n)
    return (radii.reshape(out + (2,)), means2d.reshape(out + (2,)), depths.reshape(out), conics.reshape(out + (3,)),
            comps.reshape(out) if calc_compensations else None)


# ------------------------------------------------------------------ spherical_harmonics


def _sh_forward(dirs: Tensor, coeffs: Tensor, masks: Tensor, degree: int) -> Tensor:
    n = dirs.shape[0]
    colors = empty_output((n, 3), dirs.dtype, dirs.device)
    launch_elementwise(K.spherical_harmonics_fwd_kernel, n,
                       [arr(dirs, vec=3), arr(coeffs, vec=3), masks, degree, arr(colors, vec=3)], dirs.device,
                       n * (degree + 1) ** 2)
    return colors


def _sh_backward(saved, grads, needs) -> dict:
    dirs, coeffs = saved.dirs, saved.coeffs
    n, dev = dirs.shape[0], dirs.device
    want_dirs = bool(needs.dirs)
    g_coeffs = empty_output(coeffs.shape, coeffs.dtype, dev)
    g_dirs = empty_output(dirs.shape if want_dirs else (0, 3), dirs.dtype, dev)
    launch_elementwise(K.spherical_harmonics_bwd_kernel, n,
                       [arr(dirs, vec=3), arr(coeffs, vec=3), saved.masks, arr(grads.colors, vec=3), saved.degree,
                        int(want_dirs), arr(g_coeffs, vec=3), arr(g_dirs, vec=3)],
                       dev, n * (saved.degree + 1) ** 2)
    return {"coeffs": g_coeffs, "dirs": g_dirs if want_dirs else None}


def _sh_render(means: Tensor, cam_x: float, cam_y: float, cam_z: float, sh0: Tensor, shN: Tensor, radii: Tensor,
               depths: Tensor, degree: int, with_depth: int) -> Tensor:
    n = means.shape[0]
    colors = empty_output((n, 4 if with_depth else 3), means.dtype, means.device)
    cam = [scalar(v, means.dtype) for v in (cam_x, cam_y, cam_z)]
    launch_elementwise(K.spherical_harmonics_render_kernel, n,
                       [arr(means, vec=3), *cam, arr(sh0, vec=3), arr(shN, vec=3), radii, depths, degree,
                        with_depth, colors], means.device, n * (degree + 1) ** 2)
    return colors


#: the model's colours for one camera, forward only, from trusted inputs: ``means [M, 3]``,
#: the camera centre ``campos`` as three floats, ``sh0 [M, 1, 3]``, ``shN [M, K - 1, 3]``, ``radii [M, 2]`` int32,
#: ``depths [M]``; ``clamp_min(spherical_harmonics(degree, means - campos, cat([sh0, shN], 1),
#: masks=(radii > 0).all(-1)) + 0.5, 0)`` bit for bit, with ``depths`` as a fourth channel
#: when ``with_depth``
_sh_render_op = KernelOp("spherical_harmonics_render", _sh_render, outputs=("colors",))


def project_trusted(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, viewmats: Tensor, Ks: Tensor,
                    width: int, height: int, eps2d: float, near_plane: float, far_plane: float,
                    radius_clip: float) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`fully_fused_projection` (dense, no compensations) of ``means [N, 3]`` etc. into
    the cameras ``viewmats [C, 4, 4]``, ``Ks [C, 3, 3]``, without its checks (the caller's
    inputs are known good): ``(radii [C, N, 2], means2d [C, N, 2], depths [C, N], conics
    [C, N, 3])``, the same bits."""
    n, c = means.shape[0], viewmats.shape[0]
    none = means.new_empty((0,))
    means2d, depths, conics, _, radii = _fully_fused_projection(
        means.reshape(1, n, 3).contiguous(), none, quats.reshape(1, n, 4).contiguous(),
        scales.reshape(1, n, 3).contiguous(), opacities.detach().reshape(1, n).contiguous(),
        viewmats.reshape(1, c, 4, 4).contiguous(), Ks.detach().reshape(1, c, 3, 3).contiguous(), width, height, eps2d,
        near_plane, far_plane, radius_clip, 0)
    return radii.reshape(c, n, 2), means2d.reshape(c, n, 2), depths.reshape(c, n), conics.reshape(c, n, 3)


def sh_colors_trusted(degree: int, means: Tensor, campos: Tensor, sh0: Tensor, shN: Tensor, radii: Tensor,
                      depths: Optional[Tensor] = None) -> Tensor:
    """The colours the gsplat front gives the rasterizer from spherical harmonics, for one
    camera at ``campos [3]``, without checks: ``clamp_min(spherical_harmonics(degree, means -
    campos, cat([sh0, shN], 1), masks=(radii > 0).all(-1)) + 0.5, 0)`` (``[N, 3]``; with
    ``depths [N]`` appended as a fourth channel, ``[N, 4]``), bit for bit, without forming the
    concatenated coefficients or the directions. Forward only."""
    degree = C.check_int("degree", degree, ge=0, le=4)
    n = means.shape[0]
    if means.shape != (n, 3) or sh0.shape != (n, 1, 3) or shN.dim() != 3 or shN.shape[0] != n or \
            shN.shape[2] != 3 or 1 + shN.shape[1] < (degree + 1) ** 2 or radii.shape != (n, 2) or \
            (depths is not None and depths.shape != (n,)) or campos.numel() != 3:
        raise ValueError(f"sh_colors_trusted: means [N, 3], campos [3], sh0 [N, 1, 3], shN [N, K - 1, 3] with "
                         f"K >= {(degree + 1) ** 2}, radii [N, 2], depths [N]; got {C.shape_str(means)}, "
                         f"{C.shape_str(campos)}, {C.shape_str(sh0)}, {C.shape_str(shN)}, {C.shape_str(radii)}, "
                         f"{None if depths is None else C.shape_str(depths)}")
    with_depth = depths is not None
    cam_x, cam_y, cam_z = campos.detach().reshape(3).tolist()  # exact: a float32 or float64 value is a Python float
    return _sh_render_op(means.contiguous(), cam_x, cam_y, cam_z, sh0.contiguous(), shN.contiguous(),
                         radii.to(torch.int32).contiguous(), (depths if with_depth else means[:, 0]).contiguous(),
                         degree, int(with_depth))


#: the fused colour op on flat rows: ``dirs [M, 3]``, ``coeffs [M, K, 3]``, ``masks [M]`` (bool)
_spherical_harmonics = KernelOp("spherical_harmonics", _sh_forward, outputs=("colors",), backward=_sh_backward,
                                differentiable=("dirs", "coeffs"), save=("dirs", "coeffs", "masks"))


def spherical_harmonics(degrees_to_use: int, dirs: Tensor, coeffs: Tensor, masks: Optional[Tensor] = None) -> Tensor:
    """View-dependent colour from real spherical harmonics (gsplat's ``spherical_harmonics``)::

        colors[..., ch] = sum_{k < (d+1)^2} Y_k(dirs / |dirs|) coeffs[..., k, ch]

    with ``d = degrees_to_use`` and gsplat's basis and literals (Sloan's "Efficient Spherical
    Harmonic Evaluation"; ``Y_0 = 0.2820947917738781``, ``Y_1..3 = 0.48860251190292 (-y, z, -x)``,
    ...; the polynomials in :mod:`nerfkern.kernels.splat_projection`), one kernel thread per
    point: the basis and the contraction stay in registers. The backward gives ``coeffs`` the
    basis times the colour cotangent (0 for ``k >= (d+1)^2``) and ``dirs`` the gradient through
    the normalisation, ``(v - (v . u) u) / |dirs|`` with ``u = dirs / |dirs|`` and ``v`` the
    gradient in ``u``, as gsplat's CUDA kernel. No offset or clamp is applied (gsplat's
    rasterizer adds 0.5 and clamps later). Where ``masks`` is False the colour is 0 and no
    gradient flows.

    Args:
        degrees_to_use: 0..4.
        dirs: ``[..., 3]`` float32 or float64, non-zero (normalised here). Differentiable.
        coeffs: ``[..., K, 3]`` with ``K >= (d+1)^2``. Differentiable.
        masks: optional bool ``[...]``.

    Returns:
        ``[..., 3]``.

    Example:
        >>> coeffs = torch.zeros(1, 4, 3, dtype=torch.float64); coeffs[0, 2] = 1.0
        >>> [round(v, 6) for v in spherical_harmonics(1, torch.tensor([[0.0, 0.0, 2.0]], dtype=torch.float64),
        ...                                           coeffs)[0].tolist()]
        [0.488603, 0.488603, 0.488603]
    """
    degree = C.check_int("degrees_to_use", degrees_to_use, ge=0, le=4)
    C.check_floats(dirs=dirs, coeffs=coeffs)
    if dirs.dim() < 1 or dirs.shape[-1] != 3:
        raise ValueError(f"dirs must have shape [..., 3], got {C.shape_str(dirs)}")
    batch = tuple(dirs.shape[:-1])
    nb = (degree + 1) ** 2
    if coeffs.dim() != len(batch) + 2 or tuple(coeffs.shape[:-2]) != batch or coeffs.shape[-1] != 3 or \
            coeffs.shape[-2] < nb:
        raise ValueError(f"coeffs must have shape [..., K, 3] with batch {list(batch)} and K >= {nb}, got "
                         f"{C.shape_str(coeffs)}")
    if masks is not None:
        C.check_tensor("masks", masks, dtype=torch.bool)
        if tuple(masks.shape) != batch:
            raise ValueError(f"masks must have shape {list(batch)}, got {C.shape_str(masks)}")
        C.check_device("masks", masks, dirs.device, "dirs")
    if coeffs.numel() > C.INT32_MAX:
        raise ValueError("spherical_harmonics: too many coefficients for one call; split it")
    checks = C.ValueChecks()
    if dirs.numel():
        nonzero = dirs.square().sum(-1) > 0
        checks.require((nonzero | ~masks).all() if masks is not None else nonzero.all(),
                       "dirs must be non-zero vectors")
    checks.run()
    m = dirs.numel() // 3
    flat_masks = (torch.ones(m, dtype=torch.bool, device=dirs.device) if masks is None
                  else masks.reshape(m).contiguous())
    colors = _spherical_harmonics(dirs.reshape(m, 3).contiguous(), coeffs.reshape(m, coeffs.shape[-2], 3).contiguous(),
                                  flat_masks, degree)
    return colors.reshape(batch + (3,))


# ------------------------------------------------------------------ isect_tiles

#: bits of an intersection id left for the image and tile ids (the sign bit stays clear)
KEY_BITS = 31


def key_bits(n_images: int, n_tiles: int) -> Tuple[int, int]:
    """``(image_n_bits, tile_n_bits)``: gsplat's ``bit_length`` of the image count and of
    the tile count; ``ValueError`` when they do not fit :data:`KEY_BITS`."""
    image_bits, tile_bits = int(n_images).bit_length(), int(n_tiles).bit_length()
    if image_bits + tile_bits > KEY_BITS:
        raise ValueError(f"{n_images} images of {n_tiles} tiles need {image_bits} + {tile_bits} bits of the "
                         f"intersection id; at most {KEY_BITS} fit")
    return image_bits, tile_bits


def depth_keys(depths: Tensor) -> Tensor:
    """The low 32 bits of an intersection id: the float32 bit pattern of each depth,
    zero-extended to int64 (gsplat's; positive depths sort by value)."""
    return depths.to(torch.float32).contiguous().view(torch.int32).to(torch.int64) & 0xFFFFFFFF


def _isect_count(means2d: Tensor, radii: Tensor, tile_size: int, tile_width: int, tile_height: int) -> Tensor:
    m = radii.shape[0] // 2
    out = torch.empty((m,), dtype=torch.int32, device=means2d.device)
    launch(KR.isect_tiles_count_kernel, m, [means2d, radii, tile_size, tile_width, tile_height, out],
           means2d.device, m)
    return out


def _isect_boxes(means2d: Tensor, radii: Tensor, tile_size: int, tile_width: int,
                 tile_height: int) -> Tuple[Tensor, Tensor]:
    m = radii.shape[0] // 2
    tiles = torch.empty((m,), dtype=torch.int32, device=means2d.device)
    boxes = torch.empty((4 * m,), dtype=torch.int32, device=means2d.device)
    launch_elementwise(K.isect_tiles_box_kernel, m,
                       [arr(means2d[:2 * m].view(m, 2), vec=2), arr(radii[:2 * m].view(m, 2), vec=2), tile_size,
                        tile_width, tile_height, tiles, arr(boxes.view(m, 4), vec=4)], means2d.device)
    return tiles, boxes


def _isect_write(means2d: Tensor, radii: Tensor, depth_keys: Tensor, image_ids: Tensor, cum_tiles: Tensor,
                 n_isects: int, n_per_image: int, tile_size: int, tile_width: int, tile_height: int,
                 tile_n_bits: int) -> Tuple[Tensor, Tensor]:
    m = depth_keys.shape[0]
    isect_ids = torch.zeros((n_isects,), dtype=torch.int64, device=means2d.device)
    flatten_ids = torch.zeros((n_isects,), dtype=torch.int32, device=means2d.device)
    launch(KR.isect_tiles_write_kernel, m,
           [means2d, radii, depth_keys, image_ids, cum_tiles, n_per_image, tile_size, tile_width, tile_height,
            tile_n_bits, isect_ids, flatten_ids], means2d.device, max(m, n_isects))
    return isect_ids, flatten_ids


def _isect_bin(order: Tensor, sorted_keys: Tensor, boxes: Tensor, n_images: int, tile_width: int,
               tile_height: int, tile_n_bits: int, n_isects: int, n_parts: int,
               zero_fill: int) -> Tuple[Tensor, Tensor]:
    dev = order.device
    m = order.shape[0]
    new = torch.zeros if zero_fill else torch.empty
    isect_ids = new((n_isects,), dtype=torch.int64, device=dev)
    flatten_ids = new((n_isects,), dtype=torch.int32, device=dev)
    sorted_boxes = torch.empty((m, 4), dtype=torch.int32, device=dev)
    diffs = torch.zeros((n_parts, n_images, tile_height + 1, tile_width + 1), dtype=torch.int32, device=dev)
    launch(K.isect_tiles_hist_kernel, n_parts,
           [order, sorted_keys, arr(boxes.view(-1, 4), vec=4), n_images, n_parts, tile_width, tile_height,
            arr(sorted_boxes, vec=4), diffs.view(-1)], dev, m)
    counts = diffs.cumsum(2).cumsum(3)[:, :, :tile_height, :tile_width].reshape(n_parts, -1)  # [part, bucket]
    total = counts.sum(0)
    # each part's cursor in each bucket: the bucket's start, then the earlier parts' entries
    cursors = (torch.cumsum(total, 0) - total) + (torch.cumsum(counts, 0) - counts)
    launch(K.isect_tiles_scatter_kernel, n_parts,
           [order, sorted_keys, arr(sorted_boxes, vec=4), n_images, n_parts, tile_width, tile_height, tile_n_bits,
            cursors.to(torch.int32).reshape(-1), isect_ids, flatten_ids], dev, m + n_isects)
    return isect_ids, flatten_ids


_isect_count_op = KernelOp("isect_tiles_tile_counts", _isect_count, outputs=("tiles_per_gauss",))
_isect_box_op = KernelOp("isect_tiles_box", _isect_boxes, outputs=("tiles_per_gauss", "sorted_boxes"))
_isect_write_op = KernelOp("isect_tiles_gaussian_major", _isect_write, outputs=("isect_ids", "flatten_ids"))
_isect_bin_op = KernelOp("isect_tiles_bin", _isect_bin, outputs=("isect_ids", "flatten_ids"))


def _check_tiles(tile_size, tile_width, tile_height) -> Tuple[int, int, int]:
    return (C.check_int("tile_size", tile_size, ge=1, le=1024), C.check_int("tile_width", tile_width, ge=1),
            C.check_int("tile_height", tile_height, ge=1))


def _check_index(name: str, t, n: Optional[int]) -> Tensor:
    C.check_tensor(name, t)
    if t.dtype not in (torch.int32, torch.int64):
        raise TypeError(f"{name} must be int32 or int64, got {t.dtype}")
    if t.dim() != 1 or (n is not None and t.shape[0] != n):
        raise ValueError(f"{name} must have shape [{'nnz' if n is None else n}], got {C.shape_str(t)}")
    return t


def isect_tiles(means2d: Tensor, radii: Tensor, depths: Tensor, tile_size: int, tile_width: int, tile_height: int,
                sort: bool = True, segmented: bool = False, packed: bool = False, n_images: Optional[int] = None,
                image_ids: Optional[Tensor] = None,
                gaussian_ids: Optional[Tensor] = None) -> Tuple[Tensor, Tensor, Tensor]:
    """Map projected Gaussians to the tiles their boxes touch (gsplat's ``isect_tiles``).

    Gaussian ``i`` with radii ``(rx, ry)`` (both ``> 0``, else no tile) touches the tiles
    ``[x0, x1) x [y0, y1)`` with ``x0 = clamp(floor(mx / s - rx / s), 0, tile_width)``,
    ``x1 = clamp(ceil(mx / s + rx / s), 0, tile_width)`` (``y`` alike; ``s = tile_size``).
    Each (Gaussian, tile) pair is one intersection with the int64 id
    ``image_id << (32 + tile_n_bits) | tile_id << 32 | depth_bits`` (``tile_id = y
    tile_width + x``, ``tile_n_bits = (tile_width tile_height).bit_length()``,
    ``depth_bits`` the float32 bit pattern of the depth, zero-extended) and the flat
    Gaussian index (``image N + i`` dense, ``i`` packed). Unsorted, intersections come
    Gaussian by Gaussian, each box row-major; ``sort=True`` gives them in the order of a
    stable sort by id (equal ids keep that order: equal depths in a tile stay in Gaussian
    order), bit for bit.

    On the CPU the sort is not a sort of the ids: the Gaussians are sorted once by
    ``image << 32 | depth_bits`` (stable, so equal keys stay in index order), and their
    intersections are then placed by a stable counting sort over the (image, tile) buckets
    (a histogram, its exclusive scan, and a scatter in depth order, the sorted Gaussians cut
    into ``torch.get_num_threads()`` contiguous parts, each with its own cursors in every
    bucket), which gives exactly the stable sort's order. On CUDA
    the ids are sorted (stable radix sort).

    Args:
        means2d: ``[..., N, 2]`` (``[nnz, 2]`` packed) float32 or float64.
        radii: ``[..., N, 2]`` (``[nnz, 2]``) int32 or int64, pixels.
        depths: ``[..., N]`` (``[nnz]``), dtype of ``means2d``.
        tile_size, tile_width, tile_height: ints ``>= 1``; ``image_n_bits + tile_n_bits
            <= 31`` (``image_n_bits`` the image count's ``bit_length``).
        sort: sort by id (default True).
        segmented: accepted for gsplat's signature; the result is that of the full sort.
        packed: ``means2d``, ``radii``, ``depths`` are ``[nnz, ...]`` and ``image_ids``
            (``[nnz]``, values in ``[0, n_images)``), ``gaussian_ids`` (``[nnz]``) and
            ``n_images`` are required.

    Returns:
        ``(tiles_per_gauss, isect_ids, flatten_ids)``: int32 ``[..., N]`` (``[nnz]``),
        int64 ``[n_isects]``, int32 ``[n_isects]``. Not differentiable.

    Example:
        >>> means2d = torch.tensor([[[8.0, 8.0], [20.0, 4.0]]])
        >>> radii = torch.tensor([[[3, 3], [6, 2]]], dtype=torch.int32)
        >>> depths = torch.tensor([[2.0, 1.0]])
        >>> tiles, ids, flat = isect_tiles(means2d, radii, depths, 16, 2, 2)
        >>> tiles.tolist(), (ids >> 32).tolist(), flat.tolist()
        ([[1, 2]], [0, 0, 1], [1, 0, 1])
    """
    C.check_floats(means2d=means2d, depths=depths)
    C.check_tensor("radii", radii)
    if radii.dtype not in (torch.int32, torch.int64):
        raise TypeError(f"radii must be int32 or int64, got {radii.dtype}")
    if radii.device != means2d.device:
        raise ValueError(f"mixed devices: radii is on {radii.device} but means2d is on {means2d.device}")
    tile_size, tile_width, tile_height = _check_tiles(tile_size, tile_width, tile_height)
    sort, segmented, packed = C.check_bool("sort", sort), C.check_bool("segmented", segmented), C.check_bool(
        "packed", packed)
    device = means2d.device
    checks = C.ValueChecks()
    if packed:
        if means2d.dim() != 2 or means2d.shape[-1] != 2:
            raise ValueError(f"means2d must have shape [nnz, 2] when packed, got {C.shape_str(means2d)}")
        nnz = means2d.shape[0]
        if radii.shape != (nnz, 2):
            raise ValueError(f"radii must have shape [{nnz}, 2] (that of means2d), got {C.shape_str(radii)}")
        if depths.shape != (nnz,):
            raise ValueError(f"depths must have shape [{nnz}], got {C.shape_str(depths)}")
        if n_images is None or image_ids is None or gaussian_ids is None:
            raise ValueError("n_images, image_ids and gaussian_ids are required when packed is True")
        n_img = C.check_int("n_images", n_images, ge=1)
        _check_index("image_ids", image_ids, nnz)
        _check_index("gaussian_ids", gaussian_ids, nnz)
        for name, t in (("image_ids", image_ids), ("gaussian_ids", gaussian_ids)):
            if t.device != device:
                raise ValueError(f"mixed devices: {name} is on {t.device} but means2d is on {device}")
        checks.range(f"image_ids must lie in [0, n_images) = [0, {n_img})", image_ids, 0, n_img - 1)
        lead, n_per_image = (nnz,), 0
        img = image_ids.to(torch.int64).contiguous()
    else:
        if means2d.dim() < 2 or means2d.shape[-1] != 2:
            raise ValueError(f"means2d must have shape [..., N, 2], got {C.shape_str(means2d)}")
        lead = means2d.shape[:-1]
        if radii.shape != means2d.shape:
            raise ValueError(f"radii must have shape {list(means2d.shape)} (that of means2d), got "
                             f"{C.shape_str(radii)}")
        if depths.shape != lead:
            raise ValueError(f"depths must have shape {list(lead)}, got {C.shape_str(depths)}")
        n_img = math.prod(lead[:-1])
        n_per_image = lead[-1]
        img = torch.zeros((0,), dtype=torch.int64, device=device)
    _, tile_bits = key_bits(max(n_img, 1), tile_width * tile_height)
    checks.run()
    m = means2d.numel() // 2
    if m > C.INT32_MAX // 4:
        raise ValueError("isect_tiles: more than 2**29 Gaussians; split the batch")
    flat = means2d.reshape(-1).contiguous()
    rad = radii.reshape(-1).clamp(-C.INT32_MAX, C.INT32_MAX).to(torch.int32).contiguous()
    keys = depth_keys(depths.reshape(-1))
    if sort and m > 0 and device.type == "cpu":
        tiles, boxes = _isect_box_op(flat, rad, tile_size, tile_width, tile_height)
        n_isects = _count_isects(tiles)
        if packed:
            keys = keys | (img << 32)
        elif n_img > 1:
            keys = keys | (torch.arange(m, device=device) // n_per_image << 32)
        if packed or n_img > 1:
            sorted_keys, order = torch.sort(keys, stable=True)
        else:  # one image: the depth bits alone, as int32 with the sign bit flipped (the same order, cheaper)
            order = torch.sort((keys ^ 0x80000000).to(torch.int32), stable=True).indices
            sorted_keys = keys.index_select(0, order)
        n_parts = max(1, min(torch.get_num_threads(), m))
        isect_ids, flatten_ids = _isect_bin_op(order, sorted_keys, boxes, n_img, tile_width, tile_height, tile_bits,
                                               n_isects, n_parts, int(packed))
        return tiles.reshape(lead), isect_ids, flatten_ids
    tiles = _isect_count_op(flat, rad, tile_size, tile_width, tile_height)
    n_isects = _count_isects(tiles)
    cum = torch.cumsum(tiles, 0, dtype=torch.int64)
    isect_ids, flatten_ids = _isect_write_op(flat, rad, keys, img, cum, n_isects, n_per_image, tile_size,
                                             tile_width, tile_height, tile_bits)
    if sort and n_isects > 0:
        isect_ids, order = torch.sort(isect_ids, stable=True)
        flatten_ids = flatten_ids[order]
    return tiles.reshape(lead), isect_ids, flatten_ids


def _count_isects(tiles: Tensor) -> int:
    n_isects = int(tiles.sum(dtype=torch.int64).item()) if tiles.numel() > 0 else 0
    if n_isects > C.INT32_MAX:
        raise ValueError(f"isect_tiles: {n_isects} intersections; nerfkern supports at most 2**31 - 1")
    return n_isects


# ------------------------------------------------------------------ isect_offset_encode


def _offset_encode(isect_ids: Tensor, n_images: int, tile_width: int, tile_height: int, tile_n_bits: int,
                   n_parts: int) -> Tuple[Tensor, Tensor]:
    n_tiles = tile_width * tile_height
    dev = isect_ids.device
    out = torch.empty((n_images, tile_height, tile_width), dtype=torch.int32, device=dev)
    unsorted = torch.zeros((n_parts,), dtype=torch.int32, device=dev)
    if dev.type == "cpu":  # one pass per part: the sortedness flags and the offsets
        n_rows = isect_ids.shape[0] // K.SCAN_ROW
        rows = arr(isect_ids[: n_rows * K.SCAN_ROW].view(n_rows, K.SCAN_ROW), vec=K.SCAN_ROW)
        launch(K.isect_offset_encode_scan_kernel, n_parts,
               [isect_ids, rows, n_parts, n_tiles, tile_n_bits, unsorted, out.view(-1)], dev,
               isect_ids.shape[0] + n_images * n_tiles * 16)
    else:  # one thread per tile ray (the caller checks the order)
        launch(KR.isect_offset_encode_fwd_kernel, n_images * n_tiles, [isect_ids, n_tiles, tile_n_bits, out.view(-1)],
               dev, n_images * n_tiles * 16)
    return out, unsorted


_offset_encode_op = KernelOp("isect_tile_offsets", _offset_encode, outputs=("offsets", "unsorted"))


def offsets_and_order(isect_ids: Tensor, n_images: int, tile_width: int, tile_height: int,
                      tile_bits: int) -> Tuple[Tensor, Tensor]:
    """The op of :func:`isect_offset_encode` without its checks: ``(offsets, unsorted)``, the
    CPU scan split over torch's threads (``unsorted`` flags an id below its predecessor)."""
    n_parts = max(1, min(torch.get_num_threads(), isect_ids.shape[0])) if isect_ids.device.type == "cpu" else 1
    return _offset_encode_op(isect_ids.contiguous(), n_images, tile_width, tile_height, tile_bits, n_parts)


def isect_offset_encode(isect_ids: Tensor, n_images: int, tile_width: int, tile_height: int) -> Tensor:
    """Per-tile start offsets of sorted intersection ids (gsplat's ``isect_offset_encode``).

    ``offsets[i, y, x]`` is the number of ids whose ``(image, tile)`` part ``id >> 32`` is
    below ``i << tile_n_bits | (y tile_width + x)``: tile ``(i, y, x)``'s intersections are
    ``offsets[i, y, x]`` up to the next tile's offset (``n_isects`` after the last).

    Args:
        isect_ids: ``[n_isects]`` int64, sorted (from :func:`isect_tiles` with ``sort=True``);
            ``ValueError`` otherwise (on the CPU found by the same in-bounds pass that
            finds the offsets, so raised after it).
        n_images: int ``>= 1``.
        tile_width, tile_height: ints ``>= 1``.

    Returns:
        ``[n_images, tile_height, tile_width]`` int32.

    Example:
        >>> ids = torch.tensor([0, 2, 2, 3], dtype=torch.int64) << 32
        >>> isect_offset_encode(ids, 1, 2, 2).tolist()
        [[[0, 1], [1, 3]]]
    """
    C.check_tensor("isect_ids", isect_ids, dtype=torch.int64, dim=1)
    n_images = C.check_int("n_images", n_images, ge=1)
    tile_width, tile_height = C.check_int("tile_width", tile_width, ge=1), C.check_int("tile_height", tile_height,
                                                                                     ge=1)
    _, tile_bits = key_bits(n_images, tile_width * tile_height)
    message = "isect_ids must be sorted (isect_tiles with sort=True)"
    cpu = isect_ids.device.type == "cpu"
    checks = C.ValueChecks()
    if isect_ids.numel() > 1 and not cpu:
        d = isect_ids.detach()
        checks.require((d[1:] >= d[:-1]).all(), message)
    checks.run()
    offsets, unsorted = offsets_and_order(isect_ids, n_images, tile_width, tile_height, tile_bits)
    if isect_ids.numel() > 1 and cpu:  # the scan flagged any unsorted pair
        checks.require(unsorted.max() == 0, message)
        checks.run()
    return offsets
