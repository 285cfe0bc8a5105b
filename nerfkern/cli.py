"""The ``nerfkern`` command: ``train``, ``eval``, ``demo``, ``bench`` and ``run``.

    nerfkern demo [--preset ngp|demo|...] [--backend warp|torch] [...]   built-in scene (made if missing), train, evaluate
    nerfkern train --data DIR [--format auto|blender|nerfstudio|colmap|llff] [--preset ...] [...]
    nerfkern eval --run RUN_DIR --data DIR [--format ...]   evaluate a trained run on the test split
    nerfkern bench [--quick] [--only NAME] [--device cpu|cuda] [...]   the benchmark suite (python -m nerfkern.bench)
    nerfkern run [--nerfacc] [--tcnn] -- PROGRAM [ARGS...]   a program with nerfacc/tinycudann on nerfkern (nerfkern.run)

``python -m nerfkern ...`` is the same command. Building the parser, ``--help`` and argument
errors import neither torch nor the NeRF modules; ``train`` and ``demo`` import them once
their arguments are parsed, ``bench`` once its own arguments are. Training prints the run folder first and
a summary last; the folder holds ``metrics.json``, ``history.json``, ``config.json``,
``checkpoint.pt``, ``training_curve.png`` and ``test/r_<k>.png`` (ground truth |
prediction | depth).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path
from typing import List, Optional

__all__ = ["main", "build_parser", "DEFAULT_DEMO_DATA"]

#: Where ``nerfkern demo`` keeps the built-in scene (override with --data or $NERFKERN_DEMO_DATA).
DEFAULT_DEMO_DATA = Path(os.environ.get("NERFKERN_DEMO_DATA", Path.home() / ".cache" / "nerfkern" / "demo_scene"))


def _number(kind, name: str, **bounds):
    """An argparse type: the text parsed as ``kind`` (int or float), then checked with
    :func:`nerfkern._checks.check_int` / :func:`~nerfkern._checks.check_real` (``bounds``:
    ``ge``/``gt``/``le``/``lt``, ``finite``) under the configuration field's ``name``."""
    noun = "an integer" if kind is int else "a number"

    def parse(text: str):
        from nerfkern._scalars import check_int, check_real

        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {noun}, got {text!r}") from None
        try:
            return check_int(name, value, **bounds) if kind is int else check_real(name, value, **bounds)
        except (TypeError, ValueError) as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


def _samples_list(text: str):
    """``--proposal-samples``: comma-separated ints >= 1 (a tuple)."""
    parse = _number(int, "proposal_samples", ge=1)
    parts = text.split(",")
    if not text or any(not p.strip() for p in parts):
        raise argparse.ArgumentTypeError(f"expected comma-separated sample counts, got {text!r}")
    return tuple(parse(p.strip()) for p in parts)


#: The names of the training presets (the keys of ``nerfkern.nerf``'s ``PRESETS``, which the
#: test suite checks against this list), here so that parsing imports no torch.
PRESET_NAMES = ("demo", "nerfacto", "ngp", "splat", "tiny", "vanilla")
#: The built-in scenes of ``nerfkern demo --scene``: ``box`` (:mod:`nerfkern.nerf.scene`, bounded)
#: and ``unbounded`` (:mod:`nerfkern.nerf.scene360`, a 360-degree capture with ground and sky).
SCENE_NAMES = ("box", "unbounded")
#: Where ``nerfkern demo --scene unbounded`` keeps its scene (override with --data or $NERFKERN_DEMO360_DATA).
DEFAULT_DEMO360_DATA = Path(os.environ.get("NERFKERN_DEMO360_DATA",
                                           Path.home() / ".cache" / "nerfkern" / "demo_scene360"))
