"""``nerfkern run``: run an unmodified program with nerfacc, tiny-cuda-nn and gsplat resolving
to nerfkern's fronts.

    nerfkern run [--nerfacc] [--tcnn] [--gsplat] [--front NAME] -- PROGRAM [ARGS...]
    python -m nerfkern.run [...] -- PROGRAM [ARGS...]

``PROGRAM`` is a console script on ``PATH`` (``ns-train``), a Python file (``train.py``), or
``-m MODULE``. Without a front option every front of :data:`nerfkern._hook.FRONTS` is on
(``nerfacc`` -> ``nerfkern.nerfacc``, ``tinycudann`` -> ``nerfkern.tcnn``, ``gsplat`` ->
``nerfkern.gsplat``); with any, only
those named. The program runs in a fresh interpreter (this process is replaced by it on POSIX)
whose ``sitecustomize``, from :data:`nerfkern._hook.BOOTSTRAP_DIR` put first on
``PYTHONPATH``, installs the import hook; child interpreters inherit it through the
environment. A ``.py`` file and ``-m`` run on this interpreter (``sys.executable``); a console
script runs on the interpreter of its own ``#!`` line, which must be able to import nerfkern.

This module imports no torch: ``--help`` and usage errors (exit status 2) are immediate.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from typing import List, Optional

from nerfkern._hook import ENV_VAR, FLAGS, FRONTS, child_env, resolve_front_names

__all__ = ["main", "build_parser", "command_for"]

USAGE = "%(prog)s [--nerfacc] [--tcnn] [--gsplat] [--front NAME] -- PROGRAM [ARGS...]"


def build_parser(prog: str = "nerfkern run") -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog, usage=USAGE,
        description="Run an unmodified program (a console script such as ns-train, a script.py, or -m module) with "
                    "the fronts' package names resolving to nerfkern: "
                    + ", ".join(f"{name} -> {target}" for name, target in FRONTS.items())
                    + ". The hook reaches the program's child Python processes (data-loader workers, multiprocessing "
                      "spawn) through PYTHONPATH and $" + ENV_VAR + ".",
        epilog="Without front options every front is on; with any, only those named.")
    for flag, name in FLAGS.items():
        parser.add_argument(f"--{flag}", dest="fronts", action="append_const", const=name,
                            help=f"resolve {name} to {FRONTS[name]}")
    parser.add_argument("--front", dest="fronts", action="append", metavar="NAME",
                        help="a front by name (" + ", ".join(FRONTS) + "); repeatable")
    return parser


def _split(argv: List[str]):
    """(options, program): the program starts after ``--``, at ``-m``, or at the first
    argument that is not an option."""
    if "--" in argv:
        i = argv.index("--")
        return argv[:i], argv[i + 1:]
    options = []
    it = iter(range(len(argv)))
    for i in it:
        arg = argv[i]
        if arg == "-m" or not arg.startswith("-"):
            return options, argv[i:]
        options.append(arg)
        if arg == "--front" and i + 1 < len(argv):  # its value
            options.append(argv[i + 1])
            next(it, None)
    return options, []


def _is_python_file(path: str) -> bool:
    return path.endswith((".py", ".pyw")) or (os.path.isfile(path) and not os.access(path, os.X_OK))


def command_for(program: List[str], parser: Optional[argparse.ArgumentParser] = None) -> List[str]:
    """The command line that runs ``program``: ``-m MODULE ...`` and ``FILE.py ...`` on this
    interpreter, anything else as found on ``PATH`` (or as given, if it is a path).
    ``parser.error`` (exit 2) when there is nothing to run."""
    parser = parser or build_parser()
    if not program:
        parser.error("no program given: nerfkern run [options] -- PROGRAM [ARGS...]")
    head = program[0]
    if head == "-m":
        if len(program) < 2 or not program[1] or program[1].startswith("-"):
            parser.error("-m needs a module name: nerfkern run -- -m MODULE [ARGS...]")
        return [sys.executable, *program]
    if head.startswith("-"):
        parser.error(f"program {head!r}: expected a console script, a .py file or -m MODULE")
    if os.sep in head or (os.altsep and os.altsep in head) or os.path.isfile(head):
        if not os.path.isfile(head):
            parser.error(f"program {head!r}: no such file")
        return [sys.executable, *program] if _is_python_file(head) else [os.path.abspath(head), *program[1:]]
    found = shutil.which(head)
    if found is None:
        parser.error(f"program {head!r}: not found on PATH (nor a file here)")
    return [found, *program[1:]]


def main(argv: Optional[List[str]] = None, prog: str = "nerfkern run") -> int:
    """Parse ``argv`` and run the program (on POSIX this process becomes it; elsewhere its
    exit status is returned)."""
    parser = build_parser(prog)
    argv = sys.argv[1:] if argv is None else list(argv)
    options, program = _split(argv)
    args = parser.parse_args(options)
    try:
        fronts = resolve_front_names(args.fronts or list(FRONTS), what="--front")
    except (TypeError, ValueError) as exc:
        parser.error(str(exc))
    command = command_for(program, parser)
    env = child_env(fronts)
    sys.stdout.flush()
    sys.stderr.flush()
    if os.name == "posix":
        try:
            os.execve(command[0], command, env)
        except OSError as exc:
            print(f"{prog}: error: cannot run {command[0]}: {exc}", file=sys.stderr)
            return 126
    return subprocess.call(command, env=env)  # pragma: no cover - not POSIX


if __name__ == "__main__":
    sys.exit(main(prog="python -m nerfkern.run"))
