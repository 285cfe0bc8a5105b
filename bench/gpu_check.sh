#!/usr/bin/env bash
# bench/gpu_check.sh: validate nerfkern on a machine with an NVIDIA GPU.
#
# Run it from a checkout of nerfkern, with a Python that has a CUDA build of torch and
# nerfkern installed from this checkout (pip install -e ".[test]", or --editable below):
#
#     bash bench/gpu_check.sh [--warp-wheel PATH] [--python PY] [--out DIR] [options]
#
# Steps, each under its own timeout; a failing step does not stop the later ones:
#
#   install  (only with --warp-wheel / --editable) install warp-lang from a local wheel file,
#            or from a folder of wheels, with no index (an offline machine); --editable
#            also installs this checkout (pip install -e . --no-deps --no-build-isolation)
#   smoke    volume_render on CUDA, float32 and float64, against its pure-torch twin
#   tests    the test suite's CUDA cases: pytest -k cuda (JUnit XML in DIR/tests-cuda.xml)
#            (it needs the test extra: pytest, hypothesis, scipy, scikit-image)
#   bench    the benchmark suite on the GPU: python -m nerfkern.bench --device cuda --json DIR/bench.json
#
# then prints a short table: each step's exit status and seconds, tests passed/failed/
# errors/skipped, and per benchmark case the warp and torch eager times and their ratio.
# The exit status is 0 when every step passed, 1 when one failed, 2 for a usage error.
#
# Options:
#   --warp-wheel PATH     a warp_lang-*.whl file, or a folder holding one (pip --find-links)
#   --editable            also pip install this checkout, editable, without dependencies
#   --python PY           the interpreter (default: .venv/bin/python if present, else python3)
#   --out DIR             where the logs and the summary go (default: runs/gpu-check-<time>
#                         in the checkout; relative paths are taken from where you run it)
#   --timeout-install S   seconds per step (defaults: install 600, smoke 600, tests 3600,
#   --timeout-smoke S     bench 3600); a step that runs out is stopped, and what it finished
#   --timeout-tests S     still counts in the table
#   --timeout-bench S
#   --pytest-args "ARGS"  extra pytest arguments (e.g. "-x" or "tests/test_rendering.py")
#   --bench-args "ARGS"   extra benchmark arguments (e.g. "--only render --repeat 5")
#   --dry-run             print what it would do and check what can be checked; run nothing
#   --summarize DIR       print the table again from the logs in DIR
#   -h, --help            this text

set -uo pipefail
CALLER=$PWD
cd "$(dirname "$0")/.."

WHEEL=""
EDITABLE=0
PY=""
OUT_DIR=""
T_INSTALL=600
T_SMOKE=600
T_TESTS=3600
T_BENCH=3600
PYTEST_ARGS=""
BENCH_ARGS=""
MODE=run
SUMMARY_DIR=""

say() { printf '%s\n' "$*"; }
from_caller() { case "$1" in /*) printf '%s' "$1" ;; *) printf '%s' "$CALLER/$1" ;; esac; }  # paths as given
usage_error() { say "gpu_check.sh: $*" >&2; say "see: bash bench/gpu_check.sh --help" >&2; exit 2; }
need_value() { [ $# -ge 2 ] && [ -n "$2" ] || usage_error "$1 needs a value"; }
need_seconds() {
    need_value "$@"
    case "$2" in ''|*[!0-9]*|0) usage_error "$1 must be a whole number of seconds > 0, got '$2'" ;; esac
}

while [ $# -gt 0 ]; do
    case "$1" in
        --warp-wheel) need_value "$@"; WHEEL=$(from_caller "$2"); shift 2 ;;
        --editable) EDITABLE=1; shift ;;
        --python) need_value "$@"; case "$2" in */*) PY=$(from_caller "$2") ;; *) PY=$2 ;; esac; shift 2 ;;
        --out) need_value "$@"; OUT_DIR=$(from_caller "$2"); shift 2 ;;
        --timeout-install) need_seconds "$@"; T_INSTALL=$2; shift 2 ;;
        --timeout-smoke) need_seconds "$@"; T_SMOKE=$2; shift 2 ;;
        --timeout-tests) need_seconds "$@"; T_TESTS=$2; shift 2 ;;
        --timeout-bench) need_seconds "$@"; T_BENCH=$2; shift 2 ;;
        --pytest-args) [ $# -ge 2 ] || usage_error "$1 needs a value"; PYTEST_ARGS=$2; shift 2 ;;
        --bench-args) [ $# -ge 2 ] || usage_error "$1 needs a value"; BENCH_ARGS=$2; shift 2 ;;
        --dry-run) MODE=dry; shift ;;
        --summarize) need_value "$@"; MODE=summarize; SUMMARY_DIR=$(from_caller "$2"); shift 2 ;;
        -h|--help) sed -n '2,/^set -uo/p' "$0" | sed '$d' | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) usage_error "unknown option '$1'" ;;
    esac
