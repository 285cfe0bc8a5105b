"""Volume rendering (the fused op, the quadrature renderer, the nerfacc transmittance/weight family,
accumulate_along_rays): values against the twins (float64 to rounding, float32 against the float64
reference of the same inputs; packed and batched layouts), the twins against the per-ray oracle,
gradients (float64 gradcheck through every output, random-cotangent VJPs) and hypothesis properties."""

import math

import pytest
import torch
from hypothesis import given, strategies as st
from torch.autograd import gradcheck

import nerfkern as nk
import nerfkern.reference as ref
from nerfkern.testing import Tolerance, assert_close, assert_matches_reference, ragged_batch, ragged_batches, tolerance

import oracle
from helpers import _batch, _packed, _req, _vjp_pair


def _all_finite(*xs):
    return all(bool(torch.isfinite(x).all()) for x in xs)


T = lambda x: torch.tensor(x, dtype=torch.float64)  # noqa: E731


def _article_quadrature(rgb, sigma, t_vals, white_background=False):
    """The source article's renderer, verbatim in its maths (cumprod of 1 - alpha + 1e-10)."""
    dists = t_vals[..., 1:] - t_vals[..., :-1]
    dists = torch.cat([dists, torch.full_like(dists[..., :1], 1e10)], dim=-1)
    alpha = 1.0 - torch.exp(-sigma.squeeze(-1) * dists)
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[..., :1]), 1.0 - alpha + 1e-10], dim=-1), dim=-1)[..., :-1]
    weights = alpha * trans
    rgb_map = torch.sum(weights.unsqueeze(-1) * rgb, dim=-2)
    depth_map = torch.sum(weights * t_vals, dim=-1)
    acc_map = torch.sum(weights, dim=-1)
    if white_background:
        rgb_map = rgb_map + (1.0 - acc_map.unsqueeze(-1))
    return rgb_map, depth_map, acc_map, weights


# ---------------------------------------------------------------------- values


@pytest.mark.parametrize("layout", ["packed_info", "ray_indices"])
@pytest.mark.parametrize("eps", [0.0, 1e-2])
def test_volume_render_packed(device, dtype, layout, eps):
    b = _batch(dtype, device, sigma_max=4.0)
    bg = torch.tensor([0.1, 0.6, 1.0], dtype=dtype, device=device)
    lay = {"packed_info": b.packed_info} if layout == "packed_info" else {"ray_indices": b.ray_indices, "n_rays": b.n_rays}
    kw = dict(background=bg, early_stop_eps=eps, **lay)
    out = nk.volume_render(b.t_starts, b.t_ends, b.sigmas, b.rgbs, **kw)
    assert_matches_reference(out, ref.volume_render, (b.t_starts, b.t_ends, b.sigmas, b.rgbs), kw, names=out._fields)


def test_volume_render_batched(device, dtype):
    b = ragged_batch([48] * 33, dtype=dtype, device=device, seed=1)
    ts, te, s, rgb = b.batched()
    bg = torch.rand(33, 3, dtype=dtype, device=device)
    out = nk.volume_render(ts, te, s, rgb, background=bg)
    assert out.colors.shape == (33, 3) and out.opacities.shape == (33, 1) and out.depths.shape == (33, 1)
    assert out.weights.shape == (33, 48)
    assert_matches_reference(out, ref.volume_render, (ts, te, s, rgb), {"background": bg}, names=out._fields)


def test_packed_equals_batched(device, dtype):
    b = ragged_batch([24] * 10, dtype=dtype, device=device, seed=2)
    batched = nk.volume_render(*b.batched())
    packed = nk.volume_render(*b.packed_args())
    for x, y in zip(batched, packed):
        assert torch.equal(x.reshape(-1), y.reshape(-1))  # same rays, same kernel: bitwise


@given(batch=ragged_batches(max_rays=10, max_samples=20, dtype=torch.float32))
def test_volume_render_float32_property(batch):
    out = nk.volume_render(*batch.packed_args())
    assert_matches_reference(out, ref.volume_render, batch.packed_args(), names=out._fields)


