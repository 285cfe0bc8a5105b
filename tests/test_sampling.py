"""searchsorted, sample_pdf, sample_pdf_inverse_cdf and merge_sorted: against torch, their
twins, the original NeRF code, an analytic CDF (Kolmogorov-Smirnov), and bad input."""

import doctest
import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from scipy import stats

import nerfkern as nk
import nerfkern.reference as ref
import nerfkern.sampling
from nerfkern import _launch
from nerfkern._strata import draw_u
from nerfkern import set_value_checks
from nerfkern.testing import assert_close, sorted_rows, tolerance


@pytest.fixture
def checks_off():
    previous = set_value_checks(False)
    yield
    set_value_checks(previous)


def _info(counts):
    c = torch.as_tensor(counts, dtype=torch.int64)
    return torch.stack([torch.cumsum(c, 0) - c, c], -1)


def _pdf_batch(n_rays, n_bins, dtype, device="cpu", seed=0, zero_frac=0.3, floor=0.0):
    g = torch.Generator().manual_seed(seed)
    bins = torch.sort(torch.rand(n_rays, n_bins + 1, generator=g, dtype=torch.float64), -1).values * 4 + 2
    w = torch.rand(n_rays, n_bins, generator=g, dtype=torch.float64) + floor
    w[torch.rand(n_rays, n_bins, generator=g) < zero_frac] = 0.0
    return bins.to(dtype=dtype, device=device), w.to(dtype=dtype, device=device)


