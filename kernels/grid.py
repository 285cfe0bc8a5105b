"""Occupancy-grid kernels: ray/box intersection and multi-level grid marching (nerfacc 0.5.3).

The arithmetic follows nerfacc's ``grid.cu`` operation by operation (same formulas, same
order, same comparisons), in the input's float type: float32 results are nerfacc's, float64
the same algorithm in double precision.

**Ray/box intersection** (``ray_box``): the slab method with ``inv = 1 / d`` per axis (so a
zero component gives ``+-inf``, and ``0 * inf = NaN`` where the origin lies on a slab plane;
NaN comparisons are false, exactly as in nerfacc). A pair hits when the slabs overlap
(touching counts) and ``t_max > 0``; then ``t_min = fmax(t_min, near)``,
``t_max = fmin(t_max, far)`` (``fmin``/``fmax`` ignore a NaN argument, as C's do).

**Marching** (the ``traverse_grids_*_kernel``s), per ray, over the sorted box entries/exits
(``t_sorted``, ``t_indices``, ``hits``): each stretch between consecutive events inside some
hit box is one segment ``[fmax(t_i, near), fmin(t_{i+1}, far)]`` of that box's level. Within
a segment a 3-D DDA visits the voxels along the ray; ``t_last`` is the march position:

* ``step_size <= 0``: each occupied voxel gives one interval ``[t_last, t_exit]``; an empty
  voxel moves ``t_last`` to its exit.
* ``step_size > 0``: with ``dt = clamp(t_last * cone_angle, step_size, 1e10)`` (recomputed
  before every sample), an occupied voxel gives samples ``[t_last, t_last + dt]`` while the
  midpoint ``t_last + dt/2`` is before the voxel's exit; an empty voxel, and the gap before a
  segment, are crossed by adding the same (once computed) ``dt`` until ``t_last + dt/2``
  reaches the exit, so samples stay on the ray's step lattice.

Consecutive samples share an edge (``continuous``) until an empty voxel intervenes.

Where nerfacc's loops never end or index out of bounds on degenerate input, these end
(results there are defined, not nerfacc's, which has none):

* the DDA leaves a segment when an axis index reaches *or passes* its exit index (nerfacc
  tests equality, which a segment shorter than its ``2e-6`` inset can step over, then
  walks out of the grid);
* a segment with a NaN or infinite end is skipped (an infinite one has infinitely many
  samples: only a zero direction vector gives one);
* a march step that does not move ``t_last`` (``dt`` below half an ulp of ``t``, or NaN)
  ends the ray;
* with ``step_size <= 0`` zero-length intervals (a voxel entered and left at the same ``t``:
  rays through voxel edges or corners) are not emitted;
* voxel and level indices are clamped into the grids.

Speed without changing a bit of the result:

* ``march_to`` runs nerfacc's ``while t + dt/2 < target: t += dt`` with jumps over runs of
  equal increments (exact: see its docstring), so a march over a long empty stretch costs a
  few operations per binade of ``t`` instead of one per step;
* with constant steps (``cone_angle = 0``, where ``dt`` does not depend on ``t``), the
  marches over consecutive empty voxels and segment gaps compose into one march to the
  farthest target, deferred to the next occupied voxel (or the end of the ray); the count
  pass counts a voxel's samples with one ``march_to`` too;
* the count pass saves each ray's state at its first occupied voxel, and the fill pass
  starts there and stops after the ray's last counted sample.

Four kernels, one per pass, over the same ``wp.func``s (``grid_segment``, ``skip_empty``,
``flush_pending``, ``dda_setup`` / ``dda_axis``, ``next_step``, ``count_run``, ``fill_run``,
``fill_step``), so the passes march alike and the fill passes write exactly the counted entries:

* ``traverse_grids_count_kernel``: edge and sample counts and the termination plane of every
  ray, and its state at its first occupied voxel;
* ``traverse_grids_fill_kernel``: a ray's edge values, edge flags and sample values at its
  ``starts``, never past its ``caps`` or the buffers, from the saved state; the ray indices and
  ``is_valid`` are then the layout's (``ray_indices_kernel`` and the caller);
* ``traverse_grids_single_pass_kernel``: the single over-allocated pass (the fill, ray
  indices and ``is_valid`` included, plus counts and termination planes);
* ``traverse_grids_samples_kernel``: the fill pass writing each sample as its ``(start, end)``
  pair instead of edges (what the estimator needs).

They share their first 18 parameters (the rays, the grids, the box events, the planes and the
march settings: ``nerfkern.grid._march_args``). The DDA state stays in scalars: a ``wp.struct``
of ``wp.vec3i`` for it made the CPU count pass 1.1-1.35x slower.
"""

from typing import Any

import warp as wp

from .common import FLOAT_TYPES, ray_span


@wp.func
def fmin_(a: Any, b: Any):
    """C's ``fmin``: the smaller argument, ignoring a NaN one (two compares, no branch)."""
    return wp.where(a < b, a, wp.where(b == b, b, a))


@wp.func
def fmax_(a: Any, b: Any):
    """C's ``fmax``: the larger argument, ignoring a NaN one."""
    return wp.where(a > b, a, wp.where(b == b, b, a))


@wp.func
def calc_dt(t: Any, cone_angle: Any, step_size: Any):
    """nerfacc's step: ``clamp(t * cone_angle, step_size, 1e10)`` as ``fmax(step, fmin(., 1e10))``."""
    return fmax_(step_size, fmin_(t * cone_angle, type(t)(1e10)))


@wp.func
def binade_top(t: Any):
    """For ``t > 0`` in ``[2**e, 2**(e + 1))``: a power of two that is never above
    ``2**(e + 1)``, and equal to it unless ``log2(t)`` rounds below ``e`` (then smaller).
    Its caller, ``march_to``, doubles it until it exceeds ``t``, which makes it exactly
    ``2**(e + 1)`` either way."""
    p = wp.pow(type(t)(2.0), wp.floor(wp.log2(t)))
    while p > t:
        p = p * type(t)(0.5)
    return p * type(t)(2.0)


