"""The Instant-NGP field (nerfkern.nerf.fields.ngp): shapes, backend twins, gradients, trunc_exp."""

import dataclasses
import math

import pytest
import torch

import nerfkern
import nerfkern.reference as reference
from nerfkern.nerf.fields import count_parameters
from nerfkern.nerf.fields.ngp import TRUNC_EXP_CLAMP, NGPField, trunc_exp

BOX = (-1.0, -0.5, -1.5, 1.0, 1.5, 0.5)


def _field(**kw):
    torch.manual_seed(kw.pop("seed", 0))
    args = dict(n_levels=4, n_features_per_level=2, log2_hashmap_size=10, base_resolution=4, max_resolution=32,
                width=16)
    args.update(kw)
    return NGPField(BOX, **args)


def _points(n, seed=0, dtype=torch.float32, margin=0.0):
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(BOX[:3], dtype=dtype), torch.tensor(BOX[3:], dtype=dtype)
    u = torch.rand(n, 3, generator=g, dtype=dtype) * (1 + 2 * margin) - margin
    return lo + u * (hi - lo)


def test_architecture_and_parameter_count():
    f = NGPField(BOX)  # the defaults: 16 levels, F = 2, T = 2^17, N_0 = 16, N_max = 512, width 64, SH degree 4
    assert f.encoding.table.shape == (16, 2**17, 2)
    assert f.encoding.resolutions[0] == 16 and f.encoding.resolutions[-1] == 512
    assert [m.in_features for m in f.density_mlp if isinstance(m, torch.nn.Linear)] == [32, 64]
    assert f.density_mlp[-1].out_features == 16
    assert f.color_in.in_features == 16 + 16 and f.color_in.out_features == 64
    assert [m.out_features for m in f.color_mlp if isinstance(m, torch.nn.Linear)] == [64, 3]
    assert all(m.bias is None for m in f.modules() if isinstance(m, torch.nn.Linear))
    mlp = 32 * 64 + 64 * 16 + 32 * 64 + 64 * 64 + 64 * 3
    assert count_parameters(f) == 16 * 2**17 * 2 + mlp
    assert float(f.encoding.table.detach().abs().max()) <= 1e-4  # Instant-NGP's uniform +-1e-4


def test_shapes_ranges_broadcast_and_density():
    f = _field()
    x = _points(6 * 5).reshape(6, 5, 3)
    d = torch.randn(6, 1, 3)
    rgb, sigma = f(x, d)
    assert rgb.shape == (6, 5, 3) and sigma.shape == (6, 5)
    assert bool((rgb > 0).all() and (rgb < 1).all() and (sigma > 0).all())
    rgb2, sigma2 = f(x, d.expand(6, 5, 3) * 2.5)  # per-sample directions, not unit length
    assert torch.allclose(rgb, rgb2, atol=1e-6) and torch.equal(sigma, sigma2)
    assert torch.equal(f.density(x), sigma)
    # the initial table is ~0, so the density starts near exp(density_bias)
    assert torch.allclose(sigma, torch.full_like(sigma, math.exp(-1.0)), rtol=0.05)


def test_density_is_zero_outside_the_box():
    f = _field()
    x = _points(400, margin=0.3)
    lo, hi = torch.tensor(BOX[:3]), torch.tensor(BOX[3:])
    inside = ((x >= lo) & (x <= hi)).all(-1)
    assert 0 < int(inside.sum()) < 400
    sigma = f.density(x)
    assert bool((sigma[~inside] == 0).all()) and bool((sigma[inside] > 0).all())