@given(batch=ragged_batches(max_rays=10, max_samples=20, dtype=torch.float64, extreme=True))
def test_volume_render_float64_property_extreme(batch):
    out = nk.volume_render(*batch.packed_args())
    assert_matches_reference(out, ref.volume_render, batch.packed_args(), names=out._fields)


def test_quadrature_matches_reference(device, dtype):
    g = torch.Generator().manual_seed(3)
    t = torch.sort(torch.rand(20, 32, generator=g, dtype=torch.float64) * 4 + 2, -1).values.to(device, dtype)
    sigma = (torch.rand(20, 32, 1, generator=g, dtype=torch.float64) * 5).to(device, dtype)
    rgb = torch.rand(20, 32, 3, generator=g, dtype=torch.float64).to(device, dtype)
    for white in (False, True):
        out = nk.volume_render_quadrature(rgb, sigma, t, white)
        assert [tuple(o.shape) for o in out] == [(20, 3), (20,), (20,), (20, 32)]
        assert_matches_reference(out, ref.volume_render_quadrature, (rgb, sigma, t, white))


def test_quadrature_is_a_drop_in_for_the_article():
    g = torch.Generator().manual_seed(4)
    t = torch.sort(torch.rand(64, 48, generator=g, dtype=torch.float64) * 4 + 2, -1).values
    sigma = torch.rand(64, 48, 1, generator=g, dtype=torch.float64) * 5
    rgb = torch.rand(64, 48, 3, generator=g, dtype=torch.float64)
    ours = nk.volume_render_quadrature(rgb, sigma, t, True)
    theirs = _article_quadrature(rgb, sigma, t, True)
    # identical up to the article's 1e-10 transmittance leak per sample (48 samples, depths up to 6)
    for a, b in zip(ours, theirs):
        assert (a - b).abs().max() < 48 * 6 * 1e-10


@pytest.mark.parametrize("name", ["render_transmittance_from_density", "render_weight_from_density",
                                  "render_visibility_from_density"])
@pytest.mark.parametrize("layout", ["batched", "packed_info", "ray_indices"])
def test_density_family(device, dtype, name, layout):
    b = ragged_batch([12] * 6, dtype=dtype, device=device, seed=5) if layout == "batched" else _batch(dtype, device, seed=5)
    prefix = torch.rand(b.n_samples, dtype=dtype, device=device) * 0.5 + 0.5
    args = list(b.batched()[:3]) if layout == "batched" else [b.t_starts, b.t_ends, b.sigmas]
    kw = {"batched": {}, "packed_info": {"packed_info": b.packed_info},
          "ray_indices": {"ray_indices": b.ray_indices, "n_rays": b.n_rays}}[layout]
    kw = dict(kw, prefix_trans=prefix.reshape(args[0].shape))
    if "visibility" in name:
        kw.update(early_stop_eps=0.05, alpha_thre=0.2)
    got = getattr(nk, name)(*args, **kw)
    assert_matches_reference(got, getattr(ref, name), args, kw)


@pytest.mark.parametrize("name", ["render_transmittance_from_alpha", "render_weight_from_alpha",
                                  "render_visibility_from_alpha"])
@pytest.mark.parametrize("layout", ["batched", "packed_info", "ray_indices"])
def test_alpha_family(device, dtype, name, layout):
    b = ragged_batch([12] * 6, dtype=dtype, device=device, seed=6) if layout == "batched" else _batch(dtype, device, seed=6)
    alphas = b.alphas()
    alphas[::7] = 1.0  # opaque samples
    alphas[3::11] = 0.0
    if layout == "batched":
        alphas = alphas.reshape(6, 12)
    kw = {"batched": {}, "packed_info": {"packed_info": b.packed_info},
          "ray_indices": {"ray_indices": b.ray_indices, "n_rays": b.n_rays}}[layout]
    if "visibility" in name:
        kw.update(early_stop_eps=0.05, alpha_thre=0.2)
    got = getattr(nk, name)(alphas, **kw)
    assert_matches_reference(got, getattr(ref, name), (alphas,), kw)


