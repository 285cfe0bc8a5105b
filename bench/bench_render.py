"""Benchmark cases for the fused volume-rendering op against its pure-torch twin."""

from __future__ import annotations

import torch

import nerfkern
import nerfkern.reference as reference
from nerfkern.testing import ragged_batch

from bench.common import backward_of, compiled, with_threads


def _inputs(kind: str, n_rays: int, n_samples, seed: int = 0):
    if kind == "batched":
        b = ragged_batch([n_samples] * n_rays, dtype=torch.float32, seed=seed, sigma_max=8.0)
        ts, te, s, rgb = b.batched()
        layout = {}
    else:
        lo, hi = n_samples
        counts = torch.randint(lo, hi + 1, (n_rays,), generator=torch.Generator().manual_seed(seed)).tolist()
        b = ragged_batch(counts, dtype=torch.float32, seed=seed, sigma_max=8.0)
        ts, te, s, rgb = b.t_starts, b.t_ends, b.sigmas, b.rgbs
        layout = {"packed_info": b.packed_info}
    return ts, te, s.clone().requires_grad_(), rgb.clone().requires_grad_(), layout, b.n_samples


def cases(quick: bool = False) -> list:
    # NeRF-step sizes (a CPU training step renders 256-1024 rays), then the large cases
    sizes = [("batched", 256, 64), ("batched", 1024, 48), ("packed", 1024, (8, 48)),
             ("batched", 4096, 64), ("batched", 4096, 192), ("packed", 65536, (24, 72))]
    if quick:
        sizes = [("batched", 16, 8), ("packed", 32, (0, 9))]
    out = []
    for kind, n_rays, n_samples in sizes:
        ts, te, s, rgb, layout, n = _inputs(kind, n_rays, n_samples)
        size = f"{n_rays}x{n_samples}" if kind == "batched" else f"{n_rays}x{n_samples[0]}-{n_samples[1]} packed"
        large = not quick and n >= 500_000

        def op(ts, te, s, rgb, _layout=layout):
            return tuple(nerfkern.volume_render(ts, te, s, rgb, **_layout))

        def twin(ts, te, s, rgb, _layout=layout):
            return tuple(reference.volume_render(ts, te, s, rgb, **_layout))

        twin_c = compiled(twin)
        args = (ts, te, s, rgb)
        # bytes that must move: read t_starts, t_ends, sigmas, rgbs (6 floats); write weights (1);
        # backward reads them again plus the weight cotangent (7) and writes grad sigma, rgb (4).
        fwd_bytes, fb_bytes = 4 * 7 * n, 4 * (7 + 7 + 4) * n
        out.append({
            "name": "volume_render forward", "size": size, "bytes": fwd_bytes,
            "fns": {"warp": _no_grad(op, args), "torch eager": _no_grad(twin, args),
                    "torch.compile": _no_grad(twin_c, args), "torch.compile 1 thread": with_threads(1, _no_grad(twin_c, args))},
        })
        case = {
            "name": "volume_render forward+backward", "size": size, "bytes": fb_bytes,
            "fns": {"warp": backward_of(op, args), "torch eager": backward_of(twin, args),
                    "torch.compile": backward_of(twin_c, args),
                    "torch.compile 1 thread": with_threads(1, backward_of(twin_c, args))},
        }
        if large:
            case["targets"] = {"time vs torch eager": 0.5, "time vs torch.compile": 0.8, "memory vs torch eager": 0.25}
        elif not quick and n_rays <= 1024:
            case["targets"] = {"time vs torch eager": 1.0}
        out.append(case)
    return out


def _no_grad(f, args):
    def run():
        with torch.no_grad():
            return f(*args)

    return run
