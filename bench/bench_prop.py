"""Benchmark cases for proposal sampling against the pure-torch twins.

* ``importance_sampling``: 65536 rays, a CDF at 33 edges (32 intervals) -> 64 intervals;
* ``pdf_loss forward+backward`` (the interlevel loss of ``PropNetEstimator``): 65536 rays,
  64 fine intervals against a 32-interval proposal, gradient to the weights and to the
  proposal CDF.
"""

from __future__ import annotations

import torch

import nerfkern
import nerfkern.reference as reference
from nerfkern import RayIntervals

from .common import backward_of, compile_variants, compiled, no_grad

TARGETS = {"time vs torch eager": 1 / 3}


def _sorted(n_rays: int, n: int, seed: int, device: str, unit: bool = False):
    g = torch.Generator().manual_seed(seed)
    x = torch.sort(torch.rand(n_rays, n, generator=g), -1).values
    if unit:
        x[:, 0], x[:, -1] = 0.0, 1.0
    return x.to(device)


def _importance_cases(quick: bool, device: str) -> list:
    n_rays, n_in, n_out = (16, 8, 12) if quick else (65536, 32, 64)
    vals, cdfs = _sorted(n_rays, n_in + 1, 0, device, True), _sorted(n_rays, n_in + 1, 1, device, True)

    def op(vals, cdfs):
        return nerfkern.importance_sampling(RayIntervals(vals), cdfs, n_out)[1].vals

    def twin(vals, cdfs):
        return reference.importance_sampling(RayIntervals(vals), cdfs, n_out)[1].vals

    args = (vals, cdfs)
    case = {"name": "importance_sampling", "size": f"{n_rays} rays, {n_in} -> {n_out} intervals",
            "bytes": 4 * n_rays * (2 * (n_in + 1) + 2 * n_out + 1),
            "fns": {"warp": no_grad(op, *args), "torch eager": no_grad(twin, *args),
                    **compile_variants(compiled(twin), lambda f: no_grad(f, *args), device)}}
    if not quick:
        case["targets"] = dict(TARGETS)
    return [case]


def _loss_cases(quick: bool, device: str) -> list:
    n_rays, n_fine, n_prop = (16, 12, 8) if quick else (65536, 64, 32)
    fine = _sorted(n_rays, n_fine + 1, 2, device, True)
    prop = _sorted(n_rays, n_prop + 1, 3, device, True)
    cdf_f = _sorted(n_rays, n_fine + 1, 4, device, True)
    w = (cdf_f[:, 1:] - cdf_f[:, :-1]).contiguous()
    cdf_p = _sorted(n_rays, n_prop + 1, 5, device, True).requires_grad_()
    w = w.requires_grad_()
    qs, qe = fine[:, :-1].contiguous(), fine[:, 1:].contiguous()

    def op(w, cdf_p):
        return nerfkern.pdf_loss(qs, qe, w, prop, cdf_p)

    def twin(w, cdf_p):
        return reference.pdf_loss(qs, qe, w, prop, cdf_p)

    args = (w, cdf_p)
    case = {"name": "pdf_loss forward+backward", "size": f"{n_rays} rays, {n_fine} vs {n_prop} intervals",
            "bytes": 4 * n_rays * (4 * n_fine + 3 * (n_prop + 1)),
            "fns": {"warp": backward_of(op, args), "torch eager": backward_of(twin, args),
                    **compile_variants(compiled(twin), lambda f: backward_of(f, args), device)}}
    if not quick:
        case["targets"] = dict(TARGETS)
    return [case]


def cases(quick: bool = False, device: str = "cpu") -> list:
    """Benchmark cases: dicts with ``name``, ``size``, ``fns`` (label -> zero-arg callable:
    "warp", "torch eager", "torch.compile", ...), and optionally ``bytes`` and ``targets``."""
    return _importance_cases(quick, device) + _loss_cases(quick, device)