@wp.func
def march_to(t: Any, dt: Any, target: Any, max_steps: wp.int64):
    """nerfacc's march loop ``while t + dt/2 < target: t += dt`` (at most ``max_steps`` steps;
    a step that does not increase ``t`` stalls), with its exact floating-point result:
    returns ``(t, steps, stalled)`` bitwise equal to running the loop.

    Long runs jump: for ``t > 0`` in a binade ``[2**e, 2**(e+1))`` whose sums ``t + dt`` stay
    below ``2**(e+1)``, every step adds the same ``delta = fl(t + dt) - t`` (round to nearest,
    ties to even: after one step inside the binade a tie always lands on an even multiple of
    the ulp, so from there on ``delta`` is constant), so ``k`` steps give ``t + k delta``
    exactly. The jump stops two steps short of the estimate and of the binade's end; plain
    steps finish."""
    zero = type(t)(0.0)
    half = type(t)(0.5)
    two = type(t)(2.0)
    h = dt * half
    n = wp.int64(0)
    stalled = int(0)
    top = zero  # the binade top of t, once known (then kept up to date by doubling: exact)
    while n < max_steps:
        if not (t + h < target):
            break
        t_step = t + dt
        if not (t_step > t):
            stalled = 1
            break
        t = t_step
        n += wp.int64(1)
        if n < max_steps and t > zero and target - t > type(t)(16.0) * dt and t + h < target:
            if top == zero:
                top = binade_top(t)
            while top <= t:  # (this also completes binade_top where log2 rounds down)
                top = top * two
            b = t + dt  # one more plain step, inside the binade: from b on, delta is constant
            if b > t and b < top:
                t = b
                n += wp.int64(1)
                b2 = b + dt
                delta = b2 - b
                if delta > zero and b2 < top:
                    k_float = wp.floor(wp.min((target - h - b) / delta, (top - dt - b) / delta)) - two
                    if k_float >= type(t)(1.0):
                        k = wp.min(wp.int64(wp.min(k_float, type(t)(1.0e15))), max_steps - n)
                        if k >= wp.int64(1):
                            last = b + type(t)(k - wp.int64(1)) * delta
                            if last + h < target and last + dt < top:
                                t = last + delta
                                n += k
    return t, n, stalled


@wp.func
def slab(o: Any, inv: Any, lo: Any, hi: Any):
    """Entry and exit ``t`` of one axis slab (nerfacc's branch on ``inv >= 0``)."""
    if inv >= type(o)(0.0):
        return (lo - o) * inv, (hi - o) * inv
    return (hi - o) * inv, (lo - o) * inv


@wp.func
def ray_box(ox: Any, oy: Any, oz: Any, ix: Any, iy: Any, iz: Any, aabbs: wp.array2d(dtype=Any), k: int,
            near: Any, far: Any):
    """``(hit, t_min, t_max)`` of the ray with origin ``o`` and inverse direction ``i`` and box
    ``aabbs[k]`` ({xmin, ymin, zmin, xmax, ymax, zmax}), as nerfacc's device function."""
    tmin, tmax = slab(ox, ix, aabbs[k, 0], aabbs[k, 3])
    t0, t1 = slab(oy, iy, aabbs[k, 1], aabbs[k, 4])
    hit = int(1)
    if tmin > t1 or t0 > tmax:
        hit = 0
    else:
        if t0 > tmin:
            tmin = t0
        if t1 < tmax:
            tmax = t1
        t0, t1 = slab(oz, iz, aabbs[k, 2], aabbs[k, 5])
        if tmin > t1 or t0 > tmax:
            hit = 0
        else:
            if t0 > tmin:
                tmin = t0
            if t1 < tmax:
                tmax = t1
            if tmax <= type(ox)(0.0):
                hit = 0
    if hit != 0:
        tmin = fmax_(tmin, near)
        tmax = fmin_(tmax, far)
    return hit, tmin, tmax


@wp.kernel(enable_backward=False)
def ray_aabb_intersect_kernel(
    ray_offset: int,
    rays_o: wp.array2d(dtype=Any),
    rays_d: wp.array2d(dtype=Any),
    aabbs: wp.array2d(dtype=Any),
    near: Any,
    far: Any,
    miss: Any,
    # outputs
    t_mins: wp.array2d(dtype=Any),
    t_maxs: wp.array2d(dtype=Any),
    hits: wp.array2d(dtype=wp.bool),
):
    """``[ray, box]`` intersections of one ray with every box; misses get ``miss`` for both."""
    r = wp.tid() + ray_offset
    one = rays_o.dtype(1.0)
    ox = rays_o[r, 0]
    oy = rays_o[r, 1]
    oz = rays_o[r, 2]
    ix = one / rays_d[r, 0]
    iy = one / rays_d[r, 1]
    iz = one / rays_d[r, 2]
    for k in range(aabbs.shape[0]):
        hit, tmin, tmax = ray_box(ox, oy, oz, ix, iy, iz, aabbs, k, near, far)
        if hit != 0:
            t_mins[r, k] = tmin
            t_maxs[r, k] = tmax
            hits[r, k] = True
        else:
            t_mins[r, k] = miss
            t_maxs[r, k] = miss
            hits[r, k] = False


@wp.kernel(enable_backward=False)
def grid_intersections_kernel(
    ray_offset: int,
    rays_o: wp.array2d(dtype=Any),
    rays_d: wp.array2d(dtype=Any),
    aabbs: wp.array2d(dtype=Any),
    inf: Any,
    # outputs
    t_sorted: wp.array2d(dtype=Any),
    t_indices: wp.array2d(dtype=wp.int64),
    hits: wp.array2d(dtype=wp.bool),
):
    """What ``traverse_grids`` marches through when not given: the ray's entry and exit of every
    box (``near = -inf``, ``far = inf``, misses ``inf``), ``[t_min_0..t_min_{m-1}, t_max_0..]``
    sorted by ``t`` with a stable insertion sort (ties keep that order), their indices, and
    the hit flags."""
    r = wp.tid() + ray_offset
    m = aabbs.shape[0]
    one = rays_o.dtype(1.0)
    ox = rays_o[r, 0]
    oy = rays_o[r, 1]
    oz = rays_o[r, 2]
    ix = one / rays_d[r, 0]
    iy = one / rays_d[r, 1]
    iz = one / rays_d[r, 2]
    for k in range(m):
        hit, tmin, tmax = ray_box(ox, oy, oz, ix, iy, iz, aabbs, k, -inf, inf)
        if hit == 0:
            tmin = inf
            tmax = inf
        hits[r, k] = hit != 0
        t_sorted[r, k] = tmin
        t_sorted[r, m + k] = tmax
        t_indices[r, k] = wp.int64(k)
        t_indices[r, m + k] = wp.int64(m + k)
    for a in range(1, 2 * m):
        key = t_sorted[r, a]
        key_index = t_indices[r, a]
        b = a
        while b > 0:
            prev = t_sorted[r, b - 1]
            if prev > key:
                t_sorted[r, b] = prev
                t_indices[r, b] = t_indices[r, b - 1]
                b -= 1
            else:
                break
        t_sorted[r, b] = key
        t_indices[r, b] = key_index


@wp.kernel(enable_backward=False)
def ray_indices_kernel(
    ray_offset: int,
    starts: wp.array(dtype=wp.int64),
    counts: wp.array(dtype=wp.int64),
    # outputs
    ray_indices: wp.array(dtype=wp.int64),
):
    """``ray_indices[starts[r] : starts[r] + counts[r]] = r`` (clamped into the buffer)."""
    r = wp.tid() + ray_offset
    n = wp.int64(ray_indices.shape[0])
    start = wp.clamp(starts[r], wp.int64(0), n)
    end = wp.clamp(start + counts[r], start, n)
    for i in range(int(start), int(end)):
        ray_indices[i] = wp.int64(r)


