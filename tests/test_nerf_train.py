"""Training on a tiny generated scene (both backends), checkpoint resume, outputs, and the CLI."""

import json
import subprocess
import sys
from pathlib import Path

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
    for a, b in zip(straight.model.state_dict().values(), resumed.model.state_dict().values()):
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
    f, s = vanilla.field, vanilla.sampler
    assert (f.depth, f.width, s.n_coarse, s.n_fine, f.skips, s.fine_network) == (8, 256, 64, 128, (4,), True)
    cfg = make_config("demo", steps=7)
    assert cfg.optim.steps == 7 and TrainConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.to_dict()["format"] == 2 and cfg.to_dict()["sampler"]["kind"] == "hierarchical"
    # the presets are compositions of components; make_config copies, never shares, them
    mine = make_config("demo", steps=9)
    assert mine.optim is not PRESETS["demo"].optim and mine.run is not PRESETS["demo"].run
    mine.run.threads = 1
    assert PRESETS["demo"].optim.steps == 2500 and PRESETS["demo"].run.threads == 2
    assert all(PRESETS[name].preset == name for name in PRESETS)
    with pytest.raises(ValueError, match="preset must be one of"):
        make_config("huge")
    with pytest.raises(ValueError, match="backend"):
        make_config("demo", backend="jax")
    with pytest.raises(ValueError, match="n_coarse must be >= 2"):
        make_config("demo", n_coarse=1)
    with pytest.raises(ValueError, match="lr must be > 0"):
        make_config("demo", lr=-1.0)
    with pytest.raises(ValueError, match="unknown config key"):
        TrainConfig.from_dict({"nope": 1})
    with pytest.raises(ValueError, match="unknown config keys"):
        TrainConfig.from_dict({"format": 2, "nope": 1})
    with pytest.raises(ValueError, match="unknown optim config keys"):
        TrainConfig.from_dict({**cfg.to_dict(), "optim": {"stpes": 3}})
    with pytest.raises(ValueError, match="config format 3 is not known to this release"):
        TrainConfig.from_dict({**cfg.to_dict(), "format": 3})
    with pytest.raises(ValueError, match=r"config sampler.kind must be one of \['hierarchical', 'occgrid', "):
        TrainConfig.from_dict({**cfg.to_dict(), "sampler": {"kind": "uniform"}})
    box = scene_aabb()
    assert all(-1.2 <= v <= 1.2 for v in box) and load_blender(scene).aabb == box  # the box travels with the dataset
    assert isinstance(tune_allocator(), bool)


# ---------------------------------------------------------------- setup, step, io


def test_training_takes_the_box_from_the_dataset(scene, tmp_path):
    """cfg.aabb == "auto": the dataset's box (None for a scene without one); a given box wins."""
    import shutil

    cfg = make_config("tiny", steps=2, threads=1)
    trainer = Trainer(scene, cfg, out_dir=tmp_path, name="auto", log=_quiet)
    assert trainer.model.aabb == load_blender(scene).aabb == scene_aabb()
    n_all = trainer.train_ds.images.shape[0] * trainer.train_ds.height * trainer.train_ds.width
    assert 0 < trainer.rays_o.shape[0] < n_all  # rays that miss the box are left out once, at setup
    box = (-0.5, -0.5, -0.5, 0.5, 0.5, 0.5)
    assert Trainer(scene, make_config("tiny", aabb=box, threads=1), out_dir=tmp_path, name="given",
                   log=_quiet).model.aabb == box
    bare = tmp_path / "bare"
    shutil.copytree(scene, bare)
    for split in ("train", "test"):
        path = bare / f"transforms_{split}.json"
        meta = json.loads(path.read_text())
        del meta["aabb"]
        path.write_text(json.dumps(meta))
    lines = []
    trainer = Trainer(bare, cfg, out_dir=tmp_path, name="bare", log=lines.append)
    assert trainer.model.aabb is None and trainer.rays_o.shape[0] == n_all
    assert any("records no scene box" in line for line in lines)


