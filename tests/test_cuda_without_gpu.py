"""What the CPU can check of the ops' CUDA behaviour.

* Fake (meta) implementations allocate on the input's device: every public op runs under
  ``FakeTensorMode`` on fake ``cuda:1`` tensors (no GPU needed; value checks off, no
  autograd: the engine's device guard needs a CUDA build) and every output must be on
  ``cuda:1``.
* Device-to-host syncs: each op is run on the CPU under modes that count what would block
  the host on CUDA (a tensor read as a Python number or list, ``.cpu()``/``.numpy()``, and the
  data-dependent shapes of ``nonzero``/boolean-mask indexing). ``SYNC_BUDGET`` holds today's
  counts as upper bounds: lower one when an op needs fewer, never raise one (the aim is one
  sync per op call, all value checks resolved together).
"""

from __future__ import annotations

import collections

import pytest
import torch
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode

import nerfkern
from nerfkern import _checks as V
from nerfkern.testing import ragged_batch


def _inputs():
    b = ragged_batch([5, 0, 3, 7], dtype=torch.float32, seed=0)
    ts, te, s, rgb = ragged_batch([6] * 4, dtype=torch.float32, seed=1).batched()
    ri = torch.repeat_interleave(torch.arange(4), b.packed_info[:, 1])
    bins = torch.cat([ts, te[:, -1:]], 1)
    return b, ts, te, s, rgb, ri, bins


def _calls():
    """name -> zero-argument call of a public op on CPU inputs (tensors made by ``_inputs``)."""
    b, ts, te, s, rgb, ri, bins = _inputs()
    alphas = 0.5 * b.sigmas / b.sigmas.max()
    packed = dict(packed_info=b.packed_info)
    return {
        "volume_render batched": (nerfkern.volume_render, (ts, te, s, rgb), {}),
        "volume_render packed_info": (nerfkern.volume_render, (b.t_starts, b.t_ends, b.sigmas, b.rgbs), packed),
        "volume_render ray_indices": (nerfkern.volume_render, (b.t_starts, b.t_ends, b.sigmas, b.rgbs),
                                      dict(ray_indices=ri, n_rays=4)),
        "volume_render_quadrature": (nerfkern.volume_render_quadrature, (rgb, s[..., None], ts), {}),
        "render_transmittance_from_density": (nerfkern.render_transmittance_from_density,
                                              (b.t_starts, b.t_ends, b.sigmas), packed),
        "render_transmittance_from_alpha": (nerfkern.render_transmittance_from_alpha, (alphas,), packed),
        "render_weight_from_density": (nerfkern.render_weight_from_density, (b.t_starts, b.t_ends, b.sigmas), packed),
        "render_weight_from_alpha": (nerfkern.render_weight_from_alpha, (alphas,), packed),
        "render_visibility_from_density": (nerfkern.render_visibility_from_density, (ts, te, s), {}),
        "render_visibility_from_alpha": (nerfkern.render_visibility_from_alpha, (alphas,), packed),
        "accumulate_along_rays": (nerfkern.accumulate_along_rays, (b.sigmas, b.rgbs, ri), dict(n_rays=4)),
        "accumulate_along_rays batched": (nerfkern.accumulate_along_rays, (s,), {}),
        "inclusive_sum": (nerfkern.inclusive_sum, (b.sigmas, b.packed_info), {}),
        "exclusive_sum batched": (nerfkern.exclusive_sum, (s,), {}),
        "inclusive_prod": (nerfkern.inclusive_prod, (s,), {}),
        "exclusive_prod": (nerfkern.exclusive_prod, (b.sigmas,), dict(indices=ri)),
        "pack_info": (nerfkern.pack_info, (ri,), dict(n_rays=4)),
        "searchsorted": (nerfkern.searchsorted, (ts, te), {}),
        "searchsorted packed": (nerfkern.searchsorted, (b.t_starts, b.t_ends), dict(packed_info=b.packed_info,
                                                                                     values_packed_info=b.packed_info)),
        "sample_pdf": (nerfkern.sample_pdf, (bins, s, 8), {}),
        "sample_pdf stratified": (nerfkern.sample_pdf, (bins, s, 8), dict(stratified=True)),
        "sample_pdf given u": (nerfkern.sample_pdf, (bins, s, 8), dict(u=torch.linspace(0, 1, 8))),
        "sample_pdf_inverse_cdf": (nerfkern.sample_pdf_inverse_cdf, (ts, s, 8), dict(stratified=False)),
        "merge_sorted": (nerfkern.merge_sorted, (ts, te), {}),
        "distortion_loss": (nerfkern.distortion_loss, (s, ts, te), {}),
        "distortion_loss packed_info": (nerfkern.distortion_loss, (b.sigmas, b.t_starts, b.t_ends), packed),
        "positional_encoding": (nerfkern.positional_encoding, (torch.rand(5, 3), 4), {}),
        "positional_encoding 2-D": (nerfkern.positional_encoding, (torch.rand(5, 2), 3), dict(include_input=False)),
        "hash_grid_encoding": (nerfkern.hash_grid_encoding, (torch.rand(6, 3), torch.rand(3, 64, 2), 2, 1.6), {}),
        "hash_grid_encoding atomic": (nerfkern.hash_grid_encoding, (torch.rand(6, 3), torch.rand(2, 16, 1), 4, 2.0),
                                      dict(deterministic=False)),
        "spherical_harmonics_encoding": (nerfkern.spherical_harmonics_encoding, (torch.rand(5, 3), 4), {}),
        "contract": (nerfkern.contract, (torch.randn(2, 5, 3) * 2,), {}),
        "contract L2": (nerfkern.contract, (torch.randn(5, 3) * 2,), dict(order=2)),
    }


