"""Installs nerfkern's import hook at interpreter start (this folder is first on ``PYTHONPATH``
under ``nerfkern run``), for the fronts named in ``NERFKERN_RUN_FRONTS``, then runs the
``sitecustomize`` this one shadows, if there is one further along ``sys.path``.

If the real package of a front was imported before this ran (a ``.pth`` file), or
``NERFKERN_RUN_FRONTS`` names an unknown front, the interpreter stops with a message and exit
status 2 rather than run with the two mixed. If this interpreter cannot import nerfkern (a
program that starts another environment's Python), it warns and goes on without the hook.
"""

import os
import sys


def _next_sitecustomize():
    """Run the ``sitecustomize`` found after this folder on ``sys.path`` (if any)."""
    import importlib.machinery
    import importlib.util

    here = os.path.dirname(os.path.abspath(__file__))
    rest = [p for p in sys.path if os.path.abspath(p or os.curdir) != here]
    spec = importlib.machinery.PathFinder.find_spec("sitecustomize", rest)
    if spec is None or spec.loader is None:
        return
    module = importlib.util.module_from_spec(spec)
    sys.modules["sitecustomize"] = module
    spec.loader.exec_module(module)


def _install():
    fronts = os.environ.get("NERFKERN_RUN_FRONTS", "")
    if not fronts.strip():
        return
    try:
        from nerfkern import _hook
    except ImportError as exc:
        sys.stderr.write(f"nerfkern run: warning: {sys.executable} cannot import nerfkern ({exc}); "
                         f"{fronts} not redirected in this process\n")
        return
    try:
        _hook.install(_hook.parse_fronts(fronts))
    except (RuntimeError, ValueError, TypeError) as exc:
        sys.stderr.write(f"nerfkern run: error: {exc}\n")
        sys.stderr.flush()
        os._exit(2)


_install()
_next_sitecustomize()
