"""Kernels of nerfacc 0.5.3's ``pdf`` module and of the proposal-network loss.

All are one thread per ray, over edges laid out by ``(packed_info, stride)`` (batched or
packed, see the package docstring); ``ray_span`` clamps every segment into its buffer.

* ``importance_sampling_kernel``: inverse-transform sampling of a ray's piecewise-linear CDF
  given at its edges, nerfacc's way: ``u_k = c_0 + (k + b) (c_last - c_0) / n`` with
  ``b = 0.5`` (or one jitter per ray), located with an upper-bound search over the edges
  ``[0, last)`` (a pointer that moves forward, since ``u`` increases), then the new intervals'
  edges: midpoints between consecutive samples, the outer two reflected and clamped to the
  ray's ``[t_min, t_max]``. O(edges + samples) per ray.
* ``segment_searchsorted_kernel``: nerfacc's clamped ``(ids_left, ids_right)`` search.
* ``pdf_loss_fwd_kernel`` / ``pdf_loss_bwd_kernel`` (the searches walk from the previous
  interval's answer: O(intervals + edges) per ray for sorted queries): Mip-NeRF 360's outer-measure loss
  ``max(w - w_outer, 0)^2 / (w + eps)`` per query interval, with the outer measure
  ``w_outer = C[ids_right] - C[ids_left]`` of the key CDF; the backward scatters the key
  gradient into the ray's own key edges (one thread per ray: deterministic).

Indices are never negative: every ``last = end - 1`` is used only when the span is
non-empty.
"""

from typing import Any

import warp as wp

from .common import FLOAT_TYPES, ray_span, upper_bound


@wp.kernel(enable_backward=False)
def importance_sampling_kernel(
    ray_offset: int,
    packed_info: wp.array2d(dtype=wp.int64),
    stride: int,
    vals: wp.array(dtype=Any),
    cdfs: wp.array(dtype=Any),
    samples_info: wp.array2d(dtype=wp.int64),
    samples_stride: int,
    edges_info: wp.array2d(dtype=wp.int64),
    edges_stride: int,
    bias: wp.array(dtype=Any),
    stratified: int,
    # outputs
    samples: wp.array(dtype=Any),
    edges: wp.array(dtype=Any),
):
    """Samples ``s_k`` (``k < n``) and edges ``e_k`` (``k <= n``) of one ray. With the input
    edges ``t_j``, CDF ``c_j`` (``j < m``), ``u_k = c_0 + (k + b) (c_{m-1} - c_0) / n``::

        p = first j in [0, m - 1) with c_j > u_k (m - 1 if none)
        p0 = clamp(p - 1, 0, m - 1), p1 = clamp(p, 0, m - 1)
        s_k = (t_p0 + t_p1) / 2                          if c_p1 - c_p0 < 1e-10
              (u_k - c_p0) (t_p1 - t_p0) / (c_p1 - c_p0) + t_p0, clamped to [t_p0, t_p1], else
        e_0 = max(s_0 - (s_1 - s_0) / 2, t_0), e_k = (s_{k-1} + s_k) / 2,
        e_n = min(s_{n-1} + (s_{n-1} - s_{n-2}) / 2, t_{m-1})
    (``n == 1``: ``e = (t_0, t_{m-1})``; a ray without input edges gets zeros).
    """
    ray = wp.tid() + ray_offset
    start, end = ray_span(packed_info, stride, ray, vals.shape[0])
    end = wp.min(end, cdfs.shape[0])
    s0, s1 = ray_span(samples_info, samples_stride, ray, samples.shape[0])
    e0, e1 = ray_span(edges_info, edges_stride, ray, edges.shape[0])
    n = s1 - s0
    zero = vals.dtype(0.0)
    if end <= start:
        for k in range(s0, s1):
            samples[k] = zero
        for k in range(e0, e1):
            edges[k] = zero
        return
    last = end - 1
    t_min = vals[start]
    t_max = vals[last]
    u_floor = cdfs[start]
    u_step = (cdfs[last] - u_floor) / vals.dtype(float(wp.max(n, 1)))
    b = vals.dtype(0.5)
    if stratified != 0:
        b = bias[wp.min(ray, bias.shape[0] - 1)]
    p = start
    prev = zero
    prev2 = zero
    for k in range(n):
        u = u_floor + (vals.dtype(float(k)) + b) * u_step
        while p < last and not (cdfs[p] > u):
            p += 1
        p0 = wp.max(p - 1, start)
        p1 = p
        c_lo = cdfs[p0]
        c_hi = cdfs[p1]
        t_lo = vals[p0]
        t_hi = vals[p1]
        t = zero
        if c_hi - c_lo < vals.dtype(1e-10):
            t = (t_lo + t_hi) * vals.dtype(0.5)
        else:
            scaling = (t_hi - t_lo) / (c_hi - c_lo)
            t = wp.min(wp.max((u - c_lo) * scaling + t_lo, t_lo), t_hi)
        samples[s0 + k] = t
        if k == 1:
            half = (t - prev) * vals.dtype(0.5)
            if e0 < e1:
                edges[e0] = wp.max(prev - half, t_min)
        if k >= 1 and e0 + k < e1:
            edges[e0 + k] = (t + prev) * vals.dtype(0.5)
        prev2 = prev
        prev = t
    if n == 1:
        if e0 < e1:
            edges[e0] = t_min
        if e0 + 1 < e1:
            edges[e0 + 1] = t_max
    elif n > 1:
        if e0 + n < e1:
            edges[e0 + n] = wp.min(prev + (prev - prev2) * vals.dtype(0.5), t_max)


