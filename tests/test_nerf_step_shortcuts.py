"""Two shortcuts of the occupancy-grid training step, each bit for bit the step without it:
the field normalises and encodes the directions once per ray (``NGPField.forward``'s
``ray_indices``, the sampler's ``Samples.ray_directions``), and the visibility test and the
model's renderer run without value checks on nerfkern's own tensors
(``nerfkern._checks.trusted_inputs``)."""

import threading

import pytest
import torch

import nerfkern
from nerfkern import _checks as C
from nerfkern.nerf.fields.ngp import NGPField
from tests.test_nerf_encoding_reuse import _rays

BOX = (-1.0, -0.5, -1.5, 1.0, 1.5, 0.5)


def _field(dtype=torch.float32, seed=0, **kw):
    torch.manual_seed(seed)
    args = dict(n_levels=4, n_features_per_level=2, log2_hashmap_size=10, base_resolution=4, max_resolution=32,
                width=16)
    args.update(kw)
    f = NGPField(BOX, **args).to(dtype)
    with torch.no_grad():
        f.encoding.table.uniform_(-1.0, 1.0)
    return f


def _packed(n_rays, n, dtype, seed=0):
    """Points in the box, un-normalised ray directions ``[R, 3]`` and sorted ray indices ``[N]``
    (some rays without samples, one ray with a zero direction)."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(BOX[:3], dtype=dtype), torch.tensor(BOX[3:], dtype=dtype)
    x = lo + torch.rand(n, 3, generator=g, dtype=dtype) * (hi - lo)
    d = torch.randn(n_rays, 3, generator=g, dtype=dtype) * 3.0
    d[0] = 0.0
    ri = torch.sort(torch.randint(0, n_rays, (n,), generator=g)).values
    return x, d, ri


def _outputs_and_grads(f, x, d, cot, **kw):
    f.zero_grad(set_to_none=True)
    rgb, sigma = f(x, d, **kw)
    loss = (rgb * cot[0]).sum() + (sigma * cot[1]).sum()
    params = [p for p in f.parameters() if p.requires_grad]
    wrt = params + ([d] if d.requires_grad else [])
    return rgb.detach(), sigma.detach(), torch.autograd.grad(loss, wrt)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n_rays,n", [(1, 1), (3, 7), (50, 400)])
@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_per_ray_directions_give_the_gathered_directions_results_bitwise(dtype, n_rays, n, backend):
    f = _field(dtype, backend=backend)
    x, d, ri = _packed(n_rays, n, dtype)
    g = torch.Generator().manual_seed(3)
    cot = (torch.randn(n, 3, generator=g, dtype=dtype), torch.randn(n, generator=g, dtype=dtype))
    want = _outputs_and_grads(f, x, d.index_select(0, ri), cot)
    got = _outputs_and_grads(f, x, d, cot, ray_indices=ri)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    assert len(got[2]) == len(want[2])
    for a, b in zip(got[2], want[2]):
        assert torch.equal(a, b)


def test_per_ray_directions_gradient_reaches_the_rays():
    """With directions that require gradients, the per-ray gradient is the sum of its samples'
    (in another order than autograd's for the gathered rows: equal within rounding)."""
    f = _field(torch.float64)
    x, d, ri = _packed(6, 40, torch.float64)
    d[0] = 1.0  # a zero direction has no derivative of its normalisation
    d.requires_grad_(True)
    g = torch.Generator().manual_seed(4)
    cot = (torch.randn(40, 3, generator=g, dtype=torch.float64), torch.randn(40, generator=g, dtype=torch.float64))
    got = _outputs_and_grads(f, x, d, cot, ray_indices=ri)[2][-1]
    dg = d.detach().clone().requires_grad_(True)
    rgb, sigma = f(x, dg.index_select(0, ri))
    (want,) = torch.autograd.grad((rgb * cot[0]).sum() + (sigma * cot[1]).sum(), [dg])
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    assert got.abs().max() > 0


def test_per_ray_directions_with_appearance_embeddings():
    f = _field(appearance_dim=4, n_images=3)
    x, d, ri = _packed(5, 30, torch.float32)
    ids = torch.randint(0, 3, (30,), generator=torch.Generator().manual_seed(1))
    a = f(x, d.index_select(0, ri), image_ids=ids)
    b = f(x, d, image_ids=ids, ray_indices=ri)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    with pytest.raises(ValueError, match="image_ids must have the samples' leading shape"):
        f(x, d, image_ids=ids[:5], ray_indices=ri)


def test_per_ray_directions_checks():
    f = _field()
    x, d, ri = _packed(5, 30, torch.float32)
    with pytest.raises(TypeError, match="ray_indices must be an int64 tensor"):
        f(x, d, ray_indices=ri.int())
    with pytest.raises(TypeError, match="ray_indices must be an int64 tensor"):
        f(x, d, ray_indices=ri.tolist())
    with pytest.raises(ValueError, match="with ray_indices, x must be"):
        f(x, d, ray_indices=ri[:-1])
    with pytest.raises(ValueError, match="with ray_indices, x must be"):
        f(x[None], d, ray_indices=ri)
    with pytest.raises(ValueError, match="with ray_indices, x must be"):
        f(x, d[None], ray_indices=ri)


def _model(per_ray=True):
    from nerfkern.nerf.model import NeRFModel
    from nerfkern.nerf.samplers import OccGridSampler

    field = _field(density_bias=2.0)
    field.per_ray_directions = per_ray
    sampler = OccGridSampler(BOX, resolution=8, step_size=0.02, early_stop_eps=1e-2, alpha_thre=1e-3)
    model = NeRFModel(field, sampler, near=0.1, far=8.0, aabb=BOX)
    model.sampler.estimator.binaries.fill_(True)
    model.sampler.estimator.occs.fill_(1.0)
    return model


def test_sampler_hands_on_the_rays_directions():
    m = _model()
    o, d = _rays()
    s = m.sampler.sample(m.rays(o, d), m.field, m.renderer, perturb=True).samples
    assert s.ray_directions is not None and s.ray_directions.shape == (64, 3)
    assert torch.equal(s.directions, s.ray_directions.index_select(0, s.ray_indices))
    seen = {}
    forward = m.field.forward

    def spy(x, d, **kw):
        seen.update(d_shape=tuple(d.shape), ray_indices=kw.get("ray_indices"))
        return forward(x, d, **kw)

    m.field.forward = spy
    out = m(o, d, perturb=True)
    assert seen["d_shape"] == (64, 3) and seen["ray_indices"] is not None
    assert seen["ray_indices"].shape == (out.stats.samples,)
    m.field.per_ray_directions = False
    m(o, d, perturb=True)
    assert seen["ray_indices"] is None and seen["d_shape"][1] == 3 and seen["d_shape"][0] != 64


def _train(per_ray, checks, trusted=True, steps=5):
    torch.manual_seed(0)
    m = _model(per_ray)
    m.trusted_render = m.sampler.trusted_visibility = trusted
    m.train()
    opt = torch.optim.Adam(m.parameters(), lr=1e-2, eps=1e-15)
    previous = nerfkern.set_value_checks(checks)
    rec = []
    try:
        for step in range(steps):
            m.before_step(step)
            o, d = _rays(seed=step)
            torch.manual_seed(100 + step)
            out = m(o, d, perturb=True)
            loss = ((out.final.rgb - 0.25) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            rec.append((loss.detach(), out.final.rgb.detach(), out.final.weights.detach(), out.stats.samples,
                        out.stats.marched))
            opt.step()
    finally:
        nerfkern.set_value_checks(previous)
    return rec, [p.detach().clone() for p in m.parameters()]


def test_training_steps_are_bitwise_the_same_with_either_shortcut():
    base, pb = _train(per_ray=False, checks=True, trusted=False)  # every value checked
    assert any(r[3] < r[4] for r in base)  # the visibility test dropped samples
    for per_ray, checks, trusted in ((True, True, False), (False, True, True), (True, True, True),
                                     (True, False, True)):
        rec, p = _train(per_ray, checks, trusted)
        for a, b in zip(base, rec):
            assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1]) and torch.equal(a[2], b[2])
            assert a[3:] == b[3:]
        assert all(torch.equal(x, y) for x, y in zip(pb, p))


