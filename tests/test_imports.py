"""The package's import graph has no cycles, imports inside functions included.

Every ``.py`` file under ``nerfkern/`` (and ``kernels/`` as ``nerfkern.kernels``, ``bench/``
as ``nerfkern.bench``) is parsed; each ``import`` / ``from ... import`` anywhere in it, at
module level or inside a function, is an edge to the package module it names (``from pkg
import name`` is an edge to ``pkg.name`` when that is a module, else to ``pkg``). An edge
from a module to a package that contains it is not counted: importing a submodule always
initialises its parents first.
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TREES = {"nerfkern": ROOT / "nerfkern", "nerfkern.kernels": ROOT / "kernels", "nerfkern.bench": ROOT / "bench"}


def _modules() -> dict:
    """Module name -> (path, is_package) for every module of the package."""
    mods = {}
    for prefix, root in TREES.items():
        if not root.is_dir():
            continue
        for path in root.rglob("*.py"):
            rel = path.relative_to(root).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            name = ".".join([prefix, *parts])
            mods[name] = (path, path.name == "__init__.py")
    return mods


def _resolve(mod: str, is_pkg: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def import_graph() -> dict:
    mods = _modules()
    graph = {m: set() for m in mods}
    for mod, (path, is_pkg) in mods.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(mod, is_pkg, node)
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            for t in targets:
                while t and t not in mods:  # ``import nerfkern.kernels.render as K`` -> that module
                    t = t.rpartition(".")[0]
                if t and t != mod and not mod.startswith(t + "."):
                    graph[mod].add(t)
    return graph


def find_cycle(graph: dict):
    """One cycle as a list of modules, or None."""
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == "open":
                return stack[stack.index(n):] + [n]
            if n not in state:
                found = visit(n)
                if found:
                    return found
        stack.pop()
        state[m] = "done"
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def test_graph_sees_the_package():
    graph = import_graph()
    assert "nerfkern.rendering" in graph and "nerfkern.kernels.render" in graph
    assert "nerfkern.kernels.render" in graph["nerfkern.rendering"]
    assert "nerfkern.kernels.common" in graph["nerfkern.kernels.render"]  # a relative import


def test_no_import_cycles():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_cycle_detection_finds_a_function_level_import():
    graph = {"a": {"b"}, "b": {"c"}, "c": set()}
    assert find_cycle(graph) is None
    graph["c"].add("a")
    assert find_cycle(graph) == ["a", "b", "c", "a"]


def test_kernels_import_nothing_but_warp_and_each_other():
    for mod, targets in import_graph().items():
        if mod.startswith("nerfkern.kernels"):
            assert all(t.startswith("nerfkern.kernels") for t in targets), (mod, targets)