def _grid_inputs():
    g = torch.Generator().manual_seed(2)
    rays_o = torch.rand(6, 3, generator=g) * 0.4 - 2.0
    rays_d = torch.nn.functional.normalize(torch.rand(6, 3, generator=g) * 0.2 + 1.0, dim=-1)
    binaries = torch.rand(1, 4, 4, 4, generator=g) < 0.5
    aabbs = torch.tensor([[-1.0, -1.0, -1.0, 1.0, 1.0, 1.0]])
    return rays_o, rays_d, binaries, aabbs


_ESTIMATOR = nerfkern.OccGridEstimator([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0], resolution=4)


def _occgrid_sampling(rays_o, rays_d, binaries, aabbs, occs):
    """``OccGridEstimator.sampling`` (with a ``sigma_fn``) on an estimator holding the given buffers."""
    _ESTIMATOR.binaries, _ESTIMATOR.aabbs, _ESTIMATOR.occs = binaries, aabbs, occs
    return _ESTIMATOR.sampling(rays_o, rays_d, sigma_fn=lambda t0, t1, ri: (t0 + t1) * 2.0, render_step_size=0.1)


def _grid_calls():
    rays_o, rays_d, binaries, aabbs = _grid_inputs()
    return {
        "ray_aabb_intersect": (nerfkern.ray_aabb_intersect, (rays_o, rays_d, aabbs), {}),
        "traverse_grids": (nerfkern.traverse_grids, (rays_o, rays_d, binaries, aabbs), dict(step_size=0.1)),
        "traverse_grids over_allocate": (nerfkern.traverse_grids, (rays_o, rays_d, binaries, aabbs),
                                         dict(step_size=0.1, traverse_steps_limit=4, over_allocate=True)),
        "OccGridEstimator sampling": (_occgrid_sampling, (rays_o, rays_d, binaries, aabbs, torch.rand(64) * 0.1), {}),
    }


def _is(vals, cdfs, n, packed_info=None):
    return nerfkern.importance_sampling(nerfkern.RayIntervals(vals, packed_info), cdfs, n)


def _ss(key, query, key_info=None, query_info=None):
    return nerfkern.searchsorted_segments(nerfkern.RayIntervals(key, key_info), nerfkern.RaySamples(query, query_info))


def _prop_sampling(near):
    est = nerfkern.PropNetEstimator()
    return est.sampling([lambda t0, t1: (t0 + t1) * 2.0], [6], 5, 4, near, 3.0, "uniform")


