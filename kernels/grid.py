"""Occupancy-grid kernels: ray/box intersection and multi-level grid marching (nerfacc 0.5.3).

The arithmetic follows nerfacc's ``grid.cu`` operation by operation (same formulas, same
order, same comparisons), in the input's float type: float32 results are nerfacc's, float64
the same algorithm in double precision.

**Ray/box intersection** (``ray_box``): the slab method with ``inv = 1 / d`` per axis (so a
zero component gives ``+-inf``, and ``0 * inf = NaN`` where the origin lies on a slab plane;
NaN comparisons are false, exactly as in nerfacc). A pair hits when the slabs overlap
(touching counts) and ``t_max > 0``; then ``t_min = fmax(t_min, near)``,
``t_max = fmin(t_max, far)`` (``fmin``/``fmax`` ignore a NaN argument, as C's do).

**Marching** (``traverse_grids_kernel``), per ray, over the sorted box entries/exits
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

One kernel serves the count pass (``mode 0``: edge and sample counts and the termination
plane of every ray), the fill pass (``mode 1``: writes a ray's edge values, edge flags and
sample values at its ``starts``, never past its ``caps`` or the buffers; the ray indices and
``is_valid`` are then the layout's, written by ``ray_indices_kernel`` and the caller) and the
single over-allocated pass (``mode 2``: fill, ray indices and ``is_valid``
included, plus counts and termination planes); ``mode 3`` is the fill pass writing each
sample as its ``(start, end)`` pair instead of edges (what the estimator needs). The passes
run the same code, so the fill pass writes exactly the counted entries.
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


@wp.kernel(enable_backward=False)
def traverse_grids_kernel(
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
    mode: int,
    edge_starts: wp.array(dtype=wp.int64),
    edge_caps: wp.array(dtype=wp.int64),
    sample_starts: wp.array(dtype=wp.int64),
    sample_caps: wp.array(dtype=wp.int64),
    use_resume: int,
    resume_f: wp.array2d(dtype=Any),
    resume_i: wp.array2d(dtype=wp.int32),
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
    """March one ray through the grids (see the module docstring). ``mode`` 0 counts, 1 fills,
    2 fills and counts, 3 fills samples as ``(start, end)`` pairs (into ``edge_vals`` and
    ``sample_vals``, indexed by sample); ``steps_limit > 0`` caps the samples of the ray."""
    r = wp.tid() + ray_offset
    near = near_planes[r]
    far = far_planes[r]
    counting = mode == 0 or mode == 2
    filling = mode != 0
    if has_mask != 0:
        if not rays_mask[r]:
            if counting:
                edge_counts[r] = wp.int64(0)
                sample_counts[r] = wp.int64(0)
                termination[r] = near
            return
    edge_start = wp.int64(0)
    edge_cap = wp.int64(0)
    sample_start = wp.int64(0)
    sample_cap = wp.int64(0)
    if filling:
        sample_cap = sample_caps[r]
        if (mode == 1 or mode == 3) and sample_cap <= wp.int64(0):
            return  # a ray without samples: nothing to write
        edge_start = edge_starts[r]
        edge_cap = edge_caps[r]
        sample_start = sample_starts[r]
    if m_cells_empty(aabbs.shape[0], binaries.shape[0]):
        if counting:
            edge_counts[r] = wp.int64(0)
            sample_counts[r] = wp.int64(0)
            termination[r] = near
        return
    n_edge_buf = wp.int64(edge_vals.shape[0])
    n_sample_buf = wp.int64(sample_vals.shape[0])

    zero = rays_o.dtype(0.0)
    one = rays_o.dtype(1.0)
    half = rays_o.dtype(0.5)
    eps = rays_o.dtype(1e-6)
    ox = rays_o[r, 0]
    oy = rays_o[r, 1]
    oz = rays_o[r, 2]
    dx = rays_d[r, 0]
    dy = rays_d[r, 1]
    dz = rays_d[r, 2]
    ix = one / dx
    iy = one / dy
    iz = one / dz
    m = aabbs.shape[0]
    max_level = wp.min(m, hits.shape[1]) - 1
    cells = res_x * res_y * res_z
    n_cells = binaries.shape[0]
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
    never = wp.int64(9223372036854775807)

    # The count pass saves each ray's state at its first occupied voxel (resume_f, resume_i);
    # the fill pass starts there instead of marching the empty stretch before it again.
    saved = int(0)
    resumed = int(0)
    i_first = int(0)
    if use_resume != 0 and (mode == 1 or mode == 3):
        resumed = 1
        i_first = wp.clamp(int(resume_i[r, 0]), 0, wp.max(t_sorted.shape[1] - 1, 0))
    for i in range(i_first, t_sorted.shape[1] - 1):
        if alive == 0:
            break
        if limit > wp.int64(0) and n_samples >= limit:
            break  # (the ray ended inside an occupied voxel: nothing below changes t_last)
        t_index = t_indices[r, i]
        level = wp.min(level_of(t_index, m), max_level)
        if not hits[r, level]:
            continue
        if t_index >= wp.int64(m):  # leaving this box: is the ray still inside the next one?
            t_next_index = t_indices[r, i + 1]
            if t_next_index < wp.int64(m):
                continue
            level = wp.min(level_of(t_next_index, m), max_level)
            if not hits[r, level]:
                continue
        seg_min = fmax_(t_sorted[r, i], near)
        seg_max = fmin_(t_sorted[r, i + 1], far)
        if not (seg_min < seg_max):
            continue
        if not (wp.isfinite(seg_min) and wp.isfinite(seg_max)):
            continue
        if resumed != 0:
            t_last = resume_f[r, 0]
            pending = resume_f[r, 1]
        elif continuous == 0:
            if step_size <= zero:
                t_last = seg_min
            elif defer != 0:  # march until the midpoint is past the segment start (deferred)
                pending = fmax_(pending, seg_min)
            else:
                dt = calc_dt(t_last, cone_angle, step_size)
                t_last, n_skip, stall = march_to(t_last, dt, seg_min, never)
                if stall != 0:
                    alive = 0
                    break

        tdx, dlx, stx, cx, ovx = axis_setup(ox, dx, ix, seg_min, seg_max, aabbs[level, 0], aabbs[level, 3], res_x,
                                            eps)
        tdy, dly, sty, cy, ovy = axis_setup(oy, dy, iy, seg_min, seg_max, aabbs[level, 1], aabbs[level, 4], res_y,
                                            eps)
        tdz, dlz, stz, cz, ovz = axis_setup(oz, dz, iz, seg_min, seg_max, aabbs[level, 2], aabbs[level, 5], res_z,
                                            eps)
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
            cell = level * cells + (cx * res_y + cy) * res_z + cz
            cell = wp.clamp(cell, 0, n_cells - 1)
            if not binaries[cell]:  # empty voxel: move to its exit
                if step_size <= zero:
                    t_last = t_traverse
                elif defer != 0:
                    pending = fmax_(pending, t_traverse)
                else:
                    dt = calc_dt(t_last, cone_angle, step_size)
                    t_last, n_skip, stall = march_to(t_last, dt, t_traverse, never)
                    if stall != 0:
                        alive = 0
                        break
                continuous = 0
            else:  # occupied voxel: emit its samples
                if use_resume != 0 and mode == 0 and saved == 0:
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
                if defer != 0 and pending > t_last:  # the deferred march over the empty space before it
                    dt = calc_dt(t_last, cone_angle, step_size)
                    t_last, n_skip, stall = march_to(t_last, dt, pending, never)
                    pending = -inf
                    if stall != 0:
                        alive = 0
                        break
                if defer != 0 and not filling:  # count a run of equal steps at once
                    room = never
                    if limit > wp.int64(0):
                        room = limit - n_samples
                    dt = calc_dt(t_last, cone_angle, step_size)
                    t_last, n_run, stall = march_to(t_last, dt, t_traverse, room)
                    if n_run > wp.int64(0):
                        if continuous == 0:
                            n_edges += wp.int64(1)
                        n_edges += n_run
                        n_samples += n_run
                        continuous = 1
                    if stall != 0:
                        alive = 0
                        break
                if defer != 0 and mode == 3:  # a run of equal steps as (start, end) pairs
                    room = sample_cap - n_samples
                    if limit > wp.int64(0):
                        room = wp.min(room, limit - n_samples)
                    gs = sample_start + n_samples
                    room = wp.min(room, wp.min(n_sample_buf, n_edge_buf) - gs)
                    if gs < wp.int64(0):
                        room = wp.int64(0)
                    dt = calc_dt(t_last, cone_angle, step_size)
                    h = dt * half
                    k = int(gs)
                    k_end = k + int(wp.max(room, wp.int64(0)))
                    while k < k_end:
                        if not (t_last + h < t_traverse):
                            break
                        t_next = t_last + dt
                        if not (t_next > t_last):
                            alive = 0
                            break
                        edge_vals[k] = t_last
                        sample_vals[k] = t_next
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
                elif defer != 0 and filling:  # write a run of equal steps, capacity checked once
                    room = sample_cap - n_samples
                    if limit > wp.int64(0):
                        room = wp.min(room, limit - n_samples)
                    ge = edge_start + n_edges
                    gs = sample_start + n_samples
                    first = wp.int64(1)
                    if continuous == 0:
                        first = wp.int64(2)
                    room = wp.min(room, wp.min(edge_cap - n_edges, n_edge_buf - ge) - first + wp.int64(1))
                    room = wp.min(room, n_sample_buf - gs)
                    if gs < wp.int64(0) or ge < wp.int64(0) or (continuous != 0 and (ge < wp.int64(1) or
                                                                                   n_edges < wp.int64(1))):
                        room = wp.int64(0)
                    dt = calc_dt(t_last, cone_angle, step_size)
                    h = dt * half
                    e = int(ge)
                    k = int(gs)
                    k_end = k + int(wp.max(room, wp.int64(0)))
                    while k < k_end:
                        if not (t_last + h < t_traverse):
                            break
                        t_next = t_last + dt
                        if not (t_next > t_last):
                            alive = 0
                            break
                        if continuous == 0:
                            edge_vals[e] = t_last
                            is_left[e] = True
                            if mode == 2:
                                edge_rays[e] = wp.int64(r)
                            e += 1
                            continuous = 1
                        else:
                            is_left[e - 1] = True
                        edge_vals[e] = t_next
                        is_right[e] = True
                        sample_vals[k] = (t_next + t_last) * half
                        if mode == 2:
                            edge_rays[e] = wp.int64(r)
                            sample_rays[k] = wp.int64(r)
                            is_valid[k] = True
                        e += 1
                        k += 1
                        t_last = t_next
                    n_samples += wp.int64(k) - gs
                    n_edges = wp.int64(e) - edge_start
                    if alive == 0:
                        break
                    if mode == 1 and n_samples >= sample_cap:
                        alive = 0  # the ray's last counted sample is written
                        break
                while defer == 0:
                    if limit > wp.int64(0) and n_samples >= limit:
                        break
                    t_next = t_traverse
                    if step_size <= zero:
                        if not (t_next > t_last):
                            break  # zero-length interval: not emitted
                    else:
                        dt = calc_dt(t_last, cone_angle, step_size)
                        if t_last + dt * half >= t_traverse:
                            break
                        t_next = t_last + dt
                        if not (t_next > t_last):
                            alive = 0
                            break
                    if mode == 3:
                        gs = sample_start + n_samples
                        if n_samples < sample_cap and gs >= wp.int64(0) and gs < wp.min(n_sample_buf, n_edge_buf):
                            edge_vals[int(gs)] = t_last
                            sample_vals[int(gs)] = t_next
                    elif filling:
                        if continuous == 0:
                            g = edge_start + n_edges
                            if n_edges + wp.int64(1) < edge_cap and g >= wp.int64(0) and g + wp.int64(1) < n_edge_buf:
                                gi = int(g)
                                edge_vals[gi] = t_last
                                is_left[gi] = True
                                edge_vals[gi + 1] = t_next
                                is_right[gi + 1] = True
                                if mode == 2:
                                    edge_rays[gi] = wp.int64(r)
                                    edge_rays[gi + 1] = wp.int64(r)
                        else:
                            g = edge_start + n_edges
                            if n_edges >= wp.int64(1) and n_edges < edge_cap and g >= wp.int64(1) and g < n_edge_buf:
                                gi = int(g)
                                edge_vals[gi] = t_next
                                is_right[gi] = True
                                is_left[gi - 1] = True
                                if mode == 2:
                                    edge_rays[gi] = wp.int64(r)
                        gs = sample_start + n_samples
                        if n_samples < sample_cap and gs >= wp.int64(0) and gs < n_sample_buf:
                            gi = int(gs)
                            sample_vals[gi] = (t_next + t_last) * half
                            if mode == 2:
                                sample_rays[gi] = wp.int64(r)
                                is_valid[gi] = True
                    if continuous == 0:
                        n_edges += wp.int64(2)
                    else:
                        n_edges += wp.int64(1)
                    n_samples += wp.int64(1)
                    continuous = 1
                    t_last = t_next
                    if (mode == 1 or mode == 3) and n_samples >= sample_cap:
                        alive = 0  # the ray's last counted sample is written: nothing more to do
                        break
                    if t_next >= t_traverse:
                        break
                if alive == 0:
                    break
            # step to the next voxel (nerfacc's single_traversal; ties go to the later axis). An
            # axis without direction has index == exit index: stepping it ends the segment.
            if tdx < tdy and tdx < tdz:
                if stx == 0:
                    break
                cx += stx
                tdx += dlx
                if (stx > 0 and cx >= ovx) or (stx < 0 and cx <= ovx):
                    break
            elif tdy < tdz:
                if sty == 0:
                    break
                cy += sty
                tdy += dly
                if (sty > 0 and cy >= ovy) or (sty < 0 and cy <= ovy):
                    break
            else:
                if stz == 0:
                    break
                cz += stz
                tdz += dlz
                if (stz > 0 and cz >= ovz) or (stz < 0 and cz <= ovz):
                    break

    if defer != 0 and alive != 0:
        dt = calc_dt(t_last, cone_angle, step_size)
        t_last, n_skip, stall = march_to(t_last, dt, pending, never)
    if counting:
        edge_counts[r] = n_edges
        sample_counts[r] = n_samples
        termination[r] = t_last


for _T in FLOAT_TYPES:
    _a = wp.array(dtype=_T)
    _a2 = wp.array2d(dtype=_T)
    wp.overload(ray_aabb_intersect_kernel, {"rays_o": _a2, "rays_d": _a2, "aabbs": _a2, "near": _T, "far": _T,
                                            "miss": _T, "t_mins": _a2, "t_maxs": _a2})
    wp.overload(compact_samples_kernel, {"t_starts": _a, "t_ends": _a, "kept_starts": _a, "kept_ends": _a})
    wp.overload(grid_intersections_kernel, {"rays_o": _a2, "rays_d": _a2, "aabbs": _a2, "inf": _T, "t_sorted": _a2})
    wp.overload(traverse_grids_kernel, {"rays_o": _a2, "rays_d": _a2, "aabbs": _a2, "t_sorted": _a2,
                                        "near_planes": _a, "far_planes": _a, "step_size": _T, "cone_angle": _T,
                                        "resume_f": _a2,
                                        "inf": _T, "termination": _a, "edge_vals": _a, "sample_vals": _a})
