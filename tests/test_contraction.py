"""contract / SceneContraction: hand-computed values, nerfstudio's formula, the twin, the Jacobian
(inside, outside, at |x| = 1, at x = 0, at L-inf ties), huge and infinite inputs, validation."""

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import nerfkern
import nerfkern.reference as reference
from nerfkern.contraction import SceneContraction
from nerfkern.testing import assert_close

INF = math.inf
ORDERS = [INF, 2]


def _points(n, dtype=torch.float64, device="cpu", seed=0, scale=3.0):
    """Points in every regime: inside the unit ball, around |x| = 1, far out (log-uniform radii)."""
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    r = torch.exp(torch.empty(n, 1, dtype=torch.float64).uniform_(-3.0, math.log(scale) + 3.0, generator=g))
    return (d / d.norm(dim=-1, keepdim=True) * r).to(device=device, dtype=dtype)


def _nerfstudio(x, order):
    """nerfstudio's SceneContraction.forward, as it is written there (torch.linalg.norm, torch.where)."""
    mag = torch.linalg.norm(x, ord=order, dim=-1)[..., None]
    return torch.where(mag < 1, x, (2 - (1 / mag)) * (x / mag))


def _norm(y, order):
    return torch.linalg.vector_norm(y, ord=INF if order == INF else 2, dim=-1)


def test_golden_values():
    """Hand-computed: L-inf |(4, 2, 0)| = 4 -> (2 - 1/4) (1, 1/2, 0); L2 |(3, 4, 0)| = 5 -> 1.8 (0.6, 0.8, 0)."""
    x = torch.tensor([[0.5, -0.25, 0.0], [4.0, 2.0, 0.0], [-4.0, 0.0, 1.0], [0.0, 0.0, 0.0], [1.0, 0.5, -1.0],
                      [0.75, -0.75, 0.5]], dtype=torch.float64)
    want = [[0.5, -0.25, 0.0], [1.75, 0.875, 0.0], [-1.75, 0.0, 0.4375], [0.0, 0.0, 0.0], [1.0, 0.5, -1.0],
            [0.75, -0.75, 0.5]]
    assert nerfkern.contract(x).tolist() == want
    assert nerfkern.contract(x, INF).tolist() == want
    x2 = torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, -2.0], [0.6, 0.0, 0.8], [0.3, 0.4, 0.0], [8.0, 0.0, 6.0]],
                      dtype=torch.float64)
    got = nerfkern.contract(x2, order=2)
    assert_close(got, torch.tensor([[1.08, 1.44, 0.0], [0.0, 0.0, -1.5], [0.6, 0.0, 0.8], [0.3, 0.4, 0.0],
                                    [1.52, 0.0, 1.14]], dtype=torch.float64), torch.float64)
    assert got[1].tolist() == [0.0, 0.0, -1.5] and got[3].tolist() == [0.3, 0.4, 0.0]
    assert torch.equal(nerfkern.contract(x2, order=None), got)
    assert torch.equal(nerfkern.contract(x2, order=2.0), got)


@pytest.mark.parametrize("order", ORDERS)
def test_matches_nerfstudio_formula(order):
    x = _points(2000, seed=1)
    assert_close(nerfkern.contract(x, order), _nerfstudio(x, order), torch.float64)
    assert_close(SceneContraction(order)(x), _nerfstudio(x, order), torch.float64)


@pytest.mark.parametrize("order", ORDERS)
def test_matches_twin(device, dtype, order):
    x = _points(3001, dtype, device, seed=2)
    got = nerfkern.contract(x, order)
    want = reference.contract(x.double(), order)
    assert got.shape == x.shape and got.dtype == dtype and got.device == x.device
    assert_close(got, want, dtype)
    if dtype == torch.float32:  # the documented bound
        assert (got.double().cpu() - want.cpu()).abs().max().item() <= 2.0**-21 * 2


@pytest.mark.parametrize("order", ORDERS)
def test_leading_shapes_empty_and_non_contiguous(order):
    x = _points(60, seed=3)
    flat = nerfkern.contract(x, order)
    assert torch.equal(nerfkern.contract(x.reshape(3, 4, 5, 3), order), flat.reshape(3, 4, 5, 3))
    assert torch.equal(nerfkern.contract(x[7], order), flat[7])  # a single point [3]
    assert nerfkern.contract(torch.zeros(0, 3), order).shape == (0, 3)
    assert nerfkern.contract(torch.zeros(2, 0, 3), order).shape == (2, 0, 3)
    buf = torch.zeros(60, 6, dtype=torch.float64)
    buf[:, ::2] = x
    assert not buf[:, ::2].is_contiguous()
    assert torch.equal(nerfkern.contract(buf[:, ::2], order), flat)
    xt = x.reshape(2, 30, 3).transpose(0, 1)
    assert torch.equal(nerfkern.contract(xt, order), flat.reshape(2, 30, 3).transpose(0, 1))


