"""The import hook behind ``nerfkern run``: a meta-path finder that makes a package name and
every one of its submodules resolve to one of nerfkern's fronts.

``import nerfacc.estimators.occ_grid`` under the hook gives the module object
``nerfkern.nerfacc.estimators.occ_grid`` itself (``sys.modules`` holds the same object under
both names), for any submodule, with no table of modules: the finder maps the name
``nerfacc.X.Y`` to ``nerfkern.nerfacc.X.Y`` and imports that. A name the front lacks raises
``ModuleNotFoundError`` saying so, never falls through to an installed original.

Child processes inherit the hook through two environment variables that :func:`child_env`
sets: ``PYTHONPATH`` gains the folder :data:`BOOTSTRAP_DIR` (its ``sitecustomize`` installs
the hook at interpreter start, then runs any other ``sitecustomize`` on the path) and
:data:`ENV_VAR` names the fronts. This module imports neither torch nor the fronts; a front
is imported when the program first imports its name.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import os
import sys
from typing import Dict, Iterable, List, Mapping, Optional, Sequence

__all__ = ["FRONTS", "FLAGS", "ENV_VAR", "BOOTSTRAP_DIR", "FrontFinder", "install", "uninstall", "installed_fronts",
           "parse_fronts", "child_env", "resolve_front_names", "register_modules"]

#: The fronts: an importable package or module name, and the nerfkern module it resolves to.
#: A new front is one more entry here (and, for its ``nerfkern run --FLAG``, in :data:`FLAGS`).
FRONTS: Dict[str, str] = {
    "nerfacc": "nerfkern.nerfacc",
    "tinycudann": "nerfkern.tcnn",
    "gsplat": "nerfkern.gsplat",
}
#: ``nerfkern run``'s flag for each front (``--nerfacc``, ``--tcnn``, ``--gsplat``); the flag's name is also
#: accepted wherever a front is named.
FLAGS: Dict[str, str] = {"nerfacc": "nerfacc", "tcnn": "tinycudann", "gsplat": "gsplat"}
#: The environment variable naming the fronts for child processes (comma-separated names).
ENV_VAR = "NERFKERN_RUN_FRONTS"
#: The folder put on a child's ``PYTHONPATH``: it holds the ``sitecustomize`` that installs the hook.
BOOTSTRAP_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_bootstrap")


def register_modules(name: str, front: str, modules: Mapping[str, object]) -> None:
    """A front's ``install()``: put ``modules`` (``name`` and its submodules' names -> nerfkern's
    module objects) into ``sys.modules``. Raises ``RuntimeError`` naming the module and its file
    when another ``name`` (the real package) is already imported: its modules and objects would
    otherwise mix with the front's."""
    foreign = sorted(n for n, mod in sys.modules.items()
                     if (n == name or n.startswith(name + ".")) and mod is not modules.get(n))
    if foreign:
        where = getattr(sys.modules[foreign[0]], "__file__", None) or "?"
        raise RuntimeError(f"{front}.install(): another {name} is already imported ({foreign[0]} from {where}); "
                           f"call install() before anything imports {name}, or use `import {front} as {name}` "
                           f"instead")
    sys.modules.update(modules)


def resolve_front_names(names: Iterable[str], what: str = "fronts") -> List[str]:
    """The package names of the fronts ``names`` (package names or flag names), in table order,
    without repeats. Raises ``ValueError`` naming ``what`` and the unknown name."""
    chosen = set()
    for name in names:
        if not isinstance(name, str):
            raise TypeError(f"{what}: expected front names (str), got {type(name).__name__}")
        key = name.strip()
        key = FLAGS.get(key, key)
        if key not in FRONTS:
            known = ", ".join(sorted(set(FRONTS) | set(FLAGS)))
            raise ValueError(f"{what}: unknown front {name!r} (known: {known})")
        chosen.add(key)
    return [name for name in FRONTS if name in chosen]


def parse_fronts(text: str) -> List[str]:
    """The fronts named by :data:`ENV_VAR`'s value (comma-separated; blanks ignored)."""
    return resolve_front_names([part for part in text.split(",") if part.strip()], what=ENV_VAR)


def _target(fullname: str, fronts: Mapping[str, str]) -> Optional[str]:
    head = fullname.partition(".")[0]
    target = fronts.get(head)
    return None if target is None else target + fullname[len(head):]


