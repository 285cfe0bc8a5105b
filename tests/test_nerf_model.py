"""NeRFMLP (architecture, parameter count, encodings) and the NeRF model with the hierarchical sampler."""

import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F

import nerfkern
import nerfkern.reference as reference
from nerfkern.nerf.backend import ops as backend_ops
from nerfkern.nerf.bounds import clip_to_box
from nerfkern.nerf.fields import NeRFMLP, count_parameters
from nerfkern.nerf.losses import distortion
from nerfkern.nerf.model import NeRFModel
from nerfkern.nerf.samplers import HierarchicalSampler
from nerfkern.nerf.samplers.hierarchical import points_to_intervals, stratified_samples


def _small(**kw):
    torch.manual_seed(kw.pop("seed", 0))
    args = dict(depth=3, width=16, skips=(1,), pos_freqs=3, dir_freqs=2)
    args.update(kw)
    return NeRFMLP(**args)


# ----------------------------------------------------------------------------- model


def test_default_model_has_595844_parameters():
    model = NeRFMLP()
    assert count_parameters(model) == 595_844
    # the sixth layer (index 5) reads [gamma(x), h_4]: 63 + 256
    assert [layer.in_features for layer in model.pts_linears] == [63, 256, 256, 256, 256, 319, 256, 256]
    assert model.color_hidden.in_features == 256 + 27 and model.color_hidden.out_features == 128


def test_configurable_width_depth_skips():
    m = NeRFMLP(depth=4, width=64, skips=(1, 2), pos_freqs=6, dir_freqs=2, color_width=24)
    assert [layer.in_features for layer in m.pts_linears] == [39, 64, 64 + 39, 64 + 39]
    assert m.color_hidden.out_features == 24
    rgb, sigma = m(torch.rand(5, 7, 3), torch.randn(5, 1, 3))
    assert rgb.shape == (5, 7, 3) and sigma.shape == (5, 7)
    no_skip = NeRFMLP(depth=2, width=8, skips=())
    assert no_skip(torch.rand(4, 3), torch.randn(4, 3))[0].shape == (4, 3)


def test_forward_ranges_and_broadcast_directions():
    m = _small()
    x = torch.rand(6, 5, 3) * 2 - 1
    d = torch.randn(6, 1, 3)
    rgb, sigma = m(x, d)
    assert rgb.shape == (6, 5, 3) and sigma.shape == (6, 5)
    assert bool((rgb > 0).all() and (rgb < 1).all() and (sigma >= 0).all())
    rgb2, sigma2 = m(x, d.expand(6, 5, 3) * 3.0)  # per-sample directions, and not unit length
    assert torch.allclose(rgb, rgb2, atol=1e-6) and torch.equal(sigma, sigma2)


def test_direction_split_equals_concatenation():
    """W [f, gamma(d)] evaluated as W_f f + W_d gamma(d) is the canonical colour head."""
    from nerfkern.reference import positional_encoding as pe

    m = _small(density_activation="relu").double()
    x = torch.rand(4, 3, 3, dtype=torch.float64)
    d = F.normalize(torch.randn(4, 3, 3, dtype=torch.float64), dim=-1)
    gx = pe(x, m.pos_freqs)
    h = gx
    for i, layer in enumerate(m.pts_linears):
        h = F.relu(layer(h))
        if i in m.skips:
            h = torch.cat([gx, h], -1)
    sigma = F.relu(m.density_linear(h))[..., 0]
    hidden = F.relu(m.color_hidden(torch.cat([m.feature_linear(h), pe(d, m.dir_freqs)], -1)))
    rgb = torch.sigmoid(m.color_out(hidden))
    got_rgb, got_sigma = m(x, d)
    assert torch.allclose(got_rgb, rgb, rtol=1e-12, atol=1e-14)
    assert torch.allclose(got_sigma, sigma, rtol=1e-12, atol=1e-14)


