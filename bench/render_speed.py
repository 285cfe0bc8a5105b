"""Rendering speed of the NeRF presets, interleaved in one process so that the machine's load
falls on all of them alike: test views rendered per second, as ``metrics.json``'s ``fps``
measures it (the model's forward passes over a test view's rays in chunks of the preset's
``eval_chunk``, without ray generation or scoring).

    python -m nerfkern.bench.render_speed [--presets demo,tiny,nerfacto,vanilla] [--steps 1]
        [--rounds 3] [--threads 1] [--set KEY=VALUE ...]

Each preset trains ``--steps`` steps on its default scene (``nerfkern demo``'s: the box scene,
the unbounded scene for ``nerfacto``), then test view 0 is rendered once per round, the
presets taking turns; the median time gives the fps. For presets whose samples per ray are
fixed (the hierarchical sampler of ``demo``, ``tiny``, ``vanilla``; the proposal sampler of
``nerfacto``) a view's cost does not depend on how long the networks trained; for the
occupancy grid (``ngp``) it does, so measure it after a full run (``metrics.json``). ``--set``
overrides flat config names of every preset (``--set autocast_bf16=False``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import tempfile
import time

from .common import parse_overrides


def _load() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:  # pragma: no cover
        return "n/a"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m nerfkern.bench.render_speed", description=__doc__.split("\n\n")[0])
    p.add_argument("--presets", default="demo,tiny,nerfacto,vanilla")
    p.add_argument("--steps", type=int, default=1)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--box-data", default=None, help="the box scene (default: nerfkern demo's)")
    p.add_argument("--unbounded-data", default=None, help="the unbounded scene (default: nerfkern demo's)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    sets = parse_overrides(args.set)

    import torch

    from nerfkern.cli import DEFAULT_DEMO360_DATA, DEFAULT_DEMO_DATA
    from nerfkern.nerf.config import make_config
    from nerfkern.nerf.scene import ensure_scene
    from nerfkern.nerf.scene360 import ensure_unbounded_scene
    from nerfkern.nerf.train import Trainer, load_split

    torch.set_num_threads(args.threads)
    out = tempfile.mkdtemp(prefix="nerfkern-render-speed-")
    runs = []
    for preset in [s.strip() for s in args.presets.split(",") if s.strip()]:
        data = (ensure_unbounded_scene(args.unbounded_data or DEFAULT_DEMO360_DATA) if preset == "nerfacto"
                else ensure_scene(args.box_data or DEFAULT_DEMO_DATA))
        cfg = make_config(preset, **dict(sets, steps=args.steps, threads=args.threads, adaptive_threads=False))
        cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, max_train_seconds=None))  # every step
        t = Trainer(data, cfg, out_dir=out, name=preset, log=lambda s: None)
        t.run(progress=False)
        test = load_split(data, "test", cfg)
        o, d = (x.reshape(-1, 3) for x in test.rays(0))
        t.model.eval()
        runs.append((preset, t.model, o, d, cfg.run.eval_chunk, (test.width, test.height), []))
    for _ in range(args.rounds):
        for preset, model, o, d, chunk, res, times in runs:
            t0 = time.perf_counter()
            model.render_rays_chunked(o, d, chunk=chunk)
            times.append(time.perf_counter() - t0)
            print(f"{preset}: {times[-1]:.3f} s, load {_load()}", flush=True)
    print("\n| preset | resolution | s per view (median) | fps | load after |")
    print("|---|---|---|---|---|")
    for preset, _, _, _, _, (w, h), times in runs:
        m = statistics.median(times)
        print(f"| {preset} | {w}x{h} | {m:.3f} | {1.0 / m:.2f} | {_load()} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
