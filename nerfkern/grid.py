"""Ray/box intersection and multi-level occupancy-grid marching (nerfacc 0.5.3's ``grid``), as
torch custom ops over Warp kernels (:mod:`nerfkern.kernels.grid`), on the CPU and CUDA, in
float32 and float64.

``traverse_grids`` sizes its outputs exactly: a count pass marches every ray and counts its
edges and samples, an exclusive sum gives each ray's place in the output, and a fill pass
marches again and writes there (two launches of one kernel, so they agree; the fill pass
also never writes past a ray's counted share). ``over_allocate=True`` (with
``traverse_steps_limit``) replaces both by one pass into buffers of ``traverse_steps_limit``
samples per ray, as in nerfacc.
"""

from __future__ import annotations

import numbers
from typing import Optional, Tuple

import torch
from torch import Tensor

from nerfkern import _checks as C
from nerfkern._launch import arr, empty_output, launch, scalar
from nerfkern._op import KernelOp
from nerfkern.data_specs import RayIntervals, RaySamples
from nerfkern.kernels import grid as K

__all__ = ["ray_aabb_intersect", "traverse_grids"]

_INF = float("inf")


def _work(n_rays: int) -> int:
    """Work estimate for splitting a CPU launch: a marched ray costs about as much as a few
    dozen samples of a compositing kernel."""
    return n_rays * 64


# ------------------------------------------------------------------------ custom ops


def _ray_aabb_forward(rays_o: Tensor, rays_d: Tensor, aabbs: Tensor, near_plane: float, far_plane: float,
                      miss_value: float) -> Tuple[Tensor, Tensor, Tensor]:
    n, m = rays_o.shape[0], aabbs.shape[0]
    t_mins = rays_o.new_empty((n, m))
    t_maxs = rays_o.new_empty((n, m))
    hits = torch.empty((n, m), dtype=torch.bool, device=rays_o.device)
    dt = rays_o.dtype
    launch(K.ray_aabb_intersect_kernel, n,
           [arr(rays_o), arr(rays_d), arr(aabbs), scalar(near_plane, dt), scalar(far_plane, dt), scalar(miss_value, dt),
            arr(t_mins), arr(t_maxs), arr(hits)], rays_o.device, n * max(m, 1) * 4)
    return t_mins, t_maxs, hits


_ray_aabb = KernelOp("ray_aabb_intersect", _ray_aabb_forward, outputs=("t_mins", "t_maxs", "hits"))


