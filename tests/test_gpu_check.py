"""bench/gpu_check.sh as far as it runs without a GPU: its options, the dry run, a whole run
with a stand-in interpreter (every step runs whatever the others do; the exit status says
whether one failed; each step has its own timeout), and the summary table read back from the
logs it writes."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from contextlib import redirect_stdout
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "gpu_check.sh"


def _run(*args, cwd=ROOT, timeout=120):
    return subprocess.run(["bash", str(SCRIPT), *map(str, args)], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)


def test_script_is_valid_bash():
    assert subprocess.run(["bash", "-n", str(SCRIPT)], capture_output=True).returncode == 0


def test_help_lists_the_options():
    res = _run("--help")
    assert res.returncode == 0
    for option in ["--warp-wheel PATH", "--python PY", "--out DIR", "--timeout-install", "--timeout-smoke",
                   "--timeout-tests", "--timeout-bench", "--dry-run", "--summarize DIR"]:
        assert option in res.stdout, option


@pytest.mark.parametrize("args, message", [
    (["--bogus"], "unknown option '--bogus'"),
    (["--timeout-tests", "0"], "--timeout-tests must be a whole number of seconds > 0, got '0'"),
    (["--timeout-bench", "ten"], "--timeout-bench must be a whole number of seconds > 0, got 'ten'"),
    (["--out"], "--out needs a value"),
    (["--summarize", "/nonexistent/nerfkern-logs"], "--summarize: no folder /nonexistent/nerfkern-logs"),
])
def test_usage_errors_name_the_option(args, message):
    res = _run(*args)
    assert res.returncode == 2, res.stdout + res.stderr
    assert message in res.stderr


def test_dry_run_prints_the_plan_and_changes_nothing(tmp_path):
    wheels = tmp_path / "wheels"
    wheels.mkdir()
    (wheels / "warp_lang-1.0.0-py3-none-manylinux_2_28_x86_64.whl").write_bytes(b"not a real wheel")
    out = tmp_path / "logs"
    res = _run("--dry-run", "--warp-wheel", "wheels", "--python", sys.executable, "--out", "logs",
               "--timeout-tests", "77", "--bench-args", "--only render", cwd=tmp_path)
    text = res.stdout
    assert res.returncode == 0, text + res.stderr
    assert f"warp wheels in {wheels}: warp_lang-1.0.0-py3-none-manylinux_2_28_x86_64.whl" in text
    assert f"install (600 s): {sys.executable} -m pip install --no-index --no-deps --upgrade --find-links {wheels} " \
           "warp-lang" in text
    assert f"tests (77 s): {sys.executable} -m pytest -v -k cuda -p no:cacheprovider --junitxml={out}/tests-cuda.xml" \
        in text
    assert f"bench (3600 s): {sys.executable} -m nerfkern.bench --device cuda --json {out}/bench.json --only render" \
        in text
    assert "here: imports: ok" in text
    assert not out.exists()  # a dry run writes nothing


def test_dry_run_with_a_missing_wheel_fails_and_says_so(tmp_path):
    res = _run("--dry-run", "--warp-wheel", tmp_path / "none.whl", "--python", sys.executable)
    assert res.returncode == 1, res.stdout + res.stderr
    assert f"warp wheel: NOT FOUND: {tmp_path / 'none.whl'}" in res.stdout


#: A stand-in interpreter: Python for the script's own snippets, and canned results for the steps
#: (smoke fails, the tests write a JUnit file, the benchmark writes its JSON or sleeps).
_FAKE_PYTHON = r"""#!/usr/bin/env bash
case "$1" in -|-c) exec "{python}" "$@" ;; esac
echo "$*" >> "{calls}"
case "$*" in
  *smoke.py*) echo "torch sees no CUDA device"; exit 3 ;;
  *"-m pytest"*)
    for a in "$@"; do case "$a" in --junitxml=*) xml=${{a#--junitxml=}} ;; esac; done
    printf '%s' '<testsuites><testsuite tests="4" failures="0" errors="0" skipped="1"></testsuite></testsuites>' > "$xml"
    exit 0 ;;
  *"-m nerfkern.bench"*)
    [ -n "${{FAKE_BENCH_SLEEP:-}}" ] && sleep "$FAKE_BENCH_SLEEP"
    json=$(sed -n 's/.*--json \([^ ]*\).*/\1/p' <<< "$*")
    printf '%s' '{{"rows": [{{"case": "sample_pdf", "size": "4 rays", "impl": "warp", "median_ms": 1.5}},
      {{"case": "sample_pdf", "size": "4 rays", "impl": "torch eager", "median_ms": 6.0}}]}}' > "$json"
    exit 0 ;;
