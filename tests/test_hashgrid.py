"""hash_grid_encoding: a definitional oracle, the twin, golden rows, accuracy, gradients, determinism,
validation, HashGridEncoding."""

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import nerfkern
import nerfkern.reference as reference
from nerfkern import _launch
from nerfkern import hashgrid as HG
from nerfkern.reference import hashgrid as RHG
from nerfkern.testing import assert_close

M32 = 2**32


# --------------------------------------------------------------------------- the oracle


def oracle(x, table, base_resolution, per_level_scale):
    """The issue's definition, one point, level and corner at a time in Python floats/ints."""
    n_levels, table_size, n_features = table.shape
    t = table.double().tolist()
    out = []
    for px in x.double().tolist():
        row_out = []
        for level in range(n_levels):
            res = math.floor(base_resolution * per_level_scale**level)
            i0, fr = [], []
            for v in px:
                v = min(max(v, 0.0), 1.0)
                p = v * res
                i = min(math.floor(p), res - 1)
                i0.append(i)
                fr.append(p - i)
            acc = [0.0] * n_features
            for dz in (0, 1):
                for dy in (0, 1):
                    for dx in (0, 1):
                        vx, vy, vz = i0[0] + dx, i0[1] + dy, i0[2] + dz
                        if (res + 1) ** 3 <= table_size:
                            row = vx + vy * (res + 1) + vz * (res + 1) ** 2
                        else:
                            row = ((vx * 1) % M32 ^ (vy * 2654435761) % M32 ^ (vz * 805459861) % M32) % table_size
                        w = 1.0
                        for d, f in zip((dx, dy, dz), fr):
                            w *= f if d else 1.0 - f
                        for k in range(n_features):
                            acc[k] += w * t[level][row][k]
            row_out += acc
        out.append(row_out)
    return torch.tensor(out, dtype=torch.float64).reshape(x.shape[0], n_levels * n_features)


def _table(n_levels, log2_t, n_features, dtype=torch.float64, device="cpu", seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n_levels, 2**log2_t, n_features, generator=g, dtype=torch.float64).to(device=device, dtype=dtype)


def _points(n, dtype=torch.float64, device="cpu", seed=0, low=0.0, high=1.0):
    g = torch.Generator().manual_seed(seed)
    return (low + (high - low) * torch.rand(n, 3, generator=g, dtype=torch.float64)).to(device=device, dtype=dtype)


# (L, log2 T, F, base, scale): each has dense and hashed levels in one table, except where noted
CONFIGS = [
    (4, 10, 2, 4, 2.0),     # N = 4, 8 dense ((N+1)^3 <= 1024), 16, 32 hashed
    (3, 6, 1, 2, 1.7),      # N = 2, 3 dense, 4 hashed (125 > 64)
    (5, 11, 4, 3, 1.5),     # N = 3, 4, 6, 10 dense (1331 <= 2048), 15 hashed
    (2, 3, 3, 1, 1.0),      # N = 1: both levels dense, T = 8 exactly (N+1)^3
    (2, 0, 2, 1, 1.0),      # T = 1: every corner hashes to row 0
    (16, 17, 2, 16, 1.3819),  # Instant-NGP's shape (T = 2^17): 4 dense levels, 12 hashed
]


def _dense_hashed(cfg):
    n_levels, log2_t, _, base, scale = cfg
    res = HG.level_resolutions(n_levels, base, scale)
    return sum((r + 1) ** 3 <= 2**log2_t for r in res), sum((r + 1) ** 3 > 2**log2_t for r in res)


def test_configs_mix_dense_and_hashed_levels():
    mixed = [cfg for cfg in CONFIGS if all(_dense_hashed(cfg))]
    assert len(mixed) >= 4
    assert _dense_hashed(CONFIGS[5]) == (4, 12)


@pytest.mark.parametrize("cfg", CONFIGS[:5])
def test_twin_matches_definitional_oracle(cfg):
    n_levels, log2_t, n_features, base, scale = cfg
    table = _table(n_levels, log2_t, n_features)
    x = torch.cat([_points(30, seed=1, low=-0.2, high=1.2), torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0],
                                                                          [0.5, 0.25, 1.0], [1 / 3, 2 / 3, 0.0]],
                                                                         dtype=torch.float64)])
    want = oracle(x, table, base, scale)
    assert_close(reference.hash_grid_encoding(x, table, base, scale), want, torch.float64)
    assert_close(nerfkern.hash_grid_encoding(x, table, base, scale), want, torch.float64)


