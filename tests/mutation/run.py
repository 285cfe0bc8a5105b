#!/usr/bin/env python
"""Mutation run for nerfkern's Warp kernels (how to run it: tests/mutation/README.md).

Small mutations are put into ``kernels/*.py`` one at a time, only inside the bodies of
functions decorated with ``wp.kernel`` / ``wp.func`` (never the ``wp.overload``
declarations, docstrings or signatures), in a temporary copy of the repository laid out as
an installed package (``TMP/nerfkern/kernels/...``, ``TMP/tests/...``), and the tests of
the mutated module's op family (``FAMILY_TESTS`` below) are run against each mutant with
``pytest -x -q``. A mutant is killed when the tests fail, when its kernels do not build
(reported as "build"), when the test process crashes, e.g. an abort (reported as
"crash"), or when the tests run past the per-mutant timeout (reported as "timeout").
With ``--bounds``, a mutant that survives is run again with the kernels built in Warp's
debug mode (``--warp-debug``: every array index asserted), and one that then fails is
killed "bounds". Mutants listed in tests/mutation/equivalent.txt (shown to compute the
same results for all inputs) are reported apart and are not run unless ``--run-equivalent``.

The mutation score of a module is killed / (killed + survived).

Not collected by pytest (tests/conftest.py sets ``collect_ignore = ["mutation"]``).
"""

from __future__ import annotations

import argparse
import ast
import concurrent.futures
import dataclasses
import hashlib
import json
import os
import queue
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

try:
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python < 3.11
    tomllib = None

# ----------------------------------------------------------------------------- configuration

#: kernels module -> the test files of its op family (paths relative to the repository root;
#: pytest node ids work too). Edit this table when tests move. ``common`` (``ray_span`` and
#: the per-sample numerics) runs the families of its heaviest users; test_threads.py launches
#: kernels in chunks (``ray_offset > 0``), which no other test of a family may do.
_VALIDATION = "tests/test_validation.py"
_THREADS = "tests/test_threads.py"
FAMILY_TESTS: dict[str, list[str]] = {
    "render": ["tests/test_rendering.py", _VALIDATION, _THREADS],
    "scan": ["tests/test_scan.py", _VALIDATION, _THREADS],
    "pack": ["tests/test_scan.py", _VALIDATION],
    "checks": ["tests/test_sampling.py", "tests/test_losses.py", _VALIDATION],
    "sampling": ["tests/test_sampling.py"],
    "losses": ["tests/test_losses.py"],
    "encoding": ["tests/test_encoding.py", "tests/test_nerf_model.py"],
    "hashgrid": ["tests/test_hashgrid.py", "tests/test_tcnn.py"],
    "harmonics": ["tests/test_harmonics.py", "tests/test_tcnn.py"],
    "contraction": ["tests/test_contraction.py"],
    "splat_projection": ["tests/test_splat_binning.py", "tests/test_splat_projection.py", "tests/test_splat_render.py"],
    "splat_raster": ["tests/test_splat_raster.py", "tests/test_splat_render.py"],
    "grid": ["tests/test_grid.py", "tests/test_occ_grid.py"],
    "pdf": ["tests/test_pdf.py"],
    "common": ["tests/test_sampling.py", "tests/test_pdf.py", "tests/test_rendering.py", "tests/test_scan.py", _VALIDATION,
               _THREADS],
}

#: Extra pytest arguments for every run (``-x``: stop at the first failure).
PYTEST_ARGS = ["-x", "-q", "-p", "no:cacheprovider", "-p", "no:randomly", "--no-header", "-rfE"]

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
EQUIVALENT_FILE = os.path.join(REPO, "tests", "mutation", "equivalent.txt")

# ----------------------------------------------------------------------------- mutants


@dataclasses.dataclass
class Mutant:
    module: str  # "render"
    path: str  # "kernels/render.py"
    func: str  # enclosing kernel / func
    lineno: int  # first line changed
    kind: str  # binop, drop, cmp, bool, sign, not, const, call, range, index, branch
    edits: list  # [(start_byte, end_byte, new_bytes)], sorted, non-overlapping
    original: str  # the changed source line(s), stripped
    mutated: str
    key: str = ""
    index: int = 0  # position in the module's list (for --list / progress)

    def apply(self, src: bytes) -> bytes:
        out = src
        for start, end, new in sorted(self.edits, reverse=True):
            out = out[:start] + new + out[end:]
        return out

    @property
    def where(self) -> str:
        return f"{self.path}:{self.lineno}"

    def describe(self) -> str:
        return f"{self.where} [{self.func}] {self.kind}  key={self.key}\n      - {self.original}\n      + {self.mutated}"


