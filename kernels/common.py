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


@wp.func
def alpha_from_tau(tau: Any, u: Any):
    """``alpha = 1 - exp(-tau)`` to a few ulps, given ``u = exp(-tau)``.

    ``1 - u`` cancels for small ``tau``; below 0.1 a degree-11 Taylor series of
    ``-expm1(-tau)`` is used instead (truncation below 1e-17 relative).
    """
    one = type(tau)(1.0)
    a = one - u
    if tau < type(tau)(0.1):
        # Horner form of tau - tau^2/2! + tau^3/3! - ... + tau^11/11!
        p = one - tau * type(tau)(0.09090909090909091)
        p = one - tau * p * type(tau)(0.1)
        p = one - tau * p * type(tau)(0.1111111111111111)
        p = one - tau * p * type(tau)(0.125)
        p = one - tau * p * type(tau)(0.14285714285714285)
        p = one - tau * p * type(tau)(0.16666666666666666)
        p = one - tau * p * type(tau)(0.2)
        p = one - tau * p * type(tau)(0.25)
        p = one - tau * p * type(tau)(0.3333333333333333)
        p = one - tau * p * type(tau)(0.5)
        a = tau * p
    return a
