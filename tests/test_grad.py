"""Gradients: float64 gradcheck of every differentiable op through every output, and
vector-Jacobian products with random cotangents against the reference (never just .sum())."""

import pytest
import torch
from torch.autograd import gradcheck

import nerfkern as nk
import nerfkern.reference as ref
from nerfkern.testing import assert_close, ragged_batch

COUNTS = [4, 0, 7, 1, 5]


def _packed(seed=0, **kw):
    return ragged_batch(COUNTS, dtype=torch.float64, seed=seed, sigma_max=3.0, **kw)


def _req(*xs):
    return [x.detach().clone().requires_grad_() for x in xs]


@pytest.mark.parametrize("eps", [0.0, 0.2])
def test_gradcheck_volume_render_packed(eps):
    b = _packed()
    ts, te, s, rgb = _req(b.t_starts, b.t_ends, b.sigmas, b.rgbs)
    bg = torch.tensor([0.3, 0.2, 0.9], dtype=torch.float64, requires_grad=True)
    fn = lambda ts, te, s, rgb, bg: tuple(  # noqa: E731
        nk.volume_render(ts, te, s, rgb, packed_info=b.packed_info, background=bg, early_stop_eps=eps))
    assert gradcheck(fn, (ts, te, s, rgb, bg))


def test_gradcheck_volume_render_batched_and_ray_indices():
    b = ragged_batch([6] * 4, dtype=torch.float64, seed=1, sigma_max=3.0)
    ts, te, s, rgb = _req(*b.batched())
    bg = torch.rand(4, 3, dtype=torch.float64, requires_grad=True)
    assert gradcheck(lambda s, rgb, bg: tuple(nk.volume_render(ts.detach(), te.detach(), s, rgb, background=bg)),
                     (s, rgb, bg))
    p = _packed(seed=2)
    s2, rgb2 = _req(p.sigmas, p.rgbs)
    assert gradcheck(lambda s, r: tuple(nk.volume_render(p.t_starts, p.t_ends, s, r, ray_indices=p.ray_indices,
                                                         n_rays=p.n_rays)), (s2, rgb2))


def test_gradcheck_quadrature():
    g = torch.Generator().manual_seed(3)
    t = torch.sort(torch.rand(3, 6, generator=g, dtype=torch.float64) * 4, -1).values.requires_grad_()
    sigma = (torch.rand(3, 6, 1, generator=g, dtype=torch.float64) * 2).requires_grad_()
    rgb = torch.rand(3, 6, 3, generator=g, dtype=torch.float64, requires_grad=True)
    for white in (False, True):
        assert gradcheck(lambda r, s: nk.volume_render_quadrature(r, s, t.detach(), white), (rgb, sigma))
    # t_vals too (the last interval is 1e10: keep the step small relative to it)
    assert gradcheck(lambda tv: nk.volume_render_quadrature(rgb.detach(), sigma.detach(), tv)[:3], (t,), eps=1e-7)


@pytest.mark.parametrize("name", ["render_transmittance_from_density", "render_weight_from_density"])
def test_gradcheck_density_family(name):
    b = _packed(seed=4)
    ts, te, s = _req(b.t_starts, b.t_ends, b.sigmas)
    prefix = torch.rand(b.n_samples, dtype=torch.float64, requires_grad=True)
    op = getattr(nk, name)
    assert gradcheck(lambda ts, te, s, p: op(ts, te, s, b.packed_info, prefix_trans=p), (ts, te, s, prefix))


@pytest.mark.parametrize("name", ["render_transmittance_from_alpha", "render_weight_from_alpha"])
def test_gradcheck_alpha_family_including_opaque_samples(name):
    b = _packed(seed=5)
    a = b.alphas().clone()
    a[[0, 5, 9]] = 1.0  # alpha == 1: nerfacc's division-based backward is wrong here
    a[[2, 6]] = 0.0
    (a,) = _req(a)
    op = getattr(nk, name)
    previous = nk.set_value_checks(False)  # finite differences step outside [0, 1]
    try:
        assert gradcheck(lambda a: op(a, ray_indices=b.ray_indices, n_rays=b.n_rays), (a,))
    finally:
        nk.set_value_checks(previous)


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


