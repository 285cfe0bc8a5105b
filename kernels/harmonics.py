"""Real spherical-harmonics encoding of directions, degree 1..4, forward and backward (one thread per direction).

The basis and its signs are tiny-cuda-nn's (``encodings/spherical_harmonics.h``, the
polynomials of Sloan's "Stupid SH tricks", also 3D Gaussian Splatting's ``eval_sh`` on unit
vectors), evaluated as polynomials in ``(x, y, z)`` in the form written there (no
renormalisation, so off the unit sphere the values are those polynomials). The constants are
the closed forms (``1 / (2 sqrt(pi))``, ``sqrt(3) / (2 sqrt(pi))``, ...) correctly rounded to
float64; tiny-cuda-nn's literals (float32 in its code) and 3DGS's differ from them by at most
one float64 ulp::

    Y0  = 0.28209479177387814
    Y1  = -0.4886025119029199 y          Y2  = 0.4886025119029199 z
    Y3  = -0.4886025119029199 x
    Y4  = 1.0925484305920792 xy           Y5  = -1.0925484305920792 yz
    Y6  = 0.94617469575756 z^2 - 0.31539156525252
    Y7  = -1.0925484305920792 xz          Y8  = 0.5462742152960396 (x^2 - y^2)
    Y9  = 0.5900435899266435 y (-3x^2 + y^2)    Y10 = 2.8906114426405543 xyz
    Y11 = 0.4570457994644657 y (1 - 5z^2)       Y12 = 0.3731763325901154 z (5z^2 - 3)
    Y13 = 0.4570457994644657 x (1 - 5z^2)       Y14 = 1.4453057213202771 z (x^2 - y^2)
    Y15 = 0.5900435899266435 x (-x^2 + 3y^2)

``out[p, k]`` for ``k < degree^2``, computed in the array's type (float32 arithmetic for
float32, which is faster on the CPU than a float64 evaluation). The backward sums
``g_k dY_k/d(x, y, z)`` (the exact partial derivatives of the polynomials above) in that type.
"""

from typing import Any

import warp as wp

from .common import FLOAT_TYPES

_C0 = wp.constant(wp.float64(0.28209479177387814))
_C1 = wp.constant(wp.float64(0.4886025119029199))
_C2A = wp.constant(wp.float64(1.0925484305920792))
_C2B = wp.constant(wp.float64(0.94617469575756))
_C2C = wp.constant(wp.float64(0.31539156525252))
_C2D = wp.constant(wp.float64(0.5462742152960396))
_C3A = wp.constant(wp.float64(0.5900435899266435))
_C3B = wp.constant(wp.float64(2.8906114426405543))
_C3C = wp.constant(wp.float64(0.4570457994644657))
_C3D = wp.constant(wp.float64(0.3731763325901154))
_C3E = wp.constant(wp.float64(1.4453057213202771))


@wp.kernel(enable_backward=False)
def spherical_harmonics_encoding_fwd_kernel(
    ray_offset: int,
    dirs: wp.array(dtype=Any),
    degree: int,
    # outputs
    out: wp.array(dtype=Any),
):
    """Direction ``p``: ``dirs[3p : 3p+3]`` -> ``out[p d^2 : (p+1) d^2]``."""
    p = wp.tid() + ray_offset
    x = dirs[3 * p]
    y = dirs[3 * p + 1]
    z = dirs[3 * p + 2]
    o = p * degree * degree
    out[o] = dirs.dtype(_C0)
    if degree > 1:
        c1 = dirs.dtype(_C1)
        out[o + 1] = -c1 * y
        out[o + 2] = c1 * z
        out[o + 3] = -c1 * x
    if degree > 2:
        xy = x * y
        x2 = x * x
        y2 = y * y
        z2 = z * z
        c2a = dirs.dtype(_C2A)
        c2d = dirs.dtype(_C2D)
        out[o + 4] = c2a * xy
        out[o + 5] = -c2a * (y * z)
        out[o + 6] = dirs.dtype(_C2B) * z2 - dirs.dtype(_C2C)
        out[o + 7] = -c2a * (x * z)
        out[o + 8] = c2d * x2 - c2d * y2
        if degree > 3:
            c3a = dirs.dtype(_C3A)
            c3c = dirs.dtype(_C3C)
            one_5z2 = dirs.dtype(1.0) - dirs.dtype(5.0) * z2
            out[o + 9] = c3a * y * (dirs.dtype(-3.0) * x2 + y2)
            out[o + 10] = dirs.dtype(_C3B) * xy * z
            out[o + 11] = c3c * y * one_5z2
            out[o + 12] = dirs.dtype(_C3D) * z * (dirs.dtype(5.0) * z2 - dirs.dtype(3.0))
            out[o + 13] = c3c * x * one_5z2
            out[o + 14] = dirs.dtype(_C3E) * z * (x2 - y2)
            out[o + 15] = c3a * x * (-x2 + dirs.dtype(3.0) * y2)


