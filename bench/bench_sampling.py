"""Benchmark cases for sampling and the distortion loss against their pure-torch twins.

* ``sample_pdf``: 64 bins -> 128 fine samples per ray (centred strata), 4096 and 65536 rays;
* ``merge_sorted``: 64 coarse + 128 fine samples per ray against the twin (a stable
  ``torch.sort(torch.cat(...))`` plus the scatter that recovers where each input went) and
  against the bare ``torch.sort(torch.cat(...))`` of the article's pipeline;
* ``distortion_loss`` forward+backward (gradient to the weights): 4096x192 batched and
  65536 rays x 24-72 samples packed.
"""

from __future__ import annotations

import torch

import nerfkern
import nerfkern.reference as reference
from nerfkern.testing import ragged_batch

from .common import backward_of, compile_variants, compiled, no_grad

TARGETS = {"time vs torch eager": 1 / 3}


def _pdf_inputs(n_rays: int, n_bins: int, device: str, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    bins = 2.0 + 4.0 * torch.sort(torch.rand(n_rays, n_bins + 1, generator=g), -1).values
    weights = torch.rand(n_rays, n_bins, generator=g) ** 4
    return bins.to(device), weights.to(device)


def _sorted(n_rays: int, n: int, seed: int, device: str):
    g = torch.Generator().manual_seed(seed)
    return torch.sort(2.0 + 4.0 * torch.rand(n_rays, n, generator=g), -1).values.to(device)


def _variants(op, twin, args, device, extra=None):
    fns = {"warp": no_grad(op, *args), "torch eager": no_grad(twin, *args),
           **compile_variants(compiled(twin), lambda f: no_grad(f, *args), device)}
    fns.update(extra or {})
    return fns


def _sample_pdf_cases(quick: bool, device: str) -> list:
    out = []
    sizes = [(8, 6, 10)] if quick else [(4096, 64, 128), (65536, 64, 128)]
    for k, (n_rays, n_bins, n_fine) in enumerate(sizes):
        bins, weights = _pdf_inputs(n_rays, n_bins, device)

        def op(bins, weights, _n=n_fine):
            return nerfkern.sample_pdf(bins, weights, _n)

        def twin(bins, weights, _n=n_fine):
            return reference.sample_pdf(bins, weights, _n)

        case = {"name": "sample_pdf", "size": f"{n_rays} rays, {n_bins} bins -> {n_fine}",
                "bytes": 4 * n_rays * (2 * n_bins + 1 + n_fine), "fns": _variants(op, twin, (bins, weights), device)}
        if not quick and k == len(sizes) - 1:
            case["targets"] = dict(TARGETS)
        out.append(case)
    return out


def _merge_cases(quick: bool, device: str) -> list:
    out = []
    sizes = [(8, 5, 7)] if quick else [(4096, 64, 128), (65536, 64, 128)]
    for k, (n_rays, na, nb) in enumerate(sizes):
        a, b = _sorted(n_rays, na, 1, device), _sorted(n_rays, nb, 2, device)

        def sort_cat(a, b):
            return torch.sort(torch.cat([a, b], -1), -1)

        extra = {"torch.sort(cat) eager": no_grad(sort_cat, a, b)}
        case = {"name": "merge_sorted", "size": f"{n_rays} rays, {na} + {nb}",
                "bytes": n_rays * (na + nb) * (4 + 4 + 8),
                "fns": _variants(nerfkern.merge_sorted, reference.merge_sorted, (a, b), device, extra)}
        if not quick and k == len(sizes) - 1:
            case["targets"] = dict(TARGETS)
        out.append(case)
    return out


def _distortion_cases(quick: bool, device: str) -> list:
    out = []
    sizes = [("batched", 16, 8), ("packed", 32, (0, 9))] if quick else [("batched", 4096, 192),
                                                                          ("packed", 65536, (24, 72))]
    for k, (kind, n_rays, n_samples) in enumerate(sizes):
        if kind == "batched":
            b = ragged_batch([n_samples] * n_rays, dtype=torch.float32, device=device, seed=3)
            shape = (n_rays, n_samples)
            ts, te = b.t_starts.reshape(shape), b.t_ends.reshape(shape)
            layout, size = {}, f"{n_rays}x{n_samples}"
        else:
            lo, hi = n_samples
            counts = torch.randint(lo, hi + 1, (n_rays,), generator=torch.Generator().manual_seed(3)).tolist()
            b = ragged_batch(counts, dtype=torch.float32, device=device, seed=3)
            ts, te = b.t_starts, b.t_ends
            layout, size = {"packed_info": b.packed_info}, f"{n_rays}x{lo}-{hi} packed"
        w = (torch.rand(ts.shape, generator=torch.Generator().manual_seed(4)) / 16).to(device).requires_grad_()

        def op(w, ts, te, _layout=layout):
            return nerfkern.distortion_loss(w, ts, te, **_layout)

        def twin(w, ts, te, _layout=layout):
            return reference.distortion_loss(w, ts, te, **_layout)

        twin_c = compiled(twin)
        args = (w, ts, te)
        n = b.n_samples
        case = {"name": "distortion_loss forward+backward", "size": size, "bytes": 4 * 7 * n,
                "fns": {"warp": backward_of(op, args), "torch eager": backward_of(twin, args),
                        **compile_variants(twin_c, lambda f: backward_of(f, args), device)}}
        if not quick and k == len(sizes) - 1:
            case["targets"] = dict(TARGETS)
        out.append(case)
    return out


def cases(quick: bool = False, device: str = "cpu") -> list:
    """Benchmark cases: dicts with ``name``, ``size``, ``fns`` (label -> zero-arg callable:
    "warp", "torch eager", "torch.compile", ...), and optionally ``bytes`` and ``targets``."""
    return _sample_pdf_cases(quick, device) + _merge_cases(quick, device) + _distortion_cases(quick, device)