def test_trainer_phases_equal_train(scene, tmp_path):
    """Trainer(...) + step(next_batch()) x n + finish() is what train() does."""
    cfg = make_config("tiny", steps=6, threads=1, log_every=2)
    want = train(scene, cfg, out_dir=tmp_path, name="train", progress=False, evaluate_after=False, log=_quiet)
    trainer = Trainer(scene, cfg, out_dir=tmp_path, name="phases", log=_quiet)
    batches = [trainer.next_batch() for _ in range(6)]
    assert all(b.origins.shape == b.directions.shape == b.rgb.shape == (256, 3) for b in batches)
    trainer.gen.manual_seed(cfg.run.seed)  # the same batches again, drawn as train() draws them
    losses = [trainer.step(trainer.next_batch()) for _ in range(6)]
    assert trainer.global_step == 6
    assert all(loss.dim() == 0 and not loss.requires_grad for pair in losses for loss in pair)
    assert [float(losses[k][0]) for k in (1, 3, 5)] == pytest.approx([h["loss"] for h in want.history], rel=1e-6)
    res = trainer.finish(evaluate_after=False)
    assert (res.run_dir / "checkpoint.pt").is_file() and (res.run_dir / "history.json").is_file()
    for a, b in zip(want.model.state_dict().values(), res.model.state_dict().values()):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6)
    # a step trains on the batch it is given: the same batch, the same loss; another batch, another
    a, b, c = (Trainer(scene, cfg, out_dir=tmp_path, name=n, log=_quiet) for n in "abc")
    la, lb, lc = a.step(batches[0]), b.step(batches[0]), c.step(batches[1])
    assert torch.equal(la[0], lb[0]) and torch.equal(la[1], lb[1]) and not torch.equal(la[1], lc[1])


# ------------------------------------------------------------------------------- CLI


