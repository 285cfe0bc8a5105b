"""Benchmark cases for the fused volume-rendering op against its pure-torch twin.

Forward+backward puts a fixed random cotangent on every output (colours, opacities, depths
and weights), so the weights' gradient is part of every backward. Sizes:

* the NeRF training step's: batched 256x64 and 1024x48, packed 1024 rays x 8-48 samples
  (forward+backward; target: no slower than the eager twin);
* batched 4096x64 and 4096x192, packed 65536 rays x 24-72 samples (forward, and
  forward+backward with the targets of bench/README.md at the two larger);
* at 4096x64 and 4096x192 also forward+backward "with MLP work interleaved": before every
  timed call (untimed) a small MLP runs forward+backward over ``[rays * samples, 64]``
  activations, allocating fresh buffers and evicting the caches, as a training step's
  networks do between two renders. The time is of the render call alone.
"""

from __future__ import annotations

import torch

import nerfkern
import nerfkern.reference as reference
from nerfkern.testing import ragged_batch

from .common import backward_of, compile_variants, compiled, no_grad

#: (layout, n_rays, samples per ray or (min, max), forward case too, targets, interleaved case too)
SIZES = [
    ("batched", 256, 64, False, {"time vs torch eager": 1.0}, False),
    ("batched", 1024, 48, False, {"time vs torch eager": 1.0}, False),
    ("packed", 1024, (8, 48), False, {"time vs torch eager": 1.0}, False),
    ("batched", 4096, 64, True, None, True),
    ("batched", 4096, 192, True, {"time vs torch eager": 0.5, "time vs torch.compile": 0.8,
                                  "memory vs torch eager": 0.25}, True),
    ("packed", 65536, (24, 72), True, {"time vs torch eager": 0.5, "time vs torch.compile": 0.8,
                                       "memory vs torch eager": 0.25}, False),
]
#: The tiny size standing in for every size of a layout under ``--quick``.
QUICK = {"batched": (16, 8), "packed": (32, (0, 9))}
MLP_WIDTH = 64


def _inputs(kind: str, n_rays: int, n_samples, device: str, seed: int = 0):
    if kind == "batched":
        b = ragged_batch([n_samples] * n_rays, dtype=torch.float32, device=device, seed=seed, sigma_max=8.0)
        ts, te, s, rgb = b.batched()
        layout = {}
    else:
        lo, hi = n_samples
        counts = torch.randint(lo, hi + 1, (n_rays,), generator=torch.Generator().manual_seed(seed)).tolist()
        b = ragged_batch(counts, dtype=torch.float32, device=device, seed=seed, sigma_max=8.0)
        ts, te, s, rgb = b.t_starts, b.t_ends, b.sigmas, b.rgbs
        layout = {"packed_info": b.packed_info}
    return ts, te, s.clone().requires_grad_(), rgb.clone().requires_grad_(), layout, b.n_samples


def mlp_work(n_points: int, device: str, width: int = MLP_WIDTH, seed: int = 1):
    """A zero-arg callable: forward+backward of a ``3 -> width -> 4`` ReLU MLP over ``n_points``
    points (fresh ``[n_points, width]`` activations and gradients every call)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n_points, 3, generator=g).to(device)
    w1 = (torch.randn(3, width, generator=g) / 3**0.5).to(device).requires_grad_()
    w2 = (torch.randn(width, 4, generator=g) / width**0.5).to(device).requires_grad_()

    def run():
        y = torch.relu(x @ w1) @ w2
        y.square().mean().backward()
        w1.grad = w2.grad = None

    return run


def _size_label(kind: str, n_rays: int, n_samples) -> str:
    return f"{n_rays}x{n_samples}" if kind == "batched" else f"{n_rays}x{n_samples[0]}-{n_samples[1]} packed"


def _specs(quick: bool) -> list:
    if not quick:
        return SIZES
    # every kind of case once, at the tiny size of its layout, without targets
    out, seen = [], {}
    for kind, _, _, fwd, _, inter in SIZES:
        key = seen.setdefault(kind, [False, False])
        key[0], key[1] = key[0] or fwd, key[1] or inter
    for kind, (fwd, inter) in seen.items():
        n_rays, n_samples = QUICK[kind]
        out.append((kind, n_rays, n_samples, fwd, None, inter))
    return out


def cases(quick: bool = False, device: str = "cpu") -> list:
    out = []
    for kind, n_rays, n_samples, with_forward, targets, interleaved in _specs(quick):
        ts, te, s, rgb, layout, n = _inputs(kind, n_rays, n_samples, device)
        size = _size_label(kind, n_rays, n_samples)

        def op(ts, te, s, rgb, _layout=layout):
            return tuple(nerfkern.volume_render(ts, te, s, rgb, **_layout))

        def twin(ts, te, s, rgb, _layout=layout):
            return tuple(reference.volume_render(ts, te, s, rgb, **_layout))

        twin_c = compiled(twin)
        args = (ts, te, s, rgb)
        # bytes that must move: read t_starts, t_ends, sigmas, rgbs (6 floats); write weights (1);
        # backward reads them again plus the weight cotangent (7) and writes grad sigma, rgb (4).
        fwd_bytes, fb_bytes = 4 * 7 * n, 4 * (7 + 7 + 4) * n
        if with_forward:
            out.append({
                "name": "volume_render forward", "size": size, "bytes": fwd_bytes,
                "fns": {"warp": no_grad(op, *args), "torch eager": no_grad(twin, *args),
                        **compile_variants(twin_c, lambda f: no_grad(f, *args), device)},
            })
        fb = {"warp": backward_of(op, args), "torch eager": backward_of(twin, args),
              **compile_variants(twin_c, lambda f: backward_of(f, args), device)}
        case = {"name": "volume_render forward+backward", "size": size, "bytes": fb_bytes, "fns": fb}
        if targets:
            case["targets"] = dict(targets)
        out.append(case)
        if interleaved:
            out.append({"name": "volume_render forward+backward, MLP work interleaved", "size": size,
                        "bytes": fb_bytes, "fns": fb, "interleave": mlp_work(n, device)})
    return out