def test_encoding_backends_agree_and_gradients_flow():
    m = _small(backend="warp").double()
    x = torch.rand(8, 4, 3, dtype=torch.float64)
    d = torch.randn(8, 1, 3, dtype=torch.float64)
    out_w = m(x, d)
    loss = out_w[0].sum() + out_w[1].sum()
    grads_w = torch.autograd.grad(loss, list(m.parameters()))
    m.set_backend("torch")
    out_t = m(x, d)
    grads_t = torch.autograd.grad(out_t[0].sum() + out_t[1].sum(), list(m.parameters()))
    for a, b in zip(out_w, out_t):
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-13)
    for a, b in zip(grads_w, grads_t):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-12)


def test_softplus_density_and_bf16_autocast():
    m = _small(density_activation="softplus")
    x, d = torch.rand(16, 8, 3), torch.randn(16, 1, 3)
    rgb, sigma = m(x, d)
    assert bool((sigma > 0).all())
    m.autocast_bf16 = True
    rgb16, sigma16 = m(x, d)
    assert rgb16.dtype == torch.float32 and sigma16.dtype == torch.float32
    assert (rgb16 - rgb).abs().max() < 0.05 and (sigma16 - sigma).abs().max() < 0.05 * (1 + sigma.abs().max())


def test_bf16_auto_follows_the_device_and_is_the_demo_presets(monkeypatch):
    import nerfkern.nerf.fields.nerf_mlp as mlp_module
    from nerfkern.nerf.config import NeRFFieldConfig, make_config

    m = _small()
    x, d = torch.rand(16, 8, 3), torch.randn(16, 1, 3)
    rgb, sigma = m(x, d)
    m.autocast_bf16 = True
    rgb16, sigma16 = m(x, d)
    dens16 = m.density(x)
    m.autocast_bf16 = "auto"
    for native, want, want_sigma in ((False, rgb, sigma), (True, rgb16, sigma16)):
        monkeypatch.setattr(mlp_module, "native_bf16", lambda device, native=native: native)
        assert m._autocast(x) is native
        got_rgb, got_sigma = m(x, d)
        assert torch.equal(got_rgb, want) and torch.equal(got_sigma, want_sigma)
    assert torch.equal(m.density(x), dens16)
    assert not m._autocast(x.double())  # float64 inputs never autocast
    assert make_config("demo").field.autocast_bf16 == "auto" == NeRFFieldConfig().autocast_bf16
    with pytest.raises(ValueError, match="autocast_bf16"):
        NeRFMLP(autocast_bf16="yes")
    with pytest.raises(ValueError, match="autocast_bf16"):
        make_config("demo", autocast_bf16="sometimes")


def test_model_validation():
    with pytest.raises(ValueError, match="skip layer 7"):
        NeRFMLP(skips=(7,))
    with pytest.raises(TypeError, match="depth must be an int"):
        NeRFMLP(depth=2.5)
    with pytest.raises(ValueError, match="width must be >= 1"):
        NeRFMLP(width=0)
    with pytest.raises(ValueError, match="density_activation"):
        NeRFMLP(density_activation="exp")
    with pytest.raises(ValueError, match="backend"):
        NeRFMLP(backend="jax")
    with pytest.raises(TypeError, match="skips must be a sequence"):
        NeRFMLP(skips=4)
    with pytest.raises(ValueError, match="color_width"):
        NeRFMLP(width=1)
    m = _small()
    with pytest.raises(ValueError, match=r"x must have shape \[\.\.\., 3\]"):
        m(torch.rand(4, 2), torch.rand(4, 3))
    with pytest.raises(ValueError, match=r"d must have shape"):
        m(torch.rand(4, 3), torch.rand(4, 2))


# -------------------------------------------------------------------------- renderer


