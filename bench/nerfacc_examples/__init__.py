"""nerfacc 0.5.3's example training scripts, unmodified in ``examples/`` (see its README.md),
run through ``nerfkern run`` on the built-in scene: their ``nerfacc`` and ``tinycudann``
imports resolve to nerfkern's fronts.

The scripts are written for a CUDA GPU and nerfacc's 800x800 Blender scenes, so a copy of the
folder gets the mechanical edits of :func:`edits` before it runs, each an exact string
replacement that must match as many times as it says (:func:`prepare` raises ``ValueError``
otherwise): the device, the step count, the loader's hard-coded image size, CPU-sized ray and
sample batches, LPIPS off (its VGG weights are a download; the scripts report it beside PSNR
only), a log line every ``log_every`` steps, and for short runs a grid resolution and
learning-rate warm-up scaled to the run. :func:`run_example` runs one and parses its log.

``python -m nerfkern.bench.nerfacc_examples --steps 400`` (see bench/README.md) trains
``train_ngp_nerf_occ.py`` and reports its test PSNR and seconds per step.
"""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

__all__ = ["EXAMPLES_DIR", "SCRIPTS", "Edit", "edits", "prepare", "run_example", "ExampleRun"]

#: The vendored examples folder (nerfacc 0.5.3's ``examples/``, the files the three scripts need).
EXAMPLES_DIR = Path(__file__).resolve().parent / "examples"
#: The three training scripts.
SCRIPTS = ("train_ngp_nerf_occ.py", "train_ngp_nerf_prop.py", "train_mlp_nerf.py")
#: The scene name the scripts' loader accepts (``SubjectLoader.SUBJECT_IDS``); the scene lives in
#: ``<data_root>/lego``.
SCENE = "lego"


@dataclasses.dataclass(frozen=True)
class Edit:
    """Replace ``old`` by ``new`` in ``file`` (relative to the examples folder), which must
    hold ``old`` exactly ``count`` times."""

    file: str
    old: str
    new: str
    count: int
    why: str


def edits(script: str, steps: int, size: int, rays: int, samples: int, log_every: int = 1,
          grid_resolution: Optional[int] = None, warmup: Optional[int] = None,
          test_views: Optional[int] = None) -> List[Edit]:
    """The edits that make ``script`` run on the CPU: ``steps`` training steps, a ``size`` x
    ``size`` scene, ``rays`` rays in the first batch, a target of ``samples`` samples per batch
    (the occupancy-grid scripts adapt the ray count to it), a log line every ``log_every``
    steps; ``grid_resolution`` (occupancy grid) and ``warmup`` (the linear learning-rate
    warm-up, 100 steps in the scripts) unchanged when None, and the evaluation on the first
    ``test_views`` test views (all when None)."""
    if script not in SCRIPTS:
        raise ValueError(f"script: expected one of {SCRIPTS}, got {script!r}")
    for name, value in (("steps", steps), ("size", size), ("rays", rays), ("samples", samples),
                        ("log_every", log_every)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name}: expected an integer >= 1, got {value!r}")
    two = 1 if script == "train_mlp_nerf.py" else 2  # the ngp scripts set their parameters per scene kind
    out = [
        Edit(script, 'device = "cuda:0"', 'device = "cpu"', 1, "the CPU"),
        Edit(script, "from lpips import LPIPS\n", "", 1, "no LPIPS: its VGG weights are a download"),
        Edit(script, 'lpips_net = LPIPS(net="vgg").to(device)', "lpips_net = None", 1, "no LPIPS"),
        Edit(script, "lpips.append(lpips_fn(rgb, pixels).item())", 'lpips.append(float("nan"))', 1, "no LPIPS"),
        Edit("datasets/nerf_synthetic.py", "WIDTH, HEIGHT = 800, 800", f"WIDTH, HEIGHT = {size}, {size}", 1,
             "the loader's hard-coded image size"),
    ]
    if script == "train_mlp_nerf.py":
        out += [Edit(script, "max_steps = 50000", f"max_steps = {steps}", 1, "the step count"),
                Edit(script, "init_batch_size = 1024", f"init_batch_size = {rays}", 1, "a CPU-sized ray batch"),
                Edit(script, "target_sample_batch_size = 1 << 16", f"target_sample_batch_size = {samples}", 1,
                     "a CPU-sized sample batch"),
                Edit(script, "if step % 5000 == 0:", f"if step % {log_every} == 0:", 1, "the log interval")]
    else:
        out += [Edit(script, "max_steps = 20000", f"max_steps = {steps}", two, "the step count"),
                Edit(script, "if step % 10000 == 0:", f"if step % {log_every} == 0:", 1, "the log interval")]
    if script == "train_ngp_nerf_occ.py":
        out += [Edit(script, "init_batch_size = 1024", f"init_batch_size = {rays}", two, "a CPU-sized ray batch"),
                Edit(script, "target_sample_batch_size = 1 << 18", f"target_sample_batch_size = {samples}", two,
                     "a CPU-sized sample batch")]
    if script == "train_ngp_nerf_prop.py":  # a fixed ray batch (64 samples per ray)
        out += [Edit(script, "init_batch_size = 4096", f"init_batch_size = {rays}", two, "a CPU-sized ray batch")]
    if grid_resolution is not None and script != "train_ngp_nerf_prop.py":
        out.append(Edit(script, "grid_resolution = 128", f"grid_resolution = {grid_resolution}",
                        two if script == "train_ngp_nerf_occ.py" else 1, "a coarser occupancy grid"))
    if warmup is not None and script != "train_mlp_nerf.py":
        out.append(Edit(script, "start_factor=0.01, total_iters=100", f"start_factor=0.01, total_iters={warmup}",
                        2 if script == "train_ngp_nerf_prop.py" else 1, "a warm-up sized to the run"))
    if test_views is not None:
        out.append(Edit(script, "for i in tqdm.tqdm(range(len(test_dataset))):",
                        f"for i in tqdm.tqdm(range(min(len(test_dataset), {int(test_views)}))):", 1,
                        "evaluate on the first test views"))
    return out


