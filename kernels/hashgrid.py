"""Multiresolution hash-grid encoding kernels (Instant-NGP, Müller et al. 2022), forward and backward.

Definition (the paper's, no half-cell offset). For a point ``x`` in ``[0, 1]^3`` (clamped into
it first) and level ``l`` of resolution ``N_l`` (an int, computed on the host)::

    p = x N_l,   i0 = min(floor(p), N_l - 1),   f = p - i0          (per axis)
    corner c = (dx, dy, dz) in {0,1}^3, index c = dx + 2 dy + 4 dz, vertex i0 + d
    weight   w_c = prod_axes (f if d == 1 else 1 - f)
    row      dense  (N_l + 1)^3 <= T:  vx + vy (N_l + 1) + vz (N_l + 1)^2
             hashed otherwise:         (vx * 1  xor  vy * 2654435761  xor  vz * 805459861) mod T
                                       (uint32 products; T is a power of two, so mod T = and (T - 1))
    out[p, l F + f] = sum_c w_c table[l, row_c, f]

Numerics: ``p`` and ``f`` are computed in float64 (exact for float32 inputs: ``x N_l`` has at
most 24 + 31 significant bits... and is exact whenever ``N_l < 2^29``), the eight weights are
rounded once to the table's type, and the sums run in the table's type.

Layout: ``x`` flat ``[N * 3]``, ``table`` flat ``[L * T * F]`` (row-major ``[L, T, F]``),
``out`` and ``grad_out`` flat ``[N * L * F]`` (row-major ``[N, L, F]``), ``resolutions``
``int32 [L]``.

Kernels (all bounds-safe for any finite or non-finite ``x``: NaN coordinates index cell 0 and
give NaN weights):

* ``hash_grid_encoding_fwd_kernel``: one thread per (level, point), level-major (thread
  ``t = l N + p``), so a chunk of consecutive threads works on one level's table at a time.
* ``hash_grid_encoding_bwd_table_kernel``: one thread per level. It zeroes its level of
  ``grad_table`` and scatters every point's eight contributions in point order: each row's
  sum has one order, ``(p, c)`` ascending, whatever the number of threads.
* ``hash_grid_encoding_bwd_table_atomic_kernel``: one thread per (level, point) with
  ``wp.atomic_add`` (CUDA; the summation order is the scheduler's).
* ``hash_grid_encoding_bwd_keys_kernel`` + ``hash_grid_encoding_bwd_segments_kernel``: the
  deterministic scatter for CUDA. The first writes the key ``l T + row`` of every
  contribution ``m = (l N + p) 8 + c``; after a stable sort of the keys, the second runs
  one thread per sorted position and the first position of each key sums that key's
  contributions in sorted order, which is ``(p, c)`` ascending again (the sort is stable).
* ``hash_grid_encoding_bwd_x_kernel``: one thread per point, the gradient with respect to
  ``x``: ``N_l`` times the derivative of the trilinear interpolant, summed over levels and
  features in float64; zero on an axis whose coordinate was clamped (outside ``[0, 1]``).
"""

from typing import Any

import warp as wp

from .common import FLOAT_TYPES

_PRIME_Y = wp.constant(wp.uint32(2654435761))
_PRIME_Z = wp.constant(wp.uint32(805459861))


@wp.func
def grid_axis(v: Any, res: int):
    """``(i0, f)`` of one coordinate at resolution ``res``: ``v`` clamped to ``[0, 1]``,
    ``p = v res`` in float64, ``i0 = min(floor(p), res - 1)`` (NaN: ``i0 = 0``), ``f = p - i0``."""
    a = wp.float64(v)
    a = wp.where(a > wp.float64(1.0), wp.float64(1.0), a)
    a = wp.where(a < wp.float64(0.0), wp.float64(0.0), a)  # NaN passes both: p, f are NaN
    p = a * wp.float64(res)
    safe = wp.where(p >= wp.float64(0.0), p, wp.float64(0.0))  # NaN -> 0 for the index only
    i0 = wp.min(int(wp.floor(safe)), res - 1)
    return i0, p - wp.float64(i0)


@wp.func
def grid_inside(v: Any):
    """1.0 where the coordinate was not clamped (``0 <= v <= 1``), else 0.0 (float64)."""
    a = wp.float64(v)
    return wp.where(a >= wp.float64(0.0) and a <= wp.float64(1.0), wp.float64(1.0), wp.float64(0.0))