def _rays(n=64, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    o = torch.tensor([0.0, 0.0, 4.0], dtype=dtype).expand(n, 3).clone()
    d = torch.cat([(torch.rand(n, 2, generator=g, dtype=dtype) - 0.5) * 0.8, -torch.ones(n, 1, dtype=dtype)], -1)
    return o, d


@pytest.mark.parametrize("intersect", [nerfkern.ray_aabb_intersect, reference.ray_aabb_intersect])
def test_clip_to_box_against_brute_force(intersect):
    o, d = _rays(200, seed=3, dtype=torch.float64)
    d[:5, 0] = 2.0  # some rays miss the box
    box = (-0.5, -0.4, -0.3, 0.6, 0.5, 0.4)
    t0, t1, hit = clip_to_box(o, d, torch.tensor([box], dtype=torch.float64), 2.0, 6.0, intersect)
    t = torch.linspace(2.0, 6.0, 40001, dtype=torch.float64)
    p = o[:, None, :] + t[None, :, None] * d[:, None, :]
    lo, hi = torch.tensor(box[:3], dtype=torch.float64), torch.tensor(box[3:], dtype=torch.float64)
    inside = ((p >= lo) & (p <= hi)).all(-1)
    assert torch.equal(hit, inside.any(-1)) and 5 <= int((~hit).sum()) < 200
    first = torch.where(inside, t, torch.full_like(t, math.inf)).amin(-1)
    last = torch.where(inside, t, torch.full_like(t, -math.inf)).amax(-1)
    assert torch.allclose(t0[hit], first[hit], atol=2e-4) and torch.allclose(t1[hit], last[hit], atol=2e-4)
    assert torch.equal(t0[~hit], t1[~hit])
    assert bool(((t0 >= 2.0) & (t1 <= 6.0)).all())
    # a box behind the near plane, or cut away by it, is missed
    t0, t1, hit = clip_to_box(o, d, torch.tensor([box], dtype=torch.float64), 5.0, 6.0, intersect)
    assert not bool(hit.any()) and torch.equal(t0, t1)


def test_samples_and_intervals_tile_the_bounds():
    near, far = torch.tensor([2.0, 2.5]), torch.tensor([6.0, 3.0])
    for perturb in (False, True):
        t = stratified_samples(near, far, 8, perturb, torch.Generator().manual_seed(0))
        assert bool((t[:, 1:] >= t[:, :-1]).all()) and bool((t >= near[:, None]).all() and (t <= far[:, None]).all())
        ts, te, edges = points_to_intervals(t, near, far)
        assert torch.equal(ts[:, 0], near) and torch.equal(te[:, -1], far) and torch.equal(ts[:, 1:], te[:, :-1])
        assert bool(((ts <= t) & (t <= te)).all())
    t = stratified_samples(near, far, 4, False)
    assert torch.allclose(t[0], torch.tensor([2.5, 3.5, 4.5, 5.5]))


def _dist(model, out):
    return distortion(out.final, out.rays, model.ops.distortion_loss)


def _flat(out, model=None):
    """Every tensor of ModelOutputs by name (``rgb_final``, ``weights_coarse``, ``hit``, ...)."""
    d = {"near": out.rays.near, "far": out.rays.far, "hit": out.rays.hit}
    if model is not None:
        d["distortion"] = _dist(model, out)
    for name, p in (("coarse", out.coarse), ("final", out.final)):
        if p is not None:
            d.update({f"{f.name}_{name}": getattr(p, f.name) for f in dataclasses.fields(p) if f.name != "samples"})
            d.update({f"{k}_{name}": getattr(p.samples, k) for k in ("t_starts", "t_ends", "t", "edges")})
    return {k: v for k, v in d.items() if v is not None}


def _model(backend="warp", shared=False, dtype=torch.float64, n_coarse=12, n_fine=10,
           aabb=(-1.0, -1.0, -1.0, 1.0, 1.0, 1.0), **kw):
    """The article's model: two networks (one with ``shared``, its coarse outputs reused)."""
    coarse = _small(seed=1, density_activation="softplus")
    fine = None if shared else _small(seed=2, density_activation="softplus")
    sampler = HierarchicalSampler(n_coarse, n_fine, reuse_coarse=shared)
    return NeRFModel(coarse, sampler, fine_field=fine, aabb=aabb, backend=backend, **kw).to(dtype)


@pytest.mark.parametrize("shared", [False, True])
def test_backends_agree_in_the_same_pipeline(shared):
    o, d = _rays(48, dtype=torch.float64)
    d[:4, 1] = 3.0  # misses the box: pure background
    outs, grads = [], []
    for backend in ("warp", "torch"):
        r = _model(backend, shared)
        out = r(o, d, perturb=True, generator=torch.Generator().manual_seed(5))
        loss = sum(t.square().sum() for t in (out.coarse.rgb, out.final.rgb, out.final.depth, _dist(r, out)))
        grads.append(torch.autograd.grad(loss, list(r.parameters())))
        outs.append(_flat(out, r))
    assert outs[0].keys() == outs[1].keys()
    for k in outs[0]:
        if outs[0][k].is_floating_point():
            assert torch.allclose(outs[0][k], outs[1][k], rtol=1e-9, atol=1e-11), k
    assert not bool(outs[0]["hit"][:4].any())
    assert torch.equal(outs[0]["rgb_final"][:4], torch.ones(4, 3, dtype=torch.float64))
    for a, b in zip(*grads):
        assert torch.allclose(a, b, rtol=1e-7, atol=1e-10)


def test_shared_network_reuse_equals_full_evaluation():
    """With one network, placing the coarse outputs among the merged samples is exact."""
    r = _model("warp", shared=True)
    o, d = _rays(32, seed=1, dtype=torch.float64)
    got = r(o, d, perturb=True, generator=torch.Generator().manual_seed(3))
    assert got.final.samples.positions is None  # nothing left to evaluate
    s = r.sampler
    full = NeRFModel(r.field, HierarchicalSampler(s.n_coarse, s.n_fine, reuse_coarse=False), aabb=r.aabb)
    want = full(o, d, perturb=True, generator=torch.Generator().manual_seed(3))
    assert want.final.samples.positions.shape == (32, s.n_coarse + s.n_fine, 3)
    got, want = _flat(got), _flat(want)
    for k in ("rgb_final", "depth_final", "acc_final", "rgb_coarse"):
        assert torch.allclose(got[k], want[k], rtol=1e-12, atol=1e-13), k


def test_gradients_reach_both_networks_and_chunking_is_exact():
    r = _model("warp", dtype=torch.float32)
    o, d = _rays(40, dtype=torch.float32)
    out = r(o, d, perturb=True, generator=torch.Generator().manual_seed(0))
    (out.final.rgb.sum() + out.coarse.rgb.sum()).backward()
    assert all(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in r.fine_field.pts_linears[0].parameters())
    assert all(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in r.field.pts_linears[0].parameters())
    full = r(o, d).final
    chunked = r.render_rays_chunked(o, d, chunk=7)
    for k in ("rgb", "depth", "acc"):
        assert torch.allclose(getattr(chunked, k), getattr(full, k), rtol=1e-6, atol=1e-6), k
    assert r.render_rays_chunked(o[:0], d[:0]).rgb.shape == (0, 3)


def test_background_and_coarse_only():
    r = _model("torch", n_fine=0, background=(0.2, 0.4, 0.6))
    for p in r.parameters():
        torch.nn.init.zeros_(p)
    with torch.no_grad():
        r.field.density_linear.bias.fill_(-50.0)  # softplus(-51) ~ 0: empty space
        r.fine_field.density_linear.bias.fill_(-50.0)
    o, d = _rays(8, dtype=torch.float64)
    out = r(o, d)
    assert out.coarse is None and out.final.weights.shape == (8, 12)  # the coarse samples are the final ones
    assert torch.allclose(out.final.rgb, torch.tensor([[0.2, 0.4, 0.6]], dtype=torch.float64).expand(8, 3), atol=1e-12)
    chunked = r.render_rays_chunked(o, d)
    assert chunked.rgb.shape == (8, 3) and torch.equal(chunked.rgb, out.final.rgb)
    black = _model("torch", background=None)
    assert black(o, d).final.rgb.shape == (8, 3)


def test_model_and_sampler_validation():
    m = _small()
    s = HierarchicalSampler(4, 4)
    with pytest.raises(TypeError, match="field must be a Field"):
        NeRFModel(torch.nn.Linear(1, 1), s)
    with pytest.raises(TypeError, match="sampler must be a Sampler"):
        NeRFModel(m, torch.nn.Linear(1, 1))
    with pytest.raises(TypeError, match="fine_field must be a Field"):
        NeRFModel(m, s, fine_field=torch.nn.Linear(1, 1))
    with pytest.raises(ValueError, match="n_coarse must be >= 2"):
        HierarchicalSampler(n_coarse=1)
    with pytest.raises(ValueError, match="n_fine must be >= 0"):
        HierarchicalSampler(n_fine=-1)
    with pytest.raises(ValueError, match="near < far"):
        NeRFModel(m, s, near=3.0, far=2.0)
    with pytest.raises(ValueError, match="backend"):
        NeRFModel(m, s, backend="cuda")
    with pytest.raises(ValueError, match="aabb"):
        NeRFModel(m, s, aabb=(0, 0, 0, 1, 1))
    with pytest.raises(ValueError, match="background"):
        NeRFModel(m, s, background=(1.0, 1.0))
    with pytest.raises(ValueError, match=r"rays_o and rays_d must both be \[R, 3\]"):
        NeRFModel(m, s)(torch.zeros(4, 3), torch.zeros(4, 2))
    assert backend_ops("torch").volume_render.__module__.startswith("nerfkern.reference")


# ------------------------------------------------------------- typed results, bounds


def test_outputs_are_typed_and_keep_each_pass_intervals():
    from nerfkern.nerf.model import ModelOutputs
    from nerfkern.nerf.renderer import PassResult
    from nerfkern.nerf.samplers import SampleStats

    r = _model("warp", shared=True)
    o, d = _rays(16, dtype=torch.float64)
    out = r(o, d, perturb=True, generator=torch.Generator().manual_seed(0))
    assert isinstance(out, ModelOutputs) and out.proposal_levels == ()
    assert out.stats == SampleStats(rays=16, samples=16 * 22)
    assert isinstance(out.coarse, PassResult) and isinstance(out.final, PassResult)
    for p, n in ((out.coarse, r.sampler.n_coarse), (out.final, r.sampler.n_coarse + r.sampler.n_fine)):
        s = p.samples
        assert p.rgb.shape == (16, 3) and p.depth.shape == (16,) and p.acc.shape == (16,)
        assert p.weights.shape == s.t.shape == p.t_starts.shape == p.t_ends.shape == (16, n)
        assert s.edges.shape == (16, n + 1) and not s.packed and s.n_rays == 16
        # the starts and ends are views of the edges built once for the pass
        assert p.t_starts.data_ptr() == s.edges.data_ptr() and torch.equal(p.t_ends, s.edges[:, 1:])
        assert torch.equal(s.edges[:, 0], out.rays.near) and torch.equal(s.edges[:, -1], out.rays.far)
        assert torch.allclose(p.acc, p.weights.sum(-1), rtol=1e-12, atol=1e-14)
        assert torch.allclose(p.depth, (p.weights * 0.5 * (p.t_starts + p.t_ends)).sum(-1), rtol=1e-12, atol=1e-14)
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.coarse.rgb = None
    coarse_only = _model("warp", n_fine=0)(o, d)
    assert coarse_only.coarse is None and coarse_only.final.weights.shape == (16, r.sampler.n_coarse)


@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_rays_that_miss_the_box_render_as_background_with_no_gradient(backend):
    """A miss gets an empty interval: weights exactly 0, the background colour, no gradient."""
    r = _model(backend, shared=True, background=(0.1, 0.5, 0.9))
    o, d = _rays(24, seed=2, dtype=torch.float64)
    d[::3, 0] = 2.5  # every third ray misses the box
    out = r(o, d)
    miss = ~out.rays.hit
    n = int(miss.sum())
    assert bool(miss[::3].all()) and 8 <= n < 24
    assert torch.equal(out.rays.near[miss], out.rays.far[miss])
    for p in (out.coarse, out.final):
        assert torch.equal(p.weights[miss], torch.zeros_like(p.weights[miss]))
        assert torch.equal(p.rgb[miss], r.renderer.background.expand(n, 3))  # exactly the background colour
        assert torch.equal(p.depth[miss], torch.zeros(n, dtype=torch.float64))
        assert torch.equal(p.acc[miss], torch.zeros(n, dtype=torch.float64))
        assert bool((p.acc[~miss] > 0).all())
    assert torch.equal(_dist(r, out)[miss], torch.zeros(n, dtype=torch.float64))
    assert torch.allclose(r.renderer.background, torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64))
    # the misses change neither the hits' outputs nor the gradients
    target = torch.rand(24, 3, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    grads_all = torch.autograd.grad(((out.final.rgb - target) ** 2).sum(), list(r.parameters()))
    hit = out.rays.hit.nonzero()[:, 0]
    sub = r(o[hit], d[hit])
    assert torch.allclose(sub.final.rgb, out.final.rgb[hit], rtol=1e-12, atol=1e-14)
    grads_hit = torch.autograd.grad(((sub.final.rgb - target[hit]) ** 2).sum(), list(r.parameters()))
    for a, b in zip(grads_all, grads_hit):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-13)
    # evaluation leaves the misses out of the networks and gives the same values
    chunked = r.render_rays_chunked(o, d, chunk=10)
    for k in ("rgb", "depth", "acc"):
        assert torch.allclose(getattr(chunked, k), getattr(out.final, k), rtol=1e-12, atol=1e-14), k