#: The samplers (``nerfkern.nerf.config.SAMPLERS``, checked by the test suite).
SAMPLER_NAMES = ("hierarchical", "occgrid", "proposal")
#: The dataset formats (``nerfkern.nerf.config.DATA_FORMATS``, checked by the test suite).
FORMAT_NAMES = ("auto", "blender", "nerfstudio", "colmap", "llff")
#: The scene normalisations (``nerfkern.nerf.config.NORMALIZATIONS``).
NORMALIZE_NAMES = ("auto", "none", "poses", "llff")
#: What ``nerfkern demo`` trains without ``--preset``: ``ngp``, which beats ``demo`` on a
#: 2-core CPU in both test PSNR and training time (README, "The NeRF demo").
DEMO_PRESET = "ngp"
AUTO_PRESET_HELP = ("chosen from the dataset and printed: a COLMAP capture whose sparse points reach beyond its "
                    "cameras is unbounded (nerfacto: contraction), else bounded (ngp: the points' box); other "
                    "formats: demo")


def _add_training_options(p: argparse.ArgumentParser, demo: bool) -> None:
    p.add_argument("--preset", choices=PRESET_NAMES, default=DEMO_PRESET if demo else None,
                   help=f"configuration preset (default: {DEMO_PRESET if demo else AUTO_PRESET_HELP}; ngp: Instant-NGP's hash grid, "
                        "spherical harmonics and occupancy grid, sized for a CPU; nerfacto: Mip-NeRF 360-style, for "
                        "unbounded scenes: the hash grid over a contracted space, hash-grid proposal networks, "
                        "interlevel and distortion losses; demo: the article's NeRF, sized for a "
                        "laptop CPU; vanilla: the paper's, for a GPU; tiny: seconds)")
    p.add_argument("--backend", choices=["warp", "torch"], default="warp",
                   help="nerfkern's Warp ops (default) or their pure-torch reference twins, in the same pipeline")
    p.add_argument("--out", default="runs", help="parent folder of the run folder (default: ./runs)")
    p.add_argument("--name", help="run folder name (default: <preset>-<backend>-<timestamp>)")
    p.add_argument("--resume", action="store_true", help="continue the run --name from its checkpoint.pt")
    g = p.add_argument_group("overrides of the preset")
    g.add_argument("--sampler", choices=SAMPLER_NAMES, default=None,
                   help="hierarchical (default: coarse strata + importance samples) or occgrid (an occupancy grid "
                        "over the scene box skips empty space; one network pass) or proposal (small proposal density "
                        "networks place the samples of one network pass, nerfacto-style)")
    g.add_argument("--grid-resolution", type=_number(int, "grid_resolution", ge=1),
                   help="occupancy-grid voxels per axis (occgrid sampler; default 64)")
    g.add_argument("--proposal-samples", type=_samples_list, metavar="N[,N]",
                   help="proposal sampler: intervals per ray at each proposal level, one density network per entry "
                        "(default 64)")
    g.add_argument("--proposal-nerf-samples", type=_number(int, "proposal_nerf_samples", ge=1),
                   help="proposal sampler: intervals per ray of the radiance network's pass (default 32)")
    g.add_argument("--steps", type=_number(int, "steps", ge=1), help="training steps")
    g.add_argument("--batch-rays", type=_number(int, "batch_rays", ge=1), help="rays per step")
    g.add_argument("--lr", type=_number(float, "lr", gt=0, finite=True), help="initial learning rate")
    g.add_argument("--lr-final", type=_number(float, "lr_final", gt=0, finite=True),
                   help="final learning rate (exponential decay)")
    g.add_argument("--n-coarse", type=_number(int, "n_coarse", ge=2), help="coarse samples per ray (>= 2)")
    g.add_argument("--n-fine", type=_number(int, "n_fine", ge=0),
                   help="fine samples per ray (0: coarse pass only)")
    g.add_argument("--depth", type=_number(int, "depth", ge=1), help="MLP trunk depth")
    g.add_argument("--width", type=_number(int, "width", ge=1), help="MLP trunk width")
    g.add_argument("--appearance-dim", type=_number(int, "appearance_dim", ge=0),
                   help="per-image appearance embedding length of the ngp field (nerfacto's 32; 0: none; the test "
                        "views use the mean embedding)")
    g.add_argument("--distortion-weight", type=_number(float, "distortion_weight", ge=0, finite=True),
                   help="weight of the distortion loss (0: off)")
    g.add_argument("--opacity-weight", type=_number(float, "opacity_weight", ge=0, finite=True),
                   help="weight of the opacity penalty (0: off)")
    g.add_argument("--seed", type=_number(int, "seed", ge=0), help="random seed")
    g.add_argument("--threads", type=_number(int, "threads", ge=1),
                   help="torch threads (default: the preset's, 2 for demo)")
    g.add_argument("--max-train-seconds", type=_number(float, "max_train_seconds", gt=0, finite=True),
                   help="stop training after this many seconds (demo preset: 240, so the demo ends within 5 minutes)")
    g.add_argument("--no-time-limit", action="store_true", help="no max-train-seconds cap: always run every step")
    g.add_argument("--fixed-threads", action="store_true",
                   help="keep --threads throughout (default for demo: drop to 1 thread while that is faster)")
    g.add_argument("--eval-views", type=_number(int, "eval_views", ge=1), help="evaluate only the first N test views")
    g.add_argument("--checkpoint-every", type=_number(int, "checkpoint_every", ge=0),
                   help="save a checkpoint every N steps (0: at the end)")
    g.add_argument("--downscale", type=_number(int, "downscale", ge=1), help="image downscale factor")
    if not demo:
        g.add_argument("--format", choices=FORMAT_NAMES, default=None,
                       help="dataset format (default: auto, detected from the folder: transforms_train.json = "
                            "blender, transforms.json = nerfstudio, sparse/0 = colmap, poses_bounds.npy = llff)")
        g.add_argument("--normalize", choices=NORMALIZE_NAMES, default=None,
                       help="scene normalisation (default auto: none for blender, llff for llff, poses otherwise: "
                            "centre and scale from the cameras, mean camera up = +z)")
        g.add_argument("--ndc", action="store_true", default=None,
                       help="LLFF forward-facing scenes: the original NeRF code's NDC rays")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="nerfkern", description="NeRF on nerfkern's Warp kernels: train, demo, bench.")
    sub = parser.add_subparsers(dest="command", metavar="{train,eval,demo,bench,run}")
    sub.required = True
    p_train = sub.add_parser("train", help="train a NeRF on a Blender-format dataset and evaluate it")
    p_train.add_argument("--data", required=True, help="dataset root (transforms_train.json, transforms_test.json, images)")
    _add_training_options(p_train, demo=False)
    p_train.set_defaults(subparser=p_train)
    p_eval = sub.add_parser("eval", help="evaluate a trained run on the test split of a dataset")
    p_eval.add_argument("--run", required=True, help="the run folder (holding checkpoint.pt and config.json)")
    p_eval.add_argument("--data", required=True, help="dataset root (read as the run read it)")
    p_eval.add_argument("--format", choices=FORMAT_NAMES, default=None,
                        help="dataset format (default: the run's, from its config.json)")
    p_eval.add_argument("--eval-views", type=_number(int, "eval_views", ge=1), help="evaluate only the first N views")
    p_eval.add_argument("--backend", choices=["warp", "torch"], default=None, help="default: the run's")
    p_eval.set_defaults(subparser=p_eval)
    p_demo = sub.add_parser("demo", help="make the built-in scene if missing, train, evaluate, render")
    p_demo.add_argument("--data", default=None,
                        help=f"where the built-in scene lives (default: {DEFAULT_DEMO_DATA}, or $NERFKERN_DEMO_DATA; "
                             f"--scene unbounded: {DEFAULT_DEMO360_DATA}, or $NERFKERN_DEMO360_DATA)")
    p_demo.add_argument("--scene", choices=SCENE_NAMES, default=None,
                        help="the built-in scene: box (bounded objects on white) or unbounded (a 360-degree capture "
                             "with ground and sky); default: unbounded for --preset nerfacto, box otherwise")
    _add_training_options(p_demo, demo=True)
    p_demo.set_defaults(subparser=p_demo)
    p_bench = sub.add_parser("bench", help="run the benchmark suite (python -m nerfkern.bench)", add_help=False)
    p_bench.add_argument("bench_args", nargs=argparse.REMAINDER, help="arguments of the benchmark suite (try --help)")
    p_run = sub.add_parser("run", help="run a program with nerfacc and tinycudann resolving to nerfkern's fronts "
                                       "(nerfkern run -- PROGRAM [ARGS...]; python -m nerfkern.run)", add_help=False)
    p_run.add_argument("run_args", nargs=argparse.REMAINDER, help="the fronts and the program (try --help)")
    return parser