@pytest.mark.parametrize("order", ORDERS)
def test_output_in_the_contracted_space_and_radially_monotone(order):
    """|contract(x)| = 2 - 1/|x| outside: below 2, increasing in |x|; the direction is kept."""
    x = _points(5000, seed=4, scale=1e6)
    y = nerfkern.contract(x, order)
    nx, ny = _norm(x, order), _norm(y, order)
    assert (ny <= 2.0).all() and (ny < 2.0)[nx < 1e15].all()
    outside = nx >= 1
    assert_close(ny[outside], 2.0 - 1.0 / nx[outside], torch.float64)
    assert torch.equal(y[~outside], x[~outside])
    cos = (x * y).sum(-1) / (x.norm(dim=-1) * y.norm(dim=-1))
    assert (cos > 1 - 1e-12).all()
    r = torch.tensor([0.0, 0.5, 0.999, 1.0, 1.001, 2.0, 10.0, 1e3, 1e8], dtype=torch.float64)
    line = nerfkern.contract(r[:, None] * torch.tensor([[0.6, -0.8, 0.0]], dtype=torch.float64) /
                             (0.8 if order == INF else 1.0), order)
    assert (_norm(line, order).diff() > 0).all()


@pytest.mark.parametrize("order", ORDERS)
def test_gradcheck(order):
    """Away from ties, inside and outside; float64."""
    x = _points(24, seed=5).requires_grad_()
    assert torch.autograd.gradcheck(lambda v: nerfkern.contract(v, order), (x,), eps=1e-7, atol=1e-8, rtol=1e-6)


@pytest.mark.parametrize("order", ORDERS)
def test_gradient_matches_twin_and_nerfstudio_random_cotangents(device, dtype, order):
    x0 = _points(2049, seed=6)
    cot = torch.randn(2049, 3, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    x = x0.to(device, dtype).requires_grad_()
    (got,) = torch.autograd.grad(nerfkern.contract(x, order), x, cot.to(device, dtype))
    xr = x0.clone().requires_grad_()
    (want,) = torch.autograd.grad(reference.contract(xr, order), xr, cot)
    assert_close(got, want, dtype)
    xn = x0.clone().requires_grad_()
    (ns,) = torch.autograd.grad(_nerfstudio(xn, order), xn, cot)
    assert_close(want, ns, torch.float64)


def _jacobian(x, order):
    return torch.autograd.functional.jacobian(lambda v: nerfkern.contract(v, order), x)


@pytest.mark.parametrize("order", ORDERS)
def test_jacobian_closed_form(order):
    """J = r (2 - r) I - 2 r (1 - r) u g^T outside (r = 1/|x|, u = x/|x|, g the norm's gradient)."""
    for p in ([3.0, -1.0, 0.5], [0.2, 5.0, -2.0], [-1.5, 0.3, 1.2], [0.1, -0.2, 7.0]):
        x = torch.tensor(p, dtype=torch.float64)
        n = _norm(x, order).item()
        r, u = 1 / n, x / n
        if order == INF:
            k = int(x.abs().argmax())
            g = torch.zeros(3, dtype=torch.float64)
            g[k] = math.copysign(1.0, p[k])
        else:
            g = u
        want = r * (2 - r) * torch.eye(3, dtype=torch.float64) - 2 * r * (1 - r) * torch.outer(u, g)
        assert_close(_jacobian(x, order), want, torch.float64)


@pytest.mark.parametrize("order", ORDERS)
def test_jacobian_is_identity_at_the_unit_sphere_and_at_zero(order):
    """Inside and at |x| = 1 exactly J = I (the two branches' Jacobians meet there), and the
    one-sided finite differences just outside agree."""
    eye = torch.eye(3, dtype=torch.float64)
    for p in ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.6, -0.8, 0.0], [1.0, 0.5, -0.25], [0.3, -0.2, 0.1]):
        x = torch.tensor(p, dtype=torch.float64)
        if order == 2 and p == [1.0, 0.5, -0.25]:
            continue
        assert torch.equal(_jacobian(x, order), eye), p
    x = torch.tensor([0.6, -0.8, 0.0], dtype=torch.float64) if order == 2 else torch.tensor([1.0, 0.5, -0.25],
                                                                                           dtype=torch.float64)
    outside = _jacobian(x * (1 + 1e-7), order)
    assert (outside - eye).abs().max().item() < 1e-6
    assert not torch.equal(outside, eye)


