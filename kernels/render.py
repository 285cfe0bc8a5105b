"""Volume-rendering kernels: the fused compositing op and weighted accumulation.

Notation for one ray with samples ``i = 0..n-1``::

    tau_i   = sigma_i * (t_end_i - t_start_i)        (0 on an empty interval)
    alpha_i = 1 - exp(-tau_i)
    T_0 = 1,  T_{i+1} = T_i * exp(-tau_i)            (transmittance, one exp per sample)
    w_i     = T_i * alpha_i
    C = sum_i w_i c_i,  O = sum_i w_i,  D = sum_i w_i m_i,  m_i = (t_start_i + t_end_i) / 2

``volume_render`` runs in two passes each way. An element-wise kernel (one thread per
sample, no ray structure: Warp's CPU code generator vectorises it) computes
``(alpha_i, exp(-tau_i))`` with the branch-free :func:`~.common.transmit`; a per-ray kernel
then scans them (a multiply per sample on the transmittance chain, no transcendental).

Early termination: sample ``i`` contributes iff ``T_i >= early_stop_eps`` and ``T_i`` is at
least the smallest normal float (a transmittance below it counts as 0: every later weight
and gradient is then exactly 0 anyway). The forward kernel records how many samples each
ray used, and the backward kernel reuses that count, so both apply the same rule by
construction.

Colours are Warp 3-vectors (``wp.types.vector(3, T)`` arrays of ``[N]``, the launcher's
``arr(t, vec=3)`` view of a ``[N, 3]`` tensor), and the per-ray kernels take ``packed_info``
flattened to ``[2 * n_rays]``: every array is then 1-D, which gives them Warp's contiguous
CPU specialization (array strides known at compile time).
"""

from typing import Any

import warp as wp

from .common import FLOAT_TYPES, flush, optical_depth, ray_span, ray_span_flat, smallest_normal, transmit


@wp.kernel(enable_backward=False)
def volume_render_transmit_kernel(
    t_starts: wp.array(dtype=Any),
    t_ends: wp.array(dtype=Any),
    sigmas: wp.array(dtype=Any),
    # outputs
    alphas: wp.array(dtype=Any),
    decays: wp.array(dtype=Any),
):
    """Element-wise: ``alphas[i] = 1 - exp(-tau_i)``, ``decays[i] = exp(-tau_i)``.

    One thread per sample, indexed from 0 (no offset: the launcher passes each chunk's
    rows as views), which keeps the loop Warp generates vectorisable on the CPU.
    """
    i = wp.tid()
    u, a = transmit(optical_depth(t_starts[i], t_ends[i], sigmas[i]))
    alphas[i] = a
    decays[i] = u


@wp.kernel(enable_backward=False)
def volume_render_fwd_kernel(
    ray_offset: int,
    packed_info: wp.array(dtype=wp.int64),
    stride: int,
    t_starts: wp.array(dtype=Any),
    t_ends: wp.array(dtype=Any),
    rgbs: wp.array(dtype=Any),
    alphas: wp.array(dtype=Any),
    decays: wp.array(dtype=Any),
    early_stop_eps: Any,
    # outputs
    colors: wp.array(dtype=Any),
    opacities: wp.array(dtype=Any),
    depths: wp.array(dtype=Any),
    weights: wp.array(dtype=Any),
    n_used: wp.array(dtype=wp.int32),
):
    """Per ray: the transmittance scan over ``(alphas, decays)`` from the transmit kernel.

    ``weights`` may be the same array as ``alphas`` (each sample's alpha is read before its
    weight is written, by the same thread).
    """
    ray = wp.tid() + ray_offset
    start, end = ray_span_flat(packed_info, stride, ray, weights.shape[0])
    zero = weights.dtype(0.0)
    trans = weights.dtype(1.0)
    acc_c = colors.dtype()
    acc_o = zero
    acc_d = zero
    stop = wp.max(early_stop_eps, smallest_normal(zero))
    i = start
    while i < end:  # while loops (not range) keep i provably >= 0: no index wrap in the loop
        if trans < stop:
            break
        w = trans * alphas[i]
        weights[i] = w
        acc_c += w * rgbs[i]
        acc_o += w
        acc_d += w * (t_starts[i] + t_ends[i])
        trans = trans * decays[i]  # no flush on the chain: the next test stops below normal
        i += 1
    n_used[ray] = i - start
    while i < end:
        weights[i] = zero
        i += 1
    colors[ray] = acc_c
    opacities[ray] = acc_o
    depths[ray] = acc_d * weights.dtype(0.5)