def prepare(dest, script: str, **kwargs) -> Path:
    """Copy the examples folder to ``dest/examples``, apply :func:`edits` (``kwargs``) to the
    copy, checking that each matched its count, and return the edited script's path."""
    dest = Path(dest)
    target = dest / "examples"
    shutil.copytree(EXAMPLES_DIR, target, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    for edit in edits(script, **kwargs):
        path = target / edit.file
        text = path.read_text()
        found = text.count(edit.old)
        if found != edit.count:
            raise ValueError(f"edit of {edit.file} ({edit.why}): {edit.old!r} occurs {found} times, "
                             f"expected {edit.count}")
        path.write_text(text.replace(edit.old, edit.new))
    return target / script


_STEP = re.compile(r"elapsed_time=([0-9.]+)s \| step=(\d+) \| loss=([0-9.eE+-]+) \| psnr=([0-9.eE+-]+)")
_EVAL = re.compile(r"evaluation: psnr_avg=([0-9.eE+-]+)")


@dataclasses.dataclass
class ExampleRun:
    """What a run printed: per logged step (step, elapsed seconds, batch MSE), the test PSNR
    (dB, mean over the test views), the wall time, and the output."""

    script: str
    returncode: int
    steps: List[int]
    elapsed_s: List[float]
    losses: List[float]
    test_psnr: Optional[float]
    wall_s: float
    output: str

    @property
    def seconds_per_step(self) -> Optional[float]:
        """The script's own clock at its last logged step over the steps run to it (step 0 included)."""
        return self.elapsed_s[-1] / (self.steps[-1] + 1) if self.steps else None


def run_example(script: str, data_root, work_dir, *, timeout: float = 1800, env: Optional[Dict[str, str]] = None,
                **kwargs) -> ExampleRun:
    """Prepare ``script`` in ``work_dir`` (:func:`prepare`) and run it through
    ``python -m nerfkern.run`` on the scene ``<data_root>/lego``."""
    work_dir = Path(work_dir)
    path = prepare(work_dir, script, **kwargs)
    base = dict(os.environ if env is None else env)
    base["PYTHONPATH"] = os.pathsep.join([str(work_dir), *[p for p in base.get("PYTHONPATH", "").split(os.pathsep) if p]])
    command = [sys.executable, "-m", "nerfkern.run", "--", str(path), "--data_root", str(Path(data_root).resolve()),
               "--scene", SCENE]
    t0 = time.perf_counter()
    proc = subprocess.run(command, capture_output=True, text=True, cwd=work_dir, env=base, timeout=timeout)
    wall = time.perf_counter() - t0
    rows = [m.groups() for m in _STEP.finditer(proc.stdout)]
    evaluation = _EVAL.search(proc.stdout)
    return ExampleRun(script=script, returncode=proc.returncode, steps=[int(r[1]) for r in rows],
                      elapsed_s=[float(r[0]) for r in rows], losses=[float(r[2]) for r in rows],
                      test_psnr=float(evaluation.group(1)) if evaluation else None, wall_s=wall,
                      output=proc.stdout + proc.stderr)
