"""volume_render at NeRF-step sizes and large sizes: warp against plain torch eager, interleaved.

    .venv/bin/python -m nerfkern.bench.bench_small                      # every size, every mode
    .venv/bin/python -m nerfkern.bench.bench_small --sizes 1024x48 --modes fb --reps 300
    .venv/bin/python -m nerfkern.bench.bench_small --extra scratch.cand  # add the variants of a module

Every variant runs in this one process, interleaved (one call of each variant per round, the
order rotated every round), and the table reports the median over the rounds, in ms, with the
ratio to torch eager. Modes:

* ``fwd``: forward alone under ``torch.no_grad()``;
* ``fb``: forward + backward with fixed random cotangents on colours, opacities, depths and
  weights (all four in the loss);
``--clock cpu`` times with this thread's CPU time instead of wall time: on a loaded machine it
leaves out the time other processes hold the core (use it with ``--threads 1``).

* ``step``: ``fb`` timed inside a training-like iteration: before each render call, three
  Linear+ReLU layers run over ``[n_samples, width]`` activations allocated afresh (only the
  render call is timed).

``--extra MODULE`` imports ``MODULE.VARIANTS`` (name -> function with ``volume_render``'s
signature) and adds them to the comparison. ``--baseline REV`` adds "warp REV": the fused op
as it was at git revision ``REV`` of this checkout (its ``kernels/render.py``,
``kernels/common.py``, ``nerfkern/_launch.py`` and the fused op's section of
``nerfkern/rendering.py``, rebuilt in a temporary directory under other op names), for
before/after figures from one process; it understands the layout of those files up to
this module's own revision.
"""

from __future__ import annotations

import argparse
import importlib
import os
import statistics
import subprocess
import sys
import tempfile
import time

import torch

import nerfkern
import nerfkern.reference as reference
from nerfkern.testing import ragged_batch

SIZES = {
    "256x64": ("batched", 256, 64),
    "1024x48": ("batched", 1024, 48),
    "1024x8-48p": ("packed", 1024, (8, 48)),
    "4096x192": ("batched", 4096, 192),
    "65536x24-72p": ("packed", 65536, (24, 72)),
}
SMALL = ("256x64", "1024x48", "1024x8-48p")


def inputs(kind, n_rays, n_samples, seed=0):
    if kind == "batched":
        b = ragged_batch([n_samples] * n_rays, dtype=torch.float32, seed=seed, sigma_max=8.0)
        ts, te, s, rgb = b.batched()
        layout = {}
    else:
        lo, hi = n_samples
        counts = torch.randint(lo, hi + 1, (n_rays,), generator=torch.Generator().manual_seed(seed)).tolist()
        b = ragged_batch(counts, dtype=torch.float32, seed=seed, sigma_max=8.0)
        ts, te, s, rgb = b.t_starts, b.t_ends, b.sigmas, b.rgbs
        layout = {"packed_info": b.packed_info}
    return (ts.contiguous(), te.contiguous(), s.contiguous().requires_grad_(), rgb.contiguous().requires_grad_(),
            layout, b.n_samples)


def make_runner(fn, args, layout, mode, cots):
    run = _make_runner(fn, args, layout, mode, cots)
    settings = getattr(fn, "launch_settings", None)
    if not settings:
        return run
    from nerfkern import _launch

    def run_with_settings():
        old = {k: getattr(_launch, k) for k in settings}
        for k, v in settings.items():
            setattr(_launch, k, v)
        try:
            run()
        finally:
            for k, v in old.items():
                setattr(_launch, k, v)

    return run_with_settings


def _make_runner(fn, args, layout, mode, cots):
    ts, te, s, rgb = args
    if mode == "fwd":
        def run():
            with torch.no_grad():
                fn(ts, te, s, rgb, **layout)
        return run

    def run():
        out = fn(ts, te, s, rgb, **layout)
        torch.autograd.backward(list(out), cots)
        s.grad = None
        rgb.grad = None
    return run


class TorchWork:
    """Three Linear+ReLU layers over fresh ``[n, width]`` activations (no grad)."""

    def __init__(self, n, width):
        g = torch.Generator().manual_seed(1)
        self.x = torch.randn(n, width, generator=g)
        self.layers = [torch.nn.Linear(width, width) for _ in range(3)]

    def __call__(self):
        with torch.no_grad():
            h = self.x
            for lin in self.layers:
                h = torch.relu(lin(h))
        return h


