"""relu_mlp (the NGP field's MLPs as one autograd node) gives bitwise the outputs and gradients
of the nn.Sequential modules it replaces, in the field and over training steps."""

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nerfkern.nerf.fields.fused_mlp import relu_mlp, relu_mlp_with_hidden
from nerfkern.nerf.fields.ngp import NGPField

DTYPES = [torch.float32, torch.float64]


def _rows(n, k, dtype, gen, zeros=True):
    x = torch.randn(n, k, dtype=dtype, generator=gen)
    if zeros and n > 2:
        x[::3] = 0.0  # pre-activations exactly 0: the ReLU's mask at its threshold
    return x


def _modules(widths, dtype, seed):
    torch.manual_seed(seed)
    first = nn.Linear(widths[0], widths[1], bias=False)
    rest = []
    for a, b in zip(widths[1:-1], widths[2:]):
        rest += [nn.ReLU(), nn.Linear(a, b, bias=False)]
    return first.to(dtype), nn.Sequential(*rest).to(dtype)


def _reference(xs, first, rest, sigmoid):
    w, c, z = first.weight, 0, None
    for x in xs:  # F.linear of each part of the first weight, added left to right (NGPField._color)
        t = F.linear(x, w if len(xs) == 1 else w[:, c:c + x.shape[1]])
        z = t if z is None else z + t
        c += x.shape[1]
    y = rest(z)
    return torch.sigmoid(y) if sigmoid else y


CASES = {  # parts' widths, layer widths, sigmoid: the density network, the colour network, with appearance
    "density": ((24,), (24, 64, 16), False),
    "colour": ((16, 16), (32, 64, 64, 3), True),
    "appearance": ((16, 9, 4), (29, 32, 32, 3), True),
    "one layer": ((5,), (5, 7), False),
}


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("n", [0, 1, 7, 500])
def test_relu_mlp_is_bitwise_the_modules(dtype, case, n):
    parts, widths, sigmoid = CASES[case]
    first, rest = _modules(widths, dtype, seed=n)
    gen = torch.Generator().manual_seed(n + 1)
    xs = [_rows(n, k, dtype, gen).requires_grad_(j != 1) for j, k in enumerate(parts)]  # part 1: no gradient
    cot = torch.randn(n, widths[-1], dtype=dtype, generator=gen)
    params = [first.weight] + [m.weight for m in rest if isinstance(m, nn.Linear)]
    wrt = params + [x for x in xs if x.requires_grad]
    want = _reference(xs, first, rest, sigmoid)
    got = relu_mlp(xs, first.weight, params[1:], sigmoid=sigmoid)
    assert torch.equal(got, want) and got.dtype == dtype and got.shape == (n, widths[-1])
    g_want = torch.autograd.grad(want, wrt, cot)
    g_got = torch.autograd.grad(got, wrt, cot)
    for a, b in zip(g_got, g_want):
        assert a.shape == b.shape and torch.equal(a, b)
    if n == 500:
        assert any(float(g.abs().sum()) > 0 for g in g_got)
        with torch.no_grad():  # without gradients: the same values
            assert torch.equal(relu_mlp(xs, first.weight, params[1:], sigmoid=sigmoid), want)


@pytest.mark.parametrize("dtype", DTYPES)
def test_given_hidden_is_used_as_it_is(dtype):
    """With the hidden activations and output given, the forward returns them and the backward
    reads them (a changed activation changes the weight gradient): nothing is recomputed; given
    the values the function computes itself, everything equals relu_mlp's."""
    first, rest = _modules((24, 32, 16), dtype, seed=3)
    gen = torch.Generator().manual_seed(4)
    x = _rows(300, 24, dtype, gen).requires_grad_()
    cot = torch.randn(300, 16, dtype=dtype, generator=gen)
    w = [first.weight, rest[1].weight]
    y0 = relu_mlp([x], w[0], w[1:])
    g0 = torch.autograd.grad(y0, [x, *w], cot)
    y1, hidden = relu_mlp_with_hidden([x], w[0], w[1:])
    assert len(hidden) == 1 and hidden[0].shape == (300, 32) and not hidden[0].requires_grad
    assert torch.equal(y1, y0)
    assert all(torch.equal(a, b) for a, b in zip(torch.autograd.grad(y1, [x, *w], cot), g0))
    y2, _ = relu_mlp_with_hidden([x], w[0], w[1:], given=(hidden, y1.detach()))
    assert torch.equal(y2, y0)
    assert all(torch.equal(a, b) for a, b in zip(torch.autograd.grad(y2, [x, *w], cot), g0))
    other = (hidden[0] * 2,)
    y3, _ = relu_mlp_with_hidden([x], w[0], w[1:], given=(other, y1.detach()))
    g3 = torch.autograd.grad(y3, [x, *w], cot)
    assert torch.equal(y3, y0) and not torch.equal(g3[2], g0[2])
    with pytest.raises(ValueError, match="given"):
        relu_mlp_with_hidden([x], w[0], w[1:], given=((hidden[0][:10],), y1))


