"""The nerfacto preset: the Instant-NGP field over a contracted space, hash-grid proposal networks
that contract as the field does, the preset's composition and a short training run on the
unbounded scene, the demo's scene choice, and the automatic preset choice of ``nerfkern train``
on COLMAP captures."""

import dataclasses
import math

import numpy as np
import pytest
import torch

import nerfkern
from nerfkern.nerf.config import NGPFieldConfig, ProposalConfig, make_config
from nerfkern.nerf.fields import UNIT_BOX, HashDensityField, NGPField
from nerfkern.nerf.model import build_model

BOX = (-1.0, -2.0, 0.0, 3.0, 2.0, 1.0)
SMALL = dict(hash_levels=4, hash_log2_size=10, hash_max_resolution=64.0, width=16)


def _ngp(contraction, backend="torch"):
    torch.manual_seed(0)
    f = NGPField(BOX, n_levels=4, log2_hashmap_size=10, max_resolution=64, width=16, contraction=contraction,
                 backend=backend)
    with torch.no_grad():
        f.encoding.table.normal_(0.0, 0.5)
    return f


def test_ngp_field_contraction_covers_all_space():
    f = _ngp("inf")
    x = torch.randn(300, 3, generator=torch.Generator().manual_seed(0)) * 20.0
    x[0] = torch.tensor([math.inf, 0.0, 0.0])
    u = f.unit_positions(x)
    center, half = torch.tensor([1.0, 0.0, 0.5]), torch.tensor([2.0, 2.0, 0.5])
    want = (nerfkern.contract((x - center) / half) + 2) / 4
    torch.testing.assert_close(u, want)
    assert bool(((u >= 0) & (u <= 1)).all())
    sigma = f.density(x)
    assert bool(torch.isfinite(sigma).all()) and bool((sigma > 0).all())  # every point has a density
    # without a contraction, points outside the box have none
    g = _ngp(None)
    outside = ((x < torch.tensor(BOX[:3])) | (x > torch.tensor(BOX[3:]))).any(dim=-1)
    assert bool((g.density(x)[outside] == 0).all())


def test_ngp_field_contraction_backends_agree_and_bad_choice_is_named():
    x = torch.randn(64, 3, generator=torch.Generator().manual_seed(1)) * 4.0
    d = torch.randn(64, 3, generator=torch.Generator().manual_seed(2))
    a, b = _ngp("l2", "torch"), _ngp("l2", "warp")
    b.load_state_dict(a.state_dict())
    for ya, yb in zip(a(x, d), b(x, d)):
        torch.testing.assert_close(ya, yb, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="contraction"):
        NGPField(BOX, contraction="l1")
    with pytest.raises(ValueError, match="contraction"):
        make_config("ngp", contraction="box")


def test_nerfacto_preset_composition():
    cfg = make_config("nerfacto")
    assert isinstance(cfg.field, NGPFieldConfig) and cfg.field.contraction == "inf"
    assert isinstance(cfg.sampler, ProposalConfig)
    assert cfg.sampler.network == "hashgrid" and cfg.sampler.sampling_type == "piecewise"
    assert len(cfg.sampler.samples) == 2
    assert cfg.loss.interlevel_weight > 0 and cfg.loss.distortion_weight > 0
    assert cfg.data.normalize == "poses" and cfg.data.aabb is None
    cfg = make_config("nerfacto", backend="torch", **SMALL)
    model = build_model(cfg, near=0.01, far=20.0)
    assert model.aabb is None  # rays run over [near, far], unclipped
    assert model.field.contraction == "inf" and model.field.aabb == UNIT_BOX
    for net in model.sampler.nets:  # the proposal networks contract the same box the same way
        assert isinstance(net, HashDensityField)
        assert net.contraction == model.field.contraction and net.aabb == model.field.aabb
    # a box of the run's is the contraction's inner region, still unclipped
    model = build_model(cfg, near=0.01, far=20.0, aabb=BOX)
    assert model.aabb is None and model.field.aabb == BOX and model.sampler.nets[0].aabb == BOX
    # the round trip through config.json
    from nerfkern.nerf.config import TrainConfig

    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    # other presets are as before: the ngp field clips to its box, no contraction
    ngp = build_model(make_config("ngp", backend="torch"), near=0.1, far=6.0, aabb=BOX)
    assert ngp.aabb == BOX and ngp.field.contraction is None


