"""The splat preset: 3D Gaussians, gsplat's default strategy, L1 + D-SSIM, the 3DGS ply."""

import json

import pytest
import torch

from nerfkern.nerf.config import DefaultStrategyConfig, GaussianFieldConfig, make_config
from nerfkern.nerf.metrics import ssim, ssim_tensor
from nerfkern.nerf.scene import make_scene
from nerfkern.nerf.splat import DefaultStrategy, GaussianModel, export_ply, read_ply, splat_loss
from nerfkern.nerf.splat.loss import SSIMTarget
from nerfkern.nerf.splat.trainer import SplatTrainer


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("splat_scene")
    return make_scene(root, n_train=6, n_val=1, n_test=1, size=24, supersample=1)


def _model(means, scales, opacities=None, sh_degree=1):
    n = means.shape[0]
    opac = torch.zeros(n) if opacities is None else torch.logit(torch.as_tensor(opacities, dtype=torch.float32))
    k = (sh_degree + 1) ** 2
    quats = torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1)
    return GaussianModel(means, torch.log(scales), quats, opac, torch.zeros(n, 1, 3), torch.zeros(n, k - 1, 3),
                         sh_degree=sh_degree)


def _adam(model):
    groups = [{"params": [model.params[n]], "lr": 1e-3, "name": n} for n in model.PARAM_NAMES]
    opt = torch.optim.Adam(groups)
    for p in model.parameters():
        p.grad = torch.ones_like(p)
    opt.step()  # moments exist
    return opt


def _strategy(**kw):
    cfg = DefaultStrategyConfig(**{"refine_start_iter": 0, "refine_every": 1, "reset_every": 1000, **kw})
    return DefaultStrategy(cfg, scene_scale=1.0)


def _info(n, grads, radii=None):
    m2d = torch.zeros(1, n, 2)
    m2d.grad = torch.as_tensor(grads, dtype=torch.float32).reshape(1, n, 2)
    radii = torch.ones(1, n, 2, dtype=torch.int32) if radii is None else radii
    return {"means2d": m2d, "radii": radii, "width": 2, "height": 2, "n_cameras": 1}


def test_clone_split_prune_hand_made():
    # 0: high gradient, small -> clone; 1: high gradient, large -> split; 2: low opacity -> pruned;
    # 3: low gradient, kept as is
    means = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]])
    scales = torch.tensor([[0.005] * 3, [0.05] * 3, [0.005] * 3, [0.005] * 3])
    m = _model(means, scales, opacities=[0.5, 0.5, 0.001, 0.5])
    opt = _adam(m)
    m0, m2 = m.params["means"][0].detach().clone(), m.params["means"][2].detach().clone()
    s1 = torch.exp(m.params["scales"][1]).detach().clone()
    s = _strategy()
    done = s.step_post_backward(m, opt, 1, _info(4, [[1e-3, 0], [1e-3, 0], [0, 0], [0, 0]]))
    assert done == {"cloned": 1, "split": 1, "pruned": 1, "reset": False}
    assert m.num_gaussians == 4 - 1 + 1 + 1  # split: 1 -> 2, prune: -1, clone: +1
    p = m.params
    sc = torch.exp(p["scales"]).detach()
    # the original of the split is gone; its two children have its scales / 1.6
    assert int(((sc - s1 / 1.6).abs() < 1e-6).all(dim=1).sum()) == 2
    assert not bool(((sc - s1).abs() < 1e-6).all(dim=1).any())
    assert int((p["means"] == m0).all(dim=1).sum()) == 2  # clone: an exact copy
    assert not bool((p["means"] == m2).all(dim=1).any())  # pruned
    for g in opt.param_groups:  # optimiser follows the parameters
        q = g["params"][0]
        assert q is m.params[g["name"]]
        assert opt.state[q]["exp_avg"].shape == q.shape
    assert s.state["grad2d"].shape == (5,) and float(s.state["grad2d"].abs().sum()) == 0.0
    # a second refinement step with the new count works
    s.step_post_backward(m, opt, 2, _info(5, torch.zeros(5, 2)))


