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

Numerics: ``p`` and ``f`` are computed in float64 (exact for float32 inputs, whose 24-bit
significands times ``N_l <= 2^29`` fit in 53 bits), the eight weights ``wx (wy wz)`` in
float64 and rounded once to the table's type, the sums run in the table's type.

Layout: ``x`` flat ``[N * 3]``, ``table`` flat ``[L * T * F]`` (row-major ``[L, T, F]``),
``out`` and ``grad_out`` flat ``[N * L * F]`` (row-major ``[N, L, F]``), ``resolutions``
``int32 [L]``.

Every kernel sets up a point's cell with one function, ``grid_cell`` (the three ``grid_axis``
and ``grid_rows``) or ``grid_corners`` (that and the eight weights, rounded to the table's type).

Kernels (all bounds-safe for any finite or non-finite ``x``: NaN coordinates index cell 0 and
give NaN weights):

* ``hash_grid_encoding_fwd_kernel``: one thread per (level, block of points), level-major
  (thread ``t = l B + b``), so a chunk of consecutive threads works on one level's table at
  a time (the CPU launch passes blocks of 64 points, CUDA blocks of one). With
  ``prefetch = D > 0`` (CPU only) it prefetches the rows of point ``p + D`` while working on
  ``p``; the backward level kernel does the same for the gradient rows.
* ``hash_grid_encoding_fwd_pairs_kernel`` and ``hash_grid_encoding_bwd_table_pairs_kernel``:
  the forward and the table gradient's level kernel for ``F = 2`` (the CPU's), with ``table``,
  ``out``, ``grad_out`` and ``grad_table`` as arrays of 2-vectors (``[L * T]``, ``[N * L]``):
  one 8-byte load (and store) per row where the scalar kernels address two floats through the
  arrays' runtime strides. The same operations in the same order, so the same results, bit
  for bit.
* ``hash_grid_encoding_bwd_table_kernel``: one thread per level (even levels first, so that
  contiguous CPU chunks get alike work). It zeroes its level of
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
def grid_level(r: int, n_levels: int):
    """Level of launch index ``r``: even levels first, then odd ones (0, 2, 4, .., 1, 3, ..), so
    two contiguous halves of the launch get alike mixes of coarse and fine levels."""
    half = (n_levels + 1) / 2
    level = 2 * (r - half) + 1
    if r < half:
        level = 2 * r
    return level


@wp.func
def grid_axis(v: Any, res: int):
    """``(i0, f)`` of one coordinate at resolution ``res``: ``v`` clamped to ``[0, 1]``,
    ``p = v res`` in float64, ``i0 = min(floor(p), res - 1)``, ``f = p - i0`` (float64). A NaN
    coordinate indexes cell 0 and gets ``f = NaN``."""
    a = wp.min(wp.max(v, type(v)(0.0)), type(v)(1.0))  # NaN -> 0 (max(NaN, 0) is 0)
    p = wp.float64(a) * wp.float64(res)
    i0 = wp.min(int(p), res - 1)  # p >= 0: truncation is floor
    f = p - wp.float64(i0)
    # v != v is the NaN test (IEEE comparison, inlined): wp.isnan is an out-of-line call on the
    # CPU, and three of them per point and level spilled the registers around each call
    return i0, wp.where(v != v, wp.float64(v), f)


@wp.func
def grid_inside(v: Any):
    """1.0 where the coordinate was not clamped (``0 <= v <= 1``), else 0.0 (float64)."""
    return wp.where(v >= type(v)(0.0) and v <= type(v)(1.0), wp.float64(1.0), wp.float64(0.0))


@wp.func
def grid_is_dense(res: int, table_size: int):
    """``(res + 1)^3 <= table_size`` without overflow."""
    side = wp.min(wp.int64(res) + wp.int64(1), wp.int64(4096))
    return side * side * side <= wp.int64(table_size)