@wp.kernel(enable_backward=False)
def segment_searchsorted_kernel(
    ray_offset: int,
    key_info: wp.array2d(dtype=wp.int64),
    key_stride: int,
    key: wp.array(dtype=Any),
    query_info: wp.array2d(dtype=wp.int64),
    query_stride: int,
    query: wp.array(dtype=Any),
    relative: int,
    # outputs
    ids_left: wp.array(dtype=wp.int64),
    ids_right: wp.array(dtype=wp.int64),
):
    """nerfacc's search: with the ray's key edges ``[kb, ke)``, ``last = ke - 1`` and
    ``p = upper_bound(key, kb, last, q)``: ``ids_left = clamp(p - 1, kb, last)``,
    ``ids_right = clamp(p, kb, last)`` (both ``kb`` for an empty key), minus ``kb`` when
    ``relative``."""
    ray = wp.tid() + ray_offset
    kb, ke = ray_span(key_info, key_stride, ray, key.shape[0])
    q0, q1 = ray_span(query_info, query_stride, ray, query.shape[0])
    last = wp.max(ke - 1, kb)
    base = wp.int64(0)
    if relative != 0:
        base = wp.int64(kb)
    for j in range(q0, q1):
        p = upper_bound(key, kb, last, query[j])
        ids_left[j] = wp.int64(wp.max(p - 1, kb)) - base
        ids_right[j] = wp.int64(p) - base


@wp.func
def walk_upper_bound(key: wp.array(dtype=Any), kb: int, last: int, p_in: int, v: Any):
    """``upper_bound(key, kb, last, v)`` found by walking from a previous answer ``p_in``
    (exact for a sorted key whatever ``p_in`` in ``[kb, last]``; amortised O(1) per value
    when the values are sorted, as the query edges are)."""
    p = p_in
    while p > kb and key[p - 1] > v:
        p -= 1
    while p < last and not (key[p] > v):
        p += 1
    return p


@wp.func
def outer_ids(key: wp.array(dtype=Any), kb: int, last: int, p_lo: int, p_hi: int, nerfstudio: int):
    """``(ids_left, ids_right)`` of one query interval in a non-empty key span ``[kb, last]``
    from the upper bounds of its start and end; nerfstudio's form keeps ``ids_right >=
    kb + 1`` (its ``idx_hi + 1``)."""
    lo = wp.max(p_lo - 1, kb)
    hi = p_hi
    if nerfstudio != 0:
        hi = wp.max(hi, wp.min(kb + 1, last))
    return lo, hi


