"""ray_aabb_intersect and traverse_grids: nerfacc's march transcribed per ray (tests/oracle_grid.py)
verifies the vectorised twin, which verifies the kernels (bitwise on the CPU, float32 and
float64); definitional properties (voxel crossings, occupancy of every sample, coverage of
every occupied stretch); nerfacc 0.5.3's own tests/test_grid.py ported; test mode
(steps limit, over-allocation, masks, resuming); thread-count independence; bad and
malformed input."""

import doctest
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import nerfkern
import nerfkern.grid
import nerfkern.reference as reference
import nerfkern.reference.grid
from nerfkern import _launch, set_value_checks
from nerfkern.data_specs import RayIntervals, RaySamples

import oracle_grid as O

BASE = torch.tensor([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0], dtype=torch.float64)


def _levels(m, dtype=torch.float64, device="cpu"):
    return torch.stack([O.enlarge_aabb(BASE, 2**i) for i in range(m)]).to(dtype=dtype, device=device)


def _rays(n, seed, dtype=torch.float64, device="cpu", spread=1.5, kind="random"):
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=g, dtype=torch.float64) * spread
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    if kind == "axis":  # axis-parallel: one or two zero components (either sign of zero)
        for r in range(n):
            keep = r % 3
            for k in range(3):
                if k != keep and (r // 3) % 2 == 0 or k == (keep + 1) % 3:
                    d[r, k] = 0.0 if r % 2 else -0.0
    elif kind == "inside":
        o = o.clamp(-0.9, 0.9)
    elif kind == "aimed":  # at a point of the base box
        d = torch.rand(n, 3, generator=g, dtype=torch.float64) * 1.6 - 0.8 - o
    d = d / d.norm(dim=-1, keepdim=True)
    return o.to(dtype=dtype, device=device), d.to(dtype=dtype, device=device)


def _grid(m, res, seed, p=0.5, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(m, res, res, res, generator=g) < p).to(device)


def _fields(out):
    iv, s, term = out
    return [iv.vals, iv.packed_info, iv.ray_indices, iv.is_left, iv.is_right, s.vals, s.packed_info, s.ray_indices,
            s.is_valid, term]


def _assert_equal_outputs(a, b):
    names = ["intervals.vals", "intervals.packed_info", "intervals.ray_indices", "is_left", "is_right",
             "samples.vals", "samples.packed_info", "samples.ray_indices", "is_valid", "termination_planes"]
    for name, x, y in zip(names, _fields(a), _fields(b)):
        assert x.shape == y.shape and x.dtype == y.dtype, (name, x.shape, y.shape)
        assert _same(x.cpu(), y.cpu()), name


def _same(x, y):
    """Bitwise equal values (NaN equal to NaN)."""
    if x.is_floating_point():
        return torch.equal(torch.isnan(x), torch.isnan(y)) and torch.equal(x.nan_to_num(0.0), y.nan_to_num(0.0))
    return torch.equal(x, y)


def _ray_edges(iv, r):
    s, c = iv.packed_info[r].tolist()
    return iv.vals[s:s + c], iv.is_left[s:s + c], iv.is_right[s:s + c]


def _intervals(iv, r):
    v, left, right = _ray_edges(iv, r)
    return v[left], v[right]


# ------------------------------------------------------------------ ray_aabb_intersect


def _nerfacc_torch_ray_aabb(rays_o, rays_d, aabbs):
    """nerfacc's pure-torch ``_ray_aabb_intersect`` (defaults), verbatim."""
    aabb_min, aabb_max = aabbs[:, :3], aabbs[:, 3:]
    t1 = (aabb_min[None, :, :] - rays_o[:, None, :]) / rays_d[:, None, :]
    t2 = (aabb_max[None, :, :] - rays_o[:, None, :]) / rays_d[:, None, :]
    t_mins = torch.max(torch.min(t1, t2), dim=-1)[0]
    t_maxs = torch.min(torch.max(t1, t2), dim=-1)[0]
    hits = (t_maxs > t_mins) & (t_maxs > 0)
    return torch.where(hits, t_mins, float("inf")), torch.where(hits, t_maxs, float("inf")), hits


def test_nerfacc_ray_aabb_intersect(device):
    """nerfacc 0.5.3 tests/test_grid.py::test_ray_aabb_intersect, on this device."""
    torch.manual_seed(42)
    n_rays, n_aabbs = 1000, 100
    rays_o = torch.rand((n_rays, 3), device=device)
    rays_d = torch.randn((n_rays, 3), device=device)
    rays_d = rays_d / rays_d.norm(dim=-1, keepdim=True)
    aabb_min = torch.rand((n_aabbs, 3), device=device)
    aabb_max = aabb_min + torch.rand_like(aabb_min)
    aabbs = torch.cat([aabb_min, aabb_max], dim=-1)
    tmins, tmaxs, hits = nerfkern.ray_aabb_intersect(rays_o, rays_d, aabbs)
    _tmins, _tmaxs, _hits = _nerfacc_torch_ray_aabb(rays_o, rays_d, aabbs)
    assert torch.allclose(tmins, _tmins), (tmins - _tmins).abs().max()
    assert torch.allclose(tmaxs, _tmaxs), (tmaxs - _tmaxs).abs().max()
    assert (hits == _hits).all(), (hits == _hits).float().mean()
    tmids = torch.clamp((tmins + tmaxs) / 2, min=0.0)
    points = tmids[:, :, None] * rays_d[:, None, :] + rays_o[:, None, :]
    _hits = ((points >= aabb_min[None, ...]) & (points <= aabb_max[None, ...])).all(dim=-1)
    assert torch.equal(hits, _hits)


def _special_rays(dtype):
    """Axis-parallel rays (+0.0 and -0.0 components), origins on slab planes, inside, behind, grazing."""
    o = torch.tensor([[-2.0, 0.5, 0.5], [0.0, 0.5, 0.5], [0.5, 0.0, 0.5], [0.5, 0.5, 0.5], [2.0, 0.5, 0.5],
                      [-2.0, 1.0, 0.5], [-2.0, 1.5, 0.5], [0.5, -1.0, 0.25], [0.25, 0.75, 3.0], [-1.0, -1.0, -1.0],
                      [0.5, 0.5, 0.5], [3.0, 3.0, 3.0]], dtype=dtype)
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [-1.0, -0.0, 0.0], [1.0, 0.0, -0.0],
                      [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-0.0, 0.0, -1.0], [1.0, 1.0, 1.0],
                      [0.0, 0.0, 1.0], [-1.0, -1.0, -1.0]], dtype=dtype)
    return o, d / d.norm(dim=-1, keepdim=True)


@pytest.mark.parametrize("near, far, miss", [(-math.inf, math.inf, math.inf), (0.0, 2.5, -1.0), (1.2, 1.1, 7.0)])
def test_ray_aabb_intersect_equals_oracle_and_twin_bitwise(dtype, near, far, miss):
    o, d = _rays(300, 1, dtype)
    so, sd = _special_rays(dtype)
    o, d = torch.cat([o, so]), torch.cat([d, sd])
    g = torch.Generator().manual_seed(2)
    lo = torch.rand(5, 3, generator=g, dtype=torch.float64) - 1.0
    random_boxes = torch.cat([lo, lo + torch.rand(5, 3, generator=g, dtype=torch.float64) + 0.1], 1)
    aabbs = torch.cat([torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0]], dtype=torch.float64), _levels(3),
                       random_boxes]).to(dtype)
    got = nerfkern.ray_aabb_intersect(o, d, aabbs, near, far, miss)
    twin = reference.ray_aabb_intersect(o, d, aabbs, near, far, miss)
    t_mins, t_maxs, hits = O.intersect(o, d, aabbs, near, far, miss)
    want = (torch.tensor(t_mins, dtype=dtype), torch.tensor(t_maxs, dtype=dtype), torch.tensor(hits))
    for x, y, z in zip(got, twin, want):
        assert x.dtype == y.dtype == z.dtype and x.shape == (o.shape[0], aabbs.shape[0])
        assert torch.equal(x, y) and torch.equal(x, z)


def test_ray_aabb_intersect_golden():
    box = torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0]], dtype=torch.float64)
    o, d = _special_rays(torch.float64)
    t0, t1, hit = nerfkern.ray_aabb_intersect(o, d, box)
    s3 = math.sqrt(3.0)
    want = [  # (hit, t_min, t_max): hand-computed
        (True, 2.0, 3.0),        # from the left, axis-parallel
        (True, -math.inf, 0.5),  # origin on the x = 0 face, moving along y: the face counts; 0 * inf = NaN on
                                 # nerfacc's first axis leaves t_min NaN, which fmax(t_min, near) replaces
        (True, -0.5, 0.5),       # origin on the y = 0 face, moving along x
        (True, -0.5, 0.5),       # inside, moving -x with -0.0 components
        (False, math.inf, math.inf),  # box behind the ray
        (True, 2.0, 3.0),        # grazing the y = 1 face: touching counts
        (False, math.inf, math.inf),  # passing above
        (True, 1.0, 2.0),        # along +y from y = -1
        (True, 2.0, 3.0),        # along -z with -0.0 and +0.0 components
        (True, s3, 2 * s3),      # along the diagonal into the corner (0, 0, 0)
        (True, -0.5, 0.5),       # centre, along z
        (True, 2 * s3, 3 * s3),  # from (3, 3, 3) back along the diagonal
    ]
    for r, (h, a, b) in enumerate(want):
        assert bool(hit[r, 0]) == h, r
        assert math.isclose(t0[r, 0].item(), a, rel_tol=1e-15, abs_tol=1e-15), (r, t0[r, 0].item(), a)
        assert math.isclose(t1[r, 0].item(), b, rel_tol=1e-15, abs_tol=1e-15), (r, t1[r, 0].item(), b)
    # near/far clamp hits only; misses keep miss_value
    t0, t1, hit = nerfkern.ray_aabb_intersect(o[:1], d[:1], box, near_plane=2.5, far_plane=2.75, miss_value=-3.0)
    assert (t0.item(), t1.item(), hit.item()) == (2.5, 2.75, True)
    t0, t1, hit = nerfkern.ray_aabb_intersect(o[4:5], d[4:5], box, miss_value=-3.0)
    assert (t0.item(), t1.item(), hit.item()) == (-3.0, -3.0, False)
    empty = nerfkern.ray_aabb_intersect(o, d, box[:0])
    assert [x.shape for x in empty] == [(12, 0)] * 3
    assert [x.shape for x in nerfkern.ray_aabb_intersect(o[:0], d[:0], box)] == [(0, 1)] * 3