@wp.kernel(enable_backward=False)
def count_kept_kernel(
    ray_offset: int,
    packed_info: wp.array2d(dtype=wp.int64),
    mask: wp.array(dtype=wp.bool),
    # outputs
    kept: wp.array(dtype=wp.int64),
):
    """How many of ray ``r``'s samples (its ``packed_info`` segment, clamped) ``mask`` keeps."""
    r = wp.tid() + ray_offset
    start, end = ray_span(packed_info, 0, r, mask.shape[0])
    n = wp.int64(0)
    for i in range(start, end):
        if mask[i]:
            n += wp.int64(1)
    kept[r] = n


@wp.kernel(enable_backward=False)
def compact_samples_kernel(
    ray_offset: int,
    packed_info: wp.array2d(dtype=wp.int64),
    mask: wp.array(dtype=wp.bool),
    t_starts: wp.array(dtype=Any),
    t_ends: wp.array(dtype=Any),
    out_starts: wp.array(dtype=wp.int64),
    # outputs
    ray_indices: wp.array(dtype=wp.int64),
    kept_starts: wp.array(dtype=Any),
    kept_ends: wp.array(dtype=Any),
):
    """Ray ``r``'s kept samples, in order, from ``out_starts[r]`` on (never past the buffers)."""
    r = wp.tid() + ray_offset
    start, end = ray_span(packed_info, 0, r, mask.shape[0])
    j = out_starts[r]
    n_out = wp.int64(ray_indices.shape[0])
    for i in range(start, end):
        if mask[i]:
            if j >= wp.int64(0) and j < n_out:
                ray_indices[int(j)] = wp.int64(r)
                kept_starts[int(j)] = t_starts[i]
                kept_ends[int(j)] = t_ends[i]
            j += wp.int64(1)


@wp.func
def voxel_of(p: Any, lo: Any, hi: Any, res: int):
    """``int(((p - lo) / (hi - lo)) * res)`` clamped to ``[0, res - 1]`` (NaN gives 0), clamped
    before the conversion so that no float is out of the int range."""
    f = ((p - lo) / (hi - lo)) * type(p)(res)
    i = int(0)
    if f >= type(p)(res - 1):
        i = res - 1
    elif f > type(p)(0.0):
        i = int(f)
    return i


@wp.func
def axis_setup(o: Any, d: Any, inv: Any, tmin: Any, tmax: Any, lo: Any, hi: Any, res: int, eps: Any):
    """One axis of nerfacc's ``setup_traversal``: ``(tdist, delta, step, index, exit_index)``
    for the segment ``[tmin, tmax]`` of a box ``[lo, hi]`` with ``res`` voxels. The voxel
    indices are those of ``o + d (tmin + eps)`` and ``o + d (tmax - eps)``; an axis without
    direction (``step = 0``) has ``tdist = delta = tmax``."""
    voxel = (hi - lo) / type(o)(res)
    ray_start = o + d * (tmin + eps)
    ray_end = o + d * (tmax - eps)
    index = voxel_of(ray_start, lo, hi, res)
    final = voxel_of(ray_end, lo, hi, res)
    zero = type(o)(0.0)
    step = int(0)
    tdist = tmax
    delta = tmax
    if d > zero:
        step = 1
        tdist = ((lo + ((type(o)(index + 1) * voxel) - ray_start)) * inv) + tmin
        delta = (voxel * inv) * type(o)(1.0)
    elif d < zero:
        step = -1
        tdist = ((lo + ((type(o)(index) * voxel) - ray_start)) * inv) + tmin
        delta = (voxel * inv) * type(o)(-1.0)
    return tdist, delta, step, index, final + step


@wp.func
def m_cells_empty(m: int, n_cells: int):
    return m <= 0 or n_cells <= 0


@wp.func
def level_of(t_index: wp.int64, m: int):
    level = t_index % wp.int64(m)
    if level < wp.int64(0):
        level += wp.int64(m)
    return int(level)


NEVER = wp.constant(wp.int64(9223372036854775807))  # a march without a step limit


@wp.func
def ray_vectors(rays_o: wp.array2d(dtype=Any), rays_d: wp.array2d(dtype=Any), r: int):
    """Origin, direction and inverse direction (``1 / d`` per axis) of ray ``r``."""
    one = rays_o.dtype(1.0)
    dx = rays_d[r, 0]
    dy = rays_d[r, 1]
    dz = rays_d[r, 2]
    o = wp.vector(rays_o[r, 0], rays_o[r, 1], rays_o[r, 2])
    return o, wp.vector(dx, dy, dz), wp.vector(one / dx, one / dy, one / dz)


@wp.func
def grid_segment(t_sorted: wp.array2d(dtype=Any), t_indices: wp.array2d(dtype=wp.int64),
                 hits: wp.array2d(dtype=wp.bool), r: int, i: int, m: int, max_level: int, near: Any, far: Any):
    """``(ok, level, seg_min, seg_max)`` of the stretch between events ``i`` and ``i + 1`` of
    ray ``r``: ``ok`` where it lies inside a hit box of ``level`` (an exit counts when the
    next event is an exit too: the ray is still inside that box) and ``[fmax(t_i, near),
    fmin(t_{i+1}, far)]`` is non-empty and finite."""
    t_index = t_indices[r, i]
    level = wp.min(level_of(t_index, m), max_level)
    if not hits[r, level]:
        return 0, level, near, near
    if t_index >= wp.int64(m):  # leaving this box: is the ray still inside the next one?
        t_next_index = t_indices[r, i + 1]
        if t_next_index < wp.int64(m):
            return 0, level, near, near
        level = wp.min(level_of(t_next_index, m), max_level)
        if not hits[r, level]:
            return 0, level, near, near
    seg_min = fmax_(t_sorted[r, i], near)
    seg_max = fmin_(t_sorted[r, i + 1], far)
    ok = int(1)
    if not (seg_min < seg_max):
        ok = 0
    if not (wp.isfinite(seg_min) and wp.isfinite(seg_max)):
        ok = 0
    return ok, level, seg_min, seg_max


@wp.func
def skip_empty(t_last: Any, pending: Any, target: Any, step_size: Any, cone_angle: Any, defer: int):
    """``(t_last, pending, alive)`` after crossing empty space up to ``target``: with
    ``step_size <= 0`` jump there; with deferred marches only raise ``pending``; else march
    until the midpoint of the next step is past it (``alive = 0``: the march stalled)."""
    if step_size <= type(t_last)(0.0):
        return target, pending, 1
    if defer != 0:
        return t_last, fmax_(pending, target), 1
    dt = calc_dt(t_last, cone_angle, step_size)
    t, n_skip, stall = march_to(t_last, dt, target, NEVER)
    return t, pending, 1 - stall


@wp.func
def flush_pending(t_last: Any, pending: Any, step_size: Any, cone_angle: Any, inf: Any):
    """The deferred march over empty space: ``(t_last, pending, alive)``, ``pending`` reset to
    ``-inf`` once marched."""
    if pending > t_last:
        dt = calc_dt(t_last, cone_angle, step_size)
        t, n_skip, stall = march_to(t_last, dt, pending, NEVER)
        return t, -inf, 1 - stall
    return t_last, pending, 1