def test_relu_mlp_checks():
    x, w0, w1 = torch.zeros(4, 3), torch.zeros(5, 3), torch.zeros(2, 5)
    with pytest.raises(ValueError, match="input part"):
        relu_mlp([x, torch.zeros(3, 2)], torch.zeros(5, 5))
    with pytest.raises(ValueError, match="first weight"):
        relu_mlp([x], torch.zeros(5, 4))
    with pytest.raises(ValueError, match="chain"):
        relu_mlp([x], w0, [torch.zeros(2, 4)])
    with pytest.raises(ValueError, match="at least one"):
        relu_mlp([], w0)
    assert relu_mlp([x], w0, [w1]).shape == (4, 2)
    xg = torch.randn(4, 3, requires_grad=True)
    (g,) = torch.autograd.grad(relu_mlp([xg], torch.randn(5, 3), [torch.randn(2, 5)]).sum(), xg, create_graph=True)
    with pytest.raises(RuntimeError):  # first derivatives only
        g.sum().backward()
    with pytest.raises(TypeError, match="fused_mlp"):
        NGPField((-1, -1, -1, 1, 1, 1), fused_mlp=1)


# ------------------------------------------------------------------ the field

BOX = (-1.0, -0.5, -1.5, 1.0, 1.5, 0.5)


def _field(dtype, fused, **kw):
    torch.manual_seed(0)
    f = NGPField(BOX, n_levels=4, n_features_per_level=2, log2_hashmap_size=10, base_resolution=4,
                 max_resolution=32, width=16, fused_mlp=fused, **kw).to(dtype)
    with torch.no_grad():
        f.encoding.table.uniform_(-1.0, 1.0)
        if f.appearance_dim:
            f.appearance.weight.normal_()
    return f


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("layout", ["packed", "appearance", "batched"])
def test_field_outputs_and_gradients_are_bitwise_the_modules(dtype, layout):
    kw = dict(appearance_dim=3, n_images=4) if layout == "appearance" else {}
    gen = torch.Generator().manual_seed(1)
    lo, hi = torch.tensor(BOX[:3], dtype=dtype), torch.tensor(BOX[3:], dtype=dtype)
    shape = (20, 8) if layout == "batched" else (160,)
    x = (lo + torch.rand(*shape, 3, dtype=dtype, generator=gen) * 1.2 * (hi - lo)).requires_grad_()
    d = torch.randn(*(shape[:1] + (1,) if layout == "batched" else shape), 3, dtype=dtype, generator=gen)
    ids = torch.arange(160) % 4 if layout == "appearance" else None
    cot = (torch.randn(*shape, 3, dtype=dtype, generator=gen), torch.randn(*shape, dtype=dtype, generator=gen))
    runs = []
    for fused in (False, True):
        f = _field(dtype, fused, **kw)
        rgb, sigma = f(x, d, image_ids=ids)
        params = [p for _, p in sorted(f.named_parameters())]
        grads = torch.autograd.grad((rgb * cot[0]).sum() + (sigma * cot[1]).sum(), params + [x])
        runs.append((rgb.detach(), sigma.detach(), grads, f.density(x).detach()))
    (ra, sa, ga, da), (rb, sb, gb, db) = runs
    assert torch.equal(ra, rb) and torch.equal(sa, sb) and torch.equal(da, db)
    assert len(ga) == len(gb) and all(torch.equal(a, b) for a, b in zip(ga, gb))
    assert float(ga[-1].abs().sum()) > 0 and (sa == 0).any()  # gradients reach x; some points outside the box


