"""nerfacc's pdf ops (importance_sampling, searchsorted on RayIntervals/RaySamples), the fused
proposal loss (pdf_loss, interlevel_loss) and PropNetEstimator: kernels vs twins vs a plain
per-ray definition (nerfacc's CUDA code, written out as Python loops), float64 gradcheck,
hypothesis properties (sorted, inside, KS), bad input, malformed layouts with checks off."""

import doctest

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch.autograd import gradcheck

import nerfkern as nk
import nerfkern.pdf
import nerfkern.reference as ref
from nerfkern import RayIntervals, RaySamples, set_value_checks
from nerfkern.estimators.prop_net import get_proposal_requires_grad_fn
from nerfkern.reference.estimators.prop_net import PropNetEstimator as RefPropNetEstimator
from nerfkern.testing import assert_close

COUNTS = [3, 0, 1, 5, 2, 9, 4, 2]


def _sorted(shape, dtype, device, g, low=0.0, high=1.0):
    x = torch.rand(shape, generator=g, dtype=torch.float64) * (high - low) + low
    return torch.sort(x, -1).values.to(dtype=dtype, device=device)


def _packed(counts, dtype, device, seed=0):
    g = torch.Generator().manual_seed(seed)
    counts_t = torch.tensor(counts, dtype=torch.int64)
    info = torch.stack([torch.cumsum(counts_t, 0) - counts_t, counts_t], -1).to(device)
    vals = torch.cat([_sorted((c,), torch.float64, "cpu", g, 0.5, 3.0) for c in counts]).to(dtype=dtype, device=device)
    cdfs = torch.cat([_sorted((c,), torch.float64, "cpu", g) for c in counts]).to(dtype=dtype, device=device)
    return RayIntervals(vals, info), cdfs


def _batched(n_rays, m, dtype, device, seed=0):
    g = torch.Generator().manual_seed(seed)
    vals, cdfs = _sorted((n_rays, m), dtype, device, g, 0.5, 3.0), _sorted((n_rays, m), dtype, device, g)
    cdfs[1] = cdfs[1, 0]  # a flat CDF (zero weight): nerfacc's midpoint rule
    return RayIntervals(vals), cdfs


def _fields_close(a, b, dtype, names):
    for f in names:
        x, y = getattr(a, f), getattr(b, f)
        if x is None or y is None:
            assert x is None and y is None, f
            continue
        assert_close(x.cpu(), y.cpu(), dtype, name=f)


# --------------------------------------------------------------------------- definition


def definition_importance_sampling(vals, cdfs, info, n_per, bias):
    """nerfacc's pdf.cu importance_sampling_kernel + compute_intervels_kernel, per ray, float64
    Python (plus nerfkern's documented n == 1 and clamping rules)."""
    samples, edges = [], []
    for r, (start, count) in enumerate(info):
        n = n_per[r]
        t = [float(v) for v in vals[start:start + count]]
        c = [float(v) for v in cdfs[start:start + count]]
        if count == 0:
            samples.append([0.0] * n)
            edges.append([0.0] * (n + 1 if n > 0 else 0))
            continue
        last = count - 1
        step = (c[last] - c[0]) / max(n, 1)
        ray_s = []
        for k in range(n):
            u = c[0] + (k + bias[r]) * step
            p = next((j for j in range(last) if c[j] > u), last)
            p0, p1 = max(p - 1, 0), p
            if c[p1] - c[p0] < 1e-10:
                s = (t[p0] + t[p1]) * 0.5
            else:
                s = min(max((u - c[p0]) * ((t[p1] - t[p0]) / (c[p1] - c[p0])) + t[p0], t[p0]), t[p1])
            ray_s.append(s)
        if n == 1:
            ray_e = [t[0], t[last]]
        elif n == 0:
            ray_e = []
        else:
            ray_e = [max(ray_s[0] - (ray_s[1] - ray_s[0]) * 0.5, t[0])]
            ray_e += [(ray_s[k - 1] + ray_s[k]) * 0.5 for k in range(1, n)]
            ray_e.append(min(ray_s[-1] + (ray_s[-1] - ray_s[-2]) * 0.5, t[last]))
        samples.append(ray_s)
        edges.append(ray_e)
    return samples, edges


@pytest.mark.parametrize("stratified", [False, True])
def test_importance_sampling_matches_definition(stratified):
    iv, cdfs = _packed(COUNTS, torch.float64, "cpu", seed=3)
    n_per = [2, 3, 1, 0, 4, 7, 1, 5]
    g = torch.Generator().manual_seed(9)
    out_iv, out_s = nk.importance_sampling(iv, cdfs, torch.tensor(n_per), stratified, generator=g)
    bias = torch.rand(len(COUNTS), generator=torch.Generator().manual_seed(9), dtype=torch.float64).tolist() \
        if stratified else [0.5] * len(COUNTS)
    want_s, want_e = definition_importance_sampling(iv.vals, cdfs, iv.packed_info.tolist(), n_per, bias)
    assert_close(out_s.vals, torch.tensor(sum(want_s, []), dtype=torch.float64), name="samples")
    assert_close(out_iv.vals, torch.tensor(sum(want_e, []), dtype=torch.float64), name="edges")


