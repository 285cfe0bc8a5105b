"""nerfkern: numerically verified NeRF volume-rendering kernels.

The ops are NVIDIA Warp kernels (the same source runs on the CPU and on CUDA) wrapped as
``torch.library`` custom ops with hand-written backward kernels, so they work with
autograd and ``torch.compile``. Every op has a pure-torch twin of the same name and
signature in :mod:`nerfkern.reference`, which imports neither Warp nor the kernels.

Attributes load on first use, so ``import nerfkern.reference`` stays free of Warp.
Imported before torch, nerfkern sets ``OMP_WAIT_POLICY=PASSIVE`` (see :mod:`nerfkern._omp`).
"""

import importlib

from nerfkern import _omp

_omp.apply()  # before anything imports torch: libgomp reads it when torch loads it

from nerfkern._api import EXTRAS, OPS

__version__ = "0.1.0"

#: Public ops (see :mod:`nerfkern._api`); each has a twin in :mod:`nerfkern.reference`.
__all__ = list(OPS)

_HOME = {**OPS, **EXTRAS}


def __getattr__(name: str):
    home = _HOME.get(name)
    if home is None:
        raise AttributeError(f"module 'nerfkern' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"nerfkern.{home}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_HOME))
