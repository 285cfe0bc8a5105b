"""One preset's training step in two variants, A and B, their steps alternating (A B A B ...)
on one Trainer in one process, on the built-in scene.

    python -m nerfkern.bench.compare_step --a model.sampler.reuse_encoding=false \\
        [--b model.sampler.reuse_encoding=true] [--preset ngp] [--warmup 300] [--steps 40] [--threads 1]

A variant is a list of ``PATH=VALUE`` settings of attributes reached from the
:class:`~nerfkern.nerf.train.Trainer` (``model.sampler.reuse_encoding``,
``model.field.autocast_bf16``, ...); ``--b`` defaults to the attributes' values after the
warm-up. One Trainer trains ``--warmup`` untimed steps in its own configuration, then
``--steps`` timed steps per variant, the settings of A or B applied before each step: the same
model state and ray distribution for both (settings that do not change the results leave the
training exactly as it would be without them). Prints, per variant, the minimum and median
wall-clock and thread-CPU time of a step (on a loaded machine the CPU time is the steadier),
the B/A ratios, and the load average before and after. The thread count is fixed (no thread
governor).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from .common import setting_value


def _parse(items, p) -> list:
    out = []
    for item in items:
        path, sep, value = item.partition("=")
        if not sep or not path.strip():
            p.error(f"a setting is PATH=VALUE, got {item!r}")
        out.append((path.strip().split("."), setting_value(value)))
    return out


def _target(obj, path):
    for name in path[:-1]:
        obj = getattr(obj, name)
    if not hasattr(obj, path[-1]):
        raise AttributeError(f"{'.'.join(path)}: {type(obj).__name__} has no attribute {path[-1]!r}")
    return obj


def _apply(trainer, settings) -> None:
    for path, value in settings:
        setattr(_target(trainer, path), path[-1], value)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m nerfkern.bench.compare_step", description=__doc__.split("\n\n")[0])
    p.add_argument("--a", action="append", required=True, metavar="PATH=VALUE", help="a setting of variant A")
    p.add_argument("--b", action="append", default=[], metavar="PATH=VALUE",
                   help="a setting of variant B (default: A's attributes as the warm-up left them)")
    p.add_argument("--preset", default="ngp")
    p.add_argument("--warmup", type=int, default=300, help="untimed steps before the timed ones")
    p.add_argument("--steps", type=int, default=40, help="timed steps per variant")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", default=None, help="built-in scene folder (default: the CLI's demo scene)")
    args = p.parse_args(argv)
    if args.steps < 1 or args.warmup < 0:
        p.error("--steps must be >= 1 and --warmup >= 0")
    a, b = _parse(args.a, p), _parse(args.b, p)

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
        if not b:
            b = [(path, getattr(_target(trainer, path), path[-1])) for path, _ in a]
        trainer.model.train()
        wall = {"A": [], "B": []}
        cpu = {"A": [], "B": []}
        for k in range(2 * args.steps):
            name, settings = (("A", a), ("B", b))[k % 2]
            _apply(trainer, settings)
            batch = trainer.next_batch()
            t0, c0 = time.perf_counter(), time.thread_time()
            loss, _ = trainer.step(batch)
            float(loss)
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.thread_time() - c0)
    load1 = os.getloadavg()
    show = lambda s: ", ".join(f"{'.'.join(path)}={value!r}" for path, value in s)  # noqa: E731
    print(f"{args.preset} preset, {args.threads} thread(s), {args.warmup} warm-up steps, {args.steps} steps per "
          f"variant, alternating")
    print(f"A: {show(a)}\nB: {show(b)}")
    print(f"{'':4} {'wall min':>9} {'wall med':>9} {'cpu min':>9} {'cpu med':>9}  (ms/step)")
    stats = {}
    for name in ("A", "B"):
        w, c = wall[name], cpu[name]
        stats[name] = (min(w), statistics.median(w), min(c), statistics.median(c))
        print(f"{name:4} " + " ".join(f"{1e3 * v:9.2f}" for v in stats[name]))
    print("B/A  " + " ".join(f"{sb / sa:9.3f}" for sa, sb in zip(stats["A"], stats["B"])))
    print(f"load average before {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, "
          f"after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