@wp.func
def dda_setup(o: Any, d: Any, inv: Any, seg_min: Any, seg_max: Any, aabbs: wp.array2d(dtype=Any), level: int,
              res: wp.vec3i):
    """nerfacc's ``setup_traversal`` for the segment in box ``level``: per axis the distance
    to the next voxel boundary, the distance between boundaries, the step (+1, -1, or 0 for
    an axis without direction), the voxel index and the exit index."""
    eps = type(seg_min)(1e-6)
    tdx, dlx, stx, cx, ovx = axis_setup(o[0], d[0], inv[0], seg_min, seg_max, aabbs[level, 0], aabbs[level, 3],
                                        res[0], eps)
    tdy, dly, sty, cy, ovy = axis_setup(o[1], d[1], inv[1], seg_min, seg_max, aabbs[level, 1], aabbs[level, 4],
                                        res[1], eps)
    tdz, dlz, stz, cz, ovz = axis_setup(o[2], d[2], inv[2], seg_min, seg_max, aabbs[level, 2], aabbs[level, 5],
                                        res[2], eps)
    return tdx, tdy, tdz, dlx, dly, dlz, stx, sty, stz, cx, cy, cz, ovx, ovy, ovz


@wp.func
def dda_axis(td: Any, dl: Any, step: int, c: int, stop: int):
    """One step of the DDA along one axis: ``(tdist, index, done)``; an axis without direction
    has index == exit index: stepping it ends the segment, as does reaching or passing the
    exit index."""
    if step == 0:
        return td, c, 1
    ci = c + step
    done = int(0)
    if (step > 0 and ci >= stop) or (step < 0 and ci <= stop):
        done = 1
    return td + dl, ci, done


@wp.func
def voxel_index(level: int, cx: int, cy: int, cz: int, res: wp.vec3i, n_cells: int):
    """The flat index of voxel ``(cx, cy, cz)`` in the grid of ``level`` (clamped into the grids)."""
    cell = level * (res[0] * res[1] * res[2]) + (cx * res[1] + cy) * res[2] + cz
    return wp.clamp(cell, 0, n_cells - 1)


@wp.func
def next_step(t_last: Any, t_traverse: Any, step_size: Any, cone_angle: Any):
    """``(t_next, go, alive)`` of the per-step march in an occupied voxel: the interval
    ``[t_last, t_next]`` is emitted when ``go``. With ``step_size <= 0`` it is the rest of the
    voxel (not emitted when of zero length); else one step ``dt`` whose midpoint is before the
    voxel's exit (a step that does not increase ``t`` ends the ray: ``alive = 0``)."""
    t_next = t_traverse
    if step_size <= type(t_last)(0.0):
        if not (t_next > t_last):
            return t_next, 0, 1  # zero-length interval: not emitted
        return t_next, 1, 1
    dt = calc_dt(t_last, cone_angle, step_size)
    if t_last + dt * type(t_last)(0.5) >= t_traverse:
        return t_next, 0, 1
    t_next = t_last + dt
    if not (t_next > t_last):
        return t_next, 0, 0
    return t_next, 1, 1


@wp.func
def count_run(t_last: Any, t_traverse: Any, continuous: int, n_edges: wp.int64, n_samples: wp.int64,
              limit: wp.int64, step_size: Any, cone_angle: Any):
    """The count pass with constant steps: a voxel's run of equal steps counted with one
    ``march_to``. Returns ``(t_last, continuous, n_edges, n_samples, alive)``."""
    room = NEVER
    if limit > wp.int64(0):
        room = limit - n_samples
    dt = calc_dt(t_last, cone_angle, step_size)
    t, n_run, stall = march_to(t_last, dt, t_traverse, room)
    c = continuous
    ne = n_edges
    if n_run > wp.int64(0):
        if c == 0:
            ne += wp.int64(1)
        ne += n_run
        c = 1
    return t, c, ne, n_samples + n_run, 1 - stall


@wp.func
def fill_run(t_last: Any, t_traverse: Any, continuous: int, n_edges: wp.int64, n_samples: wp.int64,
             edge_start: wp.int64, edge_cap: wp.int64, sample_start: wp.int64, sample_cap: wp.int64,
             limit: wp.int64, step_size: Any, cone_angle: Any, edge_vals: wp.array(dtype=Any),
             is_left: wp.array(dtype=wp.bool), is_right: wp.array(dtype=wp.bool), sample_vals: wp.array(dtype=Any)):
    """The fill pass with constant steps: a voxel's run of equal steps written as edges and
    midpoints, the capacity (the ray's caps, the buffers) checked once. Returns ``(t_last,
    continuous, n_edges, n_samples, alive, e0, k0)``: the run wrote the edges ``[e0,
    edge_start + n_edges)`` and the samples ``[k0, sample_start + n_samples)``."""
    half = type(t_last)(0.5)
    room = sample_cap - n_samples
    if limit > wp.int64(0):
        room = wp.min(room, limit - n_samples)
    ge = edge_start + n_edges
    gs = sample_start + n_samples
    first = wp.int64(1)
    if continuous == 0:
        first = wp.int64(2)
    room = wp.min(room, wp.min(edge_cap - n_edges, wp.int64(edge_vals.shape[0]) - ge) - first + wp.int64(1))
    room = wp.min(room, wp.int64(sample_vals.shape[0]) - gs)
    if gs < wp.int64(0) or ge < wp.int64(0) or (continuous != 0 and (ge < wp.int64(1) or n_edges < wp.int64(1))):
        room = wp.int64(0)
    dt = calc_dt(t_last, cone_angle, step_size)
    h = dt * half
    t = t_last
    c = continuous
    alive = int(1)
    e = int(ge)
    k = int(gs)
    k_end = k + int(wp.max(room, wp.int64(0)))
    while k < k_end:
        if not (t + h < t_traverse):
            break
        t_next = t + dt
        if not (t_next > t):
            alive = 0
            break
        if c == 0:
            edge_vals[e] = t
            is_left[e] = True
            e += 1
            c = 1
        else:
            is_left[e - 1] = True
        edge_vals[e] = t_next
        is_right[e] = True
        sample_vals[k] = (t_next + t) * half
        e += 1
        k += 1
        t = t_next
    return t, c, wp.int64(e) - edge_start, n_samples + (wp.int64(k) - gs), alive, int(ge), int(gs)