def _pdf_calls():
    g = torch.Generator().manual_seed(3)
    vals = torch.sort(torch.rand(4, 7, generator=g), -1).values
    cdfs = torch.sort(torch.rand(4, 7, generator=g), -1).values
    info = torch.tensor([[0, 7], [7, 7], [14, 0], [21, 7]])
    q = torch.rand(4, 5, generator=g)
    w = torch.rand(4, 6, generator=g)
    return {
        "importance_sampling": (_is, (vals, cdfs, 8), {}),
        "importance_sampling packed": (_is, (vals.reshape(-1), cdfs.reshape(-1), torch.tensor([3, 0, 2, 5]), info), {}),
        "searchsorted_segments": (_ss, (vals, q), {}),
        "searchsorted_segments packed": (_ss, (vals.reshape(-1), q.reshape(-1)[:12], info,
                                                torch.tensor([[0, 3], [3, 0], [3, 4], [7, 5]])), {}),
        "pdf_loss": (nerfkern.pdf_loss, (vals[:, :-1], vals[:, 1:], w, vals, cdfs), {}),
        "pdf_loss packed": (nerfkern.pdf_loss, (vals[:, :-1].reshape(-1), vals[:, 1:].reshape(-1), w.reshape(-1),
                                                vals.reshape(-1), cdfs.reshape(-1),
                                                torch.tensor([[0, 6], [6, 6], [12, 6], [18, 6]]), info), {}),
        "interlevel_loss": (lambda a, b, c, d: nerfkern.interlevel_loss([a, b], [c, d]), (w, w, vals, vals), {}),
        "PropNetEstimator sampling": (_prop_sampling, (torch.tensor(0.5),), {}),
    }


def _splat_calls():
    g = torch.Generator().manual_seed(4)
    means2d = torch.rand(2, 6, 2, generator=g) * 10
    radii = torch.randint(1, 5, (2, 6, 2), generator=g, dtype=torch.int32)
    depths = torch.rand(2, 6, generator=g)
    _, ids, flat = nerfkern.isect_tiles(means2d, radii, depths, 4, 3, 3)
    offsets = nerfkern.isect_offset_encode(ids, 2, 3, 3)
    conics = torch.tensor([0.5, 0.1, 0.4]).repeat(2, 6, 1)
    return {
        "isect_tiles": (nerfkern.isect_tiles, (means2d, radii, depths, 4, 3, 3), {}),
        "isect_tiles packed": (nerfkern.isect_tiles, (means2d.reshape(12, 2), radii.reshape(12, 2), depths.reshape(12),
                                                      4, 3, 3), dict(packed=True, n_images=2,
                                                                     image_ids=torch.arange(12) // 6,
                                                                     gaussian_ids=torch.arange(12) % 6)),
        "isect_offset_encode": (nerfkern.isect_offset_encode, (ids, 2, 3, 3), {}),
        "rasterize_to_pixels": (nerfkern.rasterize_to_pixels, (means2d, conics, torch.rand(2, 6, 3, generator=g),
                                                               torch.rand(2, 6, generator=g), 10, 9, 4, offsets, flat),
                                dict(backgrounds=torch.rand(2, 3, generator=g))),
    }


def _projection_calls():
    g = torch.Generator().manual_seed(5)
    means = torch.rand(5, 3, generator=g) + torch.tensor([0.0, 0.0, 2.0])
    quats = torch.randn(5, 4, generator=g)
    scales = torch.rand(5, 3, generator=g) * 0.1 + 0.05
    viewmats = torch.eye(4).repeat(2, 1, 1)
    Ks = torch.tensor([[20.0, 0.0, 8.0], [0.0, 20.0, 8.0], [0.0, 0.0, 1.0]]).repeat(2, 1, 1)
    coeffs = torch.rand(5, 16, 3, generator=g)
    return {
        "quat_scale_to_covar_preci": (nerfkern.quat_scale_to_covar_preci, (quats, scales), {}),
        "fully_fused_projection": (nerfkern.fully_fused_projection, (means, None, quats, scales, viewmats, Ks, 16, 16),
                                   dict(calc_compensations=True)),
        "fully_fused_projection packed": (nerfkern.fully_fused_projection,
                                          (means, None, quats, scales, viewmats, Ks, 16, 16), dict(packed=True)),
        "spherical_harmonics": (nerfkern.spherical_harmonics, (3, means, coeffs), {}),
    }


_base_calls = _calls


def _calls():  # noqa: F811  (the op calls above and the grid ops')
    return {**_base_calls(), **_grid_calls(), **_pdf_calls(), **_splat_calls(), **_projection_calls()}