def _grid_intersections_forward(rays_o: Tensor, rays_d: Tensor, aabbs: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    n, m = rays_o.shape[0], aabbs.shape[0]
    t_sorted = rays_o.new_empty((n, 2 * m))
    t_indices = torch.empty((n, 2 * m), dtype=torch.int64, device=rays_o.device)
    hits = torch.empty((n, m), dtype=torch.bool, device=rays_o.device)
    launch(K.grid_intersections_kernel, n,
           [arr(rays_o), arr(rays_d), arr(aabbs), scalar(_INF, rays_o.dtype), arr(t_sorted), arr(t_indices), arr(hits)],
           rays_o.device, n * max(m, 1) * 8)
    return t_sorted, t_indices, hits


_grid_intersections = KernelOp("grid_intersections", _grid_intersections_forward,
                               outputs=("t_sorted", "t_indices", "hits"))


def _march_args(rays_o, rays_d, rays_mask, binaries, aabbs, t_sorted, t_indices, hits, near_planes, far_planes,
                step_size, cone_angle, steps_limit):
    """The arguments every march kernel starts with (after ``ray_offset``)."""
    dt = rays_o.dtype
    return [arr(rays_o), arr(rays_d), arr(rays_mask), int(rays_mask.shape[0] > 0), arr(binaries.reshape(-1)),
            binaries.shape[1], binaries.shape[2], binaries.shape[3], arr(aabbs), arr(t_sorted), arr(t_indices),
            arr(hits), arr(near_planes), arr(far_planes), scalar(step_size, dt), scalar(cone_angle, dt), steps_limit,
            scalar(_INF, dt)]


def _traverse_count_forward(rays_o: Tensor, rays_d: Tensor, rays_mask: Tensor, binaries: Tensor, aabbs: Tensor,
                            t_sorted: Tensor, t_indices: Tensor, hits: Tensor, near_planes: Tensor,
                            far_planes: Tensor, step_size: float, cone_angle: float,
                            steps_limit: int) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    n = rays_o.shape[0]
    edge_counts = torch.empty((n,), dtype=torch.int64, device=rays_o.device)
    sample_counts = torch.empty((n,), dtype=torch.int64, device=rays_o.device)
    termination = rays_o.new_empty((n,))
    # each ray's march state at its first occupied voxel (written for rays that have one)
    resume_f = rays_o.new_zeros((n, 5))
    resume_i = torch.zeros((n, 4), dtype=torch.int32, device=rays_o.device)
    launch(K.traverse_grids_count_kernel, n,
           _march_args(rays_o, rays_d, rays_mask, binaries, aabbs, t_sorted, t_indices, hits, near_planes, far_planes,
                       step_size, cone_angle, steps_limit)
           + [arr(edge_counts), arr(sample_counts), arr(termination), arr(resume_f), arr(resume_i)],
           rays_o.device, _work(n))
    return edge_counts, sample_counts, termination, resume_f, resume_i


_traverse_count = KernelOp("traverse_grids_count", _traverse_count_forward,
                           outputs=("edge_counts", "sample_counts", "termination", "resume_f", "resume_i"))


def _traverse_fill_forward(rays_o: Tensor, rays_d: Tensor, rays_mask: Tensor, binaries: Tensor, aabbs: Tensor,
                           t_sorted: Tensor, t_indices: Tensor, hits: Tensor, near_planes: Tensor, far_planes: Tensor,
                           step_size: float, cone_angle: float, steps_limit: int, edge_starts: Tensor,
                           edge_caps: Tensor, sample_starts: Tensor, sample_caps: Tensor, resume_f: Tensor,
                           resume_i: Tensor, n_edges: int, n_samples: int, over_allocate: bool) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor,
                                                                         Tensor, Tensor, Tensor, Tensor]:
    device = rays_o.device
    n = rays_o.shape[0] if over_allocate else 0
    if over_allocate:  # unused slots stay zero / False, as in nerfacc
        edge_vals, sample_vals = rays_o.new_zeros((n_edges,)), rays_o.new_zeros((n_samples,))
        edge_rays = torch.zeros((n_edges,), dtype=torch.int64, device=device)
        sample_rays = torch.zeros((n_samples,), dtype=torch.int64, device=device)
        is_valid = torch.zeros((n_samples,), dtype=torch.bool, device=device)
    else:  # the kernel writes every value (large CPU buffers get huge pages: fewer first-touch faults)
        edge_vals = empty_output((n_edges,), rays_o.dtype, device)
        sample_vals = empty_output((n_samples,), rays_o.dtype, device)
        edge_rays = empty_output((n_edges,), torch.int64, device)
        sample_rays = empty_output((n_samples,), torch.int64, device)
        for starts, caps, out in ((edge_starts, edge_caps, edge_rays), (sample_starts, sample_caps, sample_rays)):
            launch(K.ray_indices_kernel, rays_o.shape[0], [arr(starts), arr(caps), arr(out)], device, out.shape[0])
        is_valid = torch.ones((n_samples,), dtype=torch.bool, device=device)
    is_left = torch.zeros((n_edges,), dtype=torch.bool, device=device)
    is_right = torch.zeros((n_edges,), dtype=torch.bool, device=device)
    edge_counts = torch.empty((n,), dtype=torch.int64, device=device)
    sample_counts = torch.empty((n,), dtype=torch.int64, device=device)
    termination = rays_o.new_empty((n,))
    march = _march_args(rays_o, rays_d, rays_mask, binaries, aabbs, t_sorted, t_indices, hits, near_planes,
                        far_planes, step_size, cone_angle, steps_limit)
    caps = [arr(edge_starts), arr(edge_caps), arr(sample_starts), arr(sample_caps)]
    if over_allocate:
        launch(K.traverse_grids_single_pass_kernel, rays_o.shape[0],
               march + caps + [arr(edge_counts), arr(sample_counts), arr(termination), arr(edge_vals), arr(edge_rays),
                               arr(is_left), arr(is_right), arr(sample_vals), arr(sample_rays), arr(is_valid)],
               device, _work(rays_o.shape[0]))
    else:
        launch(K.traverse_grids_fill_kernel, rays_o.shape[0],
               march + caps + [int(resume_f.shape[0] == rays_o.shape[0]), arr(resume_f), arr(resume_i), arr(edge_vals),
                               arr(is_left), arr(is_right), arr(sample_vals)],
               device, _work(rays_o.shape[0]))
    return (edge_vals, edge_rays, is_left, is_right, sample_vals, sample_rays, is_valid, edge_counts, sample_counts,
            termination)


