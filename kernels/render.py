"""Volume-rendering kernels: the fused compositing op and weighted accumulation.

Notation for one ray with samples ``i = 0..n-1``::

    tau_i   = sigma_i * (t_end_i - t_start_i)        (0 on an empty interval)
    alpha_i = 1 - exp(-tau_i)
    T_0 = 1,  T_{i+1} = T_i * exp(-tau_i)            (transmittance, one exp per sample)
    w_i     = T_i * alpha_i
    C = sum_i w_i c_i,  O = sum_i w_i,  D = sum_i w_i m_i,  m_i = (t_start_i + t_end_i) / 2

Early termination: sample ``i`` contributes iff ``T_i >= early_stop_eps``; the forward
kernel records how many samples each ray used, and the backward kernel reuses that count,
so both apply the same rule by construction. A ray also stops once ``T`` is exactly 0
(transmittance below the smallest normal float is flushed to 0): every later weight and
gradient is then exactly 0 anyway.
"""

from typing import Any

import warp as wp

from .common import FLOAT_TYPES, flush, optical_depth, ray_span, transmit


@wp.kernel(enable_backward=False)
def volume_render_fwd_kernel(
    ray_offset: int,
    packed_info: wp.array2d(dtype=wp.int64),
    stride: int,
    t_starts: wp.array(dtype=Any),
    t_ends: wp.array(dtype=Any),
    sigmas: wp.array(dtype=Any),
    rgbs: wp.array2d(dtype=Any),
    early_stop_eps: Any,
    # outputs
    colors: wp.array2d(dtype=Any),
    opacities: wp.array(dtype=Any),
    depths: wp.array(dtype=Any),
    weights: wp.array(dtype=Any),
    n_used: wp.array(dtype=wp.int32),
):
    ray = wp.tid() + ray_offset
    start, end = ray_span(packed_info, stride, ray, sigmas.shape[0])
    zero = sigmas.dtype(0.0)
    trans = sigmas.dtype(1.0)
    acc_r = zero
    acc_g = zero
    acc_b = zero
    acc_o = zero
    acc_d = zero
    i = start
    while i < end:
        if trans < early_stop_eps or trans == zero:
            break
        ts = t_starts[i]
        te = t_ends[i]
        u, alpha = transmit(optical_depth(ts, te, sigmas[i]))
        w = trans * alpha
        weights[i] = w
        acc_r += w * rgbs[i, 0]
        acc_g += w * rgbs[i, 1]
        acc_b += w * rgbs[i, 2]
        acc_o += w
        acc_d += w * (ts + te) * sigmas.dtype(0.5)
        trans = flush(trans * u)
        i += 1
    n_used[ray] = i - start
    for k in range(i, end):
        weights[k] = zero
    colors[ray, 0] = acc_r
    colors[ray, 1] = acc_g
    colors[ray, 2] = acc_b
    opacities[ray] = acc_o
    depths[ray] = acc_d


@wp.kernel(enable_backward=False)
def volume_render_bwd_kernel(
    ray_offset: int,
    packed_info: wp.array2d(dtype=wp.int64),
    stride: int,
    t_starts: wp.array(dtype=Any),
    t_ends: wp.array(dtype=Any),
    sigmas: wp.array(dtype=Any),
    rgbs: wp.array2d(dtype=Any),
    n_used: wp.array(dtype=wp.int32),
    grad_colors: wp.array2d(dtype=Any),
    grad_opacities: wp.array(dtype=Any),
    grad_depths: wp.array(dtype=Any),
    grad_weights: wp.array(dtype=Any),
    has_grad_weights: int,
    need_t_grad: int,
    # outputs
    grad_sigmas: wp.array(dtype=Any),
    grad_rgbs: wp.array2d(dtype=Any),
    grad_t_starts: wp.array(dtype=Any),
    grad_t_ends: wp.array(dtype=Any),
):
    """Exact O(n) backward: a forward sweep, then a reverse sweep with a running suffix.

    With ``q_i = dL/dw_i`` (all outputs folded in: ``gC.c_i + gO + gD m_i + gw_i``; ``gw`` is
    absent when the weights output is unused, ``has_grad_weights == 0``)::

        dL/dtau_i = q_i T_{i+1} - sum_{k>i} q_k w_k,   dL/dsigma_i = delta_i dL/dtau_i
        dL/dc_i   = gC w_i

    The forward sweep recomputes ``T_i, w_i`` and parks ``(q_i T_{i+1}, q_i w_i, w_i)`` in
    ``grad_rgbs`` and ``delta_i`` in ``grad_sigmas``; the reverse sweep sums the suffix
    exactly (no ``total - prefix`` cancellation) and overwrites them with the gradients.
    No division by ``1 - alpha`` anywhere, so alpha == 1 is exact.
    """
    ray = wp.tid() + ray_offset
    start, end = ray_span(packed_info, stride, ray, sigmas.shape[0])
    used_end = start + wp.clamp(n_used[ray], 0, end - start)
    zero = sigmas.dtype(0.0)
    half = sigmas.dtype(0.5)
    g_r = grad_colors[ray, 0]
    g_g = grad_colors[ray, 1]
    g_b = grad_colors[ray, 2]
    g_o = grad_opacities[ray]
    g_d = grad_depths[ray]
    trans = sigmas.dtype(1.0)
    for i in range(start, used_end):
        ts = t_starts[i]
        te = t_ends[i]
        u, alpha = transmit(optical_depth(ts, te, sigmas[i]))
        w = trans * alpha
        trans = flush(trans * u)
        q = g_r * rgbs[i, 0] + g_g * rgbs[i, 1] + g_b * rgbs[i, 2] + g_o + g_d * (ts + te) * half
        if has_grad_weights != 0:
            q += grad_weights[i]
        grad_rgbs[i, 0] = q * trans
        grad_rgbs[i, 1] = q * w
        grad_rgbs[i, 2] = w
        delta = te - ts
        if delta <= zero:
            delta = zero
        grad_sigmas[i] = delta
    suffix = zero
    i = used_end - 1
    while i >= start:
        w = grad_rgbs[i, 2]
        g_tau = grad_rgbs[i, 0] - suffix
        suffix += grad_rgbs[i, 1]
        delta = grad_sigmas[i]
        grad_sigmas[i] = delta * g_tau
        grad_rgbs[i, 0] = g_r * w
        grad_rgbs[i, 1] = g_g * w
        grad_rgbs[i, 2] = g_b * w
        if need_t_grad != 0:
            g_delta = zero
            if delta > zero and g_tau != zero:  # 0 * inf = 0, as in optical_depth: an infinite
                g_delta = sigmas[i] * g_tau       # density past which nothing is seen has g_tau == 0
            g_mid = g_d * w * half
            grad_t_starts[i] = g_mid - g_delta
            grad_t_ends[i] = g_mid + g_delta
        i -= 1
    for k in range(used_end, end):
        grad_sigmas[k] = zero
        grad_rgbs[k, 0] = zero
        grad_rgbs[k, 1] = zero
        grad_rgbs[k, 2] = zero
        if need_t_grad != 0:
            grad_t_starts[k] = zero
            grad_t_ends[k] = zero