def _cli_error(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    return capsys.readouterr().err


def test_cli_argument_errors(capsys, tmp_path):
    assert "required: --data" in _cli_error(["train"], capsys)
    assert "not a directory" in _cli_error(["train", "--data", str(tmp_path / "missing")], capsys)
    assert "no dataset found" in _cli_error(["train", "--data", str(tmp_path)], capsys)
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
    assert rc == 0 and "built-in scene (box):" in capsys.readouterr().out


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


def test_loss_terms():
    import nerfkern
    from nerfkern.nerf.config import LossConfig
    from nerfkern.nerf.losses import NeRFLoss
    from nerfkern.nerf.model import ModelOutputs
    from nerfkern.nerf.rays import Rays, Samples
    from nerfkern.nerf.renderer import PassResult
    from nerfkern.nerf.samplers import SampleStats

    # one ray, two samples: [0, 0.5] and [0.5, 1] with weights 0.5 and 0.25 (far - near = 1)
    edges = torch.tensor([[0.0, 0.5, 1.0]])
    samples = Samples(edges[:, :-1], edges[:, 1:], None, torch.zeros(1, 1, 3), torch.ones(1, 1), 1, edges=edges)

    def pas(rgb, acc):
        return PassResult(rgb=torch.full((1, 3), rgb), depth=torch.zeros(1), acc=torch.full((1,), acc),
                          weights=torch.tensor([[0.5, 0.25]]), samples=samples)

    rays = Rays(torch.zeros(1, 3), torch.ones(1, 3), torch.zeros(1), torch.ones(1), torch.ones(1, dtype=torch.bool))
    stats = SampleStats(1, 2)
    target = torch.zeros(1, 3)
    out = ModelOutputs(pas(0.1, 0.75), pas(0.5, 0.25), rays, (), stats)
    loss = NeRFLoss(LossConfig(coarse_weight=0.5, distortion_weight=0.1, opacity_weight=0.2))
    terms = loss(out, target)
    # distortion by hand: 1/3 sum w^2 d + sum_i sum_j w_i w_j |m_i - m_j| = 1/3 (0.25 0.5 + 0.0625 0.5) + 2 (0.125 0.5)
    dist = (0.25 * 0.5 + 0.0625 * 0.5) / 3 + 2 * 0.5 * 0.25 * 0.5
    assert float(terms.mse) == pytest.approx(0.01) and float(terms.coarse_mse) == pytest.approx(0.25)
    assert float(terms.distortion) == pytest.approx(dist) and float(terms.opacity) == pytest.approx(0.75)
    assert terms.interlevel is None
    assert float(terms.total) == pytest.approx(0.01 + 0.5 * 0.25 + 0.1 * dist + 0.2 * 0.75)
    assert float(terms.distortion) == pytest.approx(float(nerfkern.distortion_loss(
        torch.tensor([[0.5, 0.25]]), edges[:, :-1].contiguous(), edges[:, 1:].contiguous()).mean()))
    coarse_only = ModelOutputs(pas(0.5, 0.25), None, rays, (), stats)
    terms = NeRFLoss(LossConfig(coarse_weight=0.5))(coarse_only, target)
    assert float(terms.total) == float(terms.mse) == pytest.approx(0.25) and terms.coarse_mse is None
    with pytest.raises(TypeError, match="LossConfig"):
        NeRFLoss({"coarse_weight": 1.0})
    with pytest.raises(ValueError, match="opacity_weight must be >= 0"):
        NeRFLoss(LossConfig(opacity_weight=-1.0))


def test_config_checks_every_field():
    from nerfkern.nerf.config import validate_config

    for kw, exc, match in [
        (dict(steps=0), ValueError, "steps must be >= 1, got 0"),
        (dict(steps=2.5), TypeError, "steps must be an int"),
        (dict(batch_rays=True), TypeError, "batch_rays must be an int"),
        (dict(n_fine=-1), ValueError, "n_fine must be >= 0"),
        (dict(threads=0), ValueError, "threads must be >= 1"),
        (dict(color_width=0), ValueError, "color_width must be >= 1"),
        (dict(skips=(1, -1)), ValueError, r"skips\[1\] must be >= 0"),
        (dict(lr=float("inf")), ValueError, "lr must be finite"),
        (dict(lr="fast"), TypeError, "lr must be a real number"),
        (dict(coarse_weight=-0.1), ValueError, "coarse_weight must be >= 0"),
        (dict(pdf_padding=float("nan")), ValueError, "pdf_padding must be a number"),
        (dict(max_train_seconds=0.0), ValueError, "max_train_seconds must be > 0"),
        (dict(density_activation="exp"), ValueError, "density_activation must be one of"),
        (dict(fine_network=1), TypeError, "fine_network must be a bool"),
        (dict(field="ngp", depth=3), ValueError, "depth is a setting of the nerf field"),
        (dict(field=3), TypeError, "field must be one of"),
        (dict(optim={"steps": 3}), TypeError, "optim must be a OptimConfig"),
        (dict(stpes=3), ValueError, "unknown config key 'stpes'"),
        (dict(aabb="box"), ValueError, "aabb must be 'auto', None or 6 numbers"),
        (dict(aabb=(0, 0, 0, 1, 1)), ValueError, "aabb must be 6 numbers"),
        (dict(aabb=(1, 0, 0, 0, 1, 1)), ValueError, "min < max"),
    ]:
        with pytest.raises(exc, match=match):
            make_config("demo", **kw)
    cfg = make_config("demo", aabb=(0, 0, 0, 1, 1, 1))
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == make_config("demo", aabb=(0, 0, 0, 1, 1, 1))
    with pytest.raises(TypeError, match="TrainConfig"):
        validate_config({"steps": 1})


def test_config_and_cli_parser_import_without_torch():
    code = ("import sys\n"
            "from nerfkern.nerf.config import PRESETS, TrainConfig\n"
            "from nerfkern.cli import build_parser\n"
            "build_parser()\n"
            "assert 'demo' in PRESETS and TrainConfig().preset == 'demo'\n"
            "assert 'torch' not in sys.modules, 'torch imported'\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr


def test_cli_numbers_go_through_the_checks(capsys, tmp_path):
    data = str(tmp_path)
    assert "argument --n-coarse: n_coarse must be >= 2, got 1" in _cli_error(["train", "--data", data, "--n-coarse",
                                                                             "1"], capsys)
    assert "argument --lr: lr must be finite, got inf" in _cli_error(["demo", "--lr", "inf"], capsys)
    assert "argument --lr-final: lr_final must be > 0" in _cli_error(["demo", "--lr-final", "0"], capsys)
    assert "argument --steps: expected an integer, got '1.5'" in _cli_error(["demo", "--steps", "1.5"], capsys)
    assert "argument --seed: seed must be >= 0, got -1" in _cli_error(["demo", "--seed", "-1"], capsys)
    assert "expected a number, got 'fast'" in _cli_error(["demo", "--opacity-weight", "fast"], capsys)
    assert "max_train_seconds must be finite" in _cli_error(["demo", "--max-train-seconds", "inf"], capsys)
    args = cli.build_parser().parse_args(["demo", "--steps", "12", "--lr", "1e-3", "--n-fine", "0"])
    assert (args.steps, args.lr, args.n_fine) == (12, 1e-3, 0) and type(args.steps) is int


def test_atomic_writes(tmp_path):
    from nerfkern.nerf.io import atomic_write, save_torch, write_json, write_text

    path = write_json(tmp_path / "a.json", {"x": [1, 2]})
    assert json.loads(path.read_text()) == {"x": [1, 2]} and path.read_text().endswith("\n")
    assert write_json(tmp_path / "b.json", {"b": 1, "a": 2}, indent=4, sort_keys=True).read_text() == (
        '{\n    "a": 2,\n    "b": 1\n}\n')
    save_torch(tmp_path / "t.pt", {"w": torch.arange(3)})
    assert torch.equal(torch.load(tmp_path / "t.pt")["w"], torch.arange(3))

    def failing(tmp):
        tmp.write_text("partial")
        raise RuntimeError("disk full")

    write_text(tmp_path / "keep.txt", "old")
    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(tmp_path / "keep.txt", failing)
    assert (tmp_path / "keep.txt").read_text() == "old"  # the target is untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.json", "keep.txt", "t.pt"]  # no .tmp left


def test_demo_runs_the_ngp_preset_and_train_the_demo_preset_by_default():
    from nerfkern import cli
    from nerfkern.nerf.config import PRESETS

    parser = cli.build_parser()
    assert cli.DEMO_PRESET in PRESETS
    assert parser.parse_args(["demo"]).preset == cli.DEMO_PRESET == "ngp"
    assert parser.parse_args(["train", "--data", "x"]).preset is None  # chosen from the dataset (nerfkern.nerf.auto)
    assert parser.parse_args(["demo", "--preset", "demo"]).preset == "demo"


# ------------------------------------------------- run folders of the earlier release

#: Run folders written by the release before the per-component configuration (format 1: a flat
#: ``config.json``, the state under ``"renderer"`` with ``coarse.``/``fine.``/``estimator.``/
#: ``proposal.`` keys), two steps into four, one per sampler.
FORMAT1_RUNS = Path(__file__).parent / "data" / "format1_runs"


@pytest.mark.parametrize("name", ["tiny-hier", "ngp-occgrid", "tiny-prop"])
def test_format1_run_folders_resume(scene, tmp_path, name):
    import shutil

    run = tmp_path / name
    shutil.copytree(FORMAT1_RUNS / name, run)
    old = torch.load(run / "checkpoint.pt", weights_only=False)
    assert "format" not in old and "renderer" in old and old["step"] == 2
    res = train(scene, out_dir=tmp_path, name=name, resume=True, progress=False, evaluate_after=False, log=_quiet)
    assert [h["step"] for h in res.history] == [4] and res.metrics["timing"]["steps"] == 4
    # every tensor of the old state went somewhere: same count, same values at the start (the
    # optimiser state was loaded into the same parameters: two more steps changed them)
    new = torch.load(run / "checkpoint.pt", weights_only=False)
    assert new["format"] == 2 and len(new["model"]) == len(old["renderer"])
    assert json.loads((run / "config.json").read_text())["format"] == 2
    kind = {"tiny-hier": "hierarchical", "ngp-occgrid": "occgrid", "tiny-prop": "proposal"}[name]
    assert new["config"]["sampler"]["kind"] == kind and new["config"]["preset"] == old["config"]["preset"]


def test_format1_configs_convert_and_a_foreign_checkpoint_is_refused(scene, tmp_path):
    import shutil

    from nerfkern.nerf.config import NGPFieldConfig, OccGridConfig

    flat = json.loads((FORMAT1_RUNS / "ngp-occgrid" / "config.json").read_text())
    cfg = TrainConfig.from_dict(flat)
    assert isinstance(cfg.field, NGPFieldConfig) and isinstance(cfg.sampler, OccGridConfig)
    assert (cfg.field.hash_levels, cfg.field.hash_log2_size, cfg.sampler.resolution) == (2, 8, 8)
    assert (cfg.sampler.step_size, cfg.optim.batch_rays, cfg.data.downscale) == (0.025, 64, 4)
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    run = tmp_path / "broken"
    shutil.copytree(FORMAT1_RUNS / "tiny-hier", run)
    ckpt = torch.load(run / "checkpoint.pt", weights_only=False)
    ckpt["renderer"] = {"nonsense.weight": torch.zeros(1)}
    torch.save(ckpt, run / "checkpoint.pt")
    with pytest.raises(ValueError, match="does not fit this release's model"):
        train(scene, out_dir=tmp_path, name="broken", resume=True, progress=False, evaluate_after=False, log=_quiet)
    ckpt["config"] = {"format": 7}
    torch.save(ckpt, run / "checkpoint.pt")
    with pytest.raises(ValueError, match="cannot resume .*config format 7 is not known"):
        train(scene, out_dir=tmp_path, name="broken", resume=True, progress=False, evaluate_after=False, log=_quiet)
