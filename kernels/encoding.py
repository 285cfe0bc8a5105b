"""Fourier positional encoding kernels: ``gamma(x)`` and its exact backward, one thread per point.

For a point ``x`` with ``D`` coordinates, ``L`` frequencies and ``inc`` = 1 if the raw
input is included (else 0), the output row of ``D * (2L + inc)`` values is laid out in
frequency blocks, as the NeRF article's listing concatenates them::

    [x_0 .. x_{D-1},  sin(2^0 pi x_0) .. sin(2^0 pi x_{D-1}),  cos(2^0 pi x_0) .. ,
                      sin(2^1 pi x_0) .. ,                      cos(2^1 pi x_0) .. , ...]

    out[inc*D + 2kD + d]     = sin(2^k pi x_d)
    out[inc*D + (2k+1)D + d] = cos(2^k pi x_d)

Numerics. ``2^k x`` is exact (a power-of-two scale), and ``r = 2^k x - 2 round(2^k x / 2)``
is exact too (``|r| <= 1`` and ``r`` is a multiple of the ulp of ``2^k x``), so
``sin(2^k pi x) = sin(pi r)`` is evaluated with an argument error of about one ulp of
``pi r`` instead of one ulp of ``2^k pi x`` (512 x larger at ``k = 9``, ``x ~ 1``).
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


@wp.func
def sin_cos_pi_reduced(y: Any):
    """``(sin(pi y), cos(pi y))`` after the exact reduction of ``y`` into ``[-1, 1]``."""
    two = type(y)(2.0)
    r = y - two * wp.round(y * type(y)(0.5))
    a = r * type(y)(3.141592653589793)
    return wp.sin(a), wp.cos(a)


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
                s, c = sin_cos_pi_reduced(v * scale)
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
                s, c = sin_cos_pi_reduced(v * scale)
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