def test_golden_values_nerfacc_docstring():
    """nerfacc 0.5.3's own docstring examples (pdf.py)."""
    iv = RayIntervals(vals=torch.tensor([0.0, 1.0, 0.0, 1.0, 2.0]), packed_info=torch.tensor([[0, 2], [2, 3]]))
    out_iv, out_s = nk.importance_sampling(iv, torch.tensor([0.0, 0.5, 0.0, 0.5, 1.0]), 2)
    assert torch.equal(out_iv.vals, torch.tensor([[0.0, 0.5, 1.0], [0.0, 1.0, 2.0]]))
    assert torch.equal(out_s.vals, torch.tensor([[0.25, 0.75], [0.5, 1.5]]))
    q = RayIntervals(vals=torch.tensor([0.5, 1.5, 2.5]), packed_info=torch.tensor([[0, 1], [1, 2]]))
    left, right = nk.searchsorted(iv, q)
    assert left.tolist() == [0, 3, 3] and right.tolist() == [1, 4, 4]
    assert iv.vals.gather(-1, left).tolist() == [0.0, 1.0, 1.0]
    assert iv.vals.gather(-1, right).tolist() == [1.0, 2.0, 2.0]


# ------------------------------------------------------------------------------- vs twin


@pytest.mark.parametrize("stratified", [False, True])
@pytest.mark.parametrize("n", [1, 2, 7, 33])
def test_importance_sampling_batched_matches_twin(device, dtype, n, stratified):
    iv, cdfs = _batched(6, 9, dtype, device, seed=n)
    got = nk.importance_sampling(iv, cdfs, n, stratified, generator=torch.Generator(device).manual_seed(1))
    want = ref.importance_sampling(iv, cdfs, n, stratified, generator=torch.Generator(device).manual_seed(1))
    assert got[0].vals.shape == (6, n + 1) and got[1].vals.shape == (6, n)
    _fields_close(got[0], want[0], dtype, ["vals", "packed_info", "ray_indices", "is_left", "is_right"])
    _fields_close(got[1], want[1], dtype, ["vals", "packed_info", "ray_indices", "is_valid"])
    if dtype == torch.float32:  # float32 bound against the float64 twin on the same inputs
        iv64 = RayIntervals(iv.vals.double())
        w64 = ref.importance_sampling(iv64, cdfs.double(), n, stratified,
                                      generator=torch.Generator(device).manual_seed(1))
        b64 = torch.rand(6, generator=torch.Generator(device).manual_seed(1), dtype=torch.float32, device=device)
        if not stratified or torch.equal(b64.double(), torch.rand(6, generator=torch.Generator(device).manual_seed(1),
                                                                  dtype=torch.float64, device=device)):
            assert (got[1].vals.double() - w64[1].vals).abs().max() < 2e-5


@pytest.mark.parametrize("stratified", [False, True])
def test_importance_sampling_packed_matches_twin(device, dtype, stratified):
    iv, cdfs = _packed(COUNTS, dtype, device, seed=5)
    n_per = torch.tensor([2, 3, 0, 1, 4, 6, 2, 9], device=device)
    for n in (n_per, n_per.to(torch.int32), 5):
        got = nk.importance_sampling(iv, cdfs, n, stratified, generator=torch.Generator(device).manual_seed(2))
        want = ref.importance_sampling(iv, cdfs, n, stratified, generator=torch.Generator(device).manual_seed(2))
        _fields_close(got[0], want[0], dtype, ["vals", "packed_info", "ray_indices", "is_left", "is_right"])
        _fields_close(got[1], want[1], dtype, ["vals", "packed_info", "ray_indices", "is_valid"])
    # packed input given by ray_indices instead of packed_info
    ri = torch.repeat_interleave(torch.arange(len(COUNTS), device=device), iv.packed_info[:, 1])
    got = nk.importance_sampling(RayIntervals(iv.vals, ray_indices=ri), cdfs, n_per)
    want = nk.importance_sampling(iv, cdfs, n_per)
    assert torch.equal(got[1].vals, want[1].vals) and torch.equal(got[0].vals, want[0].vals)


def test_importance_sampling_batched_equals_packed(dtype):
    iv, cdfs = _batched(5, 8, dtype, "cpu", seed=1)
    info = torch.tensor([[8 * r, 8] for r in range(5)])
    packed_iv = RayIntervals(iv.vals.reshape(-1), info)
    a = nk.importance_sampling(iv, cdfs, 6)
    b = nk.importance_sampling(packed_iv, cdfs.reshape(-1), torch.full((5,), 6))
    assert torch.equal(a[1].vals.reshape(-1), b[1].vals) and torch.equal(a[0].vals.reshape(-1), b[0].vals)
    assert b[0].is_left.reshape(5, 7)[:, :-1].all() and not b[0].is_left.reshape(5, 7)[:, -1].any()
    assert b[0].is_right.reshape(5, 7)[:, 1:].all() and not b[0].is_right.reshape(5, 7)[:, 0].any()
    # leading batch dims are kept
    c = nk.importance_sampling(RayIntervals(iv.vals.reshape(5, 1, 8)), cdfs.reshape(5, 1, 8), 6)
    assert c[1].vals.shape == (5, 1, 6) and torch.equal(c[1].vals.reshape(5, 6), a[1].vals)