@wp.func
def grid_rows(ix: int, iy: int, iz: int, dense: bool, s: int, mask: wp.uint32):
    """Rows of the eight corners ``c = dx + 2 dy + 4 dz`` of the cell at ``(ix, iy, iz)`` of a
    level with ``s = N_l + 1`` vertices per axis (dense) or ``mask = T - 1`` (hashed)."""
    r0 = int(0)
    r1 = int(0)
    r2 = int(0)
    r3 = int(0)
    r4 = int(0)
    r5 = int(0)
    r6 = int(0)
    r7 = int(0)
    if dense:
        r0 = ix + iy * s + iz * s * s
        r2 = r0 + s
        r4 = r0 + s * s
        r6 = r4 + s
        r1 = r0 + 1
        r3 = r2 + 1
        r5 = r4 + 1
        r7 = r6 + 1
    else:
        hx0 = wp.uint32(ix)
        hx = hx0 ^ (hx0 + wp.uint32(1))  # x xor-difference of the dx = 0 and dx = 1 corners
        hy0 = wp.uint32(iy) * _PRIME_Y
        hy1 = hy0 + _PRIME_Y
        hz0 = wp.uint32(iz) * _PRIME_Z
        hz1 = hz0 + _PRIME_Z
        h0 = hx0 ^ hy0 ^ hz0
        h2 = hx0 ^ hy1 ^ hz0
        h4 = hx0 ^ hy0 ^ hz1
        h6 = hx0 ^ hy1 ^ hz1
        r0 = int(h0 & mask)
        r1 = int((h0 ^ hx) & mask)
        r2 = int(h2 & mask)
        r3 = int((h2 ^ hx) & mask)
        r4 = int(h4 & mask)
        r5 = int((h4 ^ hx) & mask)
        r6 = int(h6 & mask)
        r7 = int((h6 ^ hx) & mask)
    return r0, r1, r2, r3, r4, r5, r6, r7


@wp.func_native("""
#if !defined(__CUDA_ARCH__)
__builtin_prefetch(&a.data[i], 0, 1);
#endif
""")
def prefetch_read(a: wp.array(dtype=Any), i: int):
    """CPU: hint that ``a[i]`` will be read soon (``__builtin_prefetch``); CUDA: nothing."""
    ...


@wp.func_native("""
#if !defined(__CUDA_ARCH__)
__builtin_prefetch(&a.data[i], 1, 1);
#endif
""")
def prefetch_write(a: wp.array(dtype=Any), i: int):
    """CPU: hint that ``a[i]`` will be written soon; CUDA: nothing."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
for (int k = 0; k < n; ++k) a.data[i + k] = 0;
#else
__builtin_memset(&a.data[i], 0, sizeof(a.data[0]) * n);
#endif
""")
def zero_range(a: wp.array(dtype=Any), i: int, n: int):
    """``a[i : i + n] = 0`` (``a`` contiguous; ``n >= 0``): on the CPU one ``memset``, which clang
    does not make of a loop of indexed stores."""
    ...


@wp.func
def grid_prefetch(x: wp.array(dtype=Any), a: wp.array(dtype=Any), q: int, res: int, dense: bool, s: int,
                  mask: wp.uint32, base: int, n_features: int, write: bool):
    """Prefetch the rows of the dx = 0 corners of point ``q`` (their dx = 1 neighbours mostly
    share the cache line) in ``a`` (the table, or its gradient when ``write``)."""
    fx, fy, fz, r0, r1, r2, r3, r4, r5, r6, r7 = grid_cell(x, q, res, dense, s, mask)
    if write:
        prefetch_write(a, base + r0 * n_features)
        prefetch_write(a, base + r2 * n_features)
        prefetch_write(a, base + r4 * n_features)
        prefetch_write(a, base + r6 * n_features)
    else:
        prefetch_read(a, base + r0 * n_features)
        prefetch_read(a, base + r2 * n_features)
        prefetch_read(a, base + r4 * n_features)
        prefetch_read(a, base + r6 * n_features)


@wp.func
def grid_weight(fx: wp.float64, fy: wp.float64, fz: wp.float64, c: int):
    """Trilinear weight of corner ``c`` in float64: ``wx * (wy * wz)``."""
    wx = wp.where((c & 1) == 1, fx, wp.float64(1.0) - fx)
    wy = wp.where(((c >> 1) & 1) == 1, fy, wp.float64(1.0) - fy)
    wz = wp.where(((c >> 2) & 1) == 1, fz, wp.float64(1.0) - fz)
    return wx * (wy * wz)


