"""Segmented scans and pack_info: values against the twins, the twins against the oracle,
gradients (gradcheck and random-cotangent VJPs)."""


import pytest
import torch
from hypothesis import given
from torch.autograd import gradcheck

import nerfkern as nk
import nerfkern.reference as ref
from nerfkern.testing import assert_close, assert_matches_reference, ragged_batch, ragged_batches

import oracle
from helpers import _batch, _packed, _req, _vjp_pair


T = lambda x: torch.tensor(x, dtype=torch.float64)  # noqa: E731


# ---------------------------------------------------------------------- values


@pytest.mark.parametrize("name", ["inclusive_sum", "exclusive_sum", "inclusive_prod", "exclusive_prod"])
def test_scans(device, dtype, name):
    b = _batch(dtype, device, seed=7)
    x = torch.rand(b.n_samples, dtype=dtype, device=device) * 2
    x[::5] = 0.0
    op, twin = getattr(nk, name), getattr(ref, name)
    assert_matches_reference(op(x, b.packed_info), twin, (x, b.packed_info))
    assert_matches_reference(op(x, indices=b.ray_indices), twin, (x,), {"indices": b.ray_indices})
    batched = torch.rand(3, 4, 9, dtype=dtype, device=device)  # N-D batched: along the last dim
    assert_matches_reference(op(batched), twin, (batched,))


def test_pack_info(device):
    idx = torch.tensor([0, 0, 2, 2, 2, 5], device=device)
    assert nk.pack_info(idx, 7).tolist() == [[0, 2], [2, 0], [2, 3], [5, 0], [5, 0], [5, 1], [6, 0]]
    assert nk.pack_info(idx).shape == (6, 2)  # n_rays inferred as max + 1
    assert nk.pack_info(torch.zeros(0, dtype=torch.int64, device=device), 3).tolist() == [[0, 0]] * 3


# ------------------------------------------------ reference against the oracle


@given(ragged_batches(max_rays=6, max_samples=8))
def test_scans_match_oracle(batch):
    x = batch.sigmas / 30.0
    for fn, prod, exclusive in ((ref.inclusive_sum, False, False), (ref.exclusive_sum, False, True),
                                (ref.inclusive_prod, True, False), (ref.exclusive_prod, True, True)):
        want = T(oracle.scan(x, batch.packed_info, prod, exclusive))
        assert_close(fn(x, batch.packed_info), want, name=fn.__name__)
        assert_close(fn(x, indices=batch.ray_indices), want, name=fn.__name__ + " (indices)")


def test_reference_pack_info_golden():
    info = ref.pack_info(torch.tensor([0, 0, 2, 2, 2]), n_rays=4)
    assert info.tolist() == [[0, 2], [2, 0], [2, 3], [5, 0]]


# ------------------------------------------------------------------- gradients


@pytest.mark.parametrize("name", ["inclusive_sum", "exclusive_sum", "inclusive_prod", "exclusive_prod"])
def test_gradcheck_scans_with_zeros(name):
    b = _packed(seed=6)
    x = torch.rand(b.n_samples, dtype=torch.float64) * 2
    x[[1, 4, 8]] = 0.0
    (x,) = _req(x)
    op = getattr(nk, name)
    assert gradcheck(lambda x: op(x, b.packed_info), (x,))
    (y,) = _req(torch.rand(2, 3, 5, dtype=torch.float64))
    assert gradcheck(op, (y,))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("name", ["inclusive_prod", "exclusive_prod", "inclusive_sum", "exclusive_sum"])
def test_scan_vjp_random_cotangents(dtype, name):
    b = ragged_batch([30, 0, 64, 3, 17], dtype=torch.float64, seed=12)
    x = torch.rand(b.n_samples, dtype=torch.float64) * 0.5 + 0.75
    x[::9] = 0.0
    got, want = _vjp_pair(lambda x: getattr(nk, name)(x, b.packed_info),
                          lambda x: getattr(ref, name)(x, b.packed_info), (x,), dtype, seed=13)
    assert_close(got[0], want[0], dtype, name="grad")


def test_exclusive_prod_backward_exact_at_zero_input():
    """d/dx_1 of prod(x_0, x_1, x_2) with x_1 = 0 is x_0 x_2, which a divide-by-input backward loses."""
    x = torch.tensor([0.5, 0.0, 0.25, 2.0], dtype=torch.float64, requires_grad=True)
    y = nk.exclusive_prod(x, torch.tensor([[0, 4]]))
    (g,) = torch.autograd.grad(y[3], x)
    assert g.tolist() == [0.0, 0.5 * 0.25, 0.0, 0.0]
    a = torch.tensor([0.5, 1.0, 0.5], dtype=torch.float64, requires_grad=True)
    w, _ = nk.render_weight_from_alpha(a, torch.tensor([[0, 3]]))
    (g,) = torch.autograd.grad(w[2], a)  # w_2 = (1 - a0)(1 - a1) a2 = 0, but d w_2 / d a1 = -(1 - a0) a2
    assert g.tolist() == [0.0, -0.25, 0.0]

