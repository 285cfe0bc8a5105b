"""Shared pieces of the benchmark cases: thread control, compile wrappers, backward runners."""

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


#: Compiled entries allowed per function: each (shape, grad mode, thread count) of a case is one.
RECOMPILE_LIMIT = 64


def compiled(fn):
    """``torch.compile`` of a reference function (graph breaks allowed: it is a baseline).

    Raises dynamo's recompile limit to :data:`RECOMPILE_LIMIT`: every size of a case, with and
    without grad, at each thread count, is a separate compiled entry of the same function, and
    past the default limit of 8 dynamo would silently run the function eagerly.
    """
    cfg = torch._dynamo.config
    name = "recompile_limit" if hasattr(cfg, "recompile_limit") else "cache_size_limit"
    setattr(cfg, name, max(getattr(cfg, name), RECOMPILE_LIMIT))
    return torch.compile(fn, dynamic=False)


def no_grad(f, *args):
    """A zero-arg callable running ``f(*args)`` under ``torch.no_grad()``."""

    def run():
        with torch.no_grad():
            return f(*args)

    return run


def backward_of(forward, inputs, seed: int = 0):
    """A zero-arg callable running ``forward(*inputs)`` then backward with fixed random cotangents
    on every float output that requires grad (drawn once, on the CPU, then moved to the output's
    device); the inputs' gradients are reset after each call."""
    g = torch.Generator().manual_seed(seed)
    cache = {}

    def run():
        outs = forward(*inputs)
        outs = [o for o in (outs if isinstance(outs, (tuple, list)) else (outs,)) if o.is_floating_point() and o.requires_grad]
        if "cots" not in cache:
            cache["cots"] = [torch.randn(o.shape, generator=g, dtype=o.dtype).to(o.device) for o in outs]
        torch.autograd.backward(outs, cache["cots"])
        for x in inputs:
            if isinstance(x, torch.Tensor):
                x.grad = None

    return run


def compile_variants(twin_c, wrap, device: str) -> dict:
    """``torch.compile`` entries of a case: default threads and, on the CPU, one thread (where
    ``torch.compile``'s CPU code is often fastest). ``wrap(f)`` makes the zero-arg callable."""
    fns = {"torch.compile": wrap(twin_c)}
    if torch.device(device).type == "cpu":
        fns["torch.compile 1 thread"] = with_threads(1, wrap(twin_c))
    return fns


def setting_value(text: str):
    """A ``--set`` value: a Python literal where it parses as one (``3``, ``1e-3``, ``True``,
    ``(1, 2)``), ``true`` / ``false`` / ``none`` in any case as ``True`` / ``False`` / ``None``,
    else the string."""
    import ast

    text = text.strip()
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return {"true": True, "false": False, "none": None}.get(text.lower(), text)


def parse_overrides(items) -> dict:
    """``KEY=VALUE`` strings (a ``--set`` option's list) as a dict of config overrides, each value
    read by :func:`setting_value`; ``ValueError`` for an item without ``=`` or a key."""
    sets = {}
    for kv in items:
        k, sep, v = kv.partition("=")
        if not sep or not k.strip():
            raise ValueError(f"--set takes NAME=VALUE, got {kv!r}")
        sets[k.strip()] = setting_value(v)
    return sets