def test_stratified_jitter_is_one_per_ray_and_reproducible():
    iv = RayIntervals(torch.tensor([[0.0, 1.0]] * 3))
    cdfs = torch.tensor([[0.0, 1.0]] * 3)
    _, s = nk.importance_sampling(iv, cdfs, 4, True, generator=torch.Generator().manual_seed(0))
    b = torch.rand(3, generator=torch.Generator().manual_seed(0))
    assert_close(s.vals, (torch.arange(4.0) + b[:, None]) / 4)  # uniform CDF: s_k = (k + b) / n
    torch.manual_seed(5)
    x = nk.importance_sampling(iv, cdfs, 4, True)[1].vals
    torch.manual_seed(5)
    assert torch.equal(x, nk.importance_sampling(iv, cdfs, 4, True)[1].vals)


def test_searchsorted_segments_matches_torch_and_twin(device, dtype):
    """nerfacc's own test: ids_right == clamp(torch.searchsorted(right=True), 0, n - 1)."""
    g = torch.Generator().manual_seed(42)
    key = RayIntervals(_sorted((10, 101), dtype, device, g))
    query = RayIntervals(torch.rand((10, 57), generator=g, dtype=torch.float64).to(dtype=dtype, device=device) * 1.2 - 0.1)
    left, right = nk.searchsorted(key, query)
    want_right = torch.searchsorted(key.vals, query.vals, right=True).clamp(0, key.vals.shape[-1] - 1)
    assert torch.equal(right, want_right)
    assert torch.equal(left, (want_right - 1).clamp_min(0).where(query.vals < key.vals[:, -1:], want_right - 1))
    for k in (key, RayIntervals(key.vals.reshape(-1), torch.tensor([[101 * r, 101] for r in range(10)], device=device))):
        for q in (query, RaySamples(query.vals.reshape(-1), torch.tensor([[57 * r, 57] for r in range(10)], device=device)),
                  RaySamples(query.vals.reshape(-1)[:300], torch.tensor([[30 * r, 30] for r in range(10)], device=device))):
            got, want = nk.searchsorted_segments(k, q), ref.searchsorted_segments(k, q)
            assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
            if q.packed_info is not None:  # global positions: gather reads the key edges
                assert (k.vals.reshape(-1)[got[0]] <= q.vals).logical_or(got[0] == got[1]).all()


def test_searchsorted_segments_empty_and_single_edge_rays(device):
    key = RayIntervals(torch.tensor([1.0, 2.0, 3.0], device=device), torch.tensor([[0, 0], [0, 1], [1, 2]], device=device))
    q = RaySamples(torch.tensor([5.0, 0.0, 5.0, 2.5, 9.0, float("nan")], device=device),
                   torch.tensor([[0, 1], [1, 2], [3, 3]], device=device))
    got, want = nk.searchsorted_segments(key, q), ref.searchsorted_segments(key, q)
    assert got[0].tolist() == want[0].tolist() == [0, 0, 0, 1, 1, 1]
    assert got[1].tolist() == want[1].tolist() == [0, 0, 0, 2, 2, 2]


def test_native_searchsorted_keeps_tensor_semantics():
    seq, v = torch.tensor([[0.0, 1.0, 2.0]]), torch.tensor([[1.0, 5.0]])
    assert nk.searchsorted(seq, v).tolist() == [[1, 3]]  # side="left", not clamped, one tensor
    assert ref.searchsorted(RayIntervals(seq), RaySamples(v))[1].tolist() == [[2, 2]]
    with pytest.raises(ValueError, match="side"):
        nk.searchsorted(RayIntervals(seq), RaySamples(v), side="right")


# ---------------------------------------------------------------------------- pdf_loss


def definition_pdf_loss(qs, qe, w, key, cdf, eps):
    """nerfacc's _pdf_loss for one batched ray set, float64 loops."""
    out = torch.zeros_like(w, dtype=torch.float64)
    for r in range(w.shape[0]):
        k = key[r].tolist()
        last = len(k) - 1
        for i in range(w.shape[1]):
            p_lo = next((j for j in range(last) if k[j] > float(qs[r, i])), last)
            p_hi = next((j for j in range(last) if k[j] > float(qe[r, i])), last)
            lo, hi = max(p_lo - 1, 0), p_hi
            d = max(float(w[r, i]) - (float(cdf[r, hi]) - float(cdf[r, lo])), 0.0)
            out[r, i] = d * d / (float(w[r, i]) + eps)
    return out


def _loss_inputs(dtype, device, seed=0, n_rays=6, s=9, m=7):
    g = torch.Generator().manual_seed(seed)
    edges = _sorted((n_rays, s + 1), torch.float64, "cpu", g)
    cdf_q = _sorted((n_rays, s + 1), torch.float64, "cpu", g)
    key = _sorted((n_rays, m), torch.float64, "cpu", g, -0.1, 1.1)
    cdf_k = _sorted((n_rays, m), torch.float64, "cpu", g)
    w = cdf_q[:, 1:] - cdf_q[:, :-1]
    conv = dict(dtype=dtype, device=device)
    return edges[:, :-1].to(**conv), edges[:, 1:].to(**conv), w.to(**conv), key.to(**conv), cdf_k.to(**conv)


def test_pdf_loss_matches_definition():
    qs, qe, w, key, cdf = _loss_inputs(torch.float64, "cpu", seed=1)
    assert_close(nk.pdf_loss(qs, qe, w, key, cdf), definition_pdf_loss(qs, qe, w, key, cdf, 1e-7))
    assert_close(nk.pdf_loss(qs, qe, w, key, cdf, eps=0.5), definition_pdf_loss(qs, qe, w, key, cdf, 0.5))