def test_training_steps_are_bitwise_the_modules():
    """Adam steps of the occupancy-grid model with the fused MLPs and with the modules: the same
    losses, colours, sample counts and parameters, bit for bit."""
    from tests.test_nerf_encoding_reuse import _model, _rays

    runs = []
    for fused in (False, True):
        torch.manual_seed(0)
        m = _model()
        m.field.fused_mlp = fused
        m.train()
        opt = torch.optim.Adam(m.parameters(), lr=1e-2, eps=1e-15)
        rec = []
        for step in range(4):
            m.before_step(step)
            o, d = _rays(seed=step)
            torch.manual_seed(100 + step)
            out = m(o, d, perturb=True)
            loss = ((out.final.rgb - 0.25) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            rec.append((loss.detach(), out.final.rgb.detach(), out.stats.samples))
            opt.step()
        runs.append((rec, [p.detach().clone() for p in m.parameters()]))
    (a, pa), (b, pb) = runs
    assert all(r[2] > 0 for r in a)
    for ra, rb in zip(a, b):
        assert torch.equal(ra[0], rb[0]) and torch.equal(ra[1], rb[1]) and ra[2] == rb[2]
    assert all(torch.equal(x, y) for x, y in zip(pa, pb))


# ------------------------------------------------------------------ the density network's values handed on


def _bound(x, w):
    """2 gamma_K sum_k |w_k x_k| per output: how far two orders of one dot product's sum can fall apart."""
    k = x.shape[1]
    u = torch.finfo(x.dtype).eps / 2
    return 2 * (k * u / (1 - k * u)) * (x.abs() @ w.abs().t())


@pytest.mark.parametrize("dtype", DTYPES)
def test_handed_on_density_values_give_the_fields_outputs_and_gradients(dtype):
    f = _field(dtype, True)
    gen = torch.Generator().manual_seed(2)
    lo, hi = torch.tensor(BOX[:3], dtype=dtype), torch.tensor(BOX[3:], dtype=dtype)
    x = lo + torch.rand(203, 3, dtype=dtype, generator=gen) * (hi - lo)
    d = torch.randn(203, 3, dtype=dtype, generator=gen)
    cot = (torch.randn(203, 3, dtype=dtype, generator=gen), torch.randn(203, dtype=dtype, generator=gen))
    with torch.no_grad():
        sigma0, enc = f.density_and_encoding(x)
    assert isinstance(enc, tuple) and [list(t.shape) for t in enc] == [[203, 8], [203, 16], [203, 16]]
    assert torch.equal(sigma0, f.density(x))
    params = [p for _, p in sorted(f.named_parameters())]
    runs = []
    for given in (None, enc, enc[0]):  # nothing, the tuple, the hash-grid encoding alone
        rgb, sigma = f(x, d, encoding=given)
        grads = torch.autograd.grad((rgb * cot[0]).sum() + (sigma * cot[1]).sum(), params)
        runs.append((rgb, sigma, grads))
    for rgb, sigma, grads in runs[1:]:  # the same rows: bit for bit
        assert torch.equal(rgb, runs[0][0]) and torch.equal(sigma, runs[0][1])
        assert all(torch.equal(a, b) for a, b in zip(grads, runs[0][2]))
    # rows of the tuple at a subset of the points: within a dot product's rounding of recomputing them
    keep = torch.arange(0, 203, 3)  # 68 rows: not a multiple of 4
    rows = tuple(t.index_select(0, keep) for t in enc)
    w1, w2 = f.density_mlp[0].weight.detach(), f.density_mlp[2].weight.detach()
    with torch.no_grad():
        pre = rows[0].mm(w1.t())
        assert ((rows[1] - pre.relu()).abs() <= _bound(rows[0], w1)).all()
        assert ((rows[2] - rows[1].mm(w2.t())).abs() <= _bound(rows[1], w2)).all()
        rgb, sigma = f(x[keep], d[keep], encoding=rows)
        want_rgb, want_sigma = f(x[keep], d[keep])
    assert torch.allclose(rgb, want_rgb, rtol=0, atol=100 * torch.finfo(dtype).eps)
    assert torch.allclose(sigma, want_sigma, rtol=100 * torch.finfo(dtype).eps, atol=0)
    with pytest.raises(ValueError, match="tuple"):
        f(x, d, encoding=(enc[0], enc[1][:, :3], enc[2]))
    f.reuse_density_mlp = False
    with torch.no_grad():
        assert isinstance(f.density_and_encoding(x)[1], Tensor)


def test_sampler_hands_on_the_kept_rows_of_each_tensor():
    from tests.test_nerf_encoding_reuse import _model, _rays

    m = _model()
    o, d = _rays()
    torch.manual_seed(5)
    s = m.sampler.sample(m.rays(o, d), m.field, m.renderer, perturb=True).samples
    assert isinstance(s.encoding, tuple) and len(s.encoding) == 3
    assert [list(t.shape) for t in s.encoding] == [[s.count, 8], [s.count, 16], [s.count, 16]]
    with torch.no_grad():
        _, enc = m.field.density_and_encoding(s.positions)
    assert torch.equal(s.encoding[0], enc[0])  # the hash grid: per point, bit for bit
    for got, want in zip(s.encoding[1:], enc[1:]):  # the density network's rows: within rounding
        assert torch.allclose(got, want, rtol=1e-5, atol=1e-6)
    m.field.reuse_density_mlp = False
    torch.manual_seed(5)
    b = m.sampler.sample(m.rays(o, d), m.field, m.renderer, perturb=True).samples
    assert torch.equal(b.encoding, s.encoding[0])
