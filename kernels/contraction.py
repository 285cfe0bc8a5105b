"""Scene contraction (Mip-NeRF 360; nerfstudio's ``SceneContraction``), forward and backward
(element-wise: one thread per point).

With ``n = |x|`` (the L-inf norm ``max_k |x_k|`` when ``inf_norm`` is 1, the L2 norm
otherwise)::

    contract(x) = x                              n < 1
                  (2 - 1/n) x / n                n >= 1

computed branch-free with ``c = max(n, 1)``, ``r = 1/c``, ``u = x / c``:
``contract(x) = (2 - r) u`` (``c = 1`` inside the unit ball gives ``x`` exactly).

The Jacobian is ``J = r (2 - r) I - 2 r (1 - r) u g^T`` with ``g`` the gradient of the norm
(``u`` for L2, ``sign(x_k) e_k`` for L-inf), ``J = I`` inside the ball, and ``J`` is
continuous across ``n = 1`` (``d/dn [(2 - 1/n)/n] = 0`` there). The backward kernel returns
``J^T gy = r (2 - r) gy - 2 r (1 - r) (u . gy) g``. Where several coordinates tie for the
L-inf norm, ``g`` is the mean of their one-sided gradients, ``sum_{k in T} sign(x_k) e_k / |T|``
(torch's subgradient of ``amax`` / ``vector_norm(ord=inf)``).

Overflow and infinities: the L2 norm of a finite point whose squared norm overflows is
rescaled by ``m = max_k |x_k|`` (``n = m |x / m|``). A point with an infinite coordinate goes
to the boundary: ``2 v / |v|`` with ``v_k = sign(x_k)`` on the infinite coordinates and 0
elsewhere (the limit along the ray to it), and its gradient is 0 (the limit of ``J``).
"""

from typing import Any

import warp as wp

from .common import FLOAT_TYPES


@wp.func
def largest_finite(x: wp.float32):
    """The largest finite float of ``x``'s type."""
    return wp.float32(3.4028234663852886e38)


@wp.func
def largest_finite(x: wp.float64):
    return wp.float64(1.7976931348623157e308)


@wp.func
def is_inf(x: Any):
    """``wp.isinf(x)`` (``+-inf``; False for NaN, which compares false, and finite values) as an
    inlined comparison: ``wp.isinf`` compiles to an out-of-line call on the CPU, which keeps
    the element-wise kernels from being vectorised."""
    return wp.abs(x) > largest_finite(x)


@wp.func
def contraction_frame(x0: Any, x1: Any, x2: Any, m: Any, inf_norm: int):
    """``(r, u0, u1, u2)`` of a point with finite coordinates and ``m = max_k |x_k|``:
    ``r = 1 / max(n, 1)`` and ``u = x r`` (``n`` its L-inf or L2 norm). An L2 norm whose square
    overflows is computed from ``w = x / m`` (``n = m |w|``, ``u = w / |w|``, ``r = (1/|w|) / m``),
    so neither ``r`` nor ``u`` goes through an infinite ``n``."""
    one = type(x0)(1.0)
    n = m
    if inf_norm == 0:
        n = wp.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    c = wp.max(n, one)
    r = one / c
    u0 = x0 / c
    u1 = x1 / c
    u2 = x2 / c
    if is_inf(n):
        w0 = x0 / m
        w1 = x1 / m
        w2 = x2 / m
        t = wp.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        r = (one / t) / m
        u0 = w0 / t
        u1 = w1 / t
        u2 = w2 / t
    return r, u0, u1, u2


@wp.func
def infinite_direction(x: Any):
    """``sign(x)`` where ``x`` is infinite, else 0."""
    return wp.where(is_inf(x), wp.sign(x), type(x)(0.0))


@wp.kernel(enable_backward=False)
def contract_fwd_kernel(
    x: wp.array(dtype=Any),
    inf_norm: int,
    # outputs
    out: wp.array(dtype=Any),
):
    """Point ``i``: ``out[i] = contract(x[i])`` (module docstring)."""
    i = wp.tid()
    p = x[i]
    x0 = p[0]
    x1 = p[1]
    x2 = p[2]
    m = wp.max(wp.abs(x0), wp.max(wp.abs(x1), wp.abs(x2)))
    if is_inf(m):
        v0 = infinite_direction(x0)
        v1 = infinite_direction(x1)
        v2 = infinite_direction(x2)
        k = type(x0)(2.0)
        if inf_norm == 0:
            k = k / wp.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        out[i] = out.dtype(k * v0, k * v1, k * v2)
    else:
        r, u0, u1, u2 = contraction_frame(x0, x1, x2, m, inf_norm)
        a = type(x0)(2.0) - r
        out[i] = out.dtype(a * u0, a * u1, a * u2)


@wp.kernel(enable_backward=False)
def contract_bwd_kernel(
    x: wp.array(dtype=Any),
    grad_out: wp.array(dtype=Any),
    inf_norm: int,
    # outputs
    grad_x: wp.array(dtype=Any),
):
    """Point ``i``: ``grad_x[i] = J(x[i])^T grad_out[i]`` (module docstring)."""
    i = wp.tid()
    p = x[i]
    gy = grad_out[i]
    x0 = p[0]
    x1 = p[1]
    x2 = p[2]
    g0 = gy[0]
    g1 = gy[1]
    g2 = gy[2]
    zero = type(x0)(0.0)
    one = type(x0)(1.0)
    m = wp.max(wp.abs(x0), wp.max(wp.abs(x1), wp.abs(x2)))
    if is_inf(m):
        grad_x[i] = grad_x.dtype(zero, zero, zero)
    else:
        r, u0, u1, u2 = contraction_frame(x0, x1, x2, m, inf_norm)
        # the norm's gradient (times |T| for L-inf ties, divided out below)
        d0 = u0
        d1 = u1
        d2 = u2
        if inf_norm != 0:
            d0 = wp.where(wp.abs(x0) == m, wp.sign(x0), zero)
            d1 = wp.where(wp.abs(x1) == m, wp.sign(x1), zero)
            d2 = wp.where(wp.abs(x2) == m, wp.sign(x2), zero)
            ties = d0 * d0 + d1 * d1 + d2 * d2
            d0 = d0 / ties
            d1 = d1 / ties
            d2 = d2 / ties
        a = r * (type(x0)(2.0) - r)
        b = type(x0)(2.0) * r * (one - r) * (u0 * g0 + u1 * g1 + u2 * g2)
        grad_x[i] = grad_x.dtype(a * g0 - b * d0, a * g1 - b * d1, a * g2 - b * d2)


for _T in FLOAT_TYPES:
    _v3 = wp.array(dtype=wp.types.vector(3, _T))
    wp.overload(contract_fwd_kernel, {"x": _v3, "out": _v3})
    wp.overload(contract_bwd_kernel, {"x": _v3, "grad_out": _v3, "grad_x": _v3})
