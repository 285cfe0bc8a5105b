"""``nerfkern run`` and its import hook (nerfkern/_hook.py, nerfkern/_bootstrap/), in fresh
interpreters: unmodified code that imports ``nerfacc`` and ``tinycudann`` gets nerfkern's
fronts, module objects identical to nerfkern's, in the program and in a ``multiprocessing``
spawn child; the user's ``PYTHONPATH`` and ``sitecustomize`` still work; bad command lines
are usage errors (exit 2) and parse without torch; a real package already imported is refused.
"""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import pytest

from nerfkern import _hook

ROOT = Path(__file__).resolve().parents[1]


def _env(**extra):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", _hook.ENV_VAR)}
    env.update(extra)
    return env


def _run(args, cwd, env=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "nerfkern", "run", *args], capture_output=True, text=True,
                          cwd=cwd, env=env or _env(), timeout=timeout)


_PROGRAM = textwrap.dedent(r"""
    import json, multiprocessing, sys

    def report():
        import nerfacc, tinycudann
        import nerfacc.estimators.occ_grid
        from nerfacc.volrend import rendering
        from nerfacc.estimators.occ_grid import OccGridEstimator
        import nerfkern.nerfacc, nerfkern.nerfacc.estimators.occ_grid, nerfkern.nerfacc.volrend, nerfkern.tcnn
        return {
            "nerfacc": nerfacc is nerfkern.nerfacc,
            "submodule": sys.modules["nerfacc.estimators.occ_grid"] is nerfkern.nerfacc.estimators.occ_grid
                         and nerfacc.estimators.occ_grid is nerfkern.nerfacc.estimators.occ_grid,
            "estimators": sys.modules["nerfacc.estimators"] is nerfkern.nerfacc.estimators,
            "from_import": rendering is nerfkern.nerfacc.volrend.rendering
                           and OccGridEstimator is nerfkern.nerfacc.OccGridEstimator,
            "spec_kept": nerfkern.nerfacc.__spec__.name == "nerfkern.nerfacc"
                         and nerfkern.nerfacc.estimators.occ_grid.__spec__.name == "nerfkern.nerfacc.estimators.occ_grid",
            "tinycudann": tinycudann is nerfkern.tcnn,
        }

    def child(queue):
        import user_helper  # from the user's PYTHONPATH
        queue.put(report())

    if __name__ == "__main__":
        import user_helper
        ctx = multiprocessing.get_context("spawn")
        queue = ctx.Queue()
        proc = ctx.Process(target=child, args=(queue,))
        proc.start()
        spawned = queue.get(timeout=240)
        proc.join()
        print("@@" + json.dumps({"main": report(), "spawned": spawned, "argv": sys.argv[1:],
                                 "user_site": sys.modules["sitecustomize"].MARK}))
""")


def test_run_script_resolves_fronts_in_program_and_spawned_child(tmp_path):
    user = tmp_path / "user"
    user.mkdir()
    (user / "user_helper.py").write_text("VALUE = 1\n")
    (user / "sitecustomize.py").write_text("MARK = 'user sitecustomize ran'\n")  # shadowed by ours, then run
    script = tmp_path / "program.py"
    script.write_text(_PROGRAM)
    out = _run(["--", str(script), "--flag", "x"], cwd=tmp_path, env=_env(PYTHONPATH=str(user)))
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    data = json.loads(out.stdout.split("@@", 1)[1])
    for where in ("main", "spawned"):
        assert data[where] == {k: True for k in data[where]} and len(data[where]) == 6, (where, data[where])
    assert data["argv"] == ["--flag", "x"]
    assert data["user_site"] == "user sitecustomize ran"