def test_gradcheck_accumulate():
    b = _packed(seed=7)
    w, v = _req(b.sigmas, torch.randn(b.n_samples, 4, dtype=torch.float64))
    assert gradcheck(lambda w, v: nk.accumulate_along_rays(w, v, b.ray_indices, b.n_rays), (w, v))
    assert gradcheck(lambda w: nk.accumulate_along_rays(w, None, packed_info=b.packed_info), (w,))
    wb, vb = _req(torch.rand(3, 5, dtype=torch.float64), torch.rand(3, 5, 2, dtype=torch.float64))
    assert gradcheck(lambda w, v: nk.accumulate_along_rays(w, v), (wb, vb))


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


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("eps", [0.0, 1e-2])
def test_volume_render_vjp_random_cotangents(dtype, eps):
    b = ragged_batch([30, 0, 64, 3, 17, 128], dtype=torch.float64, seed=8, sigma_max=5.0)
    bg = torch.rand(b.n_rays, 3, dtype=torch.float64)
    kw = dict(packed_info=b.packed_info, early_stop_eps=eps)
    got, want = _vjp_pair(lambda *x: nk.volume_render(*x[:4], background=x[4], **kw),
                          lambda *x: ref.volume_render(*x[:4], background=x[4], **kw),
                          (b.t_starts, b.t_ends, b.sigmas, b.rgbs, bg), dtype, seed=9)
    for name, g, w in zip(["t_starts", "t_ends", "sigmas", "rgbs", "background"], got, want):
        assert_close(g, w, dtype, name=f"grad {name}")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
def test_density_family_vjp_random_cotangents(dtype):
    b = ragged_batch([30, 0, 64, 3, 17], dtype=torch.float64, seed=10, sigma_max=5.0)
    got, want = _vjp_pair(nk.render_weight_from_density, ref.render_weight_from_density,
                          (b.t_starts, b.t_ends, b.sigmas), dtype, seed=11, packed_info=b.packed_info)
    for g, w in zip(got, want):
        assert_close(g, w, dtype, name="grad")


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


def test_weights_gradient_reaches_sigmas():
    """A loss on the weights alone (as distortion losses are) back-propagates to sigmas."""
    b = _packed(seed=14)
    (s,) = _req(b.sigmas)
    w = nk.volume_render(b.t_starts, b.t_ends, s, b.rgbs, packed_info=b.packed_info).weights
    (g,) = torch.autograd.grad((w * w).sum() + w[3], s)
    (sr,) = _req(b.sigmas)
    wr = ref.volume_render(b.t_starts, b.t_ends, sr, b.rgbs, packed_info=b.packed_info).weights
    (gr,) = torch.autograd.grad((wr * wr).sum() + wr[3], sr)
    assert g.abs().sum() > 0
    assert_close(g, gr)


@pytest.mark.parametrize("used", ["colors", "opacities", "depths", "weights"])
def test_single_used_output_gradients(used):
    """Unused outputs get no cotangent (not even zeros); each output alone still gives exact gradients."""
    b = _packed(seed=15)
    s, rgb = _req(b.sigmas, b.rgbs)
    out = nk.volume_render(b.t_starts, b.t_ends, s, rgb, packed_info=b.packed_info)
    cot = torch.randn(getattr(out, used).shape, generator=torch.Generator().manual_seed(16), dtype=torch.float64)
    got = torch.autograd.grad(getattr(out, used), [s, rgb], cot, allow_unused=True)
    sr, rgbr = _req(b.sigmas, b.rgbs)
    rout = ref.volume_render(b.t_starts, b.t_ends, sr, rgbr, packed_info=b.packed_info)
    want = torch.autograd.grad(getattr(rout, used), [sr, rgbr], cot, allow_unused=True)
    for g, w in zip(got, want):
        assert_close(g, torch.zeros_like(g) if w is None else w)