def test_trusted_inputs_turn_value_checks_off_on_this_thread_only():
    t0 = torch.tensor([0.0, 1.0])
    bad = dict(t_starts=t0, t_ends=t0 + 0.5, sigmas=torch.tensor([1.0, -1.0]), ray_indices=torch.tensor([0, 0]),
               n_rays=1)
    with pytest.raises(ValueError, match="sigmas must be >= 0"):
        nerfkern.render_visibility_from_density(**bad)
    assert C.value_checks_enabled()
    seen = []
    with C.trusted_inputs():
        assert not C.value_checks_enabled()
        nerfkern.render_visibility_from_density(**bad)  # not checked: a mask, no error
        with C.trusted_inputs():  # nests
            assert not C.value_checks_enabled()
        assert not C.value_checks_enabled()
        th = threading.Thread(target=lambda: seen.append(C.value_checks_enabled()))
        th.start()
        th.join()
        with pytest.raises(TypeError):  # structural checks still run
            nerfkern.render_visibility_from_density(t0.int(), t0, t0, ray_indices=torch.tensor([0, 0]))
    assert seen == [True]  # another thread checks as before
    assert C.value_checks_enabled()
    with pytest.raises(RuntimeError, match="boom"):
        with C.trusted_inputs():
            raise RuntimeError("boom")
    assert C.value_checks_enabled()  # restored after an exception
    previous = nerfkern.set_value_checks(False)
    try:
        with C.trusted_inputs():
            pass
        assert not C.value_checks_enabled()  # the global switch is left as it was
    finally:
        nerfkern.set_value_checks(previous)


