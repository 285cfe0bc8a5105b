"""Helpers shared by the kernels: sample layout and the numerics of one sample."""

from typing import Any

import warp as wp

FLOAT_TYPES = (wp.float32, wp.float64)


@wp.func
def ray_span(packed_info: wp.array2d(dtype=wp.int64), stride: int, ray: int, n: int):
    """Return ``(start, end)`` of ray ``ray``'s samples, clamped into ``[0, n]``.

    ``0 <= start <= end`` holds by construction (outer ``max``), so the compiler can drop
    Warp's negative-index wrap from array accesses at ``start + k``.
    """
    start = int(0)
    end = int(0)
    n0 = wp.max(n, 0)
    if stride > 0:
        start = wp.max(wp.min(ray * stride, n0), 0)
        end = wp.max(wp.min(start + stride, n0), start)
    else:
        n64 = wp.int64(n0)
        s = wp.clamp(packed_info[ray, 0], wp.int64(0), n64)
        c = wp.clamp(packed_info[ray, 1], wp.int64(0), n64 - s)
        start = wp.max(int(s), 0)
        end = wp.max(int(s + c), start)
    return start, end


@wp.func
def ray_span_flat(packed_info: wp.array(dtype=wp.int64), stride: int, ray: int, n: int):
    """:func:`ray_span` for ``packed_info`` flattened to ``[2 * n_rays]`` (row ``r`` at ``2r, 2r+1``).

    Kernels whose arrays are all 1-D get Warp's contiguous CPU specialization (array strides
    known at compile time); the flattened layout keeps ``packed_info`` 1-D. (A separate name:
    Warp does not tell overloads apart by array dimension.)
    """
    start = int(0)
    end = int(0)
    n0 = wp.max(n, 0)
    if stride > 0:
        start = wp.max(wp.min(ray * stride, n0), 0)
        end = wp.max(wp.min(start + stride, n0), start)
    else:
        n64 = wp.int64(n0)
        s = wp.clamp(packed_info[2 * ray], wp.int64(0), n64)
        c = wp.clamp(packed_info[2 * ray + 1], wp.int64(0), n64 - s)
        start = wp.max(int(s), 0)
        end = wp.max(int(s + c), start)
    return start, end


@wp.func
def optical_depth(t_start: Any, t_end: Any, sigma: Any):
    """``tau = sigma * (t_end - t_start)``, defined as 0 for an empty interval (a select, no branch).

    The convention ``0 * sigma = 0`` keeps ``sigma = inf`` on a zero-length interval finite.
    """
    delta = t_end - t_start
    zero = type(sigma)(0.0)
    return wp.where(delta > zero, sigma * delta, zero)


# ``transmit(tau) -> (exp(-tau), 1 - exp(-tau))``, both to about 1 ulp, branch-free and without
# a libm call (``wp.exp`` is a scalar call on the CPU; plain arithmetic in a one-thread-per-sample
# kernel vectorises). With ``x = -tau``:
#
#   n = round(x / ln 2),  r = x - n ln 2 in [-ln2/2, ln2/2]   (Cody-Waite: ln 2 in two parts,
#                                                               ``n * LN2_HI`` exact)
#   e = expm1(r) = r + r^2 Q(r)                               (polynomial, no cancellation)
#   exp(-tau) = 2^n (1 + e),   1 - exp(-tau) = -e if n == 0 else 1 - exp(-tau)
#
# so ``alpha = 1 - exp(-tau)`` keeps its relative accuracy for tiny tau (n == 0 for
# tau <= ln2/2: alpha = -expm1(-tau) exactly as the series gives it), and for n <= -1 the
# subtraction ``1 - 2^n (1 + e)`` >= 0.29 loses nothing. ``2^n`` is built exactly from integer
# shifts and squarings (Warp has no ldexp/bit casts). Where ``exp(-tau)`` would be subnormal
# (tau >= -log of the smallest normal float) it is 0 and alpha is 1 (subnormal arithmetic
# is slow on CPUs; those lanes compute exp(0) and are replaced); tau = inf or NaN
# gives (0, 1). float32: Q of degree 4, a minimax fit
# (relative error of expm1 1.3e-8 on the interval; measured max 1.4e-7 relative on alpha,
# 1 ulp on exp(-tau), over 2.2M tau in [0, 100]); float64: the Taylor series of Q through
# r^11 (truncation 1.2e-17; measured 1.5e-16 on alpha, 2e-16 on exp(-tau)).


@wp.func
def pow2_neg(m: int, one: wp.float32):
    """``2^-m`` exactly for ``0 <= m < 128``: ``2^-(m & 15)`` from an integer shift, then
    ``2^-16(m >> 4)`` as ``(2^-(m >> 4))^16`` by four squarings (every step a normal float)."""
    lo = wp.float32(1 << (16 - (m & 15))) * wp.float32(1.52587890625e-05)
    hi = wp.float32(1 << (7 - (m >> 4))) * wp.float32(0.0078125)
    hi = hi * hi
    hi = hi * hi
    hi = hi * hi
    hi = hi * hi
    return lo * hi


