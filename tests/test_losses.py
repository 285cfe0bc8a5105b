"""distortion_loss: the O(S^2) definition verifies the O(N) twin, which verifies the kernel;
float64 gradcheck, random-cotangent VJPs, batched == packed, bad input, opcheck, and a
torch.compile(fullgraph=True) coarse-to-fine step through every op of this family."""

import doctest
import math

import pytest
import torch
from hypothesis import given
from torch.autograd import gradcheck

import nerfkern as nk
import nerfkern.losses
import nerfkern.reference as ref
from nerfkern import set_value_checks
from nerfkern.testing import assert_close, assert_matches_reference, ragged_batch, ragged_batches

COUNTS = [5, 0, 17, 1, 64, 3, 0, 40]


def definition(weights, t_starts, t_ends, packed_info):
    """O(S^2) per ray, float64: ``sum_ij w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 delta_i``."""
    out = []
    for s, c in packed_info.tolist():
        w = weights[s:s + c].double()
        m = (t_starts[s:s + c].double() + t_ends[s:s + c].double()) / 2
        d = t_ends[s:s + c].double() - t_starts[s:s + c].double()
        out.append((w[:, None] * w[None, :] * (m[:, None] - m[None, :]).abs()).sum() + (w * w * d).sum() / 3)
    return torch.stack(out) if out else torch.zeros(0, dtype=torch.float64)


