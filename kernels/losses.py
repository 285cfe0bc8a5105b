"""Loss kernels: Mip-NeRF 360's distortion loss, O(samples) forward and backward.

For one ray with samples sorted by midpoint ``m_i = (t_start_i + t_end_i) / 2``, weights
``w_i`` and lengths ``delta_i = t_end_i - t_start_i``, and exclusive prefix sums
``W_<i = sum_{j<i} w_j``, ``M_<i = sum_{j<i} w_j m_j`` (suffix sums ``W_>i``, ``M_>i``)::

    L = sum_{i,j} w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 delta_i
      = 2 sum_i w_i (m_i W_<i - M_<i) + 1/3 sum_i w_i^2 delta_i             (sorted m)

    dL/dw_k = 2 (m_k W_<k - M_<k) + 2 (M_>k - m_k W_>k) + 2/3 w_k delta_k
    dL/dm_k = 2 w_k (W_<k - W_>k),     dL/ddelta_k = 1/3 w_k^2

The backward kernel runs a forward sweep (prefix part) and a reverse sweep (suffix part),
each summed exactly, instead of ``total - prefix`` (which cancels).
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
):
    ray = wp.tid() + ray_offset
    start, end = ray_span(packed_info, stride, ray, weights.shape[0])
    zero = weights.dtype(0.0)
    half = weights.dtype(0.5)
    w_acc = zero  # W_<i
    m_acc = zero  # M_<i
    cross = zero  # sum_i w_i (m_i W_<i - M_<i)
    self_term = zero  # sum_i w_i^2 delta_i
    for i in range(start, end):
        w = weights[i]
        ts = t_starts[i]
        te = t_ends[i]
        m = (ts + te) * half
        cross += w * (m * w_acc - m_acc)
        self_term += w * w * (te - ts)
        w_acc += w
        m_acc += w * m
    loss[ray] = weights.dtype(2.0) * cross + self_term * weights.dtype(0.3333333333333333)


@wp.kernel(enable_backward=False)
def distortion_loss_bwd_kernel(
    ray_offset: int,
    packed_info: wp.array2d(dtype=wp.int64),
    stride: int,
    weights: wp.array(dtype=Any),
    t_starts: wp.array(dtype=Any),
    t_ends: wp.array(dtype=Any),
    grad_loss: wp.array(dtype=Any),
    need_t_grad: int,
    # outputs
    grad_weights: wp.array(dtype=Any),
    grad_t_starts: wp.array(dtype=Any),
    grad_t_ends: wp.array(dtype=Any),
):
    """Forward sweep parks ``m_k W_<k - M_<k`` in ``grad_weights`` (and ``W_<k`` in
    ``grad_t_starts``); the reverse sweep adds the suffix part and scales by ``dL/dloss``."""
    ray = wp.tid() + ray_offset
    start, end = ray_span(packed_info, stride, ray, weights.shape[0])
    zero = weights.dtype(0.0)
    half = weights.dtype(0.5)
    two = weights.dtype(2.0)
    third = weights.dtype(0.3333333333333333)
    g = grad_loss[ray]
    w_acc = zero
    m_acc = zero
    for i in range(start, end):
        w = weights[i]
        m = (t_starts[i] + t_ends[i]) * half
        grad_weights[i] = m * w_acc - m_acc
        if need_t_grad != 0:
            grad_t_starts[i] = w_acc
        w_acc += w
        m_acc += w * m
    w_acc = zero  # now W_>i
    m_acc = zero  # now M_>i
    i = end - 1
    while i >= start:
        w = weights[i]
        ts = t_starts[i]
        te = t_ends[i]
        m = (ts + te) * half
        delta = te - ts
        grad_weights[i] = g * (two * (grad_weights[i] + m_acc - m * w_acc) + two * third * w * delta)
        if need_t_grad != 0:
            g_mid = g * two * w * (grad_t_starts[i] - w_acc)
            g_delta = g * third * w * w
            grad_t_starts[i] = half * g_mid - g_delta
            grad_t_ends[i] = half * g_mid + g_delta
        w_acc += w
        m_acc += w * m
        i -= 1


for _T in FLOAT_TYPES:
    _a = wp.array(dtype=_T)
    wp.overload(distortion_loss_fwd_kernel, {"weights": _a, "t_starts": _a, "t_ends": _a, "loss": _a})
    wp.overload(
        distortion_loss_bwd_kernel,
        {"weights": _a, "t_starts": _a, "t_ends": _a, "grad_loss": _a, "grad_weights": _a,
         "grad_t_starts": _a, "grad_t_ends": _a},
    )
