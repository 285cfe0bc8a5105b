"""The pure-torch reference against the definitional per-ray loops (float64, small cases)."""

import pytest
import torch
from hypothesis import given

import nerfkern.reference as ref
from nerfkern.testing import assert_close, ragged_batches

import oracle

T = lambda x: torch.tensor(x, dtype=torch.float64)  # noqa: E731


@given(ragged_batches(max_rays=6, max_samples=8))
def test_scans_match_oracle(batch):
    x = batch.sigmas / 30.0
    for fn, prod, exclusive in ((ref.inclusive_sum, False, False), (ref.exclusive_sum, False, True),
                                (ref.inclusive_prod, True, False), (ref.exclusive_prod, True, True)):
        want = T(oracle.scan(x, batch.packed_info, prod, exclusive))
        assert_close(fn(x, batch.packed_info), want, name=fn.__name__)
        assert_close(fn(x, indices=batch.ray_indices), want, name=fn.__name__ + " (indices)")


@given(ragged_batches(max_rays=6, max_samples=8, extreme=True))
def test_transmittance_matches_oracle(batch):
    trans, alphas = ref.render_transmittance_from_density(batch.t_starts, batch.t_ends, batch.sigmas, batch.packed_info)
    want_t, want_a = oracle.transmittance_from_density(batch.t_starts, batch.t_ends, batch.sigmas, batch.packed_info)
    assert_close(trans, T(want_t), name="trans")
    assert_close(alphas, T(want_a), name="alphas")
    a = batch.alphas()
    assert_close(ref.render_transmittance_from_alpha(a, batch.packed_info), T(oracle.transmittance_from_alpha(a, batch.packed_info)))


@pytest.mark.parametrize("eps", [0.0, 0.3])
@given(batch=ragged_batches(max_rays=6, max_samples=8))
def test_volume_render_matches_oracle(batch, eps):
    bg = T([0.2, 0.5, 0.9])
    got = ref.volume_render(*batch.packed_args(), background=bg, early_stop_eps=eps)
    want = oracle.volume_render(*batch.packed_args(), background=bg.tolist(), early_stop_eps=eps)
    for g, w, name in zip(got, want, got._fields):
        assert_close(g, T(w).reshape(g.shape), name=name)


@given(ragged_batches(max_rays=6, max_samples=8))
def test_accumulate_matches_oracle(batch):
    for values in (None, batch.rgbs):
        got = ref.accumulate_along_rays(batch.sigmas, values, batch.ray_indices, batch.n_rays)
        assert_close(got, T(oracle.accumulate(batch.sigmas, values, batch.packed_info)).reshape(got.shape))


def test_reference_pack_info_golden():
    info = ref.pack_info(torch.tensor([0, 0, 2, 2, 2]), n_rays=4)
    assert info.tolist() == [[0, 2], [2, 0], [2, 3], [5, 0]]
