"""Benchmark cases for the occupancy-grid ops, forward (they have no backward).

The scene: a 128^3 grid over ``[-1, 1]^3`` with about 10% of its cells occupied (a union of
random balls, as a trained NeRF's grid looks), rays from cameras on a sphere of radius 2.5
looking into the box, step ``2 sqrt(3) / 1024`` (1024 steps across the diagonal, as in
nerfacc's Instant-NGP example).

* ``traverse_grids`` at 65536 rays: nerfkern's kernels against a vectorised torch marcher of
  the kind one writes without a kernel (uniform steps between the box entry and exit,
  occupancy lookup at the midpoints, compaction with ``nonzero``; its samples differ
  slightly from nerfacc's march, whose steps start at the near plane); at 2048 rays also
  against the pure-torch twin (the same march as the kernel, vectorised over rays in
  lock-step: one tensor pass per step of the longest ray, so far too slow for 65536 rays,
  ~10 minutes).
* ``OccGridEstimator.sampling`` with a cheap ``sigma_fn`` (a density shell in ``t``, so the
  marching, the visibility test and the compaction dominate) and the default
  ``early_stop_eps``: nerfkern's estimator against the torch marcher followed by the field
  and the reference visibility test, and at 2048 rays against the twin estimator (the same
  class on the reference ops).

Torch runs at the default thread count and at one thread (under contention from other jobs
its two-thread runs can be several times slower). Target: at most a quarter of the best
torch time at 65536 rays. ``python -m nerfkern.bench.bench_grid``
runs the cases alone, interleaved, and also prints samples per second.
"""

from __future__ import annotations

import math
import sys
import time

import torch

import nerfkern
import nerfkern.reference as reference

from .common import with_threads

TARGETS = {"time vs best torch": 0.25}


def scene(n_rays: int, res: int, occupancy: float = 0.10, seed: int = 0):
    """``(rays_o, rays_d, binaries [1, res, res, res], aabbs [1, 6])``, float32."""
    g = torch.Generator().manual_seed(seed)
    c = (torch.arange(res) + 0.5) / res * 2 - 1
    x, y, z = torch.meshgrid(c, c, c, indexing="ij")
    occ = torch.zeros(res, res, res, dtype=torch.bool)
    while occ.float().mean() < occupancy:
        ctr = torch.rand(3, generator=g) * 1.4 - 0.7
        r = torch.rand(1, generator=g).item() * 0.25 + 0.05
        occ |= (x - ctr[0]) ** 2 + (y - ctr[1]) ** 2 + (z - ctr[2]) ** 2 < r * r
    dirs = torch.randn(n_rays, 3, generator=g)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    rays_o = -dirs * 2.5 + torch.randn(n_rays, 3, generator=g) * 0.3
    rays_d = torch.rand(n_rays, 3, generator=g) * 1.2 - 0.6 - rays_o
    rays_d = rays_d / rays_d.norm(dim=-1, keepdim=True)
    return rays_o, rays_d, occ[None], torch.tensor([[-1.0, -1.0, -1.0, 1.0, 1.0, 1.0]])


