"""The one switch between nerfkern's Warp ops and their pure-torch twins.

``ops("warp")`` holds the ops of :mod:`nerfkern`, ``ops("torch")`` the same-named,
same-signature twins of :mod:`nerfkern.reference` (which import no Warp). The renderer takes
its ``volume_render``, ``sample_pdf``, ``merge_sorted`` and ``distortion_loss`` from here,
the MLP its ``positional_encoding`` and the Instant-NGP field (:mod:`nerfkern.nerf.ngp`) its
``hash_grid_encoding`` and ``spherical_harmonics_encoding``, so all always run on the same
backend.
"""

from __future__ import annotations

import importlib
from functools import lru_cache
from types import SimpleNamespace

from nerfkern._checks import check_choice

__all__ = ["BACKENDS", "OPS", "check_backend", "ops"]

#: Backend names: ``"warp"`` (:mod:`nerfkern`) and ``"torch"`` (:mod:`nerfkern.reference`).
BACKENDS = ("warp", "torch")
#: The ops the NeRF system uses.
OPS = ("volume_render", "sample_pdf", "merge_sorted", "distortion_loss", "positional_encoding", "hash_grid_encoding",
       "spherical_harmonics_encoding")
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