def bench_size(name, variants, modes, reps, seed=0, clock=time.perf_counter, stat=statistics.median):
    kind, n_rays, n_samples = SIZES[name]
    ts, te, s, rgb, layout, n = inputs(kind, n_rays, n_samples, seed)
    ref = reference.volume_render(ts, te, s, rgb, **layout)
    g = torch.Generator().manual_seed(seed + 7)
    cots = [torch.randn(o.shape, generator=g, dtype=o.dtype) for o in ref]
    if reps is None:
        reps = max(15, min(400, int(3e7 / max(n, 1))))
    rows = []
    for mode in modes:
        work = TorchWork(n, 64 if n <= 1_000_000 else 16) if mode == "step" else None
        runners = {v: make_runner(f, (ts, te, s, rgb), layout, "fwd" if mode == "fwd" else "fb", cots)
                   for v, f in variants.items()}
        for r in runners.values():  # warm-up
            for _ in range(3):
                if work is not None:
                    work()
                r()
        times = {v: [] for v in runners}
        names = list(runners)
        for k in range(reps):
            order = names[k % len(names):] + names[: k % len(names)]
            for v in order:
                if work is not None:
                    work()
                t0 = clock()
                runners[v]()
                times[v].append(clock() - t0)
        med = {v: stat(t) * 1e3 for v, t in times.items()}
        rows.append((name, mode, n, reps, med))
    return rows


