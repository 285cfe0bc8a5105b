"""Fourier positional encoding kernels: ``gamma(x)`` and its exact backward, one thread per point.

For a point ``x`` with ``D`` coordinates, ``L`` frequencies and ``inc`` = 1 if the raw
input is included (else 0), the output row of ``D * (2L + inc)`` values is laid out in
frequency blocks, as the NeRF article's listing concatenates them::

    [x_0 .. x_{D-1},  sin(2^0 pi x_0) .. sin(2^0 pi x_{D-1}),  cos(2^0 pi x_0) .. ,
                      sin(2^1 pi x_0) .. ,                      cos(2^1 pi x_0) .. , ...]

    out[inc*D + 2kD + d]     = sin(2^k pi x_d)
    out[inc*D + (2k+1)D + d] = cos(2^k pi x_d)

Numerics: every kernel computes in float64 and rounds once at the end, whatever the
array type. ``y = 2^k x`` is exact (a power-of-two scale), and so is the reduction
``f = y - round(2y) / 2`` into ``[-1/4, 1/4]`` (see :func:`sin_cos_pi`), so there is no
argument error ``fl(2^k pi x)`` (one ulp of ``2^k pi |x|``: 1e-4 at ``k = 9``, ``x ~ 1`` in
float32). Between exactly reduced anchors, taken every ``anchor_every`` frequencies, the
next octave comes from the double-angle recurrence ``sin 2a = 2 sin a cos a``,
``cos 2a = (cos a - sin a)(cos a + sin a)``; each doubling at most doubles the error
carried in (float64: ~5e-16 per anchor), so ``m`` doublings cost ``2^m`` times that. The
wrapper passes ``anchor_every = 16`` for float32 (error <= 2e-11 before the final
rounding: float32 results are correctly rounded or one ulp off) and 3 for float64
(error <= 2e-15).

One kernel pair for every ``D``, on flat arrays. Thread ``t`` owns three consecutive
elements ``e = 3t, 3t+1, 3t+2`` of the flattened input (point ``e // D``, coordinate
``e % D``) and runs their three independent recurrences interleaved, one frequency at a
time; for ``D == 3`` that is one point per thread with its output row stored in order.
Past the last element a lane aliases the previous one (it computes the same value and
stores it to the same place). The frequencies run in blocks of ``anchor_every``: an exact
anchor, then branch-free doublings.

The backward recomputes the same values with the same code (bitwise identical to the
forward) and sums, in float64,
``dL/dx_d = g[x_d] + pi sum_k 2^k (g[sin_k,d] cos_k - g[cos_k,d] sin_k)``.
"""

from typing import Any

import warp as wp

from .common import FLOAT_TYPES

_PI = wp.constant(wp.float64(3.141592653589793))


@wp.func
def sin_cos_pi(y: wp.float64):
    """``(sin(pi y), cos(pi y))`` to about one float64 ulp, for any finite ``y``.

    Exact reduction ``n = round(2y)``, ``f = y - n/2`` in ``[-1/4, 1/4]`` (exact: ``f`` is a
    multiple of the ulp of ``y``); Taylor polynomials of ``sin(pi f)`` through ``f^17`` and
    ``cos(pi f)`` through ``f^18`` (truncation below 1/20 ulp); the quadrant ``q = n mod 4``
    computed exactly in floating point (no integer overflow for huge ``y``) and applied
    with selects, not branches (a random quadrant mispredicts). No libm call.
    """
    n = wp.round(y * wp.float64(2.0))
    f = y - n * wp.float64(0.5)
    z = f * f
    s = wp.float64(7.952054001475508e-07) * z + wp.float64(-2.1915353447830204e-05)
    s = s * z + wp.float64(0.00046630280576761234)
    s = s * z + wp.float64(-0.007370430945714348)
    s = s * z + wp.float64(0.08214588661112819)
    s = s * z + wp.float64(-0.5992645293207919)
    s = s * z + wp.float64(2.550164039877345)
    s = s * z + wp.float64(-5.167712780049969)
    s = s * z + wp.float64(3.141592653589793)
    s = s * f
    c = wp.float64(-1.387895246221376e-07) * z + wp.float64(4.303069587032944e-06)
    c = c * z + wp.float64(-0.00010463810492484565)
    c = c * z + wp.float64(0.001929574309403922)
    c = c * z + wp.float64(-0.02580689139001405)
    c = c * z + wp.float64(0.23533063035889312)
    c = c * z + wp.float64(-1.3352627688545893)
    c = c * z + wp.float64(4.058712126416768)
    c = c * z + wp.float64(-4.934802200544679)
    c = c * z + wp.float64(1.0)
    q = n - wp.float64(4.0) * wp.floor(n * wp.float64(0.25))
    odd = wp.abs(q - wp.float64(2.0)) == wp.float64(1.0)  # q in {1, 3}
    sq = wp.where(odd, c, s)
    cq = wp.where(odd, s, c)
    sq = wp.where(q >= wp.float64(2.0), -sq, sq)  # q in {2, 3}
    cq = wp.where(wp.abs(q - wp.float64(1.5)) < wp.float64(1.0), -cq, cq)  # q in {1, 2}
    return sq, cq


@wp.func
def double_angle(s: wp.float64, c: wp.float64):
    """``(sin 2a, cos 2a)`` from ``(sin a, cos a)``."""
    return wp.float64(2.0) * s * c, (c - s) * (c + s)


@wp.func
def element_column(e: int, dim: int, row_len: int, base: int):
    """Output column of flat input element ``e`` (point ``e // dim``, coordinate ``e % dim``)
    at frequency 0: ``p * row_len + base + d``."""
    p = e // dim
    return p * row_len + base + (e - p * dim)


