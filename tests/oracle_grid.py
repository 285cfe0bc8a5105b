"""Definitional per-ray oracles for the grid ops: nerfacc 0.5.3's ``grid.cu`` transcribed line
by line into Python, one ray at a time, in numpy scalars of the chosen float type (so float32
arithmetic rounds as nerfacc's does).

``march`` is nerfacc's loop as written (zero-direction axes stepped in place with
``t = segment end``, the exit test ``index == final + step``, zero-length intervals emitted),
with an iteration cap that raises instead of looping forever. ``without_zero_length`` drops
the zero-length intervals, the one documented difference of nerfkern's march on ordinary
input. Also ``query``: nerfacc's ``_query`` (which level and voxel holds a point), for the
occupancy properties.
"""

from __future__ import annotations

import numpy as np
import torch


def _fmin(a, b):
    if a != a:
        return b
    return b if b < a else a


def _fmax(a, b):
    if a != a:
        return b
    return b if b > a else a


def ray_box(o, d, box, near, far, T):
    """nerfacc's device ``ray_aabb_intersect``: ``(hit, t_min, t_max)``."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv = [T(1.0) / d[k] for k in range(3)]

        def slab(k):
            lo, hi = box[k], box[k + 3]
            if inv[k] >= 0:
                return (lo - o[k]) * inv[k], (hi - o[k]) * inv[k]
            return (hi - o[k]) * inv[k], (lo - o[k]) * inv[k]

        tmin, tmax = slab(0)
        for k in (1, 2):
            t0, t1 = slab(k)
            if tmin > t1 or t0 > tmax:
                return False, tmin, tmax
            if t0 > tmin:
                tmin = t0
            if t1 < tmax:
                tmax = t1
        if tmax <= 0:
            return False, tmin, tmax
        return True, _fmax(tmin, T(near)), _fmin(tmax, T(far))


def intersect(rays_o, rays_d, aabbs, near=-np.inf, far=np.inf, miss=np.inf):
    """``(t_mins, t_maxs, hits)`` as nested lists, one ray and one box at a time."""
    T = _float_type(rays_o)
    o_all, d_all, boxes = _rows(rays_o, T), _rows(rays_d, T), _rows(aabbs, T)
    t_mins, t_maxs, hits = [], [], []
    for o, d in zip(o_all, d_all):
        row = [ray_box(o, d, box, near, far, T) for box in boxes]
        hits.append([h for h, _, _ in row])
        t_mins.append([float(a) if h else miss for h, a, _ in row])
        t_maxs.append([float(b) if h else miss for h, _, b in row])
    return t_mins, t_maxs, hits


def _float_type(t):
    return np.float32 if t.dtype == torch.float32 else np.float64


def _rows(t, T):
    return [[T(v) for v in row] for row in t.detach().cpu().double().tolist()]


def _voxel(p, lo, hi, res, T):
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        f = ((p - lo) / (hi - lo)) * T(res)
    i = int(f) if np.isfinite(f) and abs(f) < 2**31 else (0 if not f > 0 else res)
    return min(max(i, 0), res - 1)


def march(o, d, binaries, aabbs, near, far, step_size, cone_angle, limit, T, t_sorted=None, t_indices=None,
          hits=None, max_iterations=10**6):
    """One ray of nerfacc's ``traverse_grids_kernel``. ``binaries`` is a numpy bool array
    ``[m, rx, ry, rz]``, ``aabbs`` a list of boxes of ``T``. Returns ``(edges, samples,
    termination)`` with ``edges`` a list of ``[value, is_left, is_right]``."""
    m, rx, ry, rz = binaries.shape
    res = (rx, ry, rz)
    if t_sorted is None:
        row = [ray_box(o, d, box, -np.inf, np.inf, T) for box in aabbs]
        hits = [h for h, _, _ in row]
        ts = [a if h else T(np.inf) for h, a, _ in row] + [b if h else T(np.inf) for h, _, b in row]
        order = sorted(range(2 * m), key=lambda k: ts[k])  # stable
        t_sorted, t_indices = [ts[k] for k in order], order
    eps, half, zero = T(1e-6), T(0.5), T(0.0)
    step_size, cone_angle = T(step_size), T(cone_angle)
    near, far = T(near), T(far)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv = [T(1.0) / d[k] for k in range(3)]

    def calc_dt(t):
        return _fmax(step_size, _fmin(t * cone_angle, T(1e10)))

    budget = [max_iterations]

    def tick():
        budget[0] -= 1
        if budget[0] < 0:
            raise AssertionError("oracle march did not end (degenerate input)")

    edges, samples = [], []
    n_samples = 0
    t_last = near
    continuous = False
    for i in range(2 * m - 1):
        is_entering = t_indices[i] < m
        level = t_indices[i] % m
        if not hits[level]:
            continue
        if not is_entering:
            if t_indices[i + 1] < m:
                continue
            level = t_indices[i + 1] % m
            if not hits[level]:
                continue
        this_tmin = _fmax(t_sorted[i], near)
        this_tmax = _fmin(t_sorted[i + 1], far)
        if this_tmin >= this_tmax:
            continue
        if not continuous:
            if step_size <= 0:
                t_last = this_tmin
            else:
                dt = calc_dt(t_last)
                while True:
                    tick()
                    if t_last + dt * half >= this_tmin:
                        break
                    t_last += dt
        box = aabbs[level]
        tdist, delta, step, cur, final = [], [], [], [], []
        for k in range(3):
            lo, hi = box[k], box[k + 3]
            voxel = (hi - lo) / T(res[k])
            ray_start = o[k] + d[k] * (this_tmin + eps)
            ray_end = o[k] + d[k] * (this_tmax - eps)
            c = _voxel(ray_start, lo, hi, res[k], T)
            f = _voxel(ray_end, lo, hi, res[k], T)
            start_index = c + (1 if d[k] > 0 else 0)
            with np.errstate(invalid="ignore", over="ignore"):
                tmax_xyz = ((lo + ((T(start_index) * voxel) - ray_start)) * inv[k]) + this_tmin
                s = 0 if d[k] == 0 else (1 if d[k] > 0 else -1)
                tdist.append(this_tmax if d[k] == 0 else tmax_xyz)
                delta.append(this_tmax if d[k] == 0 else (voxel * inv[k]) * T(s))
            step.append(s)
            cur.append(c)
            final.append(f)
        overflow = [final[k] + step[k] for k in range(3)]
        while limit <= 0 or n_samples < limit:
            tick()
            t_traverse = _fmin(_fmin(tdist[0], _fmin(tdist[1], tdist[2])), this_tmax)
            if not binaries[level, cur[0], cur[1], cur[2]]:
                if step_size <= 0:
                    t_last = t_traverse
                else:
                    dt = calc_dt(t_last)
                    while True:
                        tick()
                        if t_last + dt * half >= t_traverse:
                            break
                        t_last += dt
                continuous = False
            else:
                while limit <= 0 or n_samples < limit:
                    tick()
                    if step_size <= 0:
                        t_next = t_traverse
                    else:
                        dt = calc_dt(t_last)
                        if t_last + dt * half >= t_traverse:
                            break
                        t_next = t_last + dt
                    if not continuous:
                        edges.append([t_last, True, False])
                        edges.append([t_next, False, True])
                    else:
                        edges[-1][1] = True
                        edges.append([t_next, False, True])
                    samples.append((t_next + t_last) * half)
                    n_samples += 1
                    continuous = True
                    t_last = t_next
                    if t_next >= t_traverse:
                        break
            # single_traversal
            if tdist[0] < tdist[1] and tdist[0] < tdist[2]:
                k = 0
            elif tdist[1] < tdist[2]:
                k = 1
            else:
                k = 2
            cur[k] += step[k]
            tdist[k] += delta[k]
            if cur[k] == overflow[k]:
                break
    return edges, samples, t_last


def intervals_of(edges):
    """``[(t_start, t_end), ...]`` of an edge list (as ``vals[is_left]``, ``vals[is_right]``)."""
    lefts = [v for v, left, _ in edges if left]
    rights = [v for v, _, right in edges if right]
    return list(zip(lefts, rights))


def _chained(edges):
    """``[(t_start, t_end, shared), ...]``: ``shared`` when the interval's left edge is the
    previous interval's right edge."""
    out, start, shared = [], None, False
    for v, left, right in edges:
        if right:
            out.append((start, v, shared))
        if left:
            start, shared = v, right
    return out


