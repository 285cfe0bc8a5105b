"""Hypothesis properties on random ragged batches, extremes included."""

import math

import torch
from hypothesis import given, strategies as st

import nerfkern as nk
from nerfkern.testing import assert_close, ragged_batches


def _all_finite(*xs):
    return all(bool(torch.isfinite(x).all()) for x in xs)


@given(ragged_batches(max_rays=8, max_samples=16, dtype=torch.float32, extreme=True))
def test_weights_nonnegative_and_sum_at_most_one(batch):
    out = nk.volume_render(*batch.packed_args())
    assert bool((out.weights >= 0).all())
    assert bool((out.opacities <= 1 + 1e-6).all()) and bool((out.opacities >= 0).all())
    assert _all_finite(out.colors, out.opacities, out.weights)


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


@given(ragged_batches(max_rays=6, max_samples=12, dtype=torch.float64, uniform=True))
def test_visibility_agrees_with_early_stopping(batch):
    eps = 0.05
    vis = nk.render_visibility_from_density(batch.t_starts, batch.t_ends, batch.sigmas, batch.packed_info,
                                            early_stop_eps=eps)
    out = nk.volume_render(*batch.packed_args(), early_stop_eps=eps)
    assert bool((out.weights[~vis] == 0).all())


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