@wp.kernel(enable_backward=False)
def volume_render_bwd_kernel(
    ray_offset: int,
    packed_info: wp.array(dtype=wp.int64),
    stride: int,
    t_starts: wp.array(dtype=Any),
    t_ends: wp.array(dtype=Any),
    sigmas: wp.array(dtype=Any),
    rgbs: wp.array(dtype=Any),
    alphas: wp.array(dtype=Any),
    n_used: wp.array(dtype=wp.int32),
    grad_colors: wp.array(dtype=Any),
    grad_opacities: wp.array(dtype=Any),
    grad_depths: wp.array(dtype=Any),
    grad_weights: wp.array(dtype=Any),
    has_grad_weights: int,
    need_t_grad: int,
    # outputs
    decays: wp.array(dtype=Any),
    grad_sigmas: wp.array(dtype=Any),
    grad_rgbs: wp.array(dtype=Any),
    grad_t_starts: wp.array(dtype=Any),
    grad_t_ends: wp.array(dtype=Any),
):
    """Exact O(n) backward: a forward sweep, then a reverse sweep with a running suffix.

    With ``q_i = dL/dw_i`` (all outputs folded in: ``gC.c_i + gO + gD m_i + gw_i``; ``gw`` is
    absent when the weights output is unused, ``has_grad_weights == 0``)::

        dL/dtau_i = q_i T_{i+1} - sum_{k>i} q_k w_k,   dL/dsigma_i = delta_i dL/dtau_i
        dL/dc_i   = gC w_i

    ``(alphas, decays)`` come from the transmit kernel on the same inputs (bitwise the
    forward's values). The forward sweep recomputes ``T_i, w_i``, writes ``dL/dc_i`` and parks
    ``q_i T_{i+1}`` in ``grad_sigmas`` and ``q_i w_i`` in ``decays`` (overwritten: scratch);
    the reverse sweep sums the suffix exactly (no ``total - prefix`` cancellation) and
    overwrites ``grad_sigmas`` with the gradient. No division by ``1 - alpha`` anywhere, so
    alpha == 1 is exact. ``alphas`` may be the same array as ``grad_sigmas``.
    """
    ray = wp.tid() + ray_offset
    start, end = ray_span_flat(packed_info, stride, ray, sigmas.shape[0])
    used_end = start + wp.clamp(n_used[ray], 0, end - start)
    zero = sigmas.dtype(0.0)
    half = sigmas.dtype(0.5)
    g_c = grad_colors[ray]
    g_o = grad_opacities[ray]
    g_d = grad_depths[ray] * half
    trans = sigmas.dtype(1.0)
    i = start
    while i < used_end:
        w = trans * alphas[i]
        trans = trans * decays[i]  # below the smallest normal only after the last used sample
        q = wp.dot(g_c, rgbs[i]) + g_o + g_d * (t_starts[i] + t_ends[i])
        if has_grad_weights != 0:
            q += grad_weights[i]
        grad_sigmas[i] = q * flush(trans)
        decays[i] = q * w
        grad_rgbs[i] = g_c * w
        if need_t_grad != 0:
            grad_t_starts[i] = g_d * w
        i += 1
    suffix = zero
    i = used_end - 1
    while i >= start:
        g_tau = grad_sigmas[i] - suffix
        suffix += decays[i]
        delta = t_ends[i] - t_starts[i]
        pos = delta > zero
        grad_sigmas[i] = wp.where(pos, delta * g_tau, zero)
        if need_t_grad != 0:
            # 0 * inf = 0, as in optical_depth: an infinite density past which nothing is seen
            # has g_tau == 0
            g_delta = wp.where(pos and g_tau != zero, sigmas[i] * g_tau, zero)
            g_mid = grad_t_starts[i]
            grad_t_starts[i] = g_mid - g_delta
            grad_t_ends[i] = g_mid + g_delta
        i -= 1
    g_zero = type(g_c)()
    i = used_end
    while i < end:
        grad_sigmas[i] = zero
        grad_rgbs[i] = g_zero
        if need_t_grad != 0:
            grad_t_starts[i] = zero
            grad_t_ends[i] = zero
        i += 1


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
    _v3 = wp.array(dtype=wp.types.vector(3, _T))
    wp.overload(volume_render_transmit_kernel, {"t_starts": _a, "t_ends": _a, "sigmas": _a, "alphas": _a, "decays": _a})
    wp.overload(
        volume_render_fwd_kernel,
        {"t_starts": _a, "t_ends": _a, "rgbs": _v3, "alphas": _a, "decays": _a, "early_stop_eps": _T,
         "colors": _v3, "opacities": _a, "depths": _a, "weights": _a},
    )
    wp.overload(
        volume_render_bwd_kernel,
        {"t_starts": _a, "t_ends": _a, "sigmas": _a, "rgbs": _v3, "alphas": _a, "grad_colors": _v3,
         "grad_opacities": _a, "grad_depths": _a, "grad_weights": _a, "decays": _a, "grad_sigmas": _a,
         "grad_rgbs": _v3, "grad_t_starts": _a, "grad_t_ends": _a},
    )
    wp.overload(accumulate_along_rays_fwd_kernel, {"weights": _a, "values": _a2, "out": _a2})
    wp.overload(
        accumulate_along_rays_bwd_kernel,
        {"weights": _a, "values": _a2, "grad_out": _a2, "grad_weights": _a, "grad_values": _a2},
    )
