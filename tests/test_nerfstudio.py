"""nerfstudio 1.1.5's ``ns-train instant-ngp`` and ``ns-train nerfacto`` train for a few iterations
on the CPU through ``nerfkern run``, on a small copy of the built-in scene (Blender format,
``blender-data``), and the checkpoint each writes holds the parameters of nerfkern's modules:
the ``nerfkern.tcnn`` hash grids and MLPs (nerfstudio's ``implementation="tcnn"`` path) and, for
instant-ngp, the ``nerfkern.nerfacc`` occupancy grid. The checkpoint is loaded back through
nerfstudio's own ``eval_setup`` under ``nerfkern run`` and every parameter and persistent buffer
of every nerfkern module of the model is compared with it (the estimator's ``grid_coords``,
``grid_indices`` and ``_dummy`` are non-persistent, as in nerfacc).

Where nerfstudio is found (CI installs none, so there these tests are skipped, with that reason):

* ``NERFKERN_NERFSTUDIO_PYTHON``: a Python interpreter (or a virtual environment's folder) that
  has nerfstudio and nerfkern installed; its ``ns-train`` is the one beside it;
* otherwise the interpreter running the tests, when it can import nerfstudio.

The README's "Using nerfkern with nerfstudio" has the recipe and the CPU workarounds these runs
use: ``TORCH_HOME`` pointing at a folder with AlexNet's weights for LPIPS (here a stand-in file
with random weights, written by the test, since nothing can be downloaded: LPIPS values are then
meaningless, PSNR is not affected) and ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1`` for loading
nerfstudio's checkpoints.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ENV_VAR = "NERFKERN_NERFSTUDIO_PYTHON"
ITERATIONS = 3


def _find_python():
    """(interpreter, None) or (None, why not)."""
    given = os.environ.get(ENV_VAR, "").strip()
    if given:
        path = Path(given)
        if path.is_dir():
            path = path / ("Scripts" if os.name == "nt" else "bin") / "python"
        if not path.exists():
            return None, f"{ENV_VAR}={given}: no such interpreter"
        return str(path), None
    if importlib.util.find_spec("nerfstudio") is not None:
        return sys.executable, None
    return None, (f"nerfstudio is not installed (not importable here, and {ENV_VAR} does not name an "
                  f"interpreter that has it)")


PYTHON, WHY_NOT = _find_python()
pytestmark = pytest.mark.skipif(PYTHON is None, reason=WHY_NOT or "")


@pytest.fixture(scope="module")
def ns_env(tmp_path_factory):
    """The environment, ns-train and a small scene: 8 training views of 32x32."""
    check = subprocess.run([PYTHON, "-c", "import nerfstudio, nerfkern, torchvision; print(nerfstudio.__file__)"],
                           capture_output=True, text=True)
    if check.returncode != 0:
        pytest.fail(f"{PYTHON} cannot import nerfstudio, nerfkern and torchvision:\n{check.stderr[-3000:]}")
    ns_train = Path(PYTHON).parent / "ns-train"
    if not ns_train.exists():
        pytest.fail(f"no ns-train beside {PYTHON}")
    root = tmp_path_factory.mktemp("nerfstudio")
    scene = root / "scene"
    subprocess.run([PYTHON, "-c", "import sys; from nerfkern.nerf.scene import ensure_scene; "
                    "ensure_scene(sys.argv[1], n_train=8, n_val=2, n_test=2, size=32, supersample=1, write_depth=False)",
                    str(scene)], check=True)
    torch_home = root / "torch_home"
    subprocess.run([PYTHON, "-c", textwrap.dedent("""
        import sys, os, torch, torchvision
        path = os.path.join(sys.argv[1], "hub", "checkpoints", "alexnet-owt-7be5be79.pth")
        os.makedirs(os.path.dirname(path), exist_ok=True)
        torch.save(torchvision.models.alexnet().state_dict(), path)  # a stand-in: random weights
        """), str(torch_home)], check=True)
    env = dict(os.environ)
    env.update(TORCH_HOME=str(torch_home), TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD="1", OMP_NUM_THREADS="2",
               MPLBACKEND="Agg", WANDB_MODE="disabled")
    return {"ns_train": str(ns_train), "scene": scene, "root": root, "env": env}


_PROBE = textwrap.dedent(r"""
    import json, sys
    from pathlib import Path
    import torch
    from nerfstudio.utils.eval_utils import eval_setup

    config, pipeline, ckpt_path, step = eval_setup(Path(sys.argv[1]), test_mode="test")
    state = torch.load(ckpt_path, map_location="cpu", weights_only=False)["pipeline"]
    model = pipeline.model
    rows = []
    for name, module in model.named_modules():
        if not type(module).__module__.startswith("nerfkern"):
            continue
        own = list(module.named_parameters(recurse=False)) + [
            (key, buf) for key, buf in module.named_buffers(recurse=False)
            if key not in module._non_persistent_buffers_set]  # what a state dict holds, as nerfacc's
        for key, tensor in own:
            full = "_model." + (name + "." if name else "") + key
            saved = state.get(full)
            rows.append({"module": name, "class": type(module).__module__ + "." + type(module).__name__,
                         "key": full, "numel": tensor.numel(), "in_checkpoint": saved is not None,
                         "equal": saved is not None and torch.equal(saved.to(tensor.device), tensor),
                         "finite": bool(torch.isfinite(tensor.float()).all()) if tensor.is_floating_point() else True})
    import nerfacc, tinycudann
    print("PROBE " + json.dumps({"step": step, "rows": rows, "nerfacc": nerfacc.__name__,
                                 "tinycudann": tinycudann.__name__}))