def test_prune_large_after_reset_and_opacity_reset():
    means = torch.tensor([[0.0, 0, 0], [1.0, 0, 0]])
    m = _model(means, torch.tensor([[0.5] * 3, [0.01] * 3]), opacities=[0.5, 0.5])
    opt = _adam(m)
    s = _strategy(reset_every=4, refine_every=2)
    assert s.step_post_backward(m, opt, 2, _info(2, torch.zeros(2, 2)))["pruned"] == 0  # before the first reset
    done = s.step_post_backward(m, opt, 4, _info(2, torch.zeros(2, 2)))
    assert done["reset"] and m.num_gaussians == 2
    assert torch.allclose(torch.sigmoid(m.params["opacities"]), torch.full((2,), 0.01), atol=1e-6)
    g = next(g for g in opt.param_groups if g["name"] == "opacities")
    assert float(opt.state[g["params"][0]]["exp_avg"].abs().sum()) == 0.0
    done = s.step_post_backward(m, opt, 6, _info(2, torch.zeros(2, 2)))
    assert done["pruned"] == 1 and m.num_gaussians == 1  # larger than prune_scale3d, after a reset


def test_invisible_gaussians_gather_no_gradient():
    m = _model(torch.zeros(2, 3), torch.full((2, 3), 0.005))
    opt = _adam(m)
    s = _strategy(refine_start_iter=10)
    radii = torch.tensor([[[1, 1], [0, 0]]], dtype=torch.int32)
    s.step_post_backward(m, opt, 1, _info(2, [[1.0, 0], [1.0, 0]], radii))
    assert s.state["count"].tolist() == [1.0, 0.0] and s.state["grad2d"][1] == 0


def test_sh_degree_schedule():
    m = GaussianModel.random_in_box(10, (-1, -1, -1, 1, 1, 1), sh_degree=3)
    assert m.params["shN"].shape == (10, 15, 3)
    assert [m.set_sh_degree_for_step(s, 100) for s in (0, 99, 100, 250, 300, 10_000)] == [0, 0, 1, 2, 3, 3]