def test_pdf_loss_matches_twin_and_grads(device, dtype):
    qs, qe, w, key, cdf = _loss_inputs(dtype, device, seed=2)
    w, cdf = w.clone().requires_grad_(), cdf.clone().requires_grad_()
    got = nk.pdf_loss(qs, qe, w, key, cdf)
    want = ref.pdf_loss(qs, qe, w, key, cdf)
    assert_close(got, want, dtype)
    assert (got > 0).any() and (got == 0).any()
    cot = torch.randn(got.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64).to(dtype=dtype,
                                                                                                    device=device)
    ga = torch.autograd.grad(got, (w, cdf), cot)
    gb = torch.autograd.grad(want, (w, cdf), cot)
    for a, b, name in zip(ga, gb, ("weights", "key_cdfs")):
        assert_close(a, b, dtype, name=name)


def test_pdf_loss_packed_matches_batched(dtype):
    qs, qe, w, key, cdf = _loss_inputs(dtype, "cpu", seed=3, n_rays=4, s=5, m=6)
    w, cdf = w.clone().requires_grad_(), cdf.clone().requires_grad_()
    a = nk.pdf_loss(qs, qe, w, key, cdf)
    qi = torch.tensor([[5 * r, 5] for r in range(4)])
    ki = torch.tensor([[6 * r, 6] for r in range(4)])
    b = nk.pdf_loss(qs.reshape(-1), qe.reshape(-1), w.reshape(-1), key.reshape(-1), cdf.reshape(-1), qi, ki)
    c = nk.pdf_loss(qs.reshape(-1), qe.reshape(-1), w.reshape(-1), key, cdf, packed_info=qi)
    assert torch.equal(a.reshape(-1), b) and torch.equal(b, c)
    ga = torch.autograd.grad(a.sum(), (w, cdf))
    gb = torch.autograd.grad(b.sum(), (w, cdf))
    assert torch.equal(ga[0], gb[0]) and torch.equal(ga[1], gb[1])
    # ragged packed query (some rays without intervals) vs the twin
    qi2 = torch.tensor([[0, 3], [3, 0], [3, 10], [13, 7]])
    got = nk.pdf_loss(qs.reshape(-1)[:20], qe.reshape(-1)[:20], w.reshape(-1)[:20], key, cdf, packed_info=qi2)
    want = ref.pdf_loss(qs.reshape(-1)[:20], qe.reshape(-1)[:20], w.reshape(-1)[:20], key, cdf, packed_info=qi2)
    assert_close(got, want, dtype)


def test_pdf_loss_gradcheck():
    qs, qe, w, key, cdf = _loss_inputs(torch.float64, "cpu", seed=4, n_rays=3, s=6, m=5)
    w = (w + 0.05).requires_grad_()  # keep w - w_outer away from the kink at 0
    cdf = cdf.requires_grad_()
    assert gradcheck(lambda a, b: nk.pdf_loss(qs, qe, a, key, b), (w, cdf))
    qi = torch.tensor([[0, 6], [6, 0], [6, 12]])
    assert gradcheck(lambda a, b: nk.pdf_loss(qs.reshape(-1), qe.reshape(-1), a, key, b, packed_info=qi),
                     (w.detach().reshape(-1).requires_grad_(), cdf))


def test_nerfacc_pdf_loss_equals_lossfun_outer():
    """nerfacc's test_pdf_loss: _pdf_loss on importance-sampled keys == _lossfun_outer."""
    g = torch.Generator().manual_seed(42)
    vals = _sorted((5, 101), torch.float64, "cpu", g)
    cdfs = _sorted((5, 101), torch.float64, "cpu", g)
    key_iv, _ = nk.importance_sampling(RayIntervals(vals), cdfs, 10)
    key_cdfs = _sorted(key_iv.vals.shape, torch.float64, "cpu", g)
    loss = nk.pdf_loss(vals[:, :-1], vals[:, 1:], cdfs[:, 1:] - cdfs[:, :-1], key_iv.vals, key_cdfs)
    from nerfkern.reference.pdf import _lossfun_outer

    want = _lossfun_outer(vals, cdfs[:, 1:] - cdfs[:, :-1], key_iv.vals, key_cdfs[:, 1:] - key_cdfs[:, :-1], 1e-7)
    assert_close(loss, want)


def test_nerfacc_pdf_loss_vs_lossfun_outer_corner():
    """nerfacc 0.5.3's test_pdf_loss data on the CPU generator: _pdf_loss equals nerfstudio's
    _lossfun_outer wherever the query interval ends at or after the key's first edge; before
    it, _pdf_loss has no key mass (w_outer = 0, loss = w^2 / (w + eps)), nerfstudio counts the
    key's first interval."""
    from nerfkern.nerfacc.estimators.prop_net import _pdf_loss
    from nerfkern.reference.pdf import _lossfun_outer

    torch.manual_seed(42)
    vals = torch.sort(torch.rand((5, 101)), -1)[0]
    torch.rand((5, 100))  # nerfacc's sample masks (unused by the batched intervals)
    cdfs = torch.sort(torch.rand_like(vals), -1)[0]
    key, _ = nk.importance_sampling(RayIntervals(vals), cdfs, 10)
    key_cdfs = torch.sort(torch.rand_like(key.vals), -1)[0]
    w = cdfs[:, 1:] - cdfs[:, :-1]
    loss = _pdf_loss(RayIntervals(vals), cdfs, key, key_cdfs)
    ns = _lossfun_outer(vals, w, key.vals, key_cdfs[:, 1:] - key_cdfs[:, :-1], 1e-7)
    before = vals[:, 1:] < key.vals[:, :1]
    assert before.any()  # the corner is in this data
    assert torch.allclose(loss[~before], ns[~before], atol=1e-6)
    assert torch.allclose(loss[before], w[before] ** 2 / (w[before] + 1e-7), atol=1e-7)
    assert (ns[before] < loss[before]).any()