@wp.kernel(enable_backward=False)
def accumulate_along_rays_fwd_kernel(
    ray_offset: int,
    packed_info: wp.array2d(dtype=wp.int64),
    stride: int,
    weights: wp.array(dtype=Any),
    values: wp.array2d(dtype=Any),
    has_values: int,
    # outputs
    out: wp.array2d(dtype=Any),
):
    """``out[r, d] = sum_i w_i v_{i,d}`` over ray ``r``'s samples (``v = 1`` without values)."""
    ray = wp.tid() + ray_offset
    start, end = ray_span(packed_info, stride, ray, weights.shape[0])
    for d in range(out.shape[1]):
        acc = out.dtype(0.0)
        for i in range(start, end):
            if has_values != 0:
                acc += weights[i] * values[i, d]
            else:
                acc += weights[i]
        out[ray, d] = acc


@wp.kernel(enable_backward=False)
def accumulate_along_rays_bwd_kernel(
    ray_offset: int,
    packed_info: wp.array2d(dtype=wp.int64),
    stride: int,
    weights: wp.array(dtype=Any),
    values: wp.array2d(dtype=Any),
    has_values: int,
    grad_out: wp.array2d(dtype=Any),
    # outputs
    grad_weights: wp.array(dtype=Any),
    grad_values: wp.array2d(dtype=Any),
):
    """``dL/dw_i = sum_d g_{r,d} v_{i,d}`` and ``dL/dv_{i,d} = g_{r,d} w_i``."""
    ray = wp.tid() + ray_offset
    start, end = ray_span(packed_info, stride, ray, weights.shape[0])
    n_dims = grad_out.shape[1]
    for i in range(start, end):
        w = weights[i]
        acc = weights.dtype(0.0)
        for d in range(n_dims):
            g = grad_out[ray, d]
            if has_values != 0:
                acc += g * values[i, d]
                grad_values[i, d] = g * w
            else:
                acc += g
        grad_weights[i] = acc


for _T in FLOAT_TYPES:
    _a = wp.array(dtype=_T)
    _a2 = wp.array2d(dtype=_T)
    wp.overload(
        volume_render_fwd_kernel,
        {"t_starts": _a, "t_ends": _a, "sigmas": _a, "rgbs": _a2, "early_stop_eps": _T,
         "colors": _a2, "opacities": _a, "depths": _a, "weights": _a},
    )
    wp.overload(
        volume_render_bwd_kernel,
        {"t_starts": _a, "t_ends": _a, "sigmas": _a, "rgbs": _a2, "grad_colors": _a2,
         "grad_opacities": _a, "grad_depths": _a, "grad_weights": _a, "grad_sigmas": _a,
         "grad_rgbs": _a2, "grad_t_starts": _a, "grad_t_ends": _a},
    )
    wp.overload(accumulate_along_rays_fwd_kernel, {"weights": _a, "values": _a2, "out": _a2})
    wp.overload(
        accumulate_along_rays_bwd_kernel,
        {"weights": _a, "values": _a2, "grad_out": _a2, "grad_weights": _a, "grad_values": _a2},
    )