_ATOMS = (ast.Name, ast.Constant, ast.Call, ast.Attribute, ast.Subscript)
_BINOP_SWAP = {ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult, ast.FloorDiv: ast.Mult,
               ast.Mod: ast.FloorDiv}
_OP_TEXT = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.FloorDiv: "//", ast.Mod: "%",
            ast.Lt: "<", ast.LtE: "<=", ast.Gt: ">", ast.GtE: ">=", ast.Eq: "==", ast.NotEq: "!=",
            ast.And: "and", ast.Or: "or"}
_CMP_SWAP = {ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Gt: ast.GtE, ast.GtE: ast.Gt, ast.Eq: ast.NotEq, ast.NotEq: ast.Eq}
_CALL_SWAP = {"min": "max", "max": "min", "floor": "ceil", "ceil": "floor"}


def _is_warp_decorator(dec: ast.expr) -> bool:
    node = dec.func if isinstance(dec, ast.Call) else dec
    return (isinstance(node, ast.Attribute) and node.attr in ("kernel", "func")
            and isinstance(node.value, ast.Name) and node.value.id == "wp")


class _Source:
    """A module's source as bytes, with (line, col) -> byte offset (ast offsets are UTF-8 bytes)."""

    def __init__(self, text: str):
        self.data = text.encode("utf-8")
        self.line_starts = [0]
        for i, ch in enumerate(self.data):
            if ch == 0x0A:
                self.line_starts.append(i + 1)

    def off(self, lineno: int, col: int) -> int:
        return self.line_starts[lineno - 1] + col

    def span(self, node: ast.AST) -> tuple[int, int]:
        return self.off(node.lineno, node.col_offset), self.off(node.end_lineno, node.end_col_offset)

    def text(self, node: ast.AST) -> str:
        s, e = self.span(node)
        return self.data[s:e].decode("utf-8")

    def line_of(self, offset: int) -> int:
        lo, hi = 0, len(self.line_starts)
        while lo + 1 < hi:
            mid = (lo + hi) // 2
            if self.line_starts[mid] <= offset:
                lo = mid
            else:
                hi = mid
        return lo + 1


def _paren(node: ast.AST, text: str) -> str:
    return text if isinstance(node, _ATOMS) else f"({text})"


def _gap_edit(src: _Source, left: ast.AST, right: ast.AST, old: str, new: str):
    """Replace the operator token ``old`` between two operands (only whitespace and parens beside it)."""
    s = src.off(left.end_lineno, left.end_col_offset)
    e = src.off(right.lineno, right.col_offset)
    gap = src.data[s:e].decode("utf-8")
    if gap.replace("(", "").replace(")", "").split() != [old]:
        return None
    i = gap.index(old)
    return (s + len(gap[:i].encode()), s + len(gap[:i].encode()) + len(old.encode()), new.encode())