def test_ply_round_trip(tmp_path):
    m = GaussianModel.random_in_box(7, (-1, -1, -1, 1, 1, 1), sh_degree=2)
    with torch.no_grad():
        m.params["shN"].normal_()
    path = export_ply(m, tmp_path / "g.ply")
    head = path.read_bytes()[:2000].split(b"end_header\n")[0].decode()
    names = [l.split()[2] for l in head.splitlines() if l.startswith("property")]
    assert names[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    assert names[9:33] == [f"f_rest_{i}" for i in range(24)]
    assert names[33:] == ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    assert "format binary_little_endian 1.0" in head and "element vertex 7" in head
    back = read_ply(path)
    for name in m.PARAM_NAMES:
        assert torch.equal(back[name], m.params[name].detach()), name
    # f_rest is channel-major: f_rest_0..7 are red's 8 coefficients
    assert torch.equal(back["shN"][:, :, 0], m.params["shN"].detach()[:, :, 0])


def test_ssim_tensor_matches_metric_and_has_gradient():
    torch.manual_seed(0)
    a, b = torch.rand(16, 16, 3, requires_grad=True), torch.rand(16, 16, 3)
    s = ssim_tensor(a.double(), b.double())
    assert abs(float(s.detach()) - ssim(a.detach(), b)) < 1e-10
    loss, mse = splat_loss(a, b, 0.2)
    loss.backward()
    assert a.grad is not None and float(a.grad.abs().sum()) > 0


@pytest.mark.parametrize("shape", [(23, 31, 3), (40, 17, 1)])
def test_ssim_tensor_band_products_match_the_convolution(shape):
    # the loss's banded matrix products against the metric's separable convolution (values and
    # gradients, float64), on images that are not square
    from nerfkern.nerf.metrics import _ssim_valid, gaussian_window

    g = torch.Generator().manual_seed(1)
    a = torch.rand(*shape, dtype=torch.float64, generator=g).requires_grad_(True)
    b = (a.detach() + 0.1 * torch.randn(*shape, dtype=torch.float64, generator=g)).clamp(0, 1)
    s = ssim_tensor(a, b)
    (ga,) = torch.autograd.grad(s, a)
    ref = _ssim_valid(a, b, gaussian_window(11, 1.5), 1.0, 0.01, 0.03)
    (gr,) = torch.autograd.grad(ref, a)
    s, ref = float(s.detach()), float(ref.detach())
    assert abs(s - ssim(a.detach(), b)) < 1e-12 and abs(s - ref) < 1e-12
    assert float(ga.abs().max()) > 0 and torch.allclose(ga, gr, rtol=0, atol=1e-12 * float(gr.abs().max()))
    loss, mse = splat_loss(a, b, 0.2)
    assert not mse.requires_grad and float(mse) == float(((a.detach() - b) ** 2).mean())


def _loss_through_ssim_tensor(pred, gt, lam=0.2):
    # the loss as it was: L1 and the five-map SSIM of ssim_tensor
    l1 = (pred - gt).abs().mean()
    return (1.0 - lam) * l1 + lam * (1.0 - ssim_tensor(pred, gt))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", [(100, 100, 3), (64, 80, 3)])
def test_loss_with_a_target_is_bitwise_ssim_tensors(dtype, shape):
    # the ground truth's blurred maps made once (SSIMTarget) and the prediction's three: the same
    # loss value and gradient, bit for bit, as the five stacked maps of ssim_tensor
    g = torch.Generator().manual_seed(3)
    gt = torch.rand(*shape, generator=g, dtype=dtype)
    pred = (gt + 0.1 * torch.randn(*shape, generator=g, dtype=dtype)).requires_grad_(True)
    want = _loss_through_ssim_tensor(pred, gt)
    (g_want,) = torch.autograd.grad(want, pred)
    target = SSIMTarget(gt)
    assert not target.mu_y.requires_grad and target.mu_y.shape == (shape[2], 1, shape[0] - 10, shape[1] - 10)
    for t in (target, target, None):  # reused, and made inside
        loss, mse = splat_loss(pred, gt, 0.2, t)
        (g_got,) = torch.autograd.grad(loss, pred)
        assert torch.equal(loss, want) and torch.equal(g_got, g_want)
        assert torch.equal(mse, ((pred.detach() - gt) ** 2).mean())
    l1, _ = splat_loss(pred, gt, 0.0, target)
    assert torch.equal(l1, (pred - gt).abs().mean())


def test_loss_target_validation():
    with pytest.raises(ValueError, match="gt must have shape"):
        SSIMTarget(torch.rand(20, 20))
    with pytest.raises(ValueError, match="smaller than win_size"):
        SSIMTarget(torch.rand(10, 30, 3))
    with pytest.raises(ValueError, match="target is an SSIMTarget of a"):
        splat_loss(torch.rand(20, 20, 3), torch.rand(20, 20, 3), 0.2, SSIMTarget(torch.rand(20, 21, 3)))
    with pytest.raises(ValueError, match="pred and gt must both have shape"):
        splat_loss(torch.rand(20, 20, 3), torch.rand(20, 21, 3))


def test_trainer_keeps_one_target_per_image(scene, tmp_path, monkeypatch):
    cfg = make_config("splat", steps=4, init_points=50, max_train_seconds=None)
    tr = SplatTrainer(scene, cfg, out_dir=tmp_path, name="run", log=lambda s: None)
    batches = [tr.next_batch() for _ in range(len(tr.train_ds) + 1)]  # one image drawn twice
    targets = [tr._ssim_target(b) for b in batches]
    assert len(tr._targets) == len(tr.train_ds) and targets[-1] is tr._targets[batches[-1].index]
    assert all(torch.equal(t.gt, b.rgb) for t, b in zip(targets, batches))
    # a batch of another image under a cached index gets its own target
    odd = type(batches[0])(batches[0].index, batches[0].viewmat, batches[0].K, 1.0 - batches[0].rgb)
    assert torch.equal(tr._ssim_target(odd).gt, odd.rgb)
    monkeypatch.setattr(SplatTrainer, "SSIM_TARGET_CACHE_ELEMENTS", 1)
    tr2 = SplatTrainer(scene, make_config("splat", steps=4, init_points=50, max_train_seconds=None),
                       out_dir=tmp_path, name="run2", log=lambda s: None)
    tr2._ssim_target(tr2.next_batch())
    assert tr2._targets == {}
    tr3 = SplatTrainer(scene, make_config("splat", steps=4, init_points=50, ssim_lambda=0.0, max_train_seconds=None),
                       out_dir=tmp_path, name="run3", log=lambda s: None)
    assert tr3._ssim_target(tr3.next_batch()) is None


def test_preset_trains_and_writes_outputs(scene, tmp_path):
    cfg = make_config("splat", steps=24, init_points=300, refine_start_iter=6, refine_every=6, reset_every=18,
                      sh_degree_interval=8, eval_views=1, max_train_seconds=None)
    tr = SplatTrainer(scene, cfg, out_dir=tmp_path, name="run", log=lambda s: None)
    first = [float(tr.step(tr.next_batch())[0]) for _ in range(6)]
    tr.run(progress=False)
    assert tr.model.active_sh_degree == 2
    res = tr.finish()
    last = [h["loss"] for h in tr.history[-2:]]
    assert min(last) < max(first[:2])
    run = tmp_path / "run"
    for f in ("metrics.json", "history.json", "training_curve.png", "checkpoint.pt", "point_cloud.ply", "test/r_0.png"):
        assert (run / f).is_file(), f
    m = json.loads((run / "metrics.json").read_text())
    assert m["gaussians"] == tr.model.num_gaussians and m["render_fps"] > 0 and m["psnr_mean"] > 0
    assert read_ply(run / "point_cloud.ply")["means"].shape[0] == tr.model.num_gaussians
    assert res.metrics["refinements"]


@pytest.mark.parametrize("fused", [True, False])
def test_trainer_honours_adam_fused(scene, tmp_path, fused):
    cfg = make_config("splat", steps=2, init_points=50, adam_fused=fused, max_train_seconds=None)
    tr = SplatTrainer(scene, cfg, out_dir=tmp_path, name="run", log=lambda s: None)
    assert bool(tr.optimizer.defaults["fused"]) is fused
    tr.step(tr.next_batch())
    assert all(tr.optimizer.state[g["params"][0]] for g in tr.optimizer.param_groups)


def test_init_from_points():
    pts = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    m = GaussianModel.from_points(pts, torch.full((4, 3), 0.5), sh_degree=0)
    assert m.num_gaussians == 4 and m.params["shN"].shape == (4, 0, 3)
    assert torch.allclose(m.params["sh0"], torch.zeros(4, 1, 3))
    with pytest.raises(ValueError, match="points"):
        GaussianModel.from_points(torch.zeros(3, 2))


@pytest.mark.parametrize("kw, exc, word", [
    ({"init_points": 0}, ValueError, "init_points"),
    ({"ssim_lambda": 1.5}, ValueError, "ssim_lambda"),
    ({"sh_degree": 5}, ValueError, "sh_degree"),
    ({"prune_opa": 0.0}, ValueError, "prune_opa"),
    ({"refine_every": 0}, ValueError, "refine_every"),
    ({"absgrad": 1}, TypeError, "absgrad"),
    ({"sampler": "occgrid"}, ValueError, "gaussians"),
])
def test_bad_config(kw, exc, word):
    with pytest.raises(exc, match=word):
        make_config("splat", **kw)


def test_bad_field_sampler_pairing():
    with pytest.raises(ValueError, match="default"):
        make_config("ngp", sampler=DefaultStrategyConfig())
    with pytest.raises(ValueError, match="gaussians"):
        make_config("ngp", field=GaussianFieldConfig())


def test_cli_trains_the_splat_preset(scene, tmp_path, capsys):
    from nerfkern.cli import main

    rc = main(["train", "--data", str(scene), "--preset", "splat", "--steps", "4", "--eval-views", "1",
               "--out", str(tmp_path), "--name", "cli", "--no-progress"])
    assert rc == 0 and (tmp_path / "cli" / "point_cloud.ply").is_file()
    assert "Gaussians" in capsys.readouterr().out


def test_nerf_trainer_refuses_the_gaussians(scene, tmp_path):
    from nerfkern.nerf.train import Trainer

    with pytest.raises(ValueError, match="SplatTrainer"):
        Trainer(scene, make_config("splat"), out_dir=tmp_path, log=lambda s: None)
    with pytest.raises(FileNotFoundError, match="cannot resume"):
        SplatTrainer(scene, make_config("splat"), out_dir=tmp_path, name="x", resume=True, log=lambda s: None)


def _resume_cfg(steps=14):
    # densification at steps 4, 8, 12 (clone, split, prune), an opacity reset at 8, SH bands at 3, 6, 9
    return make_config("splat", steps=steps, init_points=100, refine_start_iter=2, refine_every=4, reset_every=8,
                       pause_refine_after_reset=0, refine_stop_iter=13, sh_degree_interval=3, eval_views=1,
                       max_train_seconds=None, checkpoint_every=0, grow_grad2d=1e-5)


def test_resume_continues_exactly(scene, tmp_path):
    """14 steps straight == 7 steps, a checkpoint, a new trainer resumed from it, 7 more: the
    same losses, Gaussians, Adam moments and strategy state, bitwise (the count changes on the way)."""
    from nerfkern.nerf.splat import train_splat

    quiet = dict(progress=False, evaluate_after=False, log=lambda s: None)
    straight = SplatTrainer(scene, _resume_cfg(), out_dir=tmp_path, name="straight", log=lambda s: None)
    straight.run(progress=False)
    first = train_splat(scene, _resume_cfg(), out_dir=tmp_path, name="resumed", stop_at=7, **quiet)
    n7 = first.model.num_gaussians
    torch.manual_seed(123)  # whatever the global RNG did in between, the checkpoint's state is restored
    tr = SplatTrainer(scene, _resume_cfg(), out_dir=tmp_path, name="resumed", resume=True, log=lambda s: None)
    assert tr.global_step == 7 and tr.model.num_gaussians == n7 and tr.model.active_sh_degree == 2
    tr.run(progress=False)
    assert straight.strategy.history and straight.strategy.history == tr.strategy.history
    assert any(h["step"] > 7 and h["cloned"] + h["split"] + h["pruned"] for h in tr.strategy.history)
    assert [h["loss"] for h in tr.history] == [h["loss"] for h in straight.history]
    for name in GaussianModel.PARAM_NAMES:
        a, b = straight.model.params[name], tr.model.params[name]
        assert torch.equal(a, b), name
        sa, sb = straight.optimizer.state[a], tr.optimizer.state[b]
        assert all(torch.equal(sa[k], sb[k]) for k in ("exp_avg", "exp_avg_sq", "step")), name
    for k in ("grad2d", "count"):
        assert torch.equal(straight.strategy.state[k], tr.strategy.state[k])
    assert tr.optimizer.param_groups[0]["lr"] == straight.optimizer.param_groups[0]["lr"]


def test_resume_refuses_what_does_not_fit(scene, tmp_path):
    from nerfkern.nerf.splat import train_splat
    from nerfkern.nerf.train import train

    quiet = dict(progress=False, evaluate_after=False, log=lambda s: None)
    train_splat(scene, _resume_cfg(8), out_dir=tmp_path, name="a", stop_at=4, **quiet)
    with pytest.raises(FileExistsError, match="already holds a run"):
        train_splat(scene, _resume_cfg(8), out_dir=tmp_path, name="a", **quiet)
    with pytest.raises(ValueError, match="already at step 4"):
        train_splat(scene, _resume_cfg(3), out_dir=tmp_path, name="a", resume=True, **quiet)
    with pytest.raises(ValueError, match="needs the run name"):
        train_splat(scene, _resume_cfg(8), out_dir=tmp_path, resume=True, **quiet)
    with pytest.raises(ValueError, match="'gaussians' field"):  # a NeRF preset over a splat run
        train(scene, make_config("tiny"), out_dir=tmp_path, name="a", resume=True, **quiet)
    with pytest.raises(ValueError, match="3D Gaussian splatting run"):
        train(scene, None, out_dir=tmp_path, name="a", resume=True, **quiet)
    ckpt_path = tmp_path / "a" / "checkpoint.pt"
    ckpt = torch.load(ckpt_path, weights_only=False)
    broken = dict(ckpt, strategy={**ckpt["strategy"], "state": {"grad2d": torch.zeros(3), "count": torch.zeros(3)}})
    torch.save(broken, ckpt_path)
    with pytest.raises(ValueError, match="does not fit this run .*strategy's grad2d has 3 rows"):
        train_splat(scene, _resume_cfg(8), out_dir=tmp_path, name="a", resume=True, **quiet)
    shn = ckpt["model"]["params.shN"]
    torch.save(dict(ckpt, model={**ckpt["model"], "params.shN": shn[:, :3]}), ckpt_path)
    with pytest.raises(ValueError, match="SH degree 3 needs shN"):
        train_splat(scene, _resume_cfg(8), out_dir=tmp_path, name="a", resume=True, **quiet)
    opt = ckpt["optimizer"]
    state = {k: dict(v) for k, v in opt["state"].items()}
    state[0]["exp_avg"] = state[0]["exp_avg"][:2]
    torch.save(dict(ckpt, optimizer={**opt, "state": state}), ckpt_path)
    with pytest.raises(ValueError, match="the means moment exp_avg"):
        train_splat(scene, _resume_cfg(8), out_dir=tmp_path, name="a", resume=True, **quiet)
    torch.save(ckpt, ckpt_path)
    res = train_splat(scene, _resume_cfg(8), out_dir=tmp_path, name="a", resume=True, **quiet)
    assert [h["step"] for h in res.history][-1] == 8
