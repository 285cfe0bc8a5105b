"""Bad input: a TypeError/ValueError naming the argument, before any kernel runs."""

import pytest
import torch

import nerfkern as nk
from nerfkern.testing import ragged_batch


@pytest.fixture
def b():
    return ragged_batch([3, 0, 5], dtype=torch.float32, seed=0)


def _vr(b, **over):
    args = dict(t_starts=b.t_starts, t_ends=b.t_ends, sigmas=b.sigmas, rgbs=b.rgbs, packed_info=b.packed_info)
    args.update(over)
    return nk.volume_render(**args)


@pytest.mark.parametrize("over, exc, match", [
    (dict(sigmas=[1.0]), TypeError, "sigmas must be a torch.Tensor"),
    (dict(sigmas="x"), TypeError, "sigmas must be a torch.Tensor"),
    (dict(rgbs=torch.zeros(8, 3, dtype=torch.int32)), TypeError, "rgbs must be float32 or float64"),
    (dict(t_starts=torch.zeros(8, dtype=torch.float64)), TypeError, "mixed dtypes: t_ends is torch.float32 but t_starts is torch.float64"),
    (dict(sigmas=torch.zeros(7)), ValueError, "t_starts must have the shape of sigmas"),
    (dict(rgbs=torch.zeros(8, 4)), ValueError, "rgbs must have shape"),
    (dict(packed_info=torch.zeros(3, 2, dtype=torch.int32)), TypeError, "packed_info must have dtype torch.int64"),
    (dict(packed_info=torch.zeros(3, 3, dtype=torch.int64)), ValueError, r"packed_info must have shape \[n_rays, 2\]"),
    (dict(packed_info=torch.tensor([[0, 3], [3, 0], [3, 6]])), ValueError, "packed_info segments must lie within"),
    (dict(packed_info=torch.tensor([[0, 3], [3, 0], [-1, 5]])), ValueError, "packed_info starts must be >= 0"),
    (dict(packed_info=torch.tensor([[0, 3], [3, -1], [3, 5]])), ValueError, "packed_info counts must be >= 0"),
    (dict(packed_info=torch.tensor([[0, 4], [3, 0], [3, 5]])), ValueError, "must not overlap"),
    (dict(background=torch.zeros(4)), ValueError, "background must have shape"),
    (dict(early_stop_eps=-1.0), ValueError, "early_stop_eps must be >= 0"),
    (dict(early_stop_eps="0"), TypeError, "early_stop_eps must be a real number"),
])
def test_volume_render_bad_input(b, over, exc, match):
    with pytest.raises(exc, match=match):
        _vr(b, **over)


def test_interval_and_density_values(b):
    bad_t = b.t_ends.clone()
    bad_t[2] = b.t_starts[2] - 1
    with pytest.raises(ValueError, match="t_ends must be >= t_starts"):
        _vr(b, t_ends=bad_t)
    bad_t[2] = float("nan")
    with pytest.raises(ValueError, match="t_ends must be >= t_starts"):
        _vr(b, t_ends=bad_t)
    bad_s = b.sigmas.clone()
    bad_s[4] = -1.0
    with pytest.raises(ValueError, match="sigmas must be >= 0"):
        _vr(b, sigmas=bad_s)
    bad_s[4] = float("nan")
    with pytest.raises(ValueError, match="sigmas must be >= 0"):
        _vr(b, sigmas=bad_s)


def test_ray_indices_checks(b):
    with pytest.raises(ValueError, match="ray_indices must be sorted"):
        _vr(b, packed_info=None, ray_indices=b.ray_indices.flip(0), n_rays=3)
    with pytest.raises(ValueError, match=r"ray_indices must lie in \[0, n_rays=2\)"):
        _vr(b, packed_info=None, ray_indices=b.ray_indices, n_rays=2)
    with pytest.raises(ValueError, match="give either packed_info or ray_indices"):
        _vr(b, ray_indices=b.ray_indices)
    with pytest.raises(ValueError, match="ray_indices must have one entry per sample"):
        _vr(b, packed_info=None, ray_indices=b.ray_indices[:-1], n_rays=3)
    with pytest.raises(TypeError, match="n_rays must be an int"):
        _vr(b, packed_info=None, ray_indices=b.ray_indices, n_rays=3.0)
    with pytest.raises(TypeError, match="ray_indices must have dtype torch.int64"):
        nk.pack_info(b.ray_indices.int(), 3)


def test_layout_errors(b):
    with pytest.raises(ValueError, match="sigmas must be batched"):
        nk.volume_render(b.t_starts, b.t_ends, b.sigmas, b.rgbs)  # 1-D without a layout
    with pytest.raises(ValueError, match="n_rays is only used with ray_indices"):
        nk.volume_render(*b.batched() if b.is_uniform() else (b.t_starts[None], b.t_ends[None], b.sigmas[None],
                                                                 b.rgbs[None]), n_rays=1)
    with pytest.raises(ValueError, match="packed inputs must be 1-D"):
        nk.inclusive_sum(torch.zeros(2, 4), torch.tensor([[0, 4]]))
    with pytest.raises(ValueError, match="values must have shape"):
        nk.accumulate_along_rays(torch.zeros(8), torch.zeros(7, 3), packed_info=b.packed_info)
    with pytest.raises(ValueError, match="alphas must lie in"):
        nk.render_weight_from_alpha(torch.full((8,), 1.5), b.packed_info)


