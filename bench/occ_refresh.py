"""The occupancy-grid refresh of a run in progress: nerfacc's update against nerfkern's, in turns.

    python -m nerfkern.bench.occ_refresh [--preset ngp] [--warmup 300] [--rounds 8] [--threads 1]
                                         [--set NAME=VALUE ...]

One :class:`~nerfkern.nerf.train.Trainer` on the built-in scene trains ``--warmup`` steps (so
the grid and the field are those of a run in progress), then ``--rounds`` times runs one
refresh of the grid (the sampler's ``before_step`` at an update step past the warm-up, or in
it with ``--warmup`` below the preset's ``warmup_steps``) twice from the same state and random
state: A, nerfacc 0.5.3's ``OccGridEstimator._update`` line for line (:func:`nerfacc_update`:
every draw evaluated, advanced indexing, the visibility masks), and B,
:class:`nerfkern.OccGridEstimator`'s. It checks that both leave the same ``occs``,
``binaries`` and random state, bit for bit, and prints per variant the minimum and median
thread-CPU and wall-clock time of a refresh, the points the field was evaluated at, the B/A
ratios, the saving per training step (a refresh every ``update_every`` steps) and the load
average. The thread count is fixed.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from .common import parse_overrides


def nerfacc_update(est, step: int, occ_eval_fn, occ_thre: float = 0.01, ema_decay: float = 0.95,
                   warmup_steps: int = 256):
    """nerfacc 0.5.3's ``OccGridEstimator._update`` on ``est``, line for line (the oracle and
    baseline of :meth:`nerfkern.OccGridEstimator._update`). Returns the cells drawn, per level."""
    import torch

    if step < warmup_steps:
        lvl_indices = []
        for lvl in range(est.levels):
            cell_ids = lvl * est.cells_per_lvl + est.grid_indices
            lvl_indices.append(est.grid_indices[est.occs[cell_ids] >= 0.0])
    else:
        n = est.cells_per_lvl // 4
        lvl_indices = []
        for lvl in range(est.levels):
            uniform_indices = torch.randint(est.cells_per_lvl, (n,), device=est.occs.device)
            cell_ids = lvl * est.cells_per_lvl + uniform_indices
            uniform_indices = uniform_indices[est.occs[cell_ids] >= 0.0]
            occupied_indices = torch.nonzero(est.binaries[lvl].flatten())[:, 0]
            if n < len(occupied_indices):
                selector = torch.randint(len(occupied_indices), (n,), device=est.occs.device)
                occupied_indices = occupied_indices[selector]
            lvl_indices.append(torch.cat([uniform_indices, occupied_indices], dim=0))
    for lvl, indices in enumerate(lvl_indices):
        grid_coords = est.grid_coords[indices]
        x = (grid_coords + torch.rand_like(grid_coords, dtype=torch.float32)) / est.resolution
        x = est.aabbs[lvl, :3] + x * (est.aabbs[lvl, 3:] - est.aabbs[lvl, :3])
        occ = occ_eval_fn(x).squeeze(-1)
        cell_ids = lvl * est.cells_per_lvl + indices
        est.occs[cell_ids] = torch.maximum(est.occs[cell_ids] * ema_decay, occ)
    thre = torch.clamp(est.occs[est.occs >= 0].mean(), max=occ_thre)
    est.binaries = (est.occs > thre).view(est.binaries.shape)
    return lvl_indices


def compare(preset: str = "ngp", warmup: int = 300, rounds: int = 8, threads: int = 1, seed: int = 0, data=None,
            overrides=None) -> dict:
    """Time ``rounds`` refreshes per variant (module docstring); returns per variant the lists
    ``cpu``, ``wall`` (seconds) and ``points``, and ``update_every``, ``update_step``."""
    import torch

    from nerfkern.cli import DEFAULT_DEMO_DATA
    from nerfkern.nerf.config import OccGridConfig, make_config
    from nerfkern.nerf.runtime import tune_allocator
    from nerfkern.nerf.scene import ensure_scene
    from nerfkern.nerf.train import Trainer

    tune_allocator()
    data = Path(data) if data else DEFAULT_DEMO_DATA
    ensure_scene(data)
    cfg = make_config(preset, threads=threads, adaptive_threads=False, max_train_seconds=None, seed=seed,
                      steps=max(warmup, 1), **(overrides or {}))
    if not isinstance(cfg.sampler, OccGridConfig):
        raise ValueError(f"the {preset} preset's sampler has no occupancy grid")
    out = {"A": {"cpu": [], "wall": [], "points": []}, "B": {"cpu": [], "wall": [], "points": []}}
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(data, cfg, out_dir=tmp, name="bench", log=lambda s: None)
        trainer.run(stop_at=warmup, progress=False)
        trainer.model.train()
        sampler, field = trainer.model.sampler, trainer.model.field
        est = sampler.estimator
        n = sampler.update_every
        step = -(-warmup // n) * n  # the next update step
        torch.set_num_threads(threads)
        out["update_every"], out["update_step"] = n, step
        with torch.no_grad():
            for _ in range(rounds):
                state, rng = {k: v.clone() for k, v in est.state_dict().items()}, torch.get_rng_state()
                results = {}
                for name in ("A", "B"):
                    est.load_state_dict(state)
                    torch.set_rng_state(rng)
                    points = []

                    def occ_eval_fn(x):
                        points.append(x.shape[0])
                        return field.density(x)[..., None] * sampler.step_size

                    t0, c0 = time.perf_counter(), time.thread_time()
                    if name == "A":
                        nerfacc_update(est, step, occ_eval_fn, occ_thre=sampler.occ_thre, ema_decay=sampler.ema_decay,
                                       warmup_steps=sampler.warmup_steps)
                    else:
                        est.update_every_n_steps(step, occ_eval_fn, occ_thre=sampler.occ_thre,
                                                 ema_decay=sampler.ema_decay, warmup_steps=sampler.warmup_steps, n=n)
                    out[name]["cpu"].append(time.thread_time() - c0)
                    out[name]["wall"].append(time.perf_counter() - t0)
                    out[name]["points"].append(sum(points))
                    results[name] = (est.occs.clone(), est.binaries.clone(), torch.get_rng_state())
                (oa, ba, ra), (ob, bb, rb) = results["A"], results["B"]
                if not (torch.equal(oa, ob) and torch.equal(ba, bb) and torch.equal(ra, rb)):
                    raise RuntimeError("nerfacc's update and nerfkern's left different grids")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m nerfkern.bench.occ_refresh", description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="ngp")
    p.add_argument("--warmup", type=int, default=300, help="training steps before the refreshes")
    p.add_argument("--rounds", type=int, default=8, help="refreshes per variant")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", default=None, help="built-in scene folder (default: the CLI's demo scene)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="a flat config name set on the preset (repeatable), e.g. grid_resolution=32")
    args = p.parse_args(argv)
    if args.rounds < 1 or args.warmup < 0 or args.threads < 1:
        p.error("--rounds and --threads must be >= 1 and --warmup >= 0")
    try:
        overrides = parse_overrides(args.set)
    except ValueError as e:
        p.error(str(e))
    load0 = os.getloadavg()
    r = compare(args.preset, args.warmup, args.rounds, args.threads, args.seed, args.data, overrides)
    load1 = os.getloadavg()
    print(f"{args.preset} preset, {args.threads} thread(s), {args.warmup} training steps, then {args.rounds} refreshes "
          f"(update step {r['update_step']}) per variant, in turns; the same grid, bit for bit")
    print("A: nerfacc's update; B: nerfkern's")
    print(f"{'':4} {'cpu min':>9} {'cpu med':>9} {'wall min':>9} {'wall med':>9} {'points':>8}  (ms/refresh)")
    stats = {}
    for name in ("A", "B"):
        c, w = r[name]["cpu"], r[name]["wall"]
        stats[name] = (min(c), statistics.median(c), min(w), statistics.median(w))
        print(f"{name:4} " + " ".join(f"{1e3 * v:9.2f}" for v in stats[name]) +
              f" {statistics.median(r[name]['points']):8.0f}")
    print("B/A  " + " ".join(f"{sb / sa:9.3f}" for sa, sb in zip(stats["A"], stats["B"])))
    per_step = 1e3 * (stats["A"][1] - stats["B"][1]) / r["update_every"]
    print(f"saved per training step (median cpu, a refresh every {r['update_every']} steps): {per_step:.2f} ms")
    print(f"load average before {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, "
          f"after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
