"""Volume rendering: the fused compositing op, the nerfacc 0.5 transmittance/weight/visibility
family, ``accumulate_along_rays`` and the original NeRF code's quadrature renderer.

Layouts (nerfacc 0.5): batched per-sample tensors ``[n_rays, n_samples]`` (values
``[n_rays, n_samples, D]``), or packed ``[n_samples]`` (values ``[n_samples, D]``) with
``packed_info`` int64 ``[n_rays, 2]`` rows of (start, count), or sorted ``ray_indices``
int64 ``[n_samples]`` plus ``n_rays``. Empty rays and zero rays are allowed.

Numerics (every op): ``tau_i = sigma_i * (t_end_i - t_start_i)`` (0 on an empty interval),
``alpha_i = 1 - exp(-tau_i)`` computed without cancellation, ``T_i = exp(-sum_{j<i} tau_j)``
(density) or ``prod_{j<i} (1 - alpha_j)`` (alpha), ``w_i = T_i alpha_i``.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from nerfkern import _checks as C
from nerfkern._launch import arr, launch, launch_elementwise, per_sample_like, scalar, small_call_threads
from nerfkern._op import KernelOp
from nerfkern._outputs import RenderOutput
from nerfkern.kernels import render as K
from nerfkern.pack import Layout, n_rays as _n_rays, resolve_layout
from nerfkern.scan import exclusive_scan

__all__ = [
    "RenderOutput",
    "volume_render",
    "volume_render_quadrature",
    "render_transmittance_from_density",
    "render_transmittance_from_alpha",
    "render_weight_from_density",
    "render_weight_from_alpha",
    "render_visibility_from_density",
    "render_visibility_from_alpha",
    "accumulate_along_rays",
]


# --------------------------------------------------------------------------- fused op


#: Work-size divisors for the launcher's split decision: samples per unit of work counted
#: against the launcher's MIN_SAMPLES_PER_CHUNK (see docs/benchmarks.md for the measurements).
_TRANSMIT_COST, _SCAN_COST, _SCAN_BWD_COST = 10, 4, 2


def _transmit(t_starts: Tensor, t_ends: Tensor, sigmas: Tensor, out: Tensor, covers_all: bool):
    """``(alphas, decays)`` of every sample from the element-wise transmit kernel.

    ``alphas`` is written into ``out`` (a per-sample output the per-ray kernel then
    overwrites sample by sample) when every sample belongs to a ray; with gaps, ``out``
    must keep its zeros there, so both go to a temporary.
    """
    n = sigmas.shape[0]
    if covers_all:
        alphas, decays = out, torch.empty_like(sigmas)
    else:
        alphas, decays = torch.empty((2, n), dtype=sigmas.dtype, device=sigmas.device).unbind(0)
    launch_elementwise(K.volume_render_transmit_kernel, n,
                       dict(t_starts=arr(t_starts), t_ends=arr(t_ends), sigmas=arr(sigmas), alphas=arr(alphas),
                            decays=arr(decays)),
                       sigmas.device, n // _TRANSMIT_COST)
    return alphas, decays


def _volume_render_forward(t_starts: Tensor, t_ends: Tensor, sigmas: Tensor, rgbs: Tensor, packed_info: Tensor,
                           stride: int, covers_all: bool, early_stop_eps: float
                           ) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    n_rays = _n_rays(sigmas, packed_info, stride)
    colors = sigmas.new_empty((n_rays, 3))
    opacities = sigmas.new_empty((n_rays,))
    depths = sigmas.new_empty((n_rays,))
    weights = per_sample_like(sigmas, covers_all)
    n_used = torch.empty((n_rays,), dtype=torch.int32, device=sigmas.device)
    alphas, decays = _transmit(t_starts, t_ends, sigmas, weights, covers_all)
    launch(
        K.volume_render_fwd_kernel, n_rays,
        dict(packed_info=arr(packed_info.reshape(-1)), stride=stride, t_starts=arr(t_starts), t_ends=arr(t_ends),
             rgbs=arr(rgbs, vec=3), alphas=arr(alphas), decays=arr(decays),
             early_stop_eps=scalar(early_stop_eps, sigmas.dtype),
             # outputs
             colors=arr(colors, vec=3), opacities=arr(opacities), depths=arr(depths), weights=arr(weights),
             n_used=arr(n_used)),
        sigmas.device, sigmas.shape[0] // _SCAN_COST,
    )
    return colors, opacities, depths, weights, n_used


def _volume_render_backward(saved, grads, needs) -> dict:
    """One kernel for every output's cotangent; the weights' is optional (empty when unused)."""
    with small_call_threads(saved.sigmas.shape[0], saved.sigmas.device):
        return _volume_render_backward_body(saved, grads, needs)


def _volume_render_backward_body(saved, grads, needs) -> dict:
    sigmas, covers_all = saved.sigmas, saved.covers_all
    need_t = needs.t_starts or needs.t_ends
    grad_sigmas = per_sample_like(sigmas, covers_all)
    grad_rgbs = per_sample_like(saved.rgbs, covers_all)
    t_like = sigmas if need_t else sigmas.new_empty((0,))
    grad_t_starts = per_sample_like(t_like, covers_all)
    grad_t_ends = per_sample_like(t_like, covers_all)
    g_w = grads.weights
    alphas, decays = _transmit(saved.t_starts, saved.t_ends, sigmas, grad_sigmas, covers_all)
    launch(
        K.volume_render_bwd_kernel, saved.n_used.shape[0],
        dict(packed_info=arr(saved.packed_info.reshape(-1)), stride=saved.stride, t_starts=arr(saved.t_starts),
             t_ends=arr(saved.t_ends), sigmas=arr(sigmas), rgbs=arr(saved.rgbs, vec=3), alphas=arr(alphas),
             n_used=arr(saved.n_used), grad_colors=arr(grads.colors, vec=3), grad_opacities=arr(grads.opacities),
             grad_depths=arr(grads.depths), grad_weights=arr(g_w),
             has_grad_weights=int(g_w.shape[0] == sigmas.shape[0] and sigmas.shape[0] > 0), need_t_grad=int(need_t),
             decays=arr(decays),
             # outputs
             grad_sigmas=arr(grad_sigmas), grad_rgbs=arr(grad_rgbs, vec=3), grad_t_starts=arr(grad_t_starts),
             grad_t_ends=arr(grad_t_ends)),
        sigmas.device, sigmas.shape[0] // _SCAN_BWD_COST,
    )
    out = {"sigmas": grad_sigmas, "rgbs": grad_rgbs}
    if need_t:
        out.update(t_starts=grad_t_starts, t_ends=grad_t_ends)
    return out


_volume_render = KernelOp(
    "volume_render", _volume_render_forward, outputs=("colors", "opacities", "depths", "weights", "n_used"),
    backward=_volume_render_backward, differentiable=("t_starts", "t_ends", "sigmas", "rgbs"),
    differentiable_outputs=("colors", "opacities", "depths", "weights"), optional_grads=("weights",),
    save=("t_starts", "t_ends", "sigmas", "rgbs", "packed_info", "n_used"),
)


def _check_intervals(checks: C.ValueChecks, t_starts: Tensor, t_ends: Tensor, sigmas: Tensor) -> None:
    checks.ordered("t_ends must be >= t_starts for every sample", t_starts, t_ends)
    checks.range("sigmas must be >= 0 (and not NaN) for every sample", sigmas)


def volume_render(
    t_starts: Tensor,
    t_ends: Tensor,
    sigmas: Tensor,
    rgbs: Tensor,
    packed_info: Optional[Tensor] = None,
    ray_indices: Optional[Tensor] = None,
    n_rays: Optional[int] = None,
    background: Optional[Tensor] = None,
    early_stop_eps: float = 0.0,
) -> RenderOutput:
    """Fused volume rendering: colour, opacity, expected depth and weights in one kernel.

    Per ray, with ``delta_i = t_end_i - t_start_i``, ``tau_i = sigma_i delta_i``,
    ``alpha_i = 1 - exp(-tau_i)``, ``T_i = exp(-sum_{j<i} tau_j)``, ``w_i = T_i alpha_i``::

        colors    = sum_i w_i rgb_i + background * (1 - opacities)
        opacities = sum_i w_i
        depths    = sum_i w_i (t_start_i + t_end_i) / 2

    Early termination: sample ``i`` contributes only if ``T_i >= early_stop_eps`` (0 keeps
    every sample); skipped samples get weight 0 and zero gradient, forward and backward alike.

    Args:
        t_starts, t_ends: interval bounds, ``[n_rays, n_samples]`` or packed ``[n_samples]``,
            ``t_ends >= t_starts``. Differentiable (through ``tau`` where ``delta > 0`` and
            through the depth midpoints).
        sigmas: densities ``>= 0``, same shape. Differentiable.
        rgbs: colours ``[n_rays, n_samples, 3]`` or packed ``[n_samples, 3]``. Differentiable.
        packed_info: int64 ``[n_rays, 2]`` (start, count) for packed inputs.
        ray_indices: sorted int64 ``[n_samples]`` for packed inputs (with ``n_rays``;
            inferred as ``max + 1`` when None, a device sync).
        n_rays: number of rays, with ``ray_indices``.
        background: colour ``[3]`` or ``[n_rays, 3]``. Differentiable.
        early_stop_eps: transmittance threshold ``>= 0``.

    All float tensors share one dtype (float32 or float64) and one device (cpu or cuda).
    Gradients reach ``sigmas`` and ``rgbs`` through every output, ``weights`` included. The
    backward is O(samples) per ray and saves only the inputs plus one int per ray.

    Returns:
        :class:`RenderOutput` ``(colors [n_rays, 3], opacities [n_rays, 1], depths [n_rays, 1],
        weights like sigmas)``.

    Example:
        >>> t = torch.linspace(0.0, 1.0, 5, dtype=torch.float64)
        >>> out = volume_render(t[None, :-1], t[None, 1:], torch.full((1, 4), 2.0, dtype=torch.float64),
        ...                     torch.ones(1, 4, 3, dtype=torch.float64))
        >>> round(out.opacities.item(), 6) == round(1 - torch.exp(torch.tensor(-2.0)).item(), 6)
        True
    """
    C.check_floats(t_starts=t_starts, t_ends=t_ends, sigmas=sigmas, rgbs=rgbs, background=background)
    C.check_same_shape("sigmas", sigmas, t_starts=t_starts, t_ends=t_ends)
    if rgbs.shape != (*sigmas.shape, 3):
        raise ValueError(f"rgbs must have shape {list(sigmas.shape) + [3]} (sigmas' shape + [3]), got {list(rgbs.shape)}")
    with small_call_threads(sigmas.numel(), sigmas.device):  # the launches stay on one thread too
        checks = C.ValueChecks()
        layout = resolve_layout("sigmas", sigmas, packed_info, ray_indices, n_rays, checks=checks, batched_dims=2)
        eps = C.check_real("early_stop_eps", early_stop_eps, ge=0.0)
        if background is not None and background.shape not in ((3,), (layout.n_rays, 3)):
            raise ValueError(f"background must have shape [3] or [n_rays={layout.n_rays}, 3], "
                             f"got {list(background.shape)}")
        _check_intervals(checks, t_starts, t_ends, sigmas)
        checks.run()
        return _render(t_starts, t_ends, sigmas, rgbs, layout, background, eps)


def _render(t_starts: Tensor, t_ends: Tensor, sigmas: Tensor, rgbs: Tensor, layout: Layout, background, eps: float
            ) -> RenderOutput:
    """:func:`volume_render` on checked inputs."""
    colors, opacities, depths, weights, _ = _volume_render(
        t_starts.contiguous().reshape(-1), t_ends.contiguous().reshape(-1), sigmas.contiguous().reshape(-1),
        rgbs.contiguous().reshape(-1, 3), layout.packed_info, layout.stride, layout.covers_all, eps,
    )
    opacities = opacities.unsqueeze(-1)
    if background is not None:
        colors = colors + background * (1.0 - opacities)
    return RenderOutput(colors, opacities, depths.unsqueeze(-1), weights.reshape(sigmas.shape))


def volume_render_quadrature(
    rgb: Tensor, sigma: Tensor, t_vals: Tensor, white_background: bool = False
) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """Drop-in for the original NeRF code's renderer (``raw2outputs``), on the fused kernel.

    Intervals are ``delta_i = t_{i+1} - t_i`` with the last one ``1e10``;
    ``alpha_i = 1 - exp(-sigma_i delta_i)``, ``w_i = T_i alpha_i`` and::

        rgb_map   = sum_i w_i rgb_i  (+ 1 - acc_map with a white background)
        depth_map = sum_i w_i t_i
        acc_map   = sum_i w_i

    Unlike the original, ``T_i = exp(-sum_{j<i} sigma_j delta_j)`` exactly, instead of the
    cumulative product of ``1 - alpha + 1e-10`` (which leaks ``1e-10`` behind opaque samples).

    Args:
        rgb: ``[n_rays, n_samples, 3]``. Differentiable.
        sigma: ``[n_rays, n_samples, 1]``, ``>= 0``. Differentiable.
        t_vals: ``[n_rays, n_samples]`` sample positions, sorted along each ray.
        white_background: composite onto white.

    Returns:
        ``(rgb_map [n_rays, 3], depth_map [n_rays], acc_map [n_rays], weights [n_rays, n_samples])``.
    """
    C.check_floats(rgb=rgb, sigma=sigma, t_vals=t_vals)
    C.check_tensor("t_vals", t_vals, dim=2)
    n_rays, n_samples = t_vals.shape
    if sigma.shape != (n_rays, n_samples, 1):
        raise ValueError(f"sigma must have shape [n_rays, n_samples, 1] = {[n_rays, n_samples, 1]}, got {list(sigma.shape)}")
    if rgb.shape != (n_rays, n_samples, 3):
        raise ValueError(f"rgb must have shape [n_rays, n_samples, 3] = {[n_rays, n_samples, 3]}, got {list(rgb.shape)}")
    checks = C.ValueChecks()
    layout = resolve_layout("t_vals", t_vals, checks=checks, batched_dims=2)
    checks.all(t_vals[:, 1:] >= t_vals[:, :-1], "t_vals must be sorted (non-decreasing) along each ray")
    checks.range("sigma must be >= 0 (and not NaN) for every sample", sigma)
    checks.run()  # sorted t_vals make every interval [t_i, t_{i+1}] (and the last, 1e10 long) valid
    t_ends = torch.cat([t_vals[:, 1:], t_vals[:, -1:] + 1e10], dim=-1)
    background = t_vals.new_ones(3) if white_background else None
    colors, opacities, _, weights = _render(t_vals, t_ends, sigma[..., 0], rgb, layout, background, 0.0)
    depth_map = (weights * t_vals).sum(-1)
    return colors, depth_map, opacities[:, 0], weights


# ----------------------------------------------------- nerfacc 0.5 transmittance family


def _check_density_inputs(t_starts, t_ends, sigmas, packed_info, ray_indices, n_rays, prefix_trans,
                          **scalars) -> Layout:
    C.check_floats(t_starts=t_starts, t_ends=t_ends, sigmas=sigmas, prefix_trans=prefix_trans)
    C.check_same_shape("sigmas", sigmas, t_starts=t_starts, t_ends=t_ends, prefix_trans=prefix_trans)
    checks = C.ValueChecks()
    layout = resolve_layout("sigmas", sigmas, packed_info, ray_indices, n_rays, checks=checks)
    for name, value in scalars.items():
        C.check_real(name, value, ge=0.0)
    _check_intervals(checks, t_starts, t_ends, sigmas)
    checks.run()
    return layout


def _check_alpha_inputs(alphas, packed_info, ray_indices, n_rays, prefix_trans, **scalars) -> Layout:
    C.check_floats(alphas=alphas, prefix_trans=prefix_trans)
    C.check_same_shape("alphas", alphas, prefix_trans=prefix_trans)
    checks = C.ValueChecks()
    layout = resolve_layout("alphas", alphas, packed_info, ray_indices, n_rays, checks=checks)
    for name, value in scalars.items():
        C.check_real(name, value, ge=0.0)
    checks.range("alphas must lie in [0, 1]", alphas, 0.0, 1.0)
    checks.run()
    return layout


def _density_trans(t_starts, t_ends, sigmas, layout, prefix_trans):
    delta = t_ends - t_starts
    tau = torch.where(delta > 0, sigmas, torch.zeros_like(sigmas)) * delta
    alphas = -torch.expm1(-tau)
    trans = torch.exp(-exclusive_scan(tau, layout, prod=False))
    if prefix_trans is not None:
        trans = trans * prefix_trans
    return trans, alphas


def _alpha_trans(alphas, layout, prefix_trans):
    trans = exclusive_scan(1.0 - alphas, layout, prod=True)
    if prefix_trans is not None:
        trans = trans * prefix_trans
    return trans


def render_transmittance_from_density(
    t_starts: Tensor,
    t_ends: Tensor,
    sigmas: Tensor,
    packed_info: Optional[Tensor] = None,
    ray_indices: Optional[Tensor] = None,
    n_rays: Optional[int] = None,
    prefix_trans: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor]:
    """Transmittance and opacity from density: ``T_i = exp(-sum_{j<i} tau_j)``, ``alpha_i = 1 - exp(-tau_i)``.

    Args:
        t_starts, t_ends, sigmas: batched ``[..., n_samples]`` or packed ``[n_samples]``,
            ``t_ends >= t_starts``, ``sigmas >= 0``; all differentiable.
        packed_info, ray_indices, n_rays: packed layout, as in nerfacc.
        prefix_trans: optional per-sample factor multiplied into ``T`` (same shape). Differentiable.

    Returns:
        ``(trans, alphas)``, each shaped like ``sigmas``.

    Example:
        >>> t = torch.arange(8.0)
        >>> trans, alphas = render_transmittance_from_density(
        ...     t[:-1], t[1:], torch.tensor([0.4, 0.8, 0.1, 0.8, 0.1, 0.0, 0.9]),
        ...     ray_indices=torch.tensor([0, 0, 0, 1, 1, 2, 2]))
        >>> [round(v, 2) for v in trans.tolist()], [round(v, 2) for v in alphas.tolist()]
        ([1.0, 0.67, 0.3, 1.0, 0.45, 1.0, 1.0], [0.33, 0.55, 0.1, 0.55, 0.1, 0.0, 0.59])
    """
    layout = _check_density_inputs(t_starts, t_ends, sigmas, packed_info, ray_indices, n_rays, prefix_trans)
    return _density_trans(t_starts, t_ends, sigmas, layout, prefix_trans)


def render_transmittance_from_alpha(
    alphas: Tensor,
    packed_info: Optional[Tensor] = None,
    ray_indices: Optional[Tensor] = None,
    n_rays: Optional[int] = None,
    prefix_trans: Optional[Tensor] = None,
) -> Tensor:
    """Transmittance from opacity: ``T_i = prod_{j<i} (1 - alpha_j)``.

    The backward never divides by ``1 - alpha`` (nerfacc's does), so it is exact at alpha == 1.

    Args:
        alphas: ``[..., n_samples]`` or packed ``[n_samples]``, in ``[0, 1]``. Differentiable.
        packed_info, ray_indices, n_rays, prefix_trans: as :func:`render_transmittance_from_density`.

    Returns:
        ``trans`` shaped like ``alphas``.

    Example:
        >>> render_transmittance_from_alpha(torch.tensor([0.4, 0.8, 0.1, 0.8, 0.1, 0.0, 0.9]),
        ...                                 ray_indices=torch.tensor([0, 0, 0, 1, 1, 2, 2]))
        tensor([1.0000, 0.6000, 0.1200, 1.0000, 0.2000, 1.0000, 1.0000])
    """
    layout = _check_alpha_inputs(alphas, packed_info, ray_indices, n_rays, prefix_trans)
    return _alpha_trans(alphas, layout, prefix_trans)


def render_weight_from_density(
    t_starts: Tensor,
    t_ends: Tensor,
    sigmas: Tensor,
    packed_info: Optional[Tensor] = None,
    ray_indices: Optional[Tensor] = None,
    n_rays: Optional[int] = None,
    prefix_trans: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor, Tensor]:
    """Weights ``w_i = T_i alpha_i`` from density; see :func:`render_transmittance_from_density`.

    Returns:
        ``(weights, trans, alphas)``, each shaped like ``sigmas``; differentiable in every input.
    """
    layout = _check_density_inputs(t_starts, t_ends, sigmas, packed_info, ray_indices, n_rays, prefix_trans)
    trans, alphas = _density_trans(t_starts, t_ends, sigmas, layout, prefix_trans)
    return trans * alphas, trans, alphas


def render_weight_from_alpha(
    alphas: Tensor,
    packed_info: Optional[Tensor] = None,
    ray_indices: Optional[Tensor] = None,
    n_rays: Optional[int] = None,
    prefix_trans: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor]:
    """Weights ``w_i = T_i alpha_i`` from opacity; see :func:`render_transmittance_from_alpha`.

    Returns:
        ``(weights, trans)``, each shaped like ``alphas``; differentiable in every input.
    """
    layout = _check_alpha_inputs(alphas, packed_info, ray_indices, n_rays, prefix_trans)
    trans = _alpha_trans(alphas, layout, prefix_trans)
    return trans * alphas, trans


def _visibility(trans: Tensor, alphas: Tensor, early_stop_eps: float, alpha_thre: float) -> Tensor:
    vis = trans >= early_stop_eps
    if alpha_thre > 0:
        vis = vis & (alphas >= alpha_thre)
    return vis


@torch.no_grad()
def render_visibility_from_alpha(
    alphas: Tensor,
    packed_info: Optional[Tensor] = None,
    ray_indices: Optional[Tensor] = None,
    n_rays: Optional[int] = None,
    early_stop_eps: float = 1e-4,
    alpha_thre: float = 0.0,
    prefix_trans: Optional[Tensor] = None,
) -> Tensor:
    """Boolean mask of visible samples: ``T_i >= early_stop_eps`` and (if ``alpha_thre > 0``)
    ``alpha_i >= alpha_thre``. Shaped like ``alphas``; not differentiable.

    Example:
        >>> render_visibility_from_alpha(torch.tensor([0.4, 0.8, 0.1, 0.8, 0.1, 0.0, 0.9]),
        ...     ray_indices=torch.tensor([0, 0, 0, 1, 1, 2, 2]), early_stop_eps=0.3, alpha_thre=0.2)
        tensor([ True,  True, False,  True, False, False,  True])
    """
    layout = _check_alpha_inputs(alphas, packed_info, ray_indices, n_rays, prefix_trans,
                                 early_stop_eps=early_stop_eps, alpha_thre=alpha_thre)
    return _visibility(_alpha_trans(alphas, layout, prefix_trans), alphas, float(early_stop_eps), float(alpha_thre))


@torch.no_grad()
def render_visibility_from_density(
    t_starts: Tensor,
    t_ends: Tensor,
    sigmas: Tensor,
    packed_info: Optional[Tensor] = None,
    ray_indices: Optional[Tensor] = None,
    n_rays: Optional[int] = None,
    early_stop_eps: float = 1e-4,
    alpha_thre: float = 0.0,
    prefix_trans: Optional[Tensor] = None,
) -> Tensor:
    """Boolean mask of visible samples from density; rule as :func:`render_visibility_from_alpha`.

    ``early_stop_eps`` here is the same rule :func:`volume_render` uses to stop a ray.
    """
    layout = _check_density_inputs(t_starts, t_ends, sigmas, packed_info, ray_indices, n_rays, prefix_trans,
                                   early_stop_eps=early_stop_eps, alpha_thre=alpha_thre)
    trans, alphas = _density_trans(t_starts, t_ends, sigmas, layout, prefix_trans)
    return _visibility(trans, alphas, float(early_stop_eps), float(alpha_thre))


# ---------------------------------------------------------------- accumulate_along_rays


def _accumulate_forward(weights: Tensor, values: Tensor, packed_info: Tensor, stride: int, covers_all: bool,
                        has_values: bool) -> Tensor:
    n_rays = _n_rays(weights, packed_info, stride)
    out = weights.new_empty((n_rays, values.shape[1]))
    launch(K.accumulate_along_rays_fwd_kernel, n_rays,
           dict(packed_info=arr(packed_info), stride=stride, weights=arr(weights), values=arr(values),
                has_values=int(has_values), out=arr(out)),
           weights.device, weights.shape[0] * values.shape[1])
    return out


def _accumulate_backward(saved, grads, needs) -> dict:
    weights, values, has_values = saved.weights, saved.values, saved.has_values
    grad_weights = per_sample_like(weights, saved.covers_all)
    grad_values = per_sample_like(values if has_values else values.new_empty((0, values.shape[1])), saved.covers_all)
    launch(K.accumulate_along_rays_bwd_kernel, grads.out.shape[0],
           dict(packed_info=arr(saved.packed_info), stride=saved.stride, weights=arr(weights), values=arr(values),
                has_values=int(has_values), grad_out=arr(grads.out), grad_weights=arr(grad_weights),
                grad_values=arr(grad_values)),
           weights.device, weights.shape[0] * values.shape[1])
    return {"weights": grad_weights, "values": grad_values if has_values else None}


_accumulate = KernelOp("accumulate_along_rays", _accumulate_forward, outputs=("out",), backward=_accumulate_backward,
                       differentiable=("weights", "values"), save=("weights", "values", "packed_info"))


def accumulate_along_rays(
    weights: Tensor,
    values: Optional[Tensor] = None,
    ray_indices: Optional[Tensor] = None,
    n_rays: Optional[int] = None,
    packed_info: Optional[Tensor] = None,
) -> Tensor:
    """Weighted sum of per-sample values along each ray: ``out_r = sum_{i in r} w_i v_i``.

    nerfacc 0.5's signature, plus ``packed_info`` as an alternative to ``ray_indices``
    (which must be sorted here).

    Args:
        weights: batched ``[..., n_samples]`` or packed ``[n_samples]``. Differentiable.
        values: ``[..., n_samples, D]`` or packed ``[n_samples, D]``; None accumulates the
            weights alone (``D = 1``). Differentiable.
        ray_indices: sorted int64 ``[n_samples]`` (packed), with ``n_rays``.
        n_rays: number of rays for ``ray_indices`` (inferred as ``max + 1`` if None, a sync).
        packed_info: int64 ``[n_rays, 2]`` (packed).

    Returns:
        ``[..., D]`` (batched) or ``[n_rays, D]`` (packed).

    Example:
        >>> w = torch.tensor([0.5, 0.25, 1.0])
        >>> accumulate_along_rays(w, torch.tensor([[2.0], [4.0], [3.0]]), torch.tensor([0, 0, 2]), n_rays=3)
        tensor([[2.],
                [0.],
                [3.]])
    """
    C.check_floats(weights=weights, values=values)
    if values is not None and (values.dim() != weights.dim() + 1 or values.shape[:-1] != weights.shape):
        raise ValueError(f"values must have shape {list(weights.shape)} + [D] (weights' shape + [D]), got {list(values.shape)}")
    checks = C.ValueChecks()
    layout = resolve_layout("weights", weights, packed_info, ray_indices, n_rays, checks=checks)
    checks.run()
    w = weights.contiguous().reshape(-1)
    if values is None:
        out = _accumulate(w, w.view(-1, 1), layout.packed_info, layout.stride, layout.covers_all, False)
    else:
        out = _accumulate(w, values.contiguous().reshape(w.shape[0], values.shape[-1]), layout.packed_info,
                              layout.stride, layout.covers_all, True)
    return out.reshape(*layout.batch_shape, out.shape[-1]) if layout.batched else out
