"""The NeRF system's proposal sampler (``ProposalSampler``): training with the interlevel
loss on nerfacc's schedule, both backends alike, the sampled intervals, evaluation and chunked
rendering, checkpoints, config and CLI checks. The hierarchical sampler's tests
(tests/test_nerf_*.py) keep proving the default."""

import json

import pytest
import torch

from nerfkern import cli
from nerfkern.nerf.config import HierarchicalConfig, LossConfig, ProposalConfig, TrainConfig, make_config
from nerfkern.nerf.fields import DensityMLP, NeRFMLP
from nerfkern.nerf.losses import NeRFLoss
from nerfkern.nerf.model import NeRFModel, build_model
from nerfkern.nerf.renderer import PassResult
from nerfkern.nerf.samplers import ProposalSampler, make_sampler
from nerfkern.nerf.samplers.proposal import proposal_requires_grad_fn
from nerfkern.nerf.scene import make_scene
from nerfkern.nerf.train import Trainer, train

PROP = dict(sampler="proposal", proposal_samples=(24,), proposal_nerf_samples=12)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    return make_scene(root, n_train=8, n_val=1, n_test=2, size=20, supersample=1)


def _quiet(*_):
    pass


def test_proposal_training_improves_psnr_and_trains_the_proposal_network(scene, tmp_path):
    cfg = make_config("tiny", steps=60, threads=1, eval_views=1, log_every=1, **PROP)
    trainer = Trainer(scene, cfg, out_dir=tmp_path, name="prop", log=_quiet)
    r = trainer.model
    assert isinstance(r.sampler, ProposalSampler) and r.fine_field is None and len(r.sampler.nets) == 1
    net = r.sampler.nets[0]
    assert isinstance(net, DensityMLP) and (net.depth, net.width, net.pos_freqs) == (2, 32, 5)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    interlevel = []
    loss_fn = r.loss.forward

    def loss(out, target):
        terms = loss_fn(out, target)
        if terms.interlevel is not None:
            interlevel.append(float(terms.interlevel.detach()))
        return terms

    r.loss.forward = loss
    trainer.run(progress=False)
    res = trainer.finish()
    psnr = [h["psnr"] for h in res.history]
    assert len(psnr) == 60
    assert sum(psnr[-10:]) / 10 > sum(psnr[:5]) / 5 + 2.0, (psnr[:5], psnr[-10:])
    # the interlevel loss ran (on nerfacc's schedule: early steps nearly all), positive, and moved the network
    assert 40 <= len(interlevel) < 60 and all(v >= 0 for v in interlevel) and interlevel[-1] > 0
    assert any(not torch.equal(before[k], v) for k, v in net.state_dict().items())
    assert len(r.sampler.estimator.prop_cache) == 0  # the levels travel in the outputs, not in the cache
    metrics = json.loads((tmp_path / "prop" / "metrics.json").read_text())
    assert metrics["config"]["sampler"]["kind"] == "proposal" and metrics["config"]["sampler"]["samples"] == [24]
    assert 5.0 < metrics["psnr_mean"] < 60.0
    t = metrics["timing"]
    assert t["samples_per_ray_mean"] == 12 and t["proposal_samples_per_ray"] == 24
    assert "marched_per_ray_mean" not in t
    assert (tmp_path / "prop" / "test" / "r_0.png").is_file()


def test_proposal_backends_train_alike(scene, tmp_path):
    finals = []
    for backend in ("warp", "torch"):
        cfg = make_config("tiny", backend=backend, steps=12, threads=1, log_every=1, **PROP)
        res = train(scene, cfg, out_dir=tmp_path, name=backend, progress=False, evaluate_after=False, log=_quiet)
        finals.append([h["loss"] for h in res.history])
        if backend == "torch":
            assert type(res.model.sampler.estimator).__module__ == "nerfkern.reference.estimators.prop_net"
            assert res.model.sampler.nets[0].backend == "torch"
    assert finals[0] == pytest.approx(finals[1], rel=1e-3)