# ---------------------------------------------------------------------------- golden rows


def test_golden_rows_on_vertices():
    """A point on a grid vertex reads exactly one row (weight 1): dense and hashed, by hand."""
    table = torch.arange(2 * 128 * 1, dtype=torch.float64).reshape(2, 128, 1)
    # level 0: N = 4, (4+1)^3 = 125 <= 128 dense; level 1: N = 8, 729 > 128 hashed
    assert HG.level_resolutions(2, 4, 2.0) == [4, 8]
    x = torch.tensor([[0.25, 0.5, 0.75]], dtype=torch.float64)  # level 0 vertex (1, 2, 3)
    assert nerfkern.hash_grid_encoding(x, table, 4, 2.0)[0, 0].item() == 1 + 2 * 5 + 3 * 25
    x1 = torch.tensor([[0.125, 0.25, 0.375]], dtype=torch.float64)  # level 1 vertex (1, 2, 3)
    assert (2 * 2654435761) % M32 == 1013904226 and 3 * 805459861 == 2416379583
    assert (1 ^ 1013904226 ^ 2416379583) % 128 == 92
    assert nerfkern.hash_grid_encoding(x1, table, 4, 2.0)[0, 1].item() == 128 + 92


def test_golden_interpolation_and_faces():
    """Hand-computed trilinear values, the last cell at x = 1, and the clamp outside [0, 1]."""
    table = torch.arange(8, dtype=torch.float64).reshape(1, 8, 1)  # N = 1: row = dx + 2 dy + 4 dz
    enc = lambda pts: nerfkern.hash_grid_encoding(torch.tensor(pts, dtype=torch.float64), table, 1, 1.0)[:, 0]  # noqa: E731
    got = enc([[0.5, 0.0, 1.0], [0.25, 0.5, 0.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [2.0, -3.0, 0.5],
               [0.5, 0.5, 0.5]]).tolist()
    assert got == [4.5, 1.25, 7.0, 0.0, 3.0, 3.5]


def test_level_resolutions_in_float64():
    assert HG.level_resolutions(4, 16, 1.5) == [16, 24, 36, 54]
    assert HG.level_resolutions(3, 5, 0.5) == [5, 2, 1]
    b = 3 ** (1 / 3)  # 2 * b**3 is 5.999999999999999 in float64: floor gives 5
    assert 2 * b**3 < 6 and HG.level_resolutions(4, 2, b) == [2, 2, 4, 5]
    for args in ((16, 16, 1.3819), (8, 3, 2.0), (12, 7, 1.26)):
        assert HG.level_resolutions(*args) == RHG.level_resolutions(*args)


# ------------------------------------------------------------------------- op vs twin


@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: "L{}T{}F{}b{}s{}".format(*c))
def test_matches_twin(device, dtype, cfg):
    n_levels, log2_t, n_features, base, scale = cfg
    n = 2000 if n_levels == 16 else 300
    table = _table(n_levels, log2_t, n_features, dtype, device)
    x = _points(n, dtype, device, seed=3, low=-0.1, high=1.1)
    got = nerfkern.hash_grid_encoding(x, table, base, scale)
    want = reference.hash_grid_encoding(x.double(), table.double(), base, scale)
    assert got.shape == (n, n_levels * n_features) and got.dtype == dtype and got.device == x.device
    if dtype == torch.float64:
        assert torch.equal(got, want)  # same operations in the same order
    else:
        _assert_float32_bound(got, want, table)


def _assert_float32_bound(got, want, table):
    """The documented float32 bound: ``|err| <= 2^-20 max |table[l]|`` per level (nine roundings
    of 2^-24: eight weights and products summed in order, each weight rounded once)."""
    n_levels, _, n_features = table.shape
    scale = table.detach().double().abs().amax(dim=(1, 2)).repeat_interleave(n_features).cpu()
    err = (got.detach().double().cpu() - want.detach().cpu()).abs()
    assert bool((err <= 2.0**-20 * scale).all()), (err / scale).max().item()