def test_trusted_flags_pick_the_checked_calls(monkeypatch):
    """The visibility test and the renderer run inside ``trusted_inputs`` unless their flags
    are off; the march outside it."""
    import nerfkern.grid as grid
    import nerfkern.rendering as rendering

    seen = []
    for mod, name in ((grid, "march_intervals"), (rendering, "render_visibility_from_density"),
                      (rendering, "volume_render")):
        fn = getattr(mod, name)

        def spy(*a, _fn=fn, _name=name, **k):
            seen.append((_name, C.value_checks_enabled()))
            return _fn(*a, **k)

        monkeypatch.setattr(mod, name, spy)
    m = _model()
    m.sampler.estimator._ops = lambda: (grid.march_intervals, rendering.render_visibility_from_density,
                                        rendering.render_visibility_from_alpha, grid.compact_samples)

    class Ops:  # the renderer's ops, volume_render seen
        def __init__(self, ops):
            self._ops = ops

        def __getattr__(self, name):
            return rendering.volume_render if name == "volume_render" else getattr(self._ops, name)

    m.renderer.ops = Ops(m.renderer.ops)
    o, d = _rays()
    m(o, d, perturb=True)
    got = dict(seen)
    seen.clear()
    m.trusted_render = m.sampler.trusted_visibility = False
    m(o, d, perturb=True)
    assert got == {"march_intervals": True, "render_visibility_from_density": False, "volume_render": False}
    assert dict(seen) == {"march_intervals": True, "render_visibility_from_density": True, "volume_render": True}


def test_the_march_still_checks_the_rays():
    m = _model()
    o, d = _rays()
    o[3, 1] = float("nan")
    with pytest.raises(ValueError, match="must be finite"):
        m(o, d, perturb=True)