def test_quadrature_errors():
    t = torch.sort(torch.rand(2, 4), -1).values
    with pytest.raises(ValueError, match="sigma must have shape"):
        nk.volume_render_quadrature(torch.rand(2, 4, 3), torch.rand(2, 4), t)
    with pytest.raises(ValueError, match="rgb must have shape"):
        nk.volume_render_quadrature(torch.rand(2, 4), torch.rand(2, 4, 1), t)
    with pytest.raises(ValueError, match="t_vals must be sorted"):
        nk.volume_render_quadrature(torch.rand(2, 4, 3), torch.rand(2, 4, 1), t.flip(-1))
    with pytest.raises(ValueError, match="sigma must be >= 0"):  # its own argument name
        nk.volume_render_quadrature(torch.rand(2, 4, 3), -torch.rand(2, 4, 1), t)


def test_min_reduction_checks_keep_exact_semantics():
    big = torch.full((3, 5), float("inf"))
    nk.render_transmittance_from_density(big, big, torch.ones(3, 5))  # inf - inf is NaN, but inf <= inf
    alphas = torch.rand(3, 5)
    for bad in (float("nan"), 1.5, -0.5):
        a = alphas.clone()
        a[1, 2] = bad
        with pytest.raises(ValueError, match=r"alphas must lie in \[0, 1\]"):
            nk.render_weight_from_alpha(a)


def test_mixed_and_unsupported_devices_rejected():
    meta = torch.zeros(1, 8, 3, device="meta")
    with pytest.raises(ValueError, match="mixed devices: rgbs is on meta but t_starts is on cpu"):
        nk.volume_render(torch.zeros(1, 8), torch.zeros(1, 8), torch.zeros(1, 8), meta)
    with pytest.raises(ValueError, match="supports cpu and cuda"):
        nk.inclusive_sum(torch.zeros(8, device="meta"))


def test_malformed_layout_with_checks_off_stays_in_bounds():
    """With value checks off, garbage packed_info / ray_indices must still never go out of bounds."""
    b = ragged_batch([3, 0, 5], dtype=torch.float64, seed=1)
    previous = nk.set_value_checks(False)
    try:
        for info in ([[0, 10**12], [-(10**15), 3], [2**62, 2**62]], [[5, 3], [7, 100], [-3, -3]]):
            out = nk.volume_render(*b.packed_args()[:4], packed_info=torch.tensor(info))
            assert all(bool(torch.isfinite(o).all()) for o in out)
            s = nk.inclusive_sum(b.sigmas, torch.tensor(info))
            assert s.shape == b.sigmas.shape
        garbage = torch.tensor([7, -4, 2**40, 0, 3, 3, 1, -(2**50)])
        out = nk.volume_render(*b.packed_args()[:4], ray_indices=garbage, n_rays=3)
        assert out.colors.shape == (3, 3)
        assert nk.accumulate_along_rays(b.sigmas, b.rgbs, garbage, 3).shape == (3, 3)
    finally:
        nk.set_value_checks(previous)


def test_value_checks_can_be_disabled(b):
    bad = b.sigmas.clone()
    bad[0] = -1.0
    previous = nk.set_value_checks(False)
    try:
        _vr(b, sigmas=bad)  # no error, no sync
        assert not nk.value_checks_enabled()
    finally:
        nk.set_value_checks(previous)
    with pytest.raises(ValueError):
        _vr(b, sigmas=bad)


# ------------------------------------------------------------------ the per-ray sorted check


def _sorted_check(x, packed_info=None, plus=None):
    from nerfkern._checks import ValueChecks
    from nerfkern.pack import check_sorted

    checks = ValueChecks()
    check_sorted(checks, "x", x, packed_info, plus)
    checks.run()


@pytest.mark.parametrize("bad_rays, nan", [((0,), False), ((2,), False), ((3,), False), ((1, 3), False),
                                           ((2,), True), ((3,), True)])
@pytest.mark.parametrize("packed", [False, True])
def test_sorted_check_names_the_first_unsorted_ray(bad_rays, nan, packed):
    """Swapped neighbours (or a NaN first sample) in ``bad_rays``: the message names the first."""
    x = torch.arange(16, dtype=torch.float64).reshape(4, 4)
    for r in bad_rays:
        if nan:
            x[r, 0] = float("nan")
        else:
            x[r, 1:3] = x[r, 1:3].flip(0)
    info = torch.tensor([[0, 4], [4, 4], [8, 4], [12, 4]]) if packed else None
    with pytest.raises(ValueError, match=rf"x must be sorted .* ray {bad_rays[0]} is not$"):
        _sorted_check(x.reshape(-1) if packed else x, info)


@pytest.mark.parametrize("packed", [False, True])
def test_sorted_check_of_a_sum_checks_its_first_pair(packed):
    """``x + plus`` unsorted only between the first two samples (``x`` itself is sorted)."""
    x = torch.tensor([[0.0, 1.0, 2.0], [0.0, 1.0, 2.0]])
    plus = torch.tensor([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    info = torch.tensor([[0, 3], [3, 3]]) if packed else None
    args = (x.reshape(-1), info, plus.reshape(-1)) if packed else (x, None, plus)
    with pytest.raises(ValueError, match="ray 1 is not"):
        _sorted_check(*args)
    _sorted_check(*(a.flip(-1) if i == 2 and a is not None else a for i, a in enumerate(args)))  # [0,0,5]: sorted sums


def test_sorted_check_of_trailing_one_sample_rays_reads_nothing_past_them():
    """Rays of one sample, the last one at the end of the buffer (a read of ``x[start + 1]``
    there is out of bounds: the bounds-checked run catches it)."""
    x = torch.tensor([0.0, 3.0, 1.0, 2.0])
    info = torch.tensor([[0, 1], [1, 1], [2, 1], [3, 1]])
    _sorted_check(x, info, x.clone())
    _sorted_check(x[:, None], None, x[:, None].clone())

