"""Fourier positional encoding kernels: ``gamma(x)`` and its exact backward, one thread per point.

For a point ``x`` with ``D`` coordinates, ``L`` frequencies and ``inc`` = 1 if the raw
input is included (else 0), the output row of ``D * (2L + inc)`` values is laid out in
frequency blocks, as the NeRF article's listing concatenates them::

    [x_0 .. x_{D-1},  sin(2^0 pi x_0) .. sin(2^0 pi x_{D-1}),  cos(2^0 pi x_0) .. ,
                      sin(2^1 pi x_0) .. ,                      cos(2^1 pi x_0) .. , ...]

    out[inc*D + 2kD + d]     = sin(2^k pi x_d)
    out[inc*D + (2k+1)D + d] = cos(2^k pi x_d)

Numerics. ``y = 2^k x`` is exact (a power-of-two scale), and so is the reduction
``f = y - round(2y) / 2`` into ``[-1/4, 1/4]`` (see :func:`sin_cos_pi`), so
``sin(2^k pi x)`` is evaluated without the argument error of ``fl(2^k pi x)``, one ulp of
``2^k pi |x|`` (1e-4 at ``k = 9``, ``x ~ 1`` in float32).
Between such exactly reduced anchors (every ``ANCHOR_EVERY`` frequencies) the next octave
comes from the double-angle recurrence ``sin 2a = 2 sin a cos a``,
``cos 2a = (cos a - sin a)(cos a + sin a)``: two transcendentals per anchor instead of two
per frequency. Each doubling at most doubles the error carried in, so at most
``ANCHOR_EVERY - 1`` doublings separate any output from an exactly reduced anchor.

The backward recomputes the same values with the same code (bitwise identical to the
forward) and sums ``dL/dx_d = g[x_d] + pi sum_k 2^k (g[sin_k,d] cos_k - g[cos_k,d] sin_k)``.
"""

from typing import Any

import warp as wp

from .common import FLOAT_TYPES

#: Frequencies between two exactly reduced anchors (1 = evaluate every frequency directly).
ANCHOR_EVERY = wp.constant(3)


# ``sin_cos_pi(y) -> (sin(pi y), cos(pi y))``. Exact reduction: ``n = round(2y)``,
# ``f = y - n/2`` in ``[-1/4, 1/4]`` (exact: ``f`` is a multiple of the ulp of ``y``), then
# Taylor polynomials of ``sin(pi f)``, ``cos(pi f)`` (truncation below 1/20 ulp: through
# f^9 / f^10 for float32, f^17 / f^18 for float64) and the quadrant ``q = n mod 4``
# (computed exactly in floating point, so no integer overflow for huge ``y``). No libm call.


@wp.func
def sin_cos_pi(y: wp.float32):
    n = wp.round(y * wp.float32(2.0))
    f = y - n * wp.float32(0.5)
    z = f * f
    s = wp.float32(0.08214588661112819) * z + wp.float32(-0.5992645293207919)
    s = s * z + wp.float32(2.550164039877345)
    s = s * z + wp.float32(-5.167712780049969)
    s = s * z + wp.float32(3.141592653589793)
    s = s * f
    c = wp.float32(-0.02580689139001405) * z + wp.float32(0.23533063035889312)
    c = c * z + wp.float32(-1.3352627688545893)
    c = c * z + wp.float32(4.058712126416768)
    c = c * z + wp.float32(-4.934802200544679)
    c = c * z + wp.float32(1.0)
    q = n - wp.float32(4.0) * wp.floor(n * wp.float32(0.25))
    if q == wp.float32(1.0):
        return c, -s
    if q == wp.float32(2.0):
        return -s, -c
    if q == wp.float32(3.0):
        return -c, s
    return s, c


@wp.func
def sin_cos_pi(y: wp.float64):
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
    if q == wp.float64(1.0):
        return c, -s
    if q == wp.float64(2.0):
        return -s, -c
    if q == wp.float64(3.0):
        return -c, s
    return s, c


@wp.kernel(enable_backward=False)
def positional_encoding_fwd_kernel(
    ray_offset: int,
    x: wp.array2d(dtype=Any),
    num_freqs: int,
    include_input: int,
    # outputs
    out: wp.array2d(dtype=Any),
):
    p = wp.tid() + ray_offset
    dim = x.shape[1]
    two = x.dtype(2.0)
    base = 0
    if include_input != 0:
        base = dim
    for d in range(dim):
        v = x[p, d]
        if include_input != 0:
            out[p, d] = v
        scale = x.dtype(1.0)
        s = x.dtype(0.0)
        c = x.dtype(1.0)
        for k in range(num_freqs):
            if k % ANCHOR_EVERY == 0:
                s, c = sin_cos_pi(v * scale)
            else:
                s_next = two * s * c
                c = (c - s) * (c + s)
                s = s_next
            col = base + 2 * k * dim + d
            out[p, col] = s
            out[p, col + dim] = c
            scale = scale * two


@wp.kernel(enable_backward=False)
def positional_encoding_bwd_kernel(
    ray_offset: int,
    x: wp.array2d(dtype=Any),
    grad_out: wp.array2d(dtype=Any),
    num_freqs: int,
    include_input: int,
    # outputs
    grad_x: wp.array2d(dtype=Any),
):
    p = wp.tid() + ray_offset
    dim = x.shape[1]
    two = x.dtype(2.0)
    base = 0
    if include_input != 0:
        base = dim
    for d in range(dim):
        v = x[p, d]
        scale = x.dtype(1.0)
        s = x.dtype(0.0)
        c = x.dtype(1.0)
        acc = x.dtype(0.0)
        for k in range(num_freqs):
            if k % ANCHOR_EVERY == 0:
                s, c = sin_cos_pi(v * scale)
            else:
                s_next = two * s * c
                c = (c - s) * (c + s)
                s = s_next
            col = base + 2 * k * dim + d
            acc += scale * (grad_out[p, col] * c - grad_out[p, col + dim] * s)
            scale = scale * two
        g = acc * x.dtype(3.141592653589793)
        if include_input != 0:
            g += grad_out[p, d]
        grad_x[p, d] = g


for _T in FLOAT_TYPES:
    _a2 = wp.array2d(dtype=_T)
    wp.overload(positional_encoding_fwd_kernel, {"x": _a2, "out": _a2})
    wp.overload(positional_encoding_bwd_kernel, {"x": _a2, "grad_out": _a2, "grad_x": _a2})
