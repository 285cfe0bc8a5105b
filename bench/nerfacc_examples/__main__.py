"""``python -m nerfkern.bench.nerfacc_examples [--steps 400] [--script train_ngp_nerf_occ.py]``:
train one of nerfacc 0.5.3's example scripts (unmodified but for the mechanical edits of
:func:`nerfkern.bench.nerfacc_examples.edits`) through ``nerfkern run`` on the built-in scene
(100x100, made if missing, as ``nerfkern demo`` uses it) and report its test PSNR and seconds
per step. Parsing imports no torch."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from datetime import date
from pathlib import Path

from . import SCENE, SCRIPTS, run_example


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nerfkern.bench.nerfacc_examples", description=__doc__.split("\n\n")[0])
    parser.add_argument("--script", choices=SCRIPTS, default="train_ngp_nerf_occ.py")
    parser.add_argument("--steps", type=_positive, default=400, help="training steps (default 400)")
    parser.add_argument("--rays", type=_positive, default=1024, help="rays of the first batch (the scripts' 1024)")
    parser.add_argument("--samples", type=_positive, default=1 << 15,
                        help="target samples per batch (default 2^15; the scripts' 2^18 is sized for a GPU)")
    parser.add_argument("--test-views", type=_positive, default=5, help="test views evaluated (default 5)")
    parser.add_argument("--data", default=None, help="the built-in scene's folder (default: nerfkern demo's)")
    parser.add_argument("--json", default=None, help="write the result here as JSON")
    args = parser.parse_args(argv)

    from nerfkern.cli import DEFAULT_DEMO_DATA
    from nerfkern.nerf.scene import ensure_scene

    scene = Path(args.data) if args.data else DEFAULT_DEMO_DATA
    ensure_scene(scene)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "data"
        root.mkdir()
        (root / SCENE).symlink_to(scene.resolve(), target_is_directory=True)
        log_every = max(1, args.steps // 20)
        result = run_example(args.script, root, Path(tmp) / "work", steps=args.steps, size=100, rays=args.rays,
                             samples=args.samples, log_every=log_every, test_views=args.test_views, timeout=6 * 3600)
    if result.returncode != 0:
        print(result.output[-4000:], file=sys.stderr)
        print(f"{args.script} failed (exit status {result.returncode})", file=sys.stderr)
        return 1
    uptime = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip() if os.name == "posix" else ""
    row = {"script": args.script, "steps": args.steps, "test_views": args.test_views, "test_psnr_db": result.test_psnr,
           "seconds_per_step": result.seconds_per_step, "wall_s": result.wall_s, "first_loss": result.losses[0],
           "last_loss": result.losses[-1], "date": date.today().isoformat(), "uptime": uptime,
           "command": "python -m nerfkern.bench.nerfacc_examples " + " ".join(sys.argv[1:] if argv is None else argv)}
    print(f"{args.script}: {args.steps} steps, test PSNR {result.test_psnr:.2f} dB on {args.test_views} views, "
          f"{result.seconds_per_step:.3f} s per step (the script's clock), wall {result.wall_s:.0f} s; {uptime}")
    if args.json:
        Path(args.json).write_text(json.dumps(row, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