""")


def _train(ns_env, method, *extra):
    out = ns_env["root"] / f"out-{method}"
    command = [PYTHON, "-m", "nerfkern.run", "--", ns_env["ns_train"], method,
               "--max-num-iterations", str(ITERATIONS), "--steps-per-save", "1000", "--vis", "tensorboard",
               "--machine.device-type", "cpu", "--output-dir", str(out), "--experiment-name", "scene",
               "--timestamp", "run", "--pipeline.datamanager.train-num-rays-per-batch", "256",
               "--pipeline.datamanager.eval-num-rays-per-batch", "256",
               "--pipeline.model.eval-num-rays-per-chunk", "256", *extra,
               "blender-data", "--data", str(ns_env["scene"])]
    proc = subprocess.run(command, capture_output=True, text=True, env=ns_env["env"], cwd=ns_env["root"], timeout=1800)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    config = out / "scene" / method / "run" / "config.yml"
    ckpts = sorted((config.parent / "nerfstudio_models").glob("step-*.ckpt"))
    assert config.exists() and ckpts, proc.stdout[-3000:]
    script = ns_env["root"] / "probe.py"
    script.write_text(_PROBE)
    probe = subprocess.run([PYTHON, "-m", "nerfkern.run", "--", str(script), str(config)], capture_output=True,
                           text=True, env=ns_env["env"], cwd=ns_env["root"], timeout=900)
    assert probe.returncode == 0, probe.stderr[-6000:]
    line = [row for row in probe.stdout.splitlines() if row.startswith("PROBE ")][-1]
    return json.loads(line[len("PROBE "):])


def _check(result):
    assert result["nerfacc"] == "nerfkern.nerfacc" and result["tinycudann"] == "nerfkern.tcnn"
    assert result["step"] == ITERATIONS - 1
    rows = result["rows"]
    assert rows, "the model has no nerfkern module"
    for row in rows:
        assert row["in_checkpoint"] and row["equal"] and row["finite"], row
    return {row["class"] for row in rows}, {row["key"]: row["numel"] for row in rows}


def _hash_tables(keys):
    """The flat ``params`` of tcnn modules large enough to hold a hash grid (>= 2^17 rows of 2 features)."""
    return [k for k, n in keys.items() if k.endswith(".params") and n >= 2 * 2**17]


def test_ns_train_instant_ngp(ns_env):
    classes, keys = _check(_train(ns_env, "instant-ngp"))
    # the field's hash grid + MLP, its direction encoding and colour head, and the occupancy grid
    assert {"nerfkern.tcnn.NetworkWithInputEncoding", "nerfkern.tcnn.Encoding", "nerfkern.tcnn.Network",
            "nerfkern.estimators.occ_grid.OccGridEstimator"} <= classes, classes
    assert "_model.occupancy_grid.occs" in keys and "_model.occupancy_grid.binaries" in keys, keys
    assert keys["_model.field.mlp_base.model.params"] > 16 * 2**19 * 2  # MLP weights, then 16 levels of 2^19 x 2
    assert len(_hash_tables(keys)) == 1


def test_ns_train_nerfacto(ns_env):
    classes, keys = _check(_train(ns_env, "nerfacto"))
    assert {"nerfkern.tcnn.NetworkWithInputEncoding", "nerfkern.tcnn.Encoding", "nerfkern.tcnn.Network"} <= classes
    # the field's hash grid and the two proposal networks' hash grids
    assert len(_hash_tables(keys)) == 3, keys


@pytest.mark.parametrize("step", [0, 256])
def test_refresh_profiler(ns_env, step):
    """``nerfkern.bench.profile_ns_refresh`` on a 16^3 grid: the parts add up to the refresh, the
    warm-up refresh evaluates every cell of the 4 levels, a later one a quarter plus the occupied ones."""
    out = ns_env["root"] / f"refresh-{step}.json"
    proc = subprocess.run([PYTHON, "-m", "nerfkern.run", "--", "-m", "nerfkern.bench.profile_ns_refresh", "--step",
                           str(step), "--resolution", "16", "--threads", "1", "--top", "1000", "--json", str(out)],
                          capture_output=True, text=True, env=ns_env["env"], cwd=ns_env["root"], timeout=900)
    assert proc.returncode == 0, proc.stderr[-6000:]
    result = json.loads(out.read_text())
    assert result["evaluations"] == 4
    if step == 0:
        assert result["points"] == 4 * 16**3
    else:
        assert 4 * (16**3 // 4) * 0.5 < result["points"] <= 4 * 2 * (16**3 // 4)
    parts = result["parts"]
    assert all(r["seconds"] >= 0 for r in parts[:2]) and abs(sum(r["seconds"] for r in parts) - result["wall_s"]) < 1e-6
    assert any(r["name"] == "nerfkern::hash_grid_encoding" for r in result["ops"])