CALLS = sorted(_calls())


def test_every_public_op_is_called_here():
    called = {name.split()[0] for name in CALLS}
    ops = {n for n in nerfkern.__all__ if callable(getattr(nerfkern, n))}
    assert ops <= called, f"add a call of {sorted(ops - called)} to _calls()"


# ------------------------------------------------------------------ fakes on cuda:1


def _tensors(x):
    if isinstance(x, torch.Tensor):
        yield x
    elif isinstance(x, (tuple, list)):
        for y in x:
            yield from _tensors(y)


@pytest.mark.parametrize("name", CALLS)
def test_fake_implementations_allocate_on_the_input_cuda_device(name):
    from torch._subclasses.fake_tensor import DataDependentOutputException, FakeTensor, FakeTensorMode

    fn, args, kwargs = _calls()[name]
    mode = FakeTensorMode()
    # not the default index, so that "cuda" alone would be caught (a one-GPU machine has no cuda:1)
    device = torch.device("cuda", 1 if not torch.cuda.is_available() or torch.cuda.device_count() > 1 else 0)

    def fake(x):
        return FakeTensor(mode, x.to("meta"), device) if isinstance(x, torch.Tensor) else x

    args = [fake(a) for a in args]
    kwargs = {k: fake(v) for k, v in kwargs.items()}
    previous = V.set_value_checks(False)  # value checks read data, which fake tensors have not
    try:
        with torch.no_grad(), mode:
            out = fn(*args, **kwargs)
    except DataDependentOutputException:
        pytest.skip("this call reads data (n_rays inferred from ray indices)")
    except RuntimeError as exc:
        if "not linked with support for cuda" not in str(exc):
            raise
        pytest.skip("views of fake CUDA tensors need a CUDA build of torch")  # runs on GPU machines
    finally:
        V.set_value_checks(previous)
    outputs = list(_tensors(out))
    assert outputs
    assert all(isinstance(t, FakeTensor) and t.device == device for t in outputs), \
        [(type(t).__name__, t.device) for t in outputs]


# ------------------------------------------------------------------------- syncs

#: Host syncs of one call with value checks on: the call's value checks are read in one
#: transfer (``nerfkern._checks.ValueChecks``); ``exclusive_prod`` with ``indices`` also
#: infers ``n_rays`` (a second read). The grid ops read their output sizes (one more read
#: per march and compaction); ``OccGridEstimator.sampling`` also reads ``occs.mean()``.
#: ``importance_sampling`` with per-ray counts reads its output sizes with its checks (one
#: transfer; with checks off, one read); ``PropNetEstimator.sampling`` runs one
#: ``importance_sampling`` per level (one transfer each). ``isect_tiles`` reads its
#: intersection count (one more read, with checks off too; packed, its image-id check adds one),
#: the packed ``fully_fused_projection`` its number of kept pairs (one read).
SYNC_BUDGET = {
    "volume_render batched": 1,
    "volume_render packed_info": 1,
    "volume_render ray_indices": 1,
    "volume_render_quadrature": 1,
    "render_transmittance_from_density": 1,
    "render_transmittance_from_alpha": 1,
    "render_weight_from_density": 1,
    "render_weight_from_alpha": 1,
    "render_visibility_from_density": 1,
    "render_visibility_from_alpha": 1,
    "accumulate_along_rays": 1,
    "accumulate_along_rays batched": 0,
    "inclusive_sum": 1,
    "exclusive_sum batched": 0,
    "inclusive_prod": 0,
    "exclusive_prod": 2,
    "pack_info": 1,
    "searchsorted": 1,
    "searchsorted packed": 1,
    "sample_pdf": 1,
    "sample_pdf stratified": 1,
    "sample_pdf given u": 1,
    "sample_pdf_inverse_cdf": 1,
    "merge_sorted": 1,
    "distortion_loss": 1,
    "distortion_loss packed_info": 1,
    "positional_encoding": 0,
    "positional_encoding 2-D": 0,
    "hash_grid_encoding": 0,
    "hash_grid_encoding atomic": 0,
    "spherical_harmonics_encoding": 0,
    "contract": 0,
    "contract L2": 0,
    "ray_aabb_intersect": 0,
    "traverse_grids": 2,
    "traverse_grids over_allocate": 2,
    "OccGridEstimator sampling": 5,
    "importance_sampling": 1,
    "importance_sampling packed": 1,
    "searchsorted_segments": 1,
    "searchsorted_segments packed": 1,
    "pdf_loss": 1,
    "pdf_loss packed": 1,
    "interlevel_loss": 1,
    "PropNetEstimator sampling": 3,
    "isect_tiles": 1,
    "isect_tiles packed": 2,
    "isect_offset_encode": 1,
    "rasterize_to_pixels": 1,
    "quat_scale_to_covar_preci": 1,
    "fully_fused_projection": 1,
    "fully_fused_projection packed": 2,
    "spherical_harmonics": 1,
}

