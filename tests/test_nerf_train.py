"""Training on a tiny generated scene (both backends), checkpoint resume, outputs, and the CLI."""

import json
import subprocess
import sys

import pytest
import torch

from nerfkern import cli
from nerfkern.nerf.scene import make_scene
from nerfkern.nerf.config import PRESETS, TrainConfig, make_config
from nerfkern.nerf.data import load_blender
from nerfkern.nerf.runtime import tune_allocator
from nerfkern.nerf.shapes import scene_aabb
from nerfkern.nerf.train import Trainer, train


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    return make_scene(root, n_train=8, n_val=1, n_test=2, size=20, supersample=1)


def _quiet(*_):
    pass


@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_tiny_training_loss_falls_and_writes_outputs(scene, tmp_path, backend):
    cfg = make_config("tiny", backend=backend, steps=80, threads=1, eval_views=1, log_every=1)
    res = train(scene, cfg, out_dir=tmp_path, name="run", progress=False, log=_quiet)
    losses = [h["loss"] for h in res.history]
    assert len(losses) == 80
    assert sum(losses[-10:]) / 10 < 0.6 * losses[0], (losses[0], losses[-10:])
    run = tmp_path / "run"
    for f in ("metrics.json", "history.json", "config.json", "checkpoint.pt", "training_curve.png", "test/r_0.png"):
        assert (run / f).is_file(), f
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["n_views"] == 1 and len(metrics["views"]) == 1
    assert 5.0 < metrics["psnr_mean"] < 60.0 and 0.0 < metrics["ssim_mean"] <= 1.0
    assert metrics["config"]["backend"] == backend and metrics["timing"]["steps_run"] == 80
    assert "depth_mae" in metrics["views"][0]


def test_backends_train_alike(scene, tmp_path):
    """Same seed, same pipeline: the warp and torch backends follow the same trajectory."""
    finals = []
    for backend in ("warp", "torch"):
        cfg = make_config("tiny", backend=backend, steps=10, threads=1, log_every=1)
        res = train(scene, cfg, out_dir=tmp_path, name=backend, progress=False, evaluate_after=False, log=_quiet)
        finals.append([h["loss"] for h in res.history])
    assert finals[0] == pytest.approx(finals[1], rel=1e-3)


def test_checkpoint_resume_round_trip(scene, tmp_path):
    cfg = make_config("tiny", steps=24, threads=1, log_every=4)
    straight = train(scene, cfg, out_dir=tmp_path, name="straight", progress=False, evaluate_after=False, log=_quiet)
    first = train(scene, cfg, out_dir=tmp_path, name="resumed", progress=False, evaluate_after=False, stop_at=12,
                  log=_quiet)
    assert [h["step"] for h in first.history] == [4, 8, 12]
    resumed = train(scene, cfg, out_dir=tmp_path, name="resumed", resume=True, progress=False, evaluate_after=False,
                    log=_quiet)
    assert [h["step"] for h in resumed.history] == [4, 8, 12, 16, 20, 24]
    assert [h["loss"] for h in resumed.history] == pytest.approx([h["loss"] for h in straight.history], rel=1e-5)
    for a, b in zip(straight.renderer.state_dict().values(), resumed.renderer.state_dict().values()):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6)
    with pytest.raises(FileNotFoundError, match="cannot resume"):
        train(scene, cfg, out_dir=tmp_path, name="nothing-here", resume=True, progress=False, log=_quiet)
    with pytest.raises(ValueError, match="needs the run name"):
        train(scene, cfg, out_dir=tmp_path, resume=True, progress=False, log=_quiet)
    with pytest.raises(FileExistsError, match="already holds a run"):  # never overwrite a run silently
        train(scene, cfg, out_dir=tmp_path, name="resumed", progress=False, log=_quiet)


