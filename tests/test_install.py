"""The installed package: a wheel built from the checkout holds every package of the source
tree and nothing else, and installed (not editable) it runs from any directory: every package
imports, the command line works, the benchmark suite runs, and nerfacc code runs through
``nerfkern.nerfacc``. The command line parses its arguments without importing torch.

The wheel is built with ``pip wheel --no-deps --no-build-isolation --no-index`` and installed
into a temporary target with no dependencies and no network (the venv's torch, Warp, ... are
found through the normal site-packages; the checkout is not on the path). Its ``nerfkern
bench --quick`` run is the suite's smoke test of every benchmark case
(tests/test_bench_smoke.py tests the runner's pieces without measuring).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: What a build needs: the project files, the readme they name, and the three package folders.
SOURCES = ["pyproject.toml", "setup.py", "README.md", "nerfkern", "kernels", "bench"]
#: Every case the suite defines (``--quick`` runs each at tiny size).
CASES = {
    "volume_render forward", "volume_render forward+backward", "volume_render forward+backward, MLP work interleaved",
    "sample_pdf", "merge_sorted", "distortion_loss forward+backward", "positional_encoding forward",
    "positional_encoding forward+backward", "NeRF training step (demo preset)",
    "hash_grid_encoding forward", "hash_grid_encoding forward+backward", "spherical_harmonics_encoding forward",
    "spherical_harmonics_encoding forward+backward", "traverse_grids", "OccGridEstimator.sampling (sigma_fn)",
    "importance_sampling", "pdf_loss forward+backward", "contract forward (order=inf)",
    "contract forward+backward (order=inf)", "contract forward+backward (order=2)",
    "isect_tiles + isect_offset_encode", "rasterize_to_pixels forward", "rasterize_to_pixels forward+backward",
    "rasterize_to_pixels forward (preset size)", "rasterize_to_pixels forward+backward (preset size)",
    "GaussianModel.render test view (no grad)",
    "fully_fused_projection forward", "fully_fused_projection forward+backward",
    "quat_scale_to_covar_preci forward+backward", "spherical_harmonics forward+backward (degree 3)",
}


def _env(pythonpath: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSAFEPATH")}
    env["PYTHONPATH"] = str(pythonpath)
    return env


def _is_within(path, root: Path) -> bool:
    return Path(path).resolve().is_relative_to(root.resolve())


def source_packages() -> list[str]:
    """Every package of the source tree, by walking it for ``__init__.py``: the folders under
    ``nerfkern/``, and those that pyproject.toml maps into it from elsewhere (``kernels/``,
    ``bench/``)."""
    mapping = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    roots = {"nerfkern": ROOT / "nerfkern"} | {name: ROOT / folder for name, folder in mapping.items()}
    found = set()
    for name, folder in roots.items():
        for init in folder.rglob("__init__.py"):
            rel = init.parent.relative_to(folder).parts
            if "__pycache__" not in rel:
                found.add(".".join((name, *rel)))
    return sorted(found)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """``pip wheel --no-deps --no-build-isolation --no-index`` of a copy of the checkout."""
    pytest.importorskip("setuptools", reason="building without isolation needs setuptools (the test extra)")
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    src.mkdir()
    skip = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build")
    for name in SOURCES:
        (shutil.copytree if (ROOT / name).is_dir() else shutil.copy2)(ROOT / name, src / name,
                                                                     **({"ignore": skip} if (ROOT / name).is_dir() else {}))
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
                          "--disable-pip-version-check", "--quiet", "--wheel-dir", str(tmp / "dist"), str(src)],
                         capture_output=True, text=True, timeout=300, cwd=tmp)
    assert out.returncode == 0, out.stdout + out.stderr
    (built,) = (tmp / "dist").glob("nerfkern-*.whl")
    return built


@pytest.fixture(scope="module")
def installed(wheel, tmp_path_factory) -> Path:
    """The wheel, ``pip install --no-deps --no-index --target <tmp>``."""
    target = tmp_path_factory.mktemp("install") / "site"
    out = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-index",
                          "--disable-pip-version-check", "--quiet", "--target", str(target), str(wheel)],
                         capture_output=True, text=True, timeout=300, cwd=target.parent)
    assert out.returncode == 0, out.stdout + out.stderr
    return target


def test_source_packages_walk_finds_the_fronts_and_the_mapped_folders():
    packages = source_packages()
    for name in ["nerfkern", "nerfkern.nerfacc", "nerfkern.nerfacc.estimators", "nerfkern.reference.estimators",
                 "nerfkern.nerf", "nerfkern.kernels", "nerfkern.bench"]:
        assert name in packages, name
    assert all(p == "nerfkern" or p.startswith("nerfkern.") for p in packages), packages


def test_wheel_holds_every_package_and_only_under_nerfkern(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/", 1)[0] for n in names}
    assert tops == {"nerfkern", "nerfkern-0.1.0.dist-info"}, sorted(tops)  # no top-level tests, bench, kernels
    for package in source_packages():
        assert package.replace(".", "/") + "/__init__.py" in names, package
    # every Python file of the source tree is shipped (the mapped folders inside nerfkern/)
    want = {f"nerfkern/{p.relative_to(ROOT / 'nerfkern').as_posix()}" for p in (ROOT / "nerfkern").rglob("*.py")}
    for folder in ("kernels", "bench"):
        want |= {f"nerfkern/{folder}/{p.relative_to(ROOT / folder).as_posix()}" for p in (ROOT / folder).rglob("*.py")}
    assert want <= set(names), sorted(want - set(names))
    entry_points = zipfile.ZipFile(wheel).read("nerfkern-0.1.0.dist-info/entry_points.txt").decode()
    assert "nerfkern = nerfkern.cli:main" in entry_points


def test_install_ships_the_bench_and_kernels_inside_the_package(installed):
    for rel in ["nerfkern/bench/__main__.py", "nerfkern/bench/run.py", "nerfkern/bench/measure.py",
                "nerfkern/bench/bench_render.py", "nerfkern/kernels/__init__.py", "nerfkern/cli.py",
                "nerfkern/nerfacc/__init__.py", "nerfkern/nerfacc/estimators/occ_grid.py"]:
        assert (installed / rel).is_file(), rel
    tops = {p.name for p in installed.iterdir() if p.is_dir() and not p.name.endswith(".dist-info")}
    assert tops == {"nerfkern", "bin"}, tops  # no top-level bench, kernels or tests
    assert (installed / "bin" / "nerfkern").is_file()


_IMPORT_ALL = r"""
import importlib, json, sys
print(json.dumps({name: importlib.import_module(name).__file__ for name in sys.argv[1:]}))
"""


def test_every_source_package_imports_from_the_install(installed, tmp_path):
    """From outside the checkout, every package of the source tree imports, from the install."""
    packages = source_packages()
    out = subprocess.run([sys.executable, "-c", _IMPORT_ALL, *packages], capture_output=True, text=True,
                         timeout=300, cwd=tmp_path, env=_env(installed))
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-4000:]
    files = json.loads(out.stdout.splitlines()[-1])
    assert sorted(files) == packages
    for name, file in files.items():
        assert _is_within(file, installed) and not _is_within(file, ROOT), (name, file)


def test_installed_demo_help(installed, tmp_path):
    out = subprocess.run([str(installed / "bin" / "nerfkern"), "demo", "--help"], capture_output=True, text=True,
                         timeout=120, cwd=tmp_path, env=_env(installed))
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.startswith("usage: nerfkern demo") and "--preset" in out.stdout


_NERFACC_CODE = textwrap.dedent(r"""
    import sys
    import torch
    import nerfkern.nerfacc
    nerfkern.nerfacc.install()
    # nerfacc code, unchanged
    import nerfacc
    from nerfacc.estimators.occ_grid import OccGridEstimator
    from nerfacc.volrend import render_weight_from_density
    t_starts = torch.tensor([0.0, 1.0, 0.0])
    t_ends = torch.tensor([1.0, 2.0, 1.0])
    sigmas = torch.tensor([float("inf"), 1.0, 0.0])
    ray_indices = torch.tensor([0, 0, 1])
    weights, trans, alphas = render_weight_from_density(t_starts, t_ends, sigmas, ray_indices=ray_indices, n_rays=2)
    print("weights", weights.tolist())
    print("sum", nerfacc.exclusive_sum(torch.tensor([[1.0, 2.0, 3.0]])).tolist())
    est = OccGridEstimator(roi_aabb=[0.0, 0.0, 0.0, 1.0, 1.0, 1.0], resolution=8)
    print("grid", tuple(est.binaries.shape), nerfacc.__file__)
""")


def test_installed_nerfacc_front_runs_nerfacc_code(installed, tmp_path):
    out = subprocess.run([sys.executable, "-c", _NERFACC_CODE], capture_output=True, text=True, timeout=300,
                         cwd=tmp_path, env=_env(installed))
    assert out.returncode == 0, out.stdout + out.stderr
    lines = dict(line.split(" ", 1) for line in out.stdout.splitlines())
    assert lines["weights"] == "[1.0, 0.0, 0.0]"  # an opaque first interval takes all of ray 0
    assert lines["sum"] == "[[0.0, 1.0, 3.0]]"
    shape, file = lines["grid"].rsplit(" ", 1)
    assert shape == "(1, 8, 8, 8)"
    assert _is_within(file, installed) and Path(file).parts[-2:] == ("nerfacc", "__init__.py"), file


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