@wp.func
def grid_is_dense(res: int, table_size: int):
    """``(res + 1)^3 <= table_size`` without overflow."""
    side = wp.min(wp.int64(res) + wp.int64(1), wp.int64(4096))
    return side * side * side <= wp.int64(table_size)


@wp.func
def grid_rows(ix: int, iy: int, iz: int, res: int, table_size: int):
    """Rows of the eight corners ``c = dx + 2 dy + 4 dz`` of the cell at ``(ix, iy, iz)``."""
    r0 = int(0)
    r1 = int(0)
    r2 = int(0)
    r3 = int(0)
    r4 = int(0)
    r5 = int(0)
    r6 = int(0)
    r7 = int(0)
    if grid_is_dense(res, table_size):
        s = res + 1
        y0 = iy * s
        y1 = y0 + s
        z0 = iz * s * s
        z1 = z0 + s * s
        r0 = ix + y0 + z0
        r1 = r0 + 1
        r2 = ix + y1 + z0
        r3 = r2 + 1
        r4 = ix + y0 + z1
        r5 = r4 + 1
        r6 = ix + y1 + z1
        r7 = r6 + 1
    else:
        mask = wp.uint32(table_size - 1)
        hx0 = wp.uint32(ix)
        hx1 = wp.uint32(ix + 1)
        hy0 = wp.uint32(iy) * _PRIME_Y
        hy1 = wp.uint32(iy + 1) * _PRIME_Y
        hz0 = wp.uint32(iz) * _PRIME_Z
        hz1 = wp.uint32(iz + 1) * _PRIME_Z
        r0 = int((hx0 ^ hy0 ^ hz0) & mask)
        r1 = int((hx1 ^ hy0 ^ hz0) & mask)
        r2 = int((hx0 ^ hy1 ^ hz0) & mask)
        r3 = int((hx1 ^ hy1 ^ hz0) & mask)
        r4 = int((hx0 ^ hy0 ^ hz1) & mask)
        r5 = int((hx1 ^ hy0 ^ hz1) & mask)
        r6 = int((hx0 ^ hy1 ^ hz1) & mask)
        r7 = int((hx1 ^ hy1 ^ hz1) & mask)
    return r0, r1, r2, r3, r4, r5, r6, r7


@wp.func
def grid_row(ix: int, iy: int, iz: int, c: int, res: int, table_size: int):
    """Row of corner ``c`` alone (the same formula as :func:`grid_rows`)."""
    vx = ix + (c & 1)
    vy = iy + ((c >> 1) & 1)
    vz = iz + ((c >> 2) & 1)
    row = int(0)
    if grid_is_dense(res, table_size):
        s = res + 1
        row = vx + vy * s + vz * s * s
    else:
        mask = wp.uint32(table_size - 1)
        row = int((wp.uint32(vx) ^ (wp.uint32(vy) * _PRIME_Y) ^ (wp.uint32(vz) * _PRIME_Z)) & mask)
    return row


@wp.func
def grid_weight(fx: wp.float64, fy: wp.float64, fz: wp.float64, c: int):
    """Trilinear weight of corner ``c`` (float64), the product in the order x, y, z."""
    wx = wp.where((c & 1) == 1, fx, wp.float64(1.0) - fx)
    wy = wp.where(((c >> 1) & 1) == 1, fy, wp.float64(1.0) - fy)
    wz = wp.where(((c >> 2) & 1) == 1, fz, wp.float64(1.0) - fz)
    return wx * wy * wz


# ------------------------------------------------------------------------------- forward