def _mutations(src: _Source, node: ast.AST, parent: ast.AST | None):
    """Yield ``(kind, edits)`` for one AST node (``parent``: the node it hangs from)."""
    if isinstance(node, ast.If) and not isinstance(node.test, ast.Constant):
        s, e = src.span(node.test)
        for forced in (b"False", b"True"):  # a branch never / always taken
            yield "branch", [(s, e, forced)]
    elif isinstance(node, ast.BinOp) and type(node.op) in _BINOP_SWAP:
        op = type(node.op)
        edit = _gap_edit(src, node.left, node.right, _OP_TEXT[op], _OP_TEXT[_BINOP_SWAP[op]])
        if edit:
            yield "binop", [edit]
        s, e = src.span(node)
        drops = {ast.Add: ("left", "right"), ast.Sub: ("left",), ast.Mult: ("left", "right"), ast.Div: ("left",)}
        for side in drops.get(op, ()):
            kept = getattr(node, side)
            yield "drop", [(s, e, _paren(kept, src.text(kept)).encode())]
    elif isinstance(node, ast.AugAssign) and type(node.op) in (ast.Add, ast.Sub, ast.Mult, ast.Div):
        op = type(node.op)
        edit = _gap_edit(src, node.target, node.value, _OP_TEXT[op] + "=", _OP_TEXT[_BINOP_SWAP[op]] + "=")
        if edit:
            yield "binop", [edit]
        s, e = src.span(node)
        yield "drop", [(s, e, b"pass")]
    elif isinstance(node, ast.Compare):
        operands = [node.left] + node.comparators
        for k, op in enumerate(node.ops):
            if type(op) in _CMP_SWAP:
                edit = _gap_edit(src, operands[k], operands[k + 1], _OP_TEXT[type(op)], _OP_TEXT[_CMP_SWAP[type(op)]])
                if edit:
                    yield "cmp", [edit]
    elif isinstance(node, ast.BoolOp):
        new = "or" if isinstance(node.op, ast.And) else "and"
        edits = [_gap_edit(src, a, b, _OP_TEXT[type(node.op)], new) for a, b in zip(node.values, node.values[1:])]
        if all(edits):
            yield "bool", edits
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.Not)):
        s, e = src.span(node)
        yield ("sign" if isinstance(node.op, ast.USub) else "not"), [(s, e, _paren(node.operand, src.text(node.operand)).encode())]
    elif isinstance(node, ast.Constant) and type(node.value) in (int, float):
        s, e = src.span(node)
        if type(node.value) is int:
            for v in (node.value + 1, node.value - 1):
                if v == 0 and isinstance(parent, ast.BinOp) and parent.right is node and isinstance(parent.op, (ast.Add, ast.Sub)):
                    continue  # ``x - 0``: the same as the dropped term ``x``
                if v < 0 and isinstance(parent, ast.Subscript) and isinstance(parent.value, ast.Attribute) and parent.value.attr == "shape":
                    continue  # ``a.shape[-1]`` is ``a.shape[0]`` for a 1-d array
                yield "const", [(s, e, str(v).encode())]
        else:
            v = 2.0 * node.value if node.value != 0.0 else 1.0
            yield "const", [(s, e, repr(v).encode())]
    elif isinstance(node, ast.Call):
        f = node.func
        if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) and f.value.id == "wp":
            if f.attr in _CALL_SWAP:
                s, e = src.span(f)
                yield "call", [(s, e, f"wp.{_CALL_SWAP[f.attr]}".encode())]
            if f.attr == "where" and len(node.args) == 3 and not node.keywords:
                a, b = node.args[1], node.args[2]
                yield "call", [(*src.span(a), src.text(b).encode()), (*src.span(b), src.text(a).encode())]
        if isinstance(f, ast.Name) and f.id == "range" and 1 <= len(node.args) <= 2 and not node.keywords:
            for arg in node.args:
                s, e = src.span(arg)
                text = _paren(arg, src.text(arg)) if not isinstance(arg, (ast.BinOp,)) else src.text(arg)
                for d in ("+ 1", "- 1"):
                    yield "range", [(s, e, f"{text} {d}".encode())]
    elif isinstance(node, ast.Subscript):
        elts = node.slice.elts if isinstance(node.slice, ast.Tuple) else [node.slice]
        for el in elts:
            if isinstance(el, (ast.Constant, ast.Slice)) or (isinstance(el, ast.UnaryOp) and isinstance(el.operand, ast.Constant)):
                continue  # constant indices get the integer off-by-one above
            s, e = src.span(el)
            text = src.text(el) if isinstance(el, (ast.BinOp,) + _ATOMS) else f"({src.text(el)})"
            for d in ("+ 1", "- 1"):
                yield "index", [(s, e, f"{text} {d}".encode())]


def _walk_body(func: ast.FunctionDef):
    body = func.body
    if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str):
        body = body[1:]  # docstring
    for stmt in body:
        parents = {}
        for node in ast.walk(stmt):
            for child in ast.iter_child_nodes(node):
                parents[child] = node
        for node in ast.walk(stmt):
            yield node, parents.get(node)


