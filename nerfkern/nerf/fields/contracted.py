"""The scene contraction as the hash-grid fields use it: the box mapped onto ``[-1, 1]^3``,
contracted (:func:`nerfkern.contract`: all space into the radius-2 cube or ball), and mapped
onto the grid's ``[0, 1]^3``."""

from __future__ import annotations

from typing import Callable

from torch import Tensor

__all__ = ["CONTRACTIONS", "contract_of", "contracted_unit"]

#: ``contraction`` choices: the norm of :func:`nerfkern.contract`, or None (no contraction).
CONTRACTIONS = (None, "inf", "l2")
_ORDERS = {"inf": float("inf"), "l2": 2}


def contract_of(backend: str) -> Callable:
    """:func:`nerfkern.contract` of ``backend`` (``"torch"``: its pure-torch twin)."""
    if backend == "torch":
        from nerfkern.reference.contraction import contract
    else:
        from nerfkern.contraction import contract
    return contract


def contracted_unit(contract: Callable, v: Tensor, contraction: str) -> Tensor:
    """Points ``v [..., 3]`` (the box as ``[-1, 1]^3``) contracted onto ``[0, 1]^3``."""
    return (contract(v, _ORDERS[contraction]) + 2.0) * 0.25