_SYNCS = ("__bool__", "__int__", "__float__", "__index__", "item", "tolist", "nonzero", "numpy")


@pytest.mark.parametrize("backend", ["warp", "torch"])
@pytest.mark.parametrize("shared", [False, True])
def test_forward_and_backward_read_nothing_on_the_host(backend, shared, monkeypatch):
    """No host synchronisation in a training step's rendering: with the ops' value checks
    off (they legitimately read their reductions), a forward and backward pass with rays
    that miss the box completes while every Python-level tensor-to-host read raises."""
    from nerfkern.nerf.config import LossConfig
    from nerfkern.nerf.losses import NeRFLoss

    r = _model(backend, shared, dtype=torch.float32,
               loss=NeRFLoss(LossConfig(coarse_weight=0.5, distortion_weight=0.1, opacity_weight=0.1)))
    o, d = _rays(32, dtype=torch.float32)
    d[:5, 1] = 3.0  # misses
    target = torch.rand(32, 3)
    r.loss(r(o, d, perturb=True), target)  # first call: kernels load

    def refuse(name):
        def read(*args, **kwargs):
            raise AssertionError(f"host read in the training step: {name}")
        return read

    previous = nerfkern.set_value_checks(False)
    try:
        with monkeypatch.context() as m:
            for name in _SYNCS:
                m.setattr(torch.Tensor, name, refuse(f"Tensor.{name}"))
            m.setattr(torch, "nonzero", refuse("torch.nonzero"))
            out = r(o, d, perturb=True, generator=torch.Generator().manual_seed(1))
            terms = r.loss(out, target)
            terms.total.backward()
    finally:
        nerfkern.set_value_checks(previous)
    assert terms.distortion is not None and terms.opacity is not None and terms.coarse_mse is not None
    assert all(p.grad is not None for p in r.field.parameters())
    with monkeypatch.context() as m:  # the probe itself works: the old filter's bool() would fail
        m.setattr(torch.Tensor, "__bool__", refuse("Tensor.__bool__"))
        with pytest.raises(AssertionError, match="host read"):
            bool(out.rays.hit.all())