@wp.func
def fill_step(t_last: Any, t_next: Any, continuous: int, n_edges: wp.int64, n_samples: wp.int64,
              edge_start: wp.int64, edge_cap: wp.int64, sample_start: wp.int64, sample_cap: wp.int64,
              edge_vals: wp.array(dtype=Any), is_left: wp.array(dtype=wp.bool), is_right: wp.array(dtype=wp.bool),
              sample_vals: wp.array(dtype=Any)):
    """Write one interval ``[t_last, t_next]`` of the per-step march (its edges, the first one
    too after a gap, and its midpoint) where the ray's caps and the buffers have room.
    Returns the ranges written, ``(e0, e1, k0, k1)``: edges ``[e0, e1)``, samples ``[k0, k1)``."""
    e0 = int(0)
    e1 = int(0)
    k0 = int(0)
    k1 = int(0)
    g = edge_start + n_edges
    if continuous == 0:
        if n_edges + wp.int64(1) < edge_cap and g >= wp.int64(0) and g + wp.int64(1) < wp.int64(edge_vals.shape[0]):
            e0 = int(g)
            edge_vals[e0] = t_last
            is_left[e0] = True
            edge_vals[e0 + 1] = t_next
            is_right[e0 + 1] = True
            e1 = e0 + 2
    else:
        if n_edges >= wp.int64(1) and n_edges < edge_cap and g >= wp.int64(1) and g < wp.int64(edge_vals.shape[0]):
            e0 = int(g)
            edge_vals[e0] = t_next
            is_right[e0] = True
            is_left[e0 - 1] = True
            e1 = e0 + 1
    gs = sample_start + n_samples
    if n_samples < sample_cap and gs >= wp.int64(0) and gs < wp.int64(sample_vals.shape[0]):
        k0 = int(gs)
        sample_vals[k0] = (t_next + t_last) * type(t_last)(0.5)
        k1 = k0 + 1
    return e0, e1, k0, k1


@wp.kernel(enable_backward=False)
def traverse_grids_count_kernel(
    ray_offset: int,
    rays_o: wp.array2d(dtype=Any),
    rays_d: wp.array2d(dtype=Any),
    rays_mask: wp.array(dtype=wp.bool),
    has_mask: int,
    binaries: wp.array(dtype=wp.bool),
    res_x: int,
    res_y: int,
    res_z: int,
    aabbs: wp.array2d(dtype=Any),
    t_sorted: wp.array2d(dtype=Any),
    t_indices: wp.array2d(dtype=wp.int64),
    hits: wp.array2d(dtype=wp.bool),
    near_planes: wp.array(dtype=Any),
    far_planes: wp.array(dtype=Any),
    step_size: Any,
    cone_angle: Any,
    steps_limit: int,
    inf: Any,
    # outputs
    edge_counts: wp.array(dtype=wp.int64),
    sample_counts: wp.array(dtype=wp.int64),
    termination: wp.array(dtype=Any),
    resume_f: wp.array2d(dtype=Any),
    resume_i: wp.array2d(dtype=wp.int32),
):
    """The count pass: ray ``r``'s edge and sample counts and its termination plane (the march
    position at its end), and its state at its first occupied voxel (``resume_f`` = t_last,
    pending, tdist; ``resume_i`` = event, voxel), where the fill passes start."""
    r = wp.tid() + ray_offset
    near = near_planes[r]
    far = far_planes[r]
    if (has_mask != 0 and not rays_mask[r]) or m_cells_empty(aabbs.shape[0], binaries.shape[0]):
        edge_counts[r] = wp.int64(0)
        sample_counts[r] = wp.int64(0)
        termination[r] = near
        return
    zero = rays_o.dtype(0.0)
    o, d, inv = ray_vectors(rays_o, rays_d, r)
    res = wp.vec3i(res_x, res_y, res_z)
    m = aabbs.shape[0]
    max_level = wp.min(m, hits.shape[1]) - 1
    limit = wp.int64(steps_limit)
    n_edges = wp.int64(0)
    n_samples = wp.int64(0)
    t_last = near
    continuous = int(0)
    alive = int(1)
    # with constant steps (cone_angle = 0) consecutive marches over empty space compose into
    # one march to the farthest target: it is deferred to the next occupied voxel (or the end)
    defer = int(0)
    if step_size > zero and cone_angle == zero:
        defer = 1
    pending = -inf
    saved = int(0)
    for i in range(t_sorted.shape[1] - 1):
        if alive == 0:
            break
        if limit > wp.int64(0) and n_samples >= limit:
            break  # (the ray ended inside an occupied voxel: nothing below changes t_last)
        ok, level, seg_min, seg_max = grid_segment(t_sorted, t_indices, hits, r, i, m, max_level, near, far)
        if ok == 0:
            continue
        if continuous == 0:
            t_last, pending, alive = skip_empty(t_last, pending, seg_min, step_size, cone_angle, defer)
            if alive == 0:
                break
        tdx, tdy, tdz, dlx, dly, dlz, stx, sty, stz, cx, cy, cz, ovx, ovy, ovz = dda_setup(o, d, inv, seg_min, seg_max,
                                                                                  aabbs, level, res)
        while True:
            if limit > wp.int64(0) and n_samples >= limit:
                break
            t_traverse = fmin_(fmin_(tdx, fmin_(tdy, tdz)), seg_max)
            if not binaries[voxel_index(level, cx, cy, cz, res, binaries.shape[0])]:  # empty voxel: move to its exit
                t_last, pending, alive = skip_empty(t_last, pending, t_traverse, step_size, cone_angle, defer)
                if alive == 0:
                    break
                continuous = 0
            else:  # occupied voxel: count its samples
                if saved == 0:
                    saved = 1
                    resume_f[r, 0] = t_last
                    resume_f[r, 1] = pending
                    resume_f[r, 2] = tdx
                    resume_f[r, 3] = tdy
                    resume_f[r, 4] = tdz
                    resume_i[r, 0] = wp.int32(i)
                    resume_i[r, 1] = wp.int32(cx)
                    resume_i[r, 2] = wp.int32(cy)
                    resume_i[r, 3] = wp.int32(cz)
                if defer != 0:  # the deferred march over the empty space before it, then its run of steps
                    t_last, pending, alive = flush_pending(t_last, pending, step_size, cone_angle, inf)
                    if alive == 0:
                        break
                    t_last, continuous, n_edges, n_samples, alive = count_run(t_last, t_traverse, continuous,
                                                                             n_edges, n_samples, limit, step_size,
                                                                             cone_angle)
                    if alive == 0:
                        break
                while defer == 0:
                    if limit > wp.int64(0) and n_samples >= limit:
                        break
                    t_next, go, alive = next_step(t_last, t_traverse, step_size, cone_angle)
                    if go == 0:
                        break
                    n_edges += wp.int64(2 - continuous)
                    n_samples += wp.int64(1)
                    continuous = 1
                    t_last = t_next
                    if t_next >= t_traverse:
                        break
                if alive == 0:
                    break
            # step to the next voxel (nerfacc's single_traversal; ties go to the later axis)
            done = int(0)
            if tdx < tdy and tdx < tdz:
                tdx, cx, done = dda_axis(tdx, dlx, stx, cx, ovx)
            elif tdy < tdz:
                tdy, cy, done = dda_axis(tdy, dly, sty, cy, ovy)
            else:
                tdz, cz, done = dda_axis(tdz, dlz, stz, cz, ovz)
            if done != 0:
                break
    if defer != 0 and alive != 0:
        t_last, pending, alive = flush_pending(t_last, pending, step_size, cone_angle, inf)
    edge_counts[r] = n_edges
    sample_counts[r] = n_samples
    termination[r] = t_last