@pytest.mark.parametrize("values_dim", [None, 1, 3, 7])
@pytest.mark.parametrize("layout", ["batched", "packed_info", "ray_indices"])
def test_accumulate_along_rays(device, dtype, values_dim, layout):
    b = ragged_batch([9] * 8, dtype=dtype, device=device, seed=8) if layout == "batched" else _batch(dtype, device, seed=8)
    w = b.sigmas / 10
    v = None if values_dim is None else torch.randn(b.n_samples, values_dim, dtype=dtype, device=device)
    if layout == "batched":
        w = w.reshape(8, 9)
        v = None if v is None else v.reshape(8, 9, -1)
        kw = {}
    elif layout == "packed_info":
        kw = {"packed_info": b.packed_info}
    else:
        kw = {"ray_indices": b.ray_indices, "n_rays": b.n_rays}
    got = nk.accumulate_along_rays(w, v, **kw)
    assert got.shape == (8, values_dim or 1)
    assert_matches_reference(got, ref.accumulate_along_rays, (w, v), kw)


@pytest.mark.parametrize("layout", ["batched", "packed"])
def test_small_optical_depths_are_relatively_accurate(device, dtype, layout):
    """alpha = 1 - exp(-tau) without cancellation: weights (and their sigma gradients) for tau from
    1e-9 to 3 match the float64 reference *relative to their own size* (the default bound would
    accept any error below atol)."""
    tau = torch.logspace(-9, 0.5, 400, dtype=torch.float64)
    tau = tau[torch.randperm(tau.shape[0], generator=torch.Generator().manual_seed(0))]
    # rays of two samples: w_0 = alpha_0, w_1 = T_1 alpha_1
    ts = torch.stack([torch.zeros(200), torch.full((200,), 0.5)], -1).to(dtype=dtype, device=device)
    te = ts + 0.5
    sigmas = (tau.reshape(200, 2) / 0.5).to(dtype=dtype, device=device)
    rgbs = torch.ones(200, 2, 3, dtype=dtype, device=device)
    kw = {}
    args = [ts, te, sigmas, rgbs]
    if layout == "packed":
        args = [x.reshape(400, *x.shape[2:]) for x in args]
        kw = {"packed_info": torch.stack([torch.arange(0, 400, 2), torch.full((200,), 2)], -1).to(device)}
    s = args[2].clone().requires_grad_()
    out = nk.volume_render(args[0], args[1], s, args[3], **kw)
    sr = args[2].detach().double().requires_grad_()
    want = ref.volume_render(args[0].double(), args[1].double(), sr, args[3].double(), **kw)
    assert_close(out.weights, want.weights, dtype, name="weights", relative=True)
    assert_close(out.opacities, want.opacities, dtype, name="opacities", relative=True)
    cot = torch.rand(want.weights.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) + 0.5
    (g,) = torch.autograd.grad(out.weights, s, cot.to(dtype=dtype, device=device))
    (gr,) = torch.autograd.grad(want.weights, sr, cot)
    assert_close(g, gr, dtype, name="grad sigmas", tol=Tolerance(rtol=10 * tolerance(dtype).rtol, atol=0),
                 relative=True)