def torch_uniform_march(rays_o, rays_d, binaries, aabb, step_size: float, chunk: int = 1024):
    """The plain-torch marcher: uniform steps ``[t, t + step]`` on the lattice ``k * step`` that
    cover each ray's stretch inside the box, kept where the midpoint's voxel is occupied.
    Returns ``(ray_indices, t_starts, t_ends)`` (one grid level). Written for speed: chunks
    of rays small enough for the temporaries to stay in cache, one axis at a time, int32
    voxel indices."""
    _, rx, ry, rz = binaries.shape
    lo, hi = aabb[0, :3], aabb[0, 3:]
    scale = torch.tensor([rx, ry, rz], dtype=rays_o.dtype, device=rays_o.device) / (hi - lo)
    flat = binaries[0].reshape(-1)
    out_r, out_t = [], []
    for s in range(0, rays_o.shape[0], chunk):
        o, d = rays_o[s:s + chunk], rays_d[s:s + chunk]
        inv = 1.0 / d
        t1, t2 = (lo - o) * inv, (hi - o) * inv
        t_min = torch.minimum(t1, t2).amax(-1).clamp(min=0.0)
        t_max = torch.maximum(t1, t2).amin(-1)
        hit = t_max > t_min
        k0 = torch.where(hit, torch.floor(t_min / step_size), 0)
        n_steps = torch.where(hit, torch.ceil(t_max / step_size) - k0, 0)
        n_max = int(n_steps.max()) if n_steps.numel() else 0
        k = k0[:, None] + torch.arange(n_max, dtype=o.dtype, device=o.device)
        t_mid = (k + 0.5) * step_size
        keep = (t_mid >= t_min[:, None]) & (t_mid < t_max[:, None])
        cell = None
        for axis, res in enumerate((rx, ry, rz)):
            u = torch.addcmul(o[:, axis:axis + 1], d[:, axis:axis + 1], t_mid).sub_(lo[axis]).mul_(scale[axis])
            i = u.clamp_(0, res - 1).to(torch.int32)
            cell = i if cell is None else cell.mul_(res).add_(i)
        keep &= flat[cell]
        ray, j = keep.nonzero(as_tuple=True)
        out_r.append(ray + s)
        out_t.append(k[ray, j] * step_size)
    t_starts = torch.cat(out_t)
    return torch.cat(out_r), t_starts, t_starts + step_size


def _sigma_fn(rays_o, rays_d):
    """A cheap field: a density shell in ``t`` (opaque enough that early stopping drops the
    far samples of many rays), three element-wise ops per sample."""
    def sigma_fn(t_starts, t_ends, ray_indices):
        return torch.relu(0.6 - ((t_starts + t_ends) * 0.5 - 2.6).abs()) * 40.0

    return sigma_fn


def torch_uniform_sampling(rays_o, rays_d, binaries, aabb, step_size: float, sigma_fn, early_stop_eps: float = 1e-4):
    """The plain-torch sampler: :func:`torch_uniform_march`, the field on every sample, and the
    reference visibility test (transmittance >= early_stop_eps) with its compaction."""
    ray_indices, t_starts, t_ends = torch_uniform_march(rays_o, rays_d, binaries, aabb, step_size)
    sigmas = sigma_fn(t_starts, t_ends, ray_indices)
    vis = reference.render_visibility_from_density(t_starts, t_ends, sigmas, ray_indices=ray_indices,
                                                   n_rays=rays_o.shape[0], early_stop_eps=early_stop_eps)
    return ray_indices[vis], t_starts[vis], t_ends[vis]


