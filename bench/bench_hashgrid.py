"""Benchmark cases for the hash-grid and spherical-harmonics encodings against their twins.

* ``hash_grid_encoding`` forward and forward+backward (table gradient; the points need no
  gradient, as in NeRF training), uniform random points (the worst case for caches: no two
  consecutive points share a cell at the fine levels), at two configurations:

  - the ``ngp`` preset's training step: 16384 points, ``L = 12, F = 2, T = 2^16`` (a 6 MiB
    float32 table), resolutions 16 to 511 (``N_max = 512``);
  - Instant-NGP's sizes: 2^18 points, ``L = 16, F = 2, T = 2^19`` (a 64 MiB table), base
    resolution 16, per-level scale ``exp(log(2048 / 16) / 15)``; and a step of 65536 points.

  Target at both configurations: at most half the time of ``torch.compile`` of the twin (its
  best thread count).
* ``spherical_harmonics_encoding`` forward+backward, 2^18 unit directions, degree 4
  (target: at most half the best torch time), and forward alone.

Bytes that must move (the floor the "x floor" column divides by): the hash grid's gathers and
scatters counted in cache lines, since a random row costs a whole 64-byte line. Per point and
level the forward reads :data:`LINES_PER_CORNER_SET` lines for its eight corner rows (a corner
and its ``dx = 1`` neighbour share a line unless the row pair straddles one: the dense levels'
neighbours are adjacent rows, the hashed levels' differ by ``ix xor (ix + 1)``, below 8 rows
for 7 of 8 cells) and writes its ``F`` outputs; per point it reads ``x`` (12 B). The backward
reads and writes those lines again (read-modify-write of the table gradient), reads the
cotangent (``L F`` floats a point) and ``x``, and writes the whole table gradient once
(``L T F`` floats: the deterministic kernel zeroes it). Spherical harmonics: 3 floats in and
``degree^2`` out per direction, and the same again backward.
"""

from __future__ import annotations

import math

import torch

import nerfkern
import nerfkern.reference as reference

from .common import backward_of, compile_variants, compiled, no_grad

N_LEVELS, N_FEATURES, LOG2_T, BASE = 16, 2, 19, 16
SCALE = math.exp(math.log(2048 / BASE) / (N_LEVELS - 1))
#: The ``ngp`` preset's hash grid: levels, log2 of the rows per level, N_max.
STEP_LEVELS, STEP_LOG2_T, STEP_MAX_RES = 12, 16, 512
STEP_SCALE = math.exp(math.log(STEP_MAX_RES / BASE) / (STEP_LEVELS - 1))
#: Distinct 64-byte lines the eight corner rows of one point-level touch (``F = 2`` float32
#: rows of 8 bytes): four ``dx`` pairs, a pair in one line but for the 1 in 8 that straddle.
LINES_PER_CORNER_SET = 4.5
LINE = 64


def gather_bytes(n: int, n_levels: int, table_size: int, n_features: int = N_FEATURES, backward: bool = False,
                 itemsize: int = 4) -> int:
    """The hash grid's floor in bytes (module docstring): forward, or forward+backward."""
    lines = LINES_PER_CORNER_SET * LINE * n * n_levels
    fwd = 12 * n + lines + itemsize * n * n_levels * n_features
    if not backward:
        return int(fwd)
    bwd = 12 * n + 2 * lines + itemsize * n * n_levels * n_features + itemsize * n_levels * table_size * n_features
    return int(fwd + bwd)


def _compile_target(bound: float) -> dict:
    return {"time vs torch.compile": bound}


def _best_torch_target(bound: float) -> dict:
    return {"time vs best torch": bound}


def _hashgrid_cases(quick: bool, device: str) -> list:
    if quick:
        configs = [(2, 6, BASE, 2.0, [(64, True)])]
    else:
        configs = [(STEP_LEVELS, STEP_LOG2_T, BASE, STEP_SCALE, [(2**14, True)]),
                   (N_LEVELS, LOG2_T, BASE, SCALE, [(2**16, False), (2**18, True)])]
    g = torch.Generator().manual_seed(0)
    out = []
    for n_levels, log2_t, base, scale, sizes in configs:
        table_size = 2**log2_t
        table = ((torch.rand(n_levels, table_size, N_FEATURES, generator=g) * 2 - 1) * 1e-4).to(device)
        table.requires_grad_()
        for n, targeted in sizes:
            x = torch.rand(n, 3, generator=g).to(device)
            size = f"{n} points, L={n_levels} F={N_FEATURES} T=2^{log2_t}"

            def op(x, table, base=base, scale=scale):
                return nerfkern.hash_grid_encoding(x, table, base, scale)

            def twin(x, table, base=base, scale=scale):
                return reference.hash_grid_encoding(x, table, base, scale)

            twin_c = compiled(twin)
            fb = {"warp": backward_of(op, (x, table)), "torch eager": backward_of(twin, (x, table)),
                  **compile_variants(twin_c, lambda f: backward_of(f, (x, table)), device)}
            case = {"name": "hash_grid_encoding forward+backward", "size": size, "fns": fb,
                    "bytes": gather_bytes(n, n_levels, table_size, backward=True)}
            if targeted:
                fwd = {"warp": no_grad(op, x, table), "torch eager": no_grad(twin, x, table),
                       **compile_variants(twin_c, lambda f: no_grad(f, x, table), device)}
                fcase = {"name": "hash_grid_encoding forward", "size": size, "fns": fwd,
                         "bytes": gather_bytes(n, n_levels, table_size)}
                if not quick:
                    fcase["targets"] = _compile_target(0.5)
                    case["targets"] = _compile_target(0.5)
                out.append(fcase)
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