# ------------------------------------------------------------------------ traverse_grids

CONFIGS = [  # (levels, res, step_size, cone_angle, ray kind, near/far)
    (1, 8, 0.05, 0.0, "random", None),
    (3, 8, 0.05, 0.0, "random", None),
    (2, 6, 0.0, 0.0, "random", None),
    (2, 6, -1.0, 0.0, "axis", None),
    (2, 8, 0.02, 0.1, "random", None),
    (2, 8, 0.03, 0.0, "axis", None),
    (1, 5, 0.0, 0.0, "axis", None),
    (2, 8, 0.05, 0.0, "inside", "planes"),
    (3, 4, 0.0, 0.0, "inside", "planes"),
    (1, 7, 0.04, 0.2, "inside", "planes"),
]


def _config_inputs(config, seed, dtype, device="cpu", n=48):
    m, res, step, cone, kind, planes = config
    o, d = _rays(n, seed, dtype, device, kind=kind)
    b = _grid(m, res, seed + 100, device=device)
    kw = dict(step_size=step, cone_angle=cone)
    if planes:
        g = torch.Generator().manual_seed(seed + 200)
        near = torch.rand(n, generator=g, dtype=torch.float64) * 2 - 0.5
        kw.update(near_planes=near.to(dtype=dtype, device=device),
                  far_planes=(near + torch.rand(n, generator=g, dtype=torch.float64) * 3).to(dtype=dtype,
                                                                                            device=device))
    return o, d, b, _levels(m, dtype, device), kw


@pytest.mark.parametrize("config", CONFIGS, ids=[f"m{c[0]}-r{c[1]}-s{c[2]}-c{c[3]}-{c[4]}-{c[5]}" for c in CONFIGS])
def test_twin_and_kernel_equal_nerfaccs_march(config, dtype):
    """The literal transcription of nerfacc's CUDA march (numpy scalars of the same float
    type) gives the same edges, flags, samples and termination planes as the twin and the
    kernel, bitwise, once its zero-length intervals are dropped."""
    o, d, b, a, kw = _config_inputs(config, 3, dtype)
    got = nerfkern.traverse_grids(o, d, b, a, **kw)
    twin = reference.traverse_grids(o, d, b, a, **kw)
    _assert_equal_outputs(got, twin)
    iv, samples, term = got
    res = O.march_all(o, d, b, a, kw.get("near_planes"), kw.get("far_planes"), kw["step_size"], kw["cone_angle"])
    total = 0
    for r, (edges, mids, t_end) in enumerate(res):
        edges = O.without_zero_length(edges)
        v, left, right = _ray_edges(iv, r)
        assert v.tolist() == [float(e[0]) for e in edges], r
        assert left.tolist() == [e[1] for e in edges] and right.tolist() == [e[2] for e in edges], r
        s, c = samples.packed_info[r].tolist()
        kept = [float(x) for (t0, t1), x in zip(O.intervals_of(O.march(*_one(o, d, b, a, kw, r))[0]), mids)
                if t1 > t0]
        assert samples.vals[s:s + c].tolist() == kept, r
        assert term[r].item() == float(t_end), r
        total += len(edges)
    assert total > 0


def _one(o, d, b, a, kw, r):
    T = np.float32 if o.dtype == torch.float32 else np.float64
    near = 0.0 if "near_planes" not in kw else kw["near_planes"][r].item()
    far = math.inf if "far_planes" not in kw else kw["far_planes"][r].item()
    return ([T(v) for v in o[r].tolist()], [T(v) for v in d[r].tolist()], b.numpy(),
            [[T(v) for v in row] for row in a.tolist()], near, far, kw["step_size"], kw["cone_angle"], -1, T)


def test_zero_length_intervals_are_dropped():
    """A ray through voxel corners (equal crossing times on two axes) makes nerfacc emit
    zero-length intervals with step_size <= 0; nerfkern emits only the positive ones, with
    the same values and edge sharing."""
    o = torch.tensor([[-2.0, -2.0, 0.1]], dtype=torch.float64)
    d = torch.tensor([[1.0, 1.0, 0.0]], dtype=torch.float64) / math.sqrt(2.0)
    b = torch.ones(1, 4, 4, 4, dtype=torch.bool)
    a = _levels(1)
    (edges, _, _), = O.march_all(o, d, b, a, step_size=0.0)
    zero = [(t0, t1) for t0, t1 in O.intervals_of(edges) if not t1 > t0]
    assert len(zero) >= 3  # nerfacc's march has them here
    iv, samples, _ = nerfkern.traverse_grids(o, d, b, a, step_size=0.0)
    t0, t1 = _intervals(iv, 0)
    assert bool((t1 > t0).all()) and t0.shape[0] == 4  # the four diagonal voxels
    assert iv.vals.tolist() == [float(e[0]) for e in O.without_zero_length(edges)]
    assert samples.vals.shape == (4,)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**16), m=st.integers(1, 3), res=st.integers(1, 9), step=st.sampled_from([0.0, 0.03, 0.1]),
       cone=st.sampled_from([0.0, 0.05]), p=st.sampled_from([0.0, 0.3, 0.8, 1.0]), f32=st.booleans())
def test_kernel_equals_twin_property(seed, m, res, step, cone, p, f32):
    dtype = torch.float32 if f32 else torch.float64
    o, d = _rays(12, seed, dtype, kind=["random", "axis", "inside"][seed % 3])
    b = _grid(m, res, seed, p)
    a = _levels(m, dtype)
    g = torch.Generator().manual_seed(seed)
    near = (torch.rand(12, generator=g) - 0.3).to(dtype)
    kw = dict(step_size=step, cone_angle=cone, near_planes=near, far_planes=near + 4 * torch.rand(12, generator=g)
              .to(dtype))
    _assert_equal_outputs(nerfkern.traverse_grids(o, d, b, a, **kw), reference.traverse_grids(o, d, b, a, **kw))


def test_float32_against_float64():
    """float32 marches as nerfacc's float32 code does (bitwise equal to the float32 twin and
    oracle, above). Against the float64 march of the same float32 inputs, the sample
    structure is the same for >= 99% of rays (99.6% measured: a sample can land on the other
    side of a voxel exit), and there every edge differs by at most
    ``2 * 2**-23 * (n_edges max(1, |t|) + 4 / min_k |d_k|)``: the rounding of the running
    ``t += dt`` (one ulp per step) plus that of a voxel-plane crossing (an ulp of the
    coordinate, 4 the largest coordinate here, over the direction component). Measured: at
    most 0.73 of the bound without its factor 2."""
    rays = same = 0
    for seed in range(6):
        for step, cone in ((0.05, 0.0), (0.0, 0.0), (0.02, 0.1), (0.01, 0.0)):
            o, d = _rays(64, seed, torch.float32)
            b, a = _grid(3, 16, seed), _levels(3, torch.float32)
            i32, s32, t32 = nerfkern.traverse_grids(o, d, b, a, step_size=step, cone_angle=cone)
            i64, s64, t64 = nerfkern.traverse_grids(o.double(), d.double(), b, a.double(), step_size=step,
                                                    cone_angle=cone)
            for r in range(64):
                rays += 1
                v32, l32, r32 = _ray_edges(i32, r)
                v64, l64, r64 = _ray_edges(i64, r)
                if v32.shape != v64.shape or not torch.equal(l32, l64) or not torch.equal(r32, r64):
                    continue
                same += 1
                if v32.numel():
                    d_min = d[r].abs()[d[r].abs() > 0].min().item()
                    bound = 2 * 2**-23 * (v32.numel() * v64.abs().clamp(min=1.0) + 4.0 / d_min)
                    assert bool(((v32.double() - v64).abs() <= bound).all()), (seed, step, r)
    assert same >= 0.99 * rays


def _crossings(o, d, t0, t1, lo, hi, res):
    """Definition of the voxels a ray passes through: the t of every voxel plane crossing in
    (t0, t1), sorted."""
    out = []
    for k in range(3):
        if d[k] == 0:
            continue
        for j in range(res + 1):
            t = (lo[k] + (hi[k] - lo[k]) * j / res - o[k]) / d[k]
            if t0 < t < t1:
                out.append(t)
    return sorted(out)


