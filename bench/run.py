"""Run the benchmark suite and print (or write) its table.

    python -m bench.run                 # all cases, full size
    python -m bench.run --quick         # every case at tiny size (the smoke test)
    python -m bench.run --only render --write bench/README.md

Each case times every implementation in this one process: median of ``--repeat`` runs after
warm-up, peak extra memory from the torch profiler's allocation events (CPU) or
``torch.cuda.max_memory_allocated`` (CUDA), and the ratio to the memory-bandwidth floor
(the bytes the op must move over the copy bandwidth measured in the same run).
"""

from __future__ import annotations

import argparse
import importlib
import platform
import statistics
import sys
import time
from datetime import date

import torch

MODULES = ["bench.bench_render", "bench.bench_sampling", "bench.bench_encoding", "bench.bench_grid", "bench.bench_nerf"]
BEGIN, END = "<!-- bench:begin -->", "<!-- bench:end -->"


def copy_bandwidth(n_bytes: int = 256 << 20, repeat: int = 7) -> float:
    """Copy bandwidth in bytes/s (read + write) into an existing buffer, all threads."""
    src = torch.ones(n_bytes // 4)
    dst = torch.empty_like(src)
    dst.copy_(src)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        dst.copy_(src)
        times.append(time.perf_counter() - t0)
    return 2 * n_bytes / min(times)


def time_fn(fn, repeat: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def peak_memory(fn) -> int:
    """Peak bytes allocated during one call, above what was allocated before it."""
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        fn()
        torch.cuda.synchronize()
        return torch.cuda.max_memory_allocated() - base
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    events = sorted((e for e in prof.profiler.kineto_results.events() if e.name() == "[memory]"),
                    key=lambda e: e.start_ns())
    cur = peak = 0
    for e in events:
        cur += e.nbytes()
        peak = max(peak, cur)
    return peak


def collect(quick: bool, only: list[str]) -> list:
    cases = []
    for name in MODULES:
        if only and not any(o in name for o in only):
            continue
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as e:
            print(f"skipping {name}: {e}", file=sys.stderr)
            continue
        cases.extend(mod.cases(quick=quick))
    return cases


def run(quick: bool = False, only=(), repeat: int = 11) -> tuple[list, float]:
    bw = copy_bandwidth(1 << 20 if quick else 256 << 20, repeat=2 if quick else 7)
    rows = []
    for case in collect(quick, list(only)):
        res = {}
        reps = 1 if quick else case.get("repeat", repeat)  # a case may ask for fewer (slow baselines)
        for label, fn in case["fns"].items():
            t = time_fn(fn, repeat=reps, warmup=1 if quick or reps == 1 else 2)
            res[label] = {"time": t, "memory": peak_memory(fn)}
        rows.append({**case, "results": res})
        _print_case(rows[-1], bw)
    return rows, bw


def _best_compile(res: dict):
    keys = [k for k in res if k.startswith("torch.compile")]
    return min((res[k]["time"] for k in keys), default=None)


def _print_case(row: dict, bw: float) -> None:
    res = row["results"]
    eager = res.get("torch eager", {}).get("time")
    print(f"\n{row['name']}  [{row['size']}]")
    for label, r in res.items():
        extra = []
        if eager and label != "torch eager":
            extra.append(f"{r['time'] / eager:.2f}x eager")
        if row.get("bytes"):
            extra.append(f"{r['time'] / (row['bytes'] / bw):.1f}x floor")
        print(f"  {label:<24} {r['time'] * 1e3:9.3f} ms  peak +{r['memory'] / 2**20:8.1f} MiB  " + "  ".join(extra))
    for target, bound in row.get("targets", {}).items():
        value = _target_value(target, res)
        if value is not None:
            print(f"  target {target} <= {bound:.2f}: {value:.2f} {'PASS' if value <= bound else 'MISS'}")


def _target_value(target: str, res: dict):
    w = res.get("warp")
    if w is None:
        return None
    if target == "time vs torch eager":
        return w["time"] / res["torch eager"]["time"]
    if target == "time vs torch.compile":
        best = _best_compile(res)
        return w["time"] / best if best else None
    if target == "time vs best torch":
        return w["time"] / min(r["time"] for k, r in res.items() if k != "warp")
    if target == "memory vs torch eager":
        return w["memory"] / max(1, res["torch eager"]["memory"])
    raise ValueError(f"unknown target {target!r}")


def markdown(rows: list, bw: float, command: str) -> str:
    dev = torch.cuda.get_device_name() if torch.cuda.is_available() else f"CPU ({platform.processor() or platform.machine()})"
    lines = [
        f"Measured {date.today().isoformat()} on {dev}, {torch.get_num_threads()} threads, torch {torch.__version__}, "
        f"copy bandwidth {bw / 1e9:.1f} GB/s. Command: `{command}`.",
        "",
        "| case | size | impl | median ms | vs eager | vs best compile | peak extra MiB | x floor |",
        "|---|---|---|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        res = row["results"]
        eager = res.get("torch eager", {}).get("time")
        best = _best_compile(res)
        for label, r in res.items():
            floor = f"{r['time'] / (row['bytes'] / bw):.1f}" if row.get("bytes") else ""
            vs_eager = f"{r['time'] / eager:.2f}" if eager else ""
            vs_best = f"{r['time'] / best:.2f}" if best else ""
            lines.append(f"| {row['name']} | {row['size']} | {label} | {r['time'] * 1e3:.2f} | {vs_eager} | {vs_best} | "
                         f"{r['memory'] / 2**20:.1f} | {floor} |")
    targets = [(row, t, b, _target_value(t, row["results"])) for row in rows for t, b in row.get("targets", {}).items()]
    if targets:
        lines += ["", "| target | case | size | bound | measured | |", "|---|---|---|---:|---:|---|"]
        for row, t, b, v in targets:
            lines.append(f"| {t} | {row['name']} | {row['size']} | {b:.2f} | {v:.2f} | {'PASS' if v <= b else 'MISS'} |")
    return "\n".join(lines)


def main(argv=None, prog: str = "python -m bench.run") -> int:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny sizes, one repetition (smoke test)")
    p.add_argument("--only", action="append", default=[], help="run modules whose name contains this (repeatable)")
    p.add_argument("--repeat", type=int, default=11, help="timed repetitions per implementation (median)")
    p.add_argument("--write", metavar="FILE", help="replace the table between the bench markers in FILE")
    args = p.parse_args(argv)
    if args.repeat < 1:
        p.error("--repeat must be >= 1")
    rows, bw = run(args.quick, args.only, args.repeat)
    table = markdown(rows, bw, f"{prog} " + " ".join(argv if argv is not None else sys.argv[1:]))
    print("\n" + table)
    if args.write:
        with open(args.write) as f:
            text = f.read()
        if BEGIN not in text or END not in text:
            p.error(f"{args.write} has no {BEGIN} ... {END} markers")
        head, rest = text.split(BEGIN, 1)
        _, tail = rest.split(END, 1)
        with open(args.write, "w") as f:
            f.write(head + BEGIN + "\n" + table + "\n" + END + tail)
    return 0


if __name__ == "__main__":
    sys.exit(main())
