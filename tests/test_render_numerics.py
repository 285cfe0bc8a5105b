"""volume_render's per-sample numerics relative to the value (not the tensor's scale).

``assert_close`` scales atol by the tensor's largest entry, so a weight of 1e-20 is checked
to 4e-6 absolute in float32; the contract for alpha is relative (no cancellation in
``1 - exp(-tau)``). The first sample of a ray has ``T = 1``, so its weight is ``alpha``.
"""

import math

import pytest
import torch

import nerfkern as nk

# 1 - 2 ulps of the result: float32 measured 1.38e-7, float64 1.6e-16 (bound with headroom)
REL = {torch.float32: 3e-7, torch.float64: 4e-16}


def _first_weights(tau: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    n = tau.numel()
    ones = torch.ones(n, 1, dtype=dtype)
    out = nk.volume_render(torch.zeros(n, 1, dtype=dtype), ones, tau.to(dtype).reshape(n, 1),
                           torch.ones(n, 1, 3, dtype=dtype))
    return out.weights.reshape(-1).double()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_alpha_relative_accuracy_from_tiny_to_opaque(dtype):
    lo = -37 if dtype == torch.float32 else -300
    tau = torch.cat([torch.logspace(lo, 2, 20001, dtype=torch.float64), torch.linspace(0.2, 0.5, 20001, dtype=torch.float64)])
    tau = tau.to(dtype).double()  # exactly representable in dtype
    w = _first_weights(tau, dtype)
    ref = -torch.expm1(-tau)
    rel = ((w - ref).abs() / ref).max().item()
    assert rel <= REL[dtype], rel


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_transmittance_relative_accuracy_and_flush(dtype):
    # two samples per ray: w_1 = exp(-tau_0) * alpha_1 with alpha_1 = 1 (an infinite density)
    tau = torch.linspace(0.0, 80.0 if dtype == torch.float32 else 700.0, 40001, dtype=torch.float64).to(dtype)
    n = tau.numel()
    s = torch.stack([tau, torch.full_like(tau, math.inf)], dim=1)
    ts = torch.tensor([0.0, 1.0], dtype=dtype).expand(n, 2).contiguous()
    out = nk.volume_render(ts, ts + 1, s, torch.ones(n, 2, 3, dtype=dtype))
    ref = torch.exp(-tau.double())
    w1 = out.weights[:, 1].double()
    rel = ((w1 - ref).abs() / ref).max().item()
    assert rel <= REL[dtype], rel
    # beyond -log(smallest normal) the transmittance is flushed to exactly 0
    tiny = torch.finfo(dtype).tiny
    big = torch.tensor([-math.log(tiny) + 1.0, 1e30, math.inf], dtype=dtype)
    s = torch.stack([big, torch.ones_like(big)], dim=1)
    out = nk.volume_render(ts[:3], ts[:3] + 1, s, torch.ones(3, 2, 3, dtype=dtype))
    assert torch.equal(out.weights[:, 0], torch.ones(3, dtype=dtype))
    assert torch.equal(out.weights[:, 1], torch.zeros(3, dtype=dtype))
