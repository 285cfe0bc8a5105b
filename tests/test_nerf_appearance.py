"""Per-image appearance embeddings of the ngp field (nerfstudio nerfacto's): the image index from
the dataset's rays through the ray batch and the model to the field, different colours for
different embeddings, the fixed choice of views without one, the default path unchanged, the
checkpoint round trip (resume, evaluation), and the unbounded scene's per-image exposure."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from nerfkern.nerf.config import make_config
from nerfkern.nerf.fields import NGPField
from nerfkern.nerf.model import build_model

BOX = (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)
SMALL = dict(hash_levels=4, hash_log2_size=10, hash_max_resolution=64.0, width=16)
RUN = dict(steps=6, batch_rays=64, log_every=1, threads=1, adaptive_threads=False, lr_warmup_steps=0,
           max_train_seconds=None, eval_views=1, backend="torch", proposal_samples=(8, 8), proposal_nerf_samples=8)


def _field(dim=4, n=3, mode="mean"):
    torch.manual_seed(0)
    f = NGPField(BOX, n_levels=4, log2_hashmap_size=10, max_resolution=64, width=16, backend="torch",
                 appearance_dim=dim, n_images=n if dim else None, appearance_eval=mode, contraction="inf")
    with torch.no_grad():
        f.encoding.table.normal_(0.0, 0.5)
    return f


def _points(n=32):
    g = torch.Generator().manual_seed(3)
    return torch.randn(n, 3, generator=g), torch.randn(n, 3, generator=g)


def test_embeddings_change_the_colour_and_nothing_else():
    f = _field()
    x, d = _points()
    ids0, ids1 = torch.zeros(32, dtype=torch.int64), torch.ones(32, dtype=torch.int64)
    (c0, s0), (c1, s1) = f(x, d, image_ids=ids0), f(x, d, image_ids=ids1)
    assert not torch.allclose(c0, c1)  # different images, different colours
    torch.testing.assert_close(s0, s1, rtol=0, atol=0)  # the density does not see the embedding
    with torch.no_grad():  # equal embeddings: equal colours
        f.appearance.weight[1] = f.appearance.weight[0]
    torch.testing.assert_close(f(x, d, image_ids=ids1)[0], c0, rtol=0, atol=0)
    # per sample ids broadcast like the directions: rays [R, 1, 3], ids [R, 1]
    xs, ds = x.reshape(8, 4, 3), d.reshape(8, 4, 3)[:, :1]
    ids = torch.arange(8, dtype=torch.int64)[:, None] % 3
    rgb, _ = f(xs, ds, image_ids=ids)
    assert rgb.shape == (8, 4, 3)
    one = f(xs[2:3], ds[2:3], image_ids=ids[2:3])[0]
    torch.testing.assert_close(rgb[2:3], one)


def test_views_without_an_embedding_use_the_mean_or_zero():
    x, d = _points()
    for mode in ("mean", "zero"):
        f = _field(mode=mode)
        table = f.appearance.weight.detach()
        want = table.mean(0) if mode == "mean" else torch.zeros(4)
        torch.testing.assert_close(f.appearance_of(None), want)
        without = f(x, d)[0]
        with torch.no_grad():  # the fixed choice is what an image with that embedding gets
            f.appearance.weight[2] = want.clone()
        torch.testing.assert_close(without, f(x, d, image_ids=torch.full((32,), 2, dtype=torch.int64))[0])


def test_bad_image_ids_and_settings_are_named():
    f = _field()
    x, d = _points()
    with pytest.raises(TypeError, match="image_ids"):
        f(x, d, image_ids=torch.zeros(32, dtype=torch.int32))
    with pytest.raises(ValueError, match="image_ids"):
        f(x, d, image_ids=torch.zeros(31, dtype=torch.int64))
    with pytest.raises(ValueError, match="n_images"):
        NGPField(BOX, appearance_dim=4)
    with pytest.raises(ValueError, match="appearance_eval"):
        make_config("nerfacto", appearance_eval="median")
    with pytest.raises(ValueError, match="appearance_dim"):
        make_config("nerfacto", appearance_dim=-1)
    with pytest.raises(ValueError, match="hierarchical"):
        make_config("demo", field="ngp", appearance_dim=8)
    model = build_model(make_config("nerfacto", appearance_dim=4, backend="torch", **SMALL), 0.05, 20.0, n_images=3)
    o, dd = _points(5)
    with pytest.raises(ValueError, match="image_ids"):
        model(o, dd, image_ids=torch.zeros(4, dtype=torch.int64))


def test_default_has_no_embedding_and_the_model_routes_ids_to_the_final_field():
    cfg = make_config("nerfacto", backend="torch", **SMALL)
    assert cfg.field.appearance_dim == 0
    plain = build_model(cfg, 0.05, 20.0, n_images=3)
    assert not hasattr(plain.field, "appearance")
    torch.manual_seed(0)
    model = build_model(make_config("nerfacto", appearance_dim=4, backend="torch", **SMALL), 0.05, 20.0, n_images=3)
    seen = []
    fwd = model.field.forward

    def spy(x, d, image_ids=None):
        seen.append(image_ids)
        return fwd(x, d, image_ids=image_ids)

    model.field.forward = spy
    o = torch.zeros(4, 3)
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    ids = torch.tensor([0, 2, 1, 2])
    out = model(o, d, image_ids=ids)
    assert len(seen) == 1 and seen[0].shape[0] == 4  # the final pass, per sample, from each ray's image
    assert bool((seen[0] == ids[:, None]).all())
    with torch.no_grad():
        model.field.appearance.weight.normal_(0.0, 3.0)
    a = model(o, d, image_ids=torch.zeros(4, dtype=torch.int64)).final.rgb
    b = model(o, d, image_ids=torch.ones(4, dtype=torch.int64)).final.rgb
    assert not torch.allclose(a, b)
    assert out.final.rgb.shape == (4, 3)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from nerfkern.nerf.scene360 import make_unbounded_scene

    return make_unbounded_scene(tmp_path_factory.mktemp("u360a"), n_train=4, n_val=1, n_test=1, size=12,
                                supersample=1, point_stride=3, workers=1, appearance=0.4)


def test_unbounded_scene_appearance_is_deterministic_and_spares_the_test_views(scene, tmp_path):
    from PIL import Image

    from nerfkern.nerf.scene360 import appearance_factors, make_unbounded_scene, unbounded_scene_is_current

    info = json.loads((scene / "appearance.json").read_text())
    f = np.array(info["factors"]["train"])
    np.testing.assert_allclose(f, appearance_factors(4, 0.4, 0))
    assert np.ptp(f) > 0.1 and np.all(np.array(info["factors"]["test"]) == 1.0)
    assert unbounded_scene_is_current(scene, n_train=4, n_val=1, n_test=1, size=12, supersample=1, point_stride=3,
                                      appearance=0.4)
    assert not unbounded_scene_is_current(scene, n_train=4, n_val=1, n_test=1, size=12, supersample=1,
                                          point_stride=3)
    plain = make_unbounded_scene(tmp_path / "plain", n_train=4, n_val=1, n_test=1, size=12, supersample=1,
                                 point_stride=3, workers=1)
    assert not (plain / "appearance.json").exists()
    # a scene without the option has the marker of earlier releases (no "appearance" key)
    assert "appearance" not in json.loads((plain / "nerfkern_scene.json").read_text())["params"]
    same = lambda p: np.asarray(Image.open(scene / p)).tolist() == np.asarray(Image.open(plain / p)).tolist()
    assert same("test/r_0.png") and not same("train/r_0.png")
    assert same("images/train/r_1.png") is same("train/r_1.png")
    with pytest.raises(ValueError, match="appearance"):
        appearance_factors(3, -1.0)


def _cfg(**kw):
    return make_config("nerfacto", **RUN, **SMALL, **kw)


def test_default_path_bitwise_unchanged_and_ids_reach_the_batch(scene, tmp_path):
    from nerfkern.nerf.train import Trainer

    t = Trainer(scene, _cfg(), out_dir=tmp_path, name="a", log=lambda s: None)
    n_pix = t.train_ds.height * t.train_ds.width
    assert t.image_ids.shape == (t.rays_o.shape[0],)
    torch.testing.assert_close(t.rgb[n_pix:2 * n_pix], t.train_ds.images[1].reshape(-1, 3))
    assert bool((t.image_ids[n_pix:2 * n_pix] == 1).all())
    batch = t.next_batch()
    images = t.train_ds.images.reshape(len(t.train_ds), n_pix, 3)
    torch.testing.assert_close(batch.rgb, images[batch.image_ids, _pixel(t, batch)], rtol=0, atol=0)
    losses = [float(t.step(t.next_batch())[0]) for _ in range(3)]
    # the same run without image ids: the losses of the release before them, bit for bit
    u = Trainer(scene, _cfg(), out_dir=tmp_path, name="b", log=lambda s: None)
    u.next_batch()
    ref = []
    for _ in range(3):
        b = u.next_batch()
        ref.append(float(u.step(dataclasses.replace(b, image_ids=None))[0]))
    assert losses == ref


def _pixel(t, batch):
    """The pixel of each batch ray inside its image (from the ray direction: the image's rays)."""
    n_pix = t.train_ds.height * t.train_ds.width
    rays_d = t.rays_d.reshape(-1, n_pix, 3)
    out = []
    for k, d in zip(batch.image_ids.tolist(), batch.directions):
        out.append(int((rays_d[k] - d).abs().sum(-1).argmin()))
    return torch.tensor(out)


def test_appearance_trains_resumes_and_evaluates(scene, tmp_path):
    from nerfkern.nerf.train import Trainer, evaluate_run, train

    cfg = _cfg(appearance_dim=4)
    res = train(scene, cfg, out_dir=tmp_path, name="app", progress=False, stop_at=3, evaluate_after=False,
                log=lambda s: None)
    table = res.model.field.appearance.weight.detach().clone()
    assert table.shape == (4, 4)
    ckpt = torch.load(res.run_dir / "checkpoint.pt", weights_only=False)
    assert ckpt["train_images"] == 4
    torch.testing.assert_close(ckpt["model"]["field.appearance.weight"], table)
    t = Trainer(scene, cfg, out_dir=tmp_path, name="app", resume=True, log=lambda s: None)
    torch.testing.assert_close(t.model.field.appearance.weight.detach(), table, rtol=0, atol=0)
    t.run(progress=False)
    assert t.global_step == 6
    moved = t.model.field.appearance.weight.detach()
    assert not torch.equal(moved, table)  # the embeddings train
    t.finish(evaluate_after=False)
    m = evaluate_run(res.run_dir, scene, log=lambda s: None)
    assert m["n_views"] == 1 and np.isfinite(m["psnr_mean"])
    # the fixed choice is part of the run's configuration
    assert json.loads((res.run_dir / "config.json").read_text())["field"]["appearance_eval"] == "mean"


def test_command_line_option():
    from nerfkern import cli

    parser = cli.build_parser()
    args = parser.parse_args(["train", "--data", ".", "--preset", "nerfacto", "--appearance-dim", "32"])
    assert cli._config(args, parser).field.appearance_dim == 32
    args = parser.parse_args(["train", "--data", ".", "--preset", "nerfacto"])
    assert cli._config(args, parser).field.appearance_dim == 0
    with pytest.raises(SystemExit):  # the hierarchical sampler cannot feed it: a usage error
        cli._config(parser.parse_args(["train", "--data", ".", "--preset", "demo", "--appearance-dim", "8"]), parser)


def test_compare_appearance_bench_smoke(tmp_path, capsys):
    from nerfkern.bench import compare_appearance

    small = [f"--set={k}={v}" for k, v in SMALL.items()] + ["--set=batch_rays=64", "--set=backend='torch'",
                                                               "--set=proposal_samples=(8, 8)",
                                                               "--set=proposal_nerf_samples=8"]
    assert compare_appearance.main(["--data", str(tmp_path / "s"), "--scene-size", "8", "--scene-views", "4",
                                    "--scene-test-views", "1", "--scene-supersample", "1",
                                    "--steps", "2", "--out", str(tmp_path / "runs"), *small]) == 0
    text = capsys.readouterr().out
    assert "| 0 | " in text and "| 32 | " in text and "(mean)" in text and "(zero)" in text