def test_linf_ties_take_the_mean_subgradient():
    """Where |x_0| = |x_1| = max, the gradient is the mean of the two one-sided gradients (the
    limits from either side of the tie), as torch's amax / vector_norm(ord=inf) give."""
    cot = torch.tensor([0.3, -1.1, 0.7], dtype=torch.float64)
    for p, (i, j) in (([3.0, -3.0, 1.0], (0, 1)), ([-2.0, 0.5, -2.0], (0, 2)), ([0.1, 4.0, 4.0], (1, 2))):
        x = torch.tensor(p, dtype=torch.float64)
        jac = _jacobian(x, INF)
        sides = []
        for k in (i, j):
            xe = x.clone()
            xe[k] *= 1 + 1e-12  # coordinate k alone attains the max
            sides.append(_jacobian(xe, INF))
        assert (jac - (sides[0] + sides[1]) / 2).abs().max().item() < 1e-9
        assert not torch.allclose(sides[0], sides[1])
        xn = x.clone().requires_grad_()
        (ns,) = torch.autograd.grad(_nerfstudio(xn, INF), xn, cot)
        xk = x.clone().requires_grad_()
        (got,) = torch.autograd.grad(nerfkern.contract(xk, INF), xk, cot)
        assert_close(got, ns, torch.float64)
    x = torch.tensor([-2.0, 2.0, 2.0], dtype=torch.float64)  # a three-way tie: a corner of the cube
    sides = []
    for k in range(3):
        xe = x.clone()
        xe[k] *= 1 + 1e-12
        sides.append(_jacobian(xe, INF))
    assert (_jacobian(x, INF) - sum(sides) / 3).abs().max().item() < 1e-9


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("order", ORDERS)
def test_infinite_and_huge_inputs(dtype, order):
    """Infinite coordinates go to the boundary (the limit along the ray), with zero gradient;
    squares that overflow do not; no NaN anywhere."""
    big = torch.finfo(dtype).max
    x = torch.tensor([[INF, 0.0, 0.0], [-INF, 1.0, -2.0], [INF, -INF, 0.0], [INF, INF, -INF], [0.0, 0.0, -INF],
                      [big, big, 0.0], [big / 4, 0.0, 0.0], [1e30, -1e30, 1e25], [3e19, 4e19, 0.0],
                      [-big, big / 2, 0.0]], dtype=dtype)  # the largest finite float is finite: (-2, 1, 0) in L-inf
    y = nerfkern.contract(x, order)
    assert torch.isfinite(y).all()
    s2 = 2.0 if order == INF else math.sqrt(2.0)
    s3 = 2.0 if order == INF else 2.0 / math.sqrt(3.0)
    want_inf = torch.tensor([[2.0, 0.0, 0.0], [-2.0, 0.0, 0.0], [s2, -s2, 0.0], [s3, s3, -s3], [0.0, 0.0, -2.0]],
                            dtype=torch.float64)
    assert_close(y[:5].double(), want_inf, dtype)
    assert_close(y.double(), reference.contract(x.double(), order), dtype)
    assert_close(reference.contract(x, order).double(), reference.contract(x.double(), order), dtype)
    ny = _norm(y.double(), order)
    assert_close(ny, torch.full_like(ny, 2.0), dtype)
    assert_close(y[8].double(), torch.tensor([1.2, 1.6, 0.0] if order == 2 else [1.5, 2.0, 0.0],
                                             dtype=torch.float64), dtype)
    xg = x.clone().requires_grad_()
    (g,) = torch.autograd.grad(nerfkern.contract(xg, order), xg, torch.ones_like(x))
    assert torch.isfinite(g).all() and torch.equal(g[:5], torch.zeros_like(g[:5]))
    assert g[5:].abs().max().item() < 1e-18
    xr = x.clone().requires_grad_()
    (gr,) = torch.autograd.grad(reference.contract(xr, order), xr, torch.ones_like(x))
    assert torch.isfinite(gr).all() and torch.equal(gr[:5], torch.zeros_like(gr[:5]))


