"""spherical_harmonics_encoding: tiny-cuda-nn's constants and signs, 3DGS's eval_sh on unit vectors,
the twin, gradients, validation."""

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import nerfkern
import nerfkern.reference as reference
from nerfkern.testing import assert_close


def _dirs(n, dtype=torch.float64, device="cpu", seed=0, unit=True):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    if unit:
        d = d / d.norm(dim=-1, keepdim=True)
    return d.to(device=device, dtype=dtype)


def _closed_form(x, y, z):
    """The real SH basis from its closed forms (sqrt(k / pi) factors), tiny-cuda-nn's signs."""
    pi = math.pi
    return [
        1 / (2 * math.sqrt(pi)),
        -math.sqrt(3) * y / (2 * math.sqrt(pi)), math.sqrt(3) * z / (2 * math.sqrt(pi)),
        -math.sqrt(3) * x / (2 * math.sqrt(pi)),
        math.sqrt(15) * x * y / (2 * math.sqrt(pi)), -math.sqrt(15) * y * z / (2 * math.sqrt(pi)),
        math.sqrt(5) * (3 * z * z - 1) / (4 * math.sqrt(pi)), -math.sqrt(15) * x * z / (2 * math.sqrt(pi)),
        math.sqrt(15) * (x * x - y * y) / (4 * math.sqrt(pi)),
        math.sqrt(70) * y * (-3 * x * x + y * y) / (8 * math.sqrt(pi)),
        math.sqrt(105) * x * y * z / (2 * math.sqrt(pi)),
        math.sqrt(42) * y * (1 - 5 * z * z) / (8 * math.sqrt(pi)),
        math.sqrt(7) * z * (5 * z * z - 3) / (4 * math.sqrt(pi)),
        math.sqrt(42) * x * (1 - 5 * z * z) / (8 * math.sqrt(pi)),
        math.sqrt(105) * z * (x * x - y * y) / (4 * math.sqrt(pi)),
        math.sqrt(70) * x * (-x * x + 3 * y * y) / (8 * math.sqrt(pi)),
    ]


def _eval_sh_3dgs(d):
    """3D Gaussian Splatting's ``eval_sh`` basis (utils/sh_utils.py constants) on unit vectors."""
    C0 = 0.28209479177387814
    C1 = 0.4886025119029199
    C2 = [1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396]
    C3 = [-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
          1.445305721320277, -0.5900435899266435]
    x, y, z = d.unbind(-1)
    xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
    return torch.stack([
        torch.full_like(x, C0), -C1 * y, C1 * z, -C1 * x,
        C2[0] * xy, C2[1] * yz, C2[2] * (2.0 * zz - xx - yy), C2[3] * xz, C2[4] * (xx - yy),
        C3[0] * y * (3 * xx - yy), C3[1] * xy * z, C3[2] * y * (4 * zz - xx - yy),
        C3[3] * z * (2 * zz - 3 * xx - 3 * yy), C3[4] * x * (4 * zz - xx - yy), C3[5] * z * (xx - yy),
        C3[6] * x * (xx - 3 * yy)], -1)


def test_golden_constants_and_signs():
    """The issue's first entries, every constant correctly rounded, the closed forms at a few
    directions."""
    d = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    out = nerfkern.spherical_harmonics_encoding(d, 2)
    assert out[:, 0].tolist() == [0.28209479177387814] * 3
    assert out[0, 1].item() == -0.4886025119029199 and out[1, 2].item() == 0.4886025119029199
    assert out[2, 3].item() == -0.4886025119029199
    unit = torch.tensor([[1.0, 1.0, 1.0]], dtype=torch.float64)  # x = y = z = 1: each Y_k is its constant
    y = nerfkern.spherical_harmonics_encoding(unit, 4)[0].tolist()
    sp = math.sqrt(math.pi)
    assert y[4] == 1.0925484305920792 == math.sqrt(15) / (2 * sp)  # xy
    assert y[10] == 2.8906114426405543  # sqrt(105) / (2 sqrt(pi)), correctly rounded
    assert y[14] == 0.0 and y[8] == 0.0  # x^2 - y^2
    pts = [(0.6, 0.0, 0.8), (0.0, -0.6, 0.8), (1 / math.sqrt(3),) * 3, (0.36, -0.48, 0.8)]
    got = nerfkern.spherical_harmonics_encoding(torch.tensor(pts, dtype=torch.float64), 4)
    want = torch.tensor([_closed_form(*p) for p in pts], dtype=torch.float64)
    assert_close(got, want, torch.float64)


