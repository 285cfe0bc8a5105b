"""Train the demo preset twice on the built-in scene, hierarchical sampler against the
occupancy-grid sampler, same steps and seed, the two runs' steps alternating (A B A B ...)
in one process so that machine load hits both alike; then evaluate both on the test split.

    python -m nerfkern.bench.compare_samplers [--steps 2500] [--threads 2] [--data DIR] [--out DIR]

Prints per variant: median and mean step time (the occupancy grid's refreshes included),
test PSNR/SSIM, evaluation time, samples per ray (the grid's: kept after the visibility
test, and marched), and the load average before and after. Thread count fixed (no thread
governor: the two runs share the process).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m nerfkern.bench.compare_samplers", description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=2500)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", default=None, help="built-in scene folder (default: the CLI's demo scene)")
    p.add_argument("--out", default=None, help="parent of the two run folders (default: a temporary folder)")
    args = p.parse_args(argv)

    import torch

    from nerfkern.cli import DEFAULT_DEMO_DATA
    from nerfkern.nerf.config import make_config
    from nerfkern.nerf.scene import ensure_scene
    from nerfkern.nerf.train import Trainer

    data = Path(args.data) if args.data else DEFAULT_DEMO_DATA
    ensure_scene(data)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="compare_samplers-"))
    print(f"load average before: {os.getloadavg()}  scene: {data}  runs: {out}", flush=True)
    trainers, times = {}, {}
    for sampler in ("hierarchical", "occgrid"):
        cfg = make_config("demo", sampler=sampler, steps=args.steps, seed=args.seed, threads=args.threads,
                          adaptive_threads=False, max_train_seconds=None, log_every=100)
        trainers[sampler] = Trainer(data, cfg, out_dir=out, name=sampler, log=lambda *a: None)
        times[sampler] = []
    torch.set_num_threads(args.threads)
    for t in trainers.values():
        t.renderer.train()
    for step in range(args.steps):
        for sampler, t in trainers.items():
            t0 = time.perf_counter()
            t.step()
            times[sampler].append(time.perf_counter() - t0)
        if (step + 1) % 500 == 0:
            print(f"step {step + 1}: " + ", ".join(f"{s} {1e3 * statistics.median(v[-500:]):.1f} ms"
                                                     for s, v in times.items()) + f"  load {os.getloadavg()}",
                  flush=True)
    for sampler, t in trainers.items():
        t.loop_time = t.train_time = sum(times[sampler])
        t.first_step_time = times[sampler][0]
        t0 = time.perf_counter()
        res = t.finish()
        eval_s = time.perf_counter() - t0
        m, tm = res.metrics, res.metrics["timing"]
        spr = tm.get("samples_per_ray_mean")
        extra = (f", samples/ray {spr:.1f} kept of {tm['marched_per_ray_mean']:.1f} marched, grid "
                 f"{t.renderer.estimator.binaries.float().mean().item():.1%} occupied" if spr is not None else "")
        print(f"{sampler}: step median {1e3 * statistics.median(times[sampler]):.1f} ms, mean "
              f"{tm['step_ms_mean']:.1f} ms; test PSNR {m['psnr_mean']:.2f} dB, SSIM {m['ssim_mean']:.4f} "
              f"({m['n_views']} views); eval+write {eval_s:.1f} s{extra}", flush=True)
    print(f"load average after: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
