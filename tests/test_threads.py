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



# --------------------------------------------------------------------- small calls


def _threads_seen_by_launches(monkeypatch, n_rays, n_samples, threads):
    """``torch.get_num_threads()`` at every CPU launch of a ``volume_render`` forward+backward
    run at ``threads`` torch threads, the results, and the thread count after the call."""
    seen = []
    for name in ("run_rays", "run_elementwise"):
        real = getattr(_launch.cpu, name)

        def spy(*args, _real=real):
            seen.append(torch.get_num_threads())
            return _real(*args)

        monkeypatch.setattr(_launch.cpu, name, spy)
    b = ragged_batch([n_samples] * n_rays, dtype=torch.float32, seed=5)
    ts, te, s, rgb = b.batched()
    s.requires_grad_()
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        out = nerfkern.volume_render(ts, te, s, rgb)
        (g,) = torch.autograd.grad(out.colors.sum() + out.weights.sum(), s)
        after = torch.get_num_threads()
    finally:
        torch.set_num_threads(old)
    return seen, [*out, g], after


def test_small_calls_run_on_one_thread_and_restore_the_count(monkeypatch):
    """Below SERIAL_BELOW_SAMPLES the whole call (checks, launches, backward) sees one torch
    thread and hands the caller's count back; at or above it, the caller's count; the results
    are the same bits either way."""
    monkeypatch.setattr(_launch, "SERIAL_BELOW_SAMPLES", 64 * 8)
    small, small_out, after = _threads_seen_by_launches(monkeypatch, 63, 8, 2)  # 504 samples
    assert small and set(small) == {1} and after == 2
    large, _, after = _threads_seen_by_launches(monkeypatch, 64, 8, 2)  # 512 samples
    assert large and set(large) == {2} and after == 2
    monkeypatch.setattr(_launch, "SERIAL_BELOW_SAMPLES", 0)
    plain, plain_out, _ = _threads_seen_by_launches(monkeypatch, 63, 8, 2)
    assert set(plain) == {2}
    for x, y in zip(small_out, plain_out):
        assert torch.equal(x, y)


def test_small_calls_leave_one_thread_alone(monkeypatch):
    seen, _, after = _threads_seen_by_launches(monkeypatch, 4, 8, 1)
    assert set(seen) == {1} and after == 1


def test_a_failed_check_in_a_small_call_restores_the_thread_count():
    b = ragged_batch([8] * 4, dtype=torch.float32, seed=6)
    ts, te, s, rgb = b.batched()
    old = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with pytest.raises(ValueError, match="sigmas must be >= 0"):
            nerfkern.volume_render(ts, te, -1.0 - s, rgb)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(old)


# --------------------------------------------------------------------- OpenMP wait policy


@pytest.mark.parametrize("environ, torch_loaded, expected", [
    ({}, False, "PASSIVE"),
    ({"PATH": "/bin"}, False, "PASSIVE"),
    ({"NERFKERN_OMP_PASSIVE": "1"}, False, "PASSIVE"),
    ({}, True, None),  # too late: libgomp read the environment when torch loaded it
    ({"OMP_WAIT_POLICY": "ACTIVE"}, False, None),  # the user's choice stays
    ({"OMP_WAIT_POLICY": "passive"}, False, None),
    ({"GOMP_SPINCOUNT": "10000"}, False, None),
    ({"NERFKERN_OMP_PASSIVE": "0"}, False, None),
    ({"NERFKERN_OMP_PASSIVE": " Off "}, False, None),
])
def test_wait_policy_rule(environ, torch_loaded, expected):
    from nerfkern import _omp

    assert _omp.wait_policy(environ, torch_loaded) == expected


def test_importing_nerfkern_before_torch_makes_idle_threads_sleep():
    import os
    import subprocess
    import sys

    code = ("import os, sys; import nerfkern; import torch; "
            "print(os.environ.get('OMP_WAIT_POLICY'), 'torch' in sys.modules)")
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT",
                                                               "NERFKERN_OMP_PASSIVE")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["PASSIVE", "True"]
