"""Train presets one after the other on a scene for the same training time, with a test-PSNR
curve: the ``nerfacto`` preset (contraction, hash-grid proposal networks) against ``ngp`` (the
scene box, an occupancy grid) on the built-in unbounded scene by default.

    python -m nerfkern.bench.compare_unbounded [--data DIR] [--presets nerfacto,ngp] [--seconds 300]
        [--every 60] [--eval-views 3] [--ngp-aabb X0,Y0,Z0,X1,Y1,Z1] [--threads 2] [--out DIR]
        [--set KEY=VALUE ...]

Each run trains until its training time (evaluation excluded) reaches ``--seconds`` or its
preset's steps are done (the learning-rate schedule spans the preset's steps); every
``--every`` seconds of training it evaluates the first ``--eval-views`` test views, and at the
end every test view. ``ngp`` needs a scene box, which the unbounded scene does not record:
``--ngp-aabb`` (default: a box around the cameras' ring and the near ground, in the scene's
own coordinates). ``--set`` overrides flat config names of every run (``--set
proposal_nerf_samples=32``). Prints each run's curve (training seconds, steps, test PSNR, load
average) and a summary table. Thread count fixed (no thread governor).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

from .common import parse_overrides

#: The ngp preset's box on the unbounded scene: the cameras' ring (radius 3.2) and the ground to
#: radius 4, from the ground plane (z = -0.79) to above the highest camera.
DEFAULT_NGP_AABB = (-4.0, -4.0, -0.8, 4.0, 4.0, 2.4)


def _load() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:  # pragma: no cover
        return "n/a"


def _psnr(model, ds, chunk: int, views: int) -> float:
    import torch

    from nerfkern.nerf.metrics import psnr

    model.eval()
    vals = []
    rays_o, rays_d = ds.rays()
    for k in range(min(views, len(ds))):
        out = model.render_rays_chunked(rays_o[k].reshape(-1, 3), rays_d[k].reshape(-1, 3), chunk=chunk)
        vals.append(float(psnr(out.rgb.reshape(ds.images[k].shape).clamp(0, 1), ds.images[k])))
    model.train()
    torch.cuda.empty_cache() if torch.cuda.is_available() else None
    return sum(vals) / len(vals)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m nerfkern.bench.compare_unbounded", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=None, help="scene folder (default: the demo's unbounded scene, made if missing)")
    p.add_argument("--presets", default="nerfacto,ngp")
    p.add_argument("--seconds", type=float, default=300.0)
    p.add_argument("--every", type=float, default=60.0)
    p.add_argument("--eval-views", type=int, default=3)
    p.add_argument("--ngp-aabb", default=",".join(str(v) for v in DEFAULT_NGP_AABB))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)

    import torch

    from nerfkern.cli import DEFAULT_DEMO360_DATA
    from nerfkern.nerf.config import make_config
    from nerfkern.nerf.scene360 import ensure_unbounded_scene
    from nerfkern.nerf.train import Trainer, load_split

    data = Path(args.data) if args.data else ensure_unbounded_scene(DEFAULT_DEMO360_DATA)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="nerfkern-unbounded-"))
    sets = parse_overrides(args.set)
    torch.set_num_threads(args.threads)
    rows = []
    for preset in [s.strip() for s in args.presets.split(",") if s.strip()]:
        kw = dict(sets, threads=args.threads, seed=args.seed, max_train_seconds=None)
        if preset == "ngp":
            kw["aabb"] = tuple(float(v) for v in args.ngp_aabb.split(","))
        # the preset's steps (or --set steps=N): its learning-rate schedule, and the end of the run before --seconds
        cfg = make_config(preset, **{k: v for k, v in kw.items() if k != "aabb"})
        if "aabb" in kw:
            cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, aabb=kw["aabb"]))
        cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, adaptive_threads=False))
        t = Trainer(data, cfg, out_dir=out, name=f"{preset}-{time.strftime('%H%M%S')}", log=lambda s: None)
        test = load_split(data, "test", cfg)
        print(f"{preset}: load {_load()}", flush=True)
        curve, next_eval = [], args.every
        t.model.train()
        while True:
            ts = time.perf_counter()
            loss, mse = t.step(t.next_batch())
            float(loss)
            t.train_time += time.perf_counter() - ts
            done = t.train_time >= args.seconds or t.global_step >= cfg.optim.steps
            if t.train_time >= next_eval or done:
                final = done
                views = len(test) if final else args.eval_views
                v = _psnr(t.model, test, cfg.run.eval_chunk, views)
                curve.append((t.train_time, t.global_step, v, views, _load()))
                print(f"  {t.train_time:7.1f} s  step {t.global_step:5d}  test PSNR {v:6.2f} dB "
                      f"({views} views)  load {curve[-1][4]}", flush=True)
                next_eval += args.every
                if final:
                    break
        rows.append((preset, curve[-1], 1e3 * t.train_time / t.global_step))
    print("\n| preset | train s | steps | ms/step | test PSNR (all views) | load after |")
    print("|---|---|---|---|---|---|")
    for preset, (s, steps, v, views, load), ms in rows:
        print(f"| {preset} | {s:.0f} | {steps} | {ms:.0f} | {v:.2f} dB ({views}) | {load} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