def test_one_interval_per_traversed_voxel():
    """step_size <= 0 on a full grid: the intervals tile [entry, exit] with one interval per
    voxel crossed, each ending 1e-6 (nerfacc's inset) before the analytic crossing of the
    voxel's exit plane (the box's, for the last)."""
    res = 6
    o, d = _rays(200, 5, torch.float64, kind="aimed")
    b = torch.ones(1, res, res, res, dtype=torch.bool)
    a = _levels(1)
    iv, samples, _ = nerfkern.traverse_grids(o, d, b, a, step_size=0.0)
    t_mins, t_maxs, hits = nerfkern.ray_aabb_intersect(o, d, a)
    checked = 0
    for r in range(200):
        t0, t1 = _intervals(iv, r)
        if not hits[r, 0] or t_maxs[r, 0] <= 0:
            assert t0.numel() == 0
            continue
        entry, exit_ = max(t_mins[r, 0].item(), 0.0), t_maxs[r, 0].item()
        cross = _crossings(o[r].tolist(), d[r].tolist(), entry, exit_, [-1.0] * 3, [1.0] * 3, res)
        gaps = np.diff([entry, *cross, exit_])
        if gaps.min() < 1e-5:  # a corner clipped over less than the inset: skip
            continue
        checked += 1
        assert t0.numel() == len(cross) + 1, r
        assert t0[0].item() == entry
        assert torch.equal(t0[1:], t1[:-1])  # contiguous, shared edges
        assert np.allclose(t1.numpy(), np.array([*cross, exit_]) - 1e-6, rtol=0, atol=1e-12)
        left = _ray_edges(iv, r)[1]
        assert int(left.sum()) == t0.numel() and _ray_edges(iv, r)[0].numel() == t0.numel() + 1
    assert checked > 100


def _occupied_at(x, b, a_base):
    occ, inside = O.query(x, b, a_base)
    return occ.bool(), inside


@pytest.mark.parametrize("m", [1, 3])
def test_every_sample_is_in_an_occupied_cell_and_no_occupied_stretch_is_skipped(m):
    """Soundness: every sample's midpoint lies in an occupied voxel of the finest level that
    contains it (nerfacc's ``_query``). Completeness: a dense march (1e-3 spacing) along each
    ray finds no point in an occupied voxel that no interval covers (step_size <= 0, away
    from voxel planes by more than the 1e-6 inset), and every such interval longer than two
    steps holds a sample of the stepped march."""
    res, step = 8, 0.02
    o, d = _rays(60, 7, torch.float64, kind="aimed")
    b, a = _grid(m, res, 8, p=0.3), _levels(m)
    for step_size in (step, 0.0):
        iv, samples, _ = nerfkern.traverse_grids(o, d, b, a, step_size=step_size)
        x = o[samples.ray_indices] + d[samples.ray_indices] * samples.vals[:, None]
        occ, inside = _occupied_at(x, b, BASE)
        assert samples.vals.numel() > 100 and bool(occ.all()) and bool(inside.all())
    exact, _, _ = nerfkern.traverse_grids(o, d, b, a, step_size=0.0)
    stepped, s_stepped, _ = nerfkern.traverse_grids(o, d, b, a, step_size=step)
    voxel = 2.0 / res
    for r in range(60):
        e0, e1 = _intervals(exact, r)
        t = torch.arange(0.0, 12.0, 1e-3, dtype=torch.float64)
        x = o[r] + d[r] * t[:, None]
        occ, inside = _occupied_at(x, b, BASE)
        # distance to the nearest voxel plane of the level holding each point
        level = torch.clamp(torch.frexp(((x - BASE[:3]) / 2 - 0.5).abs().max(-1).values.clamp(min=0.1))[1] + 1,
                            min=0)
        size = voxel * 2.0 ** level.double()
        frac = (x + 2.0 ** level.double()[:, None]) / size[:, None]
        off_plane = ((frac - frac.round()).abs() * size[:, None] > 1e-5).all(-1)
        covered = ((t[:, None] >= e0[None]) & (t[:, None] <= e1[None])).any(-1)
        assert not bool((occ & inside & off_plane & ~covered).any()), r
        s, c = s_stepped.packed_info[r].tolist()
        mids = s_stepped.vals[s:s + c]
        for lo, hi in zip(e0.tolist(), e1.tolist()):
            if hi - lo > 2 * step:
                assert bool(((mids > lo) & (mids < hi)).any()), (r, lo, hi)
        # and the stepped samples all lie inside the exact intervals
        assert bool(((mids[:, None] >= e0[None]) & (mids[:, None] <= e1[None])).any(-1).all())


def test_empty_and_full_grids_and_misses():
    o, d = _rays(40, 9, torch.float64)
    a = _levels(2)
    iv, s, term = nerfkern.traverse_grids(o, d, torch.zeros(2, 4, 4, 4, dtype=torch.bool), a, step_size=0.05)
    assert iv.vals.numel() == 0 and s.vals.numel() == 0 and bool((iv.packed_info == 0).all())
    assert term.shape == (40,) and bool(torch.isfinite(term).all())
    # rays that miss every box: no samples, termination at the near plane
    o_miss = torch.tensor([[5.0, 5.0, 5.0], [0.0, 9.0, 0.0]], dtype=torch.float64)
    d_miss = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
    iv, s, term = nerfkern.traverse_grids(o_miss, d_miss, torch.ones(2, 4, 4, 4, dtype=torch.bool), a,
                                          near_planes=torch.tensor([0.25, 1.5], dtype=torch.float64))
    assert s.vals.numel() == 0 and term.tolist() == [0.25, 1.5]
    # full grid, constant steps: one contiguous run of samples from the lattice near + k * step
    iv, s, term = nerfkern.traverse_grids(o, d, torch.ones(2, 4, 4, 4, dtype=torch.bool), a, step_size=0.05)
    t_mins, t_maxs, hits = nerfkern.ray_aabb_intersect(o, d, a)
    for r in range(40):
        t0, t1 = _intervals(iv, r)
        if t0.numel() == 0:  # missed, or crossed for less than a step (no midpoint inside)
            assert not bool((hits[r] & (t_maxs[r] - t_mins[r].clamp(min=0.0) > 0.05)).any())
            continue
        assert int(_ray_edges(iv, r)[1].sum()) == t0.numel() and _ray_edges(iv, r)[0].numel() == t0.numel() + 1
        k = t0 / 0.05
        assert torch.allclose(k, k.round(), atol=1e-9)
        assert bool((t1 - t0 - 0.05).abs().max() < 1e-12)
        entry = max(t_mins[r, 1].item(), 0.0)
        assert t0[0].item() + 0.025 >= entry - 1e-12 and t0[0].item() - 0.025 < entry


def test_packed_info_matches_ray_indices_and_intervals_are_sorted_and_disjoint():
    o, d = _rays(80, 10, torch.float32)
    for step, cone in ((0.03, 0.0), (0.0, 0.0), (0.01, 0.2)):
        iv, s, _ = nerfkern.traverse_grids(o, d, _grid(3, 8, 11), _levels(3, torch.float32), step_size=step,
                                           cone_angle=cone)
        for spec in (iv, s):
            counts = spec.packed_info[:, 1]
            assert torch.equal(spec.ray_indices, torch.repeat_interleave(torch.arange(80), counts))
            assert torch.equal(spec.packed_info[:, 0], torch.cumsum(counts, 0) - counts)
        assert bool(s.is_valid.all()) and torch.equal(iv.ray_indices[iv.is_left], s.ray_indices)
        t0, t1 = iv.vals[iv.is_left], iv.vals[iv.is_right]
        assert bool((t1 > t0).all())
        same_ray = s.ray_indices[1:] == s.ray_indices[:-1]
        assert bool((t0[1:][same_ray] >= t1[:-1][same_ray]).all())
        assert torch.equal(s.vals, (t1 + t0) * 0.5)
        if cone > 0:  # each step is clamp(t * cone_angle, step_size, 1e10)
            want = torch.clamp(t0.double() * cone, min=step)
            assert bool(((t1.double() - t0.double()) - want).abs().max() < 4 * 2**-23 * t1.double().abs().max())


def test_near_and_far_planes():
    """nerfacc's test_traverse_grids_with_near_far_planes, and the planes bound every edge
    (within half a step with steps, exactly without)."""
    rays_o = torch.tensor([[-1.0, 0.0, 0.0]])
    rays_d = torch.tensor([[1.0, 0.01, 0.01]])
    rays_d = rays_d / rays_d.norm(dim=-1, keepdim=True)
    binaries = torch.ones((1, 1, 1, 1), dtype=torch.bool)
    aabbs = torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0]])
    near_planes, far_planes, step_size = torch.tensor([1.2]), torch.tensor([1.5]), 0.05
    intervals, samples, _ = nerfkern.traverse_grids(rays_o=rays_o, rays_d=rays_d, binaries=binaries, aabbs=aabbs,
                                                    step_size=step_size, near_planes=near_planes,
                                                    far_planes=far_planes)
    assert intervals.vals.numel() > 0
    assert (intervals.vals >= (near_planes - step_size / 2)).all()
    assert (intervals.vals <= (far_planes + step_size / 2)).all()
    o, d = _rays(50, 12, torch.float64)
    near = torch.rand(50, dtype=torch.float64) * 2
    far = near + torch.rand(50, dtype=torch.float64)
    for step in (0.04, 0.0):
        iv, s, term = nerfkern.traverse_grids(o, d, _grid(2, 8, 13), _levels(2), near_planes=near, far_planes=far,
                                              step_size=step)
        slack = step / 2
        assert bool((iv.vals >= near[iv.ray_indices] - slack).all()) and bool(
            (iv.vals <= far[iv.ray_indices] + slack).all())
        assert bool((term >= near - slack).all())


