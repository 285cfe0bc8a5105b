"""Shared pieces of the benchmark cases: thread control and compile wrappers."""

from __future__ import annotations

import torch


def with_threads(n: int, fn):
    """Run ``fn`` with ``torch.set_num_threads(n)`` (restored afterwards)."""

    def run():
        old = torch.get_num_threads()
        torch.set_num_threads(n)
        try:
            return fn()
        finally:
            torch.set_num_threads(old)

    return run


def compiled(fn):
    """``torch.compile`` of a reference function (graph breaks allowed: it is a baseline)."""
    return torch.compile(fn, dynamic=False)


def backward_of(forward, inputs, seed: int = 0):
    """A zero-arg callable running ``forward(*inputs)`` then backward with fixed random cotangents
    on every float output."""
    g = torch.Generator().manual_seed(seed)
    cache = {}

    def run():
        outs = forward(*inputs)
        outs = [o for o in (outs if isinstance(outs, (tuple, list)) else (outs,)) if o.is_floating_point() and o.requires_grad]
        if "cots" not in cache:
            cache["cots"] = [torch.randn(o.shape, generator=g, dtype=o.dtype) for o in outs]
        torch.autograd.backward(outs, cache["cots"])
        for x in inputs:
            if isinstance(x, torch.Tensor):
                x.grad = None

    return run