def test_float32_error_bound_measured():
    table = _table(16, 14, 2, torch.float32, seed=5)
    x = _points(20000, torch.float32, seed=6)
    got = nerfkern.hash_grid_encoding(x, table, 16, 1.3819)
    want = reference.hash_grid_encoding(x.double(), table.double(), 16, 1.3819)
    _assert_float32_bound(got, want, table)
    ratio = ((got.double() - want).abs() / table.double().abs().max()).max().item()
    assert ratio < 2.0**-21  # measured 1.8e-7 (about 3 float32 roundings)


@given(n=st.integers(0, 60), n_levels=st.integers(1, 6), log2_t=st.integers(0, 12), n_features=st.integers(1, 5),
       base=st.integers(1, 40), scale=st.floats(0.8, 2.5), seed=st.integers(0, 2**16))
def test_matches_twin_property(n, n_levels, log2_t, n_features, base, scale, seed):
    res = HG.level_resolutions(n_levels, base, scale)
    if min(res) < 1:
        return
    table = _table(n_levels, log2_t, n_features, seed=seed)
    x = _points(n, seed=seed + 1, low=-0.3, high=1.3)
    got = nerfkern.hash_grid_encoding(x, table, base, scale)
    assert torch.equal(got, reference.hash_grid_encoding(x, table, base, scale))
    got32 = nerfkern.hash_grid_encoding(x.float(), table.float(), base, scale)
    _assert_float32_bound(got32, reference.hash_grid_encoding(x.float().double(), table.float().double(), base,
                                                               scale), table.float())


def test_points_on_vertices_faces_and_bounds():
    """Every coordinate on a vertex of some level, at 0 and at 1, and outside (clamped)."""
    n_levels, base, scale = 4, 4, 2.0  # N = 4, 8, 16, 32: vertices k / 32 hit every level's faces
    table = _table(n_levels, 10, 2)
    ks = torch.arange(0, 33, dtype=torch.float64) / 32
    g = torch.Generator().manual_seed(0)
    x = ks[torch.randint(0, 33, (200, 3), generator=g)]
    x = torch.cat([x, torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [-1e-9, 1 + 1e-9, 0.5], [-5.0, 7.0, 1.0]],
                                   dtype=torch.float64)])
    want = oracle(x, table, base, scale)
    assert_close(nerfkern.hash_grid_encoding(x, table, base, scale), want, torch.float64)
    clamped = nerfkern.hash_grid_encoding(x.clamp(0, 1), table, base, scale)
    assert torch.equal(nerfkern.hash_grid_encoding(x, table, base, scale), clamped)


def test_non_finite_points_stay_in_bounds():
    table = _table(3, 6, 2)
    x = torch.tensor([[float("nan"), 0.5, 0.5], [float("inf"), -float("inf"), 0.5], [0.5, 0.5, 0.5]],
                     dtype=torch.float64)
    out = nerfkern.hash_grid_encoding(x, table, 2, 2.0)
    assert torch.isnan(out[0]).all()
    assert torch.equal(out[1], nerfkern.hash_grid_encoding(x[1:2].clamp(0, 1), table, 2, 2.0)[0])
    assert torch.equal(out[2], reference.hash_grid_encoding(x[2:], table, 2, 2.0)[0])


def test_empty_and_non_contiguous_inputs():
    table = _table(3, 8, 2)
    assert nerfkern.hash_grid_encoding(torch.zeros(0, 3, dtype=torch.float64), table, 4, 2.0).shape == (0, 6)
    x = _points(40, seed=2).repeat(1, 2)[:, ::2]  # [40, 3] with stride 2
    t = _table(3, 8, 4)[:, :, 1::2]  # [3, 256, 2], non-contiguous
    assert not x.is_contiguous() and not t.is_contiguous()
    assert torch.equal(nerfkern.hash_grid_encoding(x, t, 4, 2.0), reference.hash_grid_encoding(x, t, 4, 2.0))


# ------------------------------------------------------------------------------ gradients


