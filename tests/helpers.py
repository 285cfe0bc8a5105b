"""Shared pieces of the op-family tests: layouts, builders, gradient helpers."""

import torch

from nerfkern.testing import ragged_batch

COUNTS = [5, 0, 17, 1, 64, 3, 0, 40]  # ragged, with empty rays


def _batch(dtype, device, seed=0, **kw):
    return ragged_batch(COUNTS, dtype=dtype, device=device, seed=seed, **kw)


GRAD_COUNTS = [4, 0, 7, 1, 5]


def _packed(seed=0, **kw):
    return ragged_batch(GRAD_COUNTS, dtype=torch.float64, seed=seed, sigma_max=3.0, **kw)


def _req(*xs):
    return [x.detach().clone().requires_grad_() for x in xs]


def _vjp_pair(op, twin, inputs, dtype, seed, **kw):
    """Gradients of ``sum(out * random cotangent)`` from the op (in ``dtype``) and the reference (float64)."""
    g = torch.Generator().manual_seed(seed)
    xs = _req(*(x.to(dtype) for x in inputs))
    outs = op(*xs, **kw)
    outs = outs if isinstance(outs, tuple) else (outs,)
    cots = [torch.randn(o.shape, generator=g, dtype=torch.float64) for o in outs]
    got = torch.autograd.grad([o for o in outs], xs, [c.to(dtype) for c in cots], allow_unused=True)
    xr = _req(*(x.detach().double() for x in xs))
    rkw = {k: (v.double() if isinstance(v, torch.Tensor) and v.is_floating_point() else v) for k, v in kw.items()}
    routs = twin(*xr, **rkw)
    routs = routs if isinstance(routs, tuple) else (routs,)
    want = torch.autograd.grad(list(routs), xr, cots, allow_unused=True)
    return got, want
