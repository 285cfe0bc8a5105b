import os
import sys

import pytest
import torch
from hypothesis import HealthCheck, settings

settings.register_profile("ci", max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("thorough", max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

#: tests/mutation/ holds the mutation runner (tests/mutation/run.py), not tests.
collect_ignore = ["mutation"]

#: The test files marked ``bounds``: the kernel, malformed-layout, bad-input and property
#: tests, run with the kernels bounds-checked by ``pytest --warp-debug -m bounds``.
BOUNDS_FILES = frozenset({
    "test_rendering.py", "test_scan.py", "test_sampling.py", "test_losses.py", "test_encoding.py",
    "test_hashgrid.py", "test_harmonics.py", "test_validation.py", "test_threads.py", "test_grid.py",
    "test_occ_grid.py", "test_pdf.py", "test_contraction.py", "test_splat_projection.py", "test_splat_raster.py",
    "test_splat_binning.py", "test_splat_render.py",
})

HAS_CUDA = torch.cuda.is_available()

#: Every op test runs on each device; CUDA shows as skipped, with its reason, on a machine without a GPU.
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not HAS_CUDA, reason="no CUDA GPU on this machine"))]
DTYPES = [torch.float32, torch.float64]


def _warp_debug_on() -> bool:
    return os.environ.get("NERFKERN_WARP_DEBUG", "").strip().lower() in ("1", "true", "yes", "on")


def pytest_addoption(parser):
    parser.addoption(
        "--warp-debug", action="store_true", default=False,
        help="build the kernels in Warp debug mode (sets NERFKERN_WARP_DEBUG=1): every array index is "
             "asserted on the CPU and the first out-of-bounds one ends the process",
    )


def pytest_configure(config):
    config.addinivalue_line("markers", "bounds: run bounds-checked in CI (pytest --warp-debug -m bounds)")
    if config.getoption("--warp-debug"):
        kernels = sys.modules.get("nerfkern.kernels")
        if kernels is not None and not getattr(kernels, "WARP_DEBUG", False):
            raise pytest.UsageError("--warp-debug: nerfkern.kernels was imported before the option took effect")
        os.environ["NERFKERN_WARP_DEBUG"] = "1"


def pytest_report_header(config):
    if _warp_debug_on():
        return "nerfkern kernels: Warp debug mode (bounds-checked; an out-of-bounds index ends the process)"
    return None


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in BOUNDS_FILES:
            item.add_marker(pytest.mark.bounds)


@pytest.fixture(params=DEVICES)
def device(request):
    return torch.device(request.param)


@pytest.fixture(params=DTYPES, ids=["f32", "f64"])
def dtype(request):
    return request.param