def test_nerfacc_traverse_grids():
    """nerfacc 0.5.3 tests/test_grid.py::test_traverse_grids: every sample is occupied."""
    torch.manual_seed(42)
    n_rays, n_aabbs = 10, 4
    rays_o = torch.randn((n_rays, 3))
    rays_d = torch.randn((n_rays, 3))
    rays_d = rays_d / rays_d.norm(dim=-1, keepdim=True)
    base_aabb = torch.tensor([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0])
    aabbs = torch.stack([O.enlarge_aabb(base_aabb, 2**i) for i in range(n_aabbs)])
    binaries = torch.rand((n_aabbs, 32, 32, 32)) > 0.5
    intervals, samples, _ = nerfkern.traverse_grids(rays_o, rays_d, binaries, aabbs)
    ray_indices = samples.ray_indices
    t_starts = intervals.vals[intervals.is_left]
    t_ends = intervals.vals[intervals.is_right]
    positions = rays_o[ray_indices] + rays_d[ray_indices] * (t_starts + t_ends)[:, None] / 2.0
    occs, selector = O.query(positions, binaries, base_aabb)
    assert t_starts.numel() > 1000
    assert occs.all(), occs.float().mean()
    assert selector.all(), selector.float().mean()


def test_nerfacc_traverse_grids_test_mode():
    """nerfacc 0.5.3 tests/test_grid.py::test_traverse_grids_test_mode: marching 4000 steps at
    a time with over-allocation, resuming from the termination planes, accumulates what one
    march gives."""
    torch.manual_seed(42)
    n_rays, n_aabbs = 10, 4
    rays_o = torch.randn((n_rays, 3))
    rays_d = torch.randn((n_rays, 3))
    rays_d = rays_d / rays_d.norm(dim=-1, keepdim=True)
    aabbs = torch.stack([O.enlarge_aabb(BASE.float(), 2**i) for i in range(n_aabbs)])
    binaries = torch.rand((n_aabbs, 32, 32, 32)) > 0.5
    intervals, samples, _ = nerfkern.traverse_grids(rays_o, rays_d, binaries, aabbs)
    ray_indices = samples.ray_indices
    t_starts = intervals.vals[intervals.is_left]
    t_ends = intervals.vals[intervals.is_right]
    accum_t_starts = nerfkern.accumulate_along_rays(t_starts, None, ray_indices, n_rays)
    accum_t_ends = nerfkern.accumulate_along_rays(t_ends, None, ray_indices, n_rays)
    _accum_t_starts, _accum_t_ends = 0.0, 0.0
    _terminate_planes = None
    _rays_mask = None
    for _ in range(2):
        _intervals, _samples, _terminate_planes = nerfkern.traverse_grids(
            rays_o, rays_d, binaries, aabbs, near_planes=_terminate_planes, traverse_steps_limit=4000,
            over_allocate=True, rays_mask=_rays_mask)
        _rays_mask = _samples.packed_info[:, 1] == 4000
        _ray_indices = _samples.ray_indices[_samples.is_valid]
        _t_starts = _intervals.vals[_intervals.is_left]
        _t_ends = _intervals.vals[_intervals.is_right]
        _accum_t_starts += nerfkern.accumulate_along_rays(_t_starts, None, _ray_indices, n_rays)
        _accum_t_ends += nerfkern.accumulate_along_rays(_t_ends, None, _ray_indices, n_rays)
    assert (~_rays_mask).all()
    assert bool((samples.packed_info[:, 1] > 4000).any())  # the limit did cut some rays
    assert torch.allclose(_accum_t_starts, accum_t_starts, atol=1e-1)
    assert torch.allclose(accum_t_ends, _accum_t_ends, atol=1e-1)


def test_steps_limit_over_allocate_and_mask():
    o, d = _rays(30, 14, torch.float64)
    b, a = _grid(2, 8, 15), _levels(2)
    full = nerfkern.traverse_grids(o, d, b, a, step_size=0.02)
    limited = nerfkern.traverse_grids(o, d, b, a, step_size=0.02, traverse_steps_limit=7)
    _assert_equal_outputs(limited, reference.traverse_grids(o, d, b, a, step_size=0.02, traverse_steps_limit=7))
    counts, full_counts = limited[1].packed_info[:, 1], full[1].packed_info[:, 1]
    assert torch.equal(counts, full_counts.clamp(max=7)) and bool((full_counts > 7).any())
    for r in range(30):  # the limited march is the full march's first samples
        s, c = limited[1].packed_info[r].tolist()
        fs = full[1].packed_info[r, 0].item()
        assert torch.equal(limited[1].vals[s:s + c], full[1].vals[fs:fs + c])
        if c == 7:
            assert limited[2][r].item() == _intervals(full[0], r)[1][6].item()  # stops after its 7th sample
    mask = torch.arange(30) % 4 != 1
    over = nerfkern.traverse_grids(o, d, b, a, step_size=0.02, traverse_steps_limit=7, over_allocate=True,
                                   rays_mask=mask)
    _assert_equal_outputs(over, reference.traverse_grids(o, d, b, a, step_size=0.02, traverse_steps_limit=7,
                                                         over_allocate=True, rays_mask=mask))
    iv, s, term = over
    n_active = int(mask.sum())
    assert s.vals.shape == (7 * n_active,) and iv.vals.shape == (14 * n_active,)
    masked = nerfkern.traverse_grids(o, d, b, a, step_size=0.02, traverse_steps_limit=7, rays_mask=mask)
    # the valid entries, compacted, are the two-pass result; packed_info describes them
    assert torch.equal(s.vals[s.is_valid], masked[1].vals) and torch.equal(s.packed_info, masked[1].packed_info)
    assert torch.equal(s.ray_indices[s.is_valid], masked[1].ray_indices)
    used = iv.is_left | iv.is_right
    assert torch.equal(iv.vals[used], masked[0].vals) and torch.equal(iv.packed_info, masked[0].packed_info)
    assert bool((s.vals[~s.is_valid] == 0).all()) and bool((s.ray_indices[~s.is_valid] == 0).all())
    assert torch.equal(term, masked[2])
    assert bool((masked[1].packed_info[~mask, 1] == 0).all()) and bool((term[~mask] == 0).all())
    assert torch.equal(masked[1].packed_info[mask, 1], counts[mask])


def test_steps_limit_zero_or_negative_is_no_limit():
    """``traverse_steps_limit <= 0`` means no limit, as None does, in each way of marching
    (uniform steps, whose count pass counts runs of steps at once; growing steps; one
    interval per voxel): the same outputs, bitwise, as nerfacc's march with that limit."""
    o, d = _rays(30, 14, torch.float64)
    b, a = _grid(2, 8, 15), _levels(2)
    for step, cone in ((0.02, 0.0), (0.02, 0.1), (0.0, 0.0)):
        full = nerfkern.traverse_grids(o, d, b, a, step_size=step, cone_angle=cone)
        assert full[1].vals.numel() > 50
        for limit in (0, -3):
            kw = dict(step_size=step, cone_angle=cone, traverse_steps_limit=limit)
            got = nerfkern.traverse_grids(o, d, b, a, **kw)
            _assert_equal_outputs(got, full)
            _assert_equal_outputs(got, reference.traverse_grids(o, d, b, a, **kw))
        iv, _, term = full
        for r, (edges, _, t_end) in enumerate(O.march_all(o[:8], d[:8], b, a, step_size=step, cone_angle=cone,
                                                          limit=0)):
            assert _ray_edges(iv, r)[0].tolist() == [float(e[0]) for e in O.without_zero_length(edges)], r
            assert term[r].item() == float(t_end), r


def test_precomputed_intersections():
    """t_sorted/t_indices/hits from ray_aabb_intersect and a sort (nerfacc's test-time form,
    unsorted [t_min, t_max] with indices [0, 1] for one grid) give the same march."""
    o, d = _rays(40, 16, torch.float32)
    for m in (1, 3):
        b, a = _grid(m, 8, 17), _levels(m, torch.float32)
        want = nerfkern.traverse_grids(o, d, b, a, step_size=0.03)
        t_mins, t_maxs, hits = nerfkern.ray_aabb_intersect(o, d, a)
        if m == 1:
            t_sorted = torch.cat([t_mins, t_maxs], -1)
            t_indices = torch.arange(0, 2, dtype=torch.int64).expand(40, 2)
        else:
            t_sorted, t_indices = torch.sort(torch.cat([t_mins, t_maxs], -1), dim=-1, stable=True)
        got = nerfkern.traverse_grids(o, d, b, a, step_size=0.03, t_sorted=t_sorted, t_indices=t_indices, hits=hits)
        _assert_equal_outputs(got, want)
        # one missing: recomputed, as in nerfacc
        _assert_equal_outputs(nerfkern.traverse_grids(o, d, b, a, step_size=0.03, t_sorted=t_sorted, hits=hits), want)