def _key(path: str, func: str, original: str, mutated: str, occurrence: int) -> str:
    h = hashlib.sha1(f"{path}|{func}|{original}|{mutated}|{occurrence}".encode()).hexdigest()
    return h[:10]


def generate(repo: str, module: str) -> list[Mutant]:
    """Every mutant of ``kernels/<module>.py``, in source order, deduplicated."""
    path = f"kernels/{module}.py"
    text = open(os.path.join(repo, path), encoding="utf-8").read()
    src = _Source(text)
    tree = ast.parse(text)
    base_dump = ast.dump(tree)
    out: list[Mutant] = []
    seen_sources: set[bytes] = set()
    for fn in tree.body:
        if not (isinstance(fn, ast.FunctionDef) and any(_is_warp_decorator(d) for d in fn.decorator_list)):
            continue
        for node, parent in _walk_body(fn):
            for kind, edits in _mutations(src, node, parent):
                if not edits or any(e is None for e in edits):
                    continue
                edits = sorted(edits)
                m = Mutant(module, path, fn.name, 0, kind, edits, "", "")
                new = m.apply(src.data)
                if new in seen_sources:
                    continue
                try:
                    new_tree = ast.parse(new)
                except SyntaxError:
                    continue
                if ast.dump(new_tree) == base_dump:
                    continue
                seen_sources.add(new)
                first, last = edits[0][0], edits[-1][1]
                l0, l1 = src.line_of(first), src.line_of(max(first, last - 1))
                a = src.line_starts[l0 - 1]
                b = src.line_starts[l1] - 1 if l1 < len(src.line_starts) else len(src.data)
                delta = len(new) - len(src.data)
                m.lineno = l0
                m.original = " ".join(src.data[a:b].decode().split())
                m.mutated = " ".join(new[a:b + delta].decode().split())
                out.append(m)
    out.sort(key=lambda m: m.edits[0][0])  # source order (stable: ties keep the operator order)
    occurrences: dict[tuple, int] = {}
    for i, m in enumerate(out):
        ident = (path, m.func, m.original, m.mutated)
        occurrences[ident] = occurrences.get(ident, 0) + 1
        m.key = _key(*ident, occurrences[ident])
        m.index = i
    return out


def kernel_modules(repo: str) -> list[str]:
    names = sorted(f[:-3] for f in os.listdir(os.path.join(repo, "kernels")) if f.endswith(".py") and f != "__init__.py")
    return names


def load_equivalent(path: str) -> dict[str, str]:
    """``key -> rest of line`` from equivalent.txt (``# comments`` and blank lines skipped)."""
    out = {}
    if not os.path.exists(path):
        return out
    for line in open(path, encoding="utf-8"):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        key, _, rest = line.partition(" ")
        out[key] = rest.strip()
    return out


# ----------------------------------------------------------------------------- workspaces


def _package_dirs(repo: str) -> dict[str, str]:
    """``import name -> folder`` from pyproject's [tool.setuptools.package-dir] (e.g. nerfkern.kernels -> kernels)."""
    mapping = {"nerfkern.kernels": "kernels"}
    if tomllib is not None:
        with open(os.path.join(repo, "pyproject.toml"), "rb") as f:
            cfg = tomllib.load(f)
        mapping.update(cfg.get("tool", {}).get("setuptools", {}).get("package-dir", {}))
    return {k: v for k, v in mapping.items() if k and v}


_IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", ".hypothesis", ".pytest_cache")