@pytest.mark.parametrize("trailing", [False, True])
def test_interlevel_loss_matches_nerfstudio(device, dtype, trailing):
    g = torch.Generator().manual_seed(7)
    sdists = [_sorted((6, s + 1), dtype, device, g) for s in (5, 9, 12)]
    for s in sdists:
        s[:, 0], s[:, -1] = 0.0, 1.0
    sdists[0][2, :3] = -0.5  # a fine interval ending before a key's first edge: nerfstudio's hi = 1
    ws = [torch.rand((6, s.shape[-1] - 1), generator=g, dtype=torch.float64).to(dtype=dtype, device=device)
          for s in sdists]
    ws = [(w / w.sum(-1, keepdim=True)) for w in ws]
    ws = [w[..., None] if trailing else w for w in ws]
    a = [w.clone().requires_grad_() for w in ws]
    b = [w.clone().requires_grad_() for w in ws]
    got, want = nk.interlevel_loss(a, sdists), ref.interlevel_loss(b, sdists)
    assert_close(got, want, dtype)
    ga = torch.autograd.grad(got, a[:2])
    gb = torch.autograd.grad(want, b[:2])
    for x, y in zip(ga, gb):
        assert_close(x, y, dtype)
    if dtype == torch.float64:
        assert gradcheck(lambda x, y: nk.interlevel_loss([x, y, ws[2]], sdists), (a[0].detach().requires_grad_(),
                                                                                   a[1].detach().requires_grad_()))


def _info(counts):
    c = torch.tensor(counts, dtype=torch.int64)
    return torch.stack([torch.cumsum(c, 0) - c, c], -1)


def definition_pdf_loss_packed(qs, qe, w, q_info, key, cdf, k_info, eps, nerfstudio):
    """The kernel's packed rule per ray, as float64 loops on torch scalars (autograd gives the
    backward): ``p`` = first of the ray's edges ``[0, last)`` above the value (``last`` if
    none), ``lo = max(p_start - 1, 0)``, ``hi = p_end`` (nerfstudio: ``max(hi, min(1, last))``),
    ``w_outer = C[hi] - C[lo]`` (0 for a ray without key edges)."""
    out = []
    for r in range(q_info.shape[0]):
        qb, qc = (int(v) for v in q_info[r])
        kb, kc = (int(v) for v in k_info[r])
        k = key[kb:kb + kc].tolist()
        last = kc - 1
        for i in range(qb, qb + qc):
            w_outer = torch.zeros((), dtype=torch.float64)
            if kc > 0:
                p_lo = next((j for j in range(last) if k[j] > float(qs[i])), last)
                p_hi = next((j for j in range(last) if k[j] > float(qe[i])), last)
                lo, hi = max(p_lo - 1, 0), p_hi
                if nerfstudio:
                    hi = max(hi, min(1, last))
                w_outer = cdf[kb + hi] - cdf[kb + lo]
            d = torch.clamp(w[i] - w_outer, min=0.0)
            out.append(d * d / (w[i] + eps))
    return torch.stack(out)


@pytest.mark.parametrize("nerfstudio", [False, True], ids=["nerfacc", "nerfstudio"])
@pytest.mark.parametrize("key_counts", [[1, 3, 0, 2, 1], [0, 1, 4, 1, 0], [1, 1, 1, 1, 1]])
def test_pdf_loss_degenerate_keys(device, dtype, nerfstudio, key_counts):
    """Keys of 0 and 1 edges (first, middle and last ray) in both search modes, forward and
    backward, against the packed definition: a one-edge key has no mass (``lo == hi``), and
    no ray's search or gradient reaches into its neighbour's key edges."""
    g = torch.Generator().manual_seed(11)
    q_counts = [3, 4, 2, 5, 3]
    qi = _info(q_counts)
    ki = _info(key_counts)
    edges = [_sorted((c + 1,), torch.float64, "cpu", g, -0.2, 1.2) for c in q_counts]
    qs = torch.cat([e[:-1] for e in edges])
    qe = torch.cat([e[1:] for e in edges])
    w = torch.rand((qs.shape[0],), generator=g, dtype=torch.float64) * 0.6 + 0.05
    key = torch.cat([_sorted((c,), torch.float64, "cpu", g) for c in key_counts])
    cdf = torch.cat([_sorted((c,), torch.float64, "cpu", g, 0.1, 0.9) for c in key_counts])
    cot = torch.randn(qs.shape, generator=g, dtype=torch.float64)
    w_d, cdf_d = w.clone().requires_grad_(), cdf.clone().requires_grad_()
    want = definition_pdf_loss_packed(qs, qe, w_d, qi, key, cdf_d, ki, 1e-7, nerfstudio)
    want_gw, want_gc = torch.autograd.grad(want, (w_d, cdf_d), cot)
    assert (want > 0).any()
    assert (want_gc.abs().sum() > 0) == (max(key_counts) > 1)  # key gradients where a key has mass

    conv = dict(dtype=dtype, device=device)
    w_k = w.to(**conv).requires_grad_()
    cdf_k = cdf.to(**conv).requires_grad_()
    got = nerfkern.pdf._pdf_loss_checked(qs.to(**conv), qe.to(**conv), w_k, key.to(**conv), cdf_k, qi.to(device),
                                         ki.to(device), 1e-7, nerfstudio)
    assert_close(got.cpu(), want.detach().to(dtype), dtype, name="loss")
    gw, gc = torch.autograd.grad(got, (w_k, cdf_k), cot.to(**conv))
    assert_close(gw.cpu(), want_gw.to(dtype), dtype, name="grad weights")
    assert_close(gc.cpu(), want_gc.to(dtype), dtype, name="grad key_cdfs")
    for kb, kc in ki.tolist():
        if kc == 1:  # one edge: no key mass, so no gradient into it either (+g then -g)
            assert gc[kb] == 0