@wp.kernel(enable_backward=False)
def traverse_grids_fill_kernel(
    ray_offset: int,
    rays_o: wp.array2d(dtype=Any),
    rays_d: wp.array2d(dtype=Any),
    rays_mask: wp.array(dtype=wp.bool),
    has_mask: int,
    binaries: wp.array(dtype=wp.bool),
    res_x: int,
    res_y: int,
    res_z: int,
    aabbs: wp.array2d(dtype=Any),
    t_sorted: wp.array2d(dtype=Any),
    t_indices: wp.array2d(dtype=wp.int64),
    hits: wp.array2d(dtype=wp.bool),
    near_planes: wp.array(dtype=Any),
    far_planes: wp.array(dtype=Any),
    step_size: Any,
    cone_angle: Any,
    steps_limit: int,
    inf: Any,
    edge_starts: wp.array(dtype=wp.int64),
    edge_caps: wp.array(dtype=wp.int64),
    sample_starts: wp.array(dtype=wp.int64),
    sample_caps: wp.array(dtype=wp.int64),
    use_resume: int,
    resume_f: wp.array2d(dtype=Any),
    resume_i: wp.array2d(dtype=wp.int32),
    # outputs
    edge_vals: wp.array(dtype=Any),
    is_left: wp.array(dtype=wp.bool),
    is_right: wp.array(dtype=wp.bool),
    sample_vals: wp.array(dtype=Any),
):
    """The fill pass: ray ``r``'s edge values and flags from ``edge_starts[r]`` and its sample
    midpoints from ``sample_starts[r]``, never past its caps or the buffers, from its saved
    state (``use_resume``) to its last counted sample. The ray indices and ``is_valid`` are
    the layout's (``ray_indices_kernel`` and the caller)."""
    r = wp.tid() + ray_offset
    near = near_planes[r]
    far = far_planes[r]
    if has_mask != 0 and not rays_mask[r]:
        return
    sample_cap = sample_caps[r]
    if sample_cap <= wp.int64(0) or m_cells_empty(aabbs.shape[0], binaries.shape[0]):
        return  # a ray without samples: nothing to write
    edge_start = edge_starts[r]
    edge_cap = edge_caps[r]
    sample_start = sample_starts[r]
    zero = rays_o.dtype(0.0)
    o, d, inv = ray_vectors(rays_o, rays_d, r)
    res = wp.vec3i(res_x, res_y, res_z)
    m = aabbs.shape[0]
    max_level = wp.min(m, hits.shape[1]) - 1
    limit = wp.int64(steps_limit)
    n_edges = wp.int64(0)
    n_samples = wp.int64(0)
    t_last = near
    continuous = int(0)
    alive = int(1)
    defer = int(0)
    if step_size > zero and cone_angle == zero:
        defer = 1
    pending = -inf
    resumed = int(0)
    i_first = int(0)
    if use_resume != 0:
        resumed = 1
        i_first = wp.clamp(int(resume_i[r, 0]), 0, wp.max(t_sorted.shape[1] - 1, 0))
    for i in range(i_first, t_sorted.shape[1] - 1):
        if alive == 0:
            break
        if limit > wp.int64(0) and n_samples >= limit:
            break
        ok, level, seg_min, seg_max = grid_segment(t_sorted, t_indices, hits, r, i, m, max_level, near, far)
        if ok == 0:
            continue
        if resumed != 0:
            t_last = resume_f[r, 0]
            pending = resume_f[r, 1]
        elif continuous == 0:
            t_last, pending, alive = skip_empty(t_last, pending, seg_min, step_size, cone_angle, defer)
            if alive == 0:
                break
        tdx, tdy, tdz, dlx, dly, dlz, stx, sty, stz, cx, cy, cz, ovx, ovy, ovz = dda_setup(o, d, inv, seg_min, seg_max,
                                                                                  aabbs, level, res)
        if resumed != 0:
            tdx = resume_f[r, 2]
            tdy = resume_f[r, 3]
            tdz = resume_f[r, 4]
            cx = int(resume_i[r, 1])
            cy = int(resume_i[r, 2])
            cz = int(resume_i[r, 3])
            resumed = 0
        while True:
            if limit > wp.int64(0) and n_samples >= limit:
                break
            t_traverse = fmin_(fmin_(tdx, fmin_(tdy, tdz)), seg_max)
            if not binaries[voxel_index(level, cx, cy, cz, res, binaries.shape[0])]:  # empty voxel: move to its exit
                t_last, pending, alive = skip_empty(t_last, pending, t_traverse, step_size, cone_angle, defer)
                if alive == 0:
                    break
                continuous = 0
            else:  # occupied voxel: write its samples
                if defer != 0:
                    t_last, pending, alive = flush_pending(t_last, pending, step_size, cone_angle, inf)
                    if alive == 0:
                        break
                    t_last, continuous, n_edges, n_samples, alive, e0, k0 = fill_run(
                        t_last, t_traverse, continuous, n_edges, n_samples, edge_start, edge_cap, sample_start,
                        sample_cap, limit, step_size, cone_angle, edge_vals, is_left, is_right, sample_vals)
                    if alive == 0:
                        break
                    if n_samples >= sample_cap:
                        alive = 0  # the ray's last counted sample is written
                        break
                while defer == 0:
                    if limit > wp.int64(0) and n_samples >= limit:
                        break
                    t_next, go, alive = next_step(t_last, t_traverse, step_size, cone_angle)
                    if go == 0:
                        break
                    e0, e1, k0, k1 = fill_step(t_last, t_next, continuous, n_edges, n_samples, edge_start,
                                               edge_cap, sample_start, sample_cap, edge_vals, is_left, is_right,
                                               sample_vals)
                    n_edges += wp.int64(2 - continuous)
                    n_samples += wp.int64(1)
                    continuous = 1
                    t_last = t_next
                    if n_samples >= sample_cap:
                        alive = 0  # the ray's last counted sample is written: nothing more to do
                        break
                    if t_next >= t_traverse:
                        break
                if alive == 0:
                    break
            # step to the next voxel (nerfacc's single_traversal; ties go to the later axis)
            done = int(0)
            if tdx < tdy and tdx < tdz:
                tdx, cx, done = dda_axis(tdx, dlx, stx, cx, ovx)
            elif tdy < tdz:
                tdy, cy, done = dda_axis(tdy, dly, sty, cy, ovy)
            else:
                tdz, cz, done = dda_axis(tdz, dlz, stz, cz, ovz)
            if done != 0:
                break


