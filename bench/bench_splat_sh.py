"""Benchmark cases of the spherical-harmonics colours (gsplat's ``spherical_harmonics``)
against the twin.

* ``spherical_harmonics`` degree 3 (16 coefficients), forward+backward (random cotangents on
  the colours; gradients to the directions and the coefficients), at the splat preset's sizes
  (3000 Gaussians at its start, about 20k at its end) and at 100k and 1M; the fused kernel at
  the default thread count and at one thread, the twin eager and under ``torch.compile`` (at
  100k and above on the CPU only at one thread, where its code is fastest; at two threads on a
  shared machine a call took up to minutes).

Bytes that must move (the bandwidth floor): per point the direction and 16 x 3 coefficients
read by the forward and again by the backward, 3 colours written, 3 cotangents read, 51
gradients written.
"""

from __future__ import annotations

import torch

import nerfkern
import nerfkern.reference as reference

from .common import backward_of, compile_variants, compiled, with_threads

#: the preset's start and end, then large clouds
SIZES = (3000, 20_000, 100_000, 1_000_000)


def cases(quick: bool = False, device: str = "cpu") -> list:
    """The spherical-harmonics cases (see the module docstring)."""
    out = []

    def sh(fn):
        return lambda d, c: fn(3, d, c)

    sh_c = compiled(sh(reference.spherical_harmonics))
    for n in ((64,) if quick else SIZES):
        g = torch.Generator().manual_seed(6)
        dirs = torch.randn(n, 3, generator=g).to(device).requires_grad_()
        coeffs = torch.randn(n, 16, 3, generator=g).to(device).requires_grad_()
        op = backward_of(sh(nerfkern.spherical_harmonics), (dirs, coeffs))
        fns = {"warp": op}
        if torch.device(device).type == "cpu":
            fns["warp 1 thread"] = with_threads(1, op)
        fns["torch eager"] = backward_of(sh(reference.spherical_harmonics), (dirs, coeffs))
        variants = compile_variants(sh_c, lambda f: backward_of(f, (dirs, coeffs)), device)
        if n >= 100_000 and "torch.compile 1 thread" in variants:
            del variants["torch.compile"]  # on a shared CPU its two-thread code stalls for minutes a call
        fns.update(variants)
        out.append({"name": "spherical_harmonics forward+backward (degree 3)", "size": f"{n} directions",
                    "fns": fns, "bytes": 4 * n * (51 * 2 + 6 + 51), "repeat": 5 if n >= 1_000_000 else 11})
    return out