def test_proposal_checkpoint_resume_continues_the_run(scene, tmp_path):
    cfg = make_config("tiny", steps=16, threads=1, log_every=2, proposal_samples=(16, 12), proposal_nerf_samples=8,
                      proposal_update_steps=4, sampler="proposal")
    straight = train(scene, cfg, out_dir=tmp_path, name="straight", progress=False, evaluate_after=False, log=_quiet)
    train(scene, cfg, out_dir=tmp_path, name="resumed", progress=False, evaluate_after=False, stop_at=7, log=_quiet)
    ckpt = torch.load(tmp_path / "resumed" / "checkpoint.pt", weights_only=False)
    keys = set(ckpt["model"])
    assert {"sampler.nets.0.density_linear.weight", "sampler.nets.1.linears.0.weight"} <= keys
    assert ckpt["config"]["sampler"]["samples"] == [16, 12]
    # the optimiser holds the proposal networks' Adam state too
    assert len(ckpt["optimizer"]["param_groups"][0]["params"]) == len(list(straight.model.parameters()))
    resumed = train(scene, cfg, out_dir=tmp_path, name="resumed", resume=True, progress=False, evaluate_after=False,
                    log=_quiet)
    assert isinstance(resumed.model.sampler, ProposalSampler) and resumed.model.sampler.samples == (16, 12)
    assert [h["loss"] for h in resumed.history] == pytest.approx([h["loss"] for h in straight.history], rel=1e-4)
    for (k, a), b in zip(straight.model.state_dict().items(), resumed.model.state_dict().values()):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6), k


def test_requires_grad_schedule_resumes_where_it_stopped():
    from nerfkern.estimators.prop_net import get_proposal_requires_grad_fn

    ref = get_proposal_requires_grad_fn(target=5.0, num_steps=20)
    expected = [ref(s) for s in range(60)]
    assert not all(expected) and any(expected)
    fn = proposal_requires_grad_fn(5.0, 20, start_step=25)
    assert [fn(s) for s in range(25, 60)] == expected[25:]


def _model(samples=(16,), num=8, sampling_type="uniform", backend="warp", aabb=(-1, -1, -1, 1, 1, 1), near=2.0):
    torch.manual_seed(0)
    net = NeRFMLP(depth=2, width=16, skips=(), pos_freqs=2, dir_freqs=1, density_activation="softplus")
    nets = [DensityMLP(depth=1, width=8, pos_freqs=2) for _ in samples]
    prop = ProposalSampler(nets, samples, num, sampling_type=sampling_type, near=near)
    return NeRFModel(net, prop, near=near, far=6.0, aabb=aabb, backend=backend)


def _update_step(r):
    """Put the model in training mode on a step that trains the proposal networks (nerfacc's
    schedule, from a fresh start: not step 0, then step 1)."""
    r.train()
    r.sampler._schedule = None
    r.before_step(0)
    assert not r.sampler._update_now
    r.before_step(1)
    assert r.sampler._update_now


def _rays(n=64, seed=0, spread=0.8):
    g = torch.Generator().manual_seed(seed)
    o = torch.tensor([0.0, 0.0, 4.0]).expand(n, 3).clone()
    d = torch.cat([torch.rand(n, 2, generator=g) * spread - spread / 2, -torch.ones(n, 1)], -1)  # z-depth t
    return o, d


@pytest.mark.parametrize("sampling_type", ["uniform", "lindisp"])
@pytest.mark.parametrize("samples", [(16,), (16, 12)])
def test_proposal_intervals_tile_inside_each_rays_bounds(samples, sampling_type):
    r = _model(samples, num=8, sampling_type=sampling_type)
    o, d = _rays(64, spread=2.0)  # some rays miss the box
    r.eval()
    out = r(o, d, perturb=True)
    f, edges = out.final, out.final.samples.edges
    assert isinstance(f, PassResult) and out.coarse is None and out.proposal_levels == ()
    assert edges.shape == (64, 9) and f.weights.shape == (64, 8)
    assert out.stats.samples == 64 * 8 and out.stats.proposal == 64 * sum(samples)
    near, far = out.rays.near[:, None], out.rays.far[:, None]
    assert bool((edges >= near - 1e-5).all()) and bool((edges <= far + 1e-5).all())
    assert bool((edges[:, 1:] >= edges[:, :-1]).all())
    assert torch.equal(f.t_starts, edges[:, :-1]) and torch.equal(f.t_ends, edges[:, 1:])
    miss = ~out.rays.hit
    assert bool(miss.any()) and bool(out.rays.hit.any())
    assert torch.equal(f.acc[miss], torch.zeros(int(miss.sum())))
    assert torch.equal(f.rgb[miss], r.renderer.background.expand(int(miss.sum()), 3))


