"""The NeRF system's occupancy-grid sampler (``OccGridSampler``): training with grid
refreshes, both backends alike, evaluation and chunked rendering, checkpoints, config and CLI
checks. The hierarchical sampler's tests (tests/test_nerf_*.py) keep proving the default."""

import json

import pytest
import torch

from nerfkern import cli
from nerfkern.nerf import config as nerf_config
from nerfkern.nerf.config import HierarchicalConfig, OccGridConfig, TrainConfig, make_config
from nerfkern.nerf.fields import NeRFMLP
from nerfkern.nerf.losses import distortion
from nerfkern.nerf.model import NeRFModel, build_model
from nerfkern.nerf.samplers import HierarchicalSampler, OccGridSampler, make_sampler
from nerfkern.nerf.scene import make_scene
from nerfkern.nerf.train import Trainer, train

GRID = dict(sampler="occgrid", grid_resolution=16, grid_warmup_steps=16, grid_update_every=4)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    return make_scene(root, n_train=8, n_val=1, n_test=2, size=20, supersample=1)


def _quiet(*_):
    pass


def test_occgrid_training_refreshes_the_grid_and_the_loss_falls(scene, tmp_path):
    cfg = make_config("tiny", steps=60, threads=1, eval_views=1, log_every=1, **GRID)
    trainer = Trainer(scene, cfg, out_dir=tmp_path, name="occ", log=_quiet)
    r = trainer.model
    assert isinstance(r.sampler, OccGridSampler) and r.fine_field is None  # one network: no fine pass
    est = r.sampler.estimator
    assert not est.binaries.any()  # empty until the first refresh
    trainer.run(progress=False)
    res = trainer.finish()
    losses = [h["loss"] for h in res.history]
    assert len(losses) == 60
    assert sum(losses[-10:]) / 10 < 0.7 * losses[0], (losses[0], losses[-10:])
    assert r.sampler.estimator is est
    occupied = est.binaries.float().mean().item()
    assert 0.0 < occupied < 1.0, occupied
    assert (est.occs > 0).any()
    metrics = json.loads((tmp_path / "occ" / "metrics.json").read_text())
    assert metrics["config"]["sampler"]["kind"] == "occgrid"
    assert 5.0 < metrics["psnr_mean"] < 60.0
    t = metrics["timing"]
    assert 0 < t["samples_per_ray_mean"] <= t["marched_per_ray_mean"]
    assert (tmp_path / "occ" / "test" / "r_0.png").is_file()
    hier = train(scene, make_config("tiny", steps=2, threads=1), out_dir=tmp_path, name="hier", progress=False,
                 evaluate_after=False, log=_quiet).metrics["timing"]
    assert hier["samples_per_ray_mean"] == 16 and "marched_per_ray_mean" not in hier  # 8 + 8, nothing marched


def test_occgrid_backends_train_alike(scene, tmp_path):
    finals, grids = [], []
    for backend in ("warp", "torch"):
        cfg = make_config("tiny", backend=backend, steps=12, threads=1, log_every=1, **GRID)
        res = train(scene, cfg, out_dir=tmp_path, name=backend, progress=False, evaluate_after=False, log=_quiet)
        finals.append([h["loss"] for h in res.history])
        grids.append(res.model.sampler.estimator.binaries.clone())
    assert finals[0] == pytest.approx(finals[1], rel=1e-3)
    assert torch.equal(grids[0], grids[1])


def test_occgrid_checkpoint_resume_keeps_the_grid(scene, tmp_path):
    cfg = make_config("tiny", steps=16, threads=1, log_every=4, **GRID)
    straight = train(scene, cfg, out_dir=tmp_path, name="straight", progress=False, evaluate_after=False, log=_quiet)
    train(scene, cfg, out_dir=tmp_path, name="resumed", progress=False, evaluate_after=False, stop_at=8, log=_quiet)
    ckpt = torch.load(tmp_path / "resumed" / "checkpoint.pt", weights_only=False)
    assert {"sampler.estimator.binaries", "sampler.estimator.occs", "sampler.estimator.aabbs"} <= set(ckpt["model"])
    resumed = train(scene, cfg, out_dir=tmp_path, name="resumed", resume=True, progress=False, evaluate_after=False,
                    log=_quiet)
    assert isinstance(resumed.model.sampler, OccGridSampler)
    assert [h["loss"] for h in resumed.history] == pytest.approx([h["loss"] for h in straight.history], rel=1e-4)
    assert torch.equal(resumed.model.sampler.estimator.binaries, straight.model.sampler.estimator.binaries)