@wp.func
def grid_weights(fx: wp.float64, fy: wp.float64, fz: wp.float64):
    """The eight weights ``wx * (wy * wz)`` (float64), corners in order."""
    gx = wp.float64(1.0) - fx
    gy = wp.float64(1.0) - fy
    gz = wp.float64(1.0) - fz
    a0 = gy * gz
    a1 = fy * gz
    a2 = gy * fz
    a3 = fy * fz
    return gx * a0, fx * a0, gx * a1, fx * a1, gx * a2, fx * a2, gx * a3, fx * a3



@wp.func
def grid_point(x: wp.array(dtype=Any), q: int, res: int):
    """``(ix, iy, iz, fx, fy, fz)`` of point ``q`` at resolution ``res`` (:func:`grid_axis` per axis)."""
    ix, fx = grid_axis(x[3 * q], res)
    iy, fy = grid_axis(x[3 * q + 1], res)
    iz, fz = grid_axis(x[3 * q + 2], res)
    return ix, iy, iz, fx, fy, fz


@wp.func
def grid_cell(x: wp.array(dtype=Any), q: int, res: int, dense: bool, s: int, mask: wp.uint32):
    """The cell of point ``q`` in a level (``res``, ``dense``, ``s``, ``mask`` as for
    :func:`grid_rows`): ``(fx, fy, fz, r0, .., r7)``, the fractions and the eight corner rows."""
    ix, iy, iz, fx, fy, fz = grid_point(x, q, res)
    r0, r1, r2, r3, r4, r5, r6, r7 = grid_rows(ix, iy, iz, dense, s, mask)
    return fx, fy, fz, r0, r1, r2, r3, r4, r5, r6, r7


@wp.func
def grid_corners(x: wp.array(dtype=Any), q: int, res: int, dense: bool, s: int, mask: wp.uint32):
    """``(r0, .., r7, w0, .., w7)``: the eight corner rows of point ``q``'s cell and their
    weights, computed in float64 and rounded once to the type of ``x``."""
    fx, fy, fz, r0, r1, r2, r3, r4, r5, r6, r7 = grid_cell(x, q, res, dense, s, mask)
    v0, v1, v2, v3, v4, v5, v6, v7 = grid_weights(fx, fy, fz)
    return (r0, r1, r2, r3, r4, r5, r6, r7, x.dtype(v0), x.dtype(v1), x.dtype(v2), x.dtype(v3), x.dtype(v4),
            x.dtype(v5), x.dtype(v6), x.dtype(v7))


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
    block: int,
    prefetch: int,
    # outputs
    out: wp.array(dtype=Any),
):
    """Thread ``t = r B + b`` (``B = ceil(N / block)``): ``out[p, l F : (l+1) F]`` for the points
    ``p`` of block ``b`` and level ``l = grid_level(r)`` (level-major, so consecutive threads
    share a level's table)."""
    t = wp.tid() + ray_offset
    n_blocks = (n_points + block - 1) / block
    r = t / n_blocks
    b = t - r * n_blocks
    l = grid_level(r, n_levels)
    res = int(resolutions[l])
    dense = grid_is_dense(res, table_size)
    s = res + 1
    mask = wp.uint32(table_size - 1)
    base = l * table_size * n_features
    for p in range(b * block, wp.min((b + 1) * block, n_points)):
        if prefetch > 0:
            grid_prefetch(x, table, wp.min(p + prefetch, n_points - 1), res, dense, s, mask, base, n_features, False)
        r0, r1, r2, r3, r4, r5, r6, r7, w0, w1, w2, w3, w4, w5, w6, w7 = grid_corners(x, p, res, dense, s, mask)
        col = (p * n_levels + l) * n_features
        if n_features == 2:  # the common case, unrolled
            q0 = base + 2 * r0
            q1 = base + 2 * r1
            q2 = base + 2 * r2
            q3 = base + 2 * r3
            q4 = base + 2 * r4
            q5 = base + 2 * r5
            q6 = base + 2 * r6
            q7 = base + 2 * r7
            a0 = w0 * table[q0]
            a1 = w0 * table[q0 + 1]
            a0 += w1 * table[q1]
            a1 += w1 * table[q1 + 1]
            a0 += w2 * table[q2]
            a1 += w2 * table[q2 + 1]
            a0 += w3 * table[q3]
            a1 += w3 * table[q3 + 1]
            a0 += w4 * table[q4]
            a1 += w4 * table[q4 + 1]
            a0 += w5 * table[q5]
            a1 += w5 * table[q5 + 1]
            a0 += w6 * table[q6]
            a1 += w6 * table[q6 + 1]
            a0 += w7 * table[q7]
            a1 += w7 * table[q7 + 1]
            out[col] = a0
            out[col + 1] = a1
        else:
            q0 = base + r0 * n_features
            q1 = base + r1 * n_features
            q2 = base + r2 * n_features
            q3 = base + r3 * n_features
            q4 = base + r4 * n_features
            q5 = base + r5 * n_features
            q6 = base + r6 * n_features
            q7 = base + r7 * n_features
            for f in range(n_features):
                acc = w0 * table[q0 + f]
                acc += w1 * table[q1 + f]
                acc += w2 * table[q2 + f]
                acc += w3 * table[q3 + f]
                acc += w4 * table[q4 + f]
                acc += w5 * table[q5 + f]
                acc += w6 * table[q6 + f]
                acc += w7 * table[q7 + f]
                out[col + f] = acc