@wp.kernel(enable_backward=False)
def hash_grid_encoding_fwd_kernel(
    ray_offset: int,
    x: wp.array(dtype=Any),
    table: wp.array(dtype=Any),
    resolutions: wp.array(dtype=wp.int32),
    n_points: int,
    n_levels: int,
    table_size: int,
    n_features: int,
    # outputs
    out: wp.array(dtype=Any),
):
    """Thread ``t = l N + p``: ``out[p, l F : (l+1) F]``."""
    t = wp.tid() + ray_offset
    l = t / n_points
    p = t - l * n_points
    res = int(resolutions[l])
    ix, fx = grid_axis(x[3 * p], res)
    iy, fy = grid_axis(x[3 * p + 1], res)
    iz, fz = grid_axis(x[3 * p + 2], res)
    r0, r1, r2, r3, r4, r5, r6, r7 = grid_rows(ix, iy, iz, res, table_size)
    one = wp.float64(1.0)
    gx = one - fx
    gy = one - fy
    gz = one - fz
    w0 = x.dtype(gx * gy * gz)
    w1 = x.dtype(fx * gy * gz)
    w2 = x.dtype(gx * fy * gz)
    w3 = x.dtype(fx * fy * gz)
    w4 = x.dtype(gx * gy * fz)
    w5 = x.dtype(fx * gy * fz)
    w6 = x.dtype(gx * fy * fz)
    w7 = x.dtype(fx * fy * fz)
    base = l * table_size * n_features
    col = (p * n_levels + l) * n_features
    for f in range(n_features):
        acc = w0 * table[base + r0 * n_features + f]
        acc += w1 * table[base + r1 * n_features + f]
        acc += w2 * table[base + r2 * n_features + f]
        acc += w3 * table[base + r3 * n_features + f]
        acc += w4 * table[base + r4 * n_features + f]
        acc += w5 * table[base + r5 * n_features + f]
        acc += w6 * table[base + r6 * n_features + f]
        acc += w7 * table[base + r7 * n_features + f]
        out[col + f] = acc


# ------------------------------------------------------------------------------ backward


@wp.kernel(enable_backward=False)
def hash_grid_encoding_bwd_table_kernel(
    ray_offset: int,
    x: wp.array(dtype=Any),
    grad_out: wp.array(dtype=Any),
    resolutions: wp.array(dtype=wp.int32),
    n_points: int,
    n_levels: int,
    table_size: int,
    n_features: int,
    # outputs
    grad_table: wp.array(dtype=Any),
):
    """Thread ``l`` owns ``grad_table[l]``: zeroes it, then adds ``w_c g[p, l, f]`` into row
    ``row_c`` for ``p = 0 .. N-1``, ``c = 0 .. 7`` in that order."""
    l = wp.tid() + ray_offset
    res = int(resolutions[l])
    base = l * table_size * n_features
    for i in range(table_size * n_features):
        grad_table[base + i] = grad_table.dtype(0.0)
    one = wp.float64(1.0)
    for p in range(n_points):
        ix, fx = grid_axis(x[3 * p], res)
        iy, fy = grid_axis(x[3 * p + 1], res)
        iz, fz = grid_axis(x[3 * p + 2], res)
        r0, r1, r2, r3, r4, r5, r6, r7 = grid_rows(ix, iy, iz, res, table_size)
        gx = one - fx
        gy = one - fy
        gz = one - fz
        w0 = x.dtype(gx * gy * gz)
        w1 = x.dtype(fx * gy * gz)
        w2 = x.dtype(gx * fy * gz)
        w3 = x.dtype(fx * fy * gz)
        w4 = x.dtype(gx * gy * fz)
        w5 = x.dtype(fx * gy * fz)
        w6 = x.dtype(gx * fy * fz)
        w7 = x.dtype(fx * fy * fz)
        col = (p * n_levels + l) * n_features
        for f in range(n_features):
            g = grad_out[col + f]
            i0 = base + r0 * n_features + f
            grad_table[i0] = grad_table[i0] + w0 * g
            i1 = base + r1 * n_features + f
            grad_table[i1] = grad_table[i1] + w1 * g
            i2 = base + r2 * n_features + f
            grad_table[i2] = grad_table[i2] + w2 * g
            i3 = base + r3 * n_features + f
            grad_table[i3] = grad_table[i3] + w3 * g
            i4 = base + r4 * n_features + f
            grad_table[i4] = grad_table[i4] + w4 * g
            i5 = base + r5 * n_features + f
            grad_table[i5] = grad_table[i5] + w5 * g
            i6 = base + r6 * n_features + f
            grad_table[i6] = grad_table[i6] + w6 * g
            i7 = base + r7 * n_features + f
            grad_table[i7] = grad_table[i7] + w7 * g