def test_the_box_is_checked_once_at_construction(monkeypatch):
    from nerfkern.nerf import bounds

    with pytest.raises(ValueError, match="min < max"):
        _model(aabb=(0.0, 0.0, 0.0, 1.0, -1.0, 1.0))
    with pytest.raises(ValueError, match=r"aabb\[4\] must be finite"):
        _model(aabb=(0.0, 0.0, 0.0, 1.0, math.inf, 1.0))
    r = _model("torch")
    assert r.aabb == (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)
    calls = []
    o, d = _rays(8, dtype=torch.float64)
    with monkeypatch.context() as m:
        m.setattr(bounds, "check_aabb", lambda *a: calls.append(a))
        r(o, d)
        r.render_rays_chunked(o, d)
    assert calls == []  # forward and evaluation use the box checked at construction
    box = torch.tensor([r.aabb], dtype=torch.float64)
    want = clip_to_box(o, d, box, r.near, r.far, reference.ray_aabb_intersect)
    got = r.rays(o, d)
    assert all(torch.equal(a, b) for a, b in zip((got.near, got.far, got.hit), want))
    # the warp backend's op gives the same bounds, bit for bit
    r.set_backend("warp")
    got = r.rays(o, d)
    assert all(torch.equal(a, b) for a, b in zip((got.near, got.far, got.hit), want))


