"""What the launcher's direct CPU entry points are worth: per launch and in a training step.

    .venv/bin/python -m nerfkern.bench.bench_launch [--preset ngp] [--rounds 40] [--threads 1]

Builds a :class:`nerfkern.nerf.train.Trainer` of the preset (fixed thread count, no thread
governor) on the built-in scene (generated small into a temporary directory), counts the
kernel launches of one training step, then times steps with the direct CPU entry points
against every launch forced through ``wp.launch`` (what ``NERFKERN_DIRECT=0`` or a failed
check of Warp's private pieces selects), interleaved step by step in this one process (the
order alternates every round). Also times one launch of ``volume_render``'s backward kernel
(20 arguments) and its transmit pass (5) on each path. Wall clock; medians and minima.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

from nerfkern._launch import cpu, warp_abi


def _paths():
    """Switches between the two CPU paths, each with its own caches (no re-learning)."""
    abi = warp_abi.check_warp()[0]
    caches = {"direct": ({}, {}), "wp.launch": ({}, {})}

    def use(path: str) -> None:
        warp_abi.current = abi if path == "direct" else None
        cpu._cpu_entries, cpu._launchers = caches[path]

    return use


def record_launches(fn) -> list:
    """The CPU kernel launches ``fn()`` makes, as ``(runner, kernel, n, args, bounds)``."""
    records = []
    real = {"run_rays": cpu.run_rays, "run_elementwise": cpu.run_elementwise}

    def spy(name):
        def run(kernel, n, args, bounds):
            records.append((real[name], kernel, n, list(args), bounds))
            return real[name](kernel, n, args, bounds)
        return run

    cpu.run_rays, cpu.run_elementwise = spy("run_rays"), spy("run_elementwise")
    try:
        fn()
    finally:
        cpu.run_rays, cpu.run_elementwise = real["run_rays"], real["run_elementwise"]
    return records


def replay(records: list):
    """Run recorded launches again, same arguments (outputs are overwritten)."""
    def run():
        for runner, kernel, n, args, bounds in records:
            runner(kernel, n, args, bounds)
    return run


def interleaved(fns: dict, use, rounds: int) -> dict:
    times = {k: [] for k in fns}
    order = list(fns)
    for r in range(rounds):
        for path in (order if r % 2 == 0 else order[::-1]):
            use(path)
            t0 = time.perf_counter()
            fns[path]()
            times[path].append(time.perf_counter() - t0)
    return times


def single_launches(use, reps: int) -> dict:
    """``volume_render``'s launches at 1024 x 48 (transmit pass: 5 arguments, forward scan
    13, backward scan 19), replayed one by one, and the whole op forward+backward."""
    import nerfkern
    from nerfkern.testing import ragged_batch

    b = ragged_batch([48] * 1024, dtype=torch.float32, seed=0)
    ts, te, s, rgb = (t.contiguous() for t in b.batched())
    s.requires_grad_()

    def fb():
        r = nerfkern.volume_render(ts, te, s, rgb)
        r.colors.sum().backward()
        s.grad = None

    records = record_launches(fb)
    names = ["transmit pass", "forward scan", "transmit pass (bwd)", "backward scan"]
    out = {}
    for name, rec in zip(names, records):
        if name.endswith("(bwd)"):
            continue
        fn = replay([rec])
        out[f"{name} ({len(rec[3])} args), one launch"] = interleaved({"direct": fn, "wp.launch": fn}, use, reps)
    out["volume_render fwd+bwd (4 launches)"] = interleaved({"direct": fb, "wp.launch": fb}, use, reps)
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="ngp")
    p.add_argument("--rounds", type=int, default=40)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--scene", default=None, help="a Blender-format scene directory (default: generate one)")
    args = p.parse_args(argv)

    from nerfkern.nerf.config import make_config
    from nerfkern.nerf.scene import ensure_scene
    from nerfkern.nerf.train import Trainer

    use = _paths()
    tmp = tempfile.TemporaryDirectory()
    scene = Path(args.scene) if args.scene else ensure_scene(Path(tmp.name) / "scene", n_train=20, n_val=1, n_test=1,
                                                             size=64, supersample=1)
    cfg = make_config(args.preset, threads=args.threads, adaptive_threads=False)
    trainer = Trainer(scene, cfg, out_dir=Path(tmp.name) / "runs", log=lambda *a, **k: None)
    torch.set_num_threads(args.threads)
    step = trainer.step
    for path in ("direct", "wp.launch"):
        use(path)
        for _ in range(args.warmup):
            step()
    use("direct")
    records = record_launches(step)
    n_calls = sum(max(1, len(r[4]) - 1) for r in records)
    n_rays = sum(r[0] is cpu.run_rays for r in records)
    times = interleaved({"direct": step, "wp.launch": step}, use, args.rounds)
    launches = interleaved({"direct": replay(records), "wp.launch": replay(records)}, use, 10 * args.rounds)
    load = os.getloadavg() if hasattr(os, "getloadavg") else ()
    print(f"torch {torch.__version__}, {args.threads} thread(s), preset {args.preset}, load average "
          + " ".join(f"{x:.2f}" for x in load))
    print(f"launches per step: {n_rays} per-ray + {len(records) - n_rays} element-wise ({n_calls} kernel calls)")
    _report("training step", times, n_calls)
    _report("the step's launches replayed", launches, n_calls)
    saved = statistics.median(launches["wp.launch"]) - statistics.median(launches["direct"])
    print(f"direct entry points save {saved * 1e3:.3f} ms a step = {saved / statistics.median(times['direct']):.2%} "
          "of the step's median")
    for name, t in single_launches(use, max(50, 4 * args.rounds)).items():
        _report(name, t, None)
    tmp.cleanup()


def _report(name, times, n_launches):
    med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    low = {k: min(v) * 1e3 for k, v in times.items()}
    line = (f"{name}: direct {med['direct']:.3f} ms median ({low['direct']:.3f} min), wp.launch "
            f"{med['wp.launch']:.3f} ({low['wp.launch']:.3f}); direct/wp.launch {med['direct'] / med['wp.launch']:.3f} "
            f"median, {low['direct'] / low['wp.launch']:.3f} min")
    if n_launches:
        line += (f"; saved per launch {(med['wp.launch'] - med['direct']) * 1e3 / n_launches:.1f} us median, "
                 f"{(low['wp.launch'] - low['direct']) * 1e3 / n_launches:.1f} us min")
    print(line)


if __name__ == "__main__":
    main()
