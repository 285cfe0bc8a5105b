"""The public surface: __all__, reference twins, doctests, Warp-free reference, threads."""

import doctest
import importlib
import inspect
import subprocess
import sys

import pytest
import torch

import nerfkern
import nerfkern.reference as reference
from nerfkern import _launch
from nerfkern.testing import ragged_batch


@pytest.mark.parametrize("name", nerfkern.__all__)
def test_every_public_op_has_a_same_signature_reference_twin(name):
    op = getattr(nerfkern, name)
    twin = getattr(reference, name)
    assert callable(op) and callable(twin)
    assert inspect.signature(op) == inspect.signature(twin), name
    assert op.__doc__ and twin.__doc__
    assert set(reference.__all__) == set(nerfkern.__all__)


def test_unknown_attribute():
    with pytest.raises(AttributeError):
        nerfkern.does_not_exist


@pytest.mark.parametrize("module", ["nerfkern.rendering", "nerfkern.scan", "nerfkern.pack", "nerfkern._checks",
                                    "nerfkern.testing"])
def test_docstring_examples_run(module):
    mod = importlib.import_module(module)
    result = doctest.testmod(mod, extraglobs={"torch": torch, **{n: getattr(mod, n) for n in getattr(mod, "__all__", [])}},
                             optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0
    if module != "nerfkern.testing":
        assert result.attempted > 0


def test_reference_never_imports_warp():
    code = ("import sys; sys.modules['warp'] = None\n"
            "import torch, nerfkern.reference as r\n"
            "t = torch.arange(4.0)\n"
            "print(r.volume_render(t[None, :3], t[None, 1:], torch.ones(1, 3), torch.ones(1, 3, 3)).opacities.item())\n"
            "assert 'nerfkern.kernels' not in sys.modules")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert abs(float(out.stdout.strip()) - (1 - torch.exp(torch.tensor(-3.0)).item())) < 1e-6


@pytest.mark.parametrize("runner", ["openmp", "pool"])
def test_results_bitwise_identical_for_every_thread_count(monkeypatch, runner):
    b = ragged_batch([50, 0, 7, 130, 1] * 20, dtype=torch.float32, seed=4)
    s = b.sigmas.clone().requires_grad_()
    results = []
    monkeypatch.setattr(_launch, "MIN_SAMPLES_PER_CHUNK", 1)  # force chunking even at this size
    if runner == "pool":
        monkeypatch.setattr(_launch, "_team", None)  # as where torch does not run on GNU OpenMP
    elif _launch._get_team() is None:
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
    team = _launch._get_team()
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