def _sorted_u(shape, dtype, seed=0, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    return torch.sort(torch.rand(shape, generator=g, dtype=dtype), -1).values.to(device)


# ------------------------------------------------------------------------ searchsorted


def test_searchsorted_golden_table():
    # hand-computed: ties, repeats, below/above the range, +-inf, NaN (torch puts NaN last)
    seq = torch.tensor([[1.0, 2.0, 2.0, 2.0, 5.0], [0.0, 0.0, 0.0, 0.0, 0.0]])
    v = torch.tensor([[0.0, 1.0, 2.0, 3.0, 5.0, 9.0, -math.inf, math.inf, math.nan],
                      [-1.0, 0.0, 1.0, 0.0, 0.0, 0.0, -math.inf, math.inf, math.nan]])
    left = [[0, 0, 1, 4, 4, 5, 0, 5, 5], [0, 0, 5, 0, 0, 0, 0, 5, 5]]
    right = [[0, 1, 4, 4, 5, 5, 0, 5, 5], [0, 5, 5, 5, 5, 5, 0, 5, 5]]
    assert nk.searchsorted(seq, v).tolist() == left
    assert nk.searchsorted(seq, v, side="right").tolist() == right
    assert torch.equal(torch.searchsorted(seq, v), torch.tensor(left))
    assert torch.equal(torch.searchsorted(seq, v, side="right"), torch.tensor(right))


@given(data=st.data(), dtype=st.sampled_from([torch.float32, torch.float64]), side=st.sampled_from(["left", "right"]))
def test_searchsorted_equals_torch(data, dtype, side):
    seq = data.draw(sorted_rows(dtype=dtype))
    values = data.draw(sorted_rows(n_rows=seq.shape[0], dtype=dtype, nan=True))  # NaN values included
    values = values[:, torch.randperm(values.shape[1], generator=torch.Generator().manual_seed(0))]
    got = nk.searchsorted(seq, values, side=side)
    assert got.dtype == torch.int64
    assert torch.equal(got, torch.searchsorted(seq, values, side=side))
    assert torch.equal(got, ref.searchsorted(seq, values, side=side))


@given(data=st.data(), side=st.sampled_from(["left", "right"]))
def test_searchsorted_packed_equals_batched_on_the_same_rays(data, side):
    seq = data.draw(sorted_rows(min_rows=1, dtype=torch.float64))
    n_rays = seq.shape[0]
    values = data.draw(sorted_rows(n_rows=n_rays, dtype=torch.float64)).flip(-1)
    s_counts = data.draw(st.lists(st.integers(0, seq.shape[1]), min_size=n_rays, max_size=n_rays))
    v_counts = data.draw(st.lists(st.integers(0, values.shape[1]), min_size=n_rays, max_size=n_rays))
    seq_packed = torch.cat([seq[r, :c] for r, c in enumerate(s_counts)])
    val_packed = torch.cat([values[r, :c] for r, c in enumerate(v_counts)])
    info, vinfo = _info(s_counts), _info(v_counts)
    got = nk.searchsorted(seq_packed, val_packed, side, packed_info=info, values_packed_info=vinfo)
    want = torch.cat([torch.searchsorted(seq[r, :s].contiguous(), values[r, :v].contiguous(), side=side)
                      for r, (s, v) in enumerate(zip(s_counts, v_counts))])
    assert torch.equal(got, want)  # ray-relative indices, exactly the batched answer per ray
    assert torch.equal(got, ref.searchsorted(seq_packed, val_packed, side, info, vinfo))
    # packed sequence, batched values (and the converse) on full rows
    full = _info([seq.shape[1]] * n_rays)
    assert torch.equal(nk.searchsorted(seq.reshape(-1), values, side, packed_info=full),
                       torch.searchsorted(seq, values, side=side))
    vfull = _info([values.shape[1]] * n_rays)
    assert torch.equal(nk.searchsorted(seq, values.reshape(-1), side, values_packed_info=vfull),
                       torch.searchsorted(seq, values, side=side).reshape(-1))


def test_searchsorted_layouts_and_devices(device, dtype):
    g = torch.Generator().manual_seed(0)
    seq = torch.sort(torch.randint(0, 6, (2, 3, 7), generator=g), -1).values.to(dtype=dtype, device=device)
    v = torch.randint(-1, 8, (2, 3, 5), generator=g).to(dtype=dtype, device=device)
    for side in ("left", "right"):
        assert torch.equal(nk.searchsorted(seq, v, side), torch.searchsorted(seq, v, side=side))  # leading dims
        one = seq[0, 0]
        assert torch.equal(nk.searchsorted(one, v, side), torch.searchsorted(one, v, side=side))  # 1-D sequence
        assert torch.equal(nk.searchsorted(one, v[0, 0, 0], side), torch.searchsorted(one, v[0, 0, 0], side=side))
    # empty sequences, no values, zero rays
    e = torch.zeros(3, 0, dtype=dtype, device=device)
    assert nk.searchsorted(e, torch.ones(3, 2, dtype=dtype, device=device)).tolist() == [[0, 0]] * 3
    assert nk.searchsorted(seq, v[..., :0]).shape == (2, 3, 0)
    assert nk.searchsorted(seq[:0], v[:0]).shape == (0, 3, 5)
    # packed with empty rays and values outside every segment (they get 0)
    sp = torch.tensor([1.0, 2.0, 3.0, 0.5], dtype=dtype, device=device)
    vp = torch.tensor([9.0, 2.5, 0.0, 7.0, 0.5], dtype=dtype, device=device)
    got = nk.searchsorted(sp, vp, "left", torch.tensor([[0, 3], [3, 0], [3, 1]], device=device),
                          torch.tensor([[1, 2], [3, 1], [4, 1]], device=device))
    assert got.tolist() == [0, 2, 0, 0, 0]


# -------------------------------------------------------------------------- sample_pdf


def _assert_samples_close(t, t_ref, bins, w, padding=0.0):
    """``t`` vs ``t_ref`` within the dtype's tolerance plus the CDF's own rounding mapped into t.

    Inverting a CDF amplifies an error in u by the local inverse density ``width_i / p_i``:
    the kernel and the reference sum the CDF in different orders, so both may differ by
    ~(S + 4) ulps in u; this adds exactly that slack (it is negligible in float64).
    """
    dtype = t.dtype
    tol = tolerance(dtype)
    b, wd = bins.double().cpu(), (w.double().cpu() + padding).clamp_min(0)
    tr = t_ref.double().cpu()
    i = (torch.searchsorted(b.contiguous(), tr.contiguous(), side="right") - 1).clamp(0, wd.shape[-1] - 1)
    width = torch.gather(b[..., 1:] - b[..., :-1], -1, i)
    p = torch.gather(wd, -1, i) / wd.sum(-1, keepdim=True).clamp_min(1e-300)
    slope = torch.where(p > 0, width / p, torch.zeros_like(p))
    slack = (wd.shape[-1] + 4) * torch.finfo(dtype).eps * slope
    err = (t.double().cpu() - tr).abs()
    bound = tol.rtol * tr.abs() + tol.atol * max(1.0, float(tr.abs().max())) + slack
    assert bool((err <= bound).all()), f"worst {(err / bound).max():.3g}x the bound"


def test_sample_pdf_matches_reference_given_u(device, dtype):
    bins, w = _pdf_batch(40, 24, dtype, device, seed=1)
    w[5] = 0.0  # an all-zero ray: uniform
    u = _sorted_u((40, 50), dtype, seed=2, device=device)
    u[:, 0], u[:, -1] = 0.0, 1.0  # both ends, with leading / trailing zero-weight bins around
    for padding in (0.0, 0.01):
        got = nk.sample_pdf(bins, w, 50, u=u, padding=padding)
        want = ref.sample_pdf(bins.double(), w.double(), 50, u=u.double(), padding=padding)
        _assert_samples_close(got, want, bins, w, padding)
    # float64 bit-for-bit in practice; the tolerance is the 1e-12 contract
    if dtype == torch.float64:
        assert_close(nk.sample_pdf(bins, w, 50, u=u), ref.sample_pdf(bins, w, 50, u=u))


@pytest.mark.parametrize("stratified", [False, True])
def test_sample_pdf_u_draws_are_reproducible_and_shared_with_the_twin(stratified):
    bins, w = _pdf_batch(8, 10, torch.float64, seed=3)
    a = nk.sample_pdf(bins, w, 16, stratified=stratified, generator=torch.Generator().manual_seed(7))
    b = nk.sample_pdf(bins, w, 16, stratified=stratified, generator=torch.Generator().manual_seed(7))
    c = ref.sample_pdf(bins, w, 16, stratified=stratified, generator=torch.Generator().manual_seed(7))
    u = draw_u((8,), 16, stratified, torch.Generator().manual_seed(7), torch.float64, torch.device("cpu"))
    assert torch.equal(a, b)
    assert_close(a, c)
    assert_close(a, nk.sample_pdf(bins, w, 16, u=u))
    if not stratified:
        assert torch.equal(u, (torch.arange(16, dtype=torch.float64) + 0.5) / 16)
    else:
        d = nk.sample_pdf(bins, w, 16, stratified=True, generator=torch.Generator().manual_seed(8))
        assert not torch.equal(a, d)
        k = torch.arange(16)
        assert bool(((u >= k / 16) & (u <= (k + 1) / 16)).all())  # one draw per stratum


@given(data=st.data(), dtype=st.sampled_from([torch.float32, torch.float64]), stratified=st.booleans())
def test_sample_pdf_properties(data, dtype, stratified):
    """Sorted, inside [bins_0, bins_S], and only in bins of positive weight (padding == 0)."""
    bins = data.draw(sorted_rows(min_rows=1, max_rows=5, min_len=2, max_len=10, dtype=dtype,
                                 pool=[0.0, 0.25, 1.0, 1.5, 4.0]))
    n_rays, n_bins = bins.shape[0], bins.shape[1] - 1
    w = torch.tensor(data.draw(st.lists(st.sampled_from([0.0, 0.0, 1e-3, 0.5, 1.0, 7.0]),
                                        min_size=n_rays * n_bins, max_size=n_rays * n_bins)), dtype=dtype)
    w = w.reshape(n_rays, n_bins)
    n = data.draw(st.integers(1, 24))
    t = nk.sample_pdf(bins, w, n, stratified=stratified, generator=torch.Generator().manual_seed(0))
    assert t.shape == (n_rays, n) and t.dtype == dtype
    assert bool((t[:, 1:] >= t[:, :-1]).all())
    assert bool(((t >= bins[:, :1]) & (t <= bins[:, -1:])).all())
    positive = w > 0
    has_weight = positive.any(-1)
    wide = bins[:, 1:] > bins[:, :-1]
    in_bin = (bins[:, None, :-1] <= t[..., None]) & (t[..., None] <= bins[:, None, 1:])
    # rows of zero weight sample uniformly: only bins of positive width (any bin if none has width)
    uniform_ok = torch.where(wide.any(-1, keepdim=True), wide, torch.ones_like(wide))
    eligible = torch.where(has_weight[:, None], positive, uniform_ok)
    ok = (in_bin & eligible[:, None, :]).any(-1)
    assert bool(ok.all()), (bins, w, t)
    u = draw_u((n_rays,), n, stratified, torch.Generator().manual_seed(0), dtype, torch.device("cpu"))
    assert torch.equal(t, nk.sample_pdf(bins, w, n, u=u))
    _assert_samples_close(t, ref.sample_pdf(bins.double(), w.double(), n, u=u.double()), bins, w)


def _piecewise_linear_cdf(bins: np.ndarray, w: np.ndarray):
    c = np.concatenate([[0.0], np.cumsum(w) / w.sum()])
    return lambda x: np.interp(x, bins, c)


def test_sample_pdf_kolmogorov_smirnov_against_the_analytic_cdf():
    """Stratified samples of 64 identical rays, pooled (2048 samples), at alpha = 0.01.

    The KS p-value assumes i.i.d. samples; stratified ones are closer to the CDF than i.i.d.
    ones, so the test is conservative for a correct sampler, and a wrong CDF still fails it
    (checked below: it rejects the same samples against a uniform CDF, and rejects a sampler
    that ignores the within-bin linearity)."""
    bins = torch.tensor([0.0, 0.5, 2.0, 2.25, 3.0, 5.0], dtype=torch.float64)
    w = torch.tensor([0.3, 0.0, 2.0, 1.0, 0.5], dtype=torch.float64)
    g = torch.Generator().manual_seed(1234)
    t = nk.sample_pdf(bins.expand(64, -1), w.expand(64, -1), 32, stratified=True, generator=g).reshape(-1).numpy()
    cdf = _piecewise_linear_cdf(bins.numpy(), w.numpy())
    assert stats.kstest(t, cdf).pvalue > 0.01
    assert stats.kstest(t, stats.uniform(0, 5).cdf).pvalue < 1e-6
    # i.i.d. sorted u: the textbook setting of the test
    u = _sorted_u((64, 32), torch.float64, seed=99)
    t_iid = nk.sample_pdf(bins.expand(64, -1), w.expand(64, -1), 32, u=u).reshape(-1).numpy()
    assert stats.kstest(t_iid, cdf).pvalue > 0.01
    # a sampler snapping to bin centres has the right bin masses but the wrong CDF: rejected
    centres = (bins[:-1] + bins[1:]).numpy() / 2
    idx = np.clip(np.searchsorted(bins.numpy(), t_iid, side="right") - 1, 0, 4)
    assert stats.kstest(centres[idx], cdf).pvalue < 1e-6


def test_sample_pdf_all_zero_weights_sample_uniformly():
    bins = torch.tensor([[1.0, 1.5, 4.0, 5.0], [2.0, 2.0, 2.0, 2.0]], dtype=torch.float64)
    w = torch.zeros(2, 3, dtype=torch.float64)
    t = nk.sample_pdf(bins, w, 8)
    u = (torch.arange(8, dtype=torch.float64) + 0.5) / 8
    assert_close(t[0], 1.0 + 4.0 * u)  # uniform on [bins_0, bins_S], whatever the bin widths
    assert torch.equal(t[1], torch.full((8,), 2.0, dtype=torch.float64))  # degenerate bins
    g = torch.Generator().manual_seed(5)
    ts = nk.sample_pdf(bins[:1].expand(256, -1), w[:1].expand(256, -1), 16, stratified=True, generator=g)
    assert stats.kstest(ts.reshape(-1).numpy(), stats.uniform(1.0, 4.0).cdf).pvalue > 0.01
    assert_close(t, ref.sample_pdf(bins, w, 8))


def test_sample_pdf_padding_shapes_and_detach():
    bins, w = _pdf_batch(6, 9, torch.float64, seed=4)
    u = _sorted_u((6, 11), torch.float64, seed=5)
    assert_close(nk.sample_pdf(bins, w, 11, u=u, padding=0.01), nk.sample_pdf(bins, w + 0.01, 11, u=u))
    # u shared by every ray ([n]) == the same row repeated
    assert torch.equal(nk.sample_pdf(bins, w, 11, u=u[0]), nk.sample_pdf(bins, w, 11, u=u[:1].expand(6, -1)))
    # leading dims
    lead = nk.sample_pdf(bins.reshape(2, 3, 10), w.reshape(2, 3, 9), 11, u=u.reshape(2, 3, 11))
    assert torch.equal(lead.reshape(6, 11), nk.sample_pdf(bins, w, 11, u=u))
    assert nk.sample_pdf(bins[:0], w[:0], 4).shape == (0, 4)
    assert nk.sample_pdf(bins[0], w[0], 3).shape == (3,)  # one unbatched ray
    # detached: no gradient flows through the samples
    wq = w.clone().requires_grad_()
    bq = bins.clone().requires_grad_()
    t = nk.sample_pdf(bq, wq, 5)
    assert not t.requires_grad and t.grad_fn is None


def test_large_outputs_with_huge_page_advice():
    t = _launch.empty_output((5, (40 << 20) // 20), torch.float32, torch.device("cpu"))  # 40 MiB
    assert t.shape == (5, 2 << 20) and t.dtype == torch.float32
    t.fill_(1.5)
    assert float(t.sum()) == 1.5 * t.numel()
    assert _launch.empty_output((3, 2), torch.int64, torch.device("cpu")).shape == (3, 2)


def test_sample_pdf_large_batch_uses_threads_bitwise_identically(monkeypatch):
    bins, w = _pdf_batch(300, 16, torch.float32, seed=6)
    monkeypatch.setattr(_launch, "MIN_SAMPLES_PER_CHUNK", 1)
    old = torch.get_num_threads()
    try:
        outs = []
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            outs.append(nk.sample_pdf(bins, w, 20, stratified=True, generator=torch.Generator().manual_seed(0)))
    finally:
        torch.set_num_threads(old)
    assert torch.equal(outs[0], outs[1]) and torch.equal(outs[0], outs[2])


# --------------------------------------------------------------- sample_pdf_inverse_cdf


def article_sample_pdf_inverse_cdf(t_coarse, weights, num_fine_samples):
    """The article's function, verbatim (it raises a shape error)."""
    pdf = (weights + 1e-5) / torch.sum(weights + 1e-5, dim=-1, keepdim=True)
    cdf = torch.cumsum(pdf, dim=-1)
    cdf = torch.cat([torch.zeros_like(cdf[..., :1]), cdf], dim=-1)  # [N_rays, N_c + 1]
    u = torch.rand(*cdf.shape[:-1], num_fine_samples, device=cdf.device).contiguous()
    inds = torch.searchsorted(cdf, u, right=True)
    below = torch.clamp(inds - 1, min=0)
    above = torch.clamp(inds, max=cdf.shape[-1] - 1)
    inds_g = torch.stack([below, above], dim=-1)
    matched_shape = (*inds_g.shape[:-2], inds_g.shape[-2], cdf.shape[-1])
    cdf_g = torch.gather(cdf.unsqueeze(-2).expand(matched_shape), -1, inds_g)
    t_g = torch.gather(t_coarse.unsqueeze(-2).expand(matched_shape), -1, inds_g)
    denom = cdf_g[..., 1] - cdf_g[..., 0]
    denom = torch.where(denom < 1e-5, torch.ones_like(denom), denom)
    t_fine = t_g[..., 0] + (u - cdf_g[..., 0]) / denom * (t_g[..., 1] - t_g[..., 0])
    return t_fine.detach()


def original_nerf_sample_pdf(bins, weights, u):
    """The original NeRF code's ``sample_pdf`` (nerf-pytorch ``run_nerf_helpers.py``), with ``u``
    passed in instead of drawn."""
    weights = weights + 1e-5  # prevent nans
    pdf = weights / torch.sum(weights, -1, keepdim=True)
    cdf = torch.cumsum(pdf, -1)
    cdf = torch.cat([torch.zeros_like(cdf[..., :1]), cdf], -1)
    u = u.expand(*cdf.shape[:-1], u.shape[-1]).contiguous()
    inds = torch.searchsorted(cdf, u, right=True)
    below = torch.max(torch.zeros_like(inds - 1), inds - 1)
    above = torch.min((cdf.shape[-1] - 1) * torch.ones_like(inds), inds)
    inds_g = torch.stack([below, above], -1)
    matched_shape = [inds_g.shape[0], inds_g.shape[1], cdf.shape[-1]]
    cdf_g = torch.gather(cdf.unsqueeze(1).expand(matched_shape), 2, inds_g)
    bins_g = torch.gather(bins.unsqueeze(1).expand(matched_shape), 2, inds_g)
    denom = cdf_g[..., 1] - cdf_g[..., 0]
    denom = torch.where(denom < 1e-5, torch.ones_like(denom), denom)
    t = (u - cdf_g[..., 0]) / denom
    return bins_g[..., 0] + t * (bins_g[..., 1] - bins_g[..., 0])


def _coarse(n_rays=16, n_coarse=64, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    t = 2.0 + 4.0 * (torch.arange(n_coarse, dtype=dtype) + torch.rand(n_rays, n_coarse, generator=g, dtype=dtype)) / n_coarse
    w = torch.rand(n_rays, n_coarse, generator=g, dtype=dtype) ** 3 + 0.02  # every bin above the 1e-5 fudge
    return t, w


def test_article_version_raises_the_shape_error():
    t, w = _coarse(4, 8)
    with pytest.raises(RuntimeError, match="expanded size"):
        article_sample_pdf_inverse_cdf(t, w, 16)


def test_sample_pdf_inverse_cdf_equals_the_original_nerf_code_given_the_same_u():
    t, w = _coarse()
    mids = 0.5 * (t[..., 1:] + t[..., :-1])
    n = 128
    # deterministic: our centred strata fed to the original
    u = (torch.arange(n, dtype=torch.float64) + 0.5) / n
    got = nk.sample_pdf_inverse_cdf(t, w, n, stratified=False)
    assert_close(got, original_nerf_sample_pdf(mids, w[..., 1:-1], u), tol=tolerance(torch.float64))
    # stratified: the same generator state gives the same u
    got = nk.sample_pdf_inverse_cdf(t, w, n, generator=torch.Generator().manual_seed(3))
    u = draw_u((16,), n, True, torch.Generator().manual_seed(3), torch.float64, torch.device("cpu"))
    assert_close(got, original_nerf_sample_pdf(mids, w[..., 1:-1], u))
    assert_close(got, ref.sample_pdf_inverse_cdf(t, w, n, generator=torch.Generator().manual_seed(3)))
    # the bins: fine samples lie between the first and last coarse midpoints
    assert bool(((got >= mids[:, :1]) & (got <= mids[:, -1:])).all())


def test_sample_pdf_inverse_cdf_bins_are_the_interior_midpoints():
    # only interior weights matter: changing the first and last weight changes nothing
    t, w = _coarse(4, 10, seed=2)
    w2 = w.clone()
    w2[:, 0], w2[:, -1] = 100.0, 0.0
    a = nk.sample_pdf_inverse_cdf(t, w, 20, stratified=False)
    assert torch.equal(a, nk.sample_pdf_inverse_cdf(t, w2, 20, stratified=False))
    mids = 0.5 * (t[..., 1:] + t[..., :-1])
    assert torch.equal(a, nk.sample_pdf(mids, w[..., 1:-1], 20, padding=1e-5))
    t32, w32 = t.float(), w.float()
    _assert_samples_close(nk.sample_pdf_inverse_cdf(t32, w32, 20, stratified=False),
                          ref.sample_pdf_inverse_cdf(t, w, 20, stratified=False), mids.float(), w32[..., 1:-1], 1e-5)


# ------------------------------------------------------------------------ merge_sorted


@given(data=st.data(), dtype=st.sampled_from([torch.float32, torch.float64]))
def test_merge_sorted_equals_stable_torch_sort(data, dtype):
    a = data.draw(sorted_rows(dtype=dtype, pool=[-1.0, 0.0, 0.5, 2.0, math.inf]))
    b = data.draw(sorted_rows(n_rows=a.shape[0], dtype=dtype, pool=[-1.0, 0.0, 0.5, 2.0, -math.inf]))
    merged, ia, ib = nk.merge_sorted(a, b)
    values, order = torch.sort(torch.cat([a, b], -1), dim=-1, stable=True)
    assert torch.equal(merged, values)
    assert torch.equal(torch.gather(merged, -1, ia), a) and torch.equal(torch.gather(merged, -1, ib), b)
    # exactly the stable sort's permutation: ties keep a first
    assert torch.equal(torch.cat([ia, ib], -1), torch.argsort(order, -1))
    for x, y in zip((merged, ia, ib), ref.merge_sorted(a, b)):
        assert torch.equal(x, y)


def test_merge_sorted_shapes_devices_and_gradients(device, dtype):
    g = torch.Generator().manual_seed(0)
    a = torch.sort(torch.rand(2, 3, 6, generator=g, dtype=dtype), -1).values.to(device)
    b = torch.sort(torch.rand(2, 3, 4, generator=g, dtype=dtype), -1).values.to(device)
    merged, ia, ib = nk.merge_sorted(a, b)
    assert merged.shape == (2, 3, 10) and ia.shape == (2, 3, 6) and ib.shape == (2, 3, 4)
    assert torch.equal(merged, torch.sort(torch.cat([a, b], -1), -1).values)
    for na, nb in ((0, 4), (6, 0), (0, 0)):
        m, x, y = nk.merge_sorted(a[..., :na], b[..., :nb])
        assert torch.equal(m, torch.cat([a[..., :na], b[..., :nb]], -1).sort(-1).values)
        assert x.shape == (2, 3, na) and y.shape == (2, 3, nb)
    assert nk.merge_sorted(a[:0], b[:0])[0].shape == (0, 3, 10)
    # differentiable: gradients are gathered back to where the values came from
    aq, bq = a.clone().requires_grad_(), b.clone().requires_grad_()
    cot = torch.randn(2, 3, 10, generator=g, dtype=dtype).to(device)
    ga, gb = torch.autograd.grad(nk.merge_sorted(aq, bq)[0], (aq, bq), cot)
    ra, rb = torch.autograd.grad(ref.merge_sorted(aq, bq)[0], (aq, bq), cot)
    assert torch.equal(ga, ra) and torch.equal(gb, rb)


def test_merge_sorted_gradcheck():
    g = torch.Generator().manual_seed(1)
    a = torch.sort(torch.rand(3, 5, generator=g, dtype=torch.float64), -1).values.requires_grad_()
    b = torch.sort(torch.rand(3, 4, generator=g, dtype=torch.float64), -1).values.requires_grad_()
    previous = set_value_checks(False)  # finite-difference steps may reorder a tie
    try:
        assert torch.autograd.gradcheck(lambda a, b: nk.merge_sorted(a, b)[0], (a, b))
    finally:
        set_value_checks(previous)


# ------------------------------------------------------------------------- bad input


def _pdf_args(**over):
    bins, w = _pdf_batch(3, 4, torch.float32)
    args = dict(bins=bins, weights=w, n_samples=5)
    args.update(over)
    return args


_bins, _w = _pdf_batch(3, 4, torch.float32)


@pytest.mark.parametrize("over, exc, match", [
    (dict(bins=_bins.flip(-1)), ValueError, "bins must be sorted"),
    (dict(bins=_bins[:, :4]), ValueError, r"bins must have shape \[\.\.\., S \+ 1\] = \[3, 5\]"),
    (dict(bins=_bins[:2]), ValueError, "bins must have shape"),
    (dict(weights=-_w), ValueError, "weights must be >= 0"),
    (dict(weights=torch.full((3, 4), math.nan)), ValueError, "weights must be >= 0"),
    (dict(weights=torch.zeros(3, 0), bins=torch.zeros(3, 1)), ValueError, "S >= 1 bins"),
    (dict(n_samples=0), ValueError, "n_samples must be >= 1"),
    (dict(n_samples=2.0), TypeError, "n_samples must be an int"),
    (dict(n_samples=True), TypeError, "n_samples must be an int"),
    (dict(weights=_w.double()), TypeError, "mixed dtypes"),
    (dict(weights=_w.int()), TypeError, "weights must be float32 or float64"),
    (dict(bins=[0.0, 1.0]), TypeError, "bins must be a torch.Tensor"),
    (dict(padding=-1.0), ValueError, "padding must be >= 0"),
    (dict(u=torch.rand(3, 5).sort(-1).values.flip(-1)), ValueError, "u must be sorted"),
    (dict(u=torch.linspace(0, 2, 5)), ValueError, r"u must lie in \[0, 1\]"),
    (dict(u=torch.linspace(0, 1, 4)), ValueError, "u must have n_samples=5"),
    (dict(u=torch.rand(2, 5).sort(-1).values), ValueError, r"u must have shape \[3, 5\] or \[5\]"),
    (dict(stratified=1), TypeError, "stratified must be a bool"),
    (dict(generator=0), TypeError, "generator must be a torch.Generator"),
])
def test_sample_pdf_bad_input(over, exc, match):
    with pytest.raises(exc, match=match):
        nk.sample_pdf(**_pdf_args(**over))


def test_other_ops_bad_input():
    seq = torch.tensor([[0.0, 1.0, 2.0]])
    with pytest.raises(ValueError, match="sorted_sequence must be sorted"):
        nk.searchsorted(seq.flip(-1), seq)
    with pytest.raises(ValueError, match="sorted_sequence must be sorted"):
        nk.searchsorted(torch.tensor([0.0, 2.0, 1.0, 0.0]), seq[0], packed_info=torch.tensor([[0, 3], [3, 1]]),
                        values_packed_info=torch.tensor([[0, 2], [2, 1]]))
    # packed rays are checked separately: a drop between rays is fine
    nk.searchsorted(torch.tensor([0.0, 2.0, 1.0]), seq[0], packed_info=torch.tensor([[0, 2], [2, 1]]),
                    values_packed_info=torch.tensor([[0, 2], [2, 1]]))
    with pytest.raises(ValueError, match=r"values must have shape \[1, K\]"):
        nk.searchsorted(seq, torch.zeros(2, 3))
    with pytest.raises(ValueError, match="side must be one of 'left', 'right'"):
        nk.searchsorted(seq, seq, side="middle")
    with pytest.raises(TypeError, match="mixed dtypes"):
        nk.searchsorted(seq, seq.double())
    with pytest.raises(ValueError, match="values_packed_info has 2 rays but the sequence has 1"):
        nk.searchsorted(seq, seq[0], values_packed_info=torch.tensor([[0, 1], [1, 2]]))
    with pytest.raises(ValueError, match="packed_info segments must lie within"):
        nk.searchsorted(seq[0], seq[0], packed_info=torch.tensor([[0, 4]]), values_packed_info=torch.tensor([[0, 3]]))
    with pytest.raises(ValueError, match="a must be sorted"):
        nk.merge_sorted(seq.flip(-1), seq)
    with pytest.raises(ValueError, match="b must be sorted"):
        nk.merge_sorted(seq, torch.tensor([[0.0, math.nan]]))
    with pytest.raises(ValueError, match="b must have the leading dims of a"):
        nk.merge_sorted(seq, torch.zeros(2, 3))
    t, w = _coarse(2, 6)
    with pytest.raises(ValueError, match="t_coarse must be sorted"):
        nk.sample_pdf_inverse_cdf(t.flip(-1), w, 4)
    with pytest.raises(ValueError, match="Nc >= 3"):
        nk.sample_pdf_inverse_cdf(t[:, :2], w[:, :2], 4)
    with pytest.raises(ValueError, match="weights must have the shape of t_coarse"):
        nk.sample_pdf_inverse_cdf(t, w[:, :5], 4)
    with pytest.raises(ValueError, match="num_fine_samples must be >= 1"):
        nk.sample_pdf_inverse_cdf(t, w, 0)


def test_malformed_input_with_value_checks_off_stays_in_bounds(checks_off):
    """No validation, garbage in: outputs are still well-formed (every index and sample comes
    from the ray's own clamped span), so nothing was read or written out of bounds."""
    g = torch.Generator().manual_seed(0)
    seq = torch.randn(40, generator=g)
    seq[3] = math.nan
    vals = torch.randn(30, generator=g)
    info = torch.tensor([[0, 10], [35, 100], [-5, 3], [20, -4], [5, 10], [2**40, 2**40]])
    vinfo = torch.tensor([[0, 10], [25, 100], [10, 5], [-3, 9], [12, 3], [28, 2**62]])
    for side in ("left", "right"):
        idx = nk.searchsorted(seq, vals, side, packed_info=info, values_packed_info=vinfo)
        assert bool(((idx >= 0) & (idx <= 40)).all())
        # batched unsorted rows: indices within [0, M]
        r = nk.searchsorted(torch.randn(5, 7, generator=g), torch.randn(5, 9, generator=g), side)
        assert bool(((r >= 0) & (r <= 7)).all())
    bins = torch.randn(20, 9, generator=g)  # unsorted
    w = torch.randn(20, 8, generator=g)  # negative weights
    w[0, 2] = math.nan
    u = torch.rand(20, 13, generator=g) * 3 - 1  # unsorted, outside [0, 1]
    t = nk.sample_pdf(bins, w, 13, u=u)
    lo, hi = bins.min(-1, keepdim=True).values, bins.max(-1, keepdim=True).values
    finite = torch.isfinite(t)
    assert bool(((t >= lo) & (t <= hi) | ~finite).all()) and bool(finite[1:].all())
    a, b = torch.randn(6, 7, generator=g), torch.randn(6, 5, generator=g)  # unsorted
    merged, ia, ib = nk.merge_sorted(a, b)
    slots = torch.sort(torch.cat([ia, ib], -1), -1).values
    assert torch.equal(slots, torch.arange(12).expand(6, 12))  # a permutation: each slot written once
    assert torch.equal(torch.gather(merged, -1, ia), a) and torch.equal(torch.gather(merged, -1, ib), b)


# ------------------------------------------------------------------ opcheck and compile




def test_docstring_examples_run():
    mod = nerfkern.sampling
    result = doctest.testmod(mod, extraglobs={"torch": torch, **{n: getattr(mod, n) for n in mod.__all__}},
                             optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0 and result.attempted > 0