def test_config_presets_and_validation(scene, tmp_path):
    assert set(PRESETS) >= {"demo", "vanilla", "tiny"}
    vanilla = make_config("vanilla")
    assert (vanilla.depth, vanilla.width, vanilla.n_coarse, vanilla.n_fine, vanilla.skips) == (8, 256, 64, 128, (4,))
    cfg = make_config("demo", steps=7)
    assert cfg.steps == 7 and TrainConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="preset must be one of"):
        make_config("huge")
    with pytest.raises(ValueError, match="backend"):
        make_config("demo", backend="jax")
    with pytest.raises(ValueError, match="n_coarse must be >= 2"):
        make_config("demo", n_coarse=1)
    with pytest.raises(ValueError, match="lr must be > 0"):
        make_config("demo", lr=-1.0)
    with pytest.raises(ValueError, match="unknown config keys"):
        TrainConfig.from_dict({"nope": 1})
    box = scene_aabb()
    assert all(-1.2 <= v <= 1.2 for v in box) and load_blender(scene).aabb == box  # the box travels with the dataset
    assert isinstance(tune_allocator(), bool)


# ------------------------------------------------------------------------------- CLI


def _cli_error(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    return capsys.readouterr().err


def test_cli_argument_errors(capsys, tmp_path):
    assert "required: --data" in _cli_error(["train"], capsys)
    assert "not a directory" in _cli_error(["train", "--data", str(tmp_path / "missing")], capsys)
    assert "no transforms_train.json" in _cli_error(["train", "--data", str(tmp_path)], capsys)
    assert "steps must be >= 1, got 0" in _cli_error(["train", "--data", str(tmp_path), "--steps", "0"], capsys)
    assert "invalid choice: 'cuda'" in _cli_error(["demo", "--backend", "cuda"], capsys)
    assert "invalid choice: 'huge'" in _cli_error(["demo", "--preset", "huge"], capsys)
    assert "lr must be a number, got nan" in _cli_error(["demo", "--lr", "nan"], capsys)
    assert "--resume needs --name" in _cli_error(["train", "--data", str(tmp_path), "--resume"], capsys)
    assert "invalid choice" in _cli_error(["fly"], capsys)
    assert "required" in _cli_error([], capsys)


def test_cli_train_and_demo_run(scene, tmp_path, capsys):
    rc = cli.main(["train", "--data", str(scene), "--preset", "tiny", "--steps", "8", "--eval-views", "1", "--threads",
                   "1", "--out", str(tmp_path), "--name", "cli", "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0
    assert f"run folder: {tmp_path / 'cli'}" in out and "test PSNR" in out and "time: " in out
    assert (tmp_path / "cli" / "metrics.json").is_file()
    rc = cli.main(["demo", "--data", str(scene), "--preset", "tiny", "--steps", "4", "--eval-views", "1",
                   "--threads", "1", "--out", str(tmp_path), "--name", "demo", "--no-progress"])
    assert rc == 0 and "built-in scene:" in capsys.readouterr().out


def test_python_dash_m_and_bench_entry(capsys):
    out = subprocess.run([sys.executable, "-m", "nerfkern", "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "train" in out.stdout and "demo" in out.stdout and "bench" in out.stdout
    with pytest.raises(SystemExit) as exc:
        cli.main(["bench", "--help"])
    assert exc.value.code == 0
    assert "usage: nerfkern bench" in capsys.readouterr().out


def test_thread_governor_moves_to_the_faster_choice_and_back():
    from nerfkern.nerf.runtime import ThreadGovernor

    old = torch.get_num_threads()
    try:
        gov = ThreadGovernor(2, probe_every=10)
        speed = {2: 0.050, 1: 0.020}  # another process occupies a core: one thread is faster
        for _ in range(40):
            used = gov.before_step()
            assert torch.get_num_threads() == used
            gov.after_step(speed[used])
        assert gov.current == 1 and gov.switches == 1
        speed = {2: 0.010, 1: 0.020}  # the machine is quiet again
        for _ in range(40):
            gov.after_step(speed[gov.before_step()])
        assert gov.current == 2 and gov.switches == 2
        assert ThreadGovernor(1).options == [1]  # nothing to choose from
    finally:
        torch.set_num_threads(old)
