"""Per-step training time of one preset on the warp backend against the torch backend, on the
built-in scene, the two backends' steps alternating (A B A B ...) in one process.

    python -m nerfkern.bench.compare_backends [--preset ngp] [--warmup 300] [--steps 40] [--threads 2]

One :class:`~nerfkern.nerf.train.Trainer` trains ``--warmup`` steps on the warp backend (so
that the occupancy grid and the densities are those of a run in progress, not of an empty
start), then runs ``--steps`` timed steps per backend, switching the very same model and
networks between nerfkern's Warp ops and their pure-torch twins
(:meth:`~nerfkern.nerf.model.NeRFModel.set_backend`) before every step: the same
state, the same rays distribution, the same grid refreshes (each backend's own estimator
ops). Prints the median and mean step time per backend, their ratio, the samples per ray
and the load average before and after. The thread count is fixed (no thread governor).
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
    p = argparse.ArgumentParser(prog="python -m nerfkern.bench.compare_backends", description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="ngp")
    p.add_argument("--warmup", type=int, default=300, help="untimed warp steps before the timed ones")
    p.add_argument("--steps", type=int, default=40, help="timed steps per backend")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", default=None, help="built-in scene folder (default: the CLI's demo scene)")
    args = p.parse_args(argv)

    import torch

    from nerfkern.cli import DEFAULT_DEMO_DATA
    from nerfkern.nerf.config import make_config
    from nerfkern.nerf.runtime import tune_allocator
    from nerfkern.nerf.scene import ensure_scene
    from nerfkern.nerf.train import Trainer

    tune_allocator()
    data = Path(args.data) if args.data else DEFAULT_DEMO_DATA
    ensure_scene(data)
    cfg = make_config(args.preset, threads=args.threads, adaptive_threads=False, max_train_seconds=None,
                      seed=args.seed, steps=args.warmup + 2 * args.steps)
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(data, cfg, out_dir=tmp, name="bench", log=lambda s: None)
        trainer.run(stop_at=args.warmup, progress=False)
        model = trainer.model
        times = {"warp": [], "torch": []}
        kept = {"warp": 0, "torch": 0}
        for k in range(2 * args.steps):
            backend = ("warp", "torch")[k % 2]
            model.set_backend(backend)
            before = trainer.counts["samples"]
            batch = trainer.next_batch()
            t0 = time.perf_counter()
            trainer.step(batch)
            times[backend].append(time.perf_counter() - t0)
            kept[backend] += trainer.counts["samples"] - before
        model.set_backend("warp")
    load1 = os.getloadavg()
    print(f"{args.preset} preset, built-in scene, {args.threads} threads, {cfg.optim.batch_rays} rays/step, "
          f"{args.warmup} warp steps first, then {args.steps} steps per backend alternating")
    med = {}
    for backend, v in times.items():
        med[backend] = statistics.median(v)
        spr = kept[backend] / (args.steps * cfg.optim.batch_rays)
        print(f"  {backend:<6} median {1e3 * med[backend]:7.1f} ms/step, mean {1e3 * statistics.mean(v):7.1f} ms/step, "
              f"{spr:.1f} samples/ray")
    print(f"  torch / warp = {med['torch'] / med['warp']:.2f}")
    print(f"  load average before {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, "
          f"after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
