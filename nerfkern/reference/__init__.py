"""Pure-torch twins of every public nerfkern op: same names, same signatures, same semantics.

Dtype-generic (float64 works), differentiable by torch autograd, and free of Warp: use them
to verify the kernels, or as a readable specification of what each op computes. The twin of
``nerfkern.<module>.<op>`` is ``nerfkern.reference.<module>.<op>`` (see :mod:`nerfkern._api`).
"""

import importlib

from nerfkern._api import OPS
from nerfkern._outputs import RenderOutput  # noqa: F401  (the result type of volume_render)

__all__ = list(OPS)

for _name, _home in OPS.items():
    globals()[_name] = getattr(importlib.import_module(f"nerfkern.reference.{_home}"), _name)
del _name, _home
