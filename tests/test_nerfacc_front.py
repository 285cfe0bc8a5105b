"""``nerfkern.nerfacc.install()``: in a fresh interpreter, nerfacc code imports ``nerfacc`` and
its submodules by their nerfacc names and gets nerfkern's modules, every module of the package
found by walking it; a real ``nerfacc`` already imported is refused with the reason."""

from __future__ import annotations

import os
import pkgutil
import subprocess
import sys
import textwrap
from pathlib import Path

import nerfkern.nerfacc

ROOT = Path(__file__).resolve().parents[1]


def _python(code: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=300,
                          cwd=cwd, env={**{k: v for k, v in os.environ.items() if k != "PYTHONPATH"},
                                        "PYTHONPATH": str(ROOT)})


def test_install_registers_every_submodule_under_its_nerfacc_name(tmp_path):
    out = _python("""
        import sys
        import nerfkern.nerfacc
        assert "nerfacc" not in sys.modules
        nerfkern.nerfacc.install()
        nerfkern.nerfacc.install()  # again: nothing changes
        import nerfacc, nerfacc.volrend, nerfacc.estimators.prop_net
        from nerfacc.estimators.occ_grid import OccGridEstimator
        from nerfacc import OccGridEstimator as top
        from nerfacc.volrend import render_weight_from_alpha
        import torch
        assert nerfacc is nerfkern.nerfacc and OccGridEstimator is top is nerfkern.nerfacc.OccGridEstimator
        assert nerfacc.volrend is sys.modules["nerfkern.nerfacc.volrend"]
        w, t = render_weight_from_alpha(torch.tensor([[0.5, 0.5, 1.0, 0.3]]))
        print("weights", w.tolist())
        for name in sorted(sys.modules):
            if name == "nerfacc" or name.startswith("nerfacc."):
                mod = sys.modules[name]
                assert mod is sys.modules["nerfkern." + name], name
                print("alias", name)
    """, tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "weights [[0.5, 0.25, 0.25, 0.0]]" in out.stdout
    aliased = {line.split()[1] for line in out.stdout.splitlines() if line.startswith("alias ")}
    want = {"nerfacc"} | {"nerfacc" + m.name[len("nerfkern.nerfacc"):]
                          for m in pkgutil.walk_packages(nerfkern.nerfacc.__path__, "nerfkern.nerfacc.")}
    assert aliased == want
    for name in ["nerfacc.volrend", "nerfacc.scan", "nerfacc.pack", "nerfacc.pdf", "nerfacc.grid",
                 "nerfacc.data_specs", "nerfacc.cameras", "nerfacc.version", "nerfacc.estimators",
                 "nerfacc.estimators.base", "nerfacc.estimators.occ_grid", "nerfacc.estimators.prop_net"]:
        assert name in aliased, name


def test_install_refuses_when_a_real_nerfacc_is_imported(tmp_path):
    fake = tmp_path / "site" / "nerfacc"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("REAL = True\n")
    out = _python(f"""
        import sys
        sys.path.insert(0, {str(tmp_path / "site")!r})
        import nerfacc
        import nerfkern.nerfacc
        try:
            nerfkern.nerfacc.install()
        except RuntimeError as exc:
            print("refused:", exc)
        assert sys.modules["nerfacc"].REAL  # left alone
        assert not any(n.startswith("nerfacc.") for n in sys.modules)
    """, tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "refused: nerfkern.nerfacc.install(): another nerfacc is already imported (nerfacc from " in out.stdout
    assert str(fake / "__init__.py") in out.stdout


def test_install_leaves_a_real_nerfacc_on_the_path_unimported_alone(tmp_path):
    """A real nerfacc installed but not imported yet: install() wins, ``import nerfacc`` is nerfkern's."""
    fake = tmp_path / "site" / "nerfacc"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('the real nerfacc was imported')\n")
    out = _python(f"""
        import sys
        sys.path.insert(0, {str(tmp_path / "site")!r})
        import nerfkern.nerfacc
        nerfkern.nerfacc.install()
        import nerfacc
        from nerfacc.estimators.occ_grid import OccGridEstimator
        print("ok", nerfacc is nerfkern.nerfacc)
    """, tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "ok True" in out.stdout