def _correctly_rounded_constants():
    """The closed-form constants, computed in 40-digit decimal and rounded once to float64."""
    from decimal import Decimal, getcontext

    getcontext().prec = 40
    sp = Decimal("3.141592653589793238462643383279502884197").sqrt()
    r = lambda k, m: float(Decimal(k).sqrt() / (m * sp))  # noqa: E731  sqrt(k) / (m sqrt(pi))
    return {"C0": r(1, 2), "C1": r(3, 2), "C2A": r(15, 2), "C2B": r(45, 4), "C2C": r(5, 4), "C2D": r(15, 4),
            "C3A": r(70, 8), "C3B": r(105, 2), "C3C": r(42, 8), "C3D": r(7, 4), "C3E": r(105, 4)}


def test_every_constant_is_the_correctly_rounded_closed_form():
    """At (1, 1, 1) every Y_k is a constant times an exact small integer, so each constant is
    checked to the last bit (3 sqrt(5) / (4 sqrt(pi)) = sqrt(45) / (4 sqrt(pi)))."""
    c = _correctly_rounded_constants()
    y = nerfkern.spherical_harmonics_encoding(torch.ones(1, 3, dtype=torch.float64), 4)[0].tolist()
    want = [c["C0"], -c["C1"], c["C1"], -c["C1"], c["C2A"], -c["C2A"], c["C2B"] - c["C2C"], -c["C2A"], 0.0,
            -2 * c["C3A"], c["C3B"], -4 * c["C3C"], 2 * c["C3D"], -4 * c["C3C"], 0.0, 2 * c["C3A"]]
    assert y == want
    d = torch.tensor([[0.0, 0.0, 2.0]], dtype=torch.float64)  # Y12 = C3D z (5 z^2 - 3) = 34 C3D, Y6 = 4 C2B - C2C
    y = nerfkern.spherical_harmonics_encoding(d, 4)[0].tolist()
    assert y[12] == 2 * c["C3D"] * 17 and y[6] == 4 * c["C2B"] - c["C2C"] and y[14] == 0.0
    d = torch.tensor([[2.0, 0.0, 1.0]], dtype=torch.float64)  # Y14 = C3E z (x^2 - y^2) = 4 C3E
    assert nerfkern.spherical_harmonics_encoding(d, 4)[0, 14].item() == 4 * c["C3E"]
    assert nerfkern.spherical_harmonics_encoding(d, 4)[0, 8].item() == c["C2D"] * 4


def test_matches_3dgs_eval_sh_on_unit_vectors():
    d = _dirs(500, seed=1)
    assert_close(nerfkern.spherical_harmonics_encoding(d, 4), _eval_sh_3dgs(d), torch.float64)


@pytest.mark.parametrize("degree", [1, 2, 3, 4])
@pytest.mark.parametrize("unit", [True, False])
def test_matches_twin(device, dtype, degree, unit):
    d = _dirs(333, dtype, device, seed=2, unit=unit)
    got = nerfkern.spherical_harmonics_encoding(d, degree)
    want = reference.spherical_harmonics_encoding(d.double(), degree)
    assert got.shape == (333, degree**2) and got.dtype == dtype and got.device == d.device
    assert_close(got, want, dtype)
    if dtype == torch.float32:  # the documented bound
        err = (got.double().cpu() - want.cpu()).abs().max().item()
        assert err <= 2.0**-21 * max(1.0, want.abs().max().item())


def test_degree_prefixes_and_empty():
    d = _dirs(20, seed=3)
    full = nerfkern.spherical_harmonics_encoding(d, 4)
    for degree in (1, 2, 3):
        assert torch.equal(nerfkern.spherical_harmonics_encoding(d, degree), full[:, : degree**2])
    assert nerfkern.spherical_harmonics_encoding(torch.zeros(0, 3), 3).shape == (0, 9)
    buf = torch.zeros(20, 6, dtype=torch.float64)
    buf[:, ::2] = d
    nc = buf[:, ::2]
    assert not nc.is_contiguous()
    assert torch.equal(nerfkern.spherical_harmonics_encoding(nc, 4), full)