@wp.kernel(enable_backward=False)
def traverse_grids_single_pass_kernel(
    ray_offset: int,
    rays_o: wp.array2d(dtype=Any),
    rays_d: wp.array2d(dtype=Any),
    rays_mask: wp.array(dtype=wp.bool),
    has_mask: int,
    binaries: wp.array(dtype=wp.bool),
    res_x: int,
    res_y: int,
    res_z: int,
    aabbs: wp.array2d(dtype=Any),
    t_sorted: wp.array2d(dtype=Any),
    t_indices: wp.array2d(dtype=wp.int64),
    hits: wp.array2d(dtype=wp.bool),
    near_planes: wp.array(dtype=Any),
    far_planes: wp.array(dtype=Any),
    step_size: Any,
    cone_angle: Any,
    steps_limit: int,
    inf: Any,
    edge_starts: wp.array(dtype=wp.int64),
    edge_caps: wp.array(dtype=wp.int64),
    sample_starts: wp.array(dtype=wp.int64),
    sample_caps: wp.array(dtype=wp.int64),
    # outputs
    edge_counts: wp.array(dtype=wp.int64),
    sample_counts: wp.array(dtype=wp.int64),
    termination: wp.array(dtype=Any),
    edge_vals: wp.array(dtype=Any),
    edge_rays: wp.array(dtype=wp.int64),
    is_left: wp.array(dtype=wp.bool),
    is_right: wp.array(dtype=wp.bool),
    sample_vals: wp.array(dtype=Any),
    sample_rays: wp.array(dtype=wp.int64),
    is_valid: wp.array(dtype=wp.bool),
):
    """The single over-allocated pass (nerfacc's): the fill pass over the whole ray, with the
    ray index of every entry it writes and ``is_valid``, and the count pass's counts and
    termination plane (the counts may exceed the caps: entries past them are not written)."""
    r = wp.tid() + ray_offset
    near = near_planes[r]
    far = far_planes[r]
    if (has_mask != 0 and not rays_mask[r]) or m_cells_empty(aabbs.shape[0], binaries.shape[0]):
        edge_counts[r] = wp.int64(0)
        sample_counts[r] = wp.int64(0)
        termination[r] = near
        return
    sample_cap = sample_caps[r]
    edge_start = edge_starts[r]
    edge_cap = edge_caps[r]
    sample_start = sample_starts[r]
    zero = rays_o.dtype(0.0)
    o, d, inv = ray_vectors(rays_o, rays_d, r)
    res = wp.vec3i(res_x, res_y, res_z)
    m = aabbs.shape[0]
    max_level = wp.min(m, hits.shape[1]) - 1
    limit = wp.int64(steps_limit)
    n_edges = wp.int64(0)
    n_samples = wp.int64(0)
    t_last = near
    continuous = int(0)
    alive = int(1)
    defer = int(0)
    if step_size > zero and cone_angle == zero:
        defer = 1
    pending = -inf
    for i in range(t_sorted.shape[1] - 1):
        if alive == 0:
            break
        if limit > wp.int64(0) and n_samples >= limit:
            break
        ok, level, seg_min, seg_max = grid_segment(t_sorted, t_indices, hits, r, i, m, max_level, near, far)
        if ok == 0:
            continue
        if continuous == 0:
            t_last, pending, alive = skip_empty(t_last, pending, seg_min, step_size, cone_angle, defer)
            if alive == 0:
                break
        tdx, tdy, tdz, dlx, dly, dlz, stx, sty, stz, cx, cy, cz, ovx, ovy, ovz = dda_setup(o, d, inv, seg_min, seg_max,
                                                                                  aabbs, level, res)
        while True:
            if limit > wp.int64(0) and n_samples >= limit:
                break
            t_traverse = fmin_(fmin_(tdx, fmin_(tdy, tdz)), seg_max)
            if not binaries[voxel_index(level, cx, cy, cz, res, binaries.shape[0])]:  # empty voxel: move to its exit
                t_last, pending, alive = skip_empty(t_last, pending, t_traverse, step_size, cone_angle, defer)
                if alive == 0:
                    break
                continuous = 0
            else:  # occupied voxel: write its samples and their ray indices
                if defer != 0:
                    t_last, pending, alive = flush_pending(t_last, pending, step_size, cone_angle, inf)
                    if alive == 0:
                        break
                    t_last, continuous, n_edges, n_samples, alive, e0, k0 = fill_run(
                        t_last, t_traverse, continuous, n_edges, n_samples, edge_start, edge_cap, sample_start,
                        sample_cap, limit, step_size, cone_angle, edge_vals, is_left, is_right, sample_vals)
                    for e in range(e0, int(edge_start + n_edges)):
                        edge_rays[e] = wp.int64(r)
                    for k in range(k0, int(sample_start + n_samples)):
                        sample_rays[k] = wp.int64(r)
                        is_valid[k] = True
                    if alive == 0:
                        break
                while defer == 0:
                    if limit > wp.int64(0) and n_samples >= limit:
                        break
                    t_next, go, alive = next_step(t_last, t_traverse, step_size, cone_angle)
                    if go == 0:
                        break
                    e0, e1, k0, k1 = fill_step(t_last, t_next, continuous, n_edges, n_samples, edge_start,
                                               edge_cap, sample_start, sample_cap, edge_vals, is_left, is_right,
                                               sample_vals)
                    for e in range(e0, e1):
                        edge_rays[e] = wp.int64(r)
                    for k in range(k0, k1):
                        sample_rays[k] = wp.int64(r)
                        is_valid[k] = True
                    n_edges += wp.int64(2 - continuous)
                    n_samples += wp.int64(1)
                    continuous = 1
                    t_last = t_next
                    if t_next >= t_traverse:
                        break
                if alive == 0:
                    break
            # step to the next voxel (nerfacc's single_traversal; ties go to the later axis)
            done = int(0)
            if tdx < tdy and tdx < tdz:
                tdx, cx, done = dda_axis(tdx, dlx, stx, cx, ovx)
            elif tdy < tdz:
                tdy, cy, done = dda_axis(tdy, dly, sty, cy, ovy)
            else:
                tdz, cz, done = dda_axis(tdz, dlz, stz, cz, ovz)
            if done != 0:
                break
    if defer != 0 and alive != 0:
        t_last, pending, alive = flush_pending(t_last, pending, step_size, cone_angle, inf)
    edge_counts[r] = n_edges
    sample_counts[r] = n_samples
    termination[r] = t_last