class Workspace:
    """``ROOT/nerfkern`` (with ``kernels`` and any other package-dir folder inside it),
    ``ROOT/tests``, ``ROOT/bench``, ``ROOT/pyproject.toml``; its own Warp kernel cache."""

    def __init__(self, repo: str, base: str, n: int):
        self.repo = repo
        self.root = os.path.join(base, f"ws{n}")
        self.cache = os.path.join(base, f"warp-cache{n}")
        os.makedirs(self.root)
        shutil.copytree(os.path.join(repo, "nerfkern"), os.path.join(self.root, "nerfkern"), ignore=_IGNORE)
        for name, folder in _package_dirs(repo).items():
            parts = name.split(".")
            if parts[0] != "nerfkern" or len(parts) < 2:
                continue
            dst = os.path.join(self.root, *parts)
            if os.path.exists(dst):
                shutil.rmtree(dst)
            shutil.copytree(os.path.join(repo, folder), dst, ignore=_IGNORE)
        for folder in ("tests", "bench"):
            if os.path.isdir(os.path.join(repo, folder)):
                shutil.copytree(os.path.join(repo, folder), os.path.join(self.root, folder), ignore=_IGNORE)
        for f in ("pyproject.toml", "README.md"):
            if os.path.exists(os.path.join(repo, f)):
                shutil.copy(os.path.join(repo, f), self.root)

    def kernel_file(self, module: str) -> str:
        return os.path.join(self.root, "nerfkern", "kernels", f"{module}.py")

    def env(self, debug: bool) -> dict:
        env = dict(os.environ)
        env["PYTHONPATH"] = self.root
        env["WARP_CACHE_PATH"] = self.cache
        env["PYTHONDONTWRITEBYTECODE"] = "1"
        env.pop("NERFKERN_WARP_DEBUG", None)
        if debug:
            env["NERFKERN_WARP_DEBUG"] = "1"
        return env


_LIVE: set = set()  # running child processes (each leads its own process group)
_LIVE_LOCK = threading.Lock()


def _kill(proc) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def _kill_all() -> None:
    with _LIVE_LOCK:
        for proc in list(_LIVE):
            _kill(proc)


def _run(cmd, cwd, env, timeout):
    """``(returncode or None on timeout, output, seconds)``; the whole process group is killed on timeout."""
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    with _LIVE_LOCK:
        _LIVE.add(proc)
    try:
        out, _ = proc.communicate(timeout=timeout)
        return proc.returncode, out.decode("utf-8", "replace"), time.monotonic() - t0
    except subprocess.TimeoutExpired:
        _kill(proc)
        out, _ = proc.communicate()
        return None, out.decode("utf-8", "replace"), time.monotonic() - t0
    finally:
        with _LIVE_LOCK:
            _LIVE.discard(proc)


_BUILD = r"""
import importlib, os, sys
import nerfkern.kernels as K
root = os.path.realpath(sys.argv[1])
assert os.path.realpath(K.__file__).startswith(root + os.sep), ("imported kernels from", K.__file__, "not", root)
mod = importlib.import_module("nerfkern.kernels." + sys.argv[2])
assert os.path.realpath(mod.__file__) == os.path.realpath(sys.argv[3]), (mod.__file__, sys.argv[3])
if len(sys.argv) > 4:  # the mutated line must be in the imported source
    import inspect
    assert sys.argv[4] in " ".join(inspect.getsource(mod).split()), "mutated source not imported"
import pkgutil
for info in pkgutil.iter_modules(K.__path__):  # register every kernels module, then build them all
    importlib.import_module("nerfkern.kernels." + info.name)
import warp as wp
if os.environ.get("NERFKERN_WARP_DEBUG") == "1":
    assert wp.config.mode == "debug", wp.config.mode
wp.load_module("nerfkern.kernels", device="cpu", recursive=True)
print("BUILD-OK")
"""