def test_golden_table():
    """Hand-computed answers, an empty ray included (alpha and density agree on them)."""
    alphas = torch.tensor([0.5, 0.5, 1.0, 0.25, 0.0, 0.75], dtype=torch.float64)
    info = torch.tensor([[0, 3], [3, 0], [3, 3]])
    w, t = nk.render_weight_from_alpha(alphas, info)
    assert t.tolist() == [1.0, 0.5, 0.25, 1.0, 0.75, 0.75]
    assert w.tolist() == [0.5, 0.25, 0.25, 0.25, 0.0, 0.5625]
    rgb = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 1, 1], [0.5, 0.5, 0.5], [0, 0, 0]], dtype=torch.float64)
    acc = nk.accumulate_along_rays(w, rgb, packed_info=info)
    assert acc.tolist() == [[0.5, 0.25, 0.25], [0.0, 0.0, 0.0], [0.25, 0.25, 0.25]]
    # density with sigma*delta = ln 2 gives alpha = 1/2 exactly twice: T = 1, 1/2, 1/4
    ln2 = torch.log(torch.tensor(2.0, dtype=torch.float64))
    ts = torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64)
    out = nk.volume_render(ts[None], ts[None] + 1, torch.full((1, 3), float(ln2), dtype=torch.float64),
                           torch.ones(1, 3, 3, dtype=torch.float64))
    assert torch.allclose(out.weights, torch.tensor([[0.5, 0.25, 0.125]], dtype=torch.float64), rtol=1e-15, atol=0)
    assert torch.allclose(out.depths, torch.tensor([[0.5 * 0.5 + 0.25 * 1.5 + 0.125 * 2.5]], dtype=torch.float64),
                          rtol=1e-12, atol=0)


def test_empty_and_zero_rays(device, dtype):
    z = torch.zeros(0, dtype=dtype, device=device)
    out = nk.volume_render(z, z, z, z.reshape(0, 3), packed_info=torch.zeros((0, 2), dtype=torch.int64, device=device))
    assert [tuple(o.shape) for o in out] == [(0, 3), (0, 1), (0, 1), (0,)]
    info = torch.tensor([[0, 0], [0, 0]], device=device)
    bg = torch.tensor([1.0, 0.5, 0.25], dtype=dtype, device=device)
    out = nk.volume_render(z, z, z, z.reshape(0, 3), packed_info=info, background=bg)
    assert out.colors.tolist() == [bg.tolist()] * 2 and out.opacities.tolist() == [[0.0], [0.0]]
    e = torch.zeros(4, 0, dtype=dtype, device=device)
    out = nk.volume_render(e, e, e, e.reshape(4, 0, 3))
    assert out.colors.shape == (4, 3) and bool((out.colors == 0).all()) and out.weights.shape == (4, 0)


def test_non_contiguous_inputs(dtype):
    b = ragged_batch([16] * 8, dtype=dtype, seed=9)
    ts, te, s, rgb = b.batched()
    nts, nte, ns = (torch.stack([x, x], -1)[..., 0] for x in (ts, te, s))
    nrgb = torch.cat([rgb, rgb], -1)[..., :3]
    assert not (nts.is_contiguous() or nrgb.is_contiguous())
    for x, y in zip(nk.volume_render(nts, nte, ns, nrgb), nk.volume_render(ts, te, s, rgb)):
        assert torch.equal(x, y)


def test_packed_info_with_gaps_zero_fills_untouched_samples(dtype):
    """Samples that belong to no ray get weight 0, scan output 0 and zero gradient."""
    b = ragged_batch([6, 4, 5], dtype=dtype, seed=10)
    info = torch.tensor([[0, 4], [6, 3], [12, 3]])  # samples 4, 5, 9, 10, 11 are in no ray
    s, rgb = b.sigmas.clone().requires_grad_(), b.rgbs.clone().requires_grad_()
    torch.manual_seed(0)
    for _ in range(3):  # fresh buffers each time: stale memory must never leak through
        out = nk.volume_render(b.t_starts, b.t_ends, s, rgb, packed_info=info)
        assert_matches_reference(out, ref.volume_render, (b.t_starts, b.t_ends, s, rgb), {"packed_info": info})
        gs, grgb = torch.autograd.grad(out.colors.sum() + out.weights.sum(), [s, rgb])
        gap = torch.tensor([4, 5, 9, 10, 11])
        assert bool((out.weights[gap] == 0).all()) and bool((gs[gap] == 0).all()) and bool((grgb[gap] == 0).all())
        x = b.sigmas.clone().requires_grad_()
        y = nk.inclusive_prod(x, info)
        (gx,) = torch.autograd.grad(y.sum(), x)
        assert bool((y[gap] == 0).all()) and bool((gx[gap] == 0).all())
        w = b.sigmas.clone().requires_grad_()
        (gw,) = torch.autograd.grad(nk.accumulate_along_rays(w, packed_info=info).sum(), w)
        assert bool((gw[gap] == 0).all())
    # random cotangents on every output, every input's gradient against the reference
    ts, te = b.t_starts.clone().requires_grad_(), b.t_ends.clone().requires_grad_()
    xs = [ts, te, s, rgb]
    out = nk.volume_render(*xs, packed_info=info)
    g = torch.Generator().manual_seed(3)
    cots = [torch.randn(o.shape, generator=g, dtype=torch.float64) for o in out]
    got = torch.autograd.grad(list(out), xs, [c.to(dtype) for c in cots])
    xr = [x.detach().double().requires_grad_() for x in xs]
    want = torch.autograd.grad(list(ref.volume_render(*xr, packed_info=info)), xr, cots)
    for a, e, name in zip(got, want, ("t_starts", "t_ends", "sigmas", "rgbs")):
        assert_close(a, e, dtype, name=f"grad {name}")