def _batch(dtype=torch.float64, device="cpu", counts=COUNTS, seed=0):
    b = ragged_batch(counts, dtype=dtype, device=device, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    w = torch.rand(b.n_samples, generator=g, dtype=torch.float64) / 8
    return b, w.to(dtype=dtype, device=device)


def test_golden_values():
    # two unit-width bins 2 apart, half the weight each: 2 * (.5 * .5 * 2) + (.25 + .25) / 3
    t = torch.tensor([[0.0, 1.0, 2.0, 3.0]], dtype=torch.float64)
    loss = nk.distortion_loss(torch.tensor([[0.5, 0.0, 0.5]], dtype=torch.float64), t[:, :-1], t[:, 1:])
    assert_close(loss, torch.tensor([1.0 + 1.0 / 6.0], dtype=torch.float64))
    # one bin: only the self term; an empty ray: 0
    info = torch.tensor([[0, 1], [1, 0]])
    loss = nk.distortion_loss(torch.tensor([0.6], dtype=torch.float64), torch.tensor([1.0], dtype=torch.float64),
                              torch.tensor([3.0], dtype=torch.float64), packed_info=info)
    assert_close(loss, torch.tensor([0.36 * 2 / 3, 0.0], dtype=torch.float64))


@pytest.mark.parametrize("seed", [0, 1])
def test_twin_and_kernel_equal_the_quadratic_definition_in_float64(seed):
    b, w = _batch(seed=seed)
    want = definition(w, b.t_starts, b.t_ends, b.packed_info)
    assert_close(ref.distortion_loss(w, b.t_starts, b.t_ends, b.packed_info), want)
    assert_close(nk.distortion_loss(w, b.t_starts, b.t_ends, b.packed_info), want)


@given(batch=ragged_batches(max_rays=8, max_samples=16, dtype=torch.float64, extreme=False))
def test_definition_property(batch):
    # these intervals are t_start + delta, so consecutive midpoints may drop by an ulp (the
    # value check rightly rejects that); the O(N) form is then off by ~ulp only: compare
    # with checks off
    w = batch.sigmas / 60.0
    want = definition(w, batch.t_starts, batch.t_ends, batch.packed_info)
    previous = set_value_checks(False)
    try:
        got = nk.distortion_loss(w, batch.t_starts, batch.t_ends, batch.packed_info)
    finally:
        set_value_checks(previous)
    assert_close(got, want)


@pytest.mark.parametrize("layout", ["packed_info", "ray_indices", "batched"])
def test_matches_reference_forward_and_vjp(device, dtype, layout):
    if layout == "batched":
        b, w = _batch(dtype, device, counts=[48] * 33, seed=2)
        args = (w.reshape(33, 48), b.t_starts.reshape(33, 48), b.t_ends.reshape(33, 48))
        kw = {}
    else:
        b, w = _batch(dtype, device, seed=3)
        args = (w, b.t_starts, b.t_ends)
        kw = {"packed_info": b.packed_info} if layout == "packed_info" else {"ray_indices": b.ray_indices,
                                                                              "n_rays": b.n_rays}
    loss = nk.distortion_loss(*args, **kw)
    assert loss.shape == (b.n_rays,)
    assert_matches_reference(loss, ref.distortion_loss, args, kw)
    # vector-Jacobian products with a random cotangent, through weights and both t's
    xs = [a.detach().clone().requires_grad_() for a in args]
    cot = torch.randn(b.n_rays, generator=torch.Generator().manual_seed(4), dtype=dtype).to(device)
    got = torch.autograd.grad(nk.distortion_loss(*xs, **kw), xs, cot)
    x64 = [a.detach().double().requires_grad_() for a in args]
    want = torch.autograd.grad(ref.distortion_loss(*x64, **kw), x64, cot.double())
    for name, g_, w_ in zip(("weights", "t_starts", "t_ends"), got, want):
        assert_close(g_, w_, dtype, name=f"grad {name}")


def test_float32_accuracy_far_from_the_origin():
    """The prefix form subtracts terms of size ~m W; the kernels sum in float64, so float32
    rays at t ~ 50 (span 6) still meet the float32 tolerance (a float32 sum missed it 3x)."""
    b = ragged_batch([192] * 64, dtype=torch.float32, seed=12, near=50.0, far=56.0)
    w = torch.rand(b.n_samples, generator=torch.Generator().manual_seed(13)) / 16
    args = (w.reshape(64, 192), b.t_starts.reshape(64, 192), b.t_ends.reshape(64, 192))
    xs = [a.clone().requires_grad_() for a in args]
    loss = nk.distortion_loss(*xs)
    assert_matches_reference(loss, ref.distortion_loss, args)
    cot = torch.randn(64, generator=torch.Generator().manual_seed(14))
    got = torch.autograd.grad(loss, xs, cot)
    x64 = [a.double().requires_grad_() for a in args]
    want = torch.autograd.grad(ref.distortion_loss(*x64), x64, cot.double())
    for g_, w_ in zip(got, want):
        assert_close(g_, w_, torch.float32)


def test_results_bitwise_identical_for_every_thread_count(monkeypatch):
    from nerfkern import _launch

    b, w = _batch(torch.float32, counts=[50, 0, 7, 130, 1] * 20, seed=15)
    a = torch.sort(torch.rand(100, 40, generator=torch.Generator().manual_seed(16)), -1).values
    c = torch.sort(torch.rand(100, 70, generator=torch.Generator().manual_seed(17)), -1).values
    monkeypatch.setattr(_launch, "MIN_SAMPLES_PER_CHUNK", 1)
    old = torch.get_num_threads()
    results = []
    try:
        for threads in (1, 2, 3):
            torch.set_num_threads(threads)
            wq = w.clone().requires_grad_()
            loss = nk.distortion_loss(wq, b.t_starts, b.t_ends, b.packed_info)
            (g,) = torch.autograd.grad(loss.sum(), wq)
            results.append([loss, g, *nk.merge_sorted(a, c)])
    finally:
        torch.set_num_threads(old)
    for other in results[1:]:
        for x, y in zip(results[0], other):
            assert torch.equal(x, y)


def test_gradcheck_float64():
    b, w = _batch(counts=[4, 0, 7, 1, 5], seed=5)
    xs = [x.clone().requires_grad_() for x in (w, b.t_starts, b.t_ends)]
    previous = set_value_checks(False)  # finite-difference steps may unsort midpoints by 1e-6
    try:
        assert gradcheck(lambda w, ts, te: nk.distortion_loss(w, ts, te, b.packed_info), xs)
        assert gradcheck(lambda w: nk.distortion_loss(w, b.t_starts, b.t_ends, ray_indices=b.ray_indices,
                                                      n_rays=b.n_rays), xs[:1])
        bb, wb = _batch(counts=[6] * 4, seed=6)
        xb = [x.reshape(4, 6).clone().requires_grad_() for x in (wb, bb.t_starts, bb.t_ends)]
        assert gradcheck(lambda w, ts, te: nk.distortion_loss(w, ts, te), xb)
        # weights-only gradient (the t buffers are skipped)
        w_only = nk.distortion_loss(xb[0], bb.t_starts.reshape(4, 6), bb.t_ends.reshape(4, 6))
        (g,) = torch.autograd.grad(w_only.sum(), xb[0])
        assert g.shape == (4, 6)
    finally:
        set_value_checks(previous)


def test_batched_equals_packed_bitwise_and_layouts():
    b, w = _batch(torch.float32, counts=[24] * 10, seed=7)
    packed = nk.distortion_loss(w, b.t_starts, b.t_ends, b.packed_info)
    batched = nk.distortion_loss(w.reshape(10, 24), b.t_starts.reshape(10, 24), b.t_ends.reshape(10, 24))
    assert torch.equal(packed, batched)
    lead = nk.distortion_loss(w.reshape(2, 5, 24), b.t_starts.reshape(2, 5, 24), b.t_ends.reshape(2, 5, 24))
    assert lead.shape == (2, 5) and torch.equal(lead.reshape(-1), batched)
    # zero rays, zero samples per ray, empty packed buffer
    assert nk.distortion_loss(w[:0].reshape(0, 24), b.t_starts[:0].reshape(0, 24), b.t_ends[:0].reshape(0, 24)).shape == (0,)
    z = nk.distortion_loss(w[:0].reshape(3, 0), b.t_starts[:0].reshape(3, 0), b.t_ends[:0].reshape(3, 0))
    assert torch.equal(z, torch.zeros(3))
    e = nk.distortion_loss(w[:0], b.t_starts[:0], b.t_ends[:0], packed_info=torch.zeros(4, 2, dtype=torch.int64))
    assert torch.equal(e, torch.zeros(4))


def test_bad_input():
    b, w = _batch(torch.float32, counts=[3, 0, 5], seed=8)
    with pytest.raises(TypeError, match="weights must be a torch.Tensor"):
        nk.distortion_loss(w.tolist(), b.t_starts, b.t_ends, b.packed_info)
    with pytest.raises(TypeError, match="mixed dtypes"):
        nk.distortion_loss(w.double(), b.t_starts, b.t_ends, b.packed_info)
    with pytest.raises(ValueError, match="t_starts must have the shape of weights"):
        nk.distortion_loss(w, b.t_starts[:-1], b.t_ends, b.packed_info)
    bad = b.t_ends.clone()
    bad[1] = b.t_starts[1] - 1
    with pytest.raises(ValueError, match="t_ends must be >= t_starts"):
        nk.distortion_loss(w, b.t_starts, bad, b.packed_info)
    with pytest.raises(ValueError, match=r"midpoints \(t_starts \+ t_ends\) / 2 must be sorted"):
        nk.distortion_loss(w, b.t_starts.flip(0), b.t_ends.flip(0) + 10, b.packed_info)
    with pytest.raises(ValueError, match=r"midpoints \(t_starts \+ t_ends\) / 2 must be sorted"):
        nk.distortion_loss(w.reshape(2, 4), b.t_starts.flip(0).reshape(2, 4), b.t_ends.flip(0).reshape(2, 4) + 10)
    with pytest.raises(ValueError, match="packed_info segments must lie within"):
        nk.distortion_loss(w, b.t_starts, b.t_ends, torch.tensor([[0, 3], [3, 0], [3, 9]]))
    # rays are checked separately: ray 2 may start below where ray 0 ended
    ts = torch.cat([b.t_starts[:3] + 10, b.t_starts[3:]])
    nk.distortion_loss(w, ts, ts + 0.1, b.packed_info)


def test_samples_outside_every_ray_get_zero_gradient():
    b, w = _batch(counts=[4, 0, 6, 2], seed=11)
    gaps = torch.tensor([[0, 3], [4, 0], [5, 5], [11, 1]])  # samples 3 and 10 belong to no ray
    xs = [x.clone().requires_grad_() for x in (w, b.t_starts, b.t_ends)]
    loss = nk.distortion_loss(*xs, packed_info=gaps)
    assert_matches_reference(loss, ref.distortion_loss, (w, b.t_starts, b.t_ends), {"packed_info": gaps})
    cot = torch.randn(4, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    grads = torch.autograd.grad(loss, xs, cot)
    want = torch.autograd.grad(ref.distortion_loss(*xs, packed_info=gaps), xs, cot)
    for g_, w_, name in zip(grads, want, ("weights", "t_starts", "t_ends")):
        assert g_[3] == 0 and g_[10] == 0
        assert_close(g_, w_, name=f"grad {name}")
    assert all(bool((x[[3, 10]] == 0).all()) for x in want)


def test_malformed_packed_info_with_value_checks_off_stays_in_bounds():
    b, w = _batch(torch.float32, counts=[3, 0, 5], seed=9)
    previous = set_value_checks(False)
    try:
        info = torch.tensor([[0, 100], [-7, 3], [6, 2**40], [2**50, 5]])
        wq = w.clone().requires_grad_()
        loss = nk.distortion_loss(wq, b.t_starts.flip(0), b.t_ends, info)
        (g,) = torch.autograd.grad(loss.sum(), wq)
        assert loss.shape == (4,) and g.shape == w.shape
        assert bool(torch.isfinite(loss).all()) and bool(torch.isfinite(g).all())
    finally:
        set_value_checks(previous)




def test_compiled_coarse_to_fine_step_matches_eager():
    """sample_pdf_inverse_cdf -> merge_sorted -> volume_render -> distortion_loss, traced with
    fullgraph=True (forward and backward), equals eager."""
    torch.manual_seed(0)
    n_rays, n_coarse, n_fine = 8, 16, 24
    t_coarse = 2.0 + 4.0 * (torch.arange(n_coarse) + torch.rand(n_rays, n_coarse)) / n_coarse
    coarse_w = torch.rand(n_rays, n_coarse)
    sigma_c = torch.rand(n_rays, n_coarse)

    def step(sigma_c, t_coarse, coarse_w):
        t_fine = nk.sample_pdf_inverse_cdf(t_coarse, coarse_w, n_fine, stratified=False)
        t_all, index_c, _ = nk.merge_sorted(t_coarse, t_fine)
        sigma = torch.zeros(n_rays, n_coarse + n_fine).scatter(1, index_c, sigma_c) + 0.5
        ts, te = t_all[:, :-1], t_all[:, 1:]
        idx = nk.searchsorted(t_all, t_fine, side="right")
        w = nk.volume_render(ts, te, sigma[:, :-1], torch.ones(n_rays, n_coarse + n_fine - 1, 3)).weights
        return nk.distortion_loss(w, ts, te).mean() + 1e-3 * idx.float().mean()

    sq = sigma_c.clone().requires_grad_()
    eager = step(sq, t_coarse, coarse_w)
    (g_eager,) = torch.autograd.grad(eager, sq)
    torch._dynamo.reset()
    compiled = torch.compile(step, fullgraph=True)
    sq2 = sigma_c.clone().requires_grad_()
    got = compiled(sq2, t_coarse, coarse_w)
    (g_got,) = torch.autograd.grad(got, sq2)
    assert torch.allclose(eager, got, rtol=1e-6, atol=1e-7)
    assert torch.allclose(g_eager, g_got, rtol=1e-5, atol=1e-7)
    assert bool((g_eager != 0).any())


def test_docstring_examples_run():
    mod = nerfkern.losses
    result = doctest.testmod(mod, extraglobs={"torch": torch, **{n: getattr(mod, n) for n in mod.__all__}},
                             optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0 and result.attempted > 0


def test_reference_stays_free_of_warp():
    import subprocess
    import sys

    code = ("import sys; sys.modules['warp'] = None\n"
            "import torch, nerfkern.reference as r\n"
            "t = torch.arange(4.0)\n"
            "print(r.distortion_loss(torch.ones(1, 3), t[None, :3], t[None, 1:]).item(),\n"
            "      r.sample_pdf(t[None], torch.ones(1, 3), 2).tolist(), r.merge_sorted(t[None], t[None])[1].tolist(),\n"
            "      r.searchsorted(t, torch.tensor([1.5])).tolist())\n"
            "assert 'nerfkern.kernels' not in sys.modules")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert math.isclose(float(out.stdout.split()[0]), 2 * (1 + 2 + 1) + 1, rel_tol=1e-6)