_OVERRIDES = ["sampler", "grid_resolution", "steps", "batch_rays", "lr", "lr_final", "n_coarse", "n_fine", "depth", "width", "distortion_weight",
              "opacity_weight", "seed", "threads", "max_train_seconds", "eval_views", "checkpoint_every", "downscale"]
_OVERRIDES += ["proposal_samples", "proposal_nerf_samples"]  # the proposal sampler's
_OVERRIDES += ["appearance_dim"]  # the ngp field's
_DATA_OVERRIDES = ["format", "normalize", "ndc"]  # train only


def _check_options(args, parser: argparse.ArgumentParser) -> None:
    """Checks of option combinations that need no configuration module (errors: usage + exit 2)."""
    if args.resume and not args.name:
        parser.error("--resume needs --name (the run folder to continue)")
    if args.no_time_limit and args.max_train_seconds is not None:
        parser.error("--no-time-limit and --max-train-seconds exclude each other")


def _config(args, parser: argparse.ArgumentParser):
    """The training configuration from the preset and the command line (errors: usage + exit 2)."""
    _check_options(args, parser)
    from nerfkern.nerf.config import make_config

    overrides = {k: getattr(args, k) for k in _OVERRIDES + _DATA_OVERRIDES if hasattr(args, k)}
    try:
        cfg = make_config(args.preset, backend=args.backend, **overrides)
    except (TypeError, ValueError) as exc:
        parser.error(str(exc))
    if args.no_time_limit:
        cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, max_train_seconds=None))
    if args.fixed_threads:
        cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, adaptive_threads=False))
    return cfg


