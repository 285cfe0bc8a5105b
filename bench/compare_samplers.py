"""Train the demo preset once per sampler on the built-in scene (default: hierarchical against
the occupancy-grid sampler; ``--samplers hierarchical,proposal`` for the proposal sampler),
same steps and seed, the runs' steps alternating (A B A B ...) in one process so that machine
load hits all alike; then evaluate each on the test split.

    python -m nerfkern.bench.compare_samplers [--steps 2500] [--threads 2] [--data DIR] [--out DIR]
        [--samplers hierarchical,occgrid] [--proposal-samples 64] [--proposal-nerf-samples 32]

Prints per variant: median and mean step time (the occupancy grid's refreshes and the
proposal networks' updates included), test PSNR/SSIM, evaluation time, samples per ray (the
grid's: kept after the visibility test, and marched; the proposal sampler's: the radiance
network's and the proposal networks'), and the load average before, every 500 steps (a quarter of the run, if
shorter) and after. Thread count fixed (no thread governor: the runs share the process).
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
    p.add_argument("--out", default=None, help="parent of the run folders (default: a temporary folder)")
    p.add_argument("--samplers", default="hierarchical,occgrid",
                   help="comma-separated samplers to compare (default: hierarchical,occgrid)")
    p.add_argument("--proposal-samples", default=None,
                   help="proposal sampler: comma-separated intervals per proposal level (default: the config's, 64)")
    p.add_argument("--proposal-nerf-samples", type=int, default=None,
                   help="proposal sampler: intervals per ray of the network pass (default: the config's, 32)")
    args = p.parse_args(argv)
    samplers = [s.strip() for s in args.samplers.split(",") if s.strip()]
    if len(set(samplers)) != len(samplers) or not samplers:
        p.error(f"--samplers must name distinct samplers, got {args.samplers!r}")
    prop = {}
    if args.proposal_samples:
        prop["proposal_samples"] = tuple(int(n) for n in args.proposal_samples.split(","))
    if args.proposal_nerf_samples is not None:
        prop["proposal_nerf_samples"] = args.proposal_nerf_samples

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
    for sampler in samplers:
        cfg = make_config("demo", sampler=sampler, steps=args.steps, seed=args.seed, threads=args.threads,
                          adaptive_threads=False, max_train_seconds=None, log_every=100,
                          **(prop if sampler == "proposal" else {}))
        trainers[sampler] = Trainer(data, cfg, out_dir=out, name=sampler, log=lambda *a: None)
        times[sampler] = []
    torch.set_num_threads(args.threads)
    for t in trainers.values():
        t.model.train()
    every = max(1, min(500, args.steps // 4))
    for step in range(args.steps):
        for sampler, t in trainers.items():
            batch = t.next_batch()
            t0 = time.perf_counter()
            t.step(batch)
            times[sampler].append(time.perf_counter() - t0)
        if (step + 1) % every == 0:
            print(f"step {step + 1}: " + ", ".join(f"{s} {1e3 * statistics.median(v[-every:]):.1f} ms"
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
        extra = ""
        if sampler == "occgrid":
            extra = (f", samples/ray {spr:.1f} kept of {tm['marched_per_ray_mean']:.1f} marched, grid "
                     f"{t.model.sampler.estimator.binaries.float().mean().item():.1%} occupied")
        elif sampler == "proposal":
            extra = (f", samples/ray {spr:.1f} (network) + {tm['proposal_samples_per_ray']} (proposal networks "
                     f"{list(t.cfg.sampler.samples)}), {t.n_params} parameters")
        else:
            c = t.cfg.sampler
            evals = c.n_coarse + c.n_fine + (c.n_coarse if c.fine_network and c.n_fine > 0 else 0)
            extra = f", samples/ray {c.n_coarse}+{c.n_fine} ({evals} network evaluations), {t.n_params} parameters"
        print(f"{sampler}: step median {1e3 * statistics.median(times[sampler]):.1f} ms, mean "
              f"{tm['step_ms_mean']:.1f} ms; test PSNR {m['psnr_mean']:.2f} dB, SSIM {m['ssim_mean']:.4f} "
              f"({m['n_views']} views); eval+write {eval_s:.1f} s{extra}", flush=True)
    print(f"load average after: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
