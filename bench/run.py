"""Run the benchmark suite and print (or write) its table.

    python -m nerfkern.bench                     # all cases, full size, on the CPU
    python -m nerfkern.bench --quick             # every case at tiny size (the smoke test)
    python -m nerfkern.bench --device cuda --json rows.json
    python -m nerfkern.bench --only render --write docs/benchmarks.md

``nerfkern bench ...`` is the same command. Each case times every implementation in this one
process: median of ``--repeat`` rounds after warm-up (each round runs every implementation
once, in turn, so load drift affects all alike), peak extra memory from the torch
profiler's allocation events (CPU) or ``torch.cuda.max_memory_allocated`` (CUDA), and the
ratio to the memory-bandwidth floor (the bytes the op must move over the copy bandwidth
measured in the same run). This module imports torch only once the arguments are parsed.
"""

from __future__ import annotations

import argparse
import importlib
import json
import platform
import sys
from datetime import date

MODULES = ["bench_render", "bench_sampling", "bench_encoding", "bench_hashgrid", "bench_contraction", "bench_splat_projection",
           "bench_splat_sh", "bench_splat_raster", "bench_grid", "bench_prop", "bench_nerf"]
DEVICES = ["cpu", "cuda"]
BEGIN, END = "<!-- bench:begin -->", "<!-- bench:end -->"
PROG = "python -m nerfkern.bench"


def collect(quick: bool, only: list[str], device: str = "cpu") -> list:
    """The cases of every module in :data:`MODULES` whose name contains one of ``only`` (all if empty)."""
    cases = []
    for name in MODULES:
        if only and not any(o in name for o in only):
            continue
        try:
            mod = importlib.import_module(f".{name}", __package__)
        except ModuleNotFoundError as e:
            print(f"skipping {name}: {e}", file=sys.stderr)
            continue
        cases.extend(mod.cases(quick=quick, device=device))
    return cases


def run(quick: bool = False, only=(), repeat: int = 11, device: str = "cpu") -> tuple[list, float]:
    """Measure every case; returns ``(rows, copy bandwidth in bytes/s)``.

    A row is its case (``name``, ``size``, ``fns``, optional ``bytes``, ``targets``,
    ``interleave``, ``repeat``: at most that many rounds, for a slow baseline) plus ``results``:
    implementation label -> ``{"time": s, "memory": bytes}``.
    A case's ``interleave`` callable runs, untimed, before every call of each implementation.
    """
    from .measure import copy_bandwidth, peak_memory, time_interleaved

    bw = copy_bandwidth(device, 1 << 20 if quick else 256 << 20, repeat=2 if quick else 7)
    rows = []
    for case in collect(quick, list(only), device):
        before = case.get("interleave")
        reps = 1 if quick else min(repeat, case.get("repeat", repeat))  # a case may ask for fewer (slow baselines)
        times = time_interleaved(case["fns"], repeat=reps, warmup=1 if reps == 1 else 2, device=device,
                                 before=before)
        res = {}
        for label, fn in case["fns"].items():
            if before is not None:
                before()
            res[label] = {"time": times[label], "memory": peak_memory(fn, device)}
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
    if target == "time vs best torch":  # the fastest torch implementation (eager, compiled, hand-written)
        torch_times = [r["time"] for k, r in res.items() if k.startswith("torch")]
        return w["time"] / min(torch_times) if torch_times else None
    if target == "memory vs torch eager":
        return w["memory"] / max(1, res["torch eager"]["memory"])
    raise ValueError(f"unknown target {target!r}")


def _targets(rows: list) -> list:
    """``(row, target, bound, measured)`` for every target of every row that has a value."""
    out = [(row, t, b, _target_value(t, row["results"])) for row in rows for t, b in row.get("targets", {}).items()]
    return [x for x in out if x[3] is not None]


def environment(device: str = "cpu") -> dict:
    """Where the numbers were measured: device name, torch threads and version, nerfkern's location."""
    import torch

    import nerfkern

    if torch.device(device).type == "cuda":
        name = torch.cuda.get_device_name()
    else:
        name = f"CPU ({platform.processor() or platform.machine()})"
    return {"device": device, "device_name": name, "threads": torch.get_num_threads(), "torch": torch.__version__,
            "nerfkern": nerfkern.__path__[0]}