# --------------------------------------------------------------------------- properties


@st.composite
def _pdf_cases(draw):
    n_rays = draw(st.integers(1, 5))
    m = draw(st.integers(2, 9))
    n = draw(st.integers(1, 12))
    seed = draw(st.integers(0, 2**16))
    flat_pool = draw(st.booleans())
    return n_rays, m, n, seed, flat_pool


@given(_pdf_cases(), st.booleans(), st.sampled_from([torch.float32, torch.float64]))
def test_property_samples_sorted_inside_and_interleaved(case, stratified, dtype):
    n_rays, m, n, seed, ties = case
    g = torch.Generator().manual_seed(seed)
    if ties:  # repeated edges and CDF plateaus
        vals = torch.sort(torch.randint(0, 4, (n_rays, m), generator=g).to(dtype), -1).values
        cdfs = torch.sort(torch.randint(0, 3, (n_rays, m), generator=g).to(dtype) / 2, -1).values
    else:
        vals, cdfs = _sorted((n_rays, m), dtype, "cpu", g, -2.0, 5.0), _sorted((n_rays, m), dtype, "cpu", g)
    iv, s = nk.importance_sampling(RayIntervals(vals), cdfs, n, stratified, generator=g)
    e, x = iv.vals, s.vals
    assert (x[:, 1:] >= x[:, :-1]).all(), "samples sorted"
    assert (x >= vals[:, :1]).all() and (x <= vals[:, -1:]).all(), "samples inside [t_0, t_last]"
    assert (e[:, 1:] >= e[:, :-1]).all(), "edges sorted"
    assert (e >= vals[:, :1]).all() and (e <= vals[:, -1:]).all(), "edges inside [t_0, t_last]"
    if n > 1:
        assert (e[:, :-1] <= x).all() and (x <= e[:, 1:]).all(), "each sample inside its interval"
    want = ref.importance_sampling(RayIntervals(vals), cdfs, n, stratified,
                                   generator=torch.Generator().manual_seed(seed))
    if not stratified:
        assert_close(x, want[1].vals, dtype)
        assert_close(e, want[0].vals, dtype)


def test_ks_samples_follow_the_cdf():
    """Stratified n=1 per ray with one jitter each: i.i.d. draws from the piecewise-linear CDF;
    a Kolmogorov-Smirnov test at a fixed seed (and the centred deterministic samples' KS
    distance is at most 1 / (2n))."""
    scipy_stats = pytest.importorskip("scipy.stats")
    t = torch.tensor([0.0, 0.5, 1.5, 2.0, 4.0], dtype=torch.float64)
    c = torch.tensor([0.0, 0.1, 0.7, 0.7, 1.0], dtype=torch.float64)

    import numpy as np

    def F(x):
        return np.interp(x, t.numpy(), c.numpy())

    rays = 4000
    iv = RayIntervals(t.expand(rays, 5).contiguous())
    _, s = nk.importance_sampling(iv, c.expand(rays, 5).contiguous(), 1, True, generator=torch.Generator().manual_seed(0))
    res = scipy_stats.kstest(s.vals.reshape(-1).numpy(), F)
    assert res.pvalue > 0.01, res
    _, s2 = nk.importance_sampling(RayIntervals(t[None]), c[None], 1000)
    d = scipy_stats.kstest(s2.vals.reshape(-1).numpy(), F).statistic
    assert d <= 1 / 2000 + 1e-9
    # a wrong CDF is rejected
    assert scipy_stats.kstest(s.vals.reshape(-1).numpy(), lambda x: np.clip(x / 4, 0, 1)).pvalue < 1e-6


# ------------------------------------------------------------------------------ bad input


