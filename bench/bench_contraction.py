"""Benchmark cases for the scene contraction against its twin.

* ``contract`` forward+backward, 2^20 points (standard normal times 3: about half of them
  outside the unit ball), ``order=inf`` (nerfacto's) and ``order=2``; forward alone with
  ``order=inf``.

Bytes that must move (the bandwidth floor): 3 floats in and 3 out per point forward; forward
+ backward also reads the points and the cotangent again and writes the gradient.
"""

from __future__ import annotations

import math

import torch

import nerfkern
import nerfkern.reference as reference

from .common import backward_of, compile_variants, compiled, no_grad


def cases(quick: bool = False, device: str = "cpu") -> list:
    """The contraction cases (see the module docstring)."""
    n = 64 if quick else 2**20
    g = torch.Generator().manual_seed(3)
    x = (torch.randn(n, 3, generator=g) * 3.0).to(device).requires_grad_()
    size = f"{n} points"
    out = []
    for order, with_forward in ((math.inf, True), (2, False)):
        def op(x, order=order):
            return nerfkern.contract(x, order)

        def twin(x, order=order):
            return reference.contract(x, order)

        twin_c = compiled(twin)
        label = "inf" if order == math.inf else "2"
        if with_forward:
            fwd = {"warp": no_grad(op, x), "torch eager": no_grad(twin, x),
                   **compile_variants(twin_c, lambda f: no_grad(f, x), device)}
            out.append({"name": f"contract forward (order={label})", "size": size, "fns": fwd, "bytes": 4 * n * 6})
        fb = {"warp": backward_of(op, (x,)), "torch eager": backward_of(twin, (x,)),
              **compile_variants(twin_c, lambda f: backward_of(f, (x,)), device)}
        out.append({"name": f"contract forward+backward (order={label})", "size": size, "fns": fb,
                    "bytes": 4 * n * 15})
    return out
