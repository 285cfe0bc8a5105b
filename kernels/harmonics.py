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

``out[p, k]`` for ``k < degree^2``. Everything is computed in float64 and rounded once. The
backward sums ``g_k dY_k/d(x, y, z)`` (the exact partial derivatives of the polynomials above)
in float64.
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
    x = wp.float64(dirs[3 * p])
    y = wp.float64(dirs[3 * p + 1])
    z = wp.float64(dirs[3 * p + 2])
    o = p * degree * degree
    out[o] = dirs.dtype(_C0)
    if degree > 1:
        out[o + 1] = dirs.dtype(-_C1 * y)
        out[o + 2] = dirs.dtype(_C1 * z)
        out[o + 3] = dirs.dtype(-_C1 * x)
    if degree > 2:
        xy = x * y
        yz = y * z
        xz = x * z
        x2 = x * x
        y2 = y * y
        z2 = z * z
        out[o + 4] = dirs.dtype(_C2A * xy)
        out[o + 5] = dirs.dtype(-_C2A * yz)
        out[o + 6] = dirs.dtype(_C2B * z2 - _C2C)
        out[o + 7] = dirs.dtype(-_C2A * xz)
        out[o + 8] = dirs.dtype(_C2D * x2 - _C2D * y2)
        if degree > 3:
            out[o + 9] = dirs.dtype(_C3A * y * (wp.float64(-3.0) * x2 + y2))
            out[o + 10] = dirs.dtype(_C3B * xy * z)
            out[o + 11] = dirs.dtype(_C3C * y * (wp.float64(1.0) - wp.float64(5.0) * z2))
            out[o + 12] = dirs.dtype(_C3D * z * (wp.float64(5.0) * z2 - wp.float64(3.0)))
            out[o + 13] = dirs.dtype(_C3C * x * (wp.float64(1.0) - wp.float64(5.0) * z2))
            out[o + 14] = dirs.dtype(_C3E * z * (x2 - y2))
            out[o + 15] = dirs.dtype(_C3A * x * (-x2 + wp.float64(3.0) * y2))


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
    x = wp.float64(dirs[3 * p])
    y = wp.float64(dirs[3 * p + 1])
    z = wp.float64(dirs[3 * p + 2])
    o = p * degree * degree
    dx = wp.float64(0.0)
    dy = wp.float64(0.0)
    dz = wp.float64(0.0)
    if degree > 1:
        dy -= _C1 * wp.float64(grad_out[o + 1])
        dz += _C1 * wp.float64(grad_out[o + 2])
        dx -= _C1 * wp.float64(grad_out[o + 3])
    if degree > 2:
        x2 = x * x
        y2 = y * y
        z2 = z * z
        g4 = wp.float64(grad_out[o + 4])
        g5 = wp.float64(grad_out[o + 5])
        g6 = wp.float64(grad_out[o + 6])
        g7 = wp.float64(grad_out[o + 7])
        g8 = wp.float64(grad_out[o + 8])
        dx += _C2A * (g4 * y - g7 * z) + wp.float64(2.0) * _C2D * g8 * x
        dy += _C2A * (g4 * x - g5 * z) - wp.float64(2.0) * _C2D * g8 * y
        dz += -_C2A * (g5 * y + g7 * x) + wp.float64(2.0) * _C2B * g6 * z
        if degree > 3:
            g9 = wp.float64(grad_out[o + 9])
            g10 = wp.float64(grad_out[o + 10])
            g11 = wp.float64(grad_out[o + 11])
            g12 = wp.float64(grad_out[o + 12])
            g13 = wp.float64(grad_out[o + 13])
            g14 = wp.float64(grad_out[o + 14])
            g15 = wp.float64(grad_out[o + 15])
            three = wp.float64(3.0)
            one_5z2 = wp.float64(1.0) - wp.float64(5.0) * z2
            dx += (_C3A * (g9 * wp.float64(-6.0) * x * y + g15 * three * (y2 - x2)) + _C3B * g10 * y * z
                   + _C3C * g13 * one_5z2 + wp.float64(2.0) * _C3E * g14 * x * z)
            dy += (_C3A * (g9 * three * (y2 - x2) + g15 * wp.float64(6.0) * x * y) + _C3B * g10 * x * z
                   + _C3C * g11 * one_5z2 - wp.float64(2.0) * _C3E * g14 * y * z)
            dz += (_C3B * g10 * x * y - wp.float64(10.0) * _C3C * z * (g11 * y + g13 * x)
                   + _C3D * g12 * (wp.float64(15.0) * z2 - three) + _C3E * g14 * (x2 - y2))
    grad_dirs[3 * p] = dirs.dtype(dx)
    grad_dirs[3 * p + 1] = dirs.dtype(dy)
    grad_dirs[3 * p + 2] = dirs.dtype(dz)


for _T in FLOAT_TYPES:
    _a = wp.array(dtype=_T)
    wp.overload(spherical_harmonics_encoding_fwd_kernel, {"dirs": _a, "out": _a})
    wp.overload(spherical_harmonics_encoding_bwd_kernel, {"dirs": _a, "grad_out": _a, "grad_dirs": _a})
