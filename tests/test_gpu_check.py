"""bench/gpu_check.sh as far as it runs without a GPU: the dry run, the staging of wheel
parts carried over several device calls, and the summary table read back from its logs."""

from __future__ import annotations

import hashlib
import io
import os
import subprocess
import sys
from contextlib import redirect_stdout
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "gpu_check.sh"
WHEEL = "warp_lang-0.0.0-py3-none-manylinux_2_28_x86_64.whl"


def _run(*args, env=None, timeout=120):
    full = {k: v for k, v in os.environ.items() if k not in ("OUT", "GPU_CHECK_WHEELS", "GPU_CHECK_HOME")}
    full["PYTHON"] = sys.executable
    full.update(env or {})
    return subprocess.run(["bash", str(SCRIPT), *args], cwd=ROOT, env=full, capture_output=True, text=True,
                          timeout=timeout)


def _fake_wheel(folder: Path, chunks: list[bytes], present: list[int]) -> list[str]:
    """A MANIFEST for a wheel made of ``chunks``, with only the parts ``present`` on disk."""
    (folder / "parts").mkdir(parents=True)
    names = [f"{WHEEL}.part-{k:02d}" for k in range(len(chunks))]
    data = b"".join(chunks)
    (folder / "MANIFEST").write_text(f"wheel={WHEEL}\nbytes={len(data)}\nsha256={hashlib.sha256(data).hexdigest()}\n"
                                     f"parts={' '.join(names)}\n")
    for k in present:
        (folder / "parts" / names[k]).write_bytes(chunks[k])
    return names


def test_script_is_valid_bash():
    assert subprocess.run(["bash", "-n", str(SCRIPT)], capture_output=True).returncode == 0


def test_dry_run_prints_the_plan_and_changes_nothing(tmp_path):
    names = _fake_wheel(tmp_path / "whl", [b"a" * 100, b"b" * 40], [0, 1])
    home = tmp_path / "home"
    res = _run("--dry-run", env={"GPU_CHECK_WHEELS": str(tmp_path / "whl"), "GPU_CHECK_HOME": str(home)})
    out = res.stdout
    assert res.returncode == 0, out + res.stderr
    assert f"wheel {WHEEL}: have 2 of 2 parts" in out
    assert "wheel parts: 140 bytes, as the manifest says" in out
    assert f'parts/{names[0]}"], command="bash bench/gpu_check.sh --stage")' in out
    assert f'parts/{names[1]}"], command="bash bench/gpu_check.sh", timeout_s=' in out
    assert "-m pytest -v -k cuda" in out and "--junitxml=" in out
    assert "bench" in out and ("--device cuda" in out or "has no --device option yet" in out)
    assert "nerfkern.kernels: importable" in out
    assert "imports: ok" in out
    assert not home.exists()  # a dry run stages, installs and writes nothing


def test_dry_run_without_a_prepared_wheel_says_so(tmp_path):
    res = _run("--dry-run", env={"GPU_CHECK_WHEELS": str(tmp_path / "none"), "GPU_CHECK_HOME": str(tmp_path / "h")})
    assert res.returncode == 0, res.stdout + res.stderr
    assert "NOT READY for the device: the wheel is not prepared (bash bench/gpu_check.sh --prepare)" in res.stdout


def test_stage_gathers_parts_carried_by_successive_calls(tmp_path):
    chunks = [b"x" * 10, b"y" * 10, b"z" * 3]
    home = tmp_path / "home"
    for call, k in enumerate([0, 2, 1]):  # each device call carries the manifest and one part
        folder = tmp_path / f"call{call}"
        names = _fake_wheel(folder, chunks, [k])
        res = _run("--stage", env={"GPU_CHECK_WHEELS": str(folder), "GPU_CHECK_HOME": str(home)})
        assert res.returncode == 0, res.stdout + res.stderr
        if call == 0:
            assert f"have 1 of 3 parts; missing: {names[1]} {names[2]}" in res.stdout
        if call == 1:
            assert f"have 2 of 3 parts; missing: {names[1]}" in res.stdout
    assert f"have 3 of 3 parts" in res.stdout and "missing" not in res.stdout
    assert b"".join((home / "parts" / n).read_bytes() for n in names) == b"".join(chunks)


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


def test_summary_table_from_the_logs(tmp_path):
    (tmp_path / "tests-cuda.xml").write_text(_JUNIT)
    (tmp_path / "bench.log").write_text(_BENCH)
    (tmp_path / "steps.txt").write_text("install 0 9\nsmoke 0 12\ntests 1 95\nbench 124 180\n")
    res = _run("--summarize", str(tmp_path))
    out = res.stdout
    assert res.returncode == 0, out + res.stderr
    assert "| tests | 1 | 95 |" in out and "| bench | 124 | 180 |" in out
    assert "| 10 | 6 | 1 | 1 | 2 |" in out  # tests, passed, failed, errors, skipped
    assert "tests.test_ops::test_scans[cuda-f32]" in out and "tests.test_ops::test_pack_info[cuda]" in out
    assert "| volume_render forward | 4096x64 | 0.051 | 0.204 | 0.25 |" in out
    assert "| sample_pdf | 4096 rays, 64 bins -> 128 | 0.120 | 0.300 | 0.40 |" in out
    assert out.count("| volume_render forward |") == 1  # the runner's own markdown table is not read


def test_summary_counts_a_cut_short_test_log(tmp_path):
    (tmp_path / "tests-cuda.log").write_text(
        "tests/test_ops.py::test_scans[cuda-f32] PASSED  [ 1%]\n"
        "tests/test_ops.py::test_scans[cuda-f64] FAILED  [ 2%]\n"
        "tests/test_api.py::test_x[cuda] SKIPPED (no) [ 3%]\n")
    res = _run("--summarize", str(tmp_path))
    assert "| 3 | 1 | 1 | 0 | 1 |" in res.stdout, res.stdout
    assert "failed: tests/test_ops.py::test_scans[cuda-f64]" in res.stdout


def test_summary_reads_what_the_bench_runner_prints(tmp_path):
    bench_run = pytest.importorskip("bench.run", reason="run from a repository checkout")
    print_case = getattr(bench_run, "_print_case", None)
    if print_case is None:
        pytest.skip("bench.run has no _print_case")
    row = {"name": "merge_sorted", "size": "4096 rays, 64 + 128", "bytes": 1 << 20,
           "results": {"warp": {"time": 0.0025, "memory": 0}, "torch eager": {"time": 0.01, "memory": 0}}}
    buf = io.StringIO()
    with redirect_stdout(buf):
        print_case(row, 1e11)
    (tmp_path / "bench.log").write_text(buf.getvalue())
    res = _run("--summarize", str(tmp_path))
    assert "| merge_sorted | 4096 rays, 64 + 128 | 2.500 | 10.000 | 0.25 |" in res.stdout, buf.getvalue() + res.stdout