class Runner:
    def __init__(self, args, repo: str):
        self.args = args
        self.repo = repo
        self.python = sys.executable
        self.base = tempfile.mkdtemp(prefix="nerfkern-mutation-")
        self.pool: queue.Queue = queue.Queue()
        self.workspaces = [Workspace(repo, self.base, n) for n in range(max(1, args.jobs))]
        for ws in self.workspaces:
            self.pool.put(ws)
        self.timeouts: dict[str, float] = {}
        self.verified = False
        self.stopping = False
        self.lock = threading.Lock()

    def close(self):
        if self.args.keep:
            print(f"kept {self.base}")
        else:
            shutil.rmtree(self.base, ignore_errors=True)

    def build(self, ws: Workspace, module: str, debug: bool, must_contain: str | None):
        if self.stopping:
            raise RuntimeError("stopped")
        cmd = [self.python, "-c", _BUILD, ws.root, module, ws.kernel_file(module)]
        if must_contain:
            cmd.append(must_contain)
        return _run(cmd, ws.root, ws.env(debug), timeout=max(300.0, self.args.timeout or 0))

    def pytest(self, ws: Workspace, module: str, debug: bool, timeout: float | None):
        if self.stopping:
            raise RuntimeError("stopped")
        shutil.rmtree(os.path.join(ws.root, ".hypothesis"), ignore_errors=True)
        cmd = [self.python, "-m", "pytest", *PYTEST_ARGS, f"--hypothesis-seed={self.args.hypothesis_seed}",
               *FAMILY_TESTS[module]]
        if self.args.profile:
            cmd.append(f"--hypothesis-profile={self.args.profile}")
        if debug:
            cmd.append("--warp-debug")
        return _run(cmd, ws.root, ws.env(debug), timeout)

    def baseline(self, modules: list[str]):
        """Run every family's tests on the unmutated copy: they must pass; sets the timeouts."""
        ws = self.pool.get()
        try:
            for module in modules:
                for debug in ((False, True) if self.args.bounds else (False,)):
                    rc, out, _ = self.build(ws, module, debug, None)
                    if rc != 0:
                        sys.exit(f"unmutated kernels do not build:\n{out}")
                    rc, out, secs = self.pytest(ws, module, debug, None)
                    tag = " (bounds-checked)" if debug else ""
                    print(f"baseline {module}{tag}: {' '.join(FAMILY_TESTS[module])}: rc={rc} in {secs:.1f} s", flush=True)
                    if rc != 0:
                        sys.exit(f"the unmutated tests of {module}{tag} fail: fix them first\n{out[-4000:]}")
                    key = f"{module}/debug" if debug else module
                    self.timeouts[key] = self.args.timeout or (3.0 * secs + 60.0)
        finally:
            self.pool.put(ws)

    def timeout_for(self, module: str, debug: bool) -> float:
        key = f"{module}/debug" if debug else module
        return self.timeouts.get(key) or self.args.timeout or 600.0

    def run_mutant(self, m: Mutant) -> dict:
        ws = self.pool.get()
        path = ws.kernel_file(m.module)
        original = open(path, "rb").read()
        try:
            open(path, "wb").write(m.apply(original))
            with self.lock:
                check = None if self.verified else m.mutated
                self.verified = True
            result = {"key": m.key, "module": m.module, "where": m.where, "func": m.func, "kind": m.kind,
                      "original": m.original, "mutated": m.mutated}
            t0 = time.monotonic()
            for debug in ((False, True) if self.args.bounds else (False,)):
                rc, out, _ = self.build(ws, m.module, debug, check)
                check = None
                if rc is None or rc != 0 or "BUILD-OK" not in out:
                    if "AssertionError" in out and ("imported kernels from" in out or "mutated source" in out):
                        raise SystemExit(f"workspace check failed: the mutant is not what gets imported\n{out}")
                    result.update(status="killed", how="build" if not debug else "bounds-build", detail=_tail(out))
                    break
                rc, out, secs = self.pytest(ws, m.module, debug, self.timeout_for(m.module, debug))
                if rc == 0:
                    result.update(status="survived", how="", detail="")
                    continue  # bounds-checked next, if asked
                if debug:
                    how = "bounds" if rc is not None else "bounds-timeout"
                elif rc is None:
                    how = "timeout"
                elif rc == 1:
                    how = "tests"
                else:
                    how = "crash"
                result.update(status="killed", how=how, rc=rc, detail=_tail(out))
                break
            result["seconds"] = round(time.monotonic() - t0, 1)
            return result
        finally:
            open(path, "wb").write(original)
            self.pool.put(ws)


def _tail(out: str, n: int = 4) -> str:
    """What killed a mutant: pytest's FAILED/ERROR lines, or the fatal signal and the test it hit
    (faulthandler's stack), or the last lines of the output."""
    lines = [line.rstrip() for line in out.splitlines() if line.strip()]
    failed = [line for line in lines if line.startswith(("FAILED ", "ERROR "))]
    if failed:
        return "\n".join(failed[:2])
    fatal = [line[line.index("Fatal Python error"):] for line in lines if "Fatal Python error" in line]
    if fatal:
        frames = [line.strip() for line in lines if line.strip().startswith("File ") and "/tests/test_" in line]
        return "\n".join(fatal[:1] + frames[:1])
    return "\n".join(line for line in lines[-n:] if not line.startswith("Extension modules"))