def cases(quick: bool = False, device: str = "cpu") -> list:
    res = 16 if quick else 128
    step = 2 * math.sqrt(3) / (64 if quick else 1024)
    out = []
    for n_rays, with_twin in ((64, True),) if quick else ((65536, False), (2048, True)):
        rays_o, rays_d, binaries, aabbs = (t.to(device) for t in scene(n_rays, res))
        _, samples, _ = nerfkern.traverse_grids(rays_o, rays_d, binaries, aabbs, step_size=step)
        n_samples = samples.vals.shape[0]
        size = f"{n_rays} rays, {res}^3 grid {binaries.float().mean().item():.0%} occupied, {n_samples / 1e6:.2f}M samples"

        def op(rays_o=rays_o, rays_d=rays_d, binaries=binaries, aabbs=aabbs):
            return nerfkern.traverse_grids(rays_o, rays_d, binaries, aabbs, step_size=step)

        def twin(rays_o=rays_o, rays_d=rays_d, binaries=binaries, aabbs=aabbs):
            return reference.traverse_grids(rays_o, rays_d, binaries, aabbs, step_size=step)

        def uniform(rays_o=rays_o, rays_d=rays_d, binaries=binaries, aabbs=aabbs):
            return torch_uniform_march(rays_o, rays_d, binaries, aabbs, step)

        est = nerfkern.OccGridEstimator(aabbs[0].cpu(), resolution=res).to(device)
        est.binaries = binaries.clone()
        est_ref = reference.OccGridEstimator(aabbs[0].cpu(), resolution=res).to(device)
        est_ref.binaries = binaries.clone()
        sigma_fn = _sigma_fn(rays_o, rays_d)
        kept = est.sampling(rays_o, rays_d, sigma_fn=sigma_fn, render_step_size=step)[0].shape[0]

        def sampling(est=est, rays_o=rays_o, rays_d=rays_d, sigma_fn=sigma_fn):
            return est.sampling(rays_o, rays_d, sigma_fn=sigma_fn, render_step_size=step)

        def sampling_twin(est=est_ref, rays_o=rays_o, rays_d=rays_d, sigma_fn=sigma_fn):
            return est.sampling(rays_o, rays_d, sigma_fn=sigma_fn, render_step_size=step)

        def sampling_uniform(rays_o=rays_o, rays_d=rays_d, binaries=binaries, aabbs=aabbs, sigma_fn=sigma_fn):
            return torch_uniform_sampling(rays_o, rays_d, binaries, aabbs, step, sigma_fn)

        march = {"warp": op, "torch uniform march": uniform,
                 "torch uniform march 1 thread": with_threads(1, uniform)}
        samp = {"warp": sampling, "torch uniform sampling": sampling_uniform,
                "torch uniform sampling 1 thread": with_threads(1, sampling_uniform)}
        extra = {}
        if with_twin:  # the twin marches every ray in lock-step: only at a small size
            march["torch eager"], samp["torch eager"] = twin, sampling_twin
            extra = {"repeat": 3}
        sampled = size.replace(f"{n_samples / 1e6:.2f}M samples", f"{kept / 1e6:.2f}M of {n_samples / 1e6:.2f}M kept")
        out.append({"name": "traverse_grids", "size": size, "samples": n_samples, "fns": march, **extra})
        out.append({"name": "OccGridEstimator.sampling (sigma_fn)", "size": sampled, "samples": kept, "fns": samp,
                    **extra})
        if not quick and not with_twin:
            for case in out[-2:]:
                case["targets"] = dict(TARGETS)
    return out


def main(argv=None) -> int:
    """Run the cases interleaved (A B A B ...) and print the best wall time of each, its
    process CPU time and samples per second. ``--threads N`` sets torch's (and so the
    launcher's) thread count; ``--quick`` the tiny sizes."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m nerfkern.bench.bench_grid", description=main.__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--device", default="cpu")
    args = p.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    print(f"torch threads: {torch.get_num_threads()}")
    from .measure import synchronize

    for case in cases(args.quick, args.device):
        repeat = 1 if args.quick else min(args.repeat, case.get("repeat", args.repeat))
        print(f"\n{case['name']}  [{case['size']}]")
        wall = {label: [] for label in case["fns"]}
        cpu = {label: [] for label in case["fns"]}
        for _ in range(repeat + 1):  # the first round warms up
            for label, fn in case["fns"].items():
                synchronize(args.device)
                t0, c0 = time.perf_counter(), time.process_time()
                fn()
                synchronize(args.device)
                wall[label].append(time.perf_counter() - t0)
                cpu[label].append(time.process_time() - c0)
        best = {label: min(v[1:] or v) for label, v in wall.items()}
        best_torch = min(v for k, v in best.items() if k != "warp")
        for label, t in best.items():
            c = min(cpu[label][1:] or cpu[label])
            print(f"  {label:<32} {t * 1e3:10.1f} ms (cpu {c * 1e3:8.1f} ms)  {case['samples'] / t / 1e6:7.2f} M "
                  f"samples/s  {t / best_torch:6.3f}x best torch")
    return 0


if __name__ == "__main__":
    sys.exit(main())
