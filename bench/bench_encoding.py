"""Benchmark cases for the fused positional encoding against the torch concatenation."""

from __future__ import annotations

import torch

import nerfkern
import nerfkern.reference as reference

from .common import backward_of, compiled, no_grad


def article_encoding(x: torch.Tensor, num_freqs: int, include_input: bool = True) -> torch.Tensor:
    """The NeRF article's listing: ``cat([x, sin(2^k pi x), cos(2^k pi x), ...])`` without reduction."""
    out = [x] if include_input else []
    for k in range(num_freqs):
        a = (2.0**k * torch.pi) * x
        out.append(torch.sin(a))
        out.append(torch.cos(a))
    return torch.cat(out, dim=-1)


def cases(quick: bool = False, device: str = "cpu") -> list:
    """Forward and forward+backward of ``positional_encoding`` on 3-D points, L = 10 (63 outputs).

    Sizes: one training batch of the demo (4096 rays x 64 samples) and the large case
    65536 x 64 points. Bytes that must move: forward reads ``3`` and writes ``63`` floats per
    point; forward+backward adds reading the ``63``-float cotangent and writing ``3``.
    """
    sizes = [(4096, 64), (65536, 64)]
    num_freqs = 10
    if quick:
        sizes = [(16, 8)]
    out = []
    for n_rays, n_samples in sizes:
        n = n_rays * n_samples
        x = (torch.rand(n, 3, generator=torch.Generator().manual_seed(0)) * 2.4 - 1.2).to(device).requires_grad_()
        size = f"{n_rays}x{n_samples} points, L={num_freqs}"

        def op(x):
            return nerfkern.positional_encoding(x, num_freqs)

        def twin(x):
            return reference.positional_encoding(x, num_freqs)

        def article(x):
            return article_encoding(x, num_freqs)

        twin_c = compiled(twin)
        fns_fwd = {"warp": no_grad(op, x), "torch eager": no_grad(twin, x), "torch.compile": no_grad(twin_c, x),
                   "torch eager (article)": no_grad(article, x)}
        fns_fb = {"warp": backward_of(op, (x,)), "torch eager": backward_of(twin, (x,)),
                  "torch.compile": backward_of(twin_c, (x,)), "torch eager (article)": backward_of(article, (x,))}
        out.append({"name": "positional_encoding forward", "size": size, "bytes": 4 * 66 * n, "fns": fns_fwd})
        case = {"name": "positional_encoding forward+backward", "size": size, "bytes": 4 * (66 + 66) * n, "fns": fns_fb}
        if not quick and n >= 1_000_000:
            case["targets"] = {"time vs torch eager": 0.5, "memory vs torch eager": 0.5}
        out.append(case)
    return out
