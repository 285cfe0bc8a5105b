"""Gaussian splatting projection ops (quat_scale_to_covar_preci, fully_fused_projection,
spherical_harmonics): hand-computed cases, the twins in float64 and float32, gradcheck through
every differentiable input, random cotangents on every output, culling properties, validation.

Ported from gsplat 1.5.3's tests/test_basic.py (CUDA against gsplat's torch implementation there;
here the Warp op against the twin, on a synthetic scene in place of its test_garden.npz):
``test_quat_scale_to_covar_preci`` -> :func:`test_gsplat_quat_scale_to_covar_preci`,
``test_projection`` (pinhole, fused and unfused) -> :func:`test_gsplat_projection`,
``test_fully_fused_projection_packed`` (pinhole, sparse_grad=False) -> :func:`test_gsplat_projection_packed`,
``test_sh`` -> :func:`test_gsplat_sh`.
"""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import nerfkern
import nerfkern.reference as reference
from nerfkern.testing import Tolerance, assert_close

F64 = torch.float64
#: float32 against the float64 twin of the same inputs (projection outputs and gradients, and
#: the covariance gradients). Measured worst (``|a - e| / (|e| + max(1, max |e|))``, the
#: tolerance's own measure): 1.0e-6 over this file's float32 cases; 3.6e-6 for the outputs and
#: 1.15e-5 for the gradients (the quaternions') over 60 further random scenes of the sweep below.
#: The gradients go through the 2x2 inverse of the projected covariance (the conic), whose
#: float32 rounding grows with its condition number (bounded by ``eps2d``), hence wider than
#: the table's float32 default; 3e-5 leaves 2.6x over the worst measured.
PROJ_F32 = Tolerance(rtol=3e-5, atol=3e-5)
W, H = 64, 48


def _rotation(g, n, angle=0.3):
    a = torch.randn(n, 3, generator=g, dtype=F64) * angle
    skew = torch.zeros(n, 3, 3, dtype=F64)
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -a[:, 2], a[:, 1], -a[:, 0]
    return torch.linalg.matrix_exp(skew - skew.transpose(1, 2))