done

if [ -z "$PY" ]; then
    if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
[ -n "$OUT_DIR" ] || OUT_DIR="runs/gpu-check-$(date +%Y%m%d-%H%M%S)"
if [ -n "$WHEEL" ] && [ -d "$WHEEL" ]; then
    INSTALL_CMD=("$PY" -m pip install --no-index --no-deps --upgrade --find-links "$WHEEL" warp-lang)
else
    INSTALL_CMD=("$PY" -m pip install --no-index --no-deps --upgrade "$WHEEL")
fi
EDITABLE_CMD=("$PY" -m pip install --no-index --no-deps --no-build-isolation -e .)
# shellcheck disable=SC2206
TESTS_CMD=("$PY" -m pytest -v -k cuda -p no:cacheprovider --junitxml="$OUT_DIR/tests-cuda.xml" $PYTEST_ARGS)
# shellcheck disable=SC2206
BENCH_CMD=("$PY" -m nerfkern.bench --device cuda --json "$OUT_DIR/bench.json" $BENCH_ARGS)

# ------------------------------------------------------------------------------ summary
summarize() {  # summarize DIR: the table, from DIR/steps.txt, tests-cuda.xml (or .log), bench.json (or .log)
    "$PY" - "$1" <<'PY'
import json, os, re, sys
import xml.etree.ElementTree as ET

logs = sys.argv[1]
path = lambda name: os.path.join(logs, name)
lines = ["## nerfkern GPU check", ""]
if os.path.exists(path("steps.txt")):
    lines += ["| step | exit | seconds |", "|---|---:|---:|"]
    for row in open(path("steps.txt")):
        parts = row.split()
        if len(parts) == 3:
            note = " (timed out)" if parts[1] in ("124", "137") else ""
            lines.append(f"| {parts[0]} | {parts[1]}{note} | {parts[2]} |")
    lines.append("")

head = "| tests on CUDA (-k cuda){} | passed | failed | errors | skipped |"
sep = "|---|---:|---:|---:|---:|"
if os.path.exists(path("tests-cuda.xml")):
    root = ET.parse(path("tests-cuda.xml")).getroot()
    suites = [root] if root.tag == "testsuite" else list(root.iter("testsuite"))
    n = {k: sum(int(s.get(k, 0)) for s in suites) for k in ("tests", "failures", "errors", "skipped")}
    passed = n["tests"] - n["failures"] - n["errors"] - n["skipped"]
    lines += [head.format(""), sep, f"| {n['tests']} | {passed} | {n['failures']} | {n['errors']} | {n['skipped']} |"]
    bad = [f"{c.get('classname')}::{c.get('name')}" for c in root.iter("testcase")
           if c.find("failure") is not None or c.find("error") is not None]
else:  # cut short: count what the verbose log shows
    seen = {}
    if os.path.exists(path("tests-cuda.log")):
        for line in open(path("tests-cuda.log"), errors="replace"):
            m = re.match(r"^(tests/\S+::\S+) (PASSED|FAILED|ERROR|SKIPPED|XFAIL|XPASS)\b", line)
            if m:
                seen[m.group(1)] = m.group(2)
    count = lambda *k: sum(v in k for v in seen.values())
    bad = [k for k, v in seen.items() if v in ("FAILED", "ERROR")]
    if seen:
        lines += [head.format(", cut short: from the log"), sep,
                  f"| {len(seen)} | {count('PASSED', 'XPASS')} | {count('FAILED')} | {count('ERROR')} | "
                  f"{count('SKIPPED', 'XFAIL')} |"]
    else:
        lines.append("tests: no results (no tests-cuda.xml, nothing in tests-cuda.log)")
if bad:
    lines += ["", "failed: " + ", ".join(bad[:30]) + (f" (+{len(bad) - 30} more)" if len(bad) > 30 else "")]
lines.append("")

cases = {}  # (case, size) -> {impl: ms}
if os.path.exists(path("bench.json")):
    for r in json.load(open(path("bench.json"))).get("rows", []):
        cases.setdefault((r["case"], r["size"]), {})[r["impl"]] = float(r["median_ms"])
elif os.path.exists(path("bench.log")):  # cut short: the cases the runner printed as it ran
    key = None
    for line in open(path("bench.log"), errors="replace"):
        m = re.match(r"^(\S.*?)  \[(.+)\]\s*$", line)
        if m:
            key = (m.group(1), m.group(2))
            continue
        m = re.match(r"^  (\S.*?)\s+([0-9.]+) ms\b", line)
        if m and key is not None:
            cases.setdefault(key, {})[m.group(1).strip()] = float(m.group(2))
if cases:
    fmt = lambda v: "" if v is None else f"{v:.3f}"
    lines += ["| case | size | warp ms | torch eager ms | warp / torch |", "|---|---|---:|---:|---:|"]
    for (name, size), t in cases.items():
        w, e = t.get("warp"), t.get("torch eager")
        lines.append(f"| {name} | {size} | {fmt(w)} | {fmt(e)} | {f'{w / e:.2f}' if w is not None and e else ''} |")
else:
    lines.append("bench: no case finished (see bench.log)")
print("\n".join(lines))
PY
}

