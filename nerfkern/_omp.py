"""The OpenMP wait policy of the process: passive (sleeping) idle threads unless told otherwise.

torch's CPU ops and nerfkern's chunked launches run on GNU OpenMP's thread team. After each
parallel region libgomp's idle threads spin-wait for the next one (by default about 300000
spins before they sleep, on the order of a millisecond). On a machine where other processes
want the cores, a spinning thread holds a core that the process's own main thread, or the
other work, needs: on 2 cores shared with other jobs the ``ngp`` training step ran 4-5x
slower at 2 torch threads than at 1 (docs/benchmarks.md). With ``OMP_WAIT_POLICY=PASSIVE``
idle threads sleep at once, and 2 threads no longer lose to one.

libgomp reads the policy from the environment once, when torch loads it, so it must be set
before ``import torch``. :func:`apply` (run by ``import nerfkern``) sets it where torch is
not imported yet, the environment names no policy or spin count of its own
(``OMP_WAIT_POLICY``, ``GOMP_SPINCOUNT``) and ``NERFKERN_OMP_PASSIVE`` is not off. Child
processes inherit it. A program that imports torch first keeps libgomp's default; it can set
``OMP_WAIT_POLICY=PASSIVE`` itself.
"""

from __future__ import annotations

import os
import sys
from typing import Mapping, Optional

#: The value :func:`apply` sets.
WAIT_POLICY = "PASSIVE"
#: Variables that mean the user chose the waiting behaviour (left as they are).
USER_SETTINGS = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")
_OFF = ("0", "false", "no", "off")


def wait_policy(environ: Mapping[str, str], torch_loaded: bool) -> Optional[str]:
    """The ``OMP_WAIT_POLICY`` to set in ``environ``, or None to leave it (module docstring)."""
    if torch_loaded or any(name in environ for name in USER_SETTINGS):
        return None
    if environ.get("NERFKERN_OMP_PASSIVE", "1").strip().lower() in _OFF:
        return None
    return WAIT_POLICY


def apply() -> Optional[str]:
    """Set ``OMP_WAIT_POLICY`` where :func:`wait_policy` says so; returns what was set."""
    value = wait_policy(os.environ, "torch" in sys.modules)
    if value is not None:
        os.environ["OMP_WAIT_POLICY"] = value
    return value