@pytest.fixture(scope="module")
def unbounded(tmp_path_factory):
    from nerfkern.nerf.scene360 import make_unbounded_scene

    return make_unbounded_scene(tmp_path_factory.mktemp("u360"), n_train=8, n_val=1, n_test=1, size=16,
                                supersample=1, point_stride=2, workers=1)


def test_nerfacto_trains_on_the_unbounded_scene(unbounded, tmp_path):
    from nerfkern.nerf.train import Trainer

    cfg = make_config("nerfacto", steps=40, batch_rays=256, log_every=1, threads=1, adaptive_threads=False, lr_warmup_steps=0,
                      max_train_seconds=None, eval_views=1, **SMALL)
    t = Trainer(unbounded, cfg, out_dir=tmp_path, name="r", log=lambda s: None)
    assert t.model.aabb is None and t.rays_o.shape[0] == 8 * 16 * 16  # every ray trains
    t.run(progress=False)
    losses = [h["mse"] for h in t.history]
    assert np.mean(losses[-8:]) < 0.85 * np.mean(losses[:8])
    res = t.finish()
    assert math.isfinite(res.metrics["psnr_mean"])


def _colmap_capture(points):
    from nerfkern.nerf.cameras import look_at
    from nerfkern.nerf.colmap import model_from_cameras

    poses = [look_at([3 * math.cos(a), 3 * math.sin(a), 0.5], [0.0, 0.0, 0.0])
             for a in np.linspace(0, 2 * math.pi, 12, endpoint=False)]
    tracks = [[(0, np.array([1.0, 1.0]))] for _ in points]
    pts = (np.asarray(points, dtype=np.float64), np.zeros((len(points), 3), np.uint8), tracks)
    return model_from_cameras([f"{k}.png" for k in range(12)], poses, 8, 8, [8.0, 8.0, 4.0, 4.0], "PINHOLE", pts)


def test_auto_choice_bounded_against_unbounded(unbounded):
    from nerfkern.nerf.auto import choose_preset, choose_scene_model

    rng = np.random.default_rng(0)
    inner = rng.uniform(-1, 1, size=(400, 3))
    bounded = choose_scene_model(_colmap_capture(inner))
    assert bounded.preset == "ngp" and not bounded.unbounded and bounded.beyond == 0.0
    far = rng.normal(size=(100, 3)) * 30.0  # ground to the horizon, a background
    unb = choose_scene_model(_colmap_capture(np.concatenate([inner, far])))
    assert unb.preset == "nerfacto" and unb.unbounded and unb.beyond > 0.1
    assert "beyond the cameras" in unb.reason
    # the unbounded scene's own COLMAP export
    preset, why = choose_preset(unbounded, "colmap")
    assert preset == "nerfacto" and "unbounded" in why
    assert choose_preset(unbounded)[0] == "demo"  # read as Blender (detected first): the historic default


def test_cli_train_picks_and_prints_the_preset(unbounded, tmp_path, capsys):
    from nerfkern import cli

    rc = cli.main(["train", "--data", str(unbounded), "--format", "colmap", "--steps", "3", "--batch-rays", "64",
                   "--eval-views", "1", "--threads", "1", "--fixed-threads", "--no-progress", "--out", str(tmp_path),
                   "--name", "auto"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "preset nerfacto (auto: COLMAP capture:" in out and "contraction" in out
    import json

    cfg = json.loads((tmp_path / "auto" / "config.json").read_text())
    assert cfg["preset"] == "nerfacto" and cfg["field"]["contraction"] == "inf"


def test_demo_scene_choice():
    from nerfkern import cli

    p = cli.build_parser()
    assert p.parse_args(["demo"]).scene is None
    assert p.parse_args(["demo", "--scene", "unbounded"]).scene == "unbounded"
    assert "nerfacto" in cli.PRESET_NAMES and cli.SCENE_NAMES == ("box", "unbounded")