def _away_from_faces(x, res, margin=1e-3):
    """Rows of ``x`` whose every coordinate sits at least ``margin`` (in cells) from a cell face
    at every resolution (finite differences must not cross a face)."""
    keep = torch.ones(x.shape[0], dtype=torch.bool)
    for r in res:
        frac = (x * r) - torch.floor(x * r)
        keep &= ((frac > margin) & (frac < 1 - margin)).all(-1)
    return x[keep]


def test_gradcheck_table_and_x():
    n_levels, log2_t, n_features, base, scale = 4, 8, 2, 3, 1.6  # N = 3, 4, 7, 12: dense and hashed
    res = HG.level_resolutions(n_levels, base, scale)
    assert _dense_hashed((n_levels, log2_t, n_features, base, scale)) == (2, 2)
    x = _away_from_faces(_points(40, seed=7, low=0.02, high=0.98), res)[:12].requires_grad_()
    assert x.shape[0] == 12
    table = _table(n_levels, log2_t, n_features, seed=8).requires_grad_()
    f = lambda a, t: nerfkern.hash_grid_encoding(a, t, base, scale)  # noqa: E731
    assert torch.autograd.gradcheck(f, (x, table), eps=1e-6, atol=1e-8, rtol=1e-6)


def test_gradcheck_table_with_collisions():
    """T = 4: every level hashes many corners into four rows (collisions within a point too)."""
    x = _points(10, seed=9).requires_grad_(False)
    table = _table(3, 2, 3, seed=10).requires_grad_()
    assert torch.autograd.gradcheck(lambda t: nerfkern.hash_grid_encoding(x, t, 5, 1.5), (table,), eps=1e-6,
                                    atol=1e-8, rtol=1e-6)


@pytest.mark.parametrize("cfg", CONFIGS[:5])
def test_gradients_match_twin(device, dtype, cfg):
    n_levels, log2_t, n_features, base, scale = cfg
    x0 = _points(257, torch.float64, seed=11, low=-0.1, high=1.1)
    t0 = _table(n_levels, log2_t, n_features, seed=12)
    g = torch.Generator().manual_seed(13)
    cot = torch.randn(257, n_levels * n_features, generator=g, dtype=torch.float64)
    x, t = x0.to(device, dtype).requires_grad_(), t0.to(device, dtype).requires_grad_()
    gx, gt = torch.autograd.grad(nerfkern.hash_grid_encoding(x, t, base, scale), (x, t), cot.to(device, dtype))
    xr, tr = x0.clone().requires_grad_(), t0.clone().requires_grad_()
    wx, wt = torch.autograd.grad(reference.hash_grid_encoding(xr, tr, base, scale), (xr, tr), cot)
    if dtype == torch.float64 and x.device.type == "cpu":
        assert torch.equal(gt, wt)  # every row sums in point order, as index_add does here
    assert_close(gt, wt, dtype, name="table gradient")
    assert_close(gx, wx, dtype, name="x gradient")


def test_x_gradient_zero_where_clamped_and_passes_at_bounds():
    table = _table(3, 8, 2, seed=14)
    x = torch.tensor([[-0.5, 0.3, 1.5], [0.0, 1.0, 0.4], [0.2, -1e-12, 1.0 + 1e-12]], dtype=torch.float64,
                     requires_grad=True)
    out = nerfkern.hash_grid_encoding(x, table, 4, 2.0)
    (gx,) = torch.autograd.grad(out, x, torch.ones_like(out))
    xr = x.detach().clone().requires_grad_()
    (wx,) = torch.autograd.grad(reference.hash_grid_encoding(xr, table, 4, 2.0), xr, torch.ones_like(out))
    assert_close(gx, wx, torch.float64)
    assert gx[0, 0] == 0 and gx[0, 2] == 0 and gx[0, 1] != 0
    assert gx[1, 0] != 0 and gx[1, 1] != 0  # at exactly 0 and 1 the clamp passes the gradient
    assert gx[2, 1] == 0 and gx[2, 2] == 0