def _scene(n=40, c=2, batch=(), seed=0, spread=2.0):
    """Gaussians in front of ``c`` cameras (a few behind and beside), float64."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=F64) * spread
    quats = torch.randn(n, 4, generator=g, dtype=F64)
    scales = torch.exp(torch.empty(n, 3, dtype=F64).uniform_(math.log(0.03), math.log(0.6), generator=g))
    opac = torch.rand(n, generator=g, dtype=F64)
    vm = torch.eye(4, dtype=F64).repeat(c, 1, 1)
    vm[:, :3, :3] = _rotation(g, c)
    vm[:, :3, 3] = torch.randn(c, 3, generator=g, dtype=F64) * 0.3 + torch.tensor([0.0, 0.0, 5.0], dtype=F64)
    f = 50.0 + 10 * torch.rand(c, generator=g, dtype=F64)
    ks = torch.zeros(c, 3, 3, dtype=F64)
    ks[:, 0, 0], ks[:, 1, 1], ks[:, 2, 2] = f, f * 1.1, 1.0
    ks[:, 0, 2], ks[:, 1, 2] = W / 2 + 1.5, H / 2 - 2.0
    d = {"means": means, "quats": quats, "scales": scales, "opacities": opac, "viewmats": vm, "Ks": ks}
    return {k: v.expand(batch + v.shape).clone() for k, v in d.items()}


def _covars6(s):
    return reference.quat_scale_to_covar_preci(s["quats"], s["scales"], True, False, True)[0]


def _project(fn, s, *, fused=True, dtype=F64, **kw):
    t = {k: v.to(dtype) for k, v in s.items()}
    cov = None if fused else _covars6(t)
    q, sc = (t["quats"], t["scales"]) if fused else (None, None)
    op = t["opacities"] if kw.pop("with_opacities", False) else None
    return fn(t["means"], cov, q, sc, t["viewmats"], t["Ks"], W, H, opacities=op, **kw)


# --------------------------------------------------------------------------- quat_scale_to_covar_preci


def test_covar_golden():
    """Identity quaternion: diag(s^2) and diag(s^-2); a 90-degree turn about z swaps x and y."""
    s = torch.tensor([[1.0, 2.0, 3.0]], dtype=F64)
    c, p = nerfkern.quat_scale_to_covar_preci(torch.tensor([[2.0, 0.0, 0.0, 0.0]], dtype=F64), s)
    assert c.tolist() == [[[1.0, 0.0, 0.0], [0.0, 4.0, 0.0], [0.0, 0.0, 9.0]]]
    assert_close(p, torch.diag(torch.tensor([1.0, 0.25, 1 / 9], dtype=F64))[None], F64)
    h = math.sqrt(0.5)
    c, _ = nerfkern.quat_scale_to_covar_preci(torch.tensor([[h, 0.0, 0.0, h]], dtype=F64), s, compute_preci=False)
    assert_close(c, torch.diag(torch.tensor([4.0, 1.0, 9.0], dtype=F64))[None], F64)
    c6, p6 = nerfkern.quat_scale_to_covar_preci(torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=F64), s, triu=True)
    assert c6.tolist() == [[1.0, 0.0, 0.0, 4.0, 0.0, 9.0]] and p6[0, 3].item() == 0.25
    assert nerfkern.quat_scale_to_covar_preci(torch.zeros(0, 4), torch.zeros(0, 3))[0].shape == (0, 3, 3)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("triu", [False, True])
def test_covar_matches_twin_and_is_inverse(dtype, triu):
    s = _scene(300, seed=1)
    q, sc = s["quats"], s["scales"]
    c, p = nerfkern.quat_scale_to_covar_preci(q.to(dtype), sc.to(dtype), triu=triu)
    rc, rp = reference.quat_scale_to_covar_preci(q, sc, triu=triu)
    assert_close(c.double(), rc, dtype)
    assert_close(p.double(), rp, dtype)
    if not triu and dtype == F64:
        eye = torch.eye(3, dtype=F64).expand(300, 3, 3)
        assert_close(c @ p, eye, F64, tol=Tolerance(rtol=1e-10, atol=1e-10))


@pytest.mark.parametrize("triu", [False, True])
@pytest.mark.parametrize("which", [(True, True), (True, False), (False, True)])
def test_covar_gradcheck(triu, which):
    s = _scene(6, seed=2)
    q = s["quats"].requires_grad_()
    sc = s["scales"].requires_grad_()

    def f(q, sc):
        return tuple(x for x in nerfkern.quat_scale_to_covar_preci(q, sc, *which, triu) if x is not None)

    assert torch.autograd.gradcheck(f, (q, sc))


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_covar_random_cotangents_match_twin(dtype):
    s = _scene(200, seed=3)
    g = torch.Generator().manual_seed(4)
    for triu in (False, True):
        q, sc = s["quats"].to(dtype).requires_grad_(), s["scales"].to(dtype).requires_grad_()
        outs = nerfkern.quat_scale_to_covar_preci(q, sc, triu=triu)
        cots = [torch.randn(o.shape, generator=g, dtype=F64) for o in outs]
        got = torch.autograd.grad(outs, (q, sc), [c.to(dtype) for c in cots])
        qr, sr = s["quats"].clone().requires_grad_(), s["scales"].clone().requires_grad_()
        want = torch.autograd.grad(reference.quat_scale_to_covar_preci(qr, sr, triu=triu), (qr, sr), cots)
        for a, b in zip(got, want):
            assert_close(a.double(), b, dtype, tol=PROJ_F32 if dtype == torch.float32 else None)
        # one output's cotangent only: the other is missing
        c_only = nerfkern.quat_scale_to_covar_preci(q, sc, triu=triu)[0]
        (gq,) = torch.autograd.grad(c_only, q, cots[0].to(dtype))
        (wq,) = torch.autograd.grad(reference.quat_scale_to_covar_preci(qr, sr, triu=triu)[0], qr, cots[0])
        assert_close(gq.double(), wq, dtype, tol=PROJ_F32 if dtype == torch.float32 else None)


@given(seed=st.integers(0, 2**16), k=st.floats(0.01, 100.0), sign=st.sampled_from([1.0, -1.0]))
@settings(max_examples=25, deadline=None)
def test_covar_invariant_to_quaternion_sign_and_scale(seed, k, sign):
    s = _scene(8, seed=seed)
    c1, p1 = nerfkern.quat_scale_to_covar_preci(s["quats"], s["scales"])
    c2, p2 = nerfkern.quat_scale_to_covar_preci(s["quats"] * (sign * k), s["scales"])
    assert_close(c2, c1, F64, tol=Tolerance(rtol=1e-12, atol=1e-12))
    assert_close(p2, p1, F64, tol=Tolerance(rtol=1e-10, atol=1e-10))
    c3, _ = nerfkern.quat_scale_to_covar_preci(s["quats"], s["scales"] * k, compute_preci=False)
    assert_close(c3, c1 * k * k, F64, tol=Tolerance(rtol=1e-12, atol=1e-12))


@pytest.mark.parametrize("triu", [False, True])
@pytest.mark.parametrize("batch_dims", [(), (2,), (1, 2)])
def test_gsplat_quat_scale_to_covar_preci(triu, batch_dims):
    s = _scene(100, batch=batch_dims, seed=5)
    q, sc = s["quats"].requires_grad_(), s["scales"].requires_grad_()
    covars, precis = nerfkern.quat_scale_to_covar_preci(q, sc, triu=triu)
    _covars, _precis = reference.quat_scale_to_covar_preci(q, sc, triu=triu)
    assert_close(covars, _covars, F64)
    assert_close(precis, _precis, F64)
    g = torch.Generator().manual_seed(6)
    v_covars = torch.randn(covars.shape, generator=g, dtype=F64)
    v_precis = torch.randn(precis.shape, generator=g, dtype=F64) * 0.1
    got = torch.autograd.grad((covars * v_covars + 0).sum() + (precis * v_precis).sum(), (q, sc))
    want = torch.autograd.grad((_covars * v_covars).sum() + (_precis * v_precis).sum(), (q, sc))
    for a, b in zip(got, want):
        assert_close(a, b, F64, tol=Tolerance(rtol=1e-10, atol=1e-10))


# --------------------------------------------------------------------------- fully_fused_projection


def test_projection_golden():
    """One Gaussian on the axis at z = 2, s = 0.1, f = 100: S = 25 + 0.3, radius ceil(3.33 sqrt(25.3)) = 17."""
    means = torch.tensor([[0.0, 0.0, 2.0], [0.5, -0.25, 4.0]], dtype=F64)
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 2, dtype=F64)
    scales = torch.tensor([[0.1, 0.1, 0.1], [0.2, 0.1, 0.3]], dtype=F64)
    ks = torch.tensor([[[100.0, 0.0, 32.0], [0.0, 100.0, 30.0], [0.0, 0.0, 1.0]]], dtype=F64)
    vm = torch.eye(4, dtype=F64)[None]
    radii, m2d, depths, conics, comp = nerfkern.fully_fused_projection(
        means, None, quats, scales, vm, ks, 64, 64, calc_compensations=True)
    assert radii[0, 0].tolist() == [17, 17]
    assert m2d[0].tolist() == [[32.0, 30.0], [44.5, 23.75]]
    assert depths.tolist() == [[2.0, 4.0]]
    assert_close(conics[0, 0], torch.tensor([1 / 25.3, 0.0, 1 / 25.3], dtype=F64), F64)
    assert_close(comp[0, 0], torch.tensor(25.0 / 25.3, dtype=F64), F64)
    # second: x/z = 0.125, y/z = -0.0625 inside the clamp; J = [[25, 0, -3.125], [0, 25, 1.5625]]
    j = torch.tensor([[25.0, 0.0, -3.125], [0.0, 25.0, 1.5625]], dtype=F64)
    s2 = j @ torch.diag(torch.tensor([0.04, 0.01, 0.09], dtype=F64)) @ j.T + 0.3 * torch.eye(2, dtype=F64)
    inv = torch.linalg.inv(s2)
    assert_close(conics[0, 1], torch.stack([inv[0, 0], inv[0, 1], inv[1, 1]]), F64)
    assert radii[0, 1].tolist() == [math.ceil(3.33 * math.sqrt(s2[0, 0])), math.ceil(3.33 * math.sqrt(s2[1, 1]))]
    # covars path gives the same
    cov = torch.tensor([[0.01, 0, 0, 0.01, 0, 0.01], [0.04, 0, 0, 0.01, 0, 0.09]], dtype=F64)
    out2 = nerfkern.fully_fused_projection(means, cov, None, None, vm, ks, 64, 64, calc_compensations=True)
    for a, b in zip(out2, (radii, m2d, depths, conics, comp)):
        assert_close(a, b, F64)


def test_projection_culling_cases():
    """Behind the camera, before the near plane, beyond far, outside the image, below
    radius_clip, transparent: radius 0 and every output 0."""
    means = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, -2.0], [0.0, 0.0, 0.005], [0.0, 0.0, 50.0],
                          [30.0, 0.0, 2.0], [0.0, -9.0, 2.0], [0.1, 0.1, 3.0]], dtype=F64)
    n = means.shape[0]
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=F64).repeat(n, 1)
    scales = torch.full((n, 3), 0.05, dtype=F64)
    ks = torch.tensor([[[100.0, 0.0, 32.0], [0.0, 100.0, 32.0], [0.0, 0.0, 1.0]]], dtype=F64)
    vm = torch.eye(4, dtype=F64)[None]
    opac = torch.tensor([0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 0.003], dtype=F64)
    radii, m2d, depths, conics, comp = nerfkern.fully_fused_projection(
        means, None, quats, scales, vm, ks, 64, 64, far_plane=20.0, calc_compensations=True, opacities=opac)
    kept = (radii > 0).all(-1)[0]
    assert kept.tolist() == [True, False, False, False, False, False, False]
    for t in (m2d, depths, conics, comp):
        assert (t[0, 1:] == 0).all()
    r0 = nerfkern.fully_fused_projection(means[:1], None, quats[:1], scales[:1], vm, ks, 64, 64)[0]
    clipped = nerfkern.fully_fused_projection(means[:1], None, quats[:1], scales[:1], vm, ks, 64, 64,
                                              radius_clip=float(r0.max()))[0]
    assert clipped.tolist() == [[[0, 0]]]
    # opacity shrinks the box: e = sqrt(2 ln(255 o)) < 3.33 for o = 0.05
    r_op = nerfkern.fully_fused_projection(means[:1], None, quats[:1], scales[:1], vm, ks, 64, 64,
                                           opacities=torch.tensor([0.05], dtype=F64))[0]
    s00 = 100.0**2 * 0.05**2 / 4 + 0.3
    assert r_op.tolist() == [[[math.ceil(math.sqrt(2 * math.log(255 * 0.05)) * math.sqrt(s00))] * 2]]


def test_fov_clamp_in_the_jacobian():
    """Beyond 1.3x the field of view J uses the clamped x/z (gsplat's), means2d the true one."""
    means = torch.tensor([[3.0, 0.0, 2.0]], dtype=F64)  # x/z = 1.5 > lim = (64-32)/100 + 0.3*0.32
    cov = torch.tensor([[0.5, 0.0, 0.1, 0.5, 0.0, 0.5]], dtype=F64)
    ks = torch.tensor([[[100.0, 0.0, 32.0], [0.0, 100.0, 32.0], [0.0, 0.0, 1.0]]], dtype=F64)
    vm = torch.eye(4, dtype=F64)[None]
    radii, m2d, _, conics, _ = nerfkern.fully_fused_projection(means, cov, None, None, vm, ks, 64, 64)
    assert radii[0, 0].min() > 0 and m2d[0, 0, 0].item() == 182.0
    lim = 32 / 100 + 0.3 * 0.32
    j = torch.tensor([[50.0, 0.0, -100.0 * lim / 2], [0.0, 50.0, 0.0]], dtype=F64)
    c3 = torch.tensor([[0.5, 0.0, 0.1], [0.0, 0.5, 0.0], [0.1, 0.0, 0.5]], dtype=F64)
    inv = torch.linalg.inv(j @ c3 @ j.T + 0.3 * torch.eye(2, dtype=F64))
    assert_close(conics[0, 0], torch.stack([inv[0, 0], inv[0, 1], inv[1, 1]]), F64)
    _, _, _, rc, _ = reference.fully_fused_projection(means, cov, None, None, vm, ks, 64, 64)
    assert_close(rc, conics, F64)
    m = means.clone().requires_grad_()
    c = cov.clone().requires_grad_()
    assert torch.autograd.gradcheck(
        lambda m, c: nerfkern.fully_fused_projection(m, c, None, None, vm, ks, 64, 64)[3], (m, c))


OPTIONS = [dict(), dict(calc_compensations=True), dict(with_opacities=True, calc_compensations=True),
           dict(with_opacities=True, radius_clip=3.0, near_plane=3.0, far_plane=7.0)]


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("opts", OPTIONS, ids=["plain", "comp", "opac", "clip"])
def test_projection_matches_twin_f64(fused, opts):
    s = _scene(150, c=3, seed=7)
    got = _project(nerfkern.fully_fused_projection, s, fused=fused, **dict(opts))
    want = _project(reference.fully_fused_projection, s, fused=fused, **dict(opts))
    assert (got[0] > 0).all(-1).sum() > 100 and (got[0] == 0).all(-1).sum() > 10
    for a, b in zip(got, want):
        if b is None:
            assert a is None
        else:
            assert_close(a, b, F64)


@pytest.mark.parametrize("opts", OPTIONS[:3], ids=["plain", "comp", "opac"])
def test_projection_f32_within_bound(opts):
    s = _scene(400, c=2, seed=8)
    got = _project(nerfkern.fully_fused_projection, s, dtype=torch.float32, **dict(opts))
    want = _project(reference.fully_fused_projection, {k: v.float().double() for k, v in s.items()}, **dict(opts))
    both = (got[0] > 0).all(-1) & (want[0] > 0).all(-1)
    assert both.sum() > 300
    assert ((got[0] - want[0]).abs() <= 1).all() and ((got[0] != want[0]).any(-1)).sum() <= 4  # ceil boundaries
    for a, b in zip(got[1:], want[1:]):
        if b is not None:
            assert_close(a[both].double(), b[both], torch.float32, tol=PROJ_F32)


@given(seed=st.integers(0, 2**16), fused=st.booleans(), spread=st.sampled_from([0.5, 2.0, 4.0]))
@settings(max_examples=12, deadline=None)
def test_projection_f32_bound_sweep(seed, fused, spread):
    """PROJ_F32 over random scenes: outputs and random-cotangent gradients, float32 against the
    float64 twin of the rounded inputs (cotangents dropped where the two cull differently)."""
    s = {k: v.float().double() for k, v in _scene(60, c=2, seed=seed, spread=spread).items()}
    f_op = _proj_outputs(nerfkern.fully_fused_projection, fused, dict(calc_compensations=True))
    f_ref = _proj_outputs(reference.fully_fused_projection, fused, dict(calc_compensations=True))
    a, b = (s["quats"], s["scales"]) if fused else (_covars6(s), s["Ks"])
    ins = [s["means"], a, b, s["viewmats"], s["Ks"]]
    diff = [0, 1, 3] + ([2] if fused else [])
    xs = [x.float().requires_grad_() if i in diff else x.float() for i, x in enumerate(ins)]
    xr = [x.clone().requires_grad_() if i in diff else x for i, x in enumerate(ins)]
    outs, routs = f_op(*xs), f_ref(*xr)
    same = (outs[1] != 0) == (routs[1] != 0)
    both = (outs[1] != 0) & (routs[1] != 0)
    for x, y in zip(outs, routs):
        assert_close(x[both].double(), y[both], torch.float32, tol=PROJ_F32)
    g = torch.Generator().manual_seed(seed)
    cots = [torch.randn(o.shape, generator=g, dtype=F64) for o in outs]
    cots = [c * same.reshape(same.shape + (1,) * (c.dim() - same.dim())) for c in cots]
    got = torch.autograd.grad(outs, [xs[i] for i in diff], [c.float() for c in cots])
    want = torch.autograd.grad(routs, [xr[i] for i in diff], cots)
    for i, x, y in zip(diff, got, want):
        assert_close(x.double(), y, torch.float32, name=f"grad {i}", tol=PROJ_F32)


def _proj_outputs(fn, fused, opts):
    def f(means, a, b, vm, ks):
        cov, q, sc = (None, a, b) if fused else (a, None, None)
        r = fn(means, cov, q, sc, vm, ks, W, H, **opts)
        return tuple(x for x in r[1:] if x is not None)

    return f


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("batch", [(), (2,)])
def test_projection_gradcheck(fused, batch):
    """Every differentiable input (means, quats+scales or covars, viewmats), every float output."""
    s = _scene(10, c=2, batch=batch, seed=9, spread=1.0)
    a, b = (s["quats"], s["scales"]) if fused else (_covars6(s), s["Ks"])
    ins = [s["means"].requires_grad_(), a.requires_grad_(), b if not fused else b.requires_grad_(),
           s["viewmats"].requires_grad_(), s["Ks"]]
    r = nerfkern.fully_fused_projection(s["means"], None, s["quats"], s["scales"], s["viewmats"], s["Ks"], W, H)[0]
    assert (r > 0).all(-1).sum() >= 10
    f = _proj_outputs(nerfkern.fully_fused_projection, fused, dict(calc_compensations=True))
    assert torch.autograd.gradcheck(f, tuple(ins))


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("fused", [True, False])
def test_projection_random_cotangents_match_twin(dtype, fused):
    """Random cotangents on every float output; float32 against the float64 twin of the same
    (rounded) inputs, with cotangents dropped where the two cull differently (radii at a ceil)."""
    s = _scene(200, c=2, seed=10)
    if dtype == torch.float32:
        s = {k: v.float().double() for k, v in s.items()}
    f_op = _proj_outputs(nerfkern.fully_fused_projection, fused, dict(calc_compensations=True))
    f_ref = _proj_outputs(reference.fully_fused_projection, fused, dict(calc_compensations=True))
    a, b = (s["quats"], s["scales"]) if fused else (_covars6(s), s["Ks"])
    ins = [s["means"], a, b, s["viewmats"], s["Ks"]]
    diff = [0, 1, 3] + ([2] if fused else [])
    xs = [x.to(dtype).requires_grad_() if i in diff else x.to(dtype) for i, x in enumerate(ins)]
    xr = [x.clone().requires_grad_() if i in diff else x for i, x in enumerate(ins)]
    outs, routs = f_op(*xs), f_ref(*xr)
    same = (outs[1] != 0) == (routs[1] != 0)  # depths: nonzero exactly where kept
    assert same.float().mean() > 0.98 and (routs[1] != 0).sum() > 150
    g = torch.Generator().manual_seed(11)
    cots = [torch.randn(o.shape, generator=g, dtype=F64) for o in outs]
    cots = [c * same.reshape(same.shape + (1,) * (c.dim() - same.dim())) for c in cots]
    got = torch.autograd.grad(outs, [xs[i] for i in diff], [c.to(dtype) for c in cots])
    want = torch.autograd.grad(routs, [xr[i] for i in diff], cots)
    for i, x, y in zip(diff, got, want):
        assert_close(x.double(), y, dtype, name=f"grad {i}", tol=PROJ_F32 if dtype == torch.float32 else None)


@pytest.mark.parametrize("fused", [False, True])
@pytest.mark.parametrize("calc_compensations", [True, False])
@pytest.mark.parametrize("batch_dims", [(), (2,), (1, 2)])
def test_gsplat_projection(fused, calc_compensations, batch_dims):
    s = _scene(60, c=2, batch=batch_dims, seed=12)
    viewmats, quats, scales, means = (s[k].requires_grad_() for k in ("viewmats", "quats", "scales", "means"))
    ks = s["Ks"]
    if fused:
        out = nerfkern.fully_fused_projection(means, None, quats, scales, viewmats, ks, W, H,
                                              calc_compensations=calc_compensations)
    else:
        covars, _ = nerfkern.quat_scale_to_covar_preci(quats, scales, triu=True)
        out = nerfkern.fully_fused_projection(means, covars, None, None, viewmats, ks, W, H,
                                              calc_compensations=calc_compensations)
    _covars, _ = reference.quat_scale_to_covar_preci(quats, scales, triu=True)
    _out = reference.fully_fused_projection(means, _covars, None, None, viewmats, ks, W, H,
                                            calc_compensations=calc_compensations)
    radii, means2d, depths, conics, compensations = out
    assert torch.equal(radii, _out[0])
    valid = (radii > 0).all(dim=-1)
    for a, b in zip(out[1:], _out[1:]):
        if b is not None:
            assert_close(a, b, F64)
    g = torch.Generator().manual_seed(42)
    v = [torch.randn(o.shape, generator=g, dtype=F64) * valid.reshape(valid.shape + (1,) * (o.dim() - valid.dim()))
         for o in out[1:] if o is not None]
    got = torch.autograd.grad(sum((o * c).sum() for o, c in zip([o for o in out[1:] if o is not None], v)),
                              (viewmats, quats, scales, means))
    want = torch.autograd.grad(sum((o * c).sum() for o, c in zip([o for o in _out[1:] if o is not None], v)),
                               (viewmats, quats, scales, means))
    for a, b in zip(got, want):
        assert_close(a, b, F64, tol=Tolerance(rtol=1e-10, atol=1e-10))


@pytest.mark.parametrize("fused", [False, True])
@pytest.mark.parametrize("calc_compensations", [False, True])
@pytest.mark.parametrize("batch_dims", [(), (2,), (1, 2)])
def test_gsplat_projection_packed(fused, calc_compensations, batch_dims):
    s = _scene(60, c=3, batch=batch_dims, seed=13)
    viewmats, quats, scales, means = (s[k].requires_grad_() for k in ("viewmats", "quats", "scales", "means"))
    ks = s["Ks"]
    covars = None if fused else nerfkern.quat_scale_to_covar_preci(quats, scales, triu=True)[0]
    q, sc = (quats, scales) if fused else (None, None)
    packed = nerfkern.fully_fused_projection(means, covars, q, sc, viewmats, ks, W, H, packed=True,
                                             calc_compensations=calc_compensations)
    dense = nerfkern.fully_fused_projection(means, covars, q, sc, viewmats, ks, W, H,
                                            calc_compensations=calc_compensations)
    batch_ids, camera_ids, gaussian_ids, radii, means2d, depths, conics, comps = packed
    assert batch_ids.dtype == camera_ids.dtype == gaussian_ids.dtype == torch.int64 and radii.dtype == torch.int32
    b = math.prod(batch_dims)
    n, c = means.shape[-2], viewmats.shape[-3]
    idx = torch.stack([batch_ids, camera_ids, gaussian_ids])
    keep = (dense[0] > 0).all(-1).reshape(b, c, n)
    assert torch.equal(idx.T, keep.nonzero())
    for pk, dn, tail in zip((radii, means2d, depths, conics, comps), dense, ((2,), (2,), (), (3,), ())):
        if dn is None:
            assert pk is None
            continue
        full = torch.zeros((b, c, n) + tail, dtype=pk.dtype)
        full[batch_ids, camera_ids, gaussian_ids] = pk
        full = full.reshape(batch_dims + (c, n) + tail)
        assert torch.equal(full, dn)
    rp = reference.fully_fused_projection(means, covars, q, sc, viewmats, ks, W, H, packed=True,
                                          calc_compensations=calc_compensations)
    for a, bb in zip(packed, rp):
        if bb is not None:
            assert_close(a, bb, F64)
    g = torch.Generator().manual_seed(42)
    outs = [o for o in packed[4:] if o is not None]
    cots = [torch.randn(o.shape, generator=g, dtype=F64) for o in outs]
    got = torch.autograd.grad(outs, (viewmats, quats, scales, means), cots, retain_graph=True)
    want = torch.autograd.grad([o for o in rp[4:] if o is not None], (viewmats, quats, scales, means), cots)
    for a, bb in zip(got, want):
        assert_close(a, bb, F64, tol=Tolerance(rtol=1e-10, atol=1e-10))


def test_packed_gradcheck():
    s = _scene(8, c=2, seed=14, spread=1.0)
    ins = (s["means"].requires_grad_(), s["quats"].requires_grad_(), s["scales"].requires_grad_(),
           s["viewmats"].requires_grad_())

    def f(m, q, sc, vm):
        return nerfkern.fully_fused_projection(m, None, q, sc, vm, s["Ks"], W, H, packed=True,
                                               calc_compensations=True)[4:]

    assert f(*ins)[0].shape[0] >= 8
    assert torch.autograd.gradcheck(f, ins)


def test_no_gradient_through_culled_elements_and_viewmat_last_row():
    s = _scene(50, c=2, seed=15)
    m = s["means"].requires_grad_()
    vm = s["viewmats"].requires_grad_()
    out = nerfkern.fully_fused_projection(m, None, s["quats"], s["scales"], vm, s["Ks"], W, H)
    culled_all = (out[0] == 0).all(-1).all(0)
    assert culled_all.any()
    (gm, gv) = torch.autograd.grad(out[1].sum() + out[2].sum() + out[3].sum(), (m, vm))
    assert (gm[culled_all] == 0).all() and (gv[:, 3] == 0).all()
    (gm2,) = torch.autograd.grad(nerfkern.fully_fused_projection(m, None, s["quats"], s["scales"], vm, s["Ks"], W,
                                                                 H)[2].sum(), m)
    assert torch.isfinite(gm2).all()


@given(seed=st.integers(0, 2**16), z=st.sampled_from([-3.0, -0.5, 0.0, 0.004, 200.0]),
       shift=st.sampled_from([(0.0, 0.0), (500.0, 0.0), (0.0, -500.0), (-80.0, 60.0)]))
@settings(max_examples=30, deadline=None)
def test_culled_property(seed, z, shift):
    """Behind the camera, before near, beyond far, or outside the image: radius 0, outputs 0."""
    s = _scene(5, c=1, seed=seed)
    vm = torch.eye(4, dtype=F64)[None]
    means = torch.zeros(5, 3, dtype=F64)
    means[:, 2] = z if z != 0.0 else 6.0
    if z != 0.0:
        shift = (0.0, 0.0)
    means[:, 0], means[:, 1] = shift[0] * means[:, 2] / 50, shift[1] * means[:, 2] / 50
    out = nerfkern.fully_fused_projection(means, None, s["quats"], s["scales"], vm, s["Ks"], W, H, far_plane=100.0,
                                          calc_compensations=True)
    want_culled = z != 0.0 or shift != (0.0, 0.0)
    assert ((out[0] == 0).all() if want_culled else (out[0] > 0).all())
    if want_culled:
        for t in out[1:]:
            assert (t == 0).all()
    ref = reference.fully_fused_projection(means, None, s["quats"], s["scales"], vm, s["Ks"], W, H,
                                           far_plane=100.0, calc_compensations=True)
    for a, b in zip(out, ref):
        assert_close(a, b, F64)


@given(seed=st.integers(0, 2**16), n=st.integers(0, 30), c=st.integers(1, 3),
       opts=st.sampled_from(range(len(OPTIONS))), fused=st.booleans(), packed=st.booleans())
@settings(max_examples=30, deadline=None)
def test_projection_matches_twin_property(seed, n, c, opts, fused, packed):
    s = _scene(n, c=c, seed=seed, spread=3.0)
    got = _project(nerfkern.fully_fused_projection, s, fused=fused, packed=packed, **dict(OPTIONS[opts]))
    want = _project(reference.fully_fused_projection, s, fused=fused, packed=packed, **dict(OPTIONS[opts]))
    for a, b in zip(got, want):
        if b is None:
            assert a is None
        else:
            assert_close(a, b, F64)


def test_projection_zero_sizes_and_noncontiguous():
    s = _scene(0, c=2)
    out = _project(nerfkern.fully_fused_projection, s, calc_compensations=True)
    assert out[0].shape == (2, 0, 2) and out[4].shape == (2, 0)
    s = _scene(10, c=0)
    assert _project(nerfkern.fully_fused_projection, s)[1].shape == (0, 10, 2)
    s = _scene(20, c=2, seed=16)
    t = {k: v.transpose(0, -1).contiguous().transpose(0, -1) if v.dim() == 2 else v for k, v in s.items()}
    assert not t["means"].is_contiguous()
    for a, b in zip(_project(nerfkern.fully_fused_projection, t), _project(nerfkern.fully_fused_projection, s)):
        if b is not None:
            assert torch.equal(a, b)
    packed = _project(nerfkern.fully_fused_projection, _scene(0, c=1), packed=True)
    assert packed[0].shape == (0,) and packed[4].shape == (0, 2)


def test_projection_validation():
    s = _scene(4, c=1)
    m, q, sc, vm, ks = s["means"], s["quats"], s["scales"], s["viewmats"], s["Ks"]
    f = nerfkern.fully_fused_projection
    with pytest.raises(ValueError, match="means must have shape"):
        f(m[:, :2], None, q, sc, vm, ks, W, H)
    with pytest.raises(ValueError, match="viewmats must have shape"):
        f(m, None, q, sc, vm[:, :3], ks, W, H)
    with pytest.raises(ValueError, match="Ks must have shape .*3x3"):
        f(m, None, q, sc, vm, ks[:, :2], W, H)
    with pytest.raises(ValueError, match="Ks must have shape"):
        f(m, None, q, sc, vm, ks.repeat(2, 1, 1), W, H)
    with pytest.raises(ValueError, match="covars must have shape"):
        f(m, torch.zeros(4, 3, 3, dtype=F64), None, None, vm, ks, W, H)
    with pytest.raises(ValueError, match="quats and scales are both required"):
        f(m, None, q, None, vm, ks, W, H)
    with pytest.raises(ValueError, match="quats must have shape"):
        f(m, None, q[:, :3], sc, vm, ks, W, H)
    with pytest.raises(ValueError, match="scales must have shape"):
        f(m, None, q, sc[:2], vm, ks, W, H)
    with pytest.raises(ValueError, match="quats must be non-zero"):
        f(m, None, torch.zeros_like(q), sc, vm, ks, W, H)
    with pytest.raises(ValueError, match="scales must be non-negative"):
        f(m, None, q, -sc, vm, ks, W, H)
    with pytest.raises(ValueError, match="opacities must have shape"):
        f(m, None, q, sc, vm, ks, W, H, opacities=torch.ones(3, dtype=F64))
    with pytest.raises(ValueError, match="width"):
        f(m, None, q, sc, vm, ks, 0, H)
    with pytest.raises(TypeError, match="height"):
        f(m, None, q, sc, vm, ks, W, 2.5)
    with pytest.raises(ValueError, match="eps2d"):
        f(m, None, q, sc, vm, ks, W, H, eps2d=-1.0)
    with pytest.raises(TypeError, match="packed"):
        f(m, None, q, sc, vm, ks, W, H, packed="yes")
    for model in ("ortho", "fisheye", "ftheta"):
        with pytest.raises(NotImplementedError, match="camera_model"):
            f(m, None, q, sc, vm, ks, W, H, camera_model=model)
    with pytest.raises(ValueError, match="camera_model"):
        f(m, None, q, sc, vm, ks, W, H, camera_model="equirect")
    with pytest.raises(NotImplementedError, match="sparse_grad"):
        f(m, None, q, sc, vm, ks, W, H, packed=True, sparse_grad=True)
    with pytest.raises(TypeError, match="means must be float32 or float64"):
        f(m.int(), None, q, sc, vm, ks, W, H)
    with pytest.raises(TypeError, match="viewmats"):
        f(m, None, q, sc, vm.float(), ks, W, H)
    with pytest.raises(ValueError, match="quats must be non-zero"):
        nerfkern.quat_scale_to_covar_preci(torch.zeros(2, 4), torch.ones(2, 3))
    with pytest.raises(ValueError, match="scales must be positive"):
        nerfkern.quat_scale_to_covar_preci(torch.ones(2, 4), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="scales must be non-negative"):
        nerfkern.quat_scale_to_covar_preci(torch.ones(2, 4), -torch.ones(2, 3), compute_preci=False)
    with pytest.raises(ValueError, match="scales must have shape"):
        nerfkern.quat_scale_to_covar_preci(torch.ones(2, 4), torch.ones(3, 3))
    with pytest.raises(ValueError, match="quats must have shape"):
        nerfkern.quat_scale_to_covar_preci(torch.ones(2, 3), torch.ones(2, 3))
    with pytest.raises(TypeError, match="triu"):
        nerfkern.quat_scale_to_covar_preci(torch.ones(2, 4), torch.ones(2, 3), triu=1)


# --------------------------------------------------------------------------- spherical_harmonics


@pytest.mark.parametrize("sh_degree", [0, 1, 2, 3, 4])
@pytest.mark.parametrize("batch_dims", [(), (2,), (1, 2)])
def test_gsplat_sh(sh_degree, batch_dims):
    g = torch.Generator().manual_seed(42)
    n = 200
    coeffs = torch.randn(n, 25, 3, generator=g, dtype=F64).expand(batch_dims + (n, 25, 3)).clone().requires_grad_()
    dirs = torch.randn(n, 3, generator=g, dtype=F64).expand(batch_dims + (n, 3)).clone().requires_grad_()
    colors = nerfkern.spherical_harmonics(sh_degree, dirs, coeffs)
    _colors = reference.spherical_harmonics(sh_degree, dirs, coeffs)
    tol = None  # the kernel and the twin share gsplat's literals: float64 agrees to rounding
    assert_close(colors, _colors, F64, tol=tol)
    v = torch.randn(colors.shape, generator=g, dtype=F64)
    got = torch.autograd.grad((colors * v).sum(), (coeffs, dirs), allow_unused=True)
    want = torch.autograd.grad((_colors * v).sum(), (coeffs, dirs), allow_unused=True)
    assert_close(got[0], want[0], F64, tol=tol)
    if sh_degree > 0:
        assert_close(got[1], want[1], F64, tol=tol)


def test_sh_golden_and_f32():
    """Y_0 = 1/(2 sqrt(pi)); along +z with |d| = 2 (normalised): Y_2 = sqrt(3)/(2 sqrt(pi)), Y_6 = sqrt(5)/(2 sqrt(pi))."""
    coeffs = torch.zeros(1, 16, 3, dtype=F64)
    coeffs[0, 0, 0], coeffs[0, 2, 1], coeffs[0, 6, 2] = 1.0, 1.0, 1.0
    got = nerfkern.spherical_harmonics(2, torch.tensor([[0.0, 0.0, 2.0]], dtype=F64), coeffs)[0]
    want = torch.tensor([1.0, math.sqrt(3), math.sqrt(5)], dtype=F64) / (2 * math.sqrt(math.pi))
    assert_close(got, want, F64)
    g = torch.Generator().manual_seed(1)
    d, c = torch.randn(500, 3, generator=g, dtype=F64), torch.randn(500, 25, 3, generator=g, dtype=F64)
    for deg in (3, 4):
        assert_close(nerfkern.spherical_harmonics(deg, d.float(), c.float()).double(),
                     reference.spherical_harmonics(deg, d.float().double(), c.float().double()), torch.float32)
    # the degree-4 band alone, against the closed form of Y_20 = 3/16 sqrt(1/pi) (35 z^4 - 30 z^2 + 3) on +z
    c4 = torch.zeros(1, 25, 3, dtype=F64)
    c4[0, 20] = 1.0
    assert_close(nerfkern.spherical_harmonics(4, torch.tensor([[0.0, 0.0, 1.0]], dtype=F64), c4)[0],
                 torch.full((3,), 3 / 16 * math.sqrt(1 / math.pi) * 8, dtype=F64), F64,
                 tol=Tolerance(rtol=1e-14, atol=1e-14))


def test_sh_masks_and_gradcheck():
    g = torch.Generator().manual_seed(2)
    d = torch.randn(7, 3, generator=g, dtype=F64)
    d[2] = 0.0  # masked out: may be zero
    c = torch.randn(7, 9, 3, generator=g, dtype=F64)
    masks = torch.tensor([True, True, False, True, False, True, True])
    out = nerfkern.spherical_harmonics(2, d, c, masks)
    assert (out[~masks] == 0).all() and torch.isfinite(out).all()
    assert_close(out, reference.spherical_harmonics(2, d, c, masks), F64, tol=Tolerance(rtol=1e-13, atol=1e-13))
    dd, cc = d.clone().requires_grad_(), c.clone().requires_grad_()
    gd, gc = torch.autograd.grad(nerfkern.spherical_harmonics(2, dd, cc, masks).sum(), (dd, cc))
    assert (gd[~masks] == 0).all() and (gc[~masks] == 0).all() and torch.isfinite(gd).all()
    for deg in range(5):
        dd = torch.randn(5, 3, generator=g, dtype=F64).requires_grad_()
        cc = torch.randn(5, 26, 3, generator=g, dtype=F64).requires_grad_()
        assert torch.autograd.gradcheck(lambda a, b: nerfkern.spherical_harmonics(deg, a, b), (dd, cc))


#: float32 gradient in dirs against the float64 twin of the same inputs, each row divided by its
#: largest component: projecting out the radial part, ``v - (v . u) u``, cancels. Measured worst
#: over 240 random cases of degrees 1-4 (64 points, |dirs| 1e-3 to 50): 2.2e-5 for the kernel,
#: 2.3e-5 for the twin itself in float32. Colours and coefficient gradients meet the float32
#: default of the tolerance table (measured worst 1.1e-6).
SH_DIRS_F32 = Tolerance(rtol=5e-5, atol=5e-5)


@given(seed=st.integers(0, 2**16), n=st.integers(0, 12), degree=st.integers(0, 4), extra=st.integers(0, 3),
       scale=st.sampled_from([1e-3, 1.0, 50.0]), masked=st.booleans(), batch=st.sampled_from([(), (2,)]))
@settings(max_examples=40, deadline=None)
def test_sh_properties(seed, n, degree, extra, scale, masked, batch):
    """Against the twin in float64 (to rounding) and float32 (SH_F32), forward and random-cotangent
    VJP; coefficients above the degree get gradient exactly 0, masked points colour and gradients
    exactly 0; the colour does not change with |dirs| and its gradient in dirs is orthogonal to dirs."""
    g = torch.Generator().manual_seed(seed)
    k = (degree + 1) ** 2 + extra
    d = torch.randn(batch + (n, 3), generator=g, dtype=F64) * scale
    c = torch.randn(batch + (n, k, 3), generator=g, dtype=F64)
    m = torch.rand(batch + (n,), generator=g) < 0.7 if masked else None
    if masked and n:
        d[..., 0, :] = torch.where(m[..., 0, None], d[..., 0, :], torch.zeros_like(d[..., 0, :]))
    for dt in (F64, torch.float32):
        (got_d, got_c), (want_d, want_c) = _vjp_pair(
            lambda a, b: nerfkern.spherical_harmonics(degree, a, b, m), lambda a, b: reference.spherical_harmonics(
                degree, a, b, m), (d, c), dt, seed)
        out = nerfkern.spherical_harmonics(degree, d.to(dt), c.to(dt), m)
        assert_close(out.double(), reference.spherical_harmonics(degree, d.to(dt).double(), c.to(dt).double(), m), dt)
        assert_close(got_c.double(), want_c, dt, name="grad coeffs")
        row = want_d.abs().amax(-1, keepdim=True).clamp_min(1e-300)
        assert_close(got_d.double() / row, want_d / row, dt, tol=None if dt == F64 else SH_DIRS_F32, name="grad dirs")
        assert (got_c[..., (degree + 1) ** 2:, :] == 0).all()
        if m is not None:
            assert (out[~m] == 0).all() and (got_c[~m] == 0).all() and (got_d[~m] == 0).all()
    out64 = nerfkern.spherical_harmonics(degree, d, c, m)
    assert_close(nerfkern.spherical_harmonics(degree, d * 3.0, c, m), out64, F64)
    dd = d.clone().requires_grad_()
    gd, = torch.autograd.grad(nerfkern.spherical_harmonics(degree, dd, c, m).sum(), dd) if n else (torch.zeros_like(d),)
    radial = (gd * d).sum(-1) / d.norm(dim=-1).clamp_min(1e-300)
    assert radial.abs().max().item() <= 1e-12 * (1 + gd.abs().max().item()) if n else True


def _vjp_pair(op, twin, inputs, dtype, seed):
    gen = torch.Generator().manual_seed(seed + 1)
    xs = [x.detach().to(dtype).requires_grad_() for x in inputs]
    out = op(*xs)
    cot = torch.randn(out.shape, generator=gen, dtype=F64)
    got = torch.autograd.grad(out, xs, cot.to(dtype))
    xr = [x.detach().double().requires_grad_() for x in xs]
    want = torch.autograd.grad(twin(*xr), xr, cot, allow_unused=True)  # degree 0: dirs unused
    return got, [torch.zeros_like(x) if w is None else w for x, w in zip(xr, want)]


def test_sh_layouts_and_partial_grads():
    """Non-contiguous inputs, only coeffs differentiable, masked gradcheck, float32 golden."""
    g = torch.Generator().manual_seed(3)
    d = torch.randn(6, 2, 3, generator=g, dtype=F64)[:, 0]  # strided
    c = torch.randn(6, 32, 3, generator=g, dtype=F64)[:, ::2]  # K = 16, strided
    assert not d.is_contiguous() and not c.is_contiguous()
    assert_close(nerfkern.spherical_harmonics(3, d, c), reference.spherical_harmonics(3, d, c), F64)
    cc = c.clone().requires_grad_()
    gc, = torch.autograd.grad(nerfkern.spherical_harmonics(3, d, cc).sum(), cc)
    cr = c.clone().requires_grad_()
    assert_close(gc, torch.autograd.grad(reference.spherical_harmonics(3, d, cr).sum(), cr)[0], F64)
    m = torch.tensor([True, False, True, True, False, True])
    # masked points with only coeffs differentiable: no directions' gradient is written at all
    gc, = torch.autograd.grad(nerfkern.spherical_harmonics(3, d, cc, m).sum(), cc)
    assert_close(gc, torch.autograd.grad(reference.spherical_harmonics(3, d, cr, m).sum(), cr)[0], F64)
    for deg in (1, 4):
        dd = torch.randn(6, 3, generator=g, dtype=F64).requires_grad_()
        c2 = torch.randn(6, 25, 3, generator=g, dtype=F64).requires_grad_()
        assert torch.autograd.gradcheck(lambda a, b: nerfkern.spherical_harmonics(deg, a, b, m), (dd, c2))
    # float32 of a hand case: Y_3 = -sqrt(3)/(2 sqrt(pi)) x on +x
    c1 = torch.zeros(1, 4, 3)
    c1[0, 3] = 1.0
    assert_close(nerfkern.spherical_harmonics(1, torch.tensor([[5.0, 0.0, 0.0]]), c1)[0],
                 torch.full((3,), -math.sqrt(3) / (2 * math.sqrt(math.pi))), torch.float32)
    assert nerfkern.spherical_harmonics(2, torch.zeros(0, 3), torch.zeros(0, 9, 3)).shape == (0, 3)


def test_sh_validation():
    d, c = torch.randn(4, 3), torch.randn(4, 16, 3)
    with pytest.raises(ValueError, match="degrees_to_use"):
        nerfkern.spherical_harmonics(5, d, torch.randn(4, 36, 3))
    with pytest.raises(ValueError, match="K >= 25"):
        nerfkern.spherical_harmonics(4, d, c)
    with pytest.raises(ValueError, match="degrees_to_use"):
        nerfkern.spherical_harmonics(-1, d, c)
    with pytest.raises(ValueError, match="coeffs must have shape"):
        nerfkern.spherical_harmonics(3, d, c[:, :9])
    with pytest.raises(ValueError, match="coeffs must have shape"):
        nerfkern.spherical_harmonics(1, d, c[:3])
    with pytest.raises(ValueError, match="dirs must have shape"):
        nerfkern.spherical_harmonics(1, d[:, :2], c)
    with pytest.raises(ValueError, match="masks must have shape"):
        nerfkern.spherical_harmonics(1, d, c, torch.ones(3, dtype=torch.bool))
    with pytest.raises(TypeError, match="masks"):
        nerfkern.spherical_harmonics(1, d, c, torch.ones(4))
    with pytest.raises(ValueError, match="dirs must be non-zero"):
        nerfkern.spherical_harmonics(1, torch.zeros(4, 3), c)
    with pytest.raises(TypeError, match="mixed dtypes"):
        nerfkern.spherical_harmonics(1, d.double(), c)
    with pytest.raises(TypeError, match="degrees_to_use"):
        nerfkern.spherical_harmonics(1.0, d, c)


def test_compile_fullgraph_matches_eager():
    s = _scene(30, c=2, seed=17)
    m = s["means"].clone().requires_grad_()

    def f(m):
        r = nerfkern.fully_fused_projection(m, None, s["quats"], s["scales"], s["viewmats"], s["Ks"], W, H,
                                            calc_compensations=True)
        cov, pre = nerfkern.quat_scale_to_covar_preci(s["quats"], s["scales"])
        return r[1].sum() + r[3].square().sum() + r[4].sum() + cov.sum() + pre.sum()

    torch._dynamo.reset()
    got = torch.compile(f, fullgraph=True)(m)
    (g_got,) = torch.autograd.grad(got, m)
    want = f(m)
    (g_want,) = torch.autograd.grad(want, m)
    assert torch.allclose(got, want, rtol=1e-12) and torch.allclose(g_got, g_want, rtol=1e-12, atol=1e-14)


def test_docstring_examples_run():
    import doctest

    import nerfkern.splat_projection as mod

    result = doctest.testmod(mod, extraglobs={"torch": torch})
    assert result.failed == 0 and result.attempted >= 6