class _AliasLoader(importlib.abc.Loader):
    """Loads an alias by importing its target and handing back that very module object."""

    def __init__(self, target: str):
        self.target = target
        self._spec = None

    def create_module(self, spec):
        module = importlib.import_module(self.target)
        self._spec = module.__spec__  # the import system overwrites __spec__; exec_module puts it back
        return module

    def exec_module(self, module):
        if self._spec is not None:
            module.__spec__ = self._spec


class FrontFinder(importlib.abc.MetaPathFinder):
    """Resolves ``NAME`` and ``NAME.X.Y`` to ``FRONTS[NAME]`` and ``FRONTS[NAME].X.Y``."""

    def __init__(self, fronts: Mapping[str, str]):
        self.fronts = dict(fronts)

    def find_spec(self, fullname, path=None, target=None):
        name = _target(fullname, self.fronts)
        if name is None:
            return None
        try:
            found = importlib.util.find_spec(name)
        except ModuleNotFoundError:
            found = None
        if found is None:
            head = fullname.partition(".")[0]
            raise ModuleNotFoundError(f"No module named {fullname!r}: under nerfkern's import hook {head!r} is "
                                      f"{self.fronts[head]!r}, which has no module {name!r}", name=fullname)
        return importlib.util.spec_from_loader(fullname, _AliasLoader(name), origin=found.origin,
                                               is_package=found.submodule_search_locations is not None)

    def __repr__(self):
        return f"FrontFinder({self.fronts!r})"


def _finder() -> Optional[FrontFinder]:
    for finder in sys.meta_path:
        if isinstance(finder, FrontFinder):
            return finder
    return None


def installed_fronts() -> Dict[str, str]:
    """The fronts the hook of this interpreter resolves (empty when it is not installed)."""
    finder = _finder()
    return dict(finder.fronts) if finder is not None else {}


def _foreign(name: str, target: str) -> Optional[str]:
    """The first module imported under ``name`` (or a submodule) that is not the front's, if any."""
    for mod_name, module in list(sys.modules.items()):
        if mod_name != name and not mod_name.startswith(name + "."):
            continue
        mine = sys.modules.get(target + mod_name[len(name):])
        if mine is None or module is not mine:
            where = getattr(module, "__file__", None) or "?"
            return f"{mod_name} from {where}"
    return None


def install(fronts: Optional[Sequence[str]] = None) -> Dict[str, str]:
    """Install the hook in this interpreter for ``fronts`` (package or flag names; default:
    every front of :data:`FRONTS`), first on ``sys.meta_path``. Installing again adds fronts to
    the same finder. Returns the fronts now resolved.

    Raises ``RuntimeError`` when a front's name is already imported as something else (the
    real package): its modules and objects would otherwise mix with nerfkern's.
    """
    names = list(FRONTS) if fronts is None else resolve_front_names(fronts, what="fronts")
    for name in names:
        found = _foreign(name, FRONTS[name])
        if found is not None:
            raise RuntimeError(f"nerfkern's import hook: the real {name!r} is already imported ({found}); the hook "
                               f"must be installed before anything imports {name!r} (run the program with "
                               f"`nerfkern run -- PROGRAM`)")
    finder = _finder()
    if finder is None:
        finder = FrontFinder({})
        sys.meta_path.insert(0, finder)
    finder.fronts.update({name: FRONTS[name] for name in names})
    return dict(finder.fronts)


def uninstall() -> None:
    """Remove the hook from this interpreter (modules already imported through it stay)."""
    sys.meta_path[:] = [f for f in sys.meta_path if not isinstance(f, FrontFinder)]


def child_env(fronts: Sequence[str], env: Optional[Mapping[str, str]] = None) -> Dict[str, str]:
    """A copy of ``env`` (default: ``os.environ``) under which a new Python interpreter installs
    the hook for ``fronts``: :data:`BOOTSTRAP_DIR` first on ``PYTHONPATH`` (the user's entries
    kept after it) and :data:`ENV_VAR` naming the fronts."""
    names = resolve_front_names(fronts, what="fronts")
    out = dict(os.environ if env is None else env)
    parts = [p for p in out.get("PYTHONPATH", "").split(os.pathsep) if p and p != BOOTSTRAP_DIR]
    out["PYTHONPATH"] = os.pathsep.join([BOOTSTRAP_DIR, *parts])
    out[ENV_VAR] = ",".join(names)
    return out
