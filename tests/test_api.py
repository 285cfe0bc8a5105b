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


@pytest.mark.parametrize("module", ["nerfkern.rendering", "nerfkern.scan", "nerfkern.pack", "nerfkern._scalars",
                                    "nerfkern.testing", "nerfkern.nerf.config", "nerfkern.contraction", "nerfkern.splat_projection", "nerfkern.splat_raster",
                                    "nerfkern.gsplat.rendering"])
def test_docstring_examples_run(module):
    mod = importlib.import_module(module)
    result = doctest.testmod(mod, extraglobs={"torch": torch, **{n: getattr(mod, n) for n in getattr(mod, "__all__", [])}},
                             optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0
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