@wp.kernel(enable_backward=False)
def spherical_harmonics_encoding_bwd_kernel(
    ray_offset: int,
    dirs: wp.array(dtype=Any),
    grad_out: wp.array(dtype=Any),
    degree: int,
    # outputs
    grad_dirs: wp.array(dtype=Any),
):
    """``grad_dirs[p] = sum_k grad_out[p, k] grad Y_k(dirs[p])``."""
    p = wp.tid() + ray_offset
    x = dirs[3 * p]
    y = dirs[3 * p + 1]
    z = dirs[3 * p + 2]
    o = p * degree * degree
    dx = dirs.dtype(0.0)
    dy = dirs.dtype(0.0)
    dz = dirs.dtype(0.0)
    if degree > 1:
        c1 = dirs.dtype(_C1)
        dy = -c1 * grad_out[o + 1]
        dz = c1 * grad_out[o + 2]
        dx = -c1 * grad_out[o + 3]
    if degree > 2:
        x2 = x * x
        y2 = y * y
        z2 = z * z
        g4 = grad_out[o + 4]
        g5 = grad_out[o + 5]
        g6 = grad_out[o + 6]
        g7 = grad_out[o + 7]
        g8 = grad_out[o + 8]
        c2a = dirs.dtype(_C2A)
        c2d2 = dirs.dtype(2.0) * dirs.dtype(_C2D)
        dx += c2a * (g4 * y - g7 * z) + c2d2 * g8 * x
        dy += c2a * (g4 * x - g5 * z) - c2d2 * g8 * y
        dz += dirs.dtype(2.0) * dirs.dtype(_C2B) * g6 * z - c2a * (g5 * y + g7 * x)
        if degree > 3:
            g9 = grad_out[o + 9]
            g10 = grad_out[o + 10]
            g11 = grad_out[o + 11]
            g12 = grad_out[o + 12]
            g13 = grad_out[o + 13]
            g14 = grad_out[o + 14]
            g15 = grad_out[o + 15]
            c3a = dirs.dtype(_C3A)
            c3b = dirs.dtype(_C3B)
            c3c = dirs.dtype(_C3C)
            c3e2 = dirs.dtype(2.0) * dirs.dtype(_C3E)
            three = dirs.dtype(3.0)
            one_5z2 = dirs.dtype(1.0) - dirs.dtype(5.0) * z2
            y2_x2 = y2 - x2
            dx += (c3a * (dirs.dtype(-6.0) * g9 * x * y + three * g15 * y2_x2) + c3b * g10 * y * z
                   + c3c * g13 * one_5z2 + c3e2 * g14 * x * z)
            dy += (c3a * (three * g9 * y2_x2 + dirs.dtype(6.0) * g15 * x * y) + c3b * g10 * x * z
                   + c3c * g11 * one_5z2 - c3e2 * g14 * y * z)
            dz += (c3b * g10 * x * y - dirs.dtype(10.0) * c3c * z * (g11 * y + g13 * x)
                   + dirs.dtype(_C3D) * g12 * (dirs.dtype(15.0) * z2 - three) + dirs.dtype(_C3E) * g14 * (x2 - y2))
    grad_dirs[3 * p] = dx
    grad_dirs[3 * p + 1] = dy
    grad_dirs[3 * p + 2] = dz


for _T in FLOAT_TYPES:
    _a = wp.array(dtype=_T)
    wp.overload(spherical_harmonics_encoding_fwd_kernel, {"dirs": _a, "out": _a})
    wp.overload(spherical_harmonics_encoding_bwd_kernel, {"dirs": _a, "grad_out": _a, "grad_dirs": _a})