# ----------------------------------------------------------------------------- main


def _select(mutants: dict[str, list[Mutant]], args) -> list[Mutant]:
    chosen = []
    for module, ms in mutants.items():
        if args.only:
            ms = [m for m in ms if m.key in args.only]
        if args.sample is not None and len(ms) > args.sample:
            rng = random.Random(f"{args.seed}:{module}")
            ms = sorted(rng.sample(ms, args.sample), key=lambda m: m.index)
        chosen.extend(ms)
    if args.max is not None:
        chosen = chosen[: args.max]
    return chosen


def report(results: list[dict], equivalents: dict[str, str], skipped_equivalent: list[Mutant], modules: list[str]):
    hows = ["tests", "build", "crash", "timeout", "bounds"]
    print("\n== mutation score per module (killed / (killed + survived)); killed by: " + ", ".join(hows))
    header = f"{'module':<10} {'run':>5} {'killed':>7} " + " ".join(f"{h:>7}" for h in hows) + f" {'equiv':>6} {'survived':>8} {'score':>7}"
    print(header)
    tot = {"run": 0, "killed": 0, "survived": 0, "equiv": 0, **{h: 0 for h in hows}}
    for module in modules + ["ALL"]:
        rs = results if module == "ALL" else [r for r in results if r["module"] == module]
        eq = len(skipped_equivalent) if module == "ALL" else sum(1 for m in skipped_equivalent if m.module == module)
        eq += sum(1 for r in rs if r["status"] == "survived" and r["key"] in equivalents)
        killed = [r for r in rs if r["status"] == "killed"]
        survived = [r for r in rs if r["status"] == "survived" and r["key"] not in equivalents]
        by = {h: sum(1 for r in killed if r["how"].split("-")[0] == h) for h in hows}
        n = len(killed) + len(survived)
        score = f"{100.0 * len(killed) / n:6.1f}%" if n else "    -  "
        if not rs and not eq:
            continue
        print(f"{module:<10} {len(rs):>5} {len(killed):>7} " + " ".join(f"{by[h]:>7}" for h in hows)
              + f" {eq:>6} {len(survived):>8} {score:>7}")
    survivors = [r for r in results if r["status"] == "survived" and r["key"] not in equivalents]
    print(f"\n== survivors ({len(survivors)}); to list one as equivalent add '<key> <reason>' to tests/mutation/equivalent.txt")
    for r in survivors:
        print(f"SURVIVED {r['where']} [{r['func']}] {r['kind']}  key={r['key']}\n      - {r['original']}\n      + {r['mutated']}")
    eq_run = [r for r in results if r["key"] in equivalents]
    if skipped_equivalent or eq_run:
        print(f"\n== listed as equivalent ({len(skipped_equivalent) + len(eq_run)})")
        for m in skipped_equivalent:
            print(f"EQUIVALENT (not run) {m.where} [{m.func}] key={m.key}: {equivalents[m.key]}")
        for r in eq_run:
            tag = "EQUIVALENT (survived)" if r["status"] == "survived" else f"LISTED AS EQUIVALENT BUT KILLED ({r['how']})"
            print(f"{tag} {r['where']} [{r['func']}] key={r['key']}: {equivalents[r['key']]}")
    odd = [r for r in results if r["status"] == "killed" and r["how"] in ("crash", "timeout", "bounds-timeout")]
    if odd:
        print(f"\n== killed by a crash or a timeout ({len(odd)})")
        for r in odd:
            print(f"{r['how'].upper()} {r['where']} [{r['func']}] key={r['key']} rc={r.get('rc')}\n      + {r['mutated']}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--module", action="append", help="kernels module(s) to mutate (repeat or comma-separate; default all)")
    p.add_argument("--list", action="store_true", help="only list the mutants")
    p.add_argument("--jobs", type=int, default=1, help="mutants run in parallel (each in its own copy); default 1")
    p.add_argument("--max", type=int, help="run at most N mutants (after --sample)")
    p.add_argument("--sample", type=int, help="run a random subset of K mutants per module (see --seed)")
    p.add_argument("--seed", default="0", help="seed of --sample (default 0: the same subset every time)")
    p.add_argument("--only", action="append", help="run only the mutant(s) with these keys (repeat or comma-separate)")
    p.add_argument("--timeout", type=float, help="per-mutant pytest timeout in seconds (default: 3 x baseline + 60)")
    p.add_argument("--bounds", action="store_true", help="run survivors again with the kernels bounds-checked (--warp-debug)")
    p.add_argument("--run-equivalent", action="store_true", help="also run the mutants listed in equivalent.txt")
    p.add_argument("--no-baseline", action="store_true", help="skip the unmutated run (then --timeout, default 600)")
    p.add_argument("--hypothesis-seed", default="0", help="pytest --hypothesis-seed for every run (default 0)")
    p.add_argument("--profile", help="hypothesis profile (tests/conftest.py: ci, thorough)")
    p.add_argument("--json", help="write every result to this JSON file")
    p.add_argument("--keep", action="store_true", help="keep the temporary copies")
    args = p.parse_args(argv)
    split = lambda xs: [y for x in (xs or []) for y in x.split(",") if y]  # noqa: E731
    args.only = set(split(args.only)) or None

    modules = kernel_modules(REPO)
    if args.module:
        wanted = split(args.module)
        unknown = [m for m in wanted if m not in modules]
        if unknown:
            p.error(f"unknown module(s) {unknown}; kernels modules: {modules}")
        modules = [m for m in modules if m in wanted]
    missing = [m for m in modules if m not in FAMILY_TESTS]
    if missing and not args.list:
        p.error(f"no FAMILY_TESTS entry for {missing}: add one at the top of {__file__}")
    mutants = {m: generate(REPO, m) for m in modules}
    equivalents = load_equivalent(EQUIVALENT_FILE)
    chosen = _select(mutants, args)

    if args.list:
        for m in chosen:
            tag = "  (listed as equivalent)" if m.key in equivalents else ""
            print(f"{m.module}#{m.index:03d} {m.describe()}{tag}")
        counts = ", ".join(f"{k} {len(v)}" for k, v in mutants.items())
        print(f"\n{len(chosen)} mutants listed (generated per module: {counts})")
        return 0

    skipped_equivalent = [] if args.run_equivalent else [m for m in chosen if m.key in equivalents]
    todo = [m for m in chosen if args.run_equivalent or m.key not in equivalents]
    known = {m.key for ms in mutants.values() for m in ms}
    stale = [k for k in equivalents if k not in known]
    if stale and not args.module:
        print(f"warning: equivalent.txt keys matching no mutant (code changed?): {', '.join(stale)}")
    print(f"{len(todo)} mutants to run ({len(skipped_equivalent)} listed as equivalent not run) "
          f"over {', '.join(sorted({m.module for m in chosen}, key=modules.index))}; jobs={args.jobs}", flush=True)

    runner = Runner(args, REPO)
    results: list[dict] = []
    t_start = time.monotonic()
    try:
        used = sorted({m.module for m in todo}, key=modules.index)
        if not args.no_baseline:
            runner.baseline(used)
        ex = concurrent.futures.ThreadPoolExecutor(max_workers=max(1, args.jobs))
        try:
            futures = {ex.submit(runner.run_mutant, m): m for m in todo}
            for n, fut in enumerate(concurrent.futures.as_completed(futures), 1):
                r = fut.result()
                results.append(r)
                how = f" ({r['how']})" if r["how"] else ""
                print(f"[{n}/{len(todo)}] {r['where']} {r['kind']} {r['key']}: {r['status'].upper()}{how} "
                      f"{r['seconds']:.1f} s", flush=True)
        finally:
            ex.shutdown(wait=False, cancel_futures=True)
    except KeyboardInterrupt:
        print("interrupted: reporting what ran", flush=True)
    finally:
        runner.stopping = True
        _kill_all()
        time.sleep(0.5)
        runner.close()
    order = {m.key: i for i, m in enumerate(chosen)}
    results.sort(key=lambda r: order[r["key"]])
    report(results, equivalents, skipped_equivalent, modules)
    print(f"\n{len(results)} mutants in {time.monotonic() - t_start:.0f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"results": results, "timeouts": runner.timeouts}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