def test_forward_is_the_documented_network():
    """The field equals the module docstring's formula written out with the reference twins."""
    f = _field(density_bias=-0.5).double()
    with torch.no_grad():
        f.encoding.table.uniform_(-1, 1)
    x, d = _points(50, dtype=torch.float64), torch.randn(50, 3, dtype=torch.float64)
    rgb, sigma = f(x, d)
    lo, hi = torch.tensor(BOX[:3], dtype=torch.float64), torch.tensor(BOX[3:], dtype=torch.float64)
    enc = f.encoding
    e = reference.hash_grid_encoding((x - lo) / (hi - lo), enc.table, enc.base_resolution, enc.per_level_scale)
    w1, w2 = f.density_mlp[0].weight, f.density_mlp[2].weight
    h = torch.relu(e @ w1.T) @ w2.T
    s = reference.spherical_harmonics_encoding(d / d.norm(dim=-1, keepdim=True), 4)
    c = torch.relu(torch.cat([h, s], -1) @ f.color_in.weight.T)
    c = torch.sigmoid(torch.relu(c @ f.color_mlp[0].weight.T) @ f.color_mlp[2].weight.T)
    assert torch.allclose(sigma, torch.exp(h[:, 0] - 0.5), rtol=1e-12, atol=0)
    assert torch.allclose(rgb, c, rtol=1e-12, atol=1e-14)


def test_backend_twins_agree_outputs_and_gradients():
    f = _field().double()
    with torch.no_grad():
        f.encoding.table.uniform_(-1, 1)  # features of order 1, so every layer matters
    x = _points(8 * 7, seed=1, dtype=torch.float64).reshape(8, 7, 3)
    d = torch.randn(8, 1, 3, dtype=torch.float64)
    out = {}
    for backend in ("warp", "torch"):
        f.set_backend(backend)
        assert f.backend == f.encoding.backend == backend
        rgb, sigma = f(x, d)
        loss = (rgb * torch.linspace(0.1, 1, 3, dtype=torch.float64)).sum() + (sigma * sigma).sum()
        out[backend] = (rgb, sigma, torch.autograd.grad(loss, list(f.parameters())))
    (rgb_w, sig_w, g_w), (rgb_t, sig_t, g_t) = out["warp"], out["torch"]
    assert torch.allclose(rgb_w, rgb_t, rtol=1e-12, atol=1e-14)
    assert torch.allclose(sig_w, sig_t, rtol=1e-12, atol=1e-14)
    for a, b in zip(g_w, g_t):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-12)


def test_backends_use_the_switched_ops():
    f = _field()
    assert f.ops.hash_grid_encoding is nerfkern.hash_grid_encoding
    assert f.ops.spherical_harmonics_encoding is nerfkern.spherical_harmonics_encoding
    f.set_backend("torch")
    assert f.ops.hash_grid_encoding is reference.hash_grid_encoding
    assert f.ops.spherical_harmonics_encoding is reference.spherical_harmonics_encoding


def test_gradients_reach_the_table_rows_the_points_touch_and_every_layer():
    f = _field()
    x = _points(64, seed=2)
    rgb, sigma = f(x, torch.randn(64, 3))
    (rgb.sum() + sigma.sum()).backward()
    for name, p in f.named_parameters():
        assert p.grad is not None and bool(p.grad.abs().sum() > 0), name
    g = f.encoding.table.grad  # [L, T, F]: 64 points touch at most 8 * 64 rows per level
    touched = (g != 0).any(-1).sum(-1)
    assert bool((touched > 0).all()) and bool((touched <= 8 * 64).all())
    assert int(touched.sum()) < g.shape[0] * g.shape[1]


def test_training_steps_fit_a_target():
    """A few Adam steps on the table and the MLPs move the field toward a target colour and density."""
    f = _field()
    opt = torch.optim.Adam(f.parameters(), lr=1e-2, betas=(0.9, 0.99), eps=1e-15)
    x, d = _points(256, seed=3), torch.randn(256, 3)
    target = torch.tensor([0.9, 0.2, 0.4])

    def loss_fn():
        rgb, sigma = f(x, d)
        return ((rgb - target) ** 2).mean() + ((sigma - 3.0) ** 2).mean()

    first = float(loss_fn().detach())
    for _ in range(60):
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        opt.step()
    assert float(loss_fn().detach()) < 0.1 * first