def test_run_dash_m_module_with_one_front(tmp_path):
    """``--nerfacc`` alone: nerfacc resolves, tinycudann does not; ``-m`` runs a module. (No
    front is imported here: the hook needs no torch until the program imports a front.)"""
    (tmp_path / "probe.py").write_text(textwrap.dedent("""
        import importlib.util, json, sys
        from nerfkern import _hook
        print("@@" + json.dumps({"fronts": _hook.installed_fronts(), "tcnn": importlib.util.find_spec("tinycudann"),
                                 "torch": "torch" in sys.modules, "argv": sys.argv[1:]}))
    """))
    out = _run(["--nerfacc", "--", "-m", "probe", "a"], cwd=tmp_path, env=_env(PYTHONPATH=str(tmp_path)))
    assert out.returncode == 0, out.stdout + out.stderr
    data = json.loads(out.stdout.split("@@", 1)[1])
    assert data == {"fronts": {"nerfacc": "nerfkern.nerfacc"}, "tcnn": None, "torch": False, "argv": ["a"]}


def test_run_a_missing_submodule_is_a_clear_import_error(tmp_path):
    (tmp_path / "probe.py").write_text("import nerfacc.no_such_module\n")
    out = _run(["--front", "nerfacc", "--", "probe.py"], cwd=tmp_path)
    assert out.returncode == 1
    assert "No module named 'nerfacc.no_such_module'" in out.stderr and "nerfkern.nerfacc" in out.stderr, out.stderr


_NO_TORCH = r"""
import sys
from nerfkern.cli import main
codes = []
for argv in {argvs!r}:
    try:
        codes.append(main(argv))
    except SystemExit as exc:
        codes.append(exc.code)
loaded = sorted(m for m in sys.modules if m == "torch" or m.startswith(("torch.", "warp", "nerfkern.nerfacc", "nerfkern.tcnn")))
print("@@", codes, loaded)
"""


def test_run_help_and_usage_errors_import_no_torch(tmp_path):
    argvs = [["run", "--help"], ["run"], ["run", "--"], ["run", "--front", "pytorch3d", "--", "x.py"],
             ["run", "--bogus", "--", "x.py"], ["run", "--", "-m"], ["run", "--", "no-such-program-here"],
             ["run", "--", "missing/file.py"]]
    out = subprocess.run([sys.executable, "-c", _NO_TORCH.format(argvs=argvs)], capture_output=True, text=True,
                         timeout=120, cwd=tmp_path, env=_env())
    assert out.returncode == 0, out.stdout + out.stderr
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("@@ ")][0]
    assert line == "@@ " + str([0] + [2] * (len(argvs) - 1)) + " []", out.stdout
    for message in ["no program given", "--front: unknown front 'pytorch3d' (known: gsplat, nerfacc, tcnn, tinycudann)",
                    "unrecognized arguments: --bogus", "-m needs a module name",
                    "program 'no-such-program-here': not found on PATH", "program 'missing/file.py': no such file"]:
        assert message in out.stderr, (message, out.stderr)
    assert "usage: nerfkern run [--nerfacc] [--tcnn]" in out.stdout


