"""The installed package: a regular (non-editable) install runs the benchmark suite from any
directory, and the command line parses its arguments without importing torch.

The installation goes into a temporary target with no dependencies and no network (the venv's
torch, Warp, ... are found through the normal site-packages; the checkout is not on the
path). Its ``nerfkern bench --quick`` run is the suite's smoke test of every benchmark case
(tests/test_bench_smoke.py tests the runner's pieces without measuring).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: What a build needs: the project file, the readme it names, and the three package folders.
SOURCES = ["pyproject.toml", "README.md", "nerfkern", "kernels", "bench"]
#: Every case the suite defines (``--quick`` runs each at tiny size).
CASES = {
    "volume_render forward", "volume_render forward+backward", "volume_render forward+backward, MLP work interleaved",
    "sample_pdf", "merge_sorted", "distortion_loss forward+backward", "positional_encoding forward",
    "positional_encoding forward+backward", "NeRF training step (demo preset)",
    "hash_grid_encoding forward", "hash_grid_encoding forward+backward", "spherical_harmonics_encoding forward",
    "spherical_harmonics_encoding forward+backward", "traverse_grids", "OccGridEstimator.sampling (sigma_fn)",
    "importance_sampling", "pdf_loss forward+backward",
}


def _env(pythonpath: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSAFEPATH")}
    env["PYTHONPATH"] = str(pythonpath)
    return env


def _is_within(path, root: Path) -> bool:
    return Path(path).resolve().is_relative_to(root.resolve())


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """``pip install --no-deps --no-build-isolation --no-index --target <tmp>`` of a copy of the checkout."""
    pytest.importorskip("setuptools", reason="building without isolation needs setuptools (the test extra)")
    tmp = tmp_path_factory.mktemp("install")
    src = tmp / "src"
    src.mkdir()
    skip = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build")
    for name in SOURCES:
        (shutil.copytree if (ROOT / name).is_dir() else shutil.copy2)(ROOT / name, src / name,
                                                                     **({"ignore": skip} if (ROOT / name).is_dir() else {}))
    target = tmp / "site"
    out = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index",
                          "--disable-pip-version-check", "--quiet", "--target", str(target), str(src)],
                         capture_output=True, text=True, timeout=300, cwd=tmp)
    assert out.returncode == 0, out.stdout + out.stderr
    return target


def test_install_ships_the_bench_and_kernels_inside_the_package(installed):
    for rel in ["nerfkern/bench/__main__.py", "nerfkern/bench/run.py", "nerfkern/bench/measure.py",
                "nerfkern/bench/bench_render.py", "nerfkern/kernels/__init__.py", "nerfkern/cli.py"]:
        assert (installed / rel).is_file(), rel
    assert not (installed / "bench").exists() and not (installed / "kernels").exists()  # no top-level packages
    assert (installed / "bin" / "nerfkern").is_file()


def test_installed_bench_quick_runs_every_case_outside_the_checkout(installed, tmp_path):
    """The console script of the install, from a folder outside the checkout: every case runs."""
    rows_file = tmp_path / "rows.json"
    out = subprocess.run([str(installed / "bin" / "nerfkern"), "bench", "--quick", "--json", str(rows_file)],
                         capture_output=True, text=True, timeout=900, cwd=tmp_path, env=_env(installed))
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-4000:]
    data = json.loads(rows_file.read_text())
    # the package that ran is the installed copy, not the checkout
    assert _is_within(data["nerfkern"], installed) and not _is_within(data["nerfkern"], ROOT), data["nerfkern"]
    assert data["device"] == "cpu" and data["copy_bandwidth_gbs"] > 0
    assert data["command"] == "nerfkern bench --quick --json " + str(rows_file)
    names = {r["case"] for r in data["rows"]}
    assert names == CASES
    for name in CASES:
        assert f"\n{name}  [" in out.stdout, name  # printed as it ran
    by_case = {}
    for r in data["rows"]:
        by_case.setdefault((r["case"], r["size"]), {})[r["impl"]] = r
        assert r["median_ms"] > 0 and r["peak_mib"] >= 0, r
        if "backward" in r["case"] or "training step" in r["case"]:
            assert r["peak_mib"] > 0, r  # outputs and gradients are allocated: the measurement sees them
    for key, impls in by_case.items():
        assert {"warp", "torch eager"} <= set(impls), key
        assert impls["torch eager"]["vs_eager"] == pytest.approx(1.0)
        assert impls["warp"]["vs_eager"] == pytest.approx(impls["warp"]["median_ms"] / impls["torch eager"]["median_ms"])
    for name in ["volume_render forward", "volume_render forward+backward", "distortion_loss forward+backward"]:
        sizes = [s for c, s in by_case if c == name]
        assert any(s.endswith(" packed") for s in sizes) and any(not s.endswith(" packed") for s in sizes), (name, sizes)
    assert data["targets"] == []  # no targets at tiny sizes
    table = [line for line in out.stdout.splitlines() if line.startswith("| ") and not line.startswith("| case ")]
    assert len(table) == len(data["rows"])


def test_installed_python_dash_m_nerfkern_bench(installed, tmp_path):
    out = subprocess.run([sys.executable, "-m", "nerfkern.bench", "--help"], capture_output=True, text=True,
                         timeout=120, cwd=tmp_path, env=_env(installed))
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("usage: python -m nerfkern.bench") and "--device {cpu,cuda}" in out.stdout


_NO_TORCH = r"""
import sys
from nerfkern.cli import main
for argv in {argvs!r}:
    try:
        main(argv)
        code = 0
    except SystemExit as exc:
        code = exc.code
    loaded = sorted(m for m in sys.modules if m == "torch" or m.startswith(("torch.", "nerfkern.nerf", "warp")))
    print("@@", code, argv)
    assert not loaded, (argv, loaded)
"""


def test_cli_help_and_argument_errors_import_no_torch(tmp_path):
    """``--help``, ``bench --help`` and argument errors import neither torch nor the NeRF modules."""
    argvs = [["--help"], ["bench", "--help"], ["train", "--help"], ["demo", "--help"], [], ["fly"], ["train"],
             ["train", "--data", "/nonexistent/nerfkern"], ["demo", "--preset", "huge"], ["demo", "--steps", "0"],
             ["demo", "--resume"], ["demo", "--no-time-limit", "--max-train-seconds", "5"],
             ["bench", "--repeat", "0"], ["bench", "--device", "tpu"], ["bench", "--bogus"]]
    out = subprocess.run([sys.executable, "-c", _NO_TORCH.format(argvs=argvs)], capture_output=True, text=True,
                         timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr
    codes = [line.split()[1] for line in out.stdout.splitlines() if line.startswith("@@ ")]
    assert codes == ["0"] * 4 + ["2"] * (len(argvs) - 4), out.stdout


def test_cli_preset_names_are_the_presets():
    from nerfkern import cli

    from nerfkern.nerf.config import PRESETS

    assert tuple(sorted(PRESETS)) == cli.PRESET_NAMES
