"""Training-step time at 1 and 2 torch threads, interleaved in one process, at a chosen load.

    python -m nerfkern.bench.thread_steps [--preset ngp] [--warmup 100] [--rounds 6] [--steps 10]
                                          [--busy 0] [--threads 1,2] [--json FILE]

One :class:`~nerfkern.nerf.train.Trainer` on the built-in scene trains ``--warmup`` steps at
the first thread count, then ``--rounds`` rounds; each round runs ``--steps`` steps at every
thread count of ``--threads`` (the order alternating from round to round, and one untimed step
after each switch). ``--busy K`` starts ``K`` competing processes (each a Python busy loop)
before the timed rounds and ends them afterwards, to measure the step on a machine where other
work holds cores. Prints, per thread count, the min and median over the rounds of the mean
step time of a round (ms, wall clock), the load average, and the 2-thread / 1-thread ratio.
The thread count is set with ``torch.set_num_threads`` (no thread governor).

Process-wide settings that torch's OpenMP runtime reads at start (``OMP_WAIT_POLICY``,
``GOMP_SPINCOUNT``) apply to every round; compare them by running this in separate processes.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: A competing process: a Python busy loop that ends by itself once its parent is gone.
BUSY_LOOP = "import os\np = os.getppid()\nwhile os.getppid() == p:\n    for _ in range(100000):\n        pass\n"


def start_busy(k: int) -> list:
    """``k`` busy-loop Python processes (the caller ends them with :func:`stop_busy`)."""
    return [subprocess.Popen([sys.executable, "-c", BUSY_LOOP]) for _ in range(k)]


def stop_busy(procs: list) -> None:
    for p in procs:
        p.kill()
    for p in procs:
        p.wait()


def measure(preset: str = "ngp", warmup: int = 100, rounds: int = 6, steps: int = 10, threads=(1, 2), busy: int = 0,
            seed: int = 0, data=None, overrides=None) -> dict:
    """``{threads: [round mean ms, ...]}`` and the load averages (module docstring)."""
    import torch

    from nerfkern.cli import DEFAULT_DEMO_DATA
    from nerfkern.nerf.config import make_config
    from nerfkern.nerf.runtime import tune_allocator
    from nerfkern.nerf.scene import ensure_scene
    from nerfkern.nerf.train import Trainer

    tune_allocator()
    data = Path(data) if data else DEFAULT_DEMO_DATA
    ensure_scene(data)
    total = warmup + rounds * len(threads) * (steps + 1) + 1
    cfg = make_config(preset, threads=threads[0], adaptive_threads=False, max_train_seconds=None, seed=seed,
                      steps=total, **(overrides or {}))
    times = {t: [] for t in threads}
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(data, cfg, out_dir=tmp, name="threads", log=lambda s: None)
        trainer.run(stop_at=warmup, progress=False)
        trainer.model.train()
        procs = start_busy(busy)
        try:
            time.sleep(0.5 if busy else 0.0)
            load0 = os.getloadavg()
            for r in range(rounds):
                for t in (threads if r % 2 == 0 else threads[::-1]):
                    torch.set_num_threads(t)
                    trainer.step(trainer.next_batch())  # untimed: the first step after a switch
                    t0 = time.perf_counter()
                    for _ in range(steps):
                        trainer.step(trainer.next_batch())
                    times[t].append(1e3 * (time.perf_counter() - t0) / steps)
            load1 = os.getloadavg()
        finally:
            stop_busy(procs)
    return {"times": times, "load": (load0[0], load1[0]), "busy": busy}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m nerfkern.bench.thread_steps", description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="ngp")
    p.add_argument("--warmup", type=int, default=100)
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--steps", type=int, default=10, help="timed steps per round and thread count")
    p.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    p.add_argument("--busy", type=int, default=0, help="competing busy-loop processes during the timed rounds")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", default=None)
    p.add_argument("--json", help="append the result as one JSON line to this file")
    args = p.parse_args(argv)
    threads = tuple(int(t) for t in args.threads.split(","))
    if not threads or min(threads) < 1 or args.rounds < 1 or args.steps < 1 or args.busy < 0 or args.warmup < 0:
        p.error("--threads >= 1, --rounds >= 1, --steps >= 1, --busy >= 0, --warmup >= 0")
    res = measure(args.preset, args.warmup, args.rounds, args.steps, threads, args.busy, args.seed, args.data)
    env = {k: os.environ[k] for k in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "OMP_NUM_THREADS") if k in os.environ}
    print(f"{args.preset} preset, {args.busy} busy process(es), load {res['load'][0]:.2f} -> {res['load'][1]:.2f}"
          f"{', ' + ' '.join(f'{k}={v}' for k, v in env.items()) if env else ''}; "
          f"{args.rounds} rounds of {args.steps} steps per thread count, ms/step:")
    summary = {}
    for t, v in res["times"].items():
        summary[t] = (min(v), statistics.median(v))
        print(f"  {t} thread(s): min {min(v):8.1f}  median {statistics.median(v):8.1f}  "
              f"rounds {' '.join(f'{x:.0f}' for x in v)}")
    if 1 in summary and len(summary) > 1:
        for t in summary:
            if t != 1:
                print(f"  {t} / 1 threads: min {summary[t][0] / summary[1][0]:.2f}, "
                      f"median {summary[t][1] / summary[1][1]:.2f}")
    if args.json:
        with open(args.json, "a") as f:
            f.write(json.dumps({"preset": args.preset, "env": env, **res,
                                "times": {str(k): v for k, v in res["times"].items()}}) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