@given(n=st.integers(0, 50), degree=st.integers(1, 4), scale=st.sampled_from([1e-3, 1.0, 3.0]),
       seed=st.integers(0, 2**16))
def test_matches_twin_property(n, degree, scale, seed):
    d = _dirs(n, seed=seed, unit=False) * scale
    assert_close(nerfkern.spherical_harmonics_encoding(d, degree), reference.spherical_harmonics_encoding(d, degree),
                 torch.float64)


@pytest.mark.parametrize("degree", [1, 2, 3, 4])
def test_gradcheck(degree):
    d = _dirs(8, seed=4, unit=False).requires_grad_()
    assert torch.autograd.gradcheck(lambda v: nerfkern.spherical_harmonics_encoding(v, degree), (d,), eps=1e-6,
                                    atol=1e-9, rtol=1e-7)


@pytest.mark.parametrize("degree", [2, 3, 4])
def test_gradient_matches_twin_random_cotangents(device, dtype, degree):
    d0 = _dirs(257, seed=5)
    cot = torch.randn(257, degree**2, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    d = d0.to(device, dtype).requires_grad_()
    (got,) = torch.autograd.grad(nerfkern.spherical_harmonics_encoding(d, degree), d, cot.to(device, dtype))
    dr = d0.clone().requires_grad_()
    (want,) = torch.autograd.grad(reference.spherical_harmonics_encoding(dr, degree), dr, cot)
    assert_close(got, want, dtype)


def test_float32_bounds_on_unit_vectors():
    d = _dirs(100000, torch.float32, seed=9)
    want = reference.spherical_harmonics_encoding(d.double(), 4)
    err = (nerfkern.spherical_harmonics_encoding(d, 4).double() - want).abs().max().item()
    assert err <= 2.0**-21 and err > 0  # measured 1.9e-7
    cot = torch.randn(100000, 16, generator=torch.Generator().manual_seed(10))
    x = d.clone().requires_grad_()
    (got,) = torch.autograd.grad(nerfkern.spherical_harmonics_encoding(x, 4), x, cot)
    xr = d.double().requires_grad_()
    (ref,) = torch.autograd.grad(reference.spherical_harmonics_encoding(xr, 4), xr, cot.double())
    ratio = ((got.double() - ref).abs() / cot.double().abs().sum(-1, keepdim=True)).max().item()
    assert ratio <= 2.0**-20  # measured 2.3e-7


def test_degree_one_has_zero_gradient():
    d = _dirs(5, seed=7).requires_grad_()
    nerfkern.spherical_harmonics_encoding(d, 1).sum().backward()
    assert torch.equal(d.grad, torch.zeros_like(d))


def test_compile_fullgraph_matches_eager():
    lin = torch.nn.Linear(16, 2).double()
    d = _dirs(32, seed=8).requires_grad_()

    def f(d):
        return lin(nerfkern.spherical_harmonics_encoding(d, 4)).square().sum()

    torch._dynamo.reset()
    got = torch.compile(f, fullgraph=True)(d)
    (g_got,) = torch.autograd.grad(got, d)
    want = f(d)
    (g_want,) = torch.autograd.grad(want, d)
    assert torch.allclose(got, want, rtol=1e-12) and torch.allclose(g_got, g_want, rtol=1e-12, atol=1e-14)


def test_validation():
    d = torch.rand(4, 3)
    for degree in (0, 5, -1):
        with pytest.raises(ValueError, match="degree must be >= 1 and <= 4"):
            nerfkern.spherical_harmonics_encoding(d, degree)
    for degree in (2.0, True, "2"):
        with pytest.raises(TypeError, match="degree must be an int"):
            nerfkern.spherical_harmonics_encoding(d, degree)
    with pytest.raises(ValueError, match="dirs must have shape \\[N, 3\\]"):
        nerfkern.spherical_harmonics_encoding(torch.rand(4, 2), 2)
    with pytest.raises(ValueError, match="dirs must have shape \\[N, 3\\]"):
        nerfkern.spherical_harmonics_encoding(torch.rand(2, 4, 3), 2)
    with pytest.raises(TypeError, match="dirs must be float32 or float64"):
        nerfkern.spherical_harmonics_encoding(torch.zeros(4, 3, dtype=torch.int32), 2)
    with pytest.raises(TypeError, match="dirs must be a torch.Tensor"):
        nerfkern.spherical_harmonics_encoding([[0.0, 0.0, 1.0]], 2)