def test_many_colliding_points():
    """4096 copies of two points: every row's gradient is a long sum; it must equal the twin's
    (same order) and the closed form count * w * g."""
    table = _table(4, 10, 2, seed=15).requires_grad_()
    p = torch.tensor([[0.3, 0.61, 0.17], [0.71, 0.05, 0.9]], dtype=torch.float64)
    x = p.repeat(2048, 1)
    cot = torch.ones(4096, 8, dtype=torch.float64)
    (gt,) = torch.autograd.grad(nerfkern.hash_grid_encoding(x, table, 4, 2.0), table, cot)
    (wt,) = torch.autograd.grad(reference.hash_grid_encoding(x, table, 4, 2.0), table, cot)
    assert torch.equal(gt, wt)
    (one,) = torch.autograd.grad(nerfkern.hash_grid_encoding(p, table, 4, 2.0), table, torch.ones(2, 8,
                                                                                                  dtype=torch.float64))
    assert_close(gt, 2048 * one, torch.float64)
    assert gt.abs().sum() > 0


def test_only_x_or_only_table_requires_grad():
    table = _table(3, 8, 2, seed=16)
    x = _points(50, seed=17)
    xg = x.clone().requires_grad_()
    nerfkern.hash_grid_encoding(xg, table, 4, 2.0).square().sum().backward()
    assert xg.grad is not None and xg.grad.abs().sum() > 0
    tg = table.clone().requires_grad_()
    nerfkern.hash_grid_encoding(x, tg, 4, 2.0).square().sum().backward()
    assert tg.grad is not None and tg.grad.abs().sum() > 0


# ----------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("runner", ["openmp", "pool"])
def test_table_gradient_bitwise_identical_for_every_thread_count(monkeypatch, runner):
    monkeypatch.setattr(_launch, "MIN_SAMPLES_PER_CHUNK", 1)  # force chunking even at this size
    if runner == "pool":
        monkeypatch.setattr(_launch, "_team", None)
    elif _launch._get_team() is None:
        pytest.skip("torch does not run on GNU OpenMP here: CPU chunks use the thread pool")
    table = _table(7, 9, 2, torch.float32, seed=18).requires_grad_()
    x = _points(3000, torch.float32, seed=19).requires_grad_()
    cot = torch.randn(3000, 14, generator=torch.Generator().manual_seed(20))
    results = []
    old = torch.get_num_threads()
    try:
        for threads in (1, 2, 3, 7):
            torch.set_num_threads(threads)
            out = nerfkern.hash_grid_encoding(x, table, 6, 1.7)
            results.append([out, *torch.autograd.grad(out, (x, table), cot)])
    finally:
        torch.set_num_threads(old)
    for other in results[1:]:
        for a, b in zip(results[0], other):
            assert torch.equal(a, b)