_traverse_fill = KernelOp("traverse_grids_fill", _traverse_fill_forward,
                          outputs=("edge_vals", "edge_rays", "is_left", "is_right", "sample_vals", "sample_rays",
                                   "is_valid", "edge_counts", "sample_counts", "termination"))


def _traverse_samples_forward(rays_o: Tensor, rays_d: Tensor, rays_mask: Tensor, binaries: Tensor, aabbs: Tensor,
                              t_sorted: Tensor, t_indices: Tensor, hits: Tensor, near_planes: Tensor,
                              far_planes: Tensor, step_size: float, cone_angle: float, steps_limit: int,
                              sample_starts: Tensor, sample_caps: Tensor, resume_f: Tensor, resume_i: Tensor,
                              n_samples: int) -> Tuple[Tensor, Tensor, Tensor]:
    device = rays_o.device
    t_starts = empty_output((n_samples,), rays_o.dtype, device)
    t_ends = empty_output((n_samples,), rays_o.dtype, device)
    ray_indices = empty_output((n_samples,), torch.int64, device)
    launch(K.traverse_grids_samples_kernel, rays_o.shape[0],
           _march_args(rays_o, rays_d, rays_mask, binaries, aabbs, t_sorted, t_indices, hits, near_planes, far_planes,
                       step_size, cone_angle, steps_limit)
           + [arr(sample_starts), arr(sample_caps), int(resume_f.shape[0] == rays_o.shape[0]), arr(resume_f),
              arr(resume_i), arr(t_starts), arr(t_ends)],
           device, _work(rays_o.shape[0]))
    launch(K.ray_indices_kernel, rays_o.shape[0], [arr(sample_starts), arr(sample_caps), arr(ray_indices)], device,
           n_samples)
    return ray_indices, t_starts, t_ends


_traverse_samples = KernelOp("traverse_grids_samples", _traverse_samples_forward,
                             outputs=("ray_indices", "t_starts", "t_ends"))


def _count_kept_forward(mask: Tensor, packed_info: Tensor) -> Tensor:
    kept = torch.empty((packed_info.shape[0],), dtype=torch.int64, device=mask.device)
    launch(K.count_kept_kernel, packed_info.shape[0], [arr(packed_info), arr(mask), arr(kept)], mask.device,
           mask.shape[0])
    return kept


_count_kept = KernelOp("count_kept", _count_kept_forward, outputs=("kept",))


def _compact_forward(mask: Tensor, packed_info: Tensor, out_starts: Tensor, t_starts: Tensor, t_ends: Tensor,
                     n_kept: int) -> Tuple[Tensor, Tensor, Tensor]:
    device = mask.device
    ray_indices = empty_output((n_kept,), torch.int64, device)
    kept_starts = empty_output((n_kept,), t_starts.dtype, device)
    kept_ends = empty_output((n_kept,), t_starts.dtype, device)
    launch(K.compact_samples_kernel, packed_info.shape[0],
           [arr(packed_info), arr(mask), arr(t_starts), arr(t_ends), arr(out_starts), arr(ray_indices),
            arr(kept_starts), arr(kept_ends)], device, mask.shape[0])
    return ray_indices, kept_starts, kept_ends