def _thread_cpu() -> dict:
    """CPU seconds used so far by each thread of this process (Linux ``/proc``)."""
    out, tick = {}, os.sysconf("SC_CLK_TCK")
    for tid in os.listdir("/proc/self/task"):
        with open(f"/proc/self/task/{tid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        out[int(tid)] = (int(fields[11]) + int(fields[12])) / tick
    return out


def thread_cpu(name, variants, calls=300, seed=0):
    """Per variant, ``calls`` forward+backward calls in a row: wall ms per call, and the CPU
    ms per call of this thread and of every other thread of the process (torch's OpenMP
    workers: their time is parallel work or spin-waiting, which a busy machine turns into
    waits). A load-robust view of whether a call uses the second thread at all."""
    import threading

    kind, n_rays, n_samples = SIZES[name]
    ts, te, s, rgb, layout, n = inputs(kind, n_rays, n_samples, seed)
    ref = reference.volume_render(ts, te, s, rgb, **layout)
    g = torch.Generator().manual_seed(seed + 7)
    cots = [torch.randn(o.shape, generator=g, dtype=o.dtype) for o in ref]
    me = threading.get_native_id()
    for v, f in variants.items():
        run = make_runner(f, (ts, te, s, rgb), layout, "fb", cots)
        for _ in range(20):
            run()
        time.sleep(0.3)  # let the workers go idle
        before, t0 = _thread_cpu(), time.perf_counter()
        for _ in range(calls):
            run()
        wall, after = time.perf_counter() - t0, _thread_cpu()
        own = after.get(me, 0.0) - before.get(me, 0.0)
        others = sum(t - before.get(k, 0.0) for k, t in after.items() if k != me)
        print(f"{name:>13} {v:>14}: wall {wall / calls * 1e3:7.3f} ms/call, this thread {own / calls * 1e3:7.3f} ms "
              f"CPU, other threads {others / calls * 1e3:7.3f} ms CPU", flush=True)


def print_header(variants):
    print(f"{'size':>13} {'mode':>4} {'samples':>8} " + " ".join(f"{v:>14}" for v in variants))


def print_rows(rows, variants):
    base = "torch eager"
    for name, mode, n, reps, med in rows:
        cells = []
        for v in variants:
            ratio = med[v] / med[base] if base in med else float("nan")
            cells.append(f"{med[v]:8.3f} {ratio:4.2f}x" if v != base else f"{med[v]:8.3f} ms   ")
        print(f"{name:>13} {mode:>4} {n:>8} " + " ".join(f"{c:>14}" for c in cells), flush=True)


def with_launch_settings(fn, **settings):
    """``fn`` marked to run (forward and backward) with launcher settings changed, e.g.
    ``MIN_SAMPLES_PER_CHUNK=1`` (every CPU launch split over torch's threads) or
    ``SERIAL_BELOW_SAMPLES=0`` (small calls' torch work on every thread; see ``make_runner``)."""

    def run(*args, **kwargs):
        return fn(*args, **kwargs)

    run.launch_settings = settings
    return run


def always_split(fn):
    return with_launch_settings(fn, MIN_SAMPLES_PER_CHUNK=1)


def baseline_variant(rev: str):
    """``volume_render`` as of git revision ``rev`` (see the module docstring)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

    def show(path):
        return subprocess.run(["git", "-C", root, "show", f"{rev}:{path}"], check=True, capture_output=True,
                              text=True).stdout

    tag = "".join(c for c in rev if c.isalnum())[:12]
    d = tempfile.mkdtemp(prefix="nerfkern_baseline_")
    names = {m: f"nk_{tag}_{m}" for m in ("common", "render", "launch", "op")}
    with open(os.path.join(d, names["common"] + ".py"), "w") as f:
        f.write(show("kernels/common.py"))
    with open(os.path.join(d, names["render"] + ".py"), "w") as f:
        f.write(show("kernels/render.py").replace("from .common import", f"from {names['common']} import"))
    with open(os.path.join(d, names["launch"] + ".py"), "w") as f:
        f.write(show("nerfkern/_launch.py"))
    src = show("nerfkern/rendering.py")
    if "def _n_rays" not in src or "_validate" not in src:
        sys.exit(f"--baseline {rev}: only revisions before the op-layer refactor (with nerfkern/_validate.py and "
                 "rendering.py's own _n_rays) can be rebuilt beside the current op")
    body = src[src.index("def _n_rays"):src.index("def volume_render_quadrature")]
    body = body.replace('"nerfkern::', f'"nk{tag}::')
    head = ("from __future__ import annotations\nfrom typing import Optional, Tuple\nimport torch\n"
            "from torch import Tensor\nfrom nerfkern import _validate as V\n"
            f"from {names['launch']} import arr, launch, per_sample_like, scalar\n"
            f"from nerfkern._outputs import RenderOutput\nimport {names['render']} as K\n\n")
    with open(os.path.join(d, names["op"] + ".py"), "w") as f:
        f.write(head + body)
    sys.path.insert(0, d)
    return importlib.import_module(names["op"]).volume_render


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", nargs="*", default=list(SIZES))
    p.add_argument("--modes", nargs="*", default=["fwd", "fb", "step"])
    p.add_argument("--reps", type=int, default=None, help="rounds per size and mode (default: by size)")
    p.add_argument("--extra", nargs="*", default=[], help="modules with a VARIANTS dict to add")
    p.add_argument("--no-warp", action="store_true", help="leave out the installed nerfkern.volume_render")
    p.add_argument("--split", action="store_true",
                   help="add 'warp split': every launch split over the threads (MIN_SAMPLES_PER_CHUNK = 1), to "
                        "check the split thresholds on a quiet machine")
    p.add_argument("--parallel-torch", action="store_true",
                   help="add 'warp 2thr': small calls' own torch work on torch's threads too "
                        "(SERIAL_BELOW_SAMPLES = 0, as before that setting)")
    p.add_argument("--thread-cpu", action="store_true",
                   help="instead of the interleaved table: CPU time per call of this thread and of the others "
                        "(fb, each variant's calls in a row)")
    p.add_argument("--competitor", action="store_true",
                   help="run a busy Python loop in another process while measuring (a user's other job)")
    p.add_argument("--baseline", nargs="*", default=[], metavar="REV",
                   help="add the fused op as of these git revisions (e.g. ba998db, the single-pass kernels)")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--tune-malloc", action="store_true",
                   help="keep freed blocks in glibc's heap (nerfkern.nerf.runtime.tune_allocator, as the CLI does)")
    p.add_argument("--stat", choices=["median", "min"], default="median",
                   help="statistic over the rounds (min: the least disturbed round)")
    p.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                   help="wall: perf_counter; cpu: this thread's CPU time (robust on a loaded machine, "
                        "meaningful with --threads 1 only)")
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.tune_malloc:
        from nerfkern.nerf.runtime import tune_allocator

        print("tune_allocator:", tune_allocator())
    variants = {"torch eager": reference.volume_render}
    if not a.no_warp:
        variants["warp"] = nerfkern.volume_render
    for m in a.extra:
        variants.update(importlib.import_module(m).VARIANTS)
    if a.split:
        variants["warp split"] = always_split(nerfkern.volume_render)
    if a.parallel_torch:
        variants["warp 2thr"] = with_launch_settings(nerfkern.volume_render, SERIAL_BELOW_SAMPLES=0)
    for rev in a.baseline:
        variants[f"warp {rev}"] = baseline_variant(rev)
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if a.competitor else None
    try:
        print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {a.clock} clock; {a.stat} ms over "
              f"interleaved rounds, ratio = time / torch eager; load average {_load()}"
              + ("; a busy loop in another process" if busy else ""))
        if a.thread_cpu:
            for name in a.sizes:
                thread_cpu(name, variants, calls=a.reps or 300)
            return
        print_header(variants)
        for name in a.sizes:
            clock = time.perf_counter if a.clock == "wall" else time.thread_time
            stat = statistics.median if a.stat == "median" else min
            rows = bench_size(name, variants, a.modes, a.reps, clock=clock, stat=stat)
            print_rows(rows, variants)
        print(f"load average {_load()}")
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"


if __name__ == "__main__":
    main()