# ------------------------------------------------ reference against the oracle


@given(ragged_batches(max_rays=6, max_samples=8, extreme=True))
def test_transmittance_matches_oracle(batch):
    trans, alphas = ref.render_transmittance_from_density(batch.t_starts, batch.t_ends, batch.sigmas, batch.packed_info)
    want_t, want_a = oracle.transmittance_from_density(batch.t_starts, batch.t_ends, batch.sigmas, batch.packed_info)
    assert_close(trans, T(want_t), name="trans")
    assert_close(alphas, T(want_a), name="alphas")
    a = batch.alphas()
    assert_close(ref.render_transmittance_from_alpha(a, batch.packed_info), T(oracle.transmittance_from_alpha(a, batch.packed_info)))


@pytest.mark.parametrize("eps", [0.0, 0.3])
@given(batch=ragged_batches(max_rays=6, max_samples=8))
def test_volume_render_matches_oracle(batch, eps):
    bg = T([0.2, 0.5, 0.9])
    got = ref.volume_render(*batch.packed_args(), background=bg, early_stop_eps=eps)
    want = oracle.volume_render(*batch.packed_args(), background=bg.tolist(), early_stop_eps=eps)
    for g, w, name in zip(got, want, got._fields):
        assert_close(g, T(w).reshape(g.shape), name=name)


@given(ragged_batches(max_rays=6, max_samples=8))
def test_accumulate_matches_oracle(batch):
    for values in (None, batch.rgbs):
        got = ref.accumulate_along_rays(batch.sigmas, values, batch.ray_indices, batch.n_rays)
        assert_close(got, T(oracle.accumulate(batch.sigmas, values, batch.packed_info)).reshape(got.shape))


# ------------------------------------------------------------------- gradients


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


def test_gradcheck_accumulate():
    b = _packed(seed=7)
    w, v = _req(b.sigmas, torch.randn(b.n_samples, 4, dtype=torch.float64))
    assert gradcheck(lambda w, v: nk.accumulate_along_rays(w, v, b.ray_indices, b.n_rays), (w, v))
    assert gradcheck(lambda w: nk.accumulate_along_rays(w, None, packed_info=b.packed_info), (w,))
    wb, vb = _req(torch.rand(3, 5, dtype=torch.float64), torch.rand(3, 5, 2, dtype=torch.float64))
    assert gradcheck(lambda w, v: nk.accumulate_along_rays(w, v), (wb, vb))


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


# ------------------------------------------------------------------ properties


@given(ragged_batches(max_rays=8, max_samples=16, dtype=torch.float32, extreme=True))
def test_weights_nonnegative_and_sum_at_most_one(batch):
    out = nk.volume_render(*batch.packed_args())
    assert bool((out.weights >= 0).all())
    assert bool((out.opacities <= 1 + 1e-6).all()) and bool((out.opacities >= 0).all())
    assert _all_finite(out.colors, out.opacities, out.weights)
    assert_matches_reference(out, ref.volume_render, batch.packed_args())  # extremes too, in float32


