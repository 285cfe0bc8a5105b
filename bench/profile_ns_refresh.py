"""Where one occupancy-grid refresh of nerfstudio's ``instant-ngp`` spends its time on nerfkern.

    nerfkern run -- -m nerfkern.bench.profile_ns_refresh [--threads 2] [--step 0] [--json FILE]

Run it with nerfstudio installed, through ``nerfkern run`` (so ``nerfacc`` and ``tinycudann``
are nerfkern's fronts). It builds what nerfstudio 1.1.5's ``NGPModel.populate_modules`` builds
for a Blender scene with the method's defaults: a ``NerfactoField`` (the tcnn path: a
``tinycudann.NetworkWithInputEncoding`` hash grid, 16 levels of 2 features, 2^19 rows,
resolutions 16 to 2048, and a 64-wide MLP; ``SceneContraction`` with the L-inf norm) over the
box ``[-1.5, 1.5]^3`` and a ``nerfacc.OccGridEstimator`` of 4 levels at 128^3, and times one
refresh the way nerfstudio's training callback calls it
(``update_every_n_steps(step, occ_eval_fn=lambda x: field.density_fn(x) * render_step_size)``).
``--step 0`` is a warm-up refresh (every cell of every level: 4 x 128^3 points);
``--step 256`` or later is a refresh after warm-up (a quarter of the cells plus as many occupied
ones per level; the grid is seeded first so about a tenth of the cells are occupied).

It prints the refresh's wall time split into: the tiny-cuda-nn front's hash grid (nerfkern's
kernel, ``nerfkern::hash_grid_encoding``), the front's MLP (torch matmuls and activations in
``nerfkern.tcnn``), nerfstudio's share of ``density_fn`` (``RaySamples``, the contraction,
the selector, ``trunc_exp``), and the estimator's own work (cell choice, jitter, the EMA and the
threshold: the refresh minus ``occ_eval_fn``); then the top ops of ``torch.profiler`` by self
time. The untimed first refresh builds the kernels.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


class _Timer:
    def __init__(self):
        self.total = {}

    def wrap(self, key, fn):
        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.total[key] = self.total.get(key, 0.0) + time.perf_counter() - t0
        return timed


def build(seed: int = 0, resolution: int = 128):
    """nerfstudio's instant-ngp field and estimator for a Blender scene (module docstring)."""
    import torch
    import nerfacc
    from nerfstudio.data.scene_box import SceneBox
    from nerfstudio.field_components.spatial_distortions import SceneContraction
    from nerfstudio.fields.nerfacto_field import NerfactoField

    torch.manual_seed(seed)
    scene_box = SceneBox(aabb=torch.tensor([[-1.5, -1.5, -1.5], [1.5, 1.5, 1.5]]))
    field = NerfactoField(aabb=scene_box.aabb, appearance_embedding_dim=32, num_images=100, log2_hashmap_size=19,
                          max_res=2048, spatial_distortion=SceneContraction(order=float("inf")))
    scene_aabb = scene_box.aabb.flatten()
    render_step_size = ((scene_aabb[3:] - scene_aabb[:3]) ** 2).sum().sqrt().item() / 1000
    estimator = nerfacc.OccGridEstimator(roi_aabb=scene_aabb, resolution=resolution, levels=4)
    return field, estimator, render_step_size


