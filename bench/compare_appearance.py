"""Per-image appearance embeddings on a scene whose training views differ in exposure and white
balance: the ``nerfacto`` preset with and without them, at equal steps, one after the other.

    python -m nerfkern.bench.compare_appearance [--data DIR] [--appearance 0.3] [--dims 0,32]
        [--steps 900] [--threads 1] [--scene-size 64] [--scene-views 60] [--set KEY=VALUE ...]

``--data`` (default: a folder under the system's temporary directory) receives the built-in
unbounded scene with ``make_unbounded_scene(appearance=...)`` unless it holds that scene
already. Each run trains ``--steps`` steps (the learning-rate schedule spans them) with a fixed
thread count and then scores the test views (which keep the scene's own colours) with the
field's fixed choice for views without an embedding (``mean``; with embeddings also ``zero``),
and again after fitting one gain per colour channel per view to the ground truth (what is left
once a view's exposure is matched), and the first three training views with their own
embeddings. Prints one line per run and a table.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

from .common import parse_overrides


#: make_unbounded_scene's defaults: left out of the call, so the scene's marker matches other runs'.
_SCENE_DEFAULTS = {"size": 64, "n_train": 60, "n_test": 10, "supersample": 2}


def _load() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:  # pragma: no cover
        return "n/a"


def _render(model, o, d, ids=None, chunk=4096):
    import torch

    out = []
    with torch.no_grad():
        for s in range(0, o.shape[0], chunk):
            i = None if ids is None else ids[s:s + chunk]
            out.append(model(o[s:s + chunk], d[s:s + chunk], image_ids=i).final.rgb)
    return torch.cat(out).clamp(0, 1)


def _gain_fit(pred, gt):
    g = (pred * gt).sum(0) / (pred * pred).sum(0).clamp_min(1e-12)
    return (pred * g).clamp(0, 1)


def _scores(model, ds, ids: bool):
    """Mean PSNR over the views of ``ds`` as rendered, and after the per-channel gain fit."""
    import torch

    from nerfkern.nerf.metrics import psnr

    raw, fit = [], []
    for k in range(len(ds)):
        o, d = (t.reshape(-1, 3) for t in ds.rays(k))
        i = torch.full((o.shape[0],), k, dtype=torch.int64) if ids else None
        p = _render(model, o, d, i)
        gt = ds.images[k].reshape(-1, 3)
        raw.append(float(psnr(p, gt)))
        fit.append(float(psnr(_gain_fit(p, gt), gt)))
    return sum(raw) / len(raw), sum(fit) / len(fit)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m nerfkern.bench.compare_appearance",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=None)
    p.add_argument("--appearance", type=float, default=0.3, help="the scene's per-image exposure strength")
    p.add_argument("--scene-size", type=int, default=64)
    p.add_argument("--scene-views", type=int, default=60, help="training views of the scene")
    p.add_argument("--scene-test-views", type=int, default=10, help="test views of the scene")
    p.add_argument("--scene-supersample", type=int, default=2)
    p.add_argument("--dims", default="0,32", help="appearance_dim of each run")
    p.add_argument("--steps", type=int, default=900)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)

    import torch

    from nerfkern.nerf.config import make_config
    from nerfkern.nerf.scene360 import ensure_unbounded_scene
    from nerfkern.nerf.train import Trainer, load_split

    data = Path(args.data) if args.data else Path(tempfile.gettempdir()) / f"nerfkern-appearance-{args.appearance}"
    scene = dict(appearance=args.appearance, size=args.scene_size, n_train=args.scene_views,
                 n_test=args.scene_test_views, supersample=args.scene_supersample)
    ensure_unbounded_scene(data, **{k: v for k, v in scene.items() if v != _SCENE_DEFAULTS.get(k)})
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="nerfkern-appearance-runs-"))
    sets = parse_overrides(args.set)
    torch.set_num_threads(args.threads)
    rows = []
    for dim in [int(s) for s in args.dims.split(",") if s.strip()]:
        cfg = make_config("nerfacto", **dict(sets, steps=args.steps, threads=args.threads, seed=args.seed,
                                             adaptive_threads=False, appearance_dim=dim))
        cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, max_train_seconds=None))  # every step
        t = Trainer(data, cfg, out_dir=out, name=f"dim{dim}-{time.strftime('%H%M%S')}", log=lambda s: None)
        start = _load()
        t.run(progress=False)
        model = t.model.eval()
        test = load_split(data, "test", cfg)
        modes = ("mean", "zero") if dim else ("-",)
        test_scores = {}
        for mode in modes:
            if dim:
                model.field.appearance_eval = mode
            test_scores[mode] = _scores(model, test, False)
        train_views = dataclass_head(t.train_ds, 3)
        tr = _scores(model, train_views, dim > 0)[0]
        rows.append((dim, t.loop_time, t.global_step, test_scores, tr, start, _load()))
        print(f"appearance_dim={dim}: {t.loop_time:.0f} s, {t.global_step} steps; test PSNR "
              + ", ".join(f"{m}: {a:.2f} dB (gain fit {b:.2f})" for m, (a, b) in test_scores.items())
              + f"; first 3 training views {tr:.2f} dB; load {start} -> {_load()}", flush=True)
    print("\n| appearance_dim | train s | steps | test PSNR (fixed choice) | after a per-channel gain fit | "
          "3 training views (own embedding) | load start -> end |")
    print("|---|---|---|---|---|---|---|")
    for dim, s, steps, ts, tr, l0, l1 in rows:
        test = "; ".join(f"{a:.2f} dB" + (f" ({m})" if m != "-" else "") for m, (a, _) in ts.items())
        fit = "; ".join(f"{b:.2f} dB" for _, (_, b) in ts.items())
        print(f"| {dim} | {s:.0f} | {steps} | {test} | {fit} | {tr:.2f} dB | {l0} -> {l1} |")
    return 0


def dataclass_head(ds, n: int):
    """The first ``n`` views of a dataset (the same dataset type)."""
    import dataclasses

    n = min(n, len(ds))
    cut = {f.name: getattr(ds, f.name)[:n] for f in dataclasses.fields(ds)
           if f.name in ("images", "alphas", "poses", "intrinsics", "distortion", "fisheye", "masks", "depths")
           and getattr(ds, f.name) is not None}
    return dataclasses.replace(ds, file_names=ds.file_names[:n], **cut)


if __name__ == "__main__":
    raise SystemExit(main())