@given(ragged_batches(max_rays=8, max_samples=16, dtype=torch.float64, extreme=True))
def test_transmittance_in_unit_interval_and_non_increasing(batch):
    trans, alphas = nk.render_transmittance_from_density(batch.t_starts, batch.t_ends, batch.sigmas, batch.packed_info)
    assert bool(((trans >= 0) & (trans <= 1)).all()) and bool(((alphas >= 0) & (alphas <= 1)).all())
    for s, c in batch.packed_info.tolist():
        if c > 1:
            assert bool((trans[s + 1:s + c] <= trans[s:s + c - 1]).all())


@given(batch=ragged_batches(max_rays=8, max_samples=12, dtype=torch.float64, min_rays=1), seed=st.integers(0, 2**31))
def test_ray_permutation_equivariance(batch, seed):
    perm = torch.randperm(batch.n_rays, generator=torch.Generator().manual_seed(seed))
    out = nk.volume_render(*batch.packed_args())
    pb = batch.permuted(perm)
    pout = nk.volume_render(*pb.packed_args())
    for x, y in zip(out[:3], pout[:3]):
        assert torch.equal(x[perm], y)  # per-ray kernels: bitwise


@given(ragged_batches(max_rays=6, max_samples=12, dtype=torch.float32, extreme=True))
def test_extremes_give_finite_values_and_gradients(batch):
    s = batch.sigmas.clone().requires_grad_()
    rgb = batch.rgbs.clone().requires_grad_()
    out = nk.volume_render(batch.t_starts, batch.t_ends, s, rgb, packed_info=batch.packed_info,
                           background=torch.ones(3))
    g = torch.Generator().manual_seed(0)
    cots = [torch.randn(o.shape, generator=g) for o in out]
    torch.autograd.backward(list(out), cots)
    assert _all_finite(*out, s.grad, rgb.grad)
    a = batch.alphas().clone().requires_grad_()
    w, t = nk.render_weight_from_alpha(a, batch.packed_info)
    torch.autograd.backward([w, t], [torch.randn(w.shape, generator=g), torch.randn(t.shape, generator=g)])
    assert _all_finite(w, t, a.grad)


@given(ragged_batches(max_rays=6, max_samples=12, dtype=torch.float32, extreme=True),
       st.sampled_from([torch.float32, torch.float64]))
def test_extremes_match_the_reference_values_and_gradients(batch, dtype):
    """Extreme densities and intervals, random cotangents on every output, gradients of every
    input (t_starts and t_ends included) against the float64 reference of the same inputs."""
    batch = batch.to(dtype=dtype)
    xs = [x.clone().requires_grad_() for x in (batch.t_starts, batch.t_ends, batch.sigmas, batch.rgbs)]
    bg = torch.ones(3, dtype=dtype)
    out = nk.volume_render(*xs, packed_info=batch.packed_info, background=bg)
    xr = [x.detach().double().requires_grad_() for x in xs]
    want = ref.volume_render(*xr, packed_info=batch.packed_info, background=bg.double())
    for a, e, name in zip(out, want, out._fields):
        assert_close(a, e, dtype, name=name)
    g = torch.Generator().manual_seed(0)
    cots = [torch.randn(o.shape, generator=g, dtype=torch.float64) for o in out]
    got = torch.autograd.grad(list(out), xs, [c.to(dtype) for c in cots])
    exp = torch.autograd.grad(list(want), xr, cots)
    assert _all_finite(*got)
    for a, e, name in zip(got, exp, ("t_starts", "t_ends", "sigmas", "rgbs")):
        finite = torch.isfinite(e)  # the twin's autograd can give inf * 0 = NaN at sigma = inf
        assert_close(a[finite], e[finite], dtype, name=f"grad {name}")


@given(ragged_batches(max_rays=6, max_samples=12, dtype=torch.float64, uniform=True))
def test_visibility_agrees_with_early_stopping(batch):
    eps = 0.05
    vis = nk.render_visibility_from_density(batch.t_starts, batch.t_ends, batch.sigmas, batch.packed_info,
                                            early_stop_eps=eps)
    out = nk.volume_render(*batch.packed_args(), early_stop_eps=eps)
    assert bool((out.weights[~vis] == 0).all())
    # and the visible samples keep exactly the weights they have without early stopping
    full = nk.volume_render(*batch.packed_args())
    assert torch.equal(out.weights[vis], full.weights[vis])