@pytest.mark.parametrize("n_features", [2, 3])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_every_table_gradient_strategy_gives_the_same_bits(monkeypatch, dtype, n_features):
    """levels (the CPU kernel), sorted (the CUDA deterministic path) and atomic (one CPU thread)
    all sum each row in (point, corner) order."""
    table = _table(5, 7, n_features, dtype, seed=21).requires_grad_()
    x = _points(2500, dtype, seed=22, low=-0.05, high=1.05)
    cot = torch.randn(2500, 5 * n_features, generator=torch.Generator().manual_seed(23), dtype=torch.float64).to(dtype)
    grads = {}
    for strategy in ("levels", "sorted", "atomic"):
        monkeypatch.setattr(HG, "_TABLE_GRAD_STRATEGY", strategy)
        for deterministic in (True, False):
            out = nerfkern.hash_grid_encoding(x, table, 3, 1.9, deterministic=deterministic)
            (grads[strategy, deterministic],) = torch.autograd.grad(out, table, cot)
    first = grads["levels", True]
    assert first.abs().sum() > 0
    for key, g in grads.items():
        assert torch.equal(g, first), key


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_prefetch_gives_the_same_bits(monkeypatch, dtype):
    """The CPU kernels' prefetch (forward and table gradient) is only a hint: forced on at every
    table size and off at every size, the outputs and both gradients are bitwise equal."""
    table = _table(6, 9, 2, dtype, seed=27).requires_grad_()
    x = _points(1500, dtype, seed=28, low=-0.05, high=1.05).requires_grad_()
    cot = torch.randn(1500, 12, generator=torch.Generator().manual_seed(29), dtype=torch.float64).to(dtype)
    results, distances = [], []
    for least in (0, 1 << 40):
        monkeypatch.setattr(HG, "PREFETCH_MIN_LEVEL_BYTES", least)
        monkeypatch.setattr(HG, "PREFETCH_MIN_LEVEL_BYTES_FORWARD", least)
        distances.append((HG._prefetch(table.detach()), HG._prefetch(table.detach(), forward=True)))
        out = nerfkern.hash_grid_encoding(x, table, 5, 1.6)
        results.append([out, *torch.autograd.grad(out, (x, table), cot)])
    assert distances == [(HG.PREFETCH_DISTANCE,) * 2, (0, 0)]
    for a, b in zip(*results):
        assert torch.equal(a, b)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_pair_kernels_give_the_scalar_kernels_bits(monkeypatch, dtype):
    """F = 2 on the CPU runs the kernels that move rows as 2-vectors; the scalar kernels give
    the same outputs and gradients bit for bit, with prefetch on and off, on dense and hashed
    levels with hash collisions, points outside [0, 1] included."""
    table = _table(6, 8, 2, dtype, seed=30).requires_grad_()
    x = _points(2000, dtype, seed=31, low=-0.05, high=1.05).requires_grad_()
    cot = torch.randn(2000, 12, generator=torch.Generator().manual_seed(32), dtype=torch.float64).to(dtype)
    launched = []
    real = HG.launch
    monkeypatch.setattr(HG, "launch", lambda kernel, *a, **k: (launched.append(kernel.key), real(kernel, *a, **k)))
    results = {}
    for least in (0, 1 << 40):
        monkeypatch.setattr(HG, "PREFETCH_MIN_LEVEL_BYTES", least)
        monkeypatch.setattr(HG, "PREFETCH_MIN_LEVEL_BYTES_FORWARD", least)
        for pairs in (None, False):
            monkeypatch.setattr(HG, "_PAIRS", pairs)
            launched.clear()
            out = nerfkern.hash_grid_encoding(x, table, 5, 1.7)
            results[least, pairs] = [out, *torch.autograd.grad(out, (x, table), cot)]
            kinds = {k.rsplit("_kernel", 1)[0].rsplit("_", 1)[-1] for k in launched}
            assert ("pairs" in kinds) == (pairs is None), (pairs, launched)
    first = results[0, False]
    assert first[2].abs().sum() > 0
    for key, r in results.items():
        for a, b in zip(first, r):
            assert torch.equal(a, b), key
    assert HG._pairs(torch.device("cpu"), 2) is False  # (the test's setting)
    monkeypatch.setattr(HG, "_PAIRS", None)
    assert HG._pairs(torch.device("cpu"), 2) and not HG._pairs(torch.device("cpu"), 3)
    assert not HG._pairs(torch.device("meta"), 2)


def test_prefetch_thresholds_by_level_size():
    """The forward prefetches from 512 KiB levels (the ``ngp`` preset's T = 2^16, F = 2 float32),
    the table gradient from 1 MiB; never on a tensor that is not on the CPU (fake / meta)."""
    assert HG._prefetch(torch.empty(12, 2**16, 2), forward=True) == HG.PREFETCH_DISTANCE
    assert HG._prefetch(torch.empty(12, 2**16, 2)) == 0
    assert HG._prefetch(torch.empty(12, 2**15, 2), forward=True) == 0
    assert HG._prefetch(torch.empty(12, 2**17, 2)) == HG.PREFETCH_DISTANCE
    assert HG._prefetch(torch.empty(12, 2**17, 2, device="meta"), forward=True) == 0


def test_repeated_runs_identical():
    table = _table(6, 12, 2, torch.float32, seed=24).requires_grad_()
    x = _points(5000, torch.float32, seed=25)
    cot = torch.randn(5000, 12, generator=torch.Generator().manual_seed(26))
    runs = [torch.autograd.grad(nerfkern.hash_grid_encoding(x, table, 8, 1.8), table, cot)[0] for _ in range(3)]
    assert torch.equal(runs[0], runs[1]) and torch.equal(runs[0], runs[2])