@wp.func
def pow2_neg(m: int, one: wp.float64):
    """``2^-m`` exactly for ``0 <= m < 1024`` (float64): ``2^-(m & 31)`` from an integer shift,
    then ``2^-32(m >> 5)`` as ``(2^-(m >> 5))^32`` by five squarings (>= 2^-992, normal)."""
    lo = wp.float64(wp.int64(1) << wp.int64(32 - (m & 31))) * wp.float64(2.3283064365386963e-10)
    hi = wp.float64(wp.int64(1) << wp.int64(31 - (m >> 5))) * wp.float64(4.656612873077393e-10)
    hi = hi * hi
    hi = hi * hi
    hi = hi * hi
    hi = hi * hi
    hi = hi * hi
    return lo * hi


@wp.func
def transmit(tau: wp.float32):
    one = wp.float32(1.0)
    normal = tau < wp.float32(87.33654)  # -log(smallest normal float32); False for NaN
    x = wp.where(normal, -tau, wp.float32(0.0))  # the other lanes compute exp(0): no subnormals, int(n) defined
    fn = wp.floor(x * wp.float32(1.4426950408889634) + wp.float32(0.5))
    r = (x - fn * wp.float32(0.693359375)) - fn * wp.float32(-2.12194440e-4)
    q = wp.float32(0.0013882516552705295) * r + wp.float32(0.00836654738353838)
    q = q * r + wp.float32(0.04166720071867519)
    q = q * r + wp.float32(0.16666543422372238)
    q = q * r + wp.float32(0.4999999814957794)
    em1 = r + (r * r) * q
    m = -int(fn)
    u = (one + em1) * pow2_neg(m, one)
    alpha = wp.where(m == 0, -em1, one - u)
    return wp.where(normal, u, wp.float32(0.0)), wp.where(normal, alpha, one)


@wp.func
def transmit(tau: wp.float64):
    one = wp.float64(1.0)
    normal = tau < wp.float64(708.3964185322641)  # -log(smallest normal float64); False for NaN
    x = wp.where(normal, -tau, wp.float64(0.0))
    fn = wp.floor(x * wp.float64(1.4426950408889634) + wp.float64(0.5))
    r = (x - fn * wp.float64(0.6931471803691238)) - fn * wp.float64(1.9082149292705877e-10)
    q = wp.float64(1.6059043836821613e-10) * r + wp.float64(2.08767569878681e-09)
    q = q * r + wp.float64(2.505210838544172e-08)
    q = q * r + wp.float64(2.755731922398589e-07)
    q = q * r + wp.float64(2.7557319223985893e-06)
    q = q * r + wp.float64(2.48015873015873e-05)
    q = q * r + wp.float64(0.0001984126984126984)
    q = q * r + wp.float64(0.001388888888888889)
    q = q * r + wp.float64(0.008333333333333333)
    q = q * r + wp.float64(0.041666666666666664)
    q = q * r + wp.float64(0.16666666666666666)
    q = q * r + wp.float64(0.5)
    em1 = r + (r * r) * q
    m = -int(fn)
    u = (one + em1) * pow2_neg(m, one)
    alpha = wp.where(m == 0, -em1, one - u)
    return wp.where(normal, u, wp.float64(0.0)), wp.where(normal, alpha, one)


@wp.func
def smallest_normal(x: wp.float32):
    """The smallest normal float of ``x``'s type (transmittance below it counts as 0)."""
    return wp.float32(1.1754943508222875e-38)


@wp.func
def smallest_normal(x: wp.float64):
    return wp.float64(2.2250738585072014e-308)


@wp.func
def flush(x: Any):
    """``x`` with subnormal magnitudes replaced by 0 (a select; keeps long scans off the slow path)."""
    return wp.where(wp.abs(x) < smallest_normal(x), type(x)(0.0), x)


@wp.func
def upper_bound(x: wp.array(dtype=Any), lo_in: int, hi_in: int, v: Any):
    """First ``i`` in ``[lo, hi)`` with ``x[i] > v`` (``hi`` if none; NaN ``v`` gives ``hi``),
    by nerfacc's (and torch's) bisection."""
    lo = lo_in
    hi = hi_in
    while lo < hi:
        mid = lo + (hi - lo) // 2
        up = x[mid] > v
        hi = wp.where(up, mid, hi)
        lo = wp.where(up, lo, mid + 1)
    return lo


@wp.func
def lower_bound(x: wp.array(dtype=Any), lo_in: int, hi_in: int, v: Any):
    """First ``i`` in ``[lo, hi)`` with ``x[i] >= v`` (``hi`` if none; NaN ``v`` gives ``hi``),
    by the same bisection as :func:`upper_bound`."""
    lo = lo_in
    hi = hi_in
    while lo < hi:
        mid = lo + (hi - lo) // 2
        up = x[mid] >= v
        hi = wp.where(up, mid, hi)
        lo = wp.where(up, lo, mid + 1)
    return lo