def test_results_bitwise_identical_for_every_thread_count(monkeypatch):
    o, d = _rays(300, 18, torch.float32)
    b, a = _grid(2, 16, 19), _levels(2, torch.float32)
    monkeypatch.setattr(_launch, "MIN_SAMPLES_PER_CHUNK", 1)
    old = torch.get_num_threads()
    outs = []
    try:
        for threads in (1, 2, 3, 7):
            torch.set_num_threads(threads)
            outs.append((nerfkern.traverse_grids(o, d, b, a, step_size=0.01),
                         nerfkern.traverse_grids(o, d, b, a, step_size=0.01, traverse_steps_limit=20,
                                                 over_allocate=True),
                         nerfkern.ray_aabb_intersect(o, d, a)))
    finally:
        torch.set_num_threads(old)
    for other in outs[1:]:
        _assert_equal_outputs(outs[0][0], other[0])
        _assert_equal_outputs(outs[0][1], other[1])
        for x, y in zip(outs[0][2], other[2]):
            assert torch.equal(x, y)


def test_result_types_and_devices(device):
    o, d = _rays(20, 20, torch.float32, device)
    b, a = _grid(2, 8, 21, device=device), _levels(2, torch.float32, device)
    iv, s, term = nerfkern.traverse_grids(o, d, b, a, step_size=0.05)
    assert isinstance(iv, RayIntervals) and isinstance(s, RaySamples)
    assert iv.device == s.device == term.device == o.device
    assert iv.vals.dtype == s.vals.dtype == term.dtype == torch.float32
    assert iv.ray_indices.dtype == torch.int64 and iv.is_left.dtype == torch.bool and s.is_valid.dtype == torch.bool
    assert iv.packed_info.shape == s.packed_info.shape == (20, 2) and term.shape == (20,)
    empty = nerfkern.traverse_grids(o[:0], d[:0], b, a)
    assert empty[0].vals.shape == (0,) and empty[1].packed_info.shape == (0, 2) and empty[2].shape == (0,)


def test_matches_twin_on_device(device):
    """On CUDA the kernels may contract multiply-adds, so samples can move by an ulp and, rarely,
    across a voxel exit: compare the structure on most rays and the values there."""
    o, d = _rays(64, 22, torch.float64)
    b, a = _grid(2, 8, 23), _levels(2)
    want = reference.traverse_grids(o, d, b, a, step_size=0.03)
    got = nerfkern.traverse_grids(o.to(device), d.to(device), b.to(device), a.to(device), step_size=0.03)
    same = 0
    for r in range(64):
        v, left, right = (x.cpu() for x in _ray_edges(got[0], r))
        wv, wl, wr = _ray_edges(want[0], r)
        if torch.equal(left, wl) and torch.equal(right, wr):
            same += 1
            assert torch.allclose(v, wv, rtol=1e-12, atol=1e-12)
    assert same >= 60


# ------------------------------------------------------------------ bad and malformed input


def _args():
    o, d = _rays(6, 24, torch.float32)
    return dict(rays_o=o, rays_d=d, binaries=_grid(2, 4, 25), aabbs=_levels(2, torch.float32))


@pytest.mark.parametrize("over, exc, match", [
    (dict(rays_o=[[0.0, 0.0, 0.0]]), TypeError, "rays_o must be a torch.Tensor"),
    (dict(rays_o=torch.zeros(6, 2)), ValueError, r"rays_o must have shape \[n_rays, 3\]"),
    (dict(rays_d=torch.zeros(5, 3)), ValueError, "rays_d must have one row per ray"),
    (dict(rays_d=torch.zeros(6, 3, dtype=torch.float64)), TypeError, "mixed dtypes"),
    (dict(rays_o=torch.zeros(6, 3, dtype=torch.int32)), TypeError, "rays_o must be float32 or float64"),
    (dict(binaries=torch.zeros(2, 4, 4, 4)), TypeError, "binaries must have dtype torch.bool"),
    (dict(binaries=torch.zeros(2, 4, 4, dtype=torch.bool)), ValueError, "binaries must have shape"),
    (dict(binaries=torch.zeros(2, 4, 0, 4, dtype=torch.bool)), ValueError, "binaries must have shape"),
    (dict(aabbs=torch.zeros(3, 6)), ValueError, r"aabbs must have shape \[2, 6\]"),
    (dict(aabbs=torch.zeros(2, 4)), ValueError, r"aabbs must have shape \[2, 6\]"),
    (dict(near_planes=torch.zeros(5)), ValueError, "near_planes must have one entry per ray"),
    (dict(far_planes=torch.zeros(6, 1)), ValueError, "far_planes must be 1-D"),
    (dict(near_planes=torch.zeros(6, dtype=torch.float64)), TypeError, "mixed dtypes"),
    (dict(rays_mask=torch.ones(6)), TypeError, "rays_mask must have dtype torch.bool"),
    (dict(rays_mask=torch.ones(5, dtype=torch.bool)), ValueError, "rays_mask must have one entry per ray"),
    (dict(step_size=float("nan")), ValueError, "step_size must be a number"),
    (dict(step_size=float("inf")), ValueError, "step_size must be finite"),
    (dict(step_size="0.1"), TypeError, "step_size must be a real number"),
    (dict(cone_angle=-0.1), ValueError, "cone_angle must be >= 0"),
    (dict(traverse_steps_limit=2.0), TypeError, "traverse_steps_limit must be an int"),
    (dict(over_allocate=1), TypeError, "over_allocate must be a bool"),
    (dict(over_allocate=True), ValueError, "over_allocate=True needs traverse_steps_limit > 0"),
    (dict(over_allocate=True, traverse_steps_limit=0), ValueError, "needs traverse_steps_limit > 0"),
    (dict(t_sorted=torch.zeros(6, 3), t_indices=torch.zeros(6, 4, dtype=torch.int64),
          hits=torch.ones(6, 2, dtype=torch.bool)), ValueError, r"t_sorted must have shape \[n_rays=6, 4\]"),
    (dict(t_sorted=torch.zeros(6, 4), t_indices=torch.zeros(6, 4, dtype=torch.int32),
          hits=torch.ones(6, 2, dtype=torch.bool)), TypeError, "t_indices must have dtype torch.int64"),
    (dict(t_sorted=torch.zeros(6, 4), t_indices=torch.zeros(6, 4, dtype=torch.int64),
          hits=torch.ones(6, 2)), TypeError, "hits must have dtype torch.bool"),
    (dict(t_sorted=torch.zeros(6, 4), t_indices=torch.full((6, 4), 4, dtype=torch.int64),
          hits=torch.ones(6, 2, dtype=torch.bool)), ValueError, r"t_indices must lie in \[0, 2 \* n_grids = 4\)"),
])
def test_traverse_grids_bad_input(over, exc, match):
    args = _args()
    args.update(over)
    with pytest.raises(exc, match=match):
        nerfkern.traverse_grids(**args)


@pytest.mark.parametrize("name, value, match", [
    ("rays_o", float("nan"), "rays_o must be finite"),
    ("rays_d", float("inf"), "rays_d must be finite"),
    ("aabbs", float("nan"), "aabbs must be finite"),
])
def test_traverse_grids_value_checks(name, value, match):
    args = _args()
    args[name] = args[name].clone()
    args[name][1, 2] = value
    with pytest.raises(ValueError, match=match):
        nerfkern.traverse_grids(**args)
    args = _args()
    args["aabbs"] = args["aabbs"].clone()
    args["aabbs"][0, 3] = args["aabbs"][0, 0]
    with pytest.raises(ValueError, match="aabbs must have min < max"):
        nerfkern.traverse_grids(**args)
    args = _args()
    args["near_planes"] = torch.tensor([0.0, float("nan"), 0, 0, 0, 0])
    with pytest.raises(ValueError, match="near_planes must not be NaN"):
        nerfkern.traverse_grids(**args)


def test_ray_aabb_intersect_bad_input():
    o, d = _rays(4, 26, torch.float32)
    box = torch.zeros(2, 6)
    with pytest.raises(ValueError, match=r"aabbs must have shape \[n_aabbs, 6\]"):
        nerfkern.ray_aabb_intersect(o, d, torch.zeros(2, 5))
    with pytest.raises(ValueError, match=r"rays_d must have shape \[n_rays, 3\]"):
        nerfkern.ray_aabb_intersect(o, d[:, :2], box)
    with pytest.raises(TypeError, match="mixed dtypes"):
        nerfkern.ray_aabb_intersect(o, d, box.double())
    with pytest.raises(TypeError, match="near_plane must be a real number"):
        nerfkern.ray_aabb_intersect(o, d, box, near_plane=None)
    with pytest.raises(ValueError, match="far_plane must be a number"):
        nerfkern.ray_aabb_intersect(o, d, box, far_plane=float("nan"))
    t0, _, _ = nerfkern.ray_aabb_intersect(o, d, box, miss_value=float("nan"))
    assert bool(torch.isnan(t0).all())


MALFORMED = [
    dict(rays_o=float("nan")), dict(rays_d=float("nan")), dict(rays_d=0.0), dict(rays_o=float("inf")),
    dict(aabbs="flip"), dict(aabbs="flat"), dict(near=-float("inf")), dict(near=float("nan")), dict(far=-1.0),
    dict(far=float("nan")), dict(t_indices=-7), dict(t_indices=99), dict(t_sorted=float("nan")),
    dict(step=1e-30), dict(step=1e-30, cone=1e-9), dict(cone=1e30), dict(origin_far=1e30),
]