def _check_data(parser: argparse.ArgumentParser, data: Path, fmt: Optional[str] = None) -> None:
    if not data.is_dir():
        parser.error(f"--data {data}: not a directory")
    if fmt in (None, "auto") and _detect_format(data) is None:
        parser.error(f"--data {data}: no dataset found: expected transforms_train.json (Blender), transforms.json "
                     "(nerfstudio), sparse/0/cameras.bin|txt (COLMAP) or poses_bounds.npy (LLFF)")


def _detect_format(data: Path) -> Optional[str]:
    """``nerfkern.nerf.formats.detect_format`` without importing it (no torch while parsing;
    the test suite checks that the two agree); None where it finds no dataset."""
    if (data / "transforms_train.json").is_file():
        return "blender"
    if (data / "transforms.json").is_file():
        return "nerfstudio"
    for cand in (data, data / "sparse" / "0", data / "sparse", data / "colmap" / "sparse" / "0"):
        if (cand / "cameras.bin").is_file() or (cand / "cameras.txt").is_file():
            return "colmap"
    if (data / "poses_bounds.npy").is_file():
        return "llff"
    return None


def _run_training(args, parser: argparse.ArgumentParser, cfg, data: Path, scene_s: float = 0.0) -> int:
    _check_data(parser, data, getattr(args, "format", None))
    from nerfkern.nerf.runtime import tune_allocator
    if cfg.field.kind == "gaussians":  # the splat preset: 3D Gaussians, rasterized
        from nerfkern.nerf.splat import train_splat as train
    else:
        from nerfkern.nerf.train import train
    tune_allocator()
    try:
        result = train(data, cfg, out_dir=args.out, name=args.name, resume=args.resume, progress=not args.no_progress,
                       log=lambda s: print(s, flush=True))
    except (FileNotFoundError, FileExistsError, ValueError) as exc:
        print(f"nerfkern: error: {exc}", file=sys.stderr)
        return 1
    t = result.metrics["timing"]
    parts = [f"scene {scene_s:.1f} s"] if scene_s else []
    parts += [f"load {t['load_s']:.1f} s", f"train {t['train_s']:.1f} s ({t['steps_run']} steps, "
              f"{t['step_ms_mean']:.0f} ms/step)", f"eval+render {t.get('eval_s', 0.0):.1f} s",
              f"total {t['total_s'] + scene_s:.1f} s"]
    print("time: " + ", ".join(parts))
    return 0