def profile_refresh(step: int = 0, threads: int = 2, top: int = 15, resolution: int = 128):
    import torch
    from torch.profiler import ProfilerActivity, profile as torch_profile

    import nerfkern.tcnn as front
    from nerfkern.bench.profile_step import label

    torch.set_num_threads(threads)
    field, estimator, render_step_size = build(resolution=resolution)
    field.train()
    estimator.train()
    if not any(type(m).__module__ == "nerfkern.tcnn" for m in field.mlp_base.modules()):
        raise RuntimeError("the field's mlp_base holds no nerfkern.tcnn module: run this through `nerfkern run`")

    def occ_eval_fn(x):
        return field.density_fn(x) * render_step_size

    estimator.update_every_n_steps(step=0, occ_eval_fn=occ_eval_fn)  # untimed: builds the kernels
    if step >= 256:  # a grid in progress: about a tenth of the cells occupied
        with torch.no_grad():
            g = torch.Generator().manual_seed(1)
            estimator.occs.copy_(torch.rand(estimator.occs.shape, generator=g) * 0.02)
            estimator.binaries = (estimator.occs > 0.018).view(estimator.binaries.shape)

    timer = _Timer()
    hash_apply = front._HashGrid.apply
    mlp_apply = front._MLP.apply
    front._HashGrid.apply = timer.wrap("hash grid (nerfkern.tcnn -> nerfkern::hash_grid_encoding)", hash_apply)
    front._MLP.apply = timer.wrap("MLP (nerfkern.tcnn, torch matmuls)", mlp_apply)
    timed_eval = timer.wrap("occ_eval_fn", occ_eval_fn)
    n_points = []
    counted = lambda x: (n_points.append(x.shape[0]), timed_eval(x))[1]  # noqa: E731
    try:
        load0 = os.getloadavg()
        with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
            t0 = time.perf_counter()
            estimator.update_every_n_steps(step=step, occ_eval_fn=counted)
            wall = time.perf_counter() - t0
        load1 = os.getloadavg()
    finally:
        front._HashGrid.apply = hash_apply
        front._MLP.apply = mlp_apply
    t = timer.total
    hash_s = t.get("hash grid (nerfkern.tcnn -> nerfkern::hash_grid_encoding)", 0.0)
    mlp_s = t.get("MLP (nerfkern.tcnn, torch matmuls)", 0.0)
    eval_s = t.get("occ_eval_fn", 0.0)
    parts = [
        ("hash grid (nerfkern.tcnn -> nerfkern::hash_grid_encoding)", hash_s, "nerfkern"),
        ("MLP (nerfkern.tcnn: torch matmuls, activations)", mlp_s, "nerfkern"),
        ("nerfstudio density_fn: RaySamples, contraction, selector, trunc_exp", eval_s - hash_s - mlp_s, "nerfstudio"),
        ("estimator: cells, jitter, EMA, threshold (nerfkern.nerfacc)", wall - eval_s, "nerfkern"),
    ]
    ops = sorted(({"name": label(e.key), "calls": e.count, "self_s": e.self_cpu_time_total / 1e6}
                  for e in prof.key_averages()), key=lambda r: -r["self_s"])[:top]
    return {"step": step, "threads": threads, "resolution": resolution, "points": sum(n_points), "evaluations": len(n_points), "wall_s": wall,
            "parts": [{"part": p, "seconds": s, "share": s / wall, "owner": o} for p, s, o in parts],
            "ops": ops, "load_before": load0, "load_after": load1}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m nerfkern.bench.profile_ns_refresh", description=__doc__.split("\n\n")[0])
    p.add_argument("--step", type=int, default=0, help="0: a warm-up refresh (every cell); >= 256: after warm-up")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--top", type=int, default=15, help="profiler rows to print")
    p.add_argument("--resolution", type=int, default=128, help="occupancy-grid resolution (instant-ngp's 128)")
    p.add_argument("--json", help="write the result here")
    args = p.parse_args(argv)
    if args.step % 16 != 0 or args.step < 0:
        p.error("--step must be a non-negative multiple of 16 (the steps on which nerfstudio's callback refreshes)")
    if args.resolution < 1 or args.threads < 1:
        p.error("--resolution and --threads must be >= 1")
    result = profile_refresh(args.step, args.threads, args.top, args.resolution)
    print(f"instant-ngp occupancy-grid refresh at step {args.step}: {result['points']} points in "
          f"{result['evaluations']} occ_eval_fn calls, {result['wall_s']:.2f} s wall, {args.threads} thread(s)")
    print(f"{'part':<72} {'s':>7} {'share':>7}")
    for r in result["parts"]:
        print(f"{r['part']:<72} {r['seconds']:7.2f} {r['share']:7.1%}")
    nerfkern_share = sum(r["share"] for r in result["parts"] if r["owner"] == "nerfkern")
    print(f"{'nerfkern (hash grid + MLP through the tcnn front + estimator)':<72} {'':>7} {nerfkern_share:7.1%}")
    print(f"\n{'op (torch.profiler, self time)':<64} {'calls':>6} {'self s':>8}")
    for r in result["ops"]:
        print(f"{r['name'][:64]:<64} {r['calls']:6d} {r['self_s']:8.2f}")
    lb, la = result["load_before"], result["load_after"]
    print(f"load average before {lb[0]:.2f} {lb[1]:.2f} {lb[2]:.2f}, after {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
