"""The occupancy-grid sampler hands its visibility test's hash-grid encoding (and positions) on
to the training pass: same results, bit for bit, and the handed-on rows are the kept samples'."""

import pytest
import torch

from nerfkern.nerf.fields.ngp import NGPField

BOX = (-1.0, -0.5, -1.5, 1.0, 1.5, 0.5)


def _field(dtype=torch.float32, **kw):
    torch.manual_seed(kw.pop("seed", 0))
    args = dict(n_levels=4, n_features_per_level=2, log2_hashmap_size=10, base_resolution=4, max_resolution=32,
                width=16, reuse_density_mlp=False)  # the hash-grid encoding alone (tests/test_nerf_fused_mlp.py: more)
    args.update(kw)
    f = NGPField(BOX, **args).to(dtype)
    with torch.no_grad():
        f.encoding.table.uniform_(-1.0, 1.0)  # features that differ from point to point
    return f


def _points(n, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(BOX[:3], dtype=dtype), torch.tensor(BOX[3:], dtype=dtype)
    return lo + torch.rand(n, 3, generator=g, dtype=dtype) * (hi - lo)


def _grads(f, x, d, encoding=None, cot=None):
    f.zero_grad(set_to_none=True)
    rgb, sigma = f(x, d) if encoding is None else f(x, d, encoding=encoding)
    loss = (rgb * cot[0]).sum() + (sigma * cot[1]).sum()
    grads = torch.autograd.grad(loss, [f.encoding.table, *[p for p in f.parameters() if p is not f.encoding.table]]
                                + ([x] if x.requires_grad else []))
    return rgb.detach(), sigma.detach(), grads


@pytest.mark.parametrize("backend", ["warp", "torch"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("x_grad", [False, True])
def test_given_encoding_gives_the_fields_outputs_and_gradients(backend, dtype, x_grad):
    f = _field(dtype, backend=backend)
    x = _points(200, dtype=dtype).requires_grad_(x_grad)
    d = torch.randn(200, 3, dtype=dtype, generator=torch.Generator().manual_seed(1))
    g = torch.Generator().manual_seed(2)
    cot = (torch.randn(200, 3, dtype=dtype, generator=g), torch.randn(200, dtype=dtype, generator=g))
    with torch.no_grad():
        sigma0, enc = f.density_and_encoding(x)
    assert enc.shape == (200, 8) and enc.dtype == dtype and not enc.requires_grad
    assert torch.equal(sigma0, f.density(x))
    want = _grads(f, x, d, cot=cot)
    got = _grads(f, x, d, encoding=enc, cot=cot)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    assert len(got[2]) == len(want[2])
    for a, b in zip(got[2], want[2]):
        assert torch.equal(a, b)
    # without gradients (evaluation) the given encoding is used as it is
    with torch.no_grad():
        rgb, sigma = f(x, d, encoding=enc)
    assert torch.equal(rgb, want[0]) and torch.equal(sigma, want[1])


def test_a_wrong_encoding_changes_the_outputs_and_the_table_gradient():
    """The given rows are what the field computes with: rows of other points give other
    colours and densities (the checks below would catch a sampler that handed on the wrong rows)."""
    f = _field()
    x, d = _points(64), torch.randn(64, 3, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        _, enc = f.density_and_encoding(x)
    rgb, sigma = f(x, d, encoding=enc.roll(1, 0))
    want_rgb, want_sigma = f(x, d)
    assert not torch.equal(rgb, want_rgb) and not torch.equal(sigma, want_sigma)


def test_given_encoding_checks():
    f = _field()
    x, d = _points(10), torch.ones(10, 3)
    with torch.no_grad():
        _, enc = f.density_and_encoding(x)
    for bad in (enc[:9], enc[:, :7], enc.double()):
        with pytest.raises(ValueError, match="encoding"):
            f(x, d, encoding=bad)


# ------------------------------------------------------------------ the sampler and the model


def _model(backend="warp", reuse=True, **kw):
    from nerfkern.nerf.model import NeRFModel
    from nerfkern.nerf.samplers import OccGridSampler

    field = _field(backend=backend, density_bias=2.0,  # dense enough that the rays saturate
                   reuse_density_mlp=kw.pop("reuse_density_mlp", True))
    sampler = OccGridSampler(BOX, resolution=8, step_size=0.02, early_stop_eps=kw.pop("early_stop_eps", 1e-2),
                             alpha_thre=kw.pop("alpha_thre", 1e-3), backend=backend, reuse_encoding=reuse)
    model = NeRFModel(field, sampler, near=0.1, far=8.0, aabb=BOX, backend=backend, **kw)
    est = model.sampler.estimator
    est.binaries.fill_(True)  # every cell occupied until a refresh
    est.occs.fill_(1.0)
    return model


def _rays(n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    o = torch.tensor([0.0, 0.5, 3.0]) + 0.3 * torch.randn(n, 3, generator=g)
    d = torch.tensor([0.0, 0.0, -1.0]) + 0.3 * torch.randn(n, 3, generator=g)
    return o, d


@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_sampler_hands_on_the_kept_samples_rows(backend):
    m = _model(backend)
    o, d = _rays()
    out = m.sampler.sample(m.rays(o, d), m.field, m.renderer, perturb=True)
    s = out.samples
    assert 0 < s.count < out.stats.marched  # the test kept some samples, not all
    assert isinstance(s.encoding, tuple)  # with the density network's values (tests/test_nerf_fused_mlp.py)
    assert s.encoding[0].shape == (s.count, 8)
    with torch.no_grad():
        _, enc = m.field.density_and_encoding(s.positions)
    assert torch.equal(s.encoding[0], enc[0])  # the rows are the encoding of the kept positions
    torch.manual_seed(5)  # the same jitter: the positions are those the sampler computes without reuse
    a = m.sampler.sample(m.rays(o, d), m.field, m.renderer, perturb=True).samples
    m.sampler.reuse_encoding = False
    torch.manual_seed(5)
    b = m.sampler.sample(m.rays(o, d), m.field, m.renderer, perturb=True).samples
    assert b.encoding is None
    for name in ("t_starts", "t_ends", "positions", "directions", "sigma_scale", "ray_indices"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


def test_no_visibility_test_hands_nothing_on_and_positions_with_gradients_are_recomputed():
    m = _model(early_stop_eps=0.0, alpha_thre=0.0)
    o, d = _rays()
    assert m.sampler.sample(m.rays(o, d), m.field, m.renderer).samples.encoding is None
    m = _model()
    o = o.requires_grad_()
    out = m(o, d)
    out.final.rgb.sum().backward()
    assert o.grad is not None and o.grad.abs().sum() > 0  # gradients reach the ray origins through the positions


def test_training_steps_are_bitwise_those_without_reuse(backend="warp"):
    """Several Adam steps with and without reuse: the same losses, outputs and parameters, bit
    for bit (the grid refreshed from the field between them, so the kept samples change)."""
    runs = []
    for reuse in (False, True):
        torch.manual_seed(0)
        m = _model(backend, reuse=reuse)
        m.train()
        opt = torch.optim.Adam(m.parameters(), lr=1e-2, eps=1e-15)
        rec = []
        for step in range(6):
            m.before_step(step)
            o, d = _rays(seed=step)
            torch.manual_seed(100 + step)  # the march's jitter
            out = m(o, d, perturb=True)
            target = torch.full_like(out.final.rgb, 0.25)
            loss = ((out.final.rgb - target) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            rec.append((loss.detach(), out.final.rgb.detach(), out.stats.samples, out.stats.marched,
                        m.field.encoding.table.grad.clone()))
            opt.step()
        runs.append((rec, [p.detach().clone() for p in m.parameters()]))
    (a, pa), (b, pb) = runs
    assert any(r[2] < r[3] for r in a)  # some steps dropped marched samples
    for ra, rb in zip(a, b):
        assert torch.equal(ra[0], rb[0]) and torch.equal(ra[1], rb[1]) and ra[2:4] == rb[2:4]
        assert torch.equal(ra[4], rb[4])
    assert all(torch.equal(x, y) for x, y in zip(pa, pb))


def test_chunked_rendering_is_unchanged():
    m = _model()
    m.eval()
    o, d = _rays(200)
    a = m.render_rays_chunked(o, d, chunk=64)
    m.sampler.reuse_encoding = False
    b = m.render_rays_chunked(o, d, chunk=64)
    assert torch.equal(a.rgb, b.rgb) and torch.equal(a.depth, b.depth) and torch.equal(a.acc, b.acc)


def test_keep_visible_mask_and_checks():
    from nerfkern import OccGridEstimator

    est = OccGridEstimator([*BOX], resolution=8)
    est.binaries.fill_(True)
    o, d = _rays(16)
    d = d / d.norm(dim=-1, keepdim=True)
    ri, ts, te, info = est.march(o, d, render_step_size=0.05, near_plane=0.0, far_plane=8.0)
    sig = torch.rand(ts.shape[0], generator=torch.Generator().manual_seed(0)) * 40
    kept = est.keep_visible(ri, ts, te, info, sigmas=sig, early_stop_eps=1e-2)
    *with_mask, mask = est.keep_visible(ri, ts, te, info, sigmas=sig, early_stop_eps=1e-2, return_mask=True)
    assert mask.dtype == torch.bool and mask.shape == ts.shape and 0 < int(mask.sum()) < ts.shape[0]
    for a, b, full in zip(kept, with_mask, (ri, ts, te)):
        assert torch.equal(a, b) and torch.equal(a, full[mask])
    with pytest.raises(TypeError, match="return_mask"):
        est.keep_visible(ri, ts, te, info, sigmas=sig, return_mask=1)
    from nerfkern.nerf.samplers import OccGridSampler

    with pytest.raises(TypeError, match="reuse_encoding"):
        OccGridSampler(BOX, reuse_encoding="yes")


def test_reuse_with_appearance_embeddings_routes_the_image_ids():
    """With an appearance embedding, the handed-on encoding and the image ids both reach the
    field: the outputs and gradients equal those without reuse, and differ between images."""
    from nerfkern.nerf.model import NeRFModel
    from nerfkern.nerf.samplers import OccGridSampler

    outs = []
    for reuse in (False, True):
        torch.manual_seed(0)
        field = _field(density_bias=2.0, appearance_dim=4, n_images=3, reuse_density_mlp=True)
        with torch.no_grad():
            field.appearance.weight.normal_()
        sampler = OccGridSampler(BOX, resolution=8, step_size=0.02, early_stop_eps=1e-2, alpha_thre=1e-3,
                                 reuse_encoding=reuse)
        m = NeRFModel(field, sampler, near=0.1, far=8.0, aabb=BOX)
        m.sampler.estimator.binaries.fill_(True)
        m.sampler.estimator.occs.fill_(1.0)
        o, d = _rays()
        ids = torch.arange(o.shape[0]) % 3
        rgb = []
        for image_ids in (ids, (ids + 1) % 3):
            torch.manual_seed(7)
            out = m(o, d, perturb=True, image_ids=image_ids)
            rgb.append(out.final.rgb)
        rgb[0].sum().backward()
        outs.append((rgb[0].detach(), rgb[1].detach(), field.appearance.weight.grad.clone(),
                     field.encoding.table.grad.clone()))
    (a0, a1, ga, ta), (b0, b1, gb, tb) = outs
    assert not torch.equal(a0, a1)  # the image ids reached the colour network
    assert torch.equal(a0, b0) and torch.equal(a1, b1) and torch.equal(ga, gb) and torch.equal(ta, tb)
