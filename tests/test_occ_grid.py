"""OccGridEstimator and rendering: nerfacc 0.5.3's API on nerfkern's ops. Buffers and state_dict,
the EMA update against a hand computation, camera coverage (nerfacc's test, its exact counts),
sampling against traverse_grids and the twin estimator, early stopping and the alpha
threshold, nerfacc's test_sampling_with_min_max_distances and test_rendering, rendering
against its twin (both paths, gradients), and an end-to-end render through the grid."""

import doctest
import inspect
import math
import subprocess
import sys

import pytest
import torch
from torch.autograd import gradcheck

import nerfkern
import nerfkern.estimators.occ_grid
import nerfkern.reference as reference
import nerfkern.reference.volrend
import nerfkern.volrend
from nerfkern.bench.occ_refresh import nerfacc_update
from nerfkern.testing import assert_close

from oracle_grid import enlarge_aabb, query

AABB = [-1.0, -1.0, -1.0, 1.0, 1.0, 1.0]


def _rays(n, seed, dtype=torch.float32, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=g, dtype=torch.float64) * 1.5
    d = torch.rand(n, 3, generator=g, dtype=torch.float64) * 1.6 - 0.8 - o
    d = d / d.norm(dim=-1, keepdim=True)
    return o.to(dtype=dtype, device=device), d.to(dtype=dtype, device=device)


def _estimator(cls=nerfkern.OccGridEstimator, res=16, levels=2, p=0.4, seed=0):
    est = cls(AABB, resolution=res, levels=levels)
    g = torch.Generator().manual_seed(seed)
    est.binaries = torch.rand(est.binaries.shape, generator=g) < p
    return est


# ------------------------------------------------------------------------ construction


def test_buffers_attributes_and_state_dict():
    est = nerfkern.OccGridEstimator(AABB, resolution=[4, 6, 8], levels=3)
    assert est.cells_per_lvl == 192 and est.levels == 3
    assert est.resolution.dtype == torch.int32 and est.resolution.tolist() == [4, 6, 8]
    assert est.aabbs.shape == (3, 6) and est.aabbs.dtype == torch.float32
    base = torch.tensor(AABB)
    for i in range(3):
        assert torch.equal(est.aabbs[i], enlarge_aabb(base, 2**i))
    assert est.occs.shape == (3 * 192,) and est.occs.dtype == torch.float32 and bool((est.occs == 0).all())
    assert est.binaries.shape == (3, 4, 6, 8) and est.binaries.dtype == torch.bool
    assert est.grid_coords.shape == (192, 3) and est.grid_coords.dtype == torch.int64
    assert est.grid_coords[7].tolist() == [0, 0, 7] and est.grid_coords[8].tolist() == [0, 1, 0]
    assert torch.equal(est.grid_indices, torch.arange(192))
    assert list(est.state_dict()) == ["resolution", "aabbs", "occs", "binaries"]  # as nerfacc's
    other = nerfkern.OccGridEstimator(AABB, resolution=[4, 6, 8], levels=3)
    est.occs.uniform_()
    est.binaries = est.occs.view(est.binaries.shape) > 0.5
    other.load_state_dict(est.state_dict())
    assert torch.equal(other.occs, est.occs) and torch.equal(other.binaries, est.binaries)
    assert est.device == torch.device("cpu")
    for res in (5, (5, 5, 5), torch.tensor([5, 5, 5])):
        assert nerfkern.OccGridEstimator(torch.tensor(AABB, dtype=torch.float64), res).resolution.tolist() == [5] * 3
    assert nerfkern.OccGridEstimator(torch.tensor(AABB, dtype=torch.float64)).aabbs.dtype == torch.float64


@pytest.mark.parametrize("kwargs, exc, match", [
    (dict(contraction_type=1), ValueError, "contraction_type"),
    (dict(foo=1), TypeError, "unexpected keyword arguments: foo"),
    (dict(resolution=0), ValueError, "resolution must be >= 1"),
    (dict(resolution=2.5), TypeError, "resolution must be an int"),
    (dict(resolution=[4, 4]), ValueError, "resolution must have 3 entries"),
    (dict(resolution=torch.tensor([4.0, 4.0, 4.0])), ValueError, "resolution must be an int, 3 ints or an integer"),
    (dict(levels=0), ValueError, "levels must be >= 1"),
    (dict(roi_aabb=[0.0, 0.0, 0.0, 1.0, 1.0]), ValueError, "roi_aabb must be 6 numbers"),
    (dict(roi_aabb=[0.0, 0.0, 0.0, 1.0, -1.0, 1.0]), ValueError, "min < max"),
    (dict(roi_aabb=torch.zeros(6, dtype=torch.int64)), TypeError, "roi_aabb must be float32 or float64"),
    (dict(roi_aabb="box"), TypeError, "roi_aabb must be a list of 6 numbers or a tensor"),
])
def test_construction_errors(kwargs, exc, match):
    args = dict(roi_aabb=AABB)
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        nerfkern.OccGridEstimator(**args)