esac
exit 9
"""


def _fake_python(tmp_path: Path) -> tuple[Path, Path]:
    calls = tmp_path / "calls.txt"
    fake = tmp_path / "fakepython"
    fake.write_text(_FAKE_PYTHON.format(python=sys.executable, calls=calls))
    fake.chmod(0o755)
    return fake, calls


def test_a_failing_step_does_not_stop_the_others_and_the_exit_status_says_so(tmp_path):
    fake, calls = _fake_python(tmp_path)
    out = tmp_path / "logs"
    res = _run("--python", fake, "--out", out, timeout=300)
    text = res.stdout
    assert res.returncode == 1, text + res.stderr
    steps = [line.split() for line in (out / "steps.txt").read_text().splitlines()]
    assert [(name, rc) for name, rc, _ in steps] == [("smoke", "3"), ("tests", "0"), ("bench", "0")]  # no install
    ran = calls.read_text()
    assert "smoke.py" in ran and "-m pytest -v -k cuda" in ran and "-m nerfkern.bench --device cuda" in ran
    assert "| smoke | 3 |" in text and "| tests | 0 |" in text
    assert "| 4 | 3 | 0 | 0 | 1 |" in text  # tests, passed, failed, errors, skipped
    assert "| sample_pdf | 4 rays | 1.500 | 6.000 | 0.25 |" in text
    assert (out / "summary.md").read_text().strip() == text[text.index("## nerfkern GPU check"):].strip()


def test_each_step_has_its_own_timeout(tmp_path):
    fake, _ = _fake_python(tmp_path)
    out = tmp_path / "logs"
    env = {**os.environ, "FAKE_BENCH_SLEEP": "60"}
    res = subprocess.run(["bash", str(SCRIPT), "--python", str(fake), "--out", str(out), "--timeout-bench", "1"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 1, res.stdout + res.stderr
    steps = {line.split()[0]: line.split()[1] for line in (out / "steps.txt").read_text().splitlines()}
    assert steps["bench"] == "124" and steps["tests"] == "0"
    assert "| bench | 124 (timed out) |" in res.stdout
    assert "bench: no case finished (see bench.log)" in res.stdout


_JUNIT = """<?xml version="1.0" encoding="utf-8"?><testsuites><testsuite name="pytest" errors="1" failures="1"
skipped="2" tests="10"><testcase classname="tests.test_ops" name="test_scans[cuda-f32]"><failure message="x"/></testcase>
<testcase classname="tests.test_ops" name="test_pack_info[cuda]"><error message="y"/></testcase></testsuite></testsuites>"""

_BENCH = """
volume_render forward  [4096x64]
  warp                         0.051 ms  peak +     1.1 MiB  0.25x eager  7.3x floor
  torch eager                  0.204 ms  peak +     6.0 MiB  5.1x floor
  torch.compile                0.090 ms  peak +     2.0 MiB  0.44x eager  22.8x floor

sample_pdf  [4096 rays, 64 bins -> 128]
  warp                         0.120 ms  peak +     2.0 MiB  0.40x eager  25.1x floor
  torch eager                  0.300 ms  peak +    24.0 MiB  56.7x floor

| case | size | impl | median ms | vs eager | vs best compile | peak extra MiB | x floor |
|---|---|---|---:|---:|---:|---:|---:|
| volume_render forward | 4096x64 | warp | 0.05 | 0.25 | 0.57 | 1.1 | 7.3 |
"""


def test_summary_table_from_junit_and_the_bench_json(tmp_path):
    (tmp_path / "tests-cuda.xml").write_text(_JUNIT)
    rows = [{"case": "volume_render forward", "size": "4096x64", "impl": i, "median_ms": t}
            for i, t in [("warp", 0.051), ("torch eager", 0.204), ("torch.compile", 0.09)]]
    rows.append({"case": "traverse_grids", "size": "2048 rays", "impl": "warp", "median_ms": 3.0})
    (tmp_path / "bench.json").write_text(json.dumps({"rows": rows}))
    (tmp_path / "bench.log").write_text("sample_pdf  [ignored]\n  warp   1.0 ms\n")  # the JSON wins
    (tmp_path / "steps.txt").write_text("install 0 9\nsmoke 0 12\ntests 1 95\nbench 124 180\n")
    res = _run("--summarize", tmp_path)
    out = res.stdout
    assert res.returncode == 0, out + res.stderr
    assert "| tests | 1 | 95 |" in out and "| bench | 124 (timed out) | 180 |" in out
    assert "| 10 | 6 | 1 | 1 | 2 |" in out  # tests, passed, failed, errors, skipped
    assert "failed: tests.test_ops::test_scans[cuda-f32], tests.test_ops::test_pack_info[cuda]" in out
    assert "| volume_render forward | 4096x64 | 0.051 | 0.204 | 0.25 |" in out
    assert "| traverse_grids | 2048 rays | 3.000 |  |  |" in out  # no torch eager row: no ratio
    assert "sample_pdf" not in out


def test_summary_of_a_cut_short_run_reads_the_logs(tmp_path):
    (tmp_path / "tests-cuda.log").write_text(
        "tests/test_ops.py::test_scans[cuda-f32] PASSED  [ 1%]\n"
        "tests/test_ops.py::test_scans[cuda-f64] FAILED  [ 2%]\n"
        "tests/test_api.py::test_x[cuda] SKIPPED (no) [ 3%]\n")
    (tmp_path / "bench.log").write_text(_BENCH)
    res = _run("--summarize", tmp_path)
    out = res.stdout
    assert "| tests on CUDA (-k cuda), cut short: from the log |" in out
    assert "| 3 | 1 | 1 | 0 | 1 |" in out, out
    assert "failed: tests/test_ops.py::test_scans[cuda-f64]" in out
    assert "| volume_render forward | 4096x64 | 0.051 | 0.204 | 0.25 |" in out
    assert "| sample_pdf | 4096 rays, 64 bins -> 128 | 0.120 | 0.300 | 0.40 |" in out
    assert out.count("| volume_render forward |") == 1  # the runner's own markdown table is not read


def test_summary_reads_what_the_bench_runner_prints(tmp_path):
    from nerfkern.bench import run as bench_run

    row = {"name": "merge_sorted", "size": "4096 rays, 64 + 128", "bytes": 1 << 20,
           "results": {"warp": {"time": 0.0025, "memory": 0}, "torch eager": {"time": 0.01, "memory": 0}}}
    buf = io.StringIO()
    with redirect_stdout(buf):
        bench_run._print_case(row, 1e11)
    (tmp_path / "bench.log").write_text(buf.getvalue())
    res = _run("--summarize", tmp_path)
    assert "| merge_sorted | 4096 rays, 64 + 128 | 2.500 | 10.000 | 0.25 |" in res.stdout, buf.getvalue() + res.stdout