def _demo(args, parser) -> int:
    cfg = _config(args, parser)  # bad options fail before the scene is made
    scene = args.scene or ("unbounded" if args.preset == "nerfacto" else "box")
    if scene == "unbounded":
        from nerfkern.nerf.scene360 import ensure_unbounded_scene as ensure_scene
        from nerfkern.nerf.scene360 import unbounded_scene_is_current as scene_is_current

        data = Path(args.data) if args.data else DEFAULT_DEMO360_DATA
    else:
        from nerfkern.nerf.scene import ensure_scene, scene_is_current

        data = Path(args.data) if args.data else DEFAULT_DEMO_DATA
    if scene == "unbounded" and args.preset in ("ngp",) and cfg.data.aabb == "auto":
        parser.error("the unbounded scene records no scene box, which --preset ngp needs: use --preset nerfacto "
                     "(contraction), or --scene box")
    t0 = time.perf_counter()
    if scene_is_current(data):
        note = ""
    else:
        note = " (regenerating...)" if (data / "nerfkern_scene.json").is_file() else " (generating...)"
    print(f"built-in scene ({scene}): {data}{note}", flush=True)
    try:
        ensure_scene(data)
    except (OSError, ValueError) as exc:
        parser.error(f"cannot create the built-in scene in {data}: {exc}")
    scene_s = time.perf_counter() - t0
    return _run_training(args, parser, cfg, data, scene_s)


def _choose_preset(args, parser) -> None:
    """``nerfkern train`` without ``--preset``: the preset from the dataset (printed)."""
    from nerfkern.nerf.auto import choose_preset

    try:
        args.preset, why = choose_preset(Path(args.data), args.format or "auto")
    except (OSError, ValueError) as exc:
        parser.error(f"--data {args.data}: cannot choose a preset ({exc}); pass --preset")
    print(f"preset {args.preset} (auto: {why})", flush=True)


def _eval(args, parser) -> int:
    _check_data(parser, Path(args.data), args.format)
    from nerfkern.nerf.train import evaluate_run

    try:
        evaluate_run(args.run, Path(args.data), format=args.format, eval_views=args.eval_views, backend=args.backend,
                     log=lambda s: print(s, flush=True))
    except (FileNotFoundError, ValueError) as exc:
        print(f"nerfkern: error: {exc}", file=sys.stderr)
        return 1
    return 0


def _bench(args) -> int:
    from nerfkern.bench.run import main as bench_main  # imports torch only after parsing its arguments

    return int(bench_main(list(args.bench_args), prog="nerfkern bench") or 0)


def _run(args) -> int:
    from nerfkern.run import main as run_main  # no torch: the program imports it, if at all

    return int(run_main(list(args.run_args), prog="nerfkern run") or 0)


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point of the ``nerfkern`` command; returns the exit status."""
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "bench":
        return _bench(argparse.Namespace(bench_args=argv[1:]))
    if argv and argv[0] == "run":
        return _run(argparse.Namespace(run_args=argv[1:]))
    args = parser.parse_args(argv)
    if args.command == "train":
        _check_options(args, args.subparser)  # these two before _config, which imports the NeRF modules
        _check_data(args.subparser, Path(args.data), args.format)
        if args.preset is None:
            _choose_preset(args, args.subparser)
        return _run_training(args, args.subparser, _config(args, args.subparser), Path(args.data))
    if args.command == "eval":
        return _eval(args, args.subparser)
    if args.command == "demo":
        return _demo(args, args.subparser)
    return _bench(args)  # pragma: no cover - handled above


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