@wp.func
def grid_prefetch_pairs(x: wp.array(dtype=Any), a: wp.array(dtype=Any), q: int, res: int, dense: bool, s: int,
                        mask: wp.uint32, base: int, write: bool):
    """:func:`grid_prefetch` for an array of rows (``a[base + row]``: a table of 2-vectors)."""
    fx, fy, fz, r0, r1, r2, r3, r4, r5, r6, r7 = grid_cell(x, q, res, dense, s, mask)
    if write:
        prefetch_write(a, base + r0)
        prefetch_write(a, base + r2)
        prefetch_write(a, base + r4)
        prefetch_write(a, base + r6)
    else:
        prefetch_read(a, base + r0)
        prefetch_read(a, base + r2)
        prefetch_read(a, base + r4)
        prefetch_read(a, base + r6)


@wp.kernel(enable_backward=False)
def hash_grid_encoding_fwd_pairs_kernel(
    ray_offset: int,
    x: wp.array(dtype=Any),
    table: wp.array(dtype=Any),
    resolutions: wp.array(dtype=wp.int32),
    n_points: int,
    n_levels: int,
    table_size: int,
    block: int,
    prefetch: int,
    # outputs
    out: wp.array(dtype=Any),
):
    """:func:`hash_grid_encoding_fwd_kernel` for ``F = 2``, rows as 2-vectors: ``table [L * T]``,
    ``out [N * L]`` (``out[p L + l]`` is ``out[p, 2 l : 2 l + 2]``); the same sums in the same order."""
    t = wp.tid() + ray_offset
    n_blocks = (n_points + block - 1) / block
    r = t / n_blocks
    b = t - r * n_blocks
    l = grid_level(r, n_levels)
    res = int(resolutions[l])
    dense = grid_is_dense(res, table_size)
    s = res + 1
    mask = wp.uint32(table_size - 1)
    base = l * table_size
    for p in range(b * block, wp.min((b + 1) * block, n_points)):
        if prefetch > 0:
            grid_prefetch_pairs(x, table, wp.min(p + prefetch, n_points - 1), res, dense, s, mask, base, False)
        r0, r1, r2, r3, r4, r5, r6, r7, w0, w1, w2, w3, w4, w5, w6, w7 = grid_corners(x, p, res, dense, s, mask)
        v = table[base + r0]
        a0 = w0 * v[0]
        a1 = w0 * v[1]
        v = table[base + r1]
        a0 += w1 * v[0]
        a1 += w1 * v[1]
        v = table[base + r2]
        a0 += w2 * v[0]
        a1 += w2 * v[1]
        v = table[base + r3]
        a0 += w3 * v[0]
        a1 += w3 * v[1]
        v = table[base + r4]
        a0 += w4 * v[0]
        a1 += w4 * v[1]
        v = table[base + r5]
        a0 += w5 * v[0]
        a1 += w5 * v[1]
        v = table[base + r6]
        a0 += w6 * v[0]
        a1 += w6 * v[1]
        v = table[base + r7]
        a0 += w7 * v[0]
        a1 += w7 * v[1]
        out[p * n_levels + l] = out.dtype(a0, a1)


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
    prefetch: int,
    # outputs
    grad_table: wp.array(dtype=Any),
):
    """Thread ``r`` owns level ``l = grid_level(r)`` of ``grad_table``: zeroes it, then adds
    ``w_c g[p, l, f]`` into row ``row_c`` for ``p = 0 .. N-1``, ``c = 0 .. 7`` in that order."""
    l = grid_level(wp.tid() + ray_offset, n_levels)
    res = int(resolutions[l])
    dense = grid_is_dense(res, table_size)
    s = res + 1
    mask = wp.uint32(table_size - 1)
    base = l * table_size * n_features
    zero_range(grad_table, base, table_size * n_features)
    for p in range(n_points):
        if prefetch > 0:
            grid_prefetch(x, grad_table, wp.min(p + prefetch, n_points - 1), res, dense, s, mask, base, n_features,
                          True)
        r0, r1, r2, r3, r4, r5, r6, r7, w0, w1, w2, w3, w4, w5, w6, w7 = grid_corners(x, p, res, dense, s, mask)
        q0 = base + r0 * n_features
        q1 = base + r1 * n_features
        q2 = base + r2 * n_features
        q3 = base + r3 * n_features
        q4 = base + r4 * n_features
        q5 = base + r5 * n_features
        q6 = base + r6 * n_features
        q7 = base + r7 * n_features
        col = (p * n_levels + l) * n_features
        if n_features == 2:  # the common case, unrolled (same operations, same order)
            g0 = grad_out[col]
            g1 = grad_out[col + 1]
            grad_table[q0] = grad_table[q0] + w0 * g0
            grad_table[q0 + 1] = grad_table[q0 + 1] + w0 * g1
            grad_table[q1] = grad_table[q1] + w1 * g0
            grad_table[q1 + 1] = grad_table[q1 + 1] + w1 * g1
            grad_table[q2] = grad_table[q2] + w2 * g0
            grad_table[q2 + 1] = grad_table[q2 + 1] + w2 * g1
            grad_table[q3] = grad_table[q3] + w3 * g0
            grad_table[q3 + 1] = grad_table[q3 + 1] + w3 * g1
            grad_table[q4] = grad_table[q4] + w4 * g0
            grad_table[q4 + 1] = grad_table[q4 + 1] + w4 * g1
            grad_table[q5] = grad_table[q5] + w5 * g0
            grad_table[q5 + 1] = grad_table[q5 + 1] + w5 * g1
            grad_table[q6] = grad_table[q6] + w6 * g0
            grad_table[q6 + 1] = grad_table[q6 + 1] + w6 * g1
            grad_table[q7] = grad_table[q7] + w7 * g0
            grad_table[q7 + 1] = grad_table[q7 + 1] + w7 * g1
            continue
        for f in range(n_features):
            g = grad_out[col + f]
            grad_table[q0 + f] = grad_table[q0 + f] + w0 * g
            grad_table[q1 + f] = grad_table[q1 + f] + w1 * g
            grad_table[q2 + f] = grad_table[q2 + f] + w2 * g
            grad_table[q3 + f] = grad_table[q3 + f] + w3 * g
            grad_table[q4 + f] = grad_table[q4 + f] + w4 * g
            grad_table[q5 + f] = grad_table[q5 + f] + w5 * g
            grad_table[q6 + f] = grad_table[q6 + f] + w6 * g
            grad_table[q7 + f] = grad_table[q7 + f] + w7 * g


