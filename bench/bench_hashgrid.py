"""Benchmark cases for the hash-grid and spherical-harmonics encodings against their twins.

* ``hash_grid_encoding`` forward+backward (table gradient; the points need no gradient, as in
  NeRF training), Instant-NGP's sizes ``L = 16, F = 2, T = 2^19`` (a 64 MiB float32 table),
  base resolution 16, per-level scale ``exp(log(2048 / 16) / 15)``, uniform random points
  (the worst case for caches: no two consecutive points share a cell at the fine levels):
  2^18 points (target: at most a quarter of the best torch time) and a training step's
  16384 and 65536 points. Forward alone at 2^18 too.
* ``spherical_harmonics_encoding`` forward+backward, 2^18 unit directions, degree 4
  (target: at most half the best torch time), and forward alone.

Bytes that must move (the bandwidth floor): hash grid forward+backward reads ``x`` (12 B per
point), writes the output and reads its cotangent (``L F`` floats each per point), reads the
table and writes its gradient (``L T F`` floats each: random points touch nearly every row at
these sizes); forward alone: ``x``, the output and the table. Spherical harmonics: 3 floats in
and ``degree^2`` out per direction, and the same again backward.
"""

from __future__ import annotations

import math

import torch

import nerfkern
import nerfkern.reference as reference

from .common import backward_of, compile_variants, compiled, no_grad

N_LEVELS, N_FEATURES, LOG2_T, BASE = 16, 2, 19, 16
SCALE = math.exp(math.log(2048 / BASE) / (N_LEVELS - 1))


def _best_torch_target(bound: float) -> dict:
    return {"time vs best torch": bound}


def _hashgrid_cases(quick: bool, device: str) -> list:
    n_levels, log2_t = (2, 6) if quick else (N_LEVELS, LOG2_T)
    table_size = 2**log2_t
    sizes = [(64, True, True)] if quick else [(2**14, False, False), (2**16, False, False), (2**18, True, True)]
    g = torch.Generator().manual_seed(0)
    table = ((torch.rand(n_levels, table_size, N_FEATURES, generator=g) * 2 - 1) * 1e-4).to(device).requires_grad_()
    out = []
    for n, with_forward, targeted in sizes:
        x = torch.rand(n, 3, generator=g).to(device)
        size = f"{n} points, L={n_levels} F={N_FEATURES} T=2^{log2_t}"

        def op(x, table):
            return nerfkern.hash_grid_encoding(x, table, BASE, SCALE)

        def twin(x, table):
            return reference.hash_grid_encoding(x, table, BASE, SCALE)

        twin_c = compiled(twin)
        fb = {"warp": backward_of(op, (x, table)), "torch eager": backward_of(twin, (x, table)),
              **compile_variants(twin_c, lambda f: backward_of(f, (x, table)), device)}
        table_bytes = 4 * n_levels * table_size * N_FEATURES
        case = {"name": "hash_grid_encoding forward+backward", "size": size, "fns": fb,
                "bytes": 4 * n * (3 + 2 * n_levels * N_FEATURES) + 2 * table_bytes}
        if targeted and not quick:
            case["targets"] = _best_torch_target(0.25)
        if with_forward:
            fwd = {"warp": no_grad(op, x, table), "torch eager": no_grad(twin, x, table),
                   **compile_variants(twin_c, lambda f: no_grad(f, x, table), device)}
            out.append({"name": "hash_grid_encoding forward", "size": size, "fns": fwd,
                        "bytes": 4 * n * (3 + n_levels * N_FEATURES) + table_bytes})
        out.append(case)
    return out


def _harmonics_cases(quick: bool, device: str) -> list:
    n, degree = (64, 4) if quick else (2**18, 4)
    g = torch.Generator().manual_seed(1)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1).to(device).requires_grad_()
    size = f"{n} directions, degree {degree}"

    def op(d):
        return nerfkern.spherical_harmonics_encoding(d, degree)

    def twin(d):
        return reference.spherical_harmonics_encoding(d, degree)

    twin_c = compiled(twin)
    fwd = {"warp": no_grad(op, d), "torch eager": no_grad(twin, d),
           **compile_variants(twin_c, lambda f: no_grad(f, d), device)}
    fb = {"warp": backward_of(op, (d,)), "torch eager": backward_of(twin, (d,)),
          **compile_variants(twin_c, lambda f: backward_of(f, (d,)), device)}
    case = {"name": "spherical_harmonics_encoding forward+backward", "size": size, "fns": fb,
            "bytes": 4 * n * 2 * (3 + degree**2)}
    if not quick:
        case["targets"] = _best_torch_target(0.5)
    return [{"name": "spherical_harmonics_encoding forward", "size": size, "fns": fwd,
             "bytes": 4 * n * (3 + degree**2)}, case]


def cases(quick: bool = False, device: str = "cpu") -> list:
    """The hash-grid and spherical-harmonics cases (see the module docstring)."""
    return _hashgrid_cases(quick, device) + _harmonics_cases(quick, device)
