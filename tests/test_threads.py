"""CPU threading: results bitwise identical for every thread count, on torch's OpenMP team and
on the thread pool."""

import pytest
import torch

import nerfkern
from nerfkern import _launch
from nerfkern.testing import ragged_batch


# --------------------------------------------------------------------- threads


@pytest.mark.parametrize("runner", ["openmp", "pool"])
def test_results_bitwise_identical_for_every_thread_count(monkeypatch, runner):
    b = ragged_batch([50, 0, 7, 130, 1] * 20, dtype=torch.float32, seed=4)
    s = b.sigmas.clone().requires_grad_()
    results = []
    monkeypatch.setattr(_launch, "MIN_SAMPLES_PER_CHUNK", 1)  # force chunking even at this size
    if runner == "pool":
        monkeypatch.setattr(_launch, "_team", None)  # as where torch does not run on GNU OpenMP
    elif _launch.cpu.get_team() is None:
        pytest.skip("torch does not run on GNU OpenMP here: CPU chunks use the thread pool")
    old = torch.get_num_threads()
    try:
        for threads in (1, 2, 3, 7):
            torch.set_num_threads(threads)
            out = nerfkern.volume_render(b.t_starts, b.t_ends, s, b.rgbs, packed_info=b.packed_info)
            (g,) = torch.autograd.grad(out.colors.sum() + out.weights.pow(2).sum(), s)
            results.append([*out, g, nerfkern.inclusive_prod(b.sigmas, b.packed_info)])
    finally:
        torch.set_num_threads(old)
    for other in results[1:]:
        for x, y in zip(results[0], other):
            assert torch.equal(x, y)


def test_openmp_team_runs_every_chunk_once_and_reraises():
    team = _launch.cpu.get_team()
    if team is None:
        pytest.skip("torch does not run on GNU OpenMP here")
    seen = []
    team.run(seen.append, 9)
    assert sorted(seen) == list(range(9))

    def fail(k):
        if k == 3:
            raise RuntimeError("chunk 3 failed")

    with pytest.raises(RuntimeError, match="chunk 3 failed"):
        team.run(fail, 5)
    team.run(seen.append, 1)  # still usable afterwards