def without_zero_length(edges):
    """The edge list nerfkern's march writes where nerfacc's has zero-length intervals: those
    intervals are not emitted (and do not join their neighbours, as they do in nerfacc)."""
    out, joined = [], False
    for t0, t1, shared in _chained(edges):
        if not t1 > t0:
            if not shared:
                joined = False
            continue
        if shared and joined:
            out[-1][1] = True
        else:
            out.append([t0, True, False])
        out.append([t1, False, True])
        joined = True
    return out


def march_all(rays_o, rays_d, binaries, aabbs, near_planes=None, far_planes=None, step_size=1e-3, cone_angle=0.0,
              limit=-1):
    """Every ray's march: lists of per-ray ``(edges, samples, termination)``."""
    T = _float_type(rays_o)
    n = rays_o.shape[0]
    near = [0.0] * n if near_planes is None else near_planes.double().tolist()
    far = [np.inf] * n if far_planes is None else far_planes.double().tolist()
    bins = binaries.cpu().numpy()
    boxes = _rows(aabbs, T)
    return [march(o, d, bins, boxes, near[r], far[r], step_size, cone_angle, limit, T)
            for r, (o, d) in enumerate(zip(_rows(rays_o, T), _rows(rays_d, T)))]


def query(x: torch.Tensor, data: torch.Tensor, base_aabb: torch.Tensor):
    """nerfacc's ``_query``: the value of ``data`` (``[m, rx, ry, rz]``, level ``l`` over the
    base box enlarged ``2**l`` times) at each point of ``x`` ``[N, 3]``, and whether the point
    lies in some level."""
    aabb_min, aabb_max = torch.split(base_aabb, 3, dim=0)
    x_norm = (x - aabb_min) / (aabb_max - aabb_min)
    maxval = (x_norm - 0.5).abs().max(dim=-1).values
    maxval = torch.clamp(maxval, min=0.1)
    exponent = torch.frexp(maxval)[1].long()
    mip = torch.clamp(exponent + 1, min=0)
    selector = mip < data.shape[0]
    scale = 2**mip
    x_unit = (x_norm - 0.5) / scale[:, None] + 0.5
    resolution = torch.tensor(data.shape[1:], device=x.device)
    ix = (x_unit * resolution).long()
    ix = torch.clamp(ix, max=resolution - 1)
    mip = torch.clamp(mip, max=data.shape[0] - 1)
    return data[mip, ix[:, 0], ix[:, 1], ix[:, 2]] * selector, selector


def enlarge_aabb(aabb: torch.Tensor, factor: float) -> torch.Tensor:
    """nerfacc's ``_enlarge_aabb``."""
    center = (aabb[:3] + aabb[3:]) / 2
    extent = (aabb[3:] - aabb[:3]) / 2
    return torch.cat([center - extent * factor, center + extent * factor])