def test_proposal_sampling_concentrates_where_the_proposal_is_dense():
    r = _model((32,), num=16)
    with torch.no_grad():  # a dense proposal: its CDF rises at the box entry, the samples follow
        r.sampler.nets[0].density_linear.bias.fill_(8.0)
    o, d = _rays(8, spread=0.2)
    out = r(o, d)
    near, far = out.rays.near, out.rays.far
    mid = out.final.samples.t.mean(dim=1)
    assert bool((mid < near + 0.25 * (far - near)).all()), (mid, near, far)


def test_interlevel_loss_trains_only_the_proposal_networks():
    r = _model((16, 12), num=8)
    o, d = _rays(32)
    _update_step(r)
    out = r(o, d, perturb=True)
    assert len(out.proposal_levels) == 3 and len(r.sampler.estimator.prop_cache) == 0  # two levels + the final
    terms = r.loss(out, torch.rand(32, 3))
    il = terms.interlevel
    assert il is not None and il.dim() == 0 and float(il.detach()) >= 0
    il.backward()
    for net in r.sampler.nets:
        assert net.density_linear.weight.grad is not None
    assert r.field.density_linear.weight.grad is None  # the fine weights are detached
    r.zero_grad(set_to_none=True)
    r.sampler._update_now = False  # a step off the schedule: the colours reach only the radiance network
    out = r(o, d, perturb=True)
    assert out.proposal_levels == () and r.loss(out, torch.rand(32, 3)).interlevel is None
    out.final.rgb.sum().backward()
    assert r.field.density_linear.weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in r.sampler.parameters())
    # a zero weight turns the term off
    r.loss = NeRFLoss(LossConfig(interlevel_weight=0.0))
    _update_step(r)
    assert r.loss(r(o, d, perturb=True), torch.rand(32, 3)).interlevel is None


def test_proposal_interlevel_loss_is_the_definition():
    """The interlevel loss against nerfacc's ``_pdf_loss`` written out in torch: each final
    interval's weight beyond the proposal mass of the proposal intervals it overlaps (outer
    measure), ``mean(relu(w - outer)^2 / (w + 1e-7))`` over rays and intervals, in ``s``."""
    r = _model((16,), num=8)
    o, d = _rays(16)
    _update_step(r)
    out = r(o, d)
    (p_int, p_cdf), (f_int, _) = out.proposal_levels
    loss = r.loss(out, torch.zeros(16, 3)).interlevel
    w = out.final.weights.detach().double()
    s_f, s_p, c_p = f_int.vals.double(), p_int.vals.double().contiguous(), p_cdf.detach().double()
    # the fine CDF 1 - [T, 0]: the last interval takes the rest (the background's share)
    cdf_f = torch.cat([torch.zeros_like(w[:, :1]), torch.cumsum(w, -1)[:, :-1], torch.ones_like(w[:, :1])], -1)
    wf = cdf_f[:, 1:] - cdf_f[:, :-1]
    m = s_p.shape[1] - 1
    lo = (torch.searchsorted(s_p, s_f[:, :-1].contiguous(), right=True) - 1).clamp(0, m)
    hi = torch.searchsorted(s_p, s_f[:, 1:].contiguous(), right=True).clamp(0, m)
    outer = c_p.gather(1, hi) - c_p.gather(1, lo)
    expected = (torch.clamp(wf - outer, min=0) ** 2 / (wf + 1e-7)).mean()
    assert float(expected) > 0
    assert float(loss) == pytest.approx(float(expected), rel=1e-4, abs=1e-9)


def test_proposal_chunked_rendering_equals_forward_and_backends_agree():
    r = _model((16, 12), num=8)
    r.eval()
    o, d = _rays(50, spread=2.0)
    with torch.no_grad():
        whole = r(o, d).final
    chunked = r.render_rays_chunked(o, d, chunk=7)
    assert torch.allclose(chunked.rgb, whole.rgb, atol=1e-6) and torch.allclose(chunked.depth, whole.depth, atol=1e-5)
    r.set_backend("torch")
    twin = r.render_rays_chunked(o, d, chunk=64)
    assert torch.allclose(twin.rgb, whole.rgb, atol=1e-5) and torch.allclose(twin.acc, whole.acc, atol=1e-5)