_compact = KernelOp("compact_samples", _compact_forward, outputs=("ray_indices", "t_starts", "t_ends"))


def compact_samples(mask: Tensor, packed_info: Tensor, ray_indices: Tensor, t_starts: Tensor,
                    t_ends: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """``(ray_indices[mask], t_starts[mask], t_ends[mask])`` for packed samples whose
    ``packed_info`` covers them in ray order (as :func:`march_intervals` gives them): one
    counting and one copying pass per ray instead of a ``nonzero`` and three gathers. Used
    by :meth:`nerfkern.OccGridEstimator.sampling`; the inputs are trusted (internal)."""
    if packed_info.shape[0] == 0:
        return ray_indices[:0], t_starts[:0], t_ends[:0]
    mask, packed_info = mask.contiguous(), packed_info.contiguous()
    kept = _count_kept(mask, packed_info)
    ends = torch.cumsum(kept, 0)
    n_kept = int(ends[-1])
    if n_kept == mask.shape[0]:
        return ray_indices, t_starts, t_ends
    return _compact(mask, packed_info, ends - kept, t_starts.contiguous(), t_ends.contiguous(), n_kept)


# ------------------------------------------------------------------------ validation


def _check_rays(rays_o, rays_d) -> int:
    for name, t in (("rays_o", rays_o), ("rays_d", rays_d)):
        if t.dim() != 2 or t.shape[1] != 3:
            raise ValueError(f"{name} must have shape [n_rays, 3], got {C.shape_str(t)}")
    if rays_d.shape[0] != rays_o.shape[0]:
        raise ValueError(f"rays_d must have one row per ray of rays_o ({rays_o.shape[0]}), got {rays_d.shape[0]}")
    return rays_o.shape[0]


def _check_aabbs(aabbs, m: Optional[int] = None) -> None:
    if aabbs.dim() != 2 or aabbs.shape[1] != 6 or (m is not None and aabbs.shape[0] != m):
        want = f"[{m}, 6] (one box per grid of binaries)" if m is not None else "[n_aabbs, 6]"
        raise ValueError(f"aabbs must have shape {want}, got {C.shape_str(aabbs)}")


def _check_real_or_nan(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    return float(value)


def _finite(checks: C.ValueChecks, name: str, x: Tensor) -> None:
    if checks.enabled and x.numel() > 0:
        checks.require(x.detach().abs().max() < _INF, f"{name} must be finite (no inf or NaN)")


def _check_binaries(binaries, device) -> None:
    C.check_tensor("binaries", binaries)
    if binaries.dtype != torch.bool:
        raise TypeError(f"binaries must have dtype torch.bool, got {binaries.dtype}")
    if binaries.dim() != 4 or min(binaries.shape) < 1:
        raise ValueError(f"binaries must have shape [n_grids, res_x, res_y, res_z] (all >= 1), "
                         f"got {C.shape_str(binaries)}")
    C.check_device("binaries", binaries, device, "the rays")


def _value_checks(checks: C.ValueChecks, rays_o, rays_d, aabbs, near_planes, far_planes) -> None:
    _finite(checks, "rays_o", rays_o)
    _finite(checks, "rays_d", rays_d)
    _finite(checks, "aabbs", aabbs)
    if checks.enabled:
        checks.require((aabbs[:, 3:] - aabbs[:, :3]).min() > 0, "aabbs must have min < max on every axis")
        for name, t in (("near_planes", near_planes), ("far_planes", far_planes)):
            if t is not None:
                checks.all(t == t, f"{name} must not be NaN")


def _per_ray(name: str, t, n: int, device, dtype=None) -> Tensor:
    C.check_tensor(name, t, dtype=dtype, dim=1)
    if t.shape[0] != n:
        raise ValueError(f"{name} must have one entry per ray ([{n}]), got {C.shape_str(t)}")
    C.check_device(name, t, device, "the rays")
    return t


# ------------------------------------------------------------------------ public ops


@torch.no_grad()
def ray_aabb_intersect(
    rays_o: Tensor,
    rays_d: Tensor,
    aabbs: Tensor,
    near_plane: float = -float("inf"),
    far_plane: float = float("inf"),
    miss_value: float = float("inf"),
) -> Tuple[Tensor, Tensor, Tensor]:
    """Intersections of every ray with every axis-aligned box (nerfacc's ``ray_aabb_intersect``).

    Slab method per axis with ``inv = 1 / d``: a zero direction component gives ``+-inf``
    slab bounds (``NaN`` where the origin lies on the slab's plane; that slab then does not
    constrain the ray, as in nerfacc). A pair hits when the three slabs overlap (touching
    counts) and the exit ``t_max > 0``; an origin inside a box hits it with ``t_min < 0``.
    For hits ``t_min = max(t_min, near_plane)``, ``t_max = min(t_max, far_plane)`` (so
    ``t_min > t_max`` is possible when the planes cut the box away, as in nerfacc); misses
    get ``miss_value`` for both.

    Args:
        rays_o: float32/float64 ``[n_rays, 3]`` origins.
        rays_d: ``[n_rays, 3]`` directions (normalised in nerfacc's convention; any length works).
        aabbs: ``[n_aabbs, 6]`` boxes ``{xmin, ymin, zmin, xmax, ymax, zmax}``.
        near_plane, far_plane: clamp the hit range.
        miss_value: ``t_min`` and ``t_max`` of the pairs that miss.

    Returns:
        ``(t_mins, t_maxs, hits)``: float ``[n_rays, n_aabbs]`` twice and bool
        ``[n_rays, n_aabbs]``. Not differentiable.

    Example:
        >>> t0, t1, hit = ray_aabb_intersect(torch.tensor([[-2.0, 0.5, 0.5]]), torch.tensor([[1.0, 0.0, 0.0]]),
        ...                                  torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0]]))
        >>> t0.item(), t1.item(), hit.item()
        (2.0, 3.0, True)
    """
    dtype, device = C.check_floats(rays_o=rays_o, rays_d=rays_d, aabbs=aabbs)
    _check_rays(rays_o, rays_d)
    _check_aabbs(aabbs)
    near = C.check_real("near_plane", near_plane)
    far = C.check_real("far_plane", far_plane)
    miss = _check_real_or_nan("miss_value", miss_value)
    return _ray_aabb(rays_o.contiguous(), rays_d.contiguous(), aabbs.contiguous(), near, far, miss)


@torch.no_grad()
def traverse_grids(
    rays_o: Tensor,
    rays_d: Tensor,
    binaries: Tensor,
    aabbs: Tensor,
    near_planes: Optional[Tensor] = None,
    far_planes: Optional[Tensor] = None,
    step_size: Optional[float] = 1e-3,
    cone_angle: Optional[float] = 0.0,
    traverse_steps_limit: Optional[int] = None,
    over_allocate: Optional[bool] = False,
    rays_mask: Optional[Tensor] = None,
    t_sorted: Optional[Tensor] = None,
    t_indices: Optional[Tensor] = None,
    hits: Optional[Tensor] = None,
) -> Tuple[RayIntervals, RaySamples, Tensor]:
    """March rays through multi-level occupancy grids (nerfacc's ``traverse_grids``).

    Grid ``l`` is the boolean voxel grid ``binaries[l]`` over the box ``aabbs[l]`` (nerfacc's
    estimator nests them: level ``l`` is the base box enlarged ``2**l`` times; where boxes
    overlap, the finest level that contains the point decides). Each ray is marched from
    its near plane over the stretches where it is inside some box, through the voxels of
    that box's grid (a 3-D DDA), within ``[near_planes, far_planes]``:

    * ``step_size > 0``: samples ``[t, t + dt]`` with ``dt = clamp(t * cone_angle, step_size,
      1e10)``, kept while the midpoint lies before the exit of an occupied voxel; empty
      voxels are crossed in the same steps without samples (``cone_angle = 0``: uniform steps
      from the near plane; ``> 0``: steps growing linearly with ``t``, for unbounded scenes);
    * ``step_size <= 0``: one interval per occupied voxel, from where the ray enters it to
      where it leaves it (zero-length ones are dropped).

    As in nerfacc, voxel exits are found from points ``1e-6`` inside each segment, so they
    come ``1e-6`` (in ``t``) before the voxel planes. Intervals that touch share an edge.
    The arithmetic is nerfacc's, operation by operation, in the input's float type (so
    float32 results are nerfacc's float32 results; see :mod:`nerfkern.kernels.grid` for
    the few degenerate inputs where nerfacc's march never ends or leaves its grids, and
    what happens here instead). The march of a ray stops at its far plane, after
    its last box, or after ``traverse_steps_limit`` samples; ``termination_planes`` says
    where (a masked ray's is its near plane), so that a later call with
    ``near_planes=termination_planes`` continues the march (nerfacc's test-time loop).

    Args:
        rays_o, rays_d: float32/float64 ``[n_rays, 3]`` origins and (normalised) directions.
        binaries: bool ``[n_grids, res_x, res_y, res_z]`` occupancy.
        aabbs: ``[n_grids, 6]`` boxes ``{xmin, ymin, zmin, xmax, ymax, zmax}``.
        near_planes: ``[n_rays]`` (default 0). far_planes: ``[n_rays]`` (default ``inf``).
        step_size: march step (see above). cone_angle: ``>= 0``.
        traverse_steps_limit: at most this many samples per ray (None or ``<= 0``: no limit).
        over_allocate: one pass into buffers of ``traverse_steps_limit`` samples (and twice as
            many edges) per unmasked ray; unused entries are 0 with ``is_valid``,
            ``is_left``, ``is_right`` False. ``packed_info`` then gives the counts and the
            starts of the valid entries once compacted (``vals[is_valid]``), as in nerfacc.
            Needs ``traverse_steps_limit > 0``.
        rays_mask: bool ``[n_rays]``; rays where it is False are not marched (no samples).
        t_sorted, t_indices, hits: the rays' box entries and exits sorted along the ray
            (float ``[n_rays, 2 n_grids]``), their indices into ``cat([t_mins, t_maxs])``
            (int64, same shape) and the hits (bool ``[n_rays, n_grids]``), from
            ``ray_aabb_intersect(rays_o, rays_d, aabbs)`` and a sort, to reuse them across
            calls. Computed (stable sort) when any of the three is None.

    Returns:
        ``(intervals, samples, termination_planes)``: a :class:`~nerfkern.data_specs.RayIntervals`
        (edges ``vals``, ``packed_info`` int64 ``[n_rays, 2]``, ``ray_indices``, ``is_left``,
        ``is_right``: the intervals are ``(vals[is_left], vals[is_right])``), a
        :class:`~nerfkern.data_specs.RaySamples` (interval midpoints ``vals``,
        ``packed_info``, ``ray_indices``, ``is_valid``) and ``termination_planes``
        ``[n_rays]``. Not differentiable.

    Value checks (one transfer): finite rays and boxes, boxes with ``min < max``, no NaN in
    the planes, ``t_indices`` in ``[0, 2 n_grids)``. With them off, any input still gives
    bounded loops and in-bounds accesses.

    Example (a ray along x through two voxels, the first occupied):
        >>> args = (torch.tensor([[-1.0, 0.5, 0.5]]), torch.tensor([[1.0, 0.0, 0.0]]),
        ...         torch.tensor([[[[True]], [[False]]]]), torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0]]))
        >>> intervals, samples, t_end = traverse_grids(*args, step_size=0.25)
        >>> intervals.vals.tolist(), intervals.is_left.tolist(), samples.vals.tolist(), t_end.tolist()
        ([1.0, 1.25, 1.5], [True, True, False], [1.125, 1.375], [2.0])
        >>> intervals, _, _ = traverse_grids(*args, step_size=0.0)  # the voxel, less nerfacc's 1e-6 inset
        >>> [round(v, 6) for v in intervals.vals.tolist()]
        [1.0, 1.499999]
    """
    dtype, device = C.check_floats(rays_o=rays_o, rays_d=rays_d, aabbs=aabbs, near_planes=near_planes,
                                   far_planes=far_planes, t_sorted=t_sorted)
    n = _check_rays(rays_o, rays_d)
    _check_binaries(binaries, device)
    m = binaries.shape[0]
    _check_aabbs(aabbs, m)
    if near_planes is not None:
        _per_ray("near_planes", near_planes, n, device)
    if far_planes is not None:
        _per_ray("far_planes", far_planes, n, device)
    step = C.check_real("step_size", step_size, finite=True)
    cone = C.check_real("cone_angle", cone_angle, ge=0.0, finite=True)
    limit = -1 if traverse_steps_limit is None else C.check_int("traverse_steps_limit", traverse_steps_limit,
                                                                 le=C.INT32_MAX)
    C.check_bool("over_allocate", over_allocate)
    if over_allocate and limit <= 0:
        raise ValueError("over_allocate=True needs traverse_steps_limit > 0")
    if rays_mask is not None:
        _per_ray("rays_mask", rays_mask, n, device, dtype=torch.bool)
    precomputed = t_sorted is not None and t_indices is not None and hits is not None
    if precomputed:
        for name, t, dt, cols in (("t_sorted", t_sorted, None, 2 * m), ("t_indices", t_indices, torch.int64, 2 * m),
                                  ("hits", hits, torch.bool, m)):
            C.check_tensor(name, t, dtype=dt)
            if t.shape != (n, cols):
                raise ValueError(f"{name} must have shape [n_rays={n}, {cols}], got {C.shape_str(t)}")
            C.check_device(name, t, device, "the rays")
    checks = C.ValueChecks()
    _value_checks(checks, rays_o, rays_d, aabbs, near_planes, far_planes)
    if checks.enabled:
        if precomputed and n > 0:
            lo, hi = torch.aminmax(t_indices)
            checks.require((lo >= 0) & (hi < 2 * m), f"t_indices must lie in [0, 2 * n_grids = {2 * m})")
    checks.run()

    rays_o, rays_d, aabbs, binaries = rays_o.contiguous(), rays_d.contiguous(), aabbs.contiguous(), binaries.contiguous()
    if precomputed:
        t_sorted, t_indices, hits = t_sorted.contiguous(), t_indices.contiguous(), hits.contiguous()
    else:
        t_sorted, t_indices, hits = _grid_intersections(rays_o, rays_d, aabbs)
    near_planes = rays_o.new_zeros((n,)) if near_planes is None else near_planes.contiguous()
    far_planes = rays_o.new_full((n,), _INF) if far_planes is None else far_planes.contiguous()
    mask = torch.empty((0,), dtype=torch.bool, device=device) if rays_mask is None else rays_mask.contiguous()
    common = (rays_o, rays_d, mask, binaries, aabbs, t_sorted, t_indices, hits, near_planes, far_planes, step, cone,
              limit)

    if over_allocate:
        sample_caps = (rays_mask.to(torch.int64) if rays_mask is not None
                       else torch.ones((n,), dtype=torch.int64, device=device)) * limit
        edge_caps = sample_caps * 2
        sample_ends, edge_ends = torch.cumsum(sample_caps, 0), torch.cumsum(edge_caps, 0)
        n_samples = int(sample_ends[-1]) if n > 0 else 0
        n_edges = 2 * n_samples
        _check_total(n_edges)
        no_resume_f, no_resume_i = rays_o.new_empty((0, 5)), torch.empty((0, 4), dtype=torch.int32, device=device)
        out = _traverse_fill(*common, edge_ends - edge_caps, edge_caps, sample_ends - sample_caps, sample_caps,
                             no_resume_f, no_resume_i, n_edges, n_samples, True)
        edge_counts, sample_counts, termination = out[7:]
    else:
        edge_counts, sample_counts, termination, resume_f, resume_i = _traverse_count(*common)
        edge_ends, sample_ends = torch.cumsum(edge_counts, 0), torch.cumsum(sample_counts, 0)
        n_edges, n_samples = torch.stack([edge_ends[-1], sample_ends[-1]]).tolist() if n > 0 else (0, 0)
        _check_total(n_edges)
        out = _traverse_fill(*common, edge_ends - edge_counts, edge_counts, sample_ends - sample_counts,
                             sample_counts, resume_f, resume_i, n_edges, n_samples, False)
    if over_allocate:  # packed_info of the valid entries, as if compacted
        edge_ends, sample_ends = torch.cumsum(edge_counts, 0), torch.cumsum(sample_counts, 0)
    edge_vals, edge_rays, is_left, is_right, sample_vals, sample_rays, is_valid = out[:7]
    intervals = RayIntervals(vals=edge_vals, packed_info=torch.stack([edge_ends - edge_counts, edge_counts], -1),
                             ray_indices=edge_rays, is_left=is_left, is_right=is_right)
    samples = RaySamples(vals=sample_vals, packed_info=torch.stack([sample_ends - sample_counts, sample_counts], -1),
                         ray_indices=sample_rays, is_valid=is_valid)
    return intervals, samples, termination


@torch.no_grad()
def march_intervals(rays_o: Tensor, rays_d: Tensor, binaries: Tensor, aabbs: Tensor, near_planes: Tensor,
                    far_planes: Tensor, step_size: float = 1e-3,
                    cone_angle: float = 0.0) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """The samples of :func:`traverse_grids` as intervals: ``(ray_indices, t_starts, t_ends,
    packed_info)``, equal to ``(samples.ray_indices, intervals.vals[intervals.is_left],
    intervals.vals[intervals.is_right], samples.packed_info)`` (what
    :meth:`nerfkern.OccGridEstimator.sampling` uses), written directly by the fill pass instead
    of as edges and flags to be compacted. Arguments as for :func:`traverse_grids` (planes
    required, no test-mode options)."""
    dtype, device = C.check_floats(rays_o=rays_o, rays_d=rays_d, aabbs=aabbs, near_planes=near_planes,
                                   far_planes=far_planes)
    n = _check_rays(rays_o, rays_d)
    _check_binaries(binaries, device)
    _check_aabbs(aabbs, binaries.shape[0])
    _per_ray("near_planes", near_planes, n, device)
    _per_ray("far_planes", far_planes, n, device)
    step = C.check_real("step_size", step_size, finite=True)
    cone = C.check_real("cone_angle", cone_angle, ge=0.0, finite=True)
    checks = C.ValueChecks()
    _value_checks(checks, rays_o, rays_d, aabbs, near_planes, far_planes)
    checks.run()
    rays_o, rays_d, aabbs, binaries = rays_o.contiguous(), rays_d.contiguous(), aabbs.contiguous(), binaries.contiguous()
    t_sorted, t_indices, hits = _grid_intersections(rays_o, rays_d, aabbs)
    mask = torch.empty((0,), dtype=torch.bool, device=device)
    common = (rays_o, rays_d, mask, binaries, aabbs, t_sorted, t_indices, hits, near_planes.contiguous(),
              far_planes.contiguous(), step, cone, -1)
    _, sample_counts, _, resume_f, resume_i = _traverse_count(*common)
    ends = torch.cumsum(sample_counts, 0)
    n_samples = int(ends[-1]) if n > 0 else 0
    _check_total(2 * n_samples)
    starts = ends - sample_counts
    ray_indices, t_starts, t_ends = _traverse_samples(*common, starts, sample_counts, resume_f, resume_i, n_samples)
    return ray_indices, t_starts, t_ends, torch.stack([starts, sample_counts], -1)


def _check_total(n_edges: int) -> None:
    if n_edges > C.INT32_MAX:
        raise ValueError(f"traverse_grids would produce {n_edges} interval edges; nerfkern supports at most "
                         f"2**31 - 1 (use a larger step_size, traverse_steps_limit, or fewer rays per call)")

