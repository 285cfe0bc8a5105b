"""The one switch between nerfkern's Warp ops and their pure-torch twins.

``ops("warp")`` holds the ops (and the two estimator classes) of :mod:`nerfkern`,
``ops("torch")`` the same-named, same-signature twins of :mod:`nerfkern.reference` (which
import no Warp). Every part of the NeRF system that calls an op is a :class:`UsesOps` module
and calls it through its ``self.ops``; :func:`set_backend` walks a module tree and hands each
such part the namespace of one backend, so a model always runs on one backend, all of it.
"""

from __future__ import annotations

import importlib
from functools import lru_cache
from types import SimpleNamespace

from torch import nn

from nerfkern._checks import check_choice

__all__ = ["BACKENDS", "OPS", "UsesOps", "check_backend", "ops", "set_backend"]

#: Backend names: ``"warp"`` (:mod:`nerfkern`) and ``"torch"`` (:mod:`nerfkern.reference`).
BACKENDS = ("warp", "torch")
#: The ops and estimator classes the NeRF system uses.
OPS = ("volume_render", "sample_pdf", "merge_sorted", "distortion_loss", "positional_encoding", "hash_grid_encoding",
       "spherical_harmonics_encoding", "ray_aabb_intersect", "pdf_loss", "OccGridEstimator", "PropNetEstimator")
_MODULES = {"warp": "nerfkern", "torch": "nerfkern.reference"}


def check_backend(backend, name: str = "backend") -> str:
    """``backend`` if it is one of :data:`BACKENDS`; ``ValueError`` naming ``name`` otherwise."""
    return check_choice(name, backend, BACKENDS)


@lru_cache(maxsize=None)
def _ops(backend: str) -> SimpleNamespace:
    mod = importlib.import_module(_MODULES[backend])
    return SimpleNamespace(name=backend, **{op: getattr(mod, op) for op in OPS})


def ops(backend: str, *, name: str = "backend") -> SimpleNamespace:
    """The ops of ``backend`` (:data:`OPS` as attributes, plus ``name``)."""
    return _ops(check_backend(backend, name))


class UsesOps:
    """Mixin of the NeRF system's parts that call ops: they call them as ``self.ops.<op>``.

    A part sets ``self.ops = ops(backend)`` when it is made; :func:`set_backend` changes it
    later. A part that holds backend-bound state (an estimator object) overrides
    :meth:`backend_changed`."""

    ops: SimpleNamespace

    @property
    def backend(self) -> str:
        """The name of the backend this part runs on."""
        return self.ops.name

    def backend_changed(self) -> None:
        """Called by :func:`set_backend` after ``self.ops`` changed."""

    def set_backend(self, backend: str) -> None:
        """This part and every part inside it on ``backend``: :func:`set_backend`."""
        set_backend(self, backend)


def set_backend(module: nn.Module, backend: str) -> None:
    """Put every :class:`UsesOps` part of ``module`` (itself included) on ``backend``."""
    namespace = ops(backend)
    for m in module.modules():
        if isinstance(m, UsesOps):
            m.ops = namespace
            m.backend_changed()