@wp.kernel(enable_backward=False)
def hash_grid_encoding_bwd_table_atomic_kernel(
    ray_offset: int,
    x: wp.array(dtype=Any),
    grad_out: wp.array(dtype=Any),
    resolutions: wp.array(dtype=wp.int32),
    n_points: int,
    n_levels: int,
    table_size: int,
    n_features: int,
    # outputs
    grad_table: wp.array(dtype=Any),
):
    """Thread ``t = l N + p`` atomically adds its eight contributions into ``grad_table``
    (which must start at zero). Launched on one CPU thread, the order is ``(p, c)`` per row."""
    t = wp.tid() + ray_offset
    l = t / n_points
    p = t - l * n_points
    res = int(resolutions[l])
    ix, fx = grid_axis(x[3 * p], res)
    iy, fy = grid_axis(x[3 * p + 1], res)
    iz, fz = grid_axis(x[3 * p + 2], res)
    r0, r1, r2, r3, r4, r5, r6, r7 = grid_rows(ix, iy, iz, res, table_size)
    one = wp.float64(1.0)
    gx = one - fx
    gy = one - fy
    gz = one - fz
    w0 = x.dtype(gx * gy * gz)
    w1 = x.dtype(fx * gy * gz)
    w2 = x.dtype(gx * fy * gz)
    w3 = x.dtype(fx * fy * gz)
    w4 = x.dtype(gx * gy * fz)
    w5 = x.dtype(fx * gy * fz)
    w6 = x.dtype(gx * fy * fz)
    w7 = x.dtype(fx * fy * fz)
    base = l * table_size * n_features
    col = (p * n_levels + l) * n_features
    for f in range(n_features):
        g = grad_out[col + f]
        wp.atomic_add(grad_table, base + r0 * n_features + f, w0 * g)
        wp.atomic_add(grad_table, base + r1 * n_features + f, w1 * g)
        wp.atomic_add(grad_table, base + r2 * n_features + f, w2 * g)
        wp.atomic_add(grad_table, base + r3 * n_features + f, w3 * g)
        wp.atomic_add(grad_table, base + r4 * n_features + f, w4 * g)
        wp.atomic_add(grad_table, base + r5 * n_features + f, w5 * g)
        wp.atomic_add(grad_table, base + r6 * n_features + f, w6 * g)
        wp.atomic_add(grad_table, base + r7 * n_features + f, w7 * g)


@wp.kernel(enable_backward=False)
def hash_grid_encoding_bwd_keys_kernel(
    ray_offset: int,
    x: wp.array(dtype=Any),
    resolutions: wp.array(dtype=wp.int32),
    n_points: int,
    table_size: int,
    # outputs
    keys: wp.array(dtype=wp.int32),
):
    """Thread ``t = l N + p``: ``keys[8 t + c] = l T + row_c``."""
    t = wp.tid() + ray_offset
    l = t / n_points
    p = t - l * n_points
    res = int(resolutions[l])
    ix, fx = grid_axis(x[3 * p], res)
    iy, fy = grid_axis(x[3 * p + 1], res)
    iz, fz = grid_axis(x[3 * p + 2], res)
    r0, r1, r2, r3, r4, r5, r6, r7 = grid_rows(ix, iy, iz, res, table_size)
    base = l * table_size
    keys[8 * t] = base + r0
    keys[8 * t + 1] = base + r1
    keys[8 * t + 2] = base + r2
    keys[8 * t + 3] = base + r3
    keys[8 * t + 4] = base + r4
    keys[8 * t + 5] = base + r5
    keys[8 * t + 6] = base + r6
    keys[8 * t + 7] = base + r7


@wp.kernel(enable_backward=False)
def hash_grid_encoding_bwd_segments_kernel(
    ray_offset: int,
    x: wp.array(dtype=Any),
    grad_out: wp.array(dtype=Any),
    resolutions: wp.array(dtype=wp.int32),
    sorted_keys: wp.array(dtype=wp.int32),
    order: wp.array(dtype=wp.int64),
    n_points: int,
    n_levels: int,
    table_size: int,
    n_features: int,
    # outputs
    grad_table: wp.array(dtype=Any),
):
    """Thread ``i`` (a sorted position): if it starts a run of equal keys, it sums the run's
    contributions ``m = order[j]`` in sorted order into its row of ``grad_table`` (which
    must start at zero; rows without contributions stay zero)."""
    i = wp.tid() + ray_offset
    n = sorted_keys.shape[0]
    key = sorted_keys[i]
    if i > 0:
        if sorted_keys[i - 1] == key:
            return
    j = i
    while j < n:
        if sorted_keys[j] != key:
            break
        m = int(order[j])
        t = m / 8
        c = m - 8 * t
        l = t / n_points
        p = t - l * n_points
        res = int(resolutions[l])
        ix, fx = grid_axis(x[3 * p], res)
        iy, fy = grid_axis(x[3 * p + 1], res)
        iz, fz = grid_axis(x[3 * p + 2], res)
        w = x.dtype(grid_weight(fx, fy, fz, c))
        col = (p * n_levels + l) * n_features
        for f in range(n_features):
            k = key * n_features + f
            grad_table[k] = grad_table[k] + w * grad_out[col + f]
        j += 1