# -------------------------------------------------------------------------------- steps
step() {  # step NAME TIMEOUT CMD...: run CMD under a timeout into DIR/NAME.log, record its exit status
    local name=$1 limit=$2 log t0 rc
    shift 2
    log="$OUT_DIR/$name.log"
    [ "$name" = tests ] && log="$OUT_DIR/tests-cuda.log"
    say "== $name (timeout ${limit}s): $*"
    t0=$(date +%s)
    timeout --kill-after=10 "$limit" "$@" > "$log" 2>&1
    rc=$?
    echo "$name $rc $(($(date +%s) - t0))" >> "$OUT_DIR/steps.txt"
    tail -n 5 "$log" | sed 's/^/   | /'
    say "== $name: exit $rc$( [ $rc -eq 124 ] && echo ' (timed out)')"
}

write_smoke() {  # write_smoke FILE
    cat > "$1" <<'PY'
import torch, warp as wp
import nerfkern, nerfkern.reference as ref
from nerfkern.testing import ragged_batch
print("torch", torch.__version__, "cuda", torch.version.cuda, "| warp", wp.__version__)
assert torch.cuda.is_available(), "torch sees no CUDA device (a CPU build of torch, or no driver)"
dev = torch.device("cuda", torch.cuda.current_device())
print("device", torch.cuda.get_device_name(dev), "capability", torch.cuda.get_device_capability(dev))
for dtype in (torch.float32, torch.float64):
    ts, te, s, rgb = [t.to(dev) for t in ragged_batch([64] * 256, dtype=dtype, seed=0).batched()]
    got, want = nerfkern.volume_render(ts, te, s, rgb), ref.volume_render(ts, te, s, rgb)
    err = max(float((a - b).abs().max()) for a, b in zip(got, want))
    print(f"volume_render {dtype} on {got.colors.device}: max |warp - torch| = {err:.3g}")
    assert got.colors.device == dev and err < (1e-5 if dtype == torch.float32 else 1e-12), err
print("smoke ok")
PY
}