def _no_kernel(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("a kernel ran before the input was rejected")

    monkeypatch.setattr(nerfkern.pdf, "launch", boom)


def test_bad_input_is_rejected_before_any_kernel(monkeypatch):
    iv, cdfs = _batched(3, 5, torch.float32, "cpu")
    _no_kernel(monkeypatch)
    cases = [
        (TypeError, "intervals", lambda: nk.importance_sampling(iv.vals, cdfs, 4)),
        (TypeError, "cdfs", lambda: nk.importance_sampling(iv, cdfs.double(), 4)),
        (ValueError, "cdfs", lambda: nk.importance_sampling(iv, cdfs[:, :4], 4)),
        (ValueError, "n_intervals_per_ray", lambda: nk.importance_sampling(iv, cdfs, 0)),
        (TypeError, "n_intervals_per_ray", lambda: nk.importance_sampling(iv, cdfs, 2.0)),
        (TypeError, "n_intervals_per_ray", lambda: nk.importance_sampling(iv, cdfs, torch.ones(3))),
        (ValueError, "n_intervals_per_ray", lambda: nk.importance_sampling(iv, cdfs, torch.ones(4, dtype=torch.long))),
        (ValueError, "n_intervals_per_ray", lambda: nk.importance_sampling(iv, cdfs, torch.tensor([1, -1, 2]))),
        (TypeError, "stratified", lambda: nk.importance_sampling(iv, cdfs, 4, 1)),
        (ValueError, "intervals.vals", lambda: nk.importance_sampling(RayIntervals(iv.vals.flip(-1)), cdfs, 4)),
        (ValueError, "cdfs", lambda: nk.importance_sampling(iv, cdfs.flip(-1), 4)),
        (ValueError, "intervals", lambda: nk.importance_sampling(RayIntervals(iv.vals.reshape(-1)), cdfs.reshape(-1), 4)),
        (ValueError, "packed_info", lambda: nk.importance_sampling(
            RayIntervals(iv.vals.reshape(-1), torch.tensor([[0, 9], [5, 9]])), cdfs.reshape(-1), 4)),
        (TypeError, "sorted_sequence", lambda: nk.searchsorted_segments(iv.vals, RaySamples(iv.vals))),
        (ValueError, "rays", lambda: nk.searchsorted_segments(iv, RaySamples(iv.vals[:2]))),
        (ValueError, "sorted_sequence.vals", lambda: nk.searchsorted_segments(RayIntervals(iv.vals.flip(-1)), iv)),
        (TypeError, "values.vals", lambda: nk.searchsorted_segments(iv, RaySamples(iv.vals.double()))),
        (ValueError, "weights", lambda: nk.pdf_loss(cdfs[:, :4], cdfs[:, 1:], cdfs[:, :3], iv.vals, cdfs)),
        (ValueError, "key_cdfs", lambda: nk.pdf_loss(cdfs[:, :4], cdfs[:, 1:], cdfs[:, 1:], iv.vals, cdfs[:, :3])),
        (ValueError, "key_vals", lambda: nk.pdf_loss(cdfs[:, :4], cdfs[:, 1:], cdfs[:, 1:], iv.vals.flip(-1), cdfs)),
        (ValueError, "key_vals", lambda: nk.pdf_loss(cdfs[:, :4], cdfs[:, 1:], cdfs[:, 1:], iv.vals[:2], cdfs[:2])),
        (ValueError, "eps", lambda: nk.pdf_loss(cdfs[:, :4], cdfs[:, 1:], cdfs[:, 1:], iv.vals, cdfs, eps=-1.0)),
        (TypeError, "t_ends", lambda: nk.pdf_loss(cdfs[:, :4], cdfs[:, 1:].double(), cdfs[:, 1:], iv.vals, cdfs)),
        (ValueError, "weights_list", lambda: nk.interlevel_loss([cdfs[:, 1:]], [iv.vals, iv.vals])),
        (ValueError, "weights_list", lambda: nk.interlevel_loss([cdfs, cdfs[:, 1:]], [iv.vals, iv.vals])),
        (ValueError, "sdist_list", lambda: nk.interlevel_loss([cdfs[:, :0]], [iv.vals[:, :1]])),
    ]
    for err, name, fn in cases:
        with pytest.raises(err, match=name.replace(".", r"\.")):
            fn()


def test_prop_net_bad_input():
    est = nk.PropNetEstimator()
    fn = lambda s, e: torch.ones_like(s)  # noqa: E731
    with pytest.raises(ValueError, match="prop_samples"):
        est.sampling([fn], [8, 4], 8, 2, 0.1, 1.0)
    with pytest.raises(ValueError, match="prop_samples"):
        est.sampling([fn], [0], 8, 2, 0.1, 1.0)
    with pytest.raises(ValueError, match="sampling_type"):
        est.sampling([fn], [8], 8, 2, 0.1, 1.0, sampling_type="log")
    with pytest.raises(ValueError, match="near_plane"):
        est.sampling([fn], [8], 8, 2, 0.0, 1.0, sampling_type="lindisp")
    with pytest.raises(ValueError, match=r"prop_sigma_fns\[0\]"):
        est.sampling([lambda s, e: torch.ones(3)], [8], 8, 2, 0.1, 1.0)
    with pytest.raises(TypeError, match="optimizer"):
        nk.PropNetEstimator(optimizer=3)
    with pytest.raises(ValueError, match="optimizer"):
        est.sampling([fn], [8], 8, 2, 0.1, 1.0, requires_grad=True)
        est.update_every_n_steps(torch.ones(2, 8), requires_grad=True)


def test_value_checks_off_malformed_layouts_stay_in_bounds():
    """Unsorted values, NaN and out-of-range packed_info with value checks off: meaningless
    numbers, no out-of-bounds access (run bounds-checked by ``pytest --warp-debug -m bounds``)."""
    previous = set_value_checks(False)
    try:
        vals = torch.tensor([3.0, float("nan"), 1.0, 0.0, 2.0, -1.0])
        bad_info = torch.tensor([[4, 9], [-3, 2], [0, 6], [6, 1], [2, -4]])
        iv = RayIntervals(vals, bad_info)
        for n in (3, torch.tensor([2, 0, 5, 1, 3])):
            nk.importance_sampling(iv, vals.flip(0), n, True)
        nk.searchsorted_segments(iv, RaySamples(vals[:5].clone(), bad_info))
        nk.searchsorted_segments(RayIntervals(vals[:5].reshape(5, 1)), RaySamples(vals, bad_info))
        w = torch.rand(6, requires_grad=True)
        c = torch.rand(6, requires_grad=True)
        loss = nk.pdf_loss(vals, vals.flip(0), w, vals, c, bad_info, bad_info.flip(0))
        loss.sum().backward()
    finally:
        set_value_checks(previous)


# ------------------------------------------------------------------------ PropNetEstimator


def _prop_fns(dtype):
    torch.manual_seed(0)
    nets = [torch.nn.Sequential(torch.nn.Linear(1, 8), torch.nn.ReLU(), torch.nn.Linear(8, 1), torch.nn.Softplus())
            .to(dtype) for _ in range(2)]

    def make(net):
        return lambda s, e: net(((s + e) / 2)[..., None])[..., 0] * 3

    return nets, [make(n) for n in nets]


@pytest.mark.parametrize("sampling_type", ["uniform", "lindisp"])
def test_prop_net_matches_twin_and_trains(dtype, sampling_type):
    nets, fns = _prop_fns(dtype)
    params = [p for n in nets for p in n.parameters()]
    results = []
    for cls in (nk.PropNetEstimator, RefPropNetEstimator):
        torch.manual_seed(3)
        est = cls()
        near = 0.2 if dtype == torch.float32 else torch.tensor(0.2, dtype=dtype)  # a float64 plane: float64 samples
        ts, te = est.sampling(fns, [16, 8], 12, 5, near, 4.0, sampling_type, stratified=True, requires_grad=True)
        assert ts.shape == te.shape == (5, 12) and ts.dtype == te.dtype
        assert (te >= ts).all() and (ts[:, 1:] >= ts[:, :-1]).all()
        assert (ts >= 0.2 - 1e-6).all() and (te <= 4.0 + 1e-5).all()
        trans = torch.exp(-torch.cumsum(torch.rand(5, 12, generator=torch.Generator().manual_seed(1)), -1)).to(dtype)
        loss = est.compute_loss(trans, loss_scaler=2.0)
        grads = torch.autograd.grad(loss, params, allow_unused=True)
        results.append((ts, te, loss, grads))
        assert est.prop_cache == []
    (a, b) = results
    for x, y in zip(a[:3], b[:3]):
        assert_close(x, y, dtype)
    assert a[2] > 0
    for x, y in zip(a[3], b[3]):
        if x is not None or y is not None:
            assert_close(x, y, dtype, tol=None)


def test_prop_net_update_steps_optimizer_and_scheduler():
    nets, fns = _prop_fns(torch.float32)
    opt = torch.optim.Adam([p for n in nets for p in n.parameters()], lr=1e-2)
    sched = torch.optim.lr_scheduler.StepLR(opt, 1, gamma=0.5)
    est = nk.PropNetEstimator(opt, sched)
    params = [p for n in nets for p in n.parameters()]
    before = [p.detach().clone() for p in params]
    est.sampling(fns, [16, 8], 12, 4, 0.2, 4.0, "uniform", requires_grad=True)
    trans = torch.exp(-torch.cumsum(torch.rand(4, 12), -1))
    loss = est.update_every_n_steps(trans, requires_grad=True)
    assert isinstance(loss, float) and loss > 0
    assert any(not torch.equal(p, q) for p, q in zip(before, params))
    assert opt.param_groups[0]["lr"] == pytest.approx(5e-3)
    assert est.update_every_n_steps(trans, requires_grad=False) == 0.0
    assert opt.param_groups[0]["lr"] == pytest.approx(2.5e-3)
    # no gradient asked: nothing cached
    est.sampling(fns, [16, 8], 12, 4, 0.2, 4.0, "uniform", requires_grad=False)
    assert est.prop_cache == [] and float(est.compute_loss(trans)) == 0.0


def test_get_proposal_requires_grad_fn_schedule():
    fn = get_proposal_requires_grad_fn(target=5.0, num_steps=100)
    got = [fn(step) for step in range(300)]
    since, want = 0, []
    for step in range(300):  # nerfacc's schedule, written out
        r = since > min(step / 100, 1.0) * 5.0
        since = 0 if r else since
        since += 1
        want.append(r)
    assert got == want
    assert all(got[:3]) is False or got[1]  # early steps update often
    assert sum(got[200:]) in (16, 17)  # after num_steps: every 6th step


def test_doctests():
    for mod in (nerfkern.pdf,):
        result = doctest.testmod(mod, extraglobs={"torch": torch, **{n: getattr(mod, n) for n in mod.__all__},
                                                  "RayIntervals": RayIntervals, "RaySamples": RaySamples},
                                 optionflags=doctest.NORMALIZE_WHITESPACE)
        assert result.attempted > 0 and result.failed == 0