@wp.kernel(enable_backward=False)
def pdf_loss_fwd_kernel(
    ray_offset: int,
    query_info: wp.array2d(dtype=wp.int64),
    query_stride: int,
    q_starts: wp.array(dtype=Any),
    q_ends: wp.array(dtype=Any),
    weights: wp.array(dtype=Any),
    key_info: wp.array2d(dtype=wp.int64),
    key_stride: int,
    key: wp.array(dtype=Any),
    key_cdfs: wp.array(dtype=Any),
    eps: Any,
    nerfstudio: int,
    # outputs
    loss: wp.array(dtype=Any),
):
    """``loss_i = max(w_i - w_outer_i, 0)^2 / (w_i + eps)``, ``w_outer_i = C[hi] - C[lo]``
    (``0`` for a ray without key edges)."""
    ray = wp.tid() + ray_offset
    n = wp.min(wp.min(q_starts.shape[0], q_ends.shape[0]), wp.min(weights.shape[0], loss.shape[0]))
    q0, q1 = ray_span(query_info, query_stride, ray, n)
    kb, ke = ray_span(key_info, key_stride, ray, wp.min(key.shape[0], key_cdfs.shape[0]))
    zero = weights.dtype(0.0)
    p_lo = kb
    p_hi = kb
    for i in range(q0, q1):
        w = weights[i]
        w_outer = zero
        if ke > kb:
            p_lo = walk_upper_bound(key, kb, ke - 1, p_lo, q_starts[i])
            p_hi = walk_upper_bound(key, kb, ke - 1, p_hi, q_ends[i])
            lo, hi = outer_ids(key, kb, ke - 1, p_lo, p_hi, nerfstudio)
            w_outer = key_cdfs[hi] - key_cdfs[lo]
        d = wp.max(w - w_outer, zero)
        loss[i] = d * d / (w + eps)


@wp.kernel(enable_backward=False)
def pdf_loss_bwd_kernel(
    ray_offset: int,
    query_info: wp.array2d(dtype=wp.int64),
    query_stride: int,
    q_starts: wp.array(dtype=Any),
    q_ends: wp.array(dtype=Any),
    weights: wp.array(dtype=Any),
    key_info: wp.array2d(dtype=wp.int64),
    key_stride: int,
    key: wp.array(dtype=Any),
    key_cdfs: wp.array(dtype=Any),
    eps: Any,
    nerfstudio: int,
    grad_loss: wp.array(dtype=Any),
    need_weights: int,
    need_cdfs: int,
    # outputs
    grad_weights: wp.array(dtype=Any),
    grad_key_cdfs: wp.array(dtype=Any),
):
    """With ``d = max(w - w_outer, 0)``, ``q = w + eps`` and ``g = dL/dloss``::

        dL/dw = g (2 d / q - d^2 / q^2),   dL/dC[hi] = -2 g d / q = -dL/dC[lo]

    ``grad_key_cdfs`` must be zero-filled: this thread adds into its own ray's key edges."""
    ray = wp.tid() + ray_offset
    n = wp.min(wp.min(q_starts.shape[0], q_ends.shape[0]), wp.min(weights.shape[0], grad_loss.shape[0]))
    q0, q1 = ray_span(query_info, query_stride, ray, n)
    n_key = wp.min(key.shape[0], key_cdfs.shape[0])
    if need_cdfs != 0:
        n_key = wp.min(n_key, grad_key_cdfs.shape[0])
    kb, ke = ray_span(key_info, key_stride, ray, n_key)
    zero = weights.dtype(0.0)
    two = weights.dtype(2.0)
    p_lo = kb
    p_hi = kb
    for i in range(q0, q1):
        w = weights[i]
        w_outer = zero
        lo = int(0)
        hi = int(0)
        if ke > kb:
            p_lo = walk_upper_bound(key, kb, ke - 1, p_lo, q_starts[i])
            p_hi = walk_upper_bound(key, kb, ke - 1, p_hi, q_ends[i])
            lo, hi = outer_ids(key, kb, ke - 1, p_lo, p_hi, nerfstudio)
            w_outer = key_cdfs[hi] - key_cdfs[lo]
        d = wp.max(w - w_outer, zero)
        q = w + eps
        g = grad_loss[i]
        if need_weights != 0 and i < grad_weights.shape[0]:
            grad_weights[i] = g * (two * d / q - d * d / (q * q))
        if need_cdfs != 0 and ke > kb:
            g_outer = -two * g * d / q
            grad_key_cdfs[hi] = grad_key_cdfs[hi] + g_outer
            grad_key_cdfs[lo] = grad_key_cdfs[lo] - g_outer


for _T in FLOAT_TYPES:
    _a = wp.array(dtype=_T)
    wp.overload(importance_sampling_kernel, {"vals": _a, "cdfs": _a, "bias": _a, "samples": _a, "edges": _a})
    wp.overload(segment_searchsorted_kernel, {"key": _a, "query": _a})
    wp.overload(pdf_loss_fwd_kernel, {"q_starts": _a, "q_ends": _a, "weights": _a, "key": _a, "key_cdfs": _a,
                                      "eps": _T, "loss": _a})
    wp.overload(pdf_loss_bwd_kernel, {"q_starts": _a, "q_ends": _a, "weights": _a, "key": _a, "key_cdfs": _a,
                                      "eps": _T, "grad_loss": _a, "grad_weights": _a, "grad_key_cdfs": _a})