def markdown(rows: list, bw: float, command: str, device: str = "cpu") -> str:
    """The results table (and the targets table, if any row has targets) in Markdown."""
    env = environment(device)
    threads = f", {env['threads']} threads" if device == "cpu" else ""
    lines = [
        f"Measured {date.today().isoformat()} on {env['device_name']}{threads}, torch {env['torch']}, "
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
    targets = _targets(rows)
    if targets:
        lines += ["", "| target | case | size | bound | measured | |", "|---|---|---|---:|---:|---|"]
        for row, t, b, v in targets:
            lines.append(f"| {t} | {row['name']} | {row['size']} | {b:.2f} | {v:.2f} | {'PASS' if v <= b else 'MISS'} |")
    return "\n".join(lines)


def as_json(rows: list, bw: float, command: str, device: str = "cpu") -> dict:
    """The results as plain data: one entry per (case, size, implementation), then the targets.

    ``median_ms``, ``peak_mib``; ``vs_eager`` and ``vs_best_compile`` are time ratios (None
    where the case has no such implementation); ``x_floor`` the time over the bandwidth floor.
    """
    out_rows = []
    for row in rows:
        res = row["results"]
        eager = res.get("torch eager", {}).get("time")
        best = _best_compile(res)
        for label, r in res.items():
            out_rows.append({
                "case": row["name"], "size": row["size"], "impl": label,
                "median_ms": r["time"] * 1e3, "peak_mib": r["memory"] / 2**20,
                "vs_eager": r["time"] / eager if eager else None,
                "vs_best_compile": r["time"] / best if best else None,
                "x_floor": r["time"] / (row["bytes"] / bw) if row.get("bytes") else None,
            })
    targets = [{"target": t, "case": row["name"], "size": row["size"], "bound": b, "measured": v, "pass": v <= b}
               for row, t, b, v in _targets(rows)]
    return {"date": date.today().isoformat(), "command": command, **environment(device),
            "copy_bandwidth_gbs": bw / 1e9, "rows": out_rows, "targets": targets}


def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny sizes, one repetition (smoke test)")
    p.add_argument("--only", action="append", default=[], help="run modules whose name contains this (repeatable): "
                   "render, sampling, encoding, hashgrid, nerf")
    p.add_argument("--repeat", type=int, default=11, help="timed repetitions per implementation (median)")
    p.add_argument("--device", choices=DEVICES, default="cpu", help="where every case's inputs live (default: cpu)")
    p.add_argument("--write", metavar="FILE", help="replace the table between the bench markers in FILE")
    p.add_argument("--json", metavar="FILE", help="also write the rows and targets to FILE as JSON")
    return p


def replace_table(path: str, table: str) -> None:
    """Replace the text between :data:`BEGIN` and :data:`END` in ``path`` (ValueError without them)."""
    with open(path) as f:
        text = f.read()
    if BEGIN not in text or END not in text:
        raise ValueError(f"{path} has no {BEGIN} ... {END} markers")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    with open(path, "w") as f:
        f.write(head + BEGIN + "\n" + table + "\n" + END + tail)


def main(argv=None, prog: str = PROG) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = build_parser(prog)
    args = p.parse_args(argv)
    if args.repeat < 1:
        p.error("--repeat must be >= 1")
    if args.write:
        try:
            with open(args.write) as f:
                text = f.read()
        except OSError as exc:
            p.error(f"--write {args.write}: {exc.strerror or exc}")
        if BEGIN not in text or END not in text:
            p.error(f"{args.write} has no {BEGIN} ... {END} markers")
    import torch

    if args.device == "cuda" and not torch.cuda.is_available():
        p.error(f"--device cuda: no CUDA device available to torch {torch.__version__} "
                "(torch.cuda.is_available() is False)")
    rows, bw = run(args.quick, args.only, args.repeat, args.device)
    command = f"{prog} " + " ".join(argv)
    table = markdown(rows, bw, command, args.device)
    print("\n" + table)
    if args.write:
        replace_table(args.write, table)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(as_json(rows, bw, command, args.device), f, indent=1)
            f.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(prog="python -m bench.run" if __package__ == "bench" else PROG))