#: Syncs that remain with value checks off: the scans' ``indices`` form infers ``n_rays`` as
#: ``indices.max() + 1`` (nerfacc's signature has no ``n_rays``); the grid ops size their
#: outputs from a counting pass (one read per march or compaction), and the estimator reads
#: ``occs.mean()`` for its alpha threshold (nerfacc's ``min(alpha_thre, occs.mean())``);
#: ``isect_tiles`` reads its intersection count and the packed projection its number of kept pairs.
UNCHECKED_SYNCS = {"exclusive_prod": 1, "traverse_grids": 1, "traverse_grids over_allocate": 1,
                   "OccGridEstimator sampling": 3, "importance_sampling packed": 1, "isect_tiles": 1,
                   "isect_tiles packed": 1, "fully_fused_projection packed": 1}

_READS = {"item", "tolist", "cpu", "numpy", "__bool__", "__int__", "__float__", "__index__"}
_DATA_SHAPED = {"aten.nonzero.default", "aten.masked_select.default", "aten.unique_consecutive.default",
                "aten._unique2.default", "aten.repeat_interleave.Tensor"}


class _CountSyncs(TorchFunctionMode):
    """Counts, on the CPU, the calls that block the host on CUDA: reads of tensor data into
    Python (``bool(t)``, ``int(t)``, ``.item()``, ``.tolist()``, ``.cpu()``, ``.numpy()``,
    ``.to("cpu")``) and ops whose output shape depends on the data."""

    def __init__(self):
        super().__init__()
        self.counts = collections.Counter()

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = getattr(func, "__name__", "")
        if name in _READS:
            self.counts[name] += 1
        elif name == "to" and any(str(a).startswith("cpu") for a in (*args[1:], kwargs.get("device"))):
            self.counts["to(cpu)"] += 1
        return func(*args, **kwargs)


class _CountDataShaped(TorchDispatchMode):
    def __init__(self, counts):
        super().__init__()
        self.counts = counts

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = str(func)
        if name in _DATA_SHAPED or (name == "aten.index.Tensor" and any(
                isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in args[1] if i is not None)):
            self.counts[name] += 1
        return func(*args, **(kwargs or {}))


def count_syncs(fn, *args, **kwargs) -> collections.Counter:
    fn(*args, **kwargs)  # warm (first calls may set up state)
    reads = _CountSyncs()
    with reads, _CountDataShaped(reads.counts):
        fn(*args, **kwargs)
    return reads.counts


def test_the_sync_counter_counts_what_blocks_the_host():
    x = torch.arange(5.0)
    counts = count_syncs(lambda: (bool(x.min() >= 0), x.tolist(), x[x > 2], int(x.sum()), x.nonzero()))
    assert sum(counts.values()) == 5, counts
    assert sum(count_syncs(lambda: (x * 2).cumsum(0)).values()) == 0


def test_every_call_has_a_sync_budget():
    assert set(SYNC_BUDGET) == set(CALLS)


@pytest.mark.parametrize("name", CALLS)
def test_value_checks_stay_within_their_sync_budget(name):
    fn, args, kwargs = _calls()[name]
    assert V.value_checks_enabled()
    counts = count_syncs(fn, *args, **kwargs)
    assert sum(counts.values()) <= SYNC_BUDGET[name], dict(counts)
    previous = V.set_value_checks(False)
    try:
        unchecked = count_syncs(fn, *args, **kwargs)
    finally:
        V.set_value_checks(previous)
    assert sum(unchecked.values()) <= UNCHECKED_SYNCS.get(name, 0), f"{name} syncs with value checks off: {dict(unchecked)}"
