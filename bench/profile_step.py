"""Where one training step of a preset spends its time: a per-op table from torch.profiler.

    python -m nerfkern.bench.profile_step [--preset ngp] [--warmup 300] [--steps 50] [--threads 1]
                                          [--set autocast_bf16=false ...]

One :class:`~nerfkern.nerf.train.Trainer` (a :class:`~nerfkern.nerf.splat.SplatTrainer` for
the ``splat`` preset, CPU only) on the built-in scene trains ``--warmup`` untimed steps (so the
occupancy grid and the densities, or the densified Gaussians, are those of a run in progress), then
``--steps`` steps under ``torch.profiler`` (CPU activities; CUDA too with ``--device cuda``).
Prints the wall-clock time per step, then one row per profiled op, sorted by self time:
its calls per step, self time and total time (self + children) per step in ms, and its share
of the step's wall time. nerfkern's ops appear under their custom-op names
(``nerfkern::hash_grid_encoding``, ``nerfkern::hash_grid_encoding_backward``, ...). A call
with gradients goes through torch's autograd dispatch, whose record
(``GeneratedBackwardFor_nerfkern_<op>_default``) sits inside the op's and holds its kernel's
time: such rows are shown as ``nerfkern::<op> [forward, autograd]`` (the op's own row then
holds only the calls without gradients, and the wrapper), and the autograd nodes
(``..._defaultBackward``) as ``nerfkern::<op> [autograd node]``. ``--group`` folds the rows into the families of
:data:`GROUPS` (MLP matmuls, hash grid, grid march, compositing, optimiser, ...). The thread
count is fixed (no thread governor); ``--json FILE`` writes the rows.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from .common import parse_overrides

#: Families of ops for ``--group``: the first pattern contained in an op's name decides.
GROUPS = (
    ("hash grid", ("hash_grid",)),
    ("spherical harmonics", ("spherical_harmonics",)),
    ("positional encoding", ("positional_encoding",)),
    ("grid march / visibility", ("traverse_grids", "march", "visibility", "compact", "ray_aabb")),
    ("compositing", ("volume_render", "render_weight", "render_transmittance", "accumulate")),
    ("sampling", ("sample_pdf", "merge_sorted", "importance_sampling", "searchsorted")),
    ("losses", ("distortion_loss", "pdf_loss", "mse_loss")),
    ("MLP matmuls", ("aten::mm", "aten::addmm", "aten::bmm", "aten::linear", "aten::matmul")),
    ("optimiser", ("Optimizer.step", "_fused_adam", "adam")),
    ("splat rasterizer", ("rasterize_to_pixels",)),
    ("splat projection and binning", ("fully_fused_projection", "isect_")),
)


_AUTOGRAD = "GeneratedBackwardFor_nerfkern_"


def label(name: str) -> str:
    """A profiler record's name, with torch's autograd records of nerfkern's ops named after the
    op (module docstring)."""
    if name.startswith(_AUTOGRAD):
        rest = name[len(_AUTOGRAD):]
        if rest.endswith("_defaultBackward"):
            return f"nerfkern::{rest[:-len('_defaultBackward')]} [autograd node]"
        if rest.endswith("_default"):
            return f"nerfkern::{rest[:-len('_default')]} [forward, autograd]"
    return name


def _group(name: str) -> str:
    low = name.lower()
    for group, patterns in GROUPS:
        if any(p.lower() in low for p in patterns):
            return group
    return "other"


def profile(preset: str = "ngp", warmup: int = 300, steps: int = 50, threads: int = 1, seed: int = 0,
            data=None, device: str = "cpu", overrides=None):
    """Profile ``steps`` training steps after ``warmup``; returns ``(ms_per_step, rows)`` with a
    row ``{"name", "calls", "self_ms", "total_ms"}`` per op, per step, sorted by self time."""
    import torch
    from torch.profiler import ProfilerActivity, profile as torch_profile

    from nerfkern.cli import DEFAULT_DEMO_DATA
    from nerfkern.nerf.config import make_config
    from nerfkern.nerf.runtime import tune_allocator
    from nerfkern.nerf.scene import ensure_scene
    from nerfkern.nerf.train import Trainer
    from nerfkern.nerf.splat import SplatTrainer

    tune_allocator()
    data = Path(data) if data else DEFAULT_DEMO_DATA
    ensure_scene(data)
    cfg = make_config(preset, threads=threads, adaptive_threads=False, max_train_seconds=None, seed=seed,
                      steps=warmup + steps, **(overrides or {}))
    splat = cfg.field.kind == "gaussians"
    if device != "cpu" and splat:
        raise ValueError("profile_step --device cuda: the splat preset profiles on the CPU only")
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device == "cuda" else [])
    with tempfile.TemporaryDirectory() as tmp:
        trainer = (SplatTrainer if splat else Trainer)(data, cfg, out_dir=tmp, name="profile", log=lambda s: None)
        if device != "cpu":
            trainer.model.to(device)
            trainer.rays_o, trainer.rays_d, trainer.rgb = (t.to(device) for t in
                                                           (trainer.rays_o, trainer.rays_d, trainer.rgb))
        trainer.run(stop_at=warmup, progress=False)
        trainer.model.train()
        batches = [trainer.next_batch() for _ in range(steps)]
        with torch_profile(activities=activities) as prof:
            t0 = time.perf_counter()
            for batch in batches:
                trainer.step(batch)
            if device == "cuda":
                torch.cuda.synchronize()
            wall = time.perf_counter() - t0
    rows = []
    for e in prof.key_averages():
        rows.append({"name": label(e.key), "calls": e.count / steps, "self_ms": e.self_cpu_time_total / 1e3 / steps,
                     "total_ms": e.cpu_time_total / 1e3 / steps})
    rows.sort(key=lambda r: -r["self_ms"])
    return 1e3 * wall / steps, rows


def grouped(rows):
    """``rows`` folded into :data:`GROUPS` (self times add up; calls and totals are not kept)."""
    out = {}
    for r in rows:
        g = _group(r["name"])
        out[g] = out.get(g, 0.0) + r["self_ms"]
    return sorted(({"name": g, "self_ms": ms} for g, ms in out.items()), key=lambda r: -r["self_ms"])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m nerfkern.bench.profile_step", description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="ngp")
    p.add_argument("--warmup", type=int, default=300, help="untimed steps before the profiled ones")
    p.add_argument("--steps", type=int, default=50, help="profiled steps")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", default=None, help="built-in scene folder (default: the CLI's demo scene)")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    p.add_argument("--top", type=int, default=25, help="rows to print (0: all)")
    p.add_argument("--group", action="store_true", help="fold the rows into op families")
    p.add_argument("--json", help="write the rows (per step) to this file")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="a flat config name set on the preset (repeatable), e.g. autocast_bf16=false")
    args = p.parse_args(argv)
    try:
        overrides = parse_overrides(args.set)
    except ValueError as e:
        p.error(str(e))
    for name in ("warmup", "steps", "threads"):
        if getattr(args, name) < (0 if name == "warmup" else 1):
            p.error(f"--{name} must be >= {0 if name == 'warmup' else 1}, got {getattr(args, name)}")
    import torch

    if args.device == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda: no CUDA device available (torch.cuda.is_available() is False)")
    load0 = os.getloadavg()
    step_ms, rows = profile(args.preset, args.warmup, args.steps, args.threads, args.seed, args.data, args.device,
                            overrides)
    load1 = os.getloadavg()
    settings = "".join(f", {k}={v!r}" for k, v in overrides.items())
    print(f"{args.preset} preset{settings}, built-in scene, {args.threads} thread(s), {args.warmup} steps first, then "
          f"{args.steps} profiled steps: {step_ms:.1f} ms/step (wall clock, under the profiler)")
    shown = grouped(rows) if args.group else rows
    top = shown if args.top == 0 else shown[:args.top]
    if args.group:
        print(f"{'family':<32} {'self ms/step':>12} {'share':>7}")
        for r in top:
            print(f"{r['name']:<32} {r['self_ms']:12.2f} {r['self_ms'] / step_ms:7.1%}")
    else:
        print(f"{'op':<64} {'calls':>6} {'self ms':>9} {'total ms':>9} {'share':>7}")
        for r in top:
            print(f"{r['name'][:64]:<64} {r['calls']:6.1f} {r['self_ms']:9.2f} {r['total_ms']:9.2f} "
                  f"{r['self_ms'] / step_ms:7.1%}")
    print(f"load average before {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, "
          f"after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"preset": args.preset, "threads": args.threads, "step_ms": step_ms,
                                               "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