def test_proposal_without_a_box_samples_near_far():
    r = _model((16,), num=8, aabb=None)
    o, d = _rays(8)
    edges = r(o, d).final.samples.edges
    assert torch.allclose(edges[:, 0], torch.full((8,), 2.0), atol=0.3) and bool((edges <= 6.0 + 1e-5).all())


def test_proposal_config_and_sampler_checks(scene, tmp_path):
    assert isinstance(TrainConfig().sampler, HierarchicalConfig)  # the default is unchanged
    cfg = make_config("vanilla", sampler="proposal", proposal_samples=[32, 16])
    assert cfg.sampler.samples == [32, 16] and TrainConfig.from_dict(cfg.to_dict()).sampler.samples == (32, 16)
    for field, bad, err in (("proposal_samples", (), ValueError), ("proposal_samples", (0,), ValueError),
                            ("proposal_samples", "64", TypeError), ("proposal_samples", (8.5,), TypeError),
                            ("proposal_nerf_samples", 0, ValueError), ("proposal_depth", 0, ValueError),
                            ("proposal_width", 0, ValueError), ("proposal_pos_freqs", -1, ValueError),
                            ("proposal_sampling_type", "log", ValueError), ("interlevel_weight", -1.0, ValueError),
                            ("interlevel_weight", float("nan"), ValueError),
                            ("proposal_update_target", -1.0, ValueError), ("proposal_update_steps", 0, ValueError)):
        with pytest.raises(err, match=field):
            make_config("tiny", sampler="proposal", **{field: bad})
    with pytest.raises(ValueError, match="proposal_samples is a setting of the proposal sampler"):
        make_config("tiny", proposal_samples=(8,))
    r = build_model(make_config("vanilla", sampler="proposal", proposal_samples=(8, 4)), 2.0, 6.0)
    assert r.fine_field is None and r.aabb is None and r.sampler.samples == (8, 4) and len(r.sampler.nets) == 2
    net = NeRFMLP(depth=2, width=8, skips=())
    with pytest.raises(ValueError, match="lindisp"):
        ProposalSampler([DensityMLP()], [8], 4, "lindisp", near=0.0)
    with pytest.raises(ValueError, match="lindisp"):
        make_sampler(ProposalConfig(sampling_type="lindisp"), near=0.0, box=None)
    assert make_sampler(ProposalConfig(sampling_type="lindisp"), near=0.5, box=None).sampling_type == "lindisp"
    with pytest.raises(ValueError, match="one sample count per proposal network"):
        ProposalSampler([DensityMLP(), DensityMLP()], [8], 4)
    with pytest.raises(TypeError, match=r"nets\[0\]"):
        ProposalSampler([net], [8], 4)
    with pytest.raises(ValueError, match="num_samples"):
        ProposalSampler([DensityMLP()], [8], 0)
    with pytest.raises(ValueError, match="sampling_type"):
        ProposalSampler([DensityMLP()], [8], 4, "log")
    with pytest.raises(TypeError, match="perturb"):
        _model()(*_rays(2), perturb=1)


def _cli_error(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    return capsys.readouterr().err


def test_cli_proposal_options(scene, tmp_path, capsys):
    assert "proposal_samples must be >= 1, got 0" in _cli_error(["demo", "--proposal-samples", "0"], capsys)
    assert "expected comma-separated sample counts" in _cli_error(["demo", "--proposal-samples", "64,"], capsys)
    assert "expected an integer, got 'a'" in _cli_error(["demo", "--proposal-samples", "8,a"], capsys)
    assert "proposal_nerf_samples must be >= 1" in _cli_error(["demo", "--proposal-nerf-samples", "0"], capsys)
    rc = cli.main(["train", "--data", str(scene), "--preset", "tiny", "--sampler", "proposal", "--proposal-samples",
                   "16,8", "--proposal-nerf-samples", "8", "--steps", "6", "--eval-views", "1", "--threads", "1",
                   "--out", str(tmp_path), "--name", "cli", "--no-progress"])
    assert rc == 0 and "test PSNR" in capsys.readouterr().out
    cfg = json.loads((tmp_path / "cli" / "config.json").read_text())
    s = cfg["sampler"]
    assert s["kind"] == "proposal" and s["samples"] == [16, 8] and s["nerf_samples"] == 8
