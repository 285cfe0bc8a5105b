"""Reference twins of the grid ops (pure torch, dtype-generic, no Warp, no validation).

``ray_aabb_intersect`` is the kernel's slab test written with tensor ops over all
(ray, box) pairs. ``traverse_grids`` runs the kernel's per-ray march as a state machine
over all rays at once: every iteration advances each ray by one step of the loop it is in
(next segment, march to the segment, voxel visit, empty-voxel skip step, one sample, DDA
step), with the same arithmetic in the same order, so results equal the kernel's bitwise
(on the CPU). It is slow (one tensor pass per step of the longest ray); it exists to be
read and to check the kernel.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from nerfkern.data_specs import RayIntervals, RaySamples

__all__ = ["ray_aabb_intersect", "traverse_grids", "march_intervals", "compact_samples"]

_INF = float("inf")


def _slabs(rays_o: Tensor, rays_d: Tensor, aabbs: Tensor):
    """Per (ray, box, axis) entry and exit ``t`` of the slab, branching on ``inv >= 0``."""
    o = rays_o[:, None, :]
    inv = torch.div(torch.ones_like(rays_d), rays_d)[:, None, :]
    a = (aabbs[None, :, :3] - o) * inv
    b = (aabbs[None, :, 3:] - o) * inv
    pos = inv >= 0
    return torch.where(pos, a, b), torch.where(pos, b, a)


def _intersect(rays_o: Tensor, rays_d: Tensor, aabbs: Tensor, near_plane: float, far_plane: float):
    t0, t1 = _slabs(rays_o, rays_d, aabbs)
    tmin, tmax = t0[..., 0], t1[..., 0]
    hit = torch.ones_like(tmin, dtype=torch.bool)
    for axis in (1, 2):
        lo, hi = t0[..., axis], t1[..., axis]
        hit = hit & ~((tmin > hi) | (lo > tmax))
        tmin = torch.where(lo > tmin, lo, tmin)
        tmax = torch.where(hi < tmax, hi, tmax)
    hit = hit & ~(tmax <= 0)
    tmin = torch.fmax(tmin, torch.full_like(tmin, near_plane))
    tmax = torch.fmin(tmax, torch.full_like(tmax, far_plane))
    return tmin, tmax, hit


@torch.no_grad()
def ray_aabb_intersect(
    rays_o: Tensor,
    rays_d: Tensor,
    aabbs: Tensor,
    near_plane: float = -float("inf"),
    far_plane: float = float("inf"),
    miss_value: float = float("inf"),
) -> Tuple[Tensor, Tensor, Tensor]:
    """Twin of :func:`nerfkern.ray_aabb_intersect`: the slab test over all (ray, box) pairs."""
    tmin, tmax, hit = _intersect(rays_o, rays_d, aabbs, near_plane, far_plane)
    miss = torch.full_like(tmin, miss_value)
    return torch.where(hit, tmin, miss), torch.where(hit, tmax, miss), hit


# phases of the per-ray state machine (one loop of the kernel each)
_EVENT, _PREMARCH, _SETUP, _CELL, _SKIP, _SAMPLE, _ADVANCE, _DONE = range(8)


def _calc_dt(t: Tensor, cone_angle: float, step: Tensor, big: Tensor) -> Tensor:
    return torch.fmax(step, torch.fmin(t * cone_angle, big))


def _voxel_of(p: Tensor, lo: Tensor, hi: Tensor, res: Tensor) -> Tensor:
    """``int(((p - lo) / (hi - lo)) * res)`` clamped to ``[0, res - 1]``; NaN gives 0."""
    f = ((p - lo) / (hi - lo)) * res
    return torch.where(f >= res - 1, res - 1, torch.where(f > 0, f, 0.0)).long()


class _March:
    """State of every ray's march (tensors over rays) and the samples emitted so far."""

    def __init__(self, rays_o, rays_d, binaries, aabbs, t_sorted, t_indices, hits, near, far, step_size, cone_angle,
                 limit, mask):
        n, dtype, device = rays_o.shape[0], rays_o.dtype, rays_o.device
        self.o, self.d = rays_o, rays_d
        self.inv = torch.div(torch.ones_like(rays_d), rays_d)
        self.flat = binaries.reshape(-1)
        self.m = binaries.shape[0]
        self.res = torch.tensor(binaries.shape[1:], dtype=dtype, device=device)
        self.res_i = torch.tensor(binaries.shape[1:], dtype=torch.int64, device=device)
        self.aabbs, self.t_sorted, self.t_indices, self.hits = aabbs, t_sorted, t_indices, hits
        self.near, self.far = near, far
        self.step_size, self.cone = step_size, cone_angle
        self.step = torch.tensor(step_size, dtype=dtype, device=device)
        self.big = torch.tensor(1e10, dtype=dtype, device=device)
        self.limit = limit
        z = lambda dt: torch.zeros((n,), dtype=dt, device=device)  # noqa: E731
        self.phase = torch.full((n,), _EVENT, dtype=torch.int64, device=device)
        if mask is not None:
            self.phase[~mask] = _DONE
        self.ev = z(torch.int64)
        self.t_last = near.clone()
        self.cont = z(torch.bool)
        self.ns, self.ni = z(torch.int64), z(torch.int64)
        self.level = z(torch.int64)
        self.seg_min, self.seg_max = z(dtype), z(dtype)
        self.dt, self.target, self.t_trav = z(dtype), z(dtype), z(dtype)
        self.tdist = torch.zeros((n, 3), dtype=dtype, device=device)
        self.delta = torch.zeros((n, 3), dtype=dtype, device=device)
        self.stepi = torch.zeros((n, 3), dtype=torch.int64, device=device)
        self.cur = torch.zeros((n, 3), dtype=torch.int64, device=device)
        self.ovf = torch.zeros((n, 3), dtype=torch.int64, device=device)
        self.emitted = []  # (rays, sample index, edge index, t_last, t_next, continuous)

    def limited(self, idx: Tensor) -> Tensor:
        if self.limit <= 0:
            return torch.zeros_like(idx, dtype=torch.bool)
        return self.ns[idx] >= self.limit

    def run(self) -> None:
        steps = {_EVENT: self.event, _PREMARCH: self.premarch, _SETUP: self.setup, _CELL: self.cell,
                 _SKIP: self.skip, _SAMPLE: self.sample, _ADVANCE: self.advance}
        while True:
            live = self.phase != _DONE
            if not bool(live.any()):
                return
            for phase, fn in steps.items():
                idx = (self.phase == phase).nonzero().squeeze(1)
                if idx.numel() > 0:
                    fn(idx)

    def event(self, idx: Tensor) -> None:
        m = self.m
        over = (self.ev[idx] >= 2 * m - 1) | self.limited(idx)
        self.phase[idx[over]] = _DONE
        idx = idx[~over]
        i = self.ev[idx]
        self.ev[idx] = i + 1
        ti = self.t_indices[idx, i]
        tn = self.t_indices[idx, i + 1]
        ok = self.hits[idx, ti % m]
        leaving = ti >= m
        ok = ok & ~(leaving & (tn < m)) & (~leaving | self.hits[idx, tn % m])
        level = torch.where(leaving, tn % m, ti % m)
        seg_min = torch.fmax(self.t_sorted[idx, i], self.near[idx])
        seg_max = torch.fmin(self.t_sorted[idx, i + 1], self.far[idx])
        ok = ok & (seg_min < seg_max) & torch.isfinite(seg_min) & torch.isfinite(seg_max)
        idx, level, seg_min, seg_max = idx[ok], level[ok], seg_min[ok], seg_max[ok]
        self.level[idx], self.seg_min[idx], self.seg_max[idx] = level, seg_min, seg_max
        cont = self.cont[idx]
        self.phase[idx[cont]] = _SETUP
        new = idx[~cont]
        if self.step_size <= 0:
            self.t_last[new] = self.seg_min[new]
            self.phase[new] = _SETUP
        else:
            self.dt[new] = _calc_dt(self.t_last[new], self.cone, self.step, self.big)
            self.target[new] = self.seg_min[new]
            self.phase[new] = _PREMARCH

    def _march_to_target(self, idx: Tensor, then: int) -> None:
        t, dt = self.t_last[idx], self.dt[idx]
        moving = t + dt * 0.5 < self.target[idx]
        self.phase[idx[~moving]] = then
        idx, t, dt = idx[moving], t[moving], dt[moving]
        t_step = t + dt
        stalled = ~(t_step > t)
        self.phase[idx[stalled]] = _DONE
        self.t_last[idx[~stalled]] = t_step[~stalled]

    def premarch(self, idx: Tensor) -> None:
        self._march_to_target(idx, _SETUP)

    def skip(self, idx: Tensor) -> None:
        self._march_to_target(idx, _ADVANCE)

    def setup(self, idx: Tensor) -> None:
        box = self.aabbs[self.level[idx]]
        lo, hi = box[:, :3], box[:, 3:]
        o, d, inv = self.o[idx], self.d[idx], self.inv[idx]
        tmin, tmax = self.seg_min[idx, None], self.seg_max[idx, None]
        voxel = (hi - lo) / self.res
        ray_start = o + d * (tmin + 1e-6)
        ray_end = o + d * (tmax - 1e-6)
        index = _voxel_of(ray_start, lo, hi, self.res)
        final = _voxel_of(ray_end, lo, hi, self.res)
        pos, neg = d > 0, d < 0
        step = pos.long() - neg.long()
        boundary = torch.where(pos, index + 1, index).to(d.dtype)
        tdist = ((lo + ((boundary * voxel) - ray_start)) * inv) + tmin
        delta = (voxel * inv) * step.to(d.dtype)
        moving = pos | neg
        self.tdist[idx] = torch.where(moving, tdist, tmax)
        self.delta[idx] = torch.where(moving, delta, tmax)
        self.stepi[idx], self.cur[idx], self.ovf[idx] = step, index, final + step
        self.phase[idx] = _CELL

    def cell(self, idx: Tensor) -> None:
        lim = self.limited(idx)
        self.phase[idx[lim]] = _EVENT
        idx = idx[~lim]
        td = self.tdist[idx]
        t_trav = torch.fmin(torch.fmin(td[:, 0], torch.fmin(td[:, 1], td[:, 2])), self.seg_max[idx])
        self.t_trav[idx] = t_trav
        c = self.cur[idx]
        rx, ry, rz = self.res_i.tolist()
        cell = self.level[idx] * (rx * ry * rz) + (c[:, 0] * ry + c[:, 1]) * rz + c[:, 2]
        occupied = self.flat[cell.clamp(0, self.flat.numel() - 1)]
        self.phase[idx[occupied]] = _SAMPLE
        empty = idx[~occupied]
        self.cont[empty] = False
        if self.step_size <= 0:
            self.t_last[empty] = self.t_trav[empty]
            self.phase[empty] = _ADVANCE
        else:
            self.dt[empty] = _calc_dt(self.t_last[empty], self.cone, self.step, self.big)
            self.target[empty] = self.t_trav[empty]
            self.phase[empty] = _SKIP

    def sample(self, idx: Tensor) -> None:
        lim = self.limited(idx)
        self.phase[idx[lim]] = _ADVANCE
        idx = idx[~lim]
        t, t_trav = self.t_last[idx], self.t_trav[idx]
        if self.step_size <= 0:
            t_next = t_trav
            go = t_next > t
            self.phase[idx[~go]] = _ADVANCE
        else:
            dt = _calc_dt(t, self.cone, self.step, self.big)
            go = ~(t + dt * 0.5 >= t_trav)
            self.phase[idx[~go]] = _ADVANCE
            t_next = t + dt
            stalled = go & ~(t_next > t)
            self.phase[idx[stalled]] = _DONE
            go = go & ~stalled
        idx, t, t_next, t_trav = idx[go], t[go], t_next[go], t_trav[go]
        cont = self.cont[idx]
        self.emitted.append((idx, self.ns[idx], self.ni[idx], t, t_next, cont))
        self.ni[idx] += torch.where(cont, 1, 2)
        self.ns[idx] += 1
        self.cont[idx] = True
        self.t_last[idx] = t_next
        self.phase[idx[t_next >= t_trav]] = _ADVANCE

    def advance(self, idx: Tensor) -> None:
        td = self.tdist[idx]
        axis = torch.where((td[:, 0] < td[:, 1]) & (td[:, 0] < td[:, 2]), 0, torch.where(td[:, 1] < td[:, 2], 1, 2))
        ax = axis[:, None]
        s = self.stepi[idx].gather(1, ax)[:, 0]
        still = s == 0
        self.phase[idx[still]] = _EVENT
        idx, ax, s = idx[~still], ax[~still], s[~still]
        cur = self.cur[idx].gather(1, ax)[:, 0] + s
        self.cur[idx] = self.cur[idx].scatter(1, ax, cur[:, None])
        tdist = self.tdist[idx].gather(1, ax) + self.delta[idx].gather(1, ax)
        self.tdist[idx] = self.tdist[idx].scatter(1, ax, tdist)
        ovf = self.ovf[idx].gather(1, ax)[:, 0]
        out = ((s > 0) & (cur >= ovf)) | ((s < 0) & (cur <= ovf))
        self.phase[idx] = torch.where(out, _EVENT, _CELL)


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
    """Twin of :func:`nerfkern.traverse_grids`: every ray's march as a vectorised state machine."""
    n, device = rays_o.shape[0], rays_o.device
    if t_sorted is None or t_indices is None or hits is None:
        t_mins, t_maxs, hits = ray_aabb_intersect(rays_o, rays_d, aabbs)
        t_sorted, t_indices = torch.sort(torch.cat([t_mins, t_maxs], -1), dim=-1, stable=True)
    near = torch.zeros_like(rays_o[:, 0]) if near_planes is None else near_planes
    far = torch.full_like(rays_o[:, 0], _INF) if far_planes is None else far_planes
    limit = -1 if traverse_steps_limit is None else int(traverse_steps_limit)
    march = _March(rays_o, rays_d, binaries, aabbs, t_sorted, t_indices, hits, near, far, float(step_size),
                   float(cone_angle), limit, rays_mask)
    march.run()
    sample_counts, edge_counts = march.ns, march.ni
    if over_allocate:
        active = torch.ones_like(sample_counts) if rays_mask is None else rays_mask.long()
        sample_caps, edge_caps = active * limit, active * (2 * limit)
    else:
        sample_caps, edge_caps = sample_counts, edge_counts
    sample_starts = torch.cumsum(sample_caps, 0) - sample_caps
    edge_starts = torch.cumsum(edge_caps, 0) - edge_caps
    n_samples, n_edges = int(sample_caps.sum()), int(edge_caps.sum())
    dtype = rays_o.dtype
    edge_vals = torch.zeros((n_edges,), dtype=dtype, device=device)
    edge_rays = torch.zeros((n_edges,), dtype=torch.int64, device=device)
    is_left = torch.zeros((n_edges,), dtype=torch.bool, device=device)
    is_right = torch.zeros((n_edges,), dtype=torch.bool, device=device)
    sample_vals = torch.zeros((n_samples,), dtype=dtype, device=device)
    sample_rays = torch.zeros((n_samples,), dtype=torch.int64, device=device)
    is_valid = torch.zeros((n_samples,), dtype=torch.bool, device=device)
    if march.emitted:
        rays, k, e, t0, t1, cont = (torch.cat(x) for x in zip(*march.emitted))
        g = sample_starts[rays] + k
        sample_vals[g], sample_rays[g], is_valid[g] = (t1 + t0) * 0.5, rays, True
        ge = edge_starts[rays] + e
        new = ~cont
        edge_vals[ge[new]], edge_rays[ge[new]], is_left[ge[new]] = t0[new], rays[new], True
        edge_vals[ge[new] + 1], edge_rays[ge[new] + 1], is_right[ge[new] + 1] = t1[new], rays[new], True
        edge_vals[ge[cont]], edge_rays[ge[cont]], is_right[ge[cont]] = t1[cont], rays[cont], True
        is_left[ge[cont] - 1] = True
    intervals = RayIntervals(vals=edge_vals, packed_info=torch.stack([torch.cumsum(edge_counts, 0) - edge_counts,
                                                                      edge_counts], -1),
                             ray_indices=edge_rays, is_left=is_left, is_right=is_right)
    samples = RaySamples(vals=sample_vals, packed_info=torch.stack([torch.cumsum(sample_counts, 0) - sample_counts,
                                                                   sample_counts], -1),
                         ray_indices=sample_rays, is_valid=is_valid)
    return intervals, samples, march.t_last


@torch.no_grad()
def march_intervals(rays_o: Tensor, rays_d: Tensor, binaries: Tensor, aabbs: Tensor, near_planes: Tensor,
                    far_planes: Tensor, step_size: float = 1e-3,
                    cone_angle: float = 0.0) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """Twin of :func:`nerfkern.grid.march_intervals`: :func:`traverse_grids`, then nerfacc's
    ``vals[is_left]``, ``vals[is_right]``."""
    intervals, samples, _ = traverse_grids(rays_o, rays_d, binaries, aabbs, near_planes=near_planes,
                                           far_planes=far_planes, step_size=step_size, cone_angle=cone_angle)
    return (samples.ray_indices, intervals.vals[intervals.is_left], intervals.vals[intervals.is_right],
            samples.packed_info)


def compact_samples(mask: Tensor, packed_info: Tensor, ray_indices: Tensor, t_starts: Tensor,
                    t_ends: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """Twin of :func:`nerfkern.grid.compact_samples`: boolean indexing."""
    return ray_indices[mask], t_starts[mask], t_ends[mask]