@wp.kernel(enable_backward=False)
def hash_grid_encoding_bwd_table_pairs_kernel(
    ray_offset: int,
    x: wp.array(dtype=Any),
    grad_out: wp.array(dtype=Any),
    resolutions: wp.array(dtype=wp.int32),
    n_points: int,
    n_levels: int,
    table_size: int,
    prefetch: int,
    # outputs
    grad_table: wp.array(dtype=Any),
):
    """:func:`hash_grid_encoding_bwd_table_kernel` for ``F = 2``, rows as 2-vectors:
    ``grad_out [N * L]``, ``grad_table [L * T]``; the same adds into each row in the same
    order, ``(p, c)`` ascending (a row met twice by one point, a hash collision, is read
    again after the first add)."""
    l = grid_level(wp.tid() + ray_offset, n_levels)
    res = int(resolutions[l])
    dense = grid_is_dense(res, table_size)
    s = res + 1
    mask = wp.uint32(table_size - 1)
    base = l * table_size
    zero_range(grad_table, base, table_size)
    for p in range(n_points):
        if prefetch > 0:
            grid_prefetch_pairs(x, grad_table, wp.min(p + prefetch, n_points - 1), res, dense, s, mask, base, True)
        r0, r1, r2, r3, r4, r5, r6, r7, w0, w1, w2, w3, w4, w5, w6, w7 = grid_corners(x, p, res, dense, s, mask)
        g = grad_out[p * n_levels + l]
        g0 = g[0]
        g1 = g[1]
        v = grad_table[base + r0]
        grad_table[base + r0] = grad_table.dtype(v[0] + w0 * g0, v[1] + w0 * g1)
        v = grad_table[base + r1]
        grad_table[base + r1] = grad_table.dtype(v[0] + w1 * g0, v[1] + w1 * g1)
        v = grad_table[base + r2]
        grad_table[base + r2] = grad_table.dtype(v[0] + w2 * g0, v[1] + w2 * g1)
        v = grad_table[base + r3]
        grad_table[base + r3] = grad_table.dtype(v[0] + w3 * g0, v[1] + w3 * g1)
        v = grad_table[base + r4]
        grad_table[base + r4] = grad_table.dtype(v[0] + w4 * g0, v[1] + w4 * g1)
        v = grad_table[base + r5]
        grad_table[base + r5] = grad_table.dtype(v[0] + w5 * g0, v[1] + w5 * g1)
        v = grad_table[base + r6]
        grad_table[base + r6] = grad_table.dtype(v[0] + w6 * g0, v[1] + w6 * g1)
        v = grad_table[base + r7]
        grad_table[base + r7] = grad_table.dtype(v[0] + w7 * g0, v[1] + w7 * g1)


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
    r0, r1, r2, r3, r4, r5, r6, r7, w0, w1, w2, w3, w4, w5, w6, w7 = grid_corners(
        x, p, res, grid_is_dense(res, table_size), res + 1, wp.uint32(table_size - 1))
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
    fx, fy, fz, r0, r1, r2, r3, r4, r5, r6, r7 = grid_cell(x, p, res, grid_is_dense(res, table_size), res + 1,
                                                           wp.uint32(table_size - 1))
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
    must start at zero; rows without contributions stay zero). The weight of contribution
    ``m = 8 (l N + p) + c`` is recomputed with :func:`grid_weight`."""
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
        ix, iy, iz, fx, fy, fz = grid_point(x, p, res)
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
    mask = wp.uint32(table_size - 1)
    for l in range(n_levels):
        res = int(resolutions[l])
        fx, fy, fz, r0, r1, r2, r3, r4, r5, r6, r7 = grid_cell(x, p, res, grid_is_dense(res, table_size), res + 1,
                                                               mask)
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
    _v2 = wp.array(dtype=wp.types.vector(2, _T))
    wp.overload(hash_grid_encoding_fwd_pairs_kernel, {"x": _a, "table": _v2, "out": _v2})
    wp.overload(hash_grid_encoding_bwd_table_pairs_kernel, {"x": _a, "grad_out": _v2, "grad_table": _v2})
    wp.overload(hash_grid_encoding_bwd_table_atomic_kernel, {"x": _a, "grad_out": _a, "grad_table": _a})
    wp.overload(hash_grid_encoding_bwd_keys_kernel, {"x": _a})
    wp.overload(hash_grid_encoding_bwd_segments_kernel, {"x": _a, "grad_out": _a, "grad_table": _a})
    wp.overload(hash_grid_encoding_bwd_x_kernel, {"x": _a, "table": _a, "grad_out": _a, "grad_x": _a})
