"""Every Warp kernel module compiles for CUDA, on a machine without a GPU.

Warp ships NVRTC: ``wp.compile_aot_module(module, arch=..., use_ptx=True, module_dir=...)``
generates a module's CUDA source and compiles it to PTX without a driver. Each module under
``nerfkern.kernels`` (found by walking the package, so a new kernel module is covered without
editing this file) is compiled for Turing, Ampere and Hopper (sm_75, sm_80, sm_90), one test
case per (module, architecture), with the overloads its kernels declare at import; every
overload must then appear as an entry point of the PTX. A failure names the module and the
architecture and carries NVRTC's log (which the native library prints to file descriptor 2).
Everything is written under ``tmp_path``: the module directory, Warp's build directory beside
it, and NVRTC's automatic precompiled headers (``$TMPDIR``).
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import os
import pkgutil
import re
import sys
import textwrap
import uuid
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import warp as wp

import nerfkern.kernels

#: Turing, Ampere, Hopper. The NVRTC bundled with Warp 1.20 (CUDA 13) rejects sm_70.
ARCHS = (75, 80, 90)


def kernel_modules(package: ModuleType = nerfkern.kernels) -> list[str]:
    """Names of the modules of ``package`` (itself and every submodule, recursively) that
    define Warp kernels, sorted."""
    names = [package.__name__]
    names += [info.name for info in pkgutil.walk_packages(package.__path__, prefix=package.__name__ + ".")]
    found = []
    for name in sorted(names):
        importlib.import_module(name)
        if wp.get_module(name).kernels:
            found.append(name)
    return found


MODULES = kernel_modules()


def _supported_archs() -> list[int]:
    try:
        return list(wp.get_cuda_supported_archs())
    except Exception:  # noqa: BLE001 - a Warp build without CUDA support
        return []


@contextlib.contextmanager
def _native_stderr(log_path: Path):
    """Send file descriptor 2 (where Warp's native library prints NVRTC's log) to
    ``log_path`` for the duration; yields a callable returning what was written."""
    sys.stderr.flush()
    saved = os.dup(2)
    with open(log_path, "w+b") as log:
        os.dup2(log.fileno(), 2)
        try:
            yield lambda: log_path.read_text(errors="replace")
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)


def compile_ptx(module_name: str, arch: int, out_dir: Path) -> Path:
    """Compile Warp module ``module_name`` to PTX for ``sm_<arch>`` under ``out_dir``.

    Fails the test with the module, the architecture, the exception and NVRTC's log when
    Warp's code generation or NVRTC rejects the module. Returns the PTX path.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    module_dir = out_dir / f"{module_name}-sm{arch}"  # Warp builds in a sibling "<module_dir>_p<pid>_t<tid>"
    with _native_stderr(out_dir / f"{module_name}-sm{arch}.log") as native_log:
        try:
            paths = wp.compile_aot_module(module_name, arch=arch, use_ptx=True, module_dir=module_dir)
            error = None
        except Exception as exc:  # noqa: BLE001 - reported below with NVRTC's log
            error = exc
        log = native_log()
    if error is not None:
        pytest.fail(f"Warp module {module_name} does not compile for CUDA sm_{arch}: "
                    f"{type(error).__name__}: {error}\nNVRTC / native log:\n{log.strip() or '(empty)'}", pytrace=False)
    ptx = [Path(p) for p in paths if str(p).endswith(".ptx")]
    if len(ptx) != 1 or not ptx[0].is_file():
        pytest.fail(f"Warp module {module_name}, sm_{arch}: expected one PTX file, got {paths}", pytrace=False)
    return ptx[0]


def expected_entries(module_name: str) -> dict[str, str]:
    """PTX entry point -> description, for every kernel of the module (every overload of a
    generic one). Valid after the module has been compiled (the names carry its hashes)."""
    entries = {}
    for key, kernel in wp.get_module(module_name).kernels.items():
        instances = kernel.overloads.values() if kernel.is_generic else [kernel]
        for k in instances:
            types = ", ".join(f"{a.label}: {getattr(a.type, '__name__', a.type)}" for a in k.adj.args)
            entries[f"{k.get_mangled_name()}_cuda_kernel_forward"] = f"{key}({types})"
    return entries


def _float_types_of_overload(generic, overload) -> frozenset:
    """The float types an overload binds at the generic kernel's generic parameters."""
    bound = set()
    for g, o in zip(generic.adj.args, overload.adj.args):
        if getattr(g.type, "dtype", g.type) is not Any:
            continue  # a concrete parameter (packed_info, an int flag, a float64 accumulator)
        t = getattr(o.type, "dtype", o.type)
        t = getattr(t, "_wp_scalar_type_", t)  # an array of vectors: their scalar type
        if t in (wp.float16, wp.float32, wp.float64):
            bound.add(t)
    return frozenset(bound)


def check_float_overloads(module_name: str) -> None:
    """House rule: every generic kernel declares its overloads at import, one binding its
    generic parameters to float32 and one to float64 (a generic kernel with no overload is
    skipped by ahead-of-time compilation and instantiated by inference at its first launch)."""
    problems = []
    for key, kernel in wp.get_module(module_name).kernels.items():
        if not kernel.is_generic:
            continue
        bound = {_float_types_of_overload(kernel, o) for o in kernel.overloads.values()}
        missing = [name for name, t in (("float32", wp.float32), ("float64", wp.float64)) if frozenset({t}) not in bound]
        if missing:
            problems.append(f"{key}: no overload binding its generic parameters to {' or '.join(missing)} "
                            f"(declared: {len(kernel.overloads)})")
    if problems:
        pytest.fail(f"Warp module {module_name}: " + "; ".join(problems), pytrace=False)