@pytest.mark.parametrize("bad", MALFORMED, ids=[",".join(f"{k}={v}" for k, v in b.items()) for b in MALFORMED])
def test_malformed_input_with_value_checks_off_stays_in_bounds(bad):
    """Non-finite rays, zero directions, inverted and flat boxes, NaN or infinite planes,
    out-of-range t_indices, steps below float resolution: with value checks off the march
    still ends, stays within its buffers, and gives well-formed outputs (and the twin, where
    the input is within its remit, the same)."""
    n, m = 24, 2
    o, d = _rays(n, 27, torch.float32)
    b, a = _grid(m, 6, 28), _levels(m, torch.float32)
    near, far = torch.zeros(n), torch.full((n,), 50.0)
    step, cone = 0.05, 0.0
    t_sorted = t_indices = hits = None
    k = slice(3, 9)
    if "rays_o" in bad:
        o = o.clone()
        o[k, 1] = bad["rays_o"]
    if "rays_d" in bad:
        d = d.clone()
        d[k] = bad["rays_d"]
    if "aabbs" in bad:
        a = a.clone()
        if bad["aabbs"] == "flip":
            a[0] = a[0, [3, 4, 5, 0, 1, 2]]
        else:
            a[0, 3] = a[0, 0]
    if "near" in bad:
        near = near.clone()
        near[k] = bad["near"]
    if "far" in bad:
        far = far.clone()
        far[k] = bad["far"]
    if "t_indices" in bad or "t_sorted" in bad:
        t_mins, t_maxs, hits = nerfkern.ray_aabb_intersect(o, d, a)
        t_sorted, t_indices = torch.sort(torch.cat([t_mins, t_maxs], -1), dim=-1, stable=True)
        if "t_indices" in bad:
            t_indices = t_indices.clone()
            t_indices[k, 1] = bad["t_indices"]
        else:
            t_sorted = t_sorted.clone()
            t_sorted[k, 1] = bad["t_sorted"]
    if "step" in bad:
        step, far = bad["step"], torch.full((n,), 50.0)
        o = o + 40.0  # t ~ 40: the step is far below float32 resolution there
        near = torch.full((n,), 30.0)
    if "cone" in bad:
        cone = bad["cone"]
    if "origin_far" in bad:
        o = o.clone()
        o[k] = bad["origin_far"]
    kw = dict(near_planes=near, far_planes=far, step_size=step, cone_angle=cone, t_sorted=t_sorted,
              t_indices=t_indices, hits=hits)
    previous = set_value_checks(False)
    try:
        for limit, over in ((None, False), (5, True)):
            iv, s, term = nerfkern.traverse_grids(o, d, b, a, traverse_steps_limit=limit, over_allocate=over, **kw)
            assert iv.packed_info.shape == (n, 2) and term.shape == (n,)
            counts = s.packed_info[:, 1]
            assert bool((counts >= 0).all()) and int(counts.sum()) == int(s.is_valid.sum())
            assert bool((iv.packed_info[:, 1] <= 2 * counts).all())
            if "t_indices" not in bad:  # (out-of-range indices: C and Python modulo differ)
                twin = reference.traverse_grids(o, d, b, a, traverse_steps_limit=limit, over_allocate=over, **kw)
                _assert_equal_outputs((iv, s, term), twin)
    finally:
        set_value_checks(previous)


def test_a_step_below_float_resolution_inside_an_occupied_voxel_ends_the_ray():
    """float32, step 1.5e-6 through an occupied voxel that spans t = 32: below 32 each step
    rounds to one ulp (2**-19), at 32 it is below half an ulp (2**-18), so ``t + dt == t``
    and the ray ends there (nerfacc's loop would not end). Counted and filled alike
    (uniform steps: counted as a run; growing steps: one by one), equal to the twin."""
    o = torch.tensor([[-31.9999, 0.5, 0.5], [-31.9999, 0.25, 0.75]])
    d = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    b, a = torch.ones(1, 2, 2, 2, dtype=torch.bool), torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0]])
    near = torch.tensor([31.99, 31.99])
    for cone in (0.0, 1e-9):
        for limit in (None, 20):
            kw = dict(near_planes=near, step_size=1.5e-6, cone_angle=cone, traverse_steps_limit=limit)
            iv, s, term = got = nerfkern.traverse_grids(o, d, b, a, **kw)
            _assert_equal_outputs(got, reference.traverse_grids(o, d, b, a, **kw))
            want = 20 if limit else 52
            assert s.packed_info[:, 1].tolist() == [want, want], (cone, limit)
            for r in range(2):
                t0, t1 = _intervals(iv, r)
                assert bool(((t1 - t0).double() == 2.0**-19).all()) and bool((t0[1:] == t1[:-1]).all())
                assert term[r].item() == t1[-1].item() and (t1[-1].item() == 32.0) == (limit is None)
            if limit is None:
                ri, t0, t1, info = nerfkern.grid.march_intervals(o, d, b, a, near, torch.full((2,), math.inf), 1.5e-6,
                                                                 cone)
                assert torch.equal(t0, iv.vals[iv.is_left]) and torch.equal(t1, iv.vals[iv.is_right])


@pytest.mark.parametrize("step, cone", [(0.03, 0.0), (0.0, 0.0), (0.01, 0.2)])
def test_march_intervals_is_traverse_grids_as_intervals(dtype, step, cone):
    o, d = _rays(50, 32, dtype, kind="aimed")
    b, a = _grid(2, 8, 33), _levels(2, dtype)
    near = (torch.rand(50, generator=torch.Generator().manual_seed(34)) * 0.5).to(dtype)
    far = near + 3.0
    iv, s, _ = nerfkern.traverse_grids(o, d, b, a, near, far, step_size=step, cone_angle=cone)
    want = (s.ray_indices, iv.vals[iv.is_left], iv.vals[iv.is_right], s.packed_info)
    got = nerfkern.grid.march_intervals(o, d, b, a, near, far, step, cone)
    twin = reference.grid.march_intervals(o, d, b, a, near, far, step, cone)
    assert want[0].numel() > 100
    for x, y, z in zip(got, twin, want):
        assert torch.equal(x, z) and torch.equal(y, z)
    with pytest.raises(ValueError, match="near_planes must have one entry per ray"):
        nerfkern.grid.march_intervals(o, d, b, a, near[:3], far, step, cone)
    # the estimator's compaction of the visible samples equals boolean indexing
    ri, t0, t1, info = got
    for keep in (torch.rand(t0.shape[0], generator=torch.Generator().manual_seed(35)) > 0.4,
                 torch.ones(t0.shape[0], dtype=torch.bool), torch.zeros(t0.shape[0], dtype=torch.bool)):
        want = (ri[keep], t0[keep], t1[keep])
        for got_c in (nerfkern.grid.compact_samples(keep, info, ri, t0, t1),
                      reference.grid.compact_samples(keep, info, ri, t0, t1)):
            assert all(torch.equal(x, y) for x, y in zip(got_c, want))


def _march_kernel(mode, o, d, b, a, step, near, caps, n_buf, sentinel=-7, cone=0.0, limit=-1, edge_shift=None,
                  mask=None):
    """One launch of the march kernel of pass ``mode`` (0 count, 1 fill, 2 single over-allocated
    pass, 3 ``(start, end)`` pairs) with every output pre-filled (``sentinel``, False), ``caps``
    samples (twice as many edges) per ray from ``r * caps``: the outputs as the kernel left
    them, each pass given those it has (the others stay as filled)."""
    n = o.shape[0]
    t_sorted, t_indices, hits = nerfkern.grid._grid_intersections(o, d, a)
    i64 = dict(dtype=torch.int64)
    sample_starts, sample_caps = torch.arange(n, **i64) * caps, torch.full((n,), caps, **i64)
    outs = dict(edge_counts=torch.full((n,), sentinel, **i64), sample_counts=torch.full((n,), sentinel, **i64),
                termination=torch.full((n,), sentinel, dtype=o.dtype),
                edge_vals=torch.full((2 * n_buf,), sentinel, dtype=o.dtype),
                edge_rays=torch.full((2 * n_buf,), sentinel, **i64), is_left=torch.zeros(2 * n_buf, dtype=torch.bool),
                is_right=torch.zeros(2 * n_buf, dtype=torch.bool),
                sample_vals=torch.full((n_buf,), sentinel, dtype=o.dtype),
                sample_rays=torch.full((n_buf,), sentinel, **i64), is_valid=torch.zeros(n_buf, dtype=torch.bool))
    mask = torch.empty((0,), dtype=torch.bool) if mask is None else mask
    args = nerfkern.grid._march_args(o, d, mask, b, a, t_sorted, t_indices, hits,
                                     near, torch.full((n,), math.inf, dtype=o.dtype), step, cone, limit)
    edge_starts = 2 * sample_starts if edge_shift is None else 2 * sample_starts + edge_shift
    caps_args = [_launch.arr(x) for x in (edge_starts, 2 * sample_caps, sample_starts, sample_caps)]
    no_resume = [0, _launch.arr(o.new_empty((0, 5))), _launch.arr(torch.empty((0, 4), dtype=torch.int32))]
    G = nerfkern.kernels.grid
    if mode == 0:
        kernel, names = G.traverse_grids_count_kernel, ("edge_counts", "sample_counts", "termination")
        args += [_launch.arr(outs[k]) for k in names]
        args += [_launch.arr(o.new_zeros((n, 5))), _launch.arr(torch.zeros((n, 4), dtype=torch.int32))]
    elif mode == 1:
        kernel = G.traverse_grids_fill_kernel
        args += caps_args + no_resume + [_launch.arr(outs[k]) for k in ("edge_vals", "is_left", "is_right",
                                                                         "sample_vals")]
    elif mode == 2:
        kernel = G.traverse_grids_single_pass_kernel
        args += caps_args + [_launch.arr(x) for x in outs.values()]
    else:
        kernel = G.traverse_grids_samples_kernel
        args += caps_args[2:] + no_resume + [_launch.arr(outs["edge_vals"]), _launch.arr(outs["sample_vals"])]
    _launch.launch(kernel, n, args, o.device, 64 * n)
    return outs