def test_occgrid_without_a_configured_box_takes_the_datasets(scene, tmp_path):
    import dataclasses

    cfg = make_config("tiny", steps=2, threads=1, **GRID)
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, aabb=None))  # as the vanilla preset
    trainer = Trainer(scene, cfg, out_dir=tmp_path, name="nobox", log=_quiet)
    assert trainer.model.aabb == pytest.approx(trainer.train_ds.aabb)
    trainer.run(progress=False)
    assert trainer.global_step == 2


BOX = (-1, -1, -1, 1, 1, 1)


def _model(backend="warp", **kw):
    torch.manual_seed(0)
    net = NeRFMLP(depth=2, width=16, skips=(), pos_freqs=2, dir_freqs=1, density_activation="softplus")
    return NeRFModel(net, OccGridSampler(BOX, resolution=8, **kw), near=2.0, far=6.0, aabb=BOX, backend=backend)


def _rays(n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    o = torch.tensor([0.0, 0.0, 4.0]).expand(n, 3).clone()
    d = torch.cat([torch.rand(n, 2, generator=g) * 0.8 - 0.4, -torch.ones(n, 1)], -1)  # z-depth t: d_z = -1
    return o, d


def test_occgrid_render_empty_and_full_grid():
    r = _model()
    o, d = _rays()
    out = r(o, d)
    assert out.final.samples.packed and out.coarse is None
    assert out.final.t_starts.shape[0] == 0 and out.stats.marched == 0  # empty grid: nothing to sample
    assert torch.equal(out.final.rgb, r.renderer.background.expand(64, 3))
    assert torch.equal(out.final.acc, torch.zeros(64))
    r.sampler.estimator.binaries[:] = True
    full = r(o, d)
    f, s = full.final, full.final.samples
    n = f.t_starts.shape[0]
    assert n > 0 and full.stats.marched >= n == full.stats.samples and full.stats.rays == 64
    # z-depths: starts and midpoints inside each ray's [near, far] of the box (as in nerfacc, the
    # last step may end past far), sorted by ray, intervals of the grid's step
    near, far = full.rays.near[s.ray_indices], full.rays.far[s.ray_indices]
    dnorm = torch.linalg.vector_norm(d, dim=-1)[s.ray_indices]
    step = r.sampler.step_size
    assert bool((f.t_starts >= near - 1e-5).all()) and bool(((f.t_starts + f.t_ends) / 2 <= far + 1e-5).all())
    assert bool((f.t_ends <= far + step / dnorm + 1e-5).all())
    assert bool((s.ray_indices[1:] >= s.ray_indices[:-1]).all())
    assert torch.allclose((f.t_ends - f.t_starts) * dnorm, torch.full((n,), step), rtol=1e-4)
    dist = distortion(f, full.rays, r.ops.distortion_loss)
    assert dist.shape == (64,) and bool((dist >= 0).all()) and bool((dist > 0).any())
    # gradients reach the network through the packed pass
    (f.rgb.sum() + dist.sum()).backward()
    assert r.field.density_linear.weight.grad.abs().sum() > 0


def test_occgrid_chunked_rendering_equals_forward_and_backends_agree():
    r = _model()
    r.sampler.estimator.binaries[:] = True
    r.sampler.estimator.binaries[:, :4] = False  # half the box empty
    r.eval()
    o, d = _rays(50)
    with torch.no_grad():
        whole = r(o, d).final
    chunked = r.render_rays_chunked(o, d, chunk=7)
    assert torch.allclose(chunked.rgb, whole.rgb, atol=1e-6) and torch.allclose(chunked.depth, whole.depth, atol=1e-5)
    r.set_backend("torch")
    est = r.sampler.estimator
    assert type(est).__module__ == "nerfkern.reference.estimators.occ_grid" and not est.training  # state carried
    assert torch.equal(est.binaries[:, :4], torch.zeros_like(est.binaries[:, :4])) and bool(est.binaries[:, 4:].all())
    twin = r.render_rays_chunked(o, d, chunk=64)
    assert torch.allclose(twin.rgb, whole.rgb, atol=1e-5) and torch.allclose(twin.acc, whole.acc, atol=1e-5)


def test_occgrid_early_stop_keeps_a_prefix_and_before_step_refreshes_the_grid():
    r = _model(early_stop_eps=0.5, warmup_steps=1, update_every=1)
    est = r.sampler.estimator
    est.binaries[:] = True
    with torch.no_grad():
        r.field.density_linear.bias.fill_(6.0)  # dense: the rays turn opaque inside the box
    o, d = _rays(16)
    with torch.no_grad():
        few = r(o, d).stats
    r.sampler.early_stop_eps = 0.0
    r.sampler.alpha_thre = 0.0
    with torch.no_grad():
        every = r(o, d).stats
    assert few.samples < every.samples == every.marched == few.marched
    r.train()
    r.before_step(0)  # one refresh over every cell from the network's density
    dens = r.field.density(est.grid_coords.float() / 8 * 2 - 1 + 1 / 8)
    assert est.occs.shape == dens.shape and bool((est.occs > 0).all())
    r.sampler.update_every = 2
    r.before_step(3)  # not a refresh step: unchanged
    before = est.occs.clone()
    r.before_step(5)
    assert torch.equal(before, est.occs)
    r.before_step(6)  # a refresh step: the EMA moves
    assert not torch.equal(before, est.occs)
    hier = NeRFModel(r.field, HierarchicalSampler(4, 4), aabb=BOX)
    hier.before_step(0)  # a no-op without a grid


def test_density_equals_the_forward_sigma():
    for bf16 in (False, True):
        torch.manual_seed(1)
        net = NeRFMLP(depth=3, width=16, skips=(0,), pos_freqs=3, dir_freqs=1, autocast_bf16=bf16)
        x = torch.rand(5, 7, 3)
        _, sigma = net(x, torch.rand(5, 1, 3))
        assert torch.equal(net.density(x), sigma)
    with pytest.raises(ValueError, match="x must have shape"):
        net.density(torch.rand(4, 2))


def test_occgrid_config_and_sampler_checks(scene, tmp_path):
    assert isinstance(TrainConfig().sampler, HierarchicalConfig)  # the default is unchanged
    assert nerf_config.SAMPLERS == cli.SAMPLER_NAMES
    assert make_config("vanilla", sampler="occgrid").sampler == OccGridConfig()  # any preset, with its defaults
    with pytest.raises(ValueError, match="grid_resolution is a setting of the occgrid sampler, but this "
                                         "configuration's sampler is 'hierarchical'"):
        make_config("demo", grid_resolution=32)
    with pytest.raises(ValueError, match="sampler must be one of"):
        make_config("demo", sampler="grid")
    with pytest.raises(TypeError, match="sampler"):
        make_config("demo", sampler=1)
    for field, bad, err in (("grid_resolution", 0, ValueError), ("grid_levels", 0, ValueError),
                            ("grid_update_every", 0, ValueError), ("grid_warmup_steps", -1, ValueError),
                            ("grid_step_size", 0.0, ValueError), ("grid_step_size", float("inf"), ValueError),
                            ("grid_early_stop_eps", 1.5, ValueError), ("grid_alpha_thre", -0.1, ValueError),
                            ("grid_occ_thre", float("nan"), ValueError), ("grid_ema_decay", 2.0, ValueError),
                            ("grid_cone_angle", -1.0, ValueError), ("grid_resolution", 2.5, TypeError)):
        with pytest.raises(err, match=field):
            make_config("tiny", sampler="occgrid", **{field: bad})
    with pytest.raises(ValueError, match="needs a scene box"):
        build_model(make_config("vanilla", sampler="occgrid"), 2.0, 6.0)  # vanilla has no box
    assert build_model(make_config("vanilla", sampler="occgrid"), 2.0, 6.0, aabb=BOX).fine_field is None
    with pytest.raises(ValueError, match="needs a scene box"):
        make_sampler(OccGridConfig(), near=2.0, box=None)
    with pytest.raises(TypeError, match="cfg must be a HierarchicalConfig"):
        make_sampler("uniform", near=2.0, box=BOX)
    with pytest.raises(ValueError, match="step_size"):
        OccGridSampler(BOX, step_size=-1.0)
    with pytest.raises(ValueError, match="early_stop_eps"):
        OccGridSampler(BOX, early_stop_eps=2.0)
    assert OccGridSampler(BOX).step_size == pytest.approx(2 * 3**0.5 / 256)


def _cli_error(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    return capsys.readouterr().err


def test_cli_sampler_option(scene, tmp_path, capsys):
    assert "invalid choice: 'grid'" in _cli_error(["demo", "--sampler", "grid"], capsys)
    assert "grid_resolution must be >= 1, got 0" in _cli_error(["demo", "--grid-resolution", "0"], capsys)
    rc = cli.main(["train", "--data", str(scene), "--preset", "tiny", "--sampler", "occgrid", "--grid-resolution",
                   "16", "--steps", "6", "--eval-views", "1", "--threads", "1", "--out", str(tmp_path), "--name",
                   "cli", "--no-progress"])
    assert rc == 0 and "test PSNR" in capsys.readouterr().out
    cfg = json.loads((tmp_path / "cli" / "config.json").read_text())
    assert cfg["sampler"]["kind"] == "occgrid" and cfg["sampler"]["resolution"] == 16
    rc = cli.main(["demo", "--data", str(scene), "--preset", "tiny", "--sampler", "occgrid", "--steps", "3",
                   "--eval-views", "1", "--threads", "1", "--out", str(tmp_path), "--name", "demo", "--no-progress"])
    assert rc == 0
    assert json.loads((tmp_path / "demo" / "config.json").read_text())["sampler"]["kind"] == "occgrid"