def _require_nvrtc(arch: int) -> None:
    supported = _supported_archs()
    if not supported:
        pytest.skip("Warp reports no NVRTC (wp.get_cuda_supported_archs() is empty): this Warp build cannot "
                    "compile CUDA code")
    if arch not in supported:
        pytest.skip(f"Warp's NVRTC does not target sm_{arch} (it supports {supported})")


def test_kernel_modules_are_found():
    # the five op families of today; a new kernels module is picked up by kernel_modules()
    assert {f"nerfkern.kernels.{m}" for m in ("render", "scan", "sampling", "losses", "encoding")} <= set(MODULES)
    assert "nerfkern.kernels.common" not in MODULES  # helpers only (@wp.func), no kernel


@pytest.mark.parametrize("arch", ARCHS, ids=lambda a: f"sm_{a}")
@pytest.mark.parametrize("module_name", MODULES)
def test_kernel_module_compiles_for_cuda(module_name, arch, tmp_path, monkeypatch):
    _require_nvrtc(arch)
    monkeypatch.setenv("TMPDIR", str(tmp_path))  # NVRTC's automatic precompiled headers go there
    ptx = compile_ptx(module_name, arch, tmp_path / "aot")
    entries = set(re.findall(r"\.entry\s+([A-Za-z_][A-Za-z0-9_]*)", ptx.read_text()))
    expected = expected_entries(module_name)
    missing = [f"{desc} [{name}]" for name, desc in expected.items() if name not in entries]
    assert not missing, f"{module_name}, sm_{arch}: kernels missing from the PTX: {missing}"
    assert expected, f"{module_name} has no kernel to compile"


@pytest.mark.parametrize("module_name", MODULES)
def test_kernels_declare_float32_and_float64_overloads(module_name):
    check_float_overloads(module_name)


# ------------------------------------------------------------- the checks above can fail


def _temp_module(tmp_path: Path, monkeypatch, source: str, name: str = "") -> ModuleType:
    """Import ``source`` as a fresh module (unique name, file under tmp_path)."""
    name = name or f"nerfkern_aot_probe_{uuid.uuid4().hex[:10]}"
    path = tmp_path / f"{name}.py"
    path.write_text(textwrap.dedent(source))
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, name, module)
    spec.loader.exec_module(module)
    return module


_BROKEN = """
    import warp as wp

    @wp.func_native("return x +* ;")  # not C++: only NVRTC sees this snippet
    def broken(x: float) -> float: ...

    @wp.kernel(enable_backward=False)
    def uses_broken_kernel(a: wp.array(dtype=float)):
        i = wp.tid()
        a[i] = broken(a[i])
"""


def test_a_kernel_nvrtc_rejects_fails_naming_module_arch_and_error(tmp_path, monkeypatch):
    _require_nvrtc(75)
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    module = _temp_module(tmp_path, monkeypatch, _BROKEN)
    with pytest.raises(pytest.fail.Exception) as failure:
        compile_ptx(module.__name__, 75, tmp_path / "aot")
    message = str(failure.value)
    assert module.__name__ in message and "sm_75" in message
    assert "expected an expression" in message  # NVRTC's own diagnostic, from its log
    assert all(p.is_relative_to(tmp_path) for p in tmp_path.rglob("*"))


_NO_FLOAT64 = """
    from typing import Any
    import warp as wp

    @wp.kernel(enable_backward=False)
    def scale_kernel(x: wp.array(dtype=Any), flag: int, out: wp.array(dtype=Any)):
        i = wp.tid()
        out[i] = x[i] * x.dtype(2.0)

    @wp.kernel(enable_backward=False)
    def never_instantiated_kernel(x: wp.array(dtype=Any)):
        i = wp.tid()
        x[i] = x[i]

    wp.overload(scale_kernel, {"x": wp.array(dtype=wp.float32), "out": wp.array(dtype=wp.float32)})
"""


def test_missing_overloads_fail_naming_the_kernel(tmp_path, monkeypatch):
    module = _temp_module(tmp_path, monkeypatch, _NO_FLOAT64)
    with pytest.raises(pytest.fail.Exception) as failure:
        check_float_overloads(module.__name__)
    message = str(failure.value)
    assert "scale_kernel: no overload binding its generic parameters to float64" in message
    assert "never_instantiated_kernel: no overload binding its generic parameters to float32 or float64" in message


def test_a_new_kernel_module_is_discovered(tmp_path, monkeypatch):
    package = f"nerfkern_aot_pkg_{uuid.uuid4().hex[:10]}"
    root = tmp_path / package
    (root / "sub").mkdir(parents=True)
    (root / "__init__.py").write_text("")
    (root / "helpers.py").write_text("import warp as wp\n\n@wp.func\ndef twice(x: float):\n    return 2.0 * x\n")
    (root / "sub" / "__init__.py").write_text("")
    (root / "sub" / "grid.py").write_text(textwrap.dedent(_BROKEN))
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        assert kernel_modules(importlib.import_module(package)) == [f"{package}.sub.grid"]
    finally:
        for name in [n for n in sys.modules if n == package or n.startswith(package + ".")]:
            del sys.modules[name]