# -------------------------------------------------------------------------------- update


def _cell_value(est, x, lvl, scale):
    """A field constant on each voxel of level ``lvl``: a hash of the voxel index, times ``scale``."""
    lo, hi = est.aabbs[lvl, :3], est.aabbs[lvl, 3:]
    idx = ((x - lo) / (hi - lo) * est.resolution).floor().long().clamp(min=0)
    idx = torch.minimum(idx, est.resolution.long() - 1)
    flat = (idx[:, 0] * est.resolution[1] + idx[:, 1]) * est.resolution[2] + idx[:, 2]
    return ((flat * 2654435761 + lvl * 97) % 1000).double().div(1000.0).float()[:, None] * scale


def test_warmup_updates_match_a_hand_computed_ema():
    """In warm-up every visible cell is evaluated: occs = max(occs * decay, occ), binaries =
    occs > min(mean of the visible occs, occ_thre); cells marked -1 are left alone."""
    torch.manual_seed(0)
    est = nerfkern.OccGridEstimator(AABB, resolution=6, levels=2)
    est.occs[::7] = -1.0  # "invisible" cells
    want = est.occs.clone().double()
    cells = est.cells_per_lvl
    scales = [1.0, 0.1, 0.5, 0.02]
    for k, scale in enumerate(scales):
        calls = []

        def occ_eval_fn(x):
            lvl = len(calls)
            calls.append(x.shape[0])
            return _cell_value(est, x, lvl, scale)

        est.update_every_n_steps(step=16 * k, occ_eval_fn=occ_eval_fn, occ_thre=0.01, ema_decay=0.9,
                                 warmup_steps=1000, n=16)
        assert len(calls) == 2
        for lvl in range(2):
            ids = torch.arange(cells)
            visible = want[lvl * cells + ids] >= 0
            assert calls[lvl] == int(visible.sum())
            coords = est.grid_coords[ids].double()
            centre = est.aabbs[lvl, :3].double() + (coords + 0.5) / est.resolution.double() * (
                est.aabbs[lvl, 3:] - est.aabbs[lvl, :3]).double()
            occ = _cell_value(est, centre.float(), lvl, scale).squeeze(-1).double()
            sel = lvl * cells + ids[visible]
            want[sel] = torch.maximum(want[sel] * 0.9, occ[visible])
        assert torch.allclose(est.occs.double(), want, rtol=1e-6, atol=1e-7), k
        thre = min(want[want >= 0].mean().item(), 0.01)
        assert torch.equal(est.binaries.flatten(), (est.occs > torch.tensor(thre, dtype=torch.float32)))
    assert bool((est.occs[::7] == -1).all())
    # not an update step: nothing changes; eval mode: an error, as in nerfacc
    before = est.occs.clone()
    est.update_every_n_steps(step=17, occ_eval_fn=lambda x: torch.ones(x.shape[0], 1))
    assert torch.equal(est.occs, before)
    est.eval()
    with pytest.raises(RuntimeError, match="only during training"):
        est.update_every_n_steps(step=0, occ_eval_fn=lambda x: torch.ones(x.shape[0], 1))


def test_update_after_warmup_samples_uniform_and_occupied_cells():
    torch.manual_seed(1)
    est = nerfkern.OccGridEstimator(AABB, resolution=8, levels=2)
    est.occs.uniform_(0.0, 0.02)
    est.occs[::5] = -1.0
    est.binaries = (est.occs > 0.01).view(est.binaries.shape)
    before = est.occs.clone()
    seen = []

    def occ_eval_fn(x):
        seen.append(x)
        return torch.full((x.shape[0], 1), 0.5)

    est.update_every_n_steps(step=512, occ_eval_fn=occ_eval_fn, warmup_steps=256, ema_decay=0.95)
    n = est.cells_per_lvl // 4
    changed = est.occs != before
    for lvl in range(2):
        x = seen[lvl]
        occupied = int(before.view(2, -1)[lvl].gt(0.01).sum())
        assert n // 2 < x.shape[0] <= n + min(n, occupied)  # visible uniform cells + occupied cells
        lo, hi = est.aabbs[lvl, :3], est.aabbs[lvl, 3:]
        assert bool(((x >= lo) & (x <= hi)).all())
    assert torch.equal(est.occs[changed], torch.full_like(est.occs[changed], 0.5))
    assert bool((before[::5] == -1).all()) and bool((est.occs[::5] == -1).all())
    assert 0 < int(changed.sum()) <= 2 * 2 * n


def _smooth_occ(x):
    """An occupancy that varies inside a voxel (so each draw's jitter shows), row by row."""
    return (torch.sin(7.0 * x[:, 0]) * torch.cos(5.0 * x[:, 1]) + x[:, 2]).abs()[:, None] * 0.02