# ------------------------------------------------------------------------------ compile


def test_compile_fullgraph_matches_eager():
    enc = nerfkern.HashGridEncoding(4, 2, 10, 4, 2.0, dtype=torch.float64)
    lin = torch.nn.Linear(8, 3).double()
    x = _points(64, seed=27).requires_grad_()

    def f(x):
        return lin(enc(x)).square().sum()

    torch._dynamo.reset()
    got = torch.compile(f, fullgraph=True)(x)
    g_got = torch.autograd.grad(got, (x, enc.table))
    want = f(x)
    g_want = torch.autograd.grad(want, (x, enc.table))
    assert torch.allclose(got, want, rtol=1e-12)
    for a, b in zip(g_got, g_want):
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-14)


# --------------------------------------------------------------------------- validation


def test_validation():
    x, t = torch.rand(5, 3), torch.rand(2, 16, 2)
    bad = [
        ((torch.rand(5, 2), t, 4, 1.5), ValueError, "x must have shape \\[N, 3\\]"),
        ((torch.rand(5, 3, 1), t, 4, 1.5), ValueError, "x must have shape \\[N, 3\\]"),
        ((torch.rand(3), t, 4, 1.5), ValueError, "x must have shape \\[N, 3\\]"),
        ((x, torch.rand(32, 2), 4, 1.5), ValueError, "table must be 3-D"),
        ((x, torch.rand(2, 3, 4, 1), 4, 1.5), ValueError, "table must be 3-D"),
        ((x, torch.rand(2, 12, 2), 4, 1.5), ValueError, "power of two, got 12"),
        ((x, torch.rand(2, 0, 2), 4, 1.5), ValueError, "table needs at least one level and one feature|power of two"),
        ((x, torch.rand(0, 16, 2), 4, 1.5), ValueError, "at least one level"),
        ((x, torch.rand(2, 16, 0), 4, 1.5), ValueError, "at least one level and one feature"),
        ((x, t.double(), 4, 1.5), TypeError, "mixed dtypes: table is torch.float64 but x is torch.float32"),
        ((x.long(), t, 4, 1.5), TypeError, "x must be float32 or float64, got torch.int64"),
        ((x, t.int(), 4, 1.5), TypeError, "table must be float32 or float64, got torch.int32"),
        ((x.half(), t.half(), 4, 1.5), TypeError, "x must be float32 or float64"),
        (([[0.0, 0.0, 0.0]], t, 4, 1.5), TypeError, "x must be a torch.Tensor"),
        ((x, t, 0, 1.5), ValueError, "base_resolution must be >= 1"),
        ((x, t, -3, 1.5), ValueError, "base_resolution must be >= 1"),
        ((x, t, 4.0, 1.5), TypeError, "base_resolution must be an int"),
        ((x, t, True, 1.5), TypeError, "base_resolution must be an int"),
        ((x, t, 4, 0.0), ValueError, "per_level_scale must be > 0"),
        ((x, t, 4, -2.0), ValueError, "per_level_scale must be > 0"),
        ((x, t, 4, float("nan")), ValueError, "per_level_scale must be a number"),
        ((x, t, 4, float("inf")), ValueError, "per_level_scale must be finite"),
        ((x, t, 4, "1.5"), TypeError, "per_level_scale must be a real number"),
        ((x, t, 4, 0.1), ValueError, "gives level 1 the resolution floor\\(4 \\* 0.1\\*\\*1\\) = 0"),
        ((x, t, 2**29, 4.0), ValueError, "every level needs 1 <= N_l <= 2\\*\\*30"),
        ((x, t, 2**31, 1.0), ValueError, "base_resolution must be .*<= 1073741824"),
    ]
    for args, exc, match in bad:
        with pytest.raises(exc, match=match):
            nerfkern.hash_grid_encoding(*args)
    with pytest.raises(TypeError, match="deterministic must be a bool"):
        nerfkern.hash_grid_encoding(x, t, 4, 1.5, deterministic=1)
    with pytest.raises(TypeError):
        nerfkern.hash_grid_encoding(x, t, 4, 1.5, True)  # deterministic is keyword-only


