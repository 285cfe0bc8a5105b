"""Every op against its pure-torch twin: float64 to rounding, float32 against the float64
reference of the same inputs; packed (packed_info and ray_indices) and batched layouts."""

import pytest
import torch
from hypothesis import given

import nerfkern as nk
import nerfkern.reference as ref
from nerfkern.testing import assert_close, assert_matches_reference, ragged_batch, ragged_batches

COUNTS = [5, 0, 17, 1, 64, 3, 0, 40]  # ragged, with empty rays


def _batch(dtype, device, seed=0, **kw):
    return ragged_batch(COUNTS, dtype=dtype, device=device, seed=seed, **kw)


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


def test_pack_info(device):
    idx = torch.tensor([0, 0, 2, 2, 2, 5], device=device)
    assert nk.pack_info(idx, 7).tolist() == [[0, 2], [2, 0], [2, 3], [5, 0], [5, 0], [5, 1], [6, 0]]
    assert nk.pack_info(idx).shape == (6, 2)  # n_rays inferred as max + 1
    assert nk.pack_info(torch.zeros(0, dtype=torch.int64, device=device), 3).tolist() == [[0, 0]] * 3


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
    assert torch.allclose(out.depths, torch.tensor([[0.5 * 0.5 + 0.25 * 1.5 + 0.125 * 2.5]], dtype=torch.float64))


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
