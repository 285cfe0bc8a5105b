"""positional_encoding: values vs the twin, layout, accuracy at high frequency, gradients, opcheck, compile."""

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import nerfkern
import nerfkern.reference as reference
from nerfkern.encoding import encoding_dim
from nerfkern.testing import assert_close, tolerance


def _points(shape, dtype=torch.float64, device="cpu", scale=4.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    return ((torch.rand(shape, generator=g, dtype=torch.float64) * 2 - 1) * scale).to(device=device, dtype=dtype)


def _naive(x, num_freqs, include_input=True):
    """The article's listing, without argument reduction (for the accuracy comparison)."""
    out = [x] if include_input else []
    for k in range(num_freqs):
        out += [torch.sin(2.0**k * math.pi * x), torch.cos(2.0**k * math.pi * x)]
    return torch.cat(out, -1)


def test_golden_layout_frequency_blocks():
    x = torch.tensor([[0.25, -0.5, 1.0]], dtype=torch.float64)
    got = nerfkern.positional_encoding(x, 2)
    expect = [0.25, -0.5, 1.0]
    for k in range(2):
        expect += [math.sin(2**k * math.pi * v) for v in (0.25, -0.5, 1.0)]
        expect += [math.cos(2**k * math.pi * v) for v in (0.25, -0.5, 1.0)]
    assert got.shape == (1, 15)
    assert torch.allclose(got, torch.tensor([expect], dtype=torch.float64), rtol=0, atol=1e-15)
    no_input = nerfkern.positional_encoding(x, 2, include_input=False)
    assert torch.equal(no_input, got[:, 3:])
    assert encoding_dim(3, 10) == 63 and encoding_dim(3, 4) == 27 and encoding_dim(3, 10, False) == 60


@pytest.mark.parametrize("shape", [(7, 3), (2, 5, 3), (11, 1), (4, 2), (0, 3), (3,)])
# (0, False) is the empty encoding, rejected (see test_validation)
@pytest.mark.parametrize("num_freqs, include_input",
                         [(n, inc) for n in (0, 1, 4, 10) for inc in (True, False) if n or inc])
def test_matches_twin(device, dtype, shape, num_freqs, include_input):
    x = _points(shape, dtype, device)
    got = nerfkern.positional_encoding(x, num_freqs, include_input)
    want = reference.positional_encoding(x.double(), num_freqs, include_input)
    assert got.dtype == dtype and got.device == x.device
    assert got.shape == (*shape[:-1], encoding_dim(shape[-1], num_freqs, include_input))
    assert_close(got, want, dtype)


def test_non_contiguous_input():
    x = _points((6, 8), torch.float32)[:, ::2][:, 1:]  # [6, 3] with stride 2
    assert not x.is_contiguous()
    assert_close(nerfkern.positional_encoding(x, 6), reference.positional_encoding(x.double(), 6), torch.float32)


@given(n=st.integers(0, 40), dim=st.integers(1, 4), num_freqs=st.integers(0, 12), inc=st.booleans(),
       scale=st.sampled_from([1e-3, 1.0, 4.0, 300.0]), seed=st.integers(0, 2**16))
def test_matches_twin_property(n, dim, num_freqs, inc, scale, seed):
    if num_freqs == 0 and not inc:
        return
    x = _points((n, dim), torch.float64, scale=scale, seed=seed)
    for dtype in (torch.float64, torch.float32):
        xd = x.to(dtype)
        assert_close(nerfkern.positional_encoding(xd, num_freqs, inc),
                     reference.positional_encoding(xd.double(), num_freqs, inc), dtype)


def test_float32_accuracy_at_high_frequency():
    """The accuracy note: float32 vs the float64 encoding of the same float32 inputs.

    Exact argument reduction in float64 and one final rounding keep every frequency accurate
    (documented bound 6e-8, half a float32 ulp at 1; measured 3.0e-8), where the naive float32
    ``sin(2^k pi x)`` errs by ~ulp(2^k pi x).
    """
    x = _points((20000, 3), torch.float32, scale=4.0, seed=1)
    exact = reference.positional_encoding(x.double(), 16)
    fused_err = (nerfkern.positional_encoding(x, 16).double() - exact).abs().max().item()
    naive_err = (_naive(x, 16).double() - exact).abs().max().item()
    twin32_err = (reference.positional_encoding(x, 16).double() - exact).abs().max().item()
    assert fused_err <= tolerance(torch.float32).atol
    assert fused_err <= 6e-8 and twin32_err < 1e-6
    assert naive_err > 1e-3  # sin(2^15 pi x) at |x| ~ 4: the naive argument is off by ~0.03
    x1 = torch.full((1, 1), 1.0 - 2.0**-20)  # the brief's case: sin(2^9 pi x) for x ~ 1
    e9 = nerfkern.positional_encoding(x1, 10, include_input=False)[0, 18].double()
    assert abs(e9.item() - math.sin(2**9 * math.pi * float(x1))) < 2e-7


@pytest.mark.parametrize("dim", [1, 2, 3, 4, 5])  # D == 3 and the generic kernel pair
def test_gradcheck_float64(dim):
    x = _points((5, dim), torch.float64, scale=1.5).requires_grad_()
    for num_freqs, inc in ((4, True), (3, False), (0, True)):
        assert torch.autograd.gradcheck(lambda v: nerfkern.positional_encoding(v, num_freqs, inc), (x,),
                                        eps=1e-6, atol=1e-8, rtol=1e-6)


@pytest.mark.parametrize("dim, include_input", [(3, True), (1, True), (2, False), (4, True), (5, False)])
def test_gradient_matches_twin(device, dtype, dim, include_input):
    x = _points((64, dim), dtype, device, scale=2.0)
    width = dim * (2 * 10 + include_input)
    g = torch.randn(64, width, generator=torch.Generator().manual_seed(2), dtype=torch.float64).to(device)
    xr = x.double().requires_grad_()
    (want,) = torch.autograd.grad(reference.positional_encoding(xr, 10, include_input), xr, g)
    xk = x.clone().requires_grad_()
    (got,) = torch.autograd.grad(nerfkern.positional_encoding(xk, 10, include_input), xk, g.to(dtype))
    # the gradient is a sum of 2L terms of size up to 2^(L-1) pi |g|: compare on its own scale
    assert_close(got, want, dtype)


def test_backward_through_batched_shape_and_unused_output():
    x = _points((2, 4, 3), torch.float32).requires_grad_()
    y = nerfkern.positional_encoding(x, 3)
    y[..., 5].sum().backward()  # only one column receives a gradient
    xr = x.detach().double().requires_grad_()
    reference.positional_encoding(xr, 3)[..., 5].sum().backward()
    assert_close(x.grad, xr.grad, torch.float32)


def test_compile_fullgraph_matches_eager():
    lin = torch.nn.Linear(63, 4).double()
    x = _points((32, 3), torch.float64).requires_grad_()

    def f(x):
        return lin(nerfkern.positional_encoding(x, 10)).square().sum()

    torch._dynamo.reset()
    got = torch.compile(f, fullgraph=True)(x)
    (g_got,) = torch.autograd.grad(got, x)
    want = f(x)
    (g_want,) = torch.autograd.grad(want, x)
    assert torch.allclose(got, want, rtol=1e-12) and torch.allclose(g_got, g_want, rtol=1e-12, atol=1e-12)


def test_validation():
    x = torch.zeros(4, 3)
    with pytest.raises(TypeError, match="x must be"):
        nerfkern.positional_encoding([[0.0, 0.0, 0.0]], 2)
    with pytest.raises(TypeError, match="x must be float32 or float64"):
        nerfkern.positional_encoding(torch.zeros(4, 3, dtype=torch.int64), 2)
    with pytest.raises(ValueError, match="x must have shape"):
        nerfkern.positional_encoding(torch.zeros(4, 0), 2)
    with pytest.raises(ValueError, match="x must have shape"):
        nerfkern.positional_encoding(torch.tensor(1.0), 2)
    with pytest.raises(TypeError, match="num_freqs must be an int"):
        nerfkern.positional_encoding(x, 2.0)
    with pytest.raises(TypeError, match="num_freqs must be an int"):
        nerfkern.positional_encoding(x, True)
    with pytest.raises(ValueError, match="num_freqs"):
        nerfkern.positional_encoding(x, -1)
    with pytest.raises(ValueError, match="num_freqs"):
        nerfkern.positional_encoding(x, 61)
    with pytest.raises(TypeError, match="include_input must be a bool"):
        nerfkern.positional_encoding(x, 2, 1)
    with pytest.raises(ValueError, match="empty encoding"):
        nerfkern.positional_encoding(x, 0, False)
