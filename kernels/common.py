"""Helpers shared by the kernels: sample layout and the numerics of one sample."""

from typing import Any

import warp as wp

FLOAT_TYPES = (wp.float32, wp.float64)


@wp.func
def ray_span(packed_info: wp.array2d(dtype=wp.int64), stride: int, ray: int, n: int):
    """Return ``(start, end)`` of ray ``ray``'s samples, clamped into ``[0, n]``."""
    start = int(0)
    end = int(0)
    if stride > 0:
        start = wp.min(ray * stride, n)
        end = wp.min(start + stride, n)
    else:
        n64 = wp.int64(n)
        s = wp.clamp(packed_info[ray, 0], wp.int64(0), n64)
        c = wp.clamp(packed_info[ray, 1], wp.int64(0), n64 - s)
        start = int(s)
        end = int(s + c)
    return start, end


@wp.func
def optical_depth(t_start: Any, t_end: Any, sigma: Any):
    """``tau = sigma * (t_end - t_start)``, defined as 0 for an empty interval.

    The convention ``0 * sigma = 0`` keeps ``sigma = inf`` on a zero-length interval finite.
    """
    delta = t_end - t_start
    tau = type(sigma)(0.0)
    if delta > type(sigma)(0.0):
        tau = sigma * delta
    return tau


# ``transmit(tau) -> (exp(-tau), 1 - exp(-tau))``, both to about 2 ulps with one transcendental.
# ``1 - exp(-tau)`` cancels for small tau, so below ln(2)/2 both come from the Taylor series of
# ``expm1(-tau)`` (truncation below 1/10 ulp: through tau^8 for float32, tau^13 for float64);
# above it ``1 - exp(-tau)`` loses nothing. Where ``exp(-tau)`` would be subnormal it is 0
# (subnormal arithmetic is ~100x slower on CPUs). One overload per float type.


@wp.func
def transmit(tau: wp.float32):
    if tau < wp.float32(0.34657359):
        x = -tau
        p = wp.float32(2.48015873015873e-05) * x + wp.float32(0.0001984126984126984)
        p = p * x + wp.float32(0.001388888888888889)
        p = p * x + wp.float32(0.008333333333333333)
        p = p * x + wp.float32(0.041666666666666664)
        p = p * x + wp.float32(0.16666666666666666)
        p = p * x + wp.float32(0.5)
        p = p * x + wp.float32(1.0)
        em1 = p * x
        return wp.float32(1.0) + em1, -em1
    if tau < wp.float32(87.33654):  # -log(smallest normal float32)
        u = wp.exp(-tau)
        return u, wp.float32(1.0) - u
    return wp.float32(0.0), wp.float32(1.0)


@wp.func
def transmit(tau: wp.float64):
    if tau < wp.float64(0.34657359027997264):
        x = -tau
        p = wp.float64(1.6059043836821613e-10) * x + wp.float64(2.08767569878681e-09)
        p = p * x + wp.float64(2.505210838544172e-08)
        p = p * x + wp.float64(2.755731922398589e-07)
        p = p * x + wp.float64(2.7557319223985893e-06)
        p = p * x + wp.float64(2.48015873015873e-05)
        p = p * x + wp.float64(0.0001984126984126984)
        p = p * x + wp.float64(0.001388888888888889)
        p = p * x + wp.float64(0.008333333333333333)
        p = p * x + wp.float64(0.041666666666666664)
        p = p * x + wp.float64(0.16666666666666666)
        p = p * x + wp.float64(0.5)
        p = p * x + wp.float64(1.0)
        em1 = p * x
        return wp.float64(1.0) + em1, -em1
    if tau < wp.float64(708.3964185322641):  # -log(smallest normal float64)
        u = wp.exp(-tau)
        return u, wp.float64(1.0) - u
    return wp.float64(0.0), wp.float64(1.0)


@wp.func
def flush(x: wp.float32):
    """``x`` with subnormal magnitudes replaced by 0 (keeps long scans off the slow path)."""
    if wp.abs(x) < wp.float32(1.1754943508222875e-38):
        return wp.float32(0.0)
    return x


@wp.func
def flush(x: wp.float64):
    if wp.abs(x) < wp.float64(2.2250738585072014e-308):
        return wp.float64(0.0)
    return x
