"""Loss kernels: Mip-NeRF 360's distortion loss, O(samples) forward and backward.

For one ray with samples sorted by midpoint ``m_i = (t_start_i + t_end_i) / 2``, weights
``w_i`` and lengths ``delta_i = t_end_i - t_start_i``, and exclusive prefix sums
``W_<i = sum_{j<i} w_j``, ``M_<i = sum_{j<i} w_j m_j`` (suffix sums ``W_>i``, ``M_>i``)::

    L = sum_{i,j} w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 delta_i
      = 2 sum_i w_i (m_i W_<i - M_<i) + 1/3 sum_i w_i^2 delta_i             (sorted m)

    dL/dw_k = 2 (m_k W_<k - M_<k) + 2 (M_>k - m_k W_>k) + 2/3 w_k delta_k
    dL/dm_k = 2 w_k (W_<k - W_>k),     dL/ddelta_k = 1/3 w_k^2

The forward kernel also returns the per-ray totals ``W``, ``M`` (O(n_rays) state), so the
backward is one forward sweep with ``W_>k = W - W_<k - w_k``.

Accuracy: the prefix form subtracts terms of size ~``m W`` (``m_i W_<i - M_<i``), so in the
input precision its error is ~ulp(m) W: for float32 rays at t ~ 50 with a span of 6 that was
1e-5 relative, ten times torch's own float32 twin (whose CPU cumsum accumulates in double).
So every sum and product runs in float64 whatever the input type (the totals are kept in
float64 too) and only the results are rounded to the input type: float32 results are then
correctly rounded to within a few ulps. This costs nothing measurable on the CPU (scalar
float64 runs at float32 speed) and little on a GPU (a few float64 operations per sample in a
memory-bound kernel).
"""

from typing import Any

import warp as wp

from .common import FLOAT_TYPES, ray_span


@wp.kernel(enable_backward=False)
def distortion_loss_fwd_kernel(
    ray_offset: int,
    packed_info: wp.array2d(dtype=wp.int64),
    stride: int,
    weights: wp.array(dtype=Any),
    t_starts: wp.array(dtype=Any),
    t_ends: wp.array(dtype=Any),
    # outputs
    loss: wp.array(dtype=Any),
    totals: wp.array2d(dtype=wp.float64),
):
    """Loss per ray and the float64 totals ``(W, M)`` the backward needs. Sums run in float64
    whatever the input type (see the module docstring)."""
    ray = wp.tid() + ray_offset
    start, end = ray_span(packed_info, stride, ray, weights.shape[0])
    zero = wp.float64(0.0)
    w_acc = zero  # W_<i
    m_acc = zero  # M_<i
    cross = zero  # sum_i w_i (m_i W_<i - M_<i)
    self_term = zero  # sum_i w_i^2 delta_i
    for i in range(start, end):
        w = wp.float64(weights[i])
        ts = wp.float64(t_starts[i])
        te = wp.float64(t_ends[i])
        m = (ts + te) * wp.float64(0.5)
        cross += w * (m * w_acc - m_acc)
        self_term += w * w * (te - ts)
        w_acc += w
        m_acc += w * m
    loss[ray] = weights.dtype(wp.float64(2.0) * cross + self_term * wp.float64(0.3333333333333333))
    totals[ray, 0] = w_acc
    totals[ray, 1] = m_acc


@wp.kernel(enable_backward=False)
def distortion_loss_bwd_kernel(
    ray_offset: int,
    packed_info: wp.array2d(dtype=wp.int64),
    stride: int,
    weights: wp.array(dtype=Any),
    t_starts: wp.array(dtype=Any),
    t_ends: wp.array(dtype=Any),
    totals: wp.array2d(dtype=wp.float64),
    grad_loss: wp.array(dtype=Any),
    need_t_grad: int,
    # outputs
    grad_weights: wp.array(dtype=Any),
    grad_t_starts: wp.array(dtype=Any),
    grad_t_ends: wp.array(dtype=Any),
):
    """One forward sweep from the forward's totals ``W``, ``M`` (``W_>k = W - W_<k - w_k``)::

        sum_j w_j |m_k - m_j| = 2 (m_k W_<k - M_<k) + M - m_k W
        dL/dw_k = 2 (2 (m_k W_<k - M_<k) + M - m_k W) + 2/3 w_k delta_k
        dL/dm_k = 2 w_k (2 W_<k + w_k - W),   dL/ddelta_k = w_k^2 / 3
    """
    ray = wp.tid() + ray_offset
    start, end = ray_span(packed_info, stride, ray, weights.shape[0])
    zero = wp.float64(0.0)
    half = wp.float64(0.5)
    two = wp.float64(2.0)
    third = wp.float64(0.3333333333333333)
    g = wp.float64(grad_loss[ray])
    w_tot = totals[ray, 0]
    m_tot = totals[ray, 1]
    w_acc = zero
    m_acc = zero
    for i in range(start, end):
        w = wp.float64(weights[i])
        ts = wp.float64(t_starts[i])
        te = wp.float64(t_ends[i])
        m = (ts + te) * half
        prefix = m * w_acc - m_acc
        grad_weights[i] = weights.dtype(g * (two * (two * prefix + m_tot - m * w_tot) + two * third * w * (te - ts)))
        if need_t_grad != 0:
            g_mid = g * two * w * (two * w_acc + w - w_tot)
            g_delta = g * third * w * w
            grad_t_starts[i] = weights.dtype(half * g_mid - g_delta)
            grad_t_ends[i] = weights.dtype(half * g_mid + g_delta)
        w_acc += w
        m_acc += w * m


for _T in FLOAT_TYPES:
    _a = wp.array(dtype=_T)
    wp.overload(distortion_loss_fwd_kernel, {"weights": _a, "t_starts": _a, "t_ends": _a, "loss": _a})
    wp.overload(
        distortion_loss_bwd_kernel,
        {"weights": _a, "t_starts": _a, "t_ends": _a, "grad_loss": _a, "grad_weights": _a,
         "grad_t_starts": _a, "grad_t_ends": _a},
    )