@wp.kernel(enable_backward=False)
def positional_encoding_fwd_kernel(
    ray_offset: int,
    x: wp.array(dtype=Any),
    dim: int,
    num_freqs: int,
    include_input: int,
    anchor_every: int,
    # outputs
    out: wp.array(dtype=Any),
):
    """Thread ``t``: flat elements ``3t .. 3t+2`` of ``x`` (``[n_points * dim]``) into their
    columns of ``out`` (``[n_points * dim * (2L + inc)]``, row-major); launched over
    ``ceil(n_points * dim / 3)`` threads."""
    t = wp.tid() + ray_offset
    total = x.shape[0]
    e0 = 3 * t
    e1 = wp.where(e0 + 1 < total, e0 + 1, e0)
    e2 = wp.where(e0 + 2 < total, e0 + 2, e1)
    base = 0
    if include_input != 0:
        base = dim
    row_len = base + 2 * num_freqs * dim
    col0 = element_column(e0, dim, row_len, base)
    col1 = element_column(e1, dim, row_len, base)
    col2 = element_column(e2, dim, row_len, base)
    v0 = x[e0]
    v1 = x[e1]
    v2 = x[e2]
    if include_input != 0:
        out[col0 - base] = v0
        out[col1 - base] = v1
        out[col2 - base] = v2
    a0 = wp.float64(v0)
    a1 = wp.float64(v1)
    a2 = wp.float64(v2)
    step = 2 * dim
    k = int(0)
    while k < num_freqs:
        s0, c0 = sin_cos_pi(a0)
        s1, c1 = sin_cos_pi(a1)
        s2, c2 = sin_cos_pi(a2)
        block_end = wp.min(k + anchor_every, num_freqs)
        while True:
            out[col0] = x.dtype(s0)
            out[col1] = x.dtype(s1)
            out[col2] = x.dtype(s2)
            out[col0 + dim] = x.dtype(c0)
            out[col1 + dim] = x.dtype(c1)
            out[col2 + dim] = x.dtype(c2)
            col0 += step
            col1 += step
            col2 += step
            a0 = a0 * wp.float64(2.0)
            a1 = a1 * wp.float64(2.0)
            a2 = a2 * wp.float64(2.0)
            k += 1
            if k >= block_end:
                break
            s0, c0 = double_angle(s0, c0)
            s1, c1 = double_angle(s1, c1)
            s2, c2 = double_angle(s2, c2)


@wp.kernel(enable_backward=False)
def positional_encoding_bwd_kernel(
    ray_offset: int,
    x: wp.array(dtype=Any),
    grad_out: wp.array(dtype=Any),
    dim: int,
    num_freqs: int,
    include_input: int,
    anchor_every: int,
    # outputs
    grad_x: wp.array(dtype=Any),
):
    """The forward's recurrences (bitwise the same values) folded into ``dL/dx`` of the
    thread's three elements."""
    t = wp.tid() + ray_offset
    total = x.shape[0]
    e0 = 3 * t
    e1 = wp.where(e0 + 1 < total, e0 + 1, e0)
    e2 = wp.where(e0 + 2 < total, e0 + 2, e1)
    base = 0
    if include_input != 0:
        base = dim
    row_len = base + 2 * num_freqs * dim
    col0 = element_column(e0, dim, row_len, base)
    col1 = element_column(e1, dim, row_len, base)
    col2 = element_column(e2, dim, row_len, base)
    a0 = wp.float64(x[e0])
    a1 = wp.float64(x[e1])
    a2 = wp.float64(x[e2])
    g0 = wp.float64(0.0)
    g1 = wp.float64(0.0)
    g2 = wp.float64(0.0)
    if include_input != 0:
        g0 = wp.float64(grad_out[col0 - base])
        g1 = wp.float64(grad_out[col1 - base])
        g2 = wp.float64(grad_out[col2 - base])
    acc0 = wp.float64(0.0)
    acc1 = wp.float64(0.0)
    acc2 = wp.float64(0.0)
    scale = wp.float64(1.0)
    step = 2 * dim
    k = int(0)
    while k < num_freqs:
        s0, c0 = sin_cos_pi(a0)
        s1, c1 = sin_cos_pi(a1)
        s2, c2 = sin_cos_pi(a2)
        block_end = wp.min(k + anchor_every, num_freqs)
        while True:
            acc0 += scale * (wp.float64(grad_out[col0]) * c0 - wp.float64(grad_out[col0 + dim]) * s0)
            acc1 += scale * (wp.float64(grad_out[col1]) * c1 - wp.float64(grad_out[col1 + dim]) * s1)
            acc2 += scale * (wp.float64(grad_out[col2]) * c2 - wp.float64(grad_out[col2 + dim]) * s2)
            col0 += step
            col1 += step
            col2 += step
            a0 = a0 * wp.float64(2.0)
            a1 = a1 * wp.float64(2.0)
            a2 = a2 * wp.float64(2.0)
            scale = scale * wp.float64(2.0)
            k += 1
            if k >= block_end:
                break
            s0, c0 = double_angle(s0, c0)
            s1, c1 = double_angle(s1, c1)
            s2, c2 = double_angle(s2, c2)
    grad_x[e0] = x.dtype(g0 + _PI * acc0)
    grad_x[e1] = x.dtype(g1 + _PI * acc1)
    grad_x[e2] = x.dtype(g2 + _PI * acc2)


for _T in FLOAT_TYPES:
    _a = wp.array(dtype=_T)
    wp.overload(positional_encoding_fwd_kernel, {"x": _a, "out": _a})
    wp.overload(positional_encoding_bwd_kernel, {"x": _a, "grad_out": _a, "grad_x": _a})