def test_python_dash_m_nerfkern_run_and_console_script(tmp_path):
    """``python -m nerfkern.run``, and a console script found on PATH (run by its own ``#!``)."""
    bindir = tmp_path / "bin"
    bindir.mkdir()
    tool = bindir / "nk-probe"
    tool.write_text(f"#!{sys.executable}\nimport sys, importlib.util\n"
                    "print('@@', importlib.util.find_spec('tinycudann').loader.target, sys.argv[1:])\n")
    tool.chmod(0o755)
    env = _env(PATH=str(bindir) + os.pathsep + os.environ.get("PATH", ""))
    out = subprocess.run([sys.executable, "-m", "nerfkern.run", "--tcnn", "nk-probe", "--x"], capture_output=True,
                         text=True, cwd=tmp_path, env=env, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "@@ nerfkern.tcnn ['--x']" in out.stdout


def test_bootstrap_refuses_an_unknown_front_in_the_environment(tmp_path):
    env = _env(PYTHONPATH=_hook.BOOTSTRAP_DIR, **{_hook.ENV_VAR: "nerfacc,pytorch3d"})
    out = subprocess.run([sys.executable, "-c", "print('ran')"], capture_output=True, text=True, cwd=tmp_path,
                         env=env, timeout=60)
    assert out.returncode == 2 and "ran" not in out.stdout
    assert "NERFKERN_RUN_FRONTS: unknown front 'pytorch3d'" in out.stderr, out.stderr


@pytest.fixture
def clean_hook(monkeypatch):
    """The test process's hook and front modules, restored afterwards."""
    monkeypatch.setattr(sys, "meta_path", [f for f in sys.meta_path if not isinstance(f, _hook.FrontFinder)])
    saved = {k: v for k, v in sys.modules.items() if k.partition(".")[0] in _hook.FRONTS}
    for name in saved:
        del sys.modules[name]
    yield
    for name in [k for k in sys.modules if k.partition(".")[0] in _hook.FRONTS]:
        del sys.modules[name]
    sys.modules.update(saved)


def test_install_refuses_when_the_real_package_is_imported(clean_hook):
    fake = types.ModuleType("nerfacc")
    fake.__file__ = "/site-packages/nerfacc/__init__.py"
    sys.modules["nerfacc"] = fake
    with pytest.raises(RuntimeError, match=r"the real 'nerfacc' is already imported \(nerfacc from /site-packages"):
        _hook.install(["nerfacc"])
    assert _hook.installed_fronts() == {}
    assert _hook.install(["tcnn"]) == {"tinycudann": "nerfkern.tcnn"}  # other fronts are unaffected


def test_install_in_process_maps_every_submodule(clean_hook):
    import nerfkern.nerfacc.estimators.prop_net as prop_net

    assert _hook.install() == _hook.FRONTS
    assert _hook.install(["nerfacc"]) == _hook.FRONTS  # again: harmless
    assert sum(isinstance(f, _hook.FrontFinder) for f in sys.meta_path) == 1
    assert importlib.import_module("nerfacc.estimators.prop_net") is prop_net
    from nerfacc.estimators.prop_net import get_proposal_requires_grad_fn

    assert get_proposal_requires_grad_fn is prop_net.get_proposal_requires_grad_fn
    with pytest.raises(ModuleNotFoundError, match="'tinycudann' is not a package"):  # nerfkern.tcnn is a module
        importlib.import_module("tinycudann.modules")
    with pytest.raises(ModuleNotFoundError, match="which has no module 'nerfkern.nerfacc.estimators.nope'"):
        importlib.import_module("nerfacc.estimators.nope")
    _hook.uninstall()
    assert _hook.installed_fronts() == {}


def test_fronts_table_and_env():
    assert _hook.FRONTS == {"nerfacc": "nerfkern.nerfacc", "tinycudann": "nerfkern.tcnn", "gsplat": "nerfkern.gsplat"}
    assert set(_hook.FLAGS.values()) == set(_hook.FRONTS)
    assert _hook.resolve_front_names(["tcnn", "nerfacc", "tinycudann"]) == ["nerfacc", "tinycudann"]
    assert _hook.resolve_front_names(["gsplat", "tcnn"]) == ["tinycudann", "gsplat"]
    with pytest.raises(ValueError, match="fronts: unknown front 'pytorch3d'"):
        _hook.resolve_front_names(["pytorch3d"])
    env = _hook.child_env(["nerfacc"], {"PYTHONPATH": os.pathsep.join(["/a", _hook.BOOTSTRAP_DIR, "/b"])})
    assert env["PYTHONPATH"].split(os.pathsep) == [_hook.BOOTSTRAP_DIR, "/a", "/b"]  # user's entries kept, ours once
    assert env[_hook.ENV_VAR] == "nerfacc"
    assert (Path(_hook.BOOTSTRAP_DIR) / "sitecustomize.py").is_file()
    setuptools = pytest.importorskip("setuptools")
    # setup.py's discovery (find_packages under nerfkern/) ships the bootstrap folder in a wheel
    assert "nerfkern._bootstrap" in setuptools.find_packages(str(ROOT), include=["nerfkern", "nerfkern.*"])