def test_trunc_exp_forward_and_clamped_backward():
    x = torch.tensor([-40.0, -15.0, -3.0, 0.0, 2.5, 15.0, 20.0, 80.0], dtype=torch.float64, requires_grad=True)
    y = trunc_exp(x)
    assert torch.equal(y, torch.exp(x.detach()))  # forward: plain exp (inf at 80 stays inf)
    g = torch.linspace(0.5, 2.0, 8, dtype=torch.float64)
    (grad,) = torch.autograd.grad(y, x, g)
    assert TRUNC_EXP_CLAMP == 15.0
    assert torch.equal(grad, g * torch.exp(x.detach().clamp(-15.0, 15.0)))
    assert bool(torch.isfinite(grad).all())
    assert grad[-1] == g[-1] * math.exp(15.0) and grad[0] == g[0] * math.exp(-15.0)
    # inside the clamp it is exp, derivatives included
    xs = torch.linspace(-4, 4, 9, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(trunc_exp, (xs,))


def test_bf16_autocast_is_close():
    f = _field()
    with torch.no_grad():
        f.encoding.table.uniform_(-0.5, 0.5)
    x, d = _points(128, seed=4), torch.randn(128, 3)
    rgb, sigma = f(x, d)
    f.autocast_bf16 = True
    rgb16, sigma16 = f(x, d)
    assert rgb16.dtype == torch.float32 and sigma16.dtype == torch.float32
    assert (rgb16 - rgb).abs().max() < 0.05 and ((sigma16 - sigma).abs() / sigma).max() < 0.1


def test_bf16_auto_follows_the_device(monkeypatch):
    import nerfkern.nerf.fields.ngp as ngp_module

    f = _field()
    x, d = _points(64, seed=5), torch.randn(64, 3)
    rgb, sigma = f(x, d)
    f.autocast_bf16 = True
    rgb16, _ = f(x, d)
    f.autocast_bf16 = "auto"
    for native, want in ((False, rgb), (True, rgb16)):
        monkeypatch.setattr(ngp_module, "native_bf16", lambda device, native=native: native)
        assert f._autocast(x) is native
        assert torch.equal(f(x, d)[0], want)
    assert not f._autocast(x.double())  # float64 inputs never autocast


def test_native_bf16_is_a_cached_bool():
    from nerfkern.nerf.runtime import native_bf16

    assert native_bf16("cpu") in (True, False) and native_bf16(torch.device("cpu")) is native_bf16("cpu")
    assert native_bf16("meta") is False


def test_validation():
    with pytest.raises(ValueError, match="aabb"):
        NGPField((0, 0, 0, 1, 1))
    with pytest.raises(ValueError, match="aabb"):
        NGPField((0, 0, 0, 1, -1, 1))
    with pytest.raises(ValueError, match="width must be >= 1"):
        NGPField(BOX, width=0)
    with pytest.raises(ValueError, match="sh_degree"):
        NGPField(BOX, sh_degree=5)
    with pytest.raises(TypeError, match="log2_hashmap_size"):
        NGPField(BOX, log2_hashmap_size=12.0)
    with pytest.raises(ValueError, match="density_bias"):
        NGPField(BOX, density_bias=float("nan"))
    with pytest.raises(ValueError, match="backend"):
        NGPField(BOX, backend="jax")
    with pytest.raises(TypeError, match="autocast_bf16"):
        NGPField(BOX, autocast_bf16=1)
    with pytest.raises(ValueError, match="autocast_bf16"):
        NGPField(BOX, autocast_bf16="yes")
    f = _field()
    with pytest.raises(ValueError, match=r"x must have shape \[\.\.\., 3\]"):
        f(torch.rand(4, 2), torch.rand(4, 3))
    with pytest.raises(ValueError, match=r"d must have shape \[\.\.\., 3\]"):
        f(torch.rand(4, 3), torch.rand(4, 2))
    with pytest.raises(ValueError, match=r"x must have shape"):
        f.density(torch.rand(4))


# ------------------------------------------------------------------ the ngp preset


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from nerfkern.nerf.scene import make_scene

    return make_scene(tmp_path_factory.mktemp("scene"), n_train=8, n_val=1, n_test=2, size=20, supersample=1)


def _quiet(*_):
    pass


#: the ngp preset shrunk for tests: a small table and grid, few rays, fixed threads
SMALL = dict(hash_levels=4, hash_log2_size=12, hash_base_resolution=4, hash_max_resolution=32, width=16,
             grid_resolution=16, grid_update_every=4, grid_warmup_steps=8, batch_rays=128, threads=1,
             adaptive_threads=False, max_train_seconds=None, eval_views=1, log_every=1, lr_warmup_steps=4)


def test_ngp_preset_is_instant_ngp(scene, tmp_path):
    from nerfkern.nerf.config import PRESETS, TrainConfig, make_config
    from nerfkern.nerf.train import Trainer

    cfg = make_config("ngp")
    assert "ngp" in PRESETS and cfg.preset == "ngp"
    f, o = cfg.field, cfg.optim
    assert (f.kind, cfg.sampler.kind, o.adam_betas, o.adam_eps, o.lr) == ("ngp", "occgrid", (0.9, 0.99), 1e-15, 1e-2)
    assert o.lr_final < o.lr and cfg.sampler.early_stop_eps > 0 and cfg.data.aabb == "auto"
    assert (f.hash_features, f.sh_degree, f.width) == (2, 4, 64) and f.hash_levels >= 8
    assert f.hash_log2_size <= 17 and f.autocast_bf16 == "auto" and o.adam_fused
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg  # the betas survive the JSON round trip as a tuple
    # the other presets keep torch's Adam defaults and the NeRF MLP
    for name in ("demo", "tiny", "vanilla"):
        other = make_config(name)
        o = other.optim
        assert (other.field.kind, o.adam_betas, o.adam_fused, o.lr_warmup_steps) == ("nerf", (0.9, 0.999), False, 0)
    trainer = Trainer(scene, make_config("ngp", **SMALL), out_dir=tmp_path, name="setup", log=_quiet)
    r = trainer.model
    assert isinstance(r.field, NGPField) and r.fine_field is None and type(r.sampler).__name__ == "OccGridSampler"
    assert r.field.aabb == r.aabb == r.sampler.aabb == trainer.train_ds.aabb  # the hash grid covers the dataset's box
    assert r.field.encoding.table.shape == (4, 2**12, 2) and r.field.autocast_bf16 == "auto"
    assert tuple(r.renderer.background.tolist()) == (1.0, 1.0, 1.0)  # the scene's images are composited on white
    group = trainer.optimizer.param_groups[0]
    assert group["betas"] == (0.9, 0.99) and group["eps"] == 1e-15 and group["fused"]
    assert group["lr"] == pytest.approx(1e-2 * 0.01)  # the warm-up starts at 1%


def test_lr_warmup_then_exponential_decay():
    from nerfkern.nerf.config import make_config
    from nerfkern.nerf.train import _lr_at

    cfg = make_config("ngp", steps=100, lr=1e-2, lr_final=1e-3, lr_warmup_steps=10)
    decay = [1e-2 * 0.1 ** (s / 100) for s in range(101)]
    assert _lr_at(cfg, 0) == pytest.approx(0.01 * decay[0])
    assert _lr_at(cfg, 5) == pytest.approx((0.01 + 0.99 * 0.5) * decay[5])
    assert [_lr_at(cfg, s) for s in range(10, 101)] == pytest.approx(decay[10:])
    demo = make_config("demo")  # no warm-up: the schedule is exactly the exponential one
    o = demo.optim
    assert [_lr_at(demo, s) for s in (0, 7, o.steps)] == [o.lr * (o.lr_final / o.lr) ** (s / o.steps)
                                                         for s in (0, 7, o.steps)]


@pytest.mark.parametrize("backend", ["warp", "torch"])
def test_ngp_short_training(scene, tmp_path, backend):
    from nerfkern.nerf.config import make_config
    from nerfkern.nerf.train import train

    cfg = make_config("ngp", backend=backend, steps=60, **SMALL)
    res = train(scene, cfg, out_dir=tmp_path, name="run", progress=False, log=_quiet)
    losses = [h["loss"] for h in res.history]
    assert len(losses) == 60
    assert sum(losses[-5:]) < 0.6 * sum(losses[:5]), (losses[:5], losses[-5:])
    est = res.model.sampler.estimator
    occupied = float(est.binaries.float().mean())
    assert 0.0 < occupied < 1.0  # the grid was refreshed from the density: some cells empty, some not
    t = res.metrics["timing"]
    assert 0 < t["samples_per_ray_mean"] <= t["marched_per_ray_mean"]
    assert res.metrics["config"]["field"]["kind"] == "ngp" and 5.0 < res.metrics["psnr_mean"] < 60.0
    assert (tmp_path / "run" / "test" / "r_0.png").is_file()


def test_ngp_backends_train_alike(scene, tmp_path):
    from nerfkern.nerf.config import make_config
    from nerfkern.nerf.train import train

    runs = []
    for backend in ("warp", "torch"):
        cfg = make_config("ngp", backend=backend, steps=6, **{**SMALL, "autocast_bf16": False})
        res = train(scene, cfg, out_dir=tmp_path, name=backend, progress=False, evaluate_after=False, log=_quiet)
        runs.append([h["loss"] for h in res.history])
    assert runs[0] == pytest.approx(runs[1], rel=1e-3)


def test_ngp_resume_round_trip(scene, tmp_path):
    from nerfkern.nerf.config import make_config
    from nerfkern.nerf.train import train

    cfg = make_config("ngp", steps=12, **{**SMALL, "autocast_bf16": False})
    straight = train(scene, cfg, out_dir=tmp_path, name="straight", progress=False, evaluate_after=False, log=_quiet)
    train(scene, cfg, out_dir=tmp_path, name="resumed", progress=False, evaluate_after=False, stop_at=6, log=_quiet)
    resumed = train(scene, cfg, out_dir=tmp_path, name="resumed", resume=True, progress=False, evaluate_after=False,
                    log=_quiet)
    assert [h["loss"] for h in resumed.history] == pytest.approx([h["loss"] for h in straight.history], rel=1e-4)
    assert torch.equal(resumed.model.sampler.estimator.binaries, straight.model.sampler.estimator.binaries)


def test_ngp_config_validation(scene, tmp_path):
    from nerfkern.nerf.config import make_config, validate_config
    from nerfkern.nerf.model import build_model
    from nerfkern.nerf.train import Trainer

    for kw, exc, match in [
        (dict(field="mlp"), ValueError, "field must be one of"),
        (dict(n_coarse=8), ValueError, "n_coarse is a setting of the hierarchical sampler, but this configuration's "
                                       "sampler is 'occgrid'"),
        (dict(depth=3), ValueError, "depth is a setting of the nerf field, but this configuration's field is 'ngp'"),
        (dict(hash_levels=0), ValueError, "hash_levels must be >= 1"),
        (dict(hash_features=1.5), TypeError, "hash_features must be an int"),
        (dict(hash_log2_size=31), ValueError, "hash_log2_size must be >= 0 and <= 30, got 31"),
        (dict(hash_base_resolution=0), ValueError, "hash_base_resolution must be >= 1"),
        (dict(hash_max_resolution=8.0), ValueError, "hash_max_resolution must be >= 16"),
        (dict(sh_degree=5), ValueError, "sh_degree must be >= 1 and <= 4, got 5"),
        (dict(density_bias=float("inf")), ValueError, "density_bias must be finite"),
        (dict(adam_betas=0.9), TypeError, "adam_betas must be 2 numbers"),
        (dict(adam_betas=(0.9,)), TypeError, "adam_betas must be 2 numbers"),
        (dict(adam_betas=(0.9, 1.0)), ValueError, r"adam_betas\[1\] must be >= 0 and < 1, got 1.0"),
        (dict(adam_fused=1), TypeError, "adam_fused must be a bool"),
        (dict(lr_warmup_steps=-1), ValueError, "lr_warmup_steps must be >= 0"),
    ]:
        with pytest.raises(exc, match=match):
            make_config("ngp", **kw)
    with pytest.raises(ValueError, match="field 'ngp' needs a scene box"):  # no box given and none from a dataset
        build_model(make_config("ngp", sampler="hierarchical"), 2.0, 6.0, None)
    # aabb=None (set directly: make_config ignores None overrides): the dataset's box, as for the occupancy grid
    small = {k: v for k, v in SMALL.items() if not k.startswith("grid")}
    cfg = make_config("ngp", sampler="hierarchical", **small)
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, aabb=None))
    validate_config(cfg)
    trainer = Trainer(scene, cfg, out_dir=tmp_path, name="nobox", log=_quiet)
    assert trainer.model.field.aabb == trainer.train_ds.aabb


