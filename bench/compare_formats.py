"""Train the same scene from each of its on-disk formats and compare the test PSNR: the built-in
scene from its Blender files, from its COLMAP export (binary) and its nerfstudio export, the
same cameras rendered through OpenCV lens distortion (COLMAP ``OPENCV``), and the article's
mistake (COLMAP's OpenCV camera-to-world poses written into a transforms file unconverted).

    python -m nerfkern.bench.compare_formats [--size 32] [--views 16] [--steps 200] [--preset tiny]
        [--threads 1] [--out DIR]

Every run uses the same preset, seed, scene box (the built-in scene's, for all but the wrong
convention, which samples ``[near, far]`` without a box so that nothing hides where its rays
go) and bounds (``near = 2``, ``far = 6``); the formats are read with ``normalize="none"`` so
the rays are the Blender ones. Prints per run: test PSNR (2 test views), rendering fps at the
test resolution, and the spread of the predicted colours against the ground truth's (the
grey-image symptom: a flat prediction has a small spread).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m nerfkern.bench.compare_formats", description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=int, default=32)
    p.add_argument("--views", type=int, default=16)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--preset", default="tiny")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="working folder (default: a temporary folder)")
    args = p.parse_args(argv)

    import numpy as np
    import torch

    from nerfkern.nerf.cameras import opengl_to_opencv
    from nerfkern.nerf.config import make_config
    from nerfkern.nerf.export import export_colmap, export_nerfstudio, make_distorted_scene
    from nerfkern.nerf.formats import load_dataset
    from nerfkern.nerf.scene import make_scene
    from nerfkern.nerf.shapes import scene_aabb
    from nerfkern.nerf.train import train

    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="compare_formats-"))
    kw = dict(n_train=args.views, n_val=1, n_test=2, size=args.size, supersample=2)
    blender = make_scene(out / "blender", **kw)
    data = {"blender": (blender, {}),
            "colmap (binary export)": (export_colmap(blender, out / "colmap"), {"format": "colmap"}),
            "nerfstudio export": (export_nerfstudio(blender, out / "nerfstudio"), {"format": "nerfstudio"}),
            "distorted (COLMAP OPENCV)": (make_distorted_scene(out / "distorted", **kw), {"format": "colmap"})}
    wrong = export_nerfstudio(blender, out / "wrong")
    meta = json.loads((wrong / "transforms.json").read_text())
    for f in meta["frames"]:
        f["transform_matrix"] = opengl_to_opencv(np.array(f["transform_matrix"])).tolist()
    (wrong / "transforms.json").write_text(json.dumps(meta))
    data["wrong convention (OpenCV poses as OpenGL)"] = (wrong, {"format": "nerfstudio"})
    print(f"load average before: {os.getloadavg()}  data and runs: {out}", flush=True)
    print("| data | test PSNR | render fps | predicted / true colour spread |")
    print("|---|---:|---:|---:|")
    for name, (root, extra) in data.items():
        box = None if name.startswith("wrong") else scene_aabb()
        cfg = make_config(args.preset, steps=args.steps, threads=args.threads, aabb=box, near=2.0, far=6.0,
                          normalize="none", **extra)
        res = train(root, cfg, out_dir=out / "runs", name=name.split()[0], progress=False, log=lambda *_: None)
        ds = load_dataset(root, "test", format=cfg.data.format, normalize="none")
        spreads = []
        with torch.no_grad():
            for k in range(len(ds)):
                o, d = ds.rays(k)
                pred = res.model.render_rays_chunked(o, d, chunk=8192).rgb
                spreads.append(float(pred.std(0).mean()) / float(ds.images[k].reshape(-1, 3).std(0).mean()))
        m = res.metrics
        print(f"| {name} | {m['psnr_mean']:.2f} dB | {m['fps']:.1f} | {np.mean(spreads):.2f} |", flush=True)
    print(f"load average after: {os.getloadavg()}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