@pytest.mark.parametrize("eps", [1e-4, 0.05])
def test_early_stopping_threshold_is_exact(eps):
    """A ray whose transmittance falls through [eps, 4 eps] keeps every sample with T >= eps."""
    n = 64
    ts = torch.linspace(0.0, 8.0, n + 1, dtype=torch.float64)
    sigmas = torch.full((1, n), 7.2, dtype=torch.float64)  # tau = 0.9 per sample
    args = (ts[None, :-1], ts[None, 1:], sigmas, torch.rand(1, n, 3, dtype=torch.float64))
    trans, _ = nk.render_transmittance_from_density(*args[:3])
    keep = trans >= eps
    assert bool(((trans >= eps) & (trans < 4 * eps)).any()) and bool((~keep).any())  # the case is sharp
    out = nk.volume_render(*args, early_stop_eps=eps)
    full = nk.volume_render(*args)
    assert torch.equal(out.weights[keep], full.weights[keep]) and bool((out.weights[~keep] == 0).all())
    assert bool((out.weights[keep] > 0).all())


def test_constant_density_closed_form():
    """T = exp(-sigma * L) at distance L however [0, L] is split into samples."""
    sigma, length = 1.7, 2.5
    g = torch.Generator().manual_seed(0)
    for n in (1, 2, 7, 64, 1000):
        cuts = torch.sort(torch.rand(n - 1, generator=g, dtype=torch.float64)).values * length
        bounds = torch.cat([torch.zeros(1, dtype=torch.float64), cuts, torch.full((1,), length, dtype=torch.float64)])
        ts, te = bounds[:-1][None], bounds[1:][None]
        s = torch.full_like(ts, sigma)
        out = nk.volume_render(ts, te, s, torch.ones(1, n, 3, dtype=torch.float64))
        assert math.isclose(1 - out.opacities.item(), math.exp(-sigma * length), rel_tol=1e-13)
        trans, _ = nk.render_transmittance_from_density(ts, te, s)
        want = torch.exp(-sigma * ts)
        assert_close(trans, want)
        # the expected depth of a homogeneous slab: int_0^L t sigma e^{-sigma t} dt, approached as n grows
        if n == 1000:
            exact = (1 - math.exp(-sigma * length) * (1 + sigma * length)) / sigma
            assert abs(out.depths.item() - exact) < 5e-3


# --------------------------------------------------------------- per-sample numerics, relative
#
# volume_render's per-sample numerics relative to the value (not the tensor's scale).
#
# ``assert_close`` scales atol by the tensor's largest entry, so a weight of 1e-20 is checked
# to 4e-6 absolute in float32; the contract for alpha is relative (no cancellation in
# ``1 - exp(-tau)``). The first sample of a ray has ``T = 1``, so its weight is ``alpha``.

# 1 - 2 ulps of the result: float32 measured 1.38e-7, float64 1.6e-16 (bound with headroom)
REL_FIRST = {torch.float32: 3e-7, torch.float64: 4e-16}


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
    assert rel <= REL_FIRST[dtype], rel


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
    assert rel <= REL_FIRST[dtype], rel
    # beyond -log(smallest normal) the transmittance is flushed to exactly 0
    tiny = torch.finfo(dtype).tiny
    big = torch.tensor([-math.log(tiny) + 1.0, 1e30, math.inf], dtype=dtype)
    s = torch.stack([big, torch.ones_like(big)], dim=1)
    out = nk.volume_render(ts[:3], ts[:3] + 1, s, torch.ones(3, 2, 3, dtype=dtype))
    assert torch.equal(out.weights[:, 0], torch.ones(3, dtype=dtype))
    assert torch.equal(out.weights[:, 1], torch.zeros(3, dtype=dtype))