@wp.kernel(enable_backward=False)
def hash_grid_encoding_bwd_x_kernel(
    ray_offset: int,
    x: wp.array(dtype=Any),
    table: wp.array(dtype=Any),
    grad_out: wp.array(dtype=Any),
    resolutions: wp.array(dtype=wp.int32),
    n_levels: int,
    table_size: int,
    n_features: int,
    # outputs
    grad_x: wp.array(dtype=Any),
):
    """Thread ``p``: ``grad_x[p, a] = inside_a sum_l N_l sum_f g[p, l, f] d(interp)/d f_a``."""
    p = wp.tid() + ray_offset
    v0 = x[3 * p]
    v1 = x[3 * p + 1]
    v2 = x[3 * p + 2]
    one = wp.float64(1.0)
    ax = wp.float64(0.0)
    ay = wp.float64(0.0)
    az = wp.float64(0.0)
    for l in range(n_levels):
        res = int(resolutions[l])
        ix, fx = grid_axis(v0, res)
        iy, fy = grid_axis(v1, res)
        iz, fz = grid_axis(v2, res)
        r0, r1, r2, r3, r4, r5, r6, r7 = grid_rows(ix, iy, iz, res, table_size)
        gx = one - fx
        gy = one - fy
        gz = one - fz
        base = l * table_size * n_features
        col = (p * n_levels + l) * n_features
        sx = wp.float64(0.0)
        sy = wp.float64(0.0)
        sz = wp.float64(0.0)
        for f in range(n_features):
            g = wp.float64(grad_out[col + f])
            t0 = wp.float64(table[base + r0 * n_features + f])
            t1 = wp.float64(table[base + r1 * n_features + f])
            t2 = wp.float64(table[base + r2 * n_features + f])
            t3 = wp.float64(table[base + r3 * n_features + f])
            t4 = wp.float64(table[base + r4 * n_features + f])
            t5 = wp.float64(table[base + r5 * n_features + f])
            t6 = wp.float64(table[base + r6 * n_features + f])
            t7 = wp.float64(table[base + r7 * n_features + f])
            dfx = (t1 - t0) * gy * gz + (t3 - t2) * fy * gz + (t5 - t4) * gy * fz + (t7 - t6) * fy * fz
            dfy = (t2 - t0) * gx * gz + (t3 - t1) * fx * gz + (t6 - t4) * gx * fz + (t7 - t5) * fx * fz
            dfz = (t4 - t0) * gx * gy + (t5 - t1) * fx * gy + (t6 - t2) * gx * fy + (t7 - t3) * fx * fy
            sx += g * dfx
            sy += g * dfy
            sz += g * dfz
        scale = wp.float64(res)
        ax += scale * sx
        ay += scale * sy
        az += scale * sz
    grad_x[3 * p] = x.dtype(ax * grid_inside(v0))
    grad_x[3 * p + 1] = x.dtype(ay * grid_inside(v1))
    grad_x[3 * p + 2] = x.dtype(az * grid_inside(v2))


for _T in FLOAT_TYPES:
    _a = wp.array(dtype=_T)
    wp.overload(hash_grid_encoding_fwd_kernel, {"x": _a, "table": _a, "out": _a})
    wp.overload(hash_grid_encoding_bwd_table_kernel, {"x": _a, "grad_out": _a, "grad_table": _a})
    wp.overload(hash_grid_encoding_bwd_table_atomic_kernel, {"x": _a, "grad_out": _a, "grad_table": _a})
    wp.overload(hash_grid_encoding_bwd_keys_kernel, {"x": _a})
    wp.overload(hash_grid_encoding_bwd_segments_kernel, {"x": _a, "grad_out": _a, "grad_table": _a})
    wp.overload(hash_grid_encoding_bwd_x_kernel, {"x": _a, "table": _a, "grad_out": _a, "grad_x": _a})
