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

Two kernel pairs on flat arrays: a generic one (any ``D``) and one for ``D == 3`` (points
and directions, the NeRF case) that interleaves the three independent recurrences and
stores the output row in order: measured 1.5-2x faster on the CPU.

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
def next_octave(y: wp.float64, s: wp.float64, c: wp.float64, anchor: bool):
    """``(sin(pi y), cos(pi y))`` for the next octave ``y``: exactly reduced at an anchor,
    else doubled from the previous octave's ``(s, c)``."""
    if anchor:
        s1, c1 = sin_cos_pi(y)
        return s1, c1
    s2, c2 = double_angle(s, c)
    return s2, c2


# ------------------------------------------------------------------ generic D, flat arrays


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
    """Point ``p``: ``x[p*dim : (p+1)*dim]`` -> ``out[p*out_dim : (p+1)*out_dim]`` (row-major)."""
    p = wp.tid() + ray_offset
    base = 0
    if include_input != 0:
        base = dim
    row = p * (base + 2 * num_freqs * dim)
    for d in range(dim):
        v = x[p * dim + d]
        if include_input != 0:
            out[row + d] = v
        a = wp.float64(v)
        s = wp.float64(0.0)
        c = wp.float64(1.0)
        left = int(0)
        col = row + base + d
        for k in range(num_freqs):
            anchor = left == 0
            s, c = next_octave(a, s, c, anchor)
            if anchor:
                left = anchor_every
            left -= 1
            out[col] = x.dtype(s)
            out[col + dim] = x.dtype(c)
            col += 2 * dim
            a = a * wp.float64(2.0)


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
    p = wp.tid() + ray_offset
    base = 0
    if include_input != 0:
        base = dim
    row = p * (base + 2 * num_freqs * dim)
    for d in range(dim):
        a = wp.float64(x[p * dim + d])
        scale = wp.float64(1.0)
        s = wp.float64(0.0)
        c = wp.float64(1.0)
        acc = wp.float64(0.0)
        left = int(0)
        col = row + base + d
        for k in range(num_freqs):
            anchor = left == 0
            s, c = next_octave(a, s, c, anchor)
            if anchor:
                left = anchor_every
            left -= 1
            acc += scale * (wp.float64(grad_out[col]) * c - wp.float64(grad_out[col + dim]) * s)
            col += 2 * dim
            a = a * wp.float64(2.0)
            scale = scale * wp.float64(2.0)
        g = acc * _PI
        if include_input != 0:
            g += wp.float64(grad_out[row + d])
        grad_x[p * dim + d] = x.dtype(g)


# ------------------------------------------------------------------ D == 3, flat arrays


@wp.kernel(enable_backward=False)
def positional_encoding3_fwd_kernel(
    ray_offset: int,
    x: wp.array(dtype=Any),
    num_freqs: int,
    include_input: int,
    anchor_every: int,
    # outputs
    out: wp.array(dtype=Any),
):
    """The generic kernel for ``dim = 3``, with the three recurrences interleaved."""
    p = wp.tid() + ray_offset
    v0 = x[3 * p]
    v1 = x[3 * p + 1]
    v2 = x[3 * p + 2]
    row = 3 * p * (2 * num_freqs + include_input)
    if include_input != 0:
        out[row] = v0
        out[row + 1] = v1
        out[row + 2] = v2
        row += 3
    a0 = wp.float64(v0)
    a1 = wp.float64(v1)
    a2 = wp.float64(v2)
    s0 = wp.float64(0.0)
    c0 = wp.float64(1.0)
    s1 = wp.float64(0.0)
    c1 = wp.float64(1.0)
    s2 = wp.float64(0.0)
    c2 = wp.float64(1.0)
    left = int(0)
    for k in range(num_freqs):
        anchor = left == 0
        s0, c0 = next_octave(a0, s0, c0, anchor)
        s1, c1 = next_octave(a1, s1, c1, anchor)
        s2, c2 = next_octave(a2, s2, c2, anchor)
        if anchor:
            left = anchor_every
        left -= 1
        col = row + 6 * k
        out[col] = x.dtype(s0)
        out[col + 1] = x.dtype(s1)
        out[col + 2] = x.dtype(s2)
        out[col + 3] = x.dtype(c0)
        out[col + 4] = x.dtype(c1)
        out[col + 5] = x.dtype(c2)
        a0 = a0 * wp.float64(2.0)
        a1 = a1 * wp.float64(2.0)
        a2 = a2 * wp.float64(2.0)


@wp.kernel(enable_backward=False)
def positional_encoding3_bwd_kernel(
    ray_offset: int,
    x: wp.array(dtype=Any),
    grad_out: wp.array(dtype=Any),
    num_freqs: int,
    include_input: int,
    anchor_every: int,
    # outputs
    grad_x: wp.array(dtype=Any),
):
    p = wp.tid() + ray_offset
    row = 3 * p * (2 * num_freqs + include_input)
    g0 = wp.float64(0.0)
    g1 = wp.float64(0.0)
    g2 = wp.float64(0.0)
    if include_input != 0:
        g0 = wp.float64(grad_out[row])
        g1 = wp.float64(grad_out[row + 1])
        g2 = wp.float64(grad_out[row + 2])
        row += 3
    a0 = wp.float64(x[3 * p])
    a1 = wp.float64(x[3 * p + 1])
    a2 = wp.float64(x[3 * p + 2])
    s0 = wp.float64(0.0)
    c0 = wp.float64(1.0)
    s1 = wp.float64(0.0)
    c1 = wp.float64(1.0)
    s2 = wp.float64(0.0)
    c2 = wp.float64(1.0)
    acc0 = wp.float64(0.0)
    acc1 = wp.float64(0.0)
    acc2 = wp.float64(0.0)
    scale = wp.float64(1.0)
    left = int(0)
    for k in range(num_freqs):
        anchor = left == 0
        s0, c0 = next_octave(a0, s0, c0, anchor)
        s1, c1 = next_octave(a1, s1, c1, anchor)
        s2, c2 = next_octave(a2, s2, c2, anchor)
        if anchor:
            left = anchor_every
        left -= 1
        col = row + 6 * k
        acc0 += scale * (wp.float64(grad_out[col]) * c0 - wp.float64(grad_out[col + 3]) * s0)
        acc1 += scale * (wp.float64(grad_out[col + 1]) * c1 - wp.float64(grad_out[col + 4]) * s1)
        acc2 += scale * (wp.float64(grad_out[col + 2]) * c2 - wp.float64(grad_out[col + 5]) * s2)
        a0 = a0 * wp.float64(2.0)
        a1 = a1 * wp.float64(2.0)
        a2 = a2 * wp.float64(2.0)
        scale = scale * wp.float64(2.0)
    grad_x[3 * p] = x.dtype(g0 + _PI * acc0)
    grad_x[3 * p + 1] = x.dtype(g1 + _PI * acc1)
    grad_x[3 * p + 2] = x.dtype(g2 + _PI * acc2)


for _T in FLOAT_TYPES:
    _a = wp.array(dtype=_T)
    wp.overload(positional_encoding_fwd_kernel, {"x": _a, "out": _a})
    wp.overload(positional_encoding_bwd_kernel, {"x": _a, "grad_out": _a, "grad_x": _a})
    wp.overload(positional_encoding3_fwd_kernel, {"x": _a, "out": _a})
    wp.overload(positional_encoding3_bwd_kernel, {"x": _a, "grad_out": _a, "grad_x": _a})