@pytest.mark.parametrize("invisible", [False, True])
def test_update_is_bitwise_nerfaccs(invisible):
    """Warm-up and sampled updates, on a grid small enough that draws repeat cells: the same
    ``occs`` and ``binaries``, bit for bit, as nerfacc's update (one thread, where its
    assignment keeps a repeated cell's last draw), and the same random stream afterwards; the
    field is evaluated once per distinct cell drawn."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(3)
        est = nerfkern.OccGridEstimator(AABB, resolution=[6, 5, 7], levels=2)
        if invisible:
            est.occs[::7] = -1.0
        oracle = nerfkern.OccGridEstimator(AABB, resolution=[6, 5, 7], levels=2)
        oracle.load_state_dict(est.state_dict())
        repeats = 0
        for step in range(0, 16 * 12, 16):
            calls = []

            def occ_eval_fn(x):
                calls.append(x.shape[0])
                return _smooth_occ(x)

            rng = torch.get_rng_state()
            est.update_every_n_steps(step, occ_eval_fn, occ_thre=0.01, ema_decay=0.8, warmup_steps=64, n=16)
            after = torch.get_rng_state()
            torch.set_rng_state(rng)
            drawn = nerfacc_update(oracle, step, _smooth_occ, occ_thre=0.01, ema_decay=0.8, warmup_steps=64)
            assert torch.equal(torch.get_rng_state(), after), step
            assert torch.equal(est.occs, oracle.occs), step
            assert torch.equal(est.binaries, oracle.binaries), step
            # each distinct drawn cell once (repeats are certain at 52 uniform draws of 210 cells)
            assert calls == [int(i.unique().numel()) for i in drawn], step
            repeats += sum(int(i.numel() - i.unique().numel()) for i in drawn)
        assert repeats > 0
        assert 0 < int(est.binaries.sum()) < est.binaries.numel()
        if invisible:
            assert bool((est.occs[::7] == -1).all())
    finally:
        torch.set_num_threads(threads)


def test_update_repeated_cell_takes_its_last_draw():
    """A cell drawn twice gets ``max(occs * decay, occ)`` of its last draw only (the field is
    not evaluated at the earlier one)."""
    est = nerfkern.OccGridEstimator(AABB, resolution=4, levels=1)
    indices = torch.tensor([5, 9, 5, 3, 9, 9, 0])
    assert est._last_of_each_cell(indices).tolist() == [2, 3, 5, 6]
    assert est._last_of_each_cell(torch.tensor([4, 1, 2])) is None
    assert est._last_of_each_cell(torch.zeros(0, dtype=torch.int64)) is None


def test_update_nan_occupancy_is_not_visible():
    """A NaN occupancy makes its cell fail ``occs >= 0``: the threshold is the mean of the
    others (as nerfacc's mask gives), not NaN."""
    torch.manual_seed(0)
    est = nerfkern.OccGridEstimator(AABB, resolution=4, levels=1)
    oracle = nerfkern.OccGridEstimator(AABB, resolution=4, levels=1)

    def occ_eval_fn(x):
        occ = _smooth_occ(x)
        occ[3] = float("nan")
        return occ

    rng = torch.get_rng_state()
    est.update_every_n_steps(0, occ_eval_fn, occ_thre=1.0)
    torch.set_rng_state(rng)
    nerfacc_update(oracle, 0, occ_eval_fn, occ_thre=1.0, ema_decay=0.95, warmup_steps=256)
    assert bool(est.occs.isnan().any()) and torch.equal(est.binaries, oracle.binaries)
    assert 0 < int(est.binaries.sum()) < est.binaries.numel()


def test_keep_visible_reads_the_mean_of_the_current_occs():
    """``alpha_thre`` is capped by ``occs.mean()`` of the grid as it is now: after an in-place
    write, a new tensor or ``load_state_dict`` (the cached mean follows ``occs``)."""
    est = _estimator(res=8, levels=1, p=1.0)
    o, d = _rays(64, 0)
    step = 0.05
    ri, ts, te, info = est.march(o, d, render_step_size=step)
    sigmas = torch.linspace(0.0, 8.0, ts.shape[0])
    alphas = 1 - torch.exp(-sigmas * (te - ts))

    def kept(alpha_thre):
        return int(est.keep_visible(ri, ts, te, info, sigmas=sigmas, early_stop_eps=0.0,
                                    alpha_thre=alpha_thre, return_mask=True)[3].sum())

    n = ts.shape[0]
    assert kept(0.1) == n  # occs all 0: the threshold is 0
    est.occs = torch.ones_like(est.occs)  # another tensor (of the same version, 0)
    assert kept(0.1) == int((alphas >= 0.1).sum()) < n
    est.occs = torch.zeros_like(est.occs)
    assert kept(0.1) == n
    est.occs.fill_(1.0)
    assert kept(0.1) == int((alphas >= 0.1).sum()) < n
    est.occs = torch.zeros_like(est.occs)
    assert kept(0.1) == n
    est.load_state_dict({**est.state_dict(), "occs": torch.full_like(est.occs, 0.05)})
    assert kept(0.1) == int((alphas >= 0.05).sum())
    est.occs[:] = -1.0  # a negative mean: no alpha test
    assert kept(0.1) == n
    assert kept(0.0) == n


def test_nerfacc_mark_invisible_cells():
    """nerfacc 0.5.3 tests/test_grid.py::test_mark_invisible_cells, with its exact counts."""
    levels, resolution, width, height = 4, 32, 100, 100
    fx, fy, cx, cy = width, height, width / 2, height / 2
    grid_estimator = nerfkern.OccGridEstimator(roi_aabb=torch.tensor(AABB), resolution=resolution, levels=levels)
    K = torch.tensor([[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]])
    pose = torch.tensor([[[-1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 2.5]]])
    grid_estimator.mark_invisible_cells(K, pose, width, height)
    assert (grid_estimator.occs == -1).sum() == 77660
    assert (grid_estimator.occs == 0).sum() == 53412
    with pytest.raises(ValueError, match=r"K must have shape \[n_cams, 3, 3\]"):
        grid_estimator.mark_invisible_cells(K[0], pose, width, height)
    with pytest.raises(ValueError, match=r"c2w must have shape"):
        grid_estimator.mark_invisible_cells(K, pose[:, :2], width, height)
    with pytest.raises(ValueError, match="width must be >= 1"):
        grid_estimator.mark_invisible_cells(K, pose, 0, height)


# ------------------------------------------------------------------------------ sampling


def test_nerfacc_sampling_with_min_max_distances(device):
    """nerfacc 0.5.3 tests/test_grid.py::test_sampling_with_min_max_distances."""
    torch.manual_seed(42)
    n_rays, levels, resolution, render_step_size, near_plane, far_plane = 64, 4, 32, 0.01, 0.15, 0.85
    rays_o = torch.rand((n_rays, 3), device=device) * 2 - 1.0
    rays_d = torch.rand((n_rays, 3), device=device)
    rays_d = rays_d / rays_d.norm(dim=-1, keepdim=True)
    aabb = torch.tensor([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0], device=device)
    binaries = torch.rand((levels, resolution, resolution, resolution), device=device) > 0.5
    t_min = torch.rand((n_rays,), device=device)
    t_max = t_min + torch.rand((n_rays,), device=device)
    grid_estimator = nerfkern.OccGridEstimator(roi_aabb=aabb, resolution=resolution, levels=levels).to(device)
    grid_estimator.binaries = binaries
    ray_indices, t_starts, t_ends = grid_estimator.sampling(rays_o=rays_o, rays_d=rays_d, near_plane=near_plane,
                                                            far_plane=far_plane, t_min=t_min, t_max=t_max,
                                                            render_step_size=render_step_size)
    assert t_starts.numel() > 0
    assert (t_starts >= (t_min[ray_indices] - render_step_size / 2)).all()
    assert (t_ends <= (t_max[ray_indices] + render_step_size / 2)).all()


@pytest.mark.parametrize("cone_angle, step", [(0.0, 0.02), (0.05, 0.01), (0.0, 0.0)])
def test_sampling_is_the_march_and_equals_the_twin(dtype, cone_angle, step):
    est = _estimator()
    twin = _estimator(reference.OccGridEstimator)
    o, d = _rays(40, 2, dtype)
    near, far = 0.1, 6.0
    ri, ts, te = est.sampling(o, d, near_plane=near, far_plane=far, render_step_size=step, cone_angle=cone_angle)
    iv, s, _ = nerfkern.traverse_grids(o, d, est.binaries, est.aabbs.to(dtype), torch.full((40,), near, dtype=dtype),
                                       torch.full((40,), far, dtype=dtype), step_size=step, cone_angle=cone_angle)
    assert torch.equal(ri, s.ray_indices) and torch.equal(ts, iv.vals[iv.is_left])
    assert torch.equal(te, iv.vals[iv.is_right]) and ts.dtype == dtype and ri.dtype == torch.int64
    for x, y in zip((ri, ts, te), twin.sampling(o, d, near_plane=near, far_plane=far, render_step_size=step,
                                                cone_angle=cone_angle)):
        assert torch.equal(x, y)
    # with a field: the visible samples, on both
    sigma_fn = _sigma_fn(o, d)
    for x, y in zip(est.sampling(o, d, sigma_fn=sigma_fn, render_step_size=max(step, 0.01)),
                    twin.sampling(o, d, sigma_fn=sigma_fn, render_step_size=max(step, 0.01))):
        assert torch.equal(x, y)


def _sigma_fn(o, d, scale=30.0):
    def sigma_fn(t_starts, t_ends, ray_indices):
        x = o[ray_indices] + d[ray_indices] * ((t_starts + t_ends) * 0.5)[:, None]
        return scale * torch.relu(0.8 - x.norm(dim=-1))

    return sigma_fn


def _by_ray(ri, n, *xs):
    counts = torch.bincount(ri, minlength=n)
    return [list(torch.split(x, counts.tolist())) for x in xs]


def test_sampling_stops_rays_once_opaque_and_drops_low_alpha():
    est = _estimator(res=16, levels=1, p=1.0)
    o, d = _rays(50, 3, torch.float64)
    step = 0.01
    sigma_fn = _sigma_fn(o, d)
    ri_all, ts_all, te_all = est.sampling(o, d, render_step_size=step)
    for eps in (1e-4, 0.1):
        ri, ts, te = est.sampling(o, d, sigma_fn=sigma_fn, render_step_size=step, early_stop_eps=eps)
        (all_ts, all_te, all_ri), (k_ts,) = _by_ray(ri_all, 50, ts_all, te_all, ri_all), _by_ray(ri, 50, ts)
        stopped = 0
        for r in range(50):
            sig = sigma_fn(all_ts[r], all_te[r], all_ri[r])
            tau = sig * (all_te[r] - all_ts[r])
            trans = torch.exp(-(torch.cumsum(tau, 0) - tau))
            keep = trans >= eps
            assert torch.equal(k_ts[r], all_ts[r][keep]), r
            if not bool(keep.all()):
                stopped += 1
                first = int((~keep).nonzero()[0])
                assert bool(keep[:first].all()) and not bool(keep[first:].any())  # a prefix: the ray stopped
        assert stopped > 5
    # alpha_thre, capped by occs.mean() as in nerfacc: occs all 0 disables it
    ri0, _, _ = est.sampling(o, d, sigma_fn=sigma_fn, render_step_size=step, early_stop_eps=0.0, alpha_thre=0.2)
    assert ri0.shape == ri_all.shape
    for mean_occ, thre in ((1.0, 0.2), (0.05, 0.2)):
        est.occs.fill_(mean_occ)
        ri, ts, te = est.sampling(o, d, sigma_fn=sigma_fn, render_step_size=step, early_stop_eps=0.0, alpha_thre=thre)
        alphas = 1 - torch.exp(-sigma_fn(ts_all, te_all, ri_all) * (te_all - ts_all))
        keep = alphas >= min(thre, mean_occ)
        assert torch.equal(ts, ts_all[keep]) and torch.equal(ri, ri_all[keep]) and 0 < int(keep.sum()) < keep.numel()
    # alpha_fn: the same rules on opacities
    est.occs.fill_(1.0)

    def alpha_fn(t_starts, t_ends, ray_indices):
        return 1 - torch.exp(-sigma_fn(t_starts, t_ends, ray_indices) * (t_ends - t_starts))

    got = est.sampling(o, d, alpha_fn=alpha_fn, render_step_size=step, early_stop_eps=1e-3, alpha_thre=0.05)
    want = est.sampling(o, d, sigma_fn=sigma_fn, render_step_size=step, early_stop_eps=1e-3, alpha_thre=0.05)
    assert torch.equal(got[0], want[0]) and torch.allclose(got[1], want[1])


def test_sampling_options_and_errors():
    est = _estimator()
    o, d = _rays(30, 4)
    torch.manual_seed(5)
    a = est.sampling(o, d, render_step_size=0.02, stratified=True)
    torch.manual_seed(5)
    b = est.sampling(o, d, render_step_size=0.02, stratified=True)
    c = est.sampling(o, d, render_step_size=0.02)
    assert all(torch.equal(x, y) for x, y in zip(a, b)) and not torch.equal(a[1][:10], c[1][:10])
    x = o[a[0]] + d[a[0]] * ((a[1] + a[2]) / 2)[:, None]
    assert bool(query(x, est.binaries, torch.tensor(AABB))[0].all())
    assert [t.shape for t in est.sampling(o[:0], d[:0], sigma_fn=_sigma_fn(o, d))] == [(0,)] * 3
    empty = nerfkern.OccGridEstimator(AABB, resolution=4)
    assert empty.sampling(o, d, sigma_fn=lambda *a: 1 / 0)[0].numel() == 0  # no samples: the field is not called
    with pytest.raises(ValueError, match=r"sigmas from sigma_fn must have shape \[n_samples\]"):
        est.sampling(o, d, sigma_fn=lambda ts, te, ri: ts[:, None])
    with pytest.raises(TypeError, match="sigma_fn must be callable"):
        est.sampling(o, d, sigma_fn=3)
    with pytest.raises(ValueError, match="early_stop_eps must be >= 0"):
        est.sampling(o, d, early_stop_eps=-1.0)
    with pytest.raises(ValueError, match=r"t_min must be a tensor of shape \[n_rays=30\]"):
        est.sampling(o, d, t_min=torch.zeros(3))
    with pytest.raises(ValueError, match=r"rays_o must have shape \[n_rays, 3\]"):
        est.sampling(o[:, :2], d)
    with pytest.raises(ValueError, match="cone_angle must be >= 0"):
        est.sampling(o, d, cone_angle=-1.0)


# ----------------------------------------------------------------------------- rendering


def _field(seed, dtype, n_params=4):
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(n_params, generator=g, dtype=dtype).requires_grad_()
    return w


def _rgb_sigma_fn(w):
    def fn(t_starts, t_ends, ray_indices):
        m = (t_starts + t_ends) * 0.5
        rgb = torch.sigmoid(torch.stack([m * w[0], m * w[1] + w[2], -m], -1))
        return rgb, torch.nn.functional.softplus(w[3] * m + 1.0) * 3.0

    return fn


def _rgb_alpha_fn(w):
    def fn(t_starts, t_ends, ray_indices):
        rgb, sigma = _rgb_sigma_fn(w)(t_starts, t_ends, ray_indices)
        return rgb, 1 - torch.exp(-sigma * (t_ends - t_starts))

    return fn


def _packed_samples(dtype, seed=6):
    g = torch.Generator().manual_seed(seed)
    counts = torch.tensor([3, 0, 5, 1, 7, 0, 4])
    ri = torch.repeat_interleave(torch.arange(7), counts)
    deltas = torch.rand(int(counts.sum()), generator=g, dtype=dtype) * 0.3
    ts = torch.cat([torch.cumsum(x, 0) - x for x in torch.split(deltas, counts.tolist())]) + 1.0
    return ts, ts + deltas, ri, 7


@pytest.mark.parametrize("path", ["sigma", "alpha"])
@pytest.mark.parametrize("layout", ["packed", "batched", "leading"])
def test_rendering_matches_its_twin_with_gradients(dtype, path, layout):
    if layout == "packed":
        ts, te, ri, n = _packed_samples(dtype)
        kw = dict(ray_indices=ri, n_rays=n)
    else:
        g = torch.Generator().manual_seed(7)
        d = torch.rand(6, 9, generator=g, dtype=dtype) * 0.2
        ts = torch.cumsum(d, -1) - d
        te = ts + d
        if layout == "leading":
            ts, te = ts.reshape(2, 3, 9), te.reshape(2, 3, 9)
        kw = {}
    bkgd = torch.tensor([0.2, 0.5, 1.0], dtype=dtype, requires_grad=True)
    fn = _rgb_sigma_fn if path == "sigma" else _rgb_alpha_fn
    w1, w2 = _field(8, dtype), _field(8, dtype)
    key = "rgb_sigma_fn" if path == "sigma" else "rgb_alpha_fn"
    got = nerfkern.volrend.rendering(ts, te, render_bkgd=bkgd, **{key: fn(w1)}, **kw)
    want = reference.volrend.rendering(ts, te, render_bkgd=bkgd, **{key: fn(w2)}, **kw)
    lead = (7,) if layout == "packed" else ts.shape[:-1]
    for name, x, y, dim in zip(("colors", "opacities", "depths"), got[:3], want[:3], (3, 1, 1)):
        assert x.shape == (*lead, dim)
        assert_close(x, y, name=name)
    extras = got[3]
    assert set(extras) == set(want[3]) and sorted(extras) == sorted(want[3])
    for k in want[3]:
        assert_close(extras[k], want[3][k], name=k)
    cot = [torch.randn(x.shape, generator=torch.Generator().manual_seed(9), dtype=dtype) for x in got[:3]]
    loss = sum((x * c).sum() for x, c in zip(got[:3], cot)) + extras["weights"].pow(2).sum()
    loss_t = sum((x * c).sum() for x, c in zip(want[:3], cot)) + want[3]["weights"].pow(2).sum()
    g_got = torch.autograd.grad(loss, [w1, bkgd])
    g_want = torch.autograd.grad(loss_t, [w2, bkgd])
    for a, b in zip(g_got, g_want):
        assert_close(a, b, tol=None if dtype == torch.float64 else nerfkern.testing.Tolerance(1e-4, 1e-5))


def test_rendering_gradcheck_float64():
    ts, te, ri, n = _packed_samples(torch.float64, seed=10)
    bkgd = torch.rand(3, dtype=torch.float64, requires_grad=True)
    for fn_name, make in (("rgb_sigma_fn", _rgb_sigma_fn), ("rgb_alpha_fn", _rgb_alpha_fn)):
        def f(w, b, ts_, te_):
            out = nerfkern.volrend.rendering(ts_, te_, ri, n, render_bkgd=b, **{fn_name: make(w)})
            return out[0], out[1], out[2], out[3]["weights"]

        assert gradcheck(f, (_field(11, torch.float64), bkgd, ts.clone().requires_grad_(), te.clone().requires_grad_()))


def test_nerfacc_rendering():
    """nerfacc 0.5.3 tests/test_rendering.py::test_rendering (on the CPU), plus its
    weight identities, checked on the outputs."""
    def rgb_sigma_fn(t_starts, t_ends, ray_indices):
        return torch.stack([t_starts] * 3, dim=-1), t_starts

    ray_indices = torch.tensor([0, 2, 2, 2, 2], dtype=torch.int64)
    sigmas = torch.rand((ray_indices.shape[0],))
    t_starts = torch.rand_like(sigmas).sort().values
    t_ends = t_starts + torch.rand_like(sigmas) + 1.0
    colors, opacities, depths, extras = nerfkern.volrend.rendering(t_starts, t_ends, ray_indices=ray_indices, n_rays=3,
                                                                   rgb_sigma_fn=rgb_sigma_fn)
    assert colors.shape == (3, 3) and opacities.shape == (3, 1) and depths.shape == (3, 1)
    assert bool((colors[1] == 0).all()) and opacities[1].item() == 0 and depths[1].item() == 0
    w = extras["weights"]
    assert torch.allclose(w, extras["trans"] * extras["alphas"])
    assert torch.allclose(opacities[:, 0], torch.zeros(3).index_add(0, ray_indices, w))
    assert list(extras) == ["weights", "alphas", "trans", "sigmas", "rgbs"]  # nerfacc's order
    assert isinstance(extras.copy(), dict) and set(extras.copy()) == set(extras)


def test_rendering_empty_and_errors():
    called = []

    def fn(ts, te, ri):
        called.append(1)
        return torch.ones(ts.shape[0], 3), torch.ones_like(ts)

    e = torch.zeros(0)
    colors, opacities, depths, extras = nerfkern.volrend.rendering(e, e, torch.zeros(0, dtype=torch.int64), 4,
                                                                   rgb_sigma_fn=fn, render_bkgd=torch.ones(3))
    assert not called and colors.shape == (4, 3) and torch.equal(colors, torch.ones(4, 3))
    assert torch.equal(opacities, torch.zeros(4, 1)) and extras["rgbs"].shape == (0, 3)
    ts, te, ri, n = _packed_samples(torch.float32)
    with pytest.raises(ValueError, match="At least one of `rgb_sigma_fn` and `rgb_alpha_fn`"):
        nerfkern.volrend.rendering(ts, te, ri, n)
    with pytest.raises(ValueError, match="t_starts, t_ends and ray_indices must have the same shape"):
        nerfkern.volrend.rendering(ts, te, ri[:-1], n, rgb_sigma_fn=fn)
    with pytest.raises(ValueError, match=r"sigmas from rgb_sigma_fn must have the shape of t_starts"):
        nerfkern.volrend.rendering(ts, te, ri, n, rgb_sigma_fn=lambda a, b, c: (torch.ones(a.shape[0], 3), a[:-1]))
    with pytest.raises(ValueError, match=r"rgbs from rgb_alpha_fn must have shape"):
        nerfkern.volrend.rendering(ts, te, ri, n, rgb_alpha_fn=lambda a, b, c: (torch.ones(a.shape[0], 4), a))
    with pytest.raises(ValueError, match=r"render_bkgd must have shape \[3\]"):
        nerfkern.volrend.rendering(ts, te, ri, n, rgb_sigma_fn=fn, render_bkgd=torch.ones(1, 3))
    with pytest.raises(TypeError, match="mixed dtypes"):
        nerfkern.volrend.rendering(ts, te.double(), ri, n, rgb_sigma_fn=fn)


def test_render_through_the_grid_matches_a_dense_render():
    """End to end: the grid learnt in warm-up from a ball's density, sampling with early
    stopping, and rendering give the colours and opacities of a render of the same field
    at every step of the same lattice (skipped space and stopped tails carry ~no weight)."""
    torch.manual_seed(12)
    est = nerfkern.OccGridEstimator(AABB, resolution=32, levels=1)
    centre, radius = torch.tensor([0.2, -0.1, 0.0], dtype=torch.float64), 0.5

    def density(x):
        return 40.0 * torch.sigmoid((radius - (x - centre).norm(dim=-1)) * 60.0)

    step = 2 * math.sqrt(3) / 256
    for k in range(8):  # warm-up updates, each at one random point per cell (the EMA keeps the max)
        est.update_every_n_steps(16 * k, lambda x: (density(x.double()) * step).float()[:, None], occ_thre=1e-3)
    assert 0.02 < est.binaries.float().mean().item() < 0.2
    o, d = _rays(400, 13, torch.float64)

    def rgb_sigma_fn(t_starts, t_ends, ray_indices):
        x = o[ray_indices] + d[ray_indices] * ((t_starts + t_ends) * 0.5)[:, None]
        return torch.sigmoid(x * 3.0), density(x)

    ri, ts, te = est.sampling(o, d, sigma_fn=lambda a, b, c: rgb_sigma_fn(a, b, c)[1], render_step_size=step,
                              early_stop_eps=1e-4)
    colors, opacities, depths, _ = nerfkern.volrend.rendering(ts, te, ri, 400, rgb_sigma_fn=rgb_sigma_fn,
                                                              render_bkgd=torch.ones(3, dtype=torch.float64))
    t = torch.arange(0.0, 6.0, step, dtype=torch.float64)  # the march's step lattice, every step
    dense = reference.volrend.rendering(t[:-1].expand(400, -1), t[1:].expand(400, -1),
                                        rgb_sigma_fn=lambda a, b, c: _rows(rgb_sigma_fn, a, b),
                                        render_bkgd=torch.ones(3, dtype=torch.float64))
    hit = dense[1][:, 0] > 0.5
    assert 50 < int(hit.sum()) < 350
    # measured 0.011, 0.016, 0.0013: what the grid's one random point per cell and update
    # misses at the ball's soft edge
    assert (colors - dense[0]).abs().max().item() < 0.03
    assert (opacities - dense[1]).abs().max().item() < 0.03
    assert (depths[hit] - dense[2][hit]).abs().max().item() < 0.01
    assert ts.numel() < 0.3 * 400 * 6.0 / step  # most of the ray was skipped


def _rows(fn, a, b):
    n, s = a.shape
    ri = torch.arange(n).repeat_interleave(s)
    rgb, sigma = fn(a.reshape(-1), b.reshape(-1), ri)
    return rgb.reshape(n, s, 3), sigma.reshape(n, s)


# --------------------------------------------------------------------------------- API


def test_twins_have_the_same_signatures():
    assert inspect.signature(nerfkern.volrend.rendering) == inspect.signature(reference.volrend.rendering)
    assert inspect.signature(nerfkern.OccGridEstimator) == inspect.signature(reference.OccGridEstimator)
    for name in ("sampling", "update_every_n_steps", "mark_invisible_cells"):
        assert inspect.signature(getattr(nerfkern.OccGridEstimator, name)) == inspect.signature(
            getattr(reference.OccGridEstimator, name))
    assert issubclass(reference.OccGridEstimator, nerfkern.OccGridEstimator)
    assert nerfkern.RayIntervals is nerfkern.data_specs.RayIntervals


@pytest.mark.parametrize("module", [nerfkern.estimators.occ_grid, nerfkern.volrend])
def test_docstring_examples_run(module):
    result = doctest.testmod(module, extraglobs={"torch": torch, **{n: getattr(module, n) for n in module.__all__}},
                             optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0 and result.attempted > 0


def test_reference_grid_and_estimator_stay_free_of_warp():
    code = ("import sys; sys.modules['warp'] = None\n"
            "import torch, nerfkern.reference as r, nerfkern.reference.volrend as v\n"
            "est = r.OccGridEstimator([-1.0, -1, -1, 1, 1, 1], resolution=4)\n"
            "est.binaries[:] = True\n"
            "ri, ts, te = est.sampling(torch.tensor([[-3.0, 0.1, 0.1]]), torch.tensor([[1.0, 0.0, 0.0]]),\n"
            "                          render_step_size=0.5)\n"
            "out = v.rendering(ts, te, ri, 1, rgb_sigma_fn=lambda a, b, c: (torch.ones(a.shape[0], 3), a * 0 + 1))\n"
            "print(ts.numel(), round(out[1].item(), 6))\n"
            "assert 'nerfkern.kernels' not in sys.modules")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    n, opacity = out.stdout.split()
    assert int(n) == 4 and abs(float(opacity) - (1 - math.exp(-2.0))) < 1e-6


# ------------------------------------------------- march + keep_visible (nerfkern extension)


@pytest.mark.parametrize("cls", [nerfkern.OccGridEstimator, reference.OccGridEstimator])
def test_sampling_is_march_then_keep_visible(cls):
    """``sampling`` is exactly ``march`` followed by ``keep_visible`` on the callback's values,
    so a caller can evaluate the field between the two itself (and count what was marched)."""
    est = _estimator(cls, res=16, levels=1, p=0.8)
    est.occs.fill_(0.5)
    o, d = _rays(40, 7, torch.float64)
    sigma_fn = _sigma_fn(o, d)
    kw = dict(render_step_size=0.01, early_stop_eps=1e-2, alpha_thre=0.05)
    torch.manual_seed(3)
    want = est.sampling(o, d, sigma_fn=sigma_fn, stratified=True, **kw)
    torch.manual_seed(3)
    ri, ts, te, info = est.march(o, d, render_step_size=0.01, stratified=True)
    assert info.shape == (40, 2) and int(info[:, 1].sum()) == ts.shape[0] > want[1].shape[0] > 0
    got = est.keep_visible(ri, ts, te, info, sigmas=sigma_fn(ts, te, ri), early_stop_eps=1e-2, alpha_thre=0.05)
    assert all(torch.equal(a, b) for a, b in zip(got, want))
    alphas = 1 - torch.exp(-sigma_fn(ts, te, ri) * (te - ts))
    by_alpha = est.keep_visible(ri, ts, te, info, alphas=alphas, early_stop_eps=1e-2, alpha_thre=0.05)
    assert torch.equal(by_alpha[0], want[0]) and torch.allclose(by_alpha[1], want[1])
    with pytest.raises(ValueError, match="exactly one of sigmas and alphas"):
        est.keep_visible(ri, ts, te, info)
    with pytest.raises(ValueError, match="early_stop_eps"):
        est.keep_visible(ri, ts, te, info, sigmas=sigma_fn(ts, te, ri), early_stop_eps=-1.0)
    with pytest.raises(ValueError, match="t_min must be a tensor"):
        est.march(o, d, t_min=torch.zeros(3))