@wp.kernel(enable_backward=False)
def traverse_grids_samples_kernel(
    ray_offset: int,
    rays_o: wp.array2d(dtype=Any),
    rays_d: wp.array2d(dtype=Any),
    rays_mask: wp.array(dtype=wp.bool),
    has_mask: int,
    binaries: wp.array(dtype=wp.bool),
    res_x: int,
    res_y: int,
    res_z: int,
    aabbs: wp.array2d(dtype=Any),
    t_sorted: wp.array2d(dtype=Any),
    t_indices: wp.array2d(dtype=wp.int64),
    hits: wp.array2d(dtype=wp.bool),
    near_planes: wp.array(dtype=Any),
    far_planes: wp.array(dtype=Any),
    step_size: Any,
    cone_angle: Any,
    steps_limit: int,
    inf: Any,
    sample_starts: wp.array(dtype=wp.int64),
    sample_caps: wp.array(dtype=wp.int64),
    use_resume: int,
    resume_f: wp.array2d(dtype=Any),
    resume_i: wp.array2d(dtype=wp.int32),
    # outputs
    t_starts: wp.array(dtype=Any),
    t_ends: wp.array(dtype=Any),
):
    """The fill pass writing each sample as its ``(start, end)`` pair from ``sample_starts[r]``
    (what the estimator needs), never past the ray's cap or the buffers."""
    r = wp.tid() + ray_offset
    near = near_planes[r]
    far = far_planes[r]
    if has_mask != 0 and not rays_mask[r]:
        return
    sample_cap = sample_caps[r]
    if sample_cap <= wp.int64(0) or m_cells_empty(aabbs.shape[0], binaries.shape[0]):
        return  # a ray without samples: nothing to write
    sample_start = sample_starts[r]
    n_buf = wp.int64(wp.min(t_starts.shape[0], t_ends.shape[0]))
    zero = rays_o.dtype(0.0)
    o, d, inv = ray_vectors(rays_o, rays_d, r)
    res = wp.vec3i(res_x, res_y, res_z)
    m = aabbs.shape[0]
    max_level = wp.min(m, hits.shape[1]) - 1
    limit = wp.int64(steps_limit)
    n_samples = wp.int64(0)
    t_last = near
    continuous = int(0)
    alive = int(1)
    defer = int(0)
    if step_size > zero and cone_angle == zero:
        defer = 1
    pending = -inf
    resumed = int(0)
    i_first = int(0)
    if use_resume != 0:
        resumed = 1
        i_first = wp.clamp(int(resume_i[r, 0]), 0, wp.max(t_sorted.shape[1] - 1, 0))
    for i in range(i_first, t_sorted.shape[1] - 1):
        if alive == 0:
            break
        if limit > wp.int64(0) and n_samples >= limit:
            break
        ok, level, seg_min, seg_max = grid_segment(t_sorted, t_indices, hits, r, i, m, max_level, near, far)
        if ok == 0:
            continue
        if resumed != 0:
            t_last = resume_f[r, 0]
            pending = resume_f[r, 1]
        elif continuous == 0:
            t_last, pending, alive = skip_empty(t_last, pending, seg_min, step_size, cone_angle, defer)
            if alive == 0:
                break
        tdx, tdy, tdz, dlx, dly, dlz, stx, sty, stz, cx, cy, cz, ovx, ovy, ovz = dda_setup(o, d, inv, seg_min, seg_max,
                                                                                  aabbs, level, res)
        if resumed != 0:
            tdx = resume_f[r, 2]
            tdy = resume_f[r, 3]
            tdz = resume_f[r, 4]
            cx = int(resume_i[r, 1])
            cy = int(resume_i[r, 2])
            cz = int(resume_i[r, 3])
            resumed = 0
        while True:
            if limit > wp.int64(0) and n_samples >= limit:
                break
            t_traverse = fmin_(fmin_(tdx, fmin_(tdy, tdz)), seg_max)
            if not binaries[voxel_index(level, cx, cy, cz, res, binaries.shape[0])]:  # empty voxel: move to its exit
                t_last, pending, alive = skip_empty(t_last, pending, t_traverse, step_size, cone_angle, defer)
                if alive == 0:
                    break
                continuous = 0
            else:  # occupied voxel: write its samples
                if defer != 0:  # a run of equal steps as (start, end) pairs
                    t_last, pending, alive = flush_pending(t_last, pending, step_size, cone_angle, inf)
                    if alive == 0:
                        break
                    room = sample_cap - n_samples
                    if limit > wp.int64(0):
                        room = wp.min(room, limit - n_samples)
                    gs = sample_start + n_samples
                    room = wp.min(room, n_buf - gs)
                    if gs < wp.int64(0):
                        room = wp.int64(0)
                    dt = calc_dt(t_last, cone_angle, step_size)
                    h = dt * rays_o.dtype(0.5)
                    k = int(gs)
                    k_end = k + int(wp.max(room, wp.int64(0)))
                    while k < k_end:
                        if not (t_last + h < t_traverse):
                            break
                        t_next = t_last + dt
                        if not (t_next > t_last):
                            alive = 0
                            break
                        t_starts[k] = t_last
                        t_ends[k] = t_next
                        k += 1
                        t_last = t_next
                    if wp.int64(k) > gs:
                        continuous = 1
                    n_samples += wp.int64(k) - gs
                    if alive == 0:
                        break
                    if n_samples >= sample_cap:
                        alive = 0  # the ray's last counted sample is written
                        break
                while defer == 0:
                    if limit > wp.int64(0) and n_samples >= limit:
                        break
                    t_next, go, alive = next_step(t_last, t_traverse, step_size, cone_angle)
                    if go == 0:
                        break
                    gs = sample_start + n_samples
                    if n_samples < sample_cap and gs >= wp.int64(0) and gs < n_buf:
                        t_starts[int(gs)] = t_last
                        t_ends[int(gs)] = t_next
                    n_samples += wp.int64(1)
                    continuous = 1
                    t_last = t_next
                    if n_samples >= sample_cap:
                        alive = 0  # the ray's last counted sample is written: nothing more to do
                        break
                    if t_next >= t_traverse:
                        break
                if alive == 0:
                    break
            # step to the next voxel (nerfacc's single_traversal; ties go to the later axis)
            done = int(0)
            if tdx < tdy and tdx < tdz:
                tdx, cx, done = dda_axis(tdx, dlx, stx, cx, ovx)
            elif tdy < tdz:
                tdy, cy, done = dda_axis(tdy, dly, sty, cy, ovy)
            else:
                tdz, cz, done = dda_axis(tdz, dlz, stz, cz, ovz)
            if done != 0:
                break


for _T in FLOAT_TYPES:
    _a = wp.array(dtype=_T)
    _a2 = wp.array2d(dtype=_T)
    wp.overload(ray_aabb_intersect_kernel, {"rays_o": _a2, "rays_d": _a2, "aabbs": _a2, "near": _T, "far": _T,
                                            "miss": _T, "t_mins": _a2, "t_maxs": _a2})
    wp.overload(compact_samples_kernel, {"t_starts": _a, "t_ends": _a, "kept_starts": _a, "kept_ends": _a})
    wp.overload(grid_intersections_kernel, {"rays_o": _a2, "rays_d": _a2, "aabbs": _a2, "inf": _T, "t_sorted": _a2})
    _march = dict(rays_o=_a2, rays_d=_a2, aabbs=_a2, t_sorted=_a2, near_planes=_a, far_planes=_a, step_size=_T,
                  cone_angle=_T, inf=_T)
    wp.overload(traverse_grids_count_kernel, {**_march, "termination": _a, "resume_f": _a2})
    wp.overload(traverse_grids_fill_kernel, {**_march, "resume_f": _a2, "edge_vals": _a, "sample_vals": _a})
    wp.overload(traverse_grids_single_pass_kernel, {**_march, "termination": _a, "edge_vals": _a, "sample_vals": _a})
    wp.overload(traverse_grids_samples_kernel, {**_march, "resume_f": _a2, "t_starts": _a, "t_ends": _a})