def test_march_kernel_modes_write_only_their_outputs():
    """The march kernels, launched directly: the count pass (mode 0) and the single pass (mode 2)
    write every ray's edge and sample counts and termination plane, equal to each other; the
    fill passes (modes 1 and 3) have no such outputs. Without grids (no boxes, or no cells: the public ops refuse both, the kernel
    must still stay in bounds) every ray has no samples and ends at its near plane, and the
    fill passes write nothing at all, even where they are given room."""
    o, d = _rays(6, 36, torch.float64, kind="aimed")
    near = torch.linspace(0.0, 0.5, 6, dtype=torch.float64)
    b, a = torch.ones(1, 2, 2, 2, dtype=torch.bool), _levels(1)
    counts = _march_kernel(0, o, d, b, a, 0.25, near, 16, 96)
    assert bool((counts["sample_counts"] > 0).all())
    for mode in (1, 2, 3):
        got = _march_kernel(mode, o, d, b, a, 0.25, near, 16, 96)
        for name in ("edge_counts", "sample_counts", "termination"):
            if mode == 2:
                assert torch.equal(got[name], counts[name]), (mode, name)
            else:
                assert bool((got[name] == -7).all()), (mode, name)
        assert bool((got["sample_vals"] != -7).any()), mode  # (it did fill)
    for b, a in ((torch.ones(1, 2, 2, 2, dtype=torch.bool), a[:0]), (torch.ones(0, 2, 2, 2, dtype=torch.bool), a[:0]),
                 (torch.ones(0, 2, 2, 2, dtype=torch.bool), a)):
        for mode in (0, 1, 2, 3):
            got = _march_kernel(mode, o, d, b, a, 0.25, near, 16, 96)
            if mode in (0, 2):
                assert got["edge_counts"].tolist() == [0] * 6 and got["sample_counts"].tolist() == [0] * 6, mode
                assert torch.equal(got["termination"], near), mode
            else:
                for name in ("edge_counts", "sample_counts", "termination"):
                    assert bool((got[name] == -7).all()), (mode, name)
            for name in ("edge_vals", "edge_rays", "sample_vals", "sample_rays"):
                assert bool((got[name] == -7).all()), (mode, name)
            for name in ("is_left", "is_right", "is_valid"):
                assert not bool(got[name].any()), (mode, name)


@pytest.mark.parametrize("mode", [0, 1, 2, 3])
def test_march_kernels_skip_masked_rays(mode):
    """Every pass, launched directly with room for every ray: a ray masked out writes nothing
    (the count passes count it empty, ending at its near plane), the others as without a mask."""
    o, d = _rays(6, 36, torch.float64, kind="aimed")
    near = torch.linspace(0.0, 0.5, 6, dtype=torch.float64)
    b, a = torch.ones(1, 2, 2, 2, dtype=torch.bool), _levels(1)
    mask = torch.tensor([False, True, True, False, True, True])
    base = _march_kernel(mode, o, d, b, a, 0.25, near, 16, 96)
    got = _march_kernel(mode, o, d, b, a, 0.25, near, 16, 96, mask=mask)
    for r in range(6):
        for name, per in (("edge_vals", 32), ("is_left", 32), ("is_right", 32), ("edge_rays", 32), ("sample_vals", 16),
                          ("sample_rays", 16), ("is_valid", 16), ("edge_counts", 1), ("sample_counts", 1)):
            if mode == 3 and name == "edge_vals":
                per = 16  # the pairs pass writes starts at the sample index
            want = base[name][r * per:(r + 1) * per]
            if not mask[r]:
                if name.endswith("counts") and mode in (0, 2):
                    want = torch.zeros_like(want)
                elif want.dtype == torch.bool:
                    want = torch.zeros_like(want)
                else:
                    want = torch.full_like(want, -7)
            assert torch.equal(got[name][r * per:(r + 1) * per], want), (mode, r, name)
        if mode in (0, 2):
            assert got["termination"][r] == (base["termination"][r] if mask[r] else near[r]), (mode, r)
    assert bool((base["sample_vals"] != -7).any()) or mode == 0


@pytest.mark.parametrize("mode", [1, 2])
@pytest.mark.parametrize("step", [0.05, 0.0])
def test_fill_passes_skip_edges_before_the_buffer(mode, step):
    """A ray whose edge start is negative (malformed caps, with value checks off the kernels must
    stay in bounds), in the per-step march (``cone_angle > 0``, or one interval per voxel):
    edges that would land before index 0 are dropped, the first one in the buffer included
    (its left neighbour, which a continuing sample flags, is outside), and no index wraps
    around to the end of the buffers."""
    o, d = _rays(6, 36, torch.float64, kind="aimed")
    near = torch.linspace(0.0, 0.5, 6, dtype=torch.float64)
    b, a = torch.ones(1, 4, 4, 4, dtype=torch.bool), _levels(1)
    shift = torch.zeros(6, dtype=torch.int64)
    shift[0] = -2  # ray 0's first interval lies at edges -2, -1; its second would start at 0
    base = _march_kernel(mode, o, d, b, a, step, near, 16, 96, cone=0.1)
    got = _march_kernel(mode, o, d, b, a, step, near, 16, 96, cone=0.1, edge_shift=shift)
    assert int(base["edge_vals"].ne(-7).sum()) > 4  # (ray 0 has several intervals)
    assert got["edge_vals"][0] == -7 and not got["is_right"][0]
    assert torch.equal(got["edge_vals"][1:30], base["edge_vals"][3:32])
    assert not got["is_left"][-1] and not got["is_right"][-1] and got["edge_vals"][-1] == -7
    for name in ("edge_vals", "is_left", "is_right"):
        assert torch.equal(got[name][32:], base[name][32:]), name  # the other rays as before


@pytest.mark.parametrize("cone", [0.0, 0.1])
def test_sampler_fill_pass_honours_the_steps_limit(cone):
    """The march kernel's mode 3 (``march_intervals``' fill pass, which writes ``(start, end)``
    pairs) caps a ray's samples at ``steps_limit > 0`` and has no cap for ``<= 0``, as the
    other passes: its pairs are ``traverse_grids``' intervals with that limit, and nothing
    is written after a ray's last one."""
    o, d = _rays(6, 36, torch.float64, kind="aimed")
    near = torch.linspace(0.0, 0.5, 6, dtype=torch.float64)
    b, a = _grid(1, 4, 37, p=0.7), _levels(1)
    full = nerfkern.traverse_grids(o, d, b, a, near_planes=near, step_size=0.1, cone_angle=cone)[1].packed_info[:, 1]
    assert int(full.max()) > 4 and int(full.max()) <= 32
    for limit in (0, -1, 4):
        iv, _, _ = nerfkern.traverse_grids(o, d, b, a, near_planes=near, step_size=0.1, cone_angle=cone,
                                           traverse_steps_limit=limit)
        got = _march_kernel(3, o, d, b, a, 0.1, near, 32, 6 * 32, cone=cone, limit=limit)
        for r in range(6):
            t0, t1 = _intervals(iv, r)
            c = t0.numel()
            assert c == (min(int(full[r]), limit) if limit > 0 else int(full[r])), (limit, r)
            assert torch.equal(got["edge_vals"][32 * r:32 * r + c], t0), (limit, r)
            assert torch.equal(got["sample_vals"][32 * r:32 * r + c], t1), (limit, r)
            assert bool((got["sample_vals"][32 * r + c:32 * (r + 1)] == -7).all()), (limit, r)


def test_compact_samples_kernel_drops_entries_outside_its_buffers():
    """``compact_samples_kernel`` writes ray ``r``'s kept samples at ``out_starts[r]``,
    ``out_starts[r] + 1``, ... and drops those that fall outside the outputs, before the
    start (negative positions: Warp would take ``x[-1]`` as the last entry) or past the
    end; nothing else is written. Hand-computed layout."""
    packed_info = torch.tensor([[0, 3], [3, 2], [5, 2], [7, 1]], dtype=torch.int64)
    mask = torch.tensor([True, True, True, True, False, True, True, True])
    t0 = torch.arange(8, dtype=torch.float64) * 10.0
    t1 = t0 + 1.0
    out_starts = torch.tensor([-2, 1, 4, -1], dtype=torch.int64)
    ray_indices = torch.full((6,), -7, dtype=torch.int64)
    starts, ends = torch.full((6,), -7.0, dtype=torch.float64), torch.full((6,), -7.0, dtype=torch.float64)
    _launch.launch(nerfkern.kernels.grid.compact_samples_kernel, 4,
                   [_launch.arr(x) for x in (packed_info, mask, t0, t1, out_starts, ray_indices, starts, ends)],
                   torch.device("cpu"), 8)
    # ray 0 keeps samples 0, 1, 2 at -2, -1, 0; ray 1 keeps 3 at 1; ray 2 keeps 5, 6 at 4, 5;
    # ray 3 keeps 7 at -1: only positions 0..5 exist
    assert ray_indices.tolist() == [0, 1, -7, -7, 2, 2]
    assert starts.tolist() == [20.0, 30.0, -7.0, -7.0, 50.0, 60.0]
    assert ends.tolist() == [21.0, 31.0, -7.0, -7.0, 51.0, 61.0]
    out_starts = torch.tensor([0, 3, 4, 6], dtype=torch.int64)  # the last one just past the end
    ray_indices.fill_(-7)
    starts.fill_(-7.0)
    _launch.launch(nerfkern.kernels.grid.compact_samples_kernel, 4,
                   [_launch.arr(x) for x in (packed_info, mask, t0, t1, out_starts, ray_indices, starts, ends)],
                   torch.device("cpu"), 8)
    assert ray_indices.tolist() == [0, 0, 0, 1, 2, 2] and starts.tolist() == [0.0, 10.0, 20.0, 30.0, 50.0, 60.0]