run_all() {
    mkdir -p "$OUT_DIR" || exit 1
    : > "$OUT_DIR/steps.txt"
    say "nerfkern GPU check: logs in $OUT_DIR"
    {
        date -u
        nvidia-smi -L 2>&1 || true
        "$PY" -c 'import sys, torch; print("python", sys.version.split()[0], "| torch", torch.__version__, "cuda", torch.version.cuda, "| GPUs", torch.cuda.device_count())' 2>&1
    } > "$OUT_DIR/env.txt"
    sed 's/^/   | /' "$OUT_DIR/env.txt"
    if [ -n "$WHEEL" ] || [ "$EDITABLE" = 1 ]; then
        {
            [ -z "$WHEEL" ] || printf '%q ' "${INSTALL_CMD[@]}"
            [ -z "$WHEEL" ] || [ "$EDITABLE" = 0 ] || printf '&& '
            [ "$EDITABLE" = 0 ] || printf '%q ' "${EDITABLE_CMD[@]}"
        } > "$OUT_DIR/install.sh"
        step install "$T_INSTALL" bash "$OUT_DIR/install.sh"
    fi
    write_smoke "$OUT_DIR/smoke.py"
    step smoke "$T_SMOKE" "$PY" "$OUT_DIR/smoke.py"
    step tests "$T_TESTS" env PYTHONUNBUFFERED=1 "${TESTS_CMD[@]}"
    step bench "$T_BENCH" env PYTHONUNBUFFERED=1 "${BENCH_CMD[@]}"
    summarize "$OUT_DIR" > "$OUT_DIR/summary.md"
    say ""
    cat "$OUT_DIR/summary.md"
    ! awk '$2 != 0 { bad = 1 } END { exit !bad }' "$OUT_DIR/steps.txt"
}

dry_run() {
    local problems=0 probe
    say "nerfkern GPU check, dry run (runs nothing, writes nothing)"
    if ! "$PY" -c 'import sys' 2>/dev/null; then
        say "python: $PY DOES NOT RUN"; return 1
    fi
    say "python: $PY ($("$PY" -c 'import sys; print(sys.version.split()[0])'))"
    say "would write logs to: $OUT_DIR (env.txt steps.txt install.log smoke.log tests-cuda.log tests-cuda.xml bench.log bench.json summary.md)"
    if [ -n "$WHEEL" ]; then
        if [ -f "$WHEEL" ]; then
            say "warp wheel: $WHEEL"
        elif [ -d "$WHEEL" ] && compgen -G "$WHEEL/warp_lang-*.whl" > /dev/null; then
            say "warp wheels in $WHEEL: $(cd "$WHEEL" && ls -1 warp_lang-*.whl | tr '\n' ' ')"
        else
            say "warp wheel: NOT FOUND: $WHEEL (a warp_lang-*.whl file, or a folder holding one)"
            problems=$((problems + 1))
        fi
    fi
    say "would run, each under its timeout, all of them even if one fails:"
    if [ -n "$WHEEL" ]; then say "    install ($T_INSTALL s): ${INSTALL_CMD[*]}"; fi
    if [ "$EDITABLE" = 1 ]; then say "    install ($T_INSTALL s): ${EDITABLE_CMD[*]}"; fi
    say "    smoke ($T_SMOKE s): volume_render float32/float64 on cuda against the torch twin"
    say "    tests ($T_TESTS s): ${TESTS_CMD[*]}"
    say "    bench ($T_BENCH s): ${BENCH_CMD[*]}"
    say "    summary: the table from the logs (again: bash bench/gpu_check.sh --summarize $OUT_DIR)"
    probe=$("$PY" - 2>&1 <<'PY'
import importlib
missing = []
for name in ("torch", "warp", "pytest", "hypothesis", "nerfkern", "nerfkern.kernels", "nerfkern.bench",
             "nerfkern.reference", "nerfkern.testing"):
    try:
        importlib.import_module(name)
    except Exception as exc:  # noqa: BLE001
        missing.append(f"{name} ({type(exc).__name__}: {exc})")
print("imports: ok" if not missing else "imports: MISSING " + "; ".join(missing))
if any(m.startswith(("nerfkern.kernels", "nerfkern.bench")) for m in missing):
    print("nerfkern is not installed in this Python: add --editable, or pip install -e . first")
try:
    import torch
    print(f"torch {torch.__version__}: " + (f"{torch.cuda.device_count()} CUDA device(s)" if torch.cuda.is_available()
                                           else "NO CUDA DEVICE (the steps would fail here)"))
except Exception:  # noqa: BLE001
    pass
PY
)
    say "here: ${probe//$'\n'/$'\n'here: }"
    return $((problems > 0))
}

case "$MODE" in
    dry) dry_run ;;
    summarize) [ -d "$SUMMARY_DIR" ] || usage_error "--summarize: no folder $SUMMARY_DIR"; summarize "$SUMMARY_DIR" ;;
    run) run_all ;;
esac