@pytest.mark.parametrize("order", ORDERS)
def test_large_finite_gradient_matches_float64(order):
    """Points whose squared norm overflows float32: the float32 gradient is the float64 one."""
    x = torch.tensor([[3e19, 4e19, 1e19], [-2e30, 1e30, 5e29], [1e38, 2e38, -1e38]], dtype=torch.float64)
    cot = torch.tensor([[1.0, -2.0, 0.5], [0.3, 0.3, -1.0], [1.0, 1.0, 1.0]], dtype=torch.float64)
    x32 = x.float().requires_grad_()
    (g32,) = torch.autograd.grad(nerfkern.contract(x32, order), x32, cot.float())
    x64 = x32.detach().double().requires_grad_()
    (g64,) = torch.autograd.grad(nerfkern.contract(x64, order), x64, cot)
    scale = g64.abs().amax(-1, keepdim=True)
    assert ((g32.double() - g64).abs() <= 1e-5 * scale).all() and (scale > 0).all()


@given(n=st.integers(0, 40), order=st.sampled_from(ORDERS), scale=st.sampled_from([1e-2, 1.0, 3.0, 1e4]),
       seed=st.integers(0, 2**16), tie=st.booleans())
def test_matches_twin_property(n, order, scale, seed, tie):
    x = _points(n, seed=seed) * scale
    if tie and n:
        x[:, 1] = -x[:, 0]  # L-inf ties wherever coordinate 2 is not the largest
    assert_close(nerfkern.contract(x, order), reference.contract(x, order), torch.float64)
    cot = torch.randn(n, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    xk, xr = x.clone().requires_grad_(), x.clone().requires_grad_()
    (gk,) = torch.autograd.grad(nerfkern.contract(xk, order), xk, cot)
    (gr,) = torch.autograd.grad(reference.contract(xr, order), xr, cot)
    assert_close(gk, gr, torch.float64)


def test_compile_fullgraph_matches_eager():
    lin = torch.nn.Linear(3, 2).double()
    x = _points(32, seed=8).requires_grad_()

    def f(x):
        return lin(nerfkern.contract(x.reshape(4, 8, 3))).square().sum()

    torch._dynamo.reset()
    got = torch.compile(f, fullgraph=True)(x)
    (g_got,) = torch.autograd.grad(got, x)
    want = f(x)
    (g_want,) = torch.autograd.grad(want, x)
    assert torch.allclose(got, want, rtol=1e-12) and torch.allclose(g_got, g_want, rtol=1e-12, atol=1e-14)


def test_scene_contraction_module():
    """nerfstudio's signature and default: SceneContraction() is the L2 norm."""
    x = _points(50, seed=9)
    assert torch.equal(SceneContraction()(x), nerfkern.contract(x, 2))
    assert torch.equal(SceneContraction(order=float("inf"))(x), nerfkern.contract(x))
    assert torch.equal(nerfkern.SceneContraction(2)(x), nerfkern.contract(x, order=2))
    assert "order=inf" in repr(SceneContraction(order=float("inf")))
    assert list(SceneContraction().parameters()) == []
    with pytest.raises(ValueError, match="order must be"):
        SceneContraction(order=1)
    xg = x.clone().requires_grad_()
    SceneContraction(order=float("inf"))(xg).sum().backward()
    assert xg.grad is not None and torch.isfinite(xg.grad).all()


def test_validation():
    x = torch.rand(4, 3)
    for order in (1, 3.0, 0, -INF, -2):
        with pytest.raises(ValueError, match="order must be float\\('inf'\\)"):
            nerfkern.contract(x, order)
    with pytest.raises(ValueError, match="order"):
        nerfkern.contract(x, float("nan"))
    for order in ("inf", True, [2]):
        with pytest.raises(TypeError, match="order"):
            nerfkern.contract(x, order)
    for shape in ((4, 2), (4,), (2, 3, 4), ()):
        with pytest.raises(ValueError, match="x must have shape \\[\\.\\.\\., 3\\]"):
            nerfkern.contract(torch.zeros(shape), INF)
    with pytest.raises(TypeError, match="x must be float32 or float64"):
        nerfkern.contract(torch.zeros(4, 3, dtype=torch.int64))
    with pytest.raises(TypeError, match="x must be float32 or float64"):
        nerfkern.contract(torch.zeros(4, 3, dtype=torch.float16))
    with pytest.raises(TypeError, match="x must be a torch.Tensor"):
        nerfkern.contract([[0.0, 0.0, 1.0]])


def test_docstring_examples_run():
    import doctest

    import nerfkern.contraction as mod

    result = doctest.testmod(mod, extraglobs={"torch": torch, "contract": mod.contract,
                                              "SceneContraction": SceneContraction})
    assert result.failed == 0 and result.attempted >= 3