def test_ngp_field_under_the_hierarchical_sampler(scene, tmp_path):
    """The field is a drop-in for NeRFMLP: the hierarchical sampler renders with it too."""
    from nerfkern.nerf.config import make_config
    from nerfkern.nerf.train import train

    cfg = make_config("ngp", sampler="hierarchical", n_coarse=8, n_fine=8, steps=40,
                      **{k: v for k, v in SMALL.items() if not k.startswith("grid")})
    res = train(scene, cfg, out_dir=tmp_path, name="hier", progress=False, log=_quiet)
    assert isinstance(res.model.field, NGPField) and type(res.model.sampler).__name__ == "HierarchicalSampler"
    losses = [h["loss"] for h in res.history]
    assert sum(losses[-5:]) < 0.7 * sum(losses[:5]), (losses[:5], losses[-5:])


def test_cli_runs_the_ngp_preset(scene, tmp_path, capsys):
    from nerfkern import cli

    assert "ngp" in cli.PRESET_NAMES
    rc = cli.main(["demo", "--data", str(scene), "--preset", "ngp", "--steps", "3", "--batch-rays", "64",
                   "--eval-views", "1", "--threads", "1", "--out", str(tmp_path), "--name", "ngp", "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0 and "training ngp" in out and "test PSNR" in out
    assert (tmp_path / "ngp" / "metrics.json").is_file()


def test_thread_governor_first_probe():
    from nerfkern.nerf.runtime import ThreadGovernor

    old = torch.get_num_threads()
    try:
        for first, want in ((None, [100]), (10, [10, 110])):  # steps (1-based) where a 1-thread probe starts
            gov = ThreadGovernor(2, first_probe=first)
            used = []
            for _ in range(130):  # equal speeds: the governor stays at 2 threads, probing on schedule
                used.append(gov.before_step())
                gov.after_step(0.01)
            probes = [k + 1 for k, t in enumerate(used) if t == 1 and used[k - 1] == 2]
            assert probes == want and used.count(1) == 2 * len(want)
        with pytest.raises(ValueError, match="first_probe must be >= 1"):
            ThreadGovernor(2, first_probe=0)
    finally:
        torch.set_num_threads(old)


def test_thread_governor_backoff():
    from nerfkern.nerf.runtime import ThreadGovernor

    old = torch.get_num_threads()
    try:
        def probes(gov, speed, n):
            used = []
            for _ in range(n):
                used.append(gov.before_step())
                gov.after_step(speed[used[-1]])
            # steps (1-based) where a probe of the other choice starts, after the switch at step 4-5
            return [k + 1 for k, t in enumerate(used) if k > 5 and t != gov.current and used[k - 1] == gov.current]

        busy = {2: 0.080, 1: 0.010}  # two threads 8x slower: the probes of 2 threads come ever later
        gov = ThreadGovernor(2, probe_every=10, first_probe=4, backoff=True)
        assert probes(gov, busy, 400) == [24, 64, 144, 224, 304, 384]
        assert gov.current == 1 and gov.interval == 80
        plain = ThreadGovernor(2, probe_every=10, first_probe=4)
        assert probes(plain, busy, 60) == [14, 24, 34, 44, 54] and plain.interval == 10
        near = {2: 0.015, 1: 0.010}  # less than 2x apart: no back-off
        gov = ThreadGovernor(2, probe_every=10, first_probe=4, backoff=True)
        assert probes(gov, near, 60) == [14, 24, 34, 44, 54] and gov.interval == 10 and gov.current == 1
        with pytest.raises(TypeError, match="backoff must be a bool"):
            ThreadGovernor(2, backoff=1)
    finally:
        torch.set_num_threads(old)