def test_one_backend_switch_serves_every_part():
    from nerfkern.nerf.backend import BACKENDS, OPS, UsesOps, ops

    assert BACKENDS == ("warp", "torch")
    for name in OPS:
        assert getattr(ops("warp"), name) is getattr(nerfkern, name)
        assert getattr(ops("torch"), name) is getattr(reference, name)
    r = _model("warp", shared=False)
    parts = [m for m in r.modules() if isinstance(m, UsesOps)]
    assert {type(m).__name__ for m in parts} == {"NeRFModel", "NeRFMLP", "HierarchicalSampler", "VolumeRenderer",
                                                 "NeRFLoss"}
    assert all(m.ops is ops("warp") for m in parts)
    r.set_backend("torch")
    assert all(m.ops is ops("torch") and m.backend == "torch" for m in parts)
    assert r.field.ops.positional_encoding is r.fine_field.ops.positional_encoding is reference.positional_encoding
    with pytest.raises(ValueError, match="backend must be one of 'warp', 'torch', got 'jax'"):
        ops("jax")
    with pytest.raises(ValueError, match="backend"):
        NeRFMLP(backend="cuda")


def test_a_field_and_a_sampler_of_ones_own_plug_in():
    """The protocols are structural: any module with ``density`` and ``(x, d) -> (rgb, sigma)`` is
    a field, any module with ``sample``, ``before_step`` and ``skips_missed_rays`` a sampler."""
    from nerfkern.nerf.fields import Field
    from nerfkern.nerf.rays import Samples
    from nerfkern.nerf.samplers import Sampler, SamplerOutput, SampleStats

    class Fog(torch.nn.Module):
        """Constant density 0.5, colour (0.2, 0.3, 0.4) everywhere."""

        def density(self, x):
            return torch.full(x.shape[:-1], 0.5, dtype=x.dtype)

        def forward(self, x, d):
            return torch.tensor([0.2, 0.3, 0.4], dtype=x.dtype).expand(*x.shape[:-1], 3), self.density(x)

    class Midpoint(torch.nn.Module):
        """One sample per ray: the whole [near, far]."""

        skips_missed_rays = False

        def before_step(self, step, field):
            pass

        def sample(self, rays, field, renderer, *, perturb=False, generator=None):
            ts, te = rays.near[:, None], rays.far[:, None]
            dirs = rays.directions[:, None, :]
            x = rays.origins[:, None, :] + (0.5 * (ts + te))[..., None] * dirs
            norm = torch.linalg.vector_norm(rays.directions, dim=-1, keepdim=True)
            return SamplerOutput(Samples(ts, te, x, dirs, norm, rays.n_rays), SampleStats(rays.n_rays, rays.n_rays))

    assert isinstance(Fog(), Field) and isinstance(Midpoint(), Sampler)
    o, d = _rays(6, dtype=torch.float64)
    model = NeRFModel(Fog(), Midpoint(), near=2.0, far=6.0, background=None, backend="torch")
    out = model(o, d)
    # one interval of length 4 z-units: opacity 1 - exp(-0.5 |d| 4), colour its multiple
    acc = 1 - torch.exp(-0.5 * torch.linalg.vector_norm(d, dim=-1) * 4.0)
    assert torch.allclose(out.final.acc, acc, rtol=1e-12)
    assert torch.allclose(out.final.rgb, acc[:, None] * torch.tensor([0.2, 0.3, 0.4], dtype=torch.float64))
    assert out.stats == SampleStats(6, 6)