def test_validation_runs_before_any_kernel(monkeypatch):
    calls = []
    monkeypatch.setattr(HG, "launch", lambda *a, **k: calls.append(a))
    with pytest.raises(ValueError):
        nerfkern.hash_grid_encoding(torch.rand(4, 3), torch.rand(2, 6, 1), 2, 2.0)
    assert calls == []


# ------------------------------------------------------------------------------ module


def test_module_shapes_init_and_scale():
    torch.manual_seed(0)
    enc = nerfkern.HashGridEncoding(n_levels=4, n_features_per_level=2, log2_hashmap_size=12, base_resolution=16,
                                    max_resolution=128)
    assert enc.table.shape == (4, 4096, 2) and enc.table.dtype == torch.float32
    assert enc.n_output_dims == 8
    assert enc.table.abs().max() <= 1e-4 and enc.table.abs().max() > 9e-5 and enc.table.std() > 5e-5
    assert math.isclose(enc.per_level_scale, 2.0, rel_tol=1e-12)
    assert enc.resolutions == [16, 32, 64, 128] or enc.resolutions == [16, 32, 64, 127]
    assert [p.shape for p in enc.parameters()] == [(4, 4096, 2)]
    x = torch.rand(2, 5, 3)
    out = enc(x)
    assert out.shape == (2, 5, 8)
    assert torch.equal(out.reshape(10, 8), nerfkern.hash_grid_encoding(x.reshape(10, 3), enc.table, 16,
                                                                       enc.per_level_scale))
    default = nerfkern.HashGridEncoding(n_levels=16, log2_hashmap_size=10)
    assert math.isclose(default.per_level_scale, math.exp(math.log(2048 / 16) / 15), rel_tol=1e-15)
    assert nerfkern.HashGridEncoding(n_levels=1, log2_hashmap_size=4).per_level_scale == 1.0
    assert nerfkern.HashGridEncoding(n_levels=3, log2_hashmap_size=4, per_level_scale=1.5).resolutions == [16, 24, 36]


def test_module_backends_agree_and_train():
    torch.manual_seed(1)
    enc = nerfkern.HashGridEncoding(3, 2, 8, 4, 2.0, dtype=torch.float64)
    twin = nerfkern.HashGridEncoding(3, 2, 8, 4, 2.0, backend="torch", dtype=torch.float64)
    twin.load_state_dict(enc.state_dict())
    x = _points(100, seed=28)
    assert torch.equal(enc(x), twin(x))
    opt = torch.optim.Adam(enc.parameters(), lr=1e-2)
    target = torch.rand(100, 6, dtype=torch.float64)
    first = None
    for _ in range(60):
        loss = (enc(x) - target).square().mean()
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.5 * first


def test_module_validation():
    with pytest.raises(ValueError, match="not both"):
        nerfkern.HashGridEncoding(per_level_scale=1.5, max_resolution=512, log2_hashmap_size=4)
    with pytest.raises(ValueError, match="n_levels must be >= 1"):
        nerfkern.HashGridEncoding(n_levels=0)
    with pytest.raises(ValueError, match="backend"):
        nerfkern.HashGridEncoding(backend="cuda", log2_hashmap_size=4)
    with pytest.raises(TypeError, match="dtype must be float32 or float64"):
        nerfkern.HashGridEncoding(dtype=torch.float16, log2_hashmap_size=4)
    with pytest.raises(ValueError, match="x must have shape \\[..., 3\\]"):
        nerfkern.HashGridEncoding(log2_hashmap_size=4)(torch.rand(4, 2))
    with pytest.raises(ValueError, match="level 1 would have resolution 0"):
        nerfkern.HashGridEncoding(n_levels=2, base_resolution=2, per_level_scale=0.1, log2_hashmap_size=4)


def test_docstring_examples_run():
    import doctest

    for mod in (HG, __import__("nerfkern.harmonics", fromlist=["x"])):
        result = doctest.testmod(mod, extraglobs={"torch": torch, **{n: getattr(mod, n) for n in mod.__all__}})
        assert result.failed == 0 and result.attempted > 0, mod.__name__