def test_docstring_examples_run():
    for mod in (nerfkern.grid,):
        result = doctest.testmod(mod, extraglobs={"torch": torch, **{n: getattr(mod, n) for n in mod.__all__}},
                                 optionflags=doctest.NORMALIZE_WHITESPACE)
        assert result.failed == 0 and result.attempted > 0


# --------------------------------------------------- the closed-form march (march_to) itself

import warp as wp  # noqa: E402

from nerfkern.kernels import grid as KG  # noqa: E402


@wp.kernel(enable_backward=False)
def _march_to_kernel(t: wp.array(dtype=wp.float32), dt: wp.array(dtype=wp.float32),
                     target: wp.array(dtype=wp.float32), max_steps: wp.array(dtype=wp.int64),
                     out_t: wp.array(dtype=wp.float32), out_n: wp.array(dtype=wp.int64),
                     out_stall: wp.array(dtype=wp.int32)):
    i = wp.tid()
    a, k, s = KG.march_to(t[i], dt[i], target[i], max_steps[i])
    out_t[i] = a
    out_n[i] = k
    out_stall[i] = wp.int32(s)


@wp.kernel(enable_backward=False)
def _march_to_kernel64(t: wp.array(dtype=wp.float64), dt: wp.array(dtype=wp.float64),
                       target: wp.array(dtype=wp.float64), max_steps: wp.array(dtype=wp.int64),
                       out_t: wp.array(dtype=wp.float64), out_n: wp.array(dtype=wp.int64),
                       out_stall: wp.array(dtype=wp.int32)):
    i = wp.tid()
    a, k, s = KG.march_to(t[i], dt[i], target[i], max_steps[i])
    out_t[i] = a
    out_n[i] = k
    out_stall[i] = wp.int32(s)


def _naive_march(t, dt, target, max_steps, T):
    t, dt, target, h = T(t), T(dt), T(target), T(dt) * T(0.5)
    n = 0
    while n < max_steps:
        if not (t + h < target):
            break
        nxt = t + dt
        if not (nxt > t):
            return t, n, 1
        t = nxt
        n += 1
    return t, n, 0


@pytest.mark.parametrize("f32", [True, False])
def test_march_to_equals_the_plain_loop_bitwise(f32):
    """The jumps over runs of equal steps give the plain loop's result exactly: across many
    binades, with steps that round to a tie (ties-to-even) in some binade, tiny and huge
    steps, negative starts, stalls (a step below half an ulp) and step limits."""
    T, npt = (np.float32, torch.float32) if f32 else (np.float64, torch.float64)
    g = np.random.default_rng(0)
    # a step that rounds to a tie in the binade [2**12, 2**13): 1.5 ulps there
    tie = 3 * 2.0**-12 if f32 else 3 * 2.0**-41
    cases = [(0.0, 0.0034, 3.5, 10**9), (4095.9, tie, 4095.9 + 3000 * tie, 10**9),
             (8191.99, tie, 8191.99 + 3000 * tie, 10**9), (4096.0, tie, 4096.0 + 2000 * tie, 10**9),
             (-0.7, 0.01, 2.5, 10**9), (1e-3, 1e-3, 50.0, 10**9), (0.5, 0.25, 0.6, 10**9), (0.0, 0.1, 50.0, 7),
             (3.0, 0.5, 2.0, 10**9), (1.0, 2.0**-20, 1.0 + 3000 * 2.0**-20, 10**9),
             (2.0**-130 if f32 else 2.0**-1030, 2.0**-140 if f32 else 2.0**-1060,
              2.0**-130 + 3000 * 2.0**-140 if f32 else 2.0**-1030 + 3000 * 2.0**-1060, 10**6)]
    for _ in range(300):
        t0 = float(g.uniform(-2, 60)) * float(g.choice([1e-3, 1, 100]))
        step = float(10 ** g.uniform(-5, 0))
        cases.append((t0, step, t0 + step * float(g.uniform(0, 3000)), int(g.integers(1, 5000)) if g.random() < 0.2
                      else 10**9))
    if f32:
        cases.append((40.0, 1e-6, 41.0, 10**9))  # 1e-6 is below half an ulp at 40: the march stalls
    t, dt, target, mx = (torch.tensor([c[i] for c in cases], dtype=npt) for i in range(3)), None, None, None
    t, dt, target = t
    mx = torch.tensor([c[3] for c in cases], dtype=torch.int64)
    out_t, out_n, out_s = torch.empty_like(t), torch.empty_like(mx), torch.empty(len(cases), dtype=torch.int32)
    kernel = _march_to_kernel if f32 else _march_to_kernel64
    wp.launch(kernel, len(cases), [wp.from_torch(x) for x in (t, dt, target, mx, out_t, out_n, out_s)], device="cpu")
    jumped = 0
    for i, _ in enumerate(cases):
        want = _naive_march(t[i].item(), dt[i].item(), target[i].item(), int(mx[i]), T)
        got = (T(out_t[i].item()), int(out_n[i]), int(out_s[i]))
        assert got[0] == want[0] and got[1:] == want[1:], (cases[i], got, want)
        jumped += want[1] > 40
    assert jumped > 100
    assert int(out_s.sum()) >= (1 if f32 else 0)


def test_far_from_the_origin_and_tie_steps_kernel_equals_twin():
    """Marches far from the origin (many binades, steps near float resolution) and with a step
    that is a tie in a binade: the kernel's jumps equal the twin's plain loop bitwise."""
    for dtype, step, offset, n in ((torch.float32, 3 * 2.0**-12, 4096.0, 4), (torch.float32, 0.004, 300.0, 12),
                                   (torch.float64, 2.0**-9 + 2.0**-40, 3000.0, 12)):
        o, d = _rays(n, 30, torch.float64, kind="aimed")
        near = torch.full((n,), offset - 1.5, dtype=torch.float64)
        o = o - d * offset  # the boxes lie ~offset along each ray
        o, d, near = o.to(dtype), d.to(dtype), near.to(dtype)
        b, a = _grid(2, 8, 31, p=0.3), _levels(2, dtype)
        for limit in (None, 50) if n > 4 else (None,):
            kw = dict(step_size=step, near_planes=near, traverse_steps_limit=limit)
            got = nerfkern.traverse_grids(o, d, b, a, **kw)
            _assert_equal_outputs(got, reference.traverse_grids(o, d, b, a, **kw))
            assert got[1].vals.numel() > 100


@pytest.mark.parametrize("cone", [0.0, 0.05])
def test_fewer_rays_than_levels(cone):
    """Each ray's intervals do not depend on the batch: one ray alone through three grid levels
    (fewer rays than levels) gets what it gets among six."""
    o, d = _rays(6, 41, torch.float64, kind="aimed")
    b, a = _grid(3, 8, 42, p=0.6), _levels(3)
    o, d = o * 4, d  # start outside the largest level
    together, _, _ = nerfkern.traverse_grids(o, d, b, a, step_size=0.05, cone_angle=cone)
    for r in range(6):
        alone, _, _ = nerfkern.traverse_grids(o[r:r + 1], d[r:r + 1], b, a, step_size=0.05, cone_angle=cone)
        t0, t1 = _intervals(together, r)
        assert t0.numel() > 0 or r > 0
        assert torch.equal(_intervals(alone, 0)[0], t0) and torch.equal(_intervals(alone, 0)[1], t1), r


@pytest.mark.parametrize("res", [(4, 6, 9), (9, 2, 5), (3, 7, 1)])
def test_non_cubic_grids_equal_nerfaccs_march(res, dtype):
    """Grids with a different resolution on each axis (nerfacc allows them): the kernel, the twin
    and the transcription of nerfacc's CUDA march agree bitwise, so every axis' resolution is
    read where it belongs (a cubic grid cannot tell the axes apart)."""
    g = torch.Generator().manual_seed(11)
    b = torch.rand((2, *res), generator=g) < 0.5
    o, d = _rays(40, 5, dtype, kind="random")
    a = _levels(2, dtype)
    kw = dict(step_size=0.02, cone_angle=0.0)
    got = nerfkern.traverse_grids(o, d, b, a, **kw)
    _assert_equal_outputs(got, reference.traverse_grids(o, d, b, a, **kw))
    iv, samples, term = got
    total = 0
    for r, (edges, mids, t_end) in enumerate(O.march_all(o, d, b, a, None, None, kw["step_size"], kw["cone_angle"])):
        edges = O.without_zero_length(edges)
        v, _, _ = _ray_edges(iv, r)
        assert v.tolist() == [float(e[0]) for e in edges], r
        assert term[r].item() == float(t_end), r
        total += len(edges)
    assert total > 0 and samples.vals.numel() > 0
