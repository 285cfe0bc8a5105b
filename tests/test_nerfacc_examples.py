"""nerfacc 0.5.3's examples/utils.py (vendored unchanged in bench/nerfacc_examples/examples) renders with
``render_image_with_occgrid`` and ``render_image_with_propnet`` on ``nerfkern.nerfacc``
(``sys.modules["nerfacc"]`` aliased), on the CPU, with a small analytic field, in training
(gradients reach the field) and eval mode; the proposal networks train through
``PropNetEstimator.update_every_n_steps``."""

import importlib
import os
import pkgutil
import sys

import pytest
import torch

import nerfkern.nerfacc

HERE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bench", "nerfacc_examples", "examples")


@pytest.fixture
def example_utils(monkeypatch):
    for info in pkgutil.walk_packages(nerfkern.nerfacc.__path__, "nerfkern.nerfacc."):
        importlib.import_module(info.name)
    for name, mod in list(sys.modules.items()):
        if name == "nerfkern.nerfacc" or name.startswith("nerfkern.nerfacc."):
            monkeypatch.setitem(sys.modules, "nerfacc" + name[len("nerfkern.nerfacc"):], mod)
    for name in [n for n in sys.modules if n == "datasets" or n.startswith("datasets.") or n == "utils"]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.syspath_prepend(HERE)
    mod = importlib.import_module("utils")
    yield mod
    for name in ("utils", "datasets", "datasets.utils"):
        sys.modules.pop(name, None)


class Field(torch.nn.Module):
    """A ball of density 20 (radius 0.5) with a learnable colour, plus a small MLP term."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.mlp = torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.ReLU(), torch.nn.Linear(16, 4))

    def query_density(self, x):
        ball = 20.0 * (x.norm(dim=-1, keepdim=True) < 0.5).to(x.dtype)
        return ball + torch.nn.functional.softplus(self.mlp(x)[..., :1])

    def forward(self, x, dirs):
        return torch.sigmoid(self.mlp(x)[..., 1:]), self.query_density(x)


class Proposal(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.mlp = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.ReLU(), torch.nn.Linear(8, 1))

    def forward(self, x):
        return torch.nn.functional.softplus(self.mlp(x)) + 5.0 * (x.norm(dim=-1, keepdim=True) < 0.5).to(x.dtype)


def _rays(utils, n=6):
    g = torch.Generator().manual_seed(1)
    origins = torch.tensor([0.0, 0.0, -2.0]).expand(n, n, 3).contiguous()
    targets = torch.rand(n, n, 3, generator=g) * 0.8 - 0.4
    targets[..., 2] = 0.0
    viewdirs = torch.nn.functional.normalize(targets - origins, dim=-1)
    return utils.Rays(origins=origins, viewdirs=viewdirs)


def test_render_image_with_occgrid(example_utils):
    utils = example_utils
    field = Field()
    estimator = nerfkern.nerfacc.OccGridEstimator(roi_aabb=[-1.0, -1.0, -1.0, 1.0, 1.0, 1.0], resolution=16)
    estimator.update_every_n_steps(step=0, occ_eval_fn=lambda x: field.query_density(x) * 0.01, occ_thre=1e-2)
    rays = _rays(utils)
    field.train()
    rgb, acc, depth, n = utils.render_image_with_occgrid(field, estimator, rays, render_step_size=0.02,
                                                         render_bkgd=torch.ones(3))
    assert rgb.shape == (6, 6, 3) and acc.shape == depth.shape == (6, 6, 1) and n > 0
    assert ((acc >= 0) & (acc <= 1 + 1e-5)).all() and acc.max() > 0.9  # rays through the ball are opaque
    rgb.sum().backward()
    assert field.mlp[0].weight.grad.abs().sum() > 0
    field.eval()
    with torch.no_grad():
        rgb2, acc2, _, _ = utils.render_image_with_occgrid(field, estimator, rays, render_step_size=0.02,
                                                           test_chunk_size=10)
        rgb3, acc3, _, _ = utils.render_image_with_occgrid(field, estimator, rays, render_step_size=0.02)
    assert torch.allclose(acc2, acc3, atol=1e-6) and torch.allclose(rgb2, rgb3, atol=1e-6)  # chunking changes nothing
    assert acc2.max() > 0.9 and ((acc2 >= 0) & (acc2 <= 1 + 1e-5)).all()


def test_render_image_with_propnet(example_utils):
    utils = example_utils
    field = Field()
    props = [Proposal(), Proposal()]
    opt = torch.optim.Adam([p for m in props for p in m.parameters()], lr=1e-2)
    estimator = nerfkern.nerfacc.PropNetEstimator(opt)
    rays = _rays(utils)
    field.train()
    rgb, acc, depth, extras = utils.render_image_with_propnet(
        field, props, estimator, rays, num_samples=16, num_samples_per_prop=[32, 16], near_plane=0.5, far_plane=4.0,
        sampling_type="uniform", render_bkgd=torch.zeros(3), proposal_requires_grad=True)
    assert rgb.shape == (6, 6, 3) and acc.shape == depth.shape == (6, 6, 1)
    assert torch.allclose(acc, torch.ones_like(acc), atol=1e-5)  # opaque_bkgd: the last sample has sigma = inf
    before = [p.detach().clone() for m in props for p in m.parameters()]
    loss = estimator.update_every_n_steps(extras["trans"], requires_grad=True, loss_scaler=1.0)
    assert loss > 0
    assert any(not torch.equal(a, b) for a, b in zip(before, [p for m in props for p in m.parameters()]))
    rgb.sum().backward()
    assert field.mlp[0].weight.grad.abs().sum() > 0
    field.eval()
    with torch.no_grad():
        rgb2, _, depth2, _ = utils.render_image_with_propnet(field, props, estimator, rays, num_samples=16,
                                                             num_samples_per_prop=[32, 16], near_plane=0.5,
                                                             far_plane=4.0, test_chunk_size=10)
    assert torch.isfinite(rgb2).all() and ((depth2 > 0.5) & (depth2 < 4.0)).all()


# ------------------------------------------------ the three training scripts, through nerfkern run

from nerfkern.bench import nerfacc_examples as examples  # noqa: E402

#: (script, steps): a few steps each on a 16x16 scene, CPU-sized batches (the runs are seeded,
#: so the losses are the same on every run).
RUNS = [("train_ngp_nerf_occ.py", 5), ("train_ngp_nerf_prop.py", 5), ("train_mlp_nerf.py", 5)]
SIZE = 16


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    from nerfkern.nerf.scene import make_scene

    root = tmp_path_factory.mktemp("nerfacc_scene")
    make_scene(root / examples.SCENE, n_train=4, n_val=1, n_test=1, size=SIZE, supersample=1, write_depth=False)
    return root


@pytest.mark.parametrize("script", [s for s, _ in RUNS])
def test_edits_apply_each_exactly_as_often_as_listed(script, tmp_path):
    kwargs = dict(steps=7, size=SIZE, rays=64, samples=1 << 10, log_every=3, grid_resolution=16, warmup=2,
                  test_views=1)
    path = examples.prepare(tmp_path, script, **kwargs)
    for edit in examples.edits(script, **kwargs):
        original = (examples.EXAMPLES_DIR / edit.file).read_text()
        edited = (tmp_path / "examples" / edit.file).read_text()
        assert original.count(edit.old) == edit.count and edit.old not in edited, edit
        assert edit.new in edited, edit
    text = path.read_text()
    assert "cuda" not in text.replace("torch.cuda.amp", "") and "LPIPS(" not in text and "max_steps = 7" in text


def test_an_edit_that_no_longer_matches_is_an_error(tmp_path, monkeypatch):
    real_edits = examples.edits
    broken = [examples.Edit("train_mlp_nerf.py", "max_steps = 50000", "max_steps = 1", 2, "the step count")]
    monkeypatch.setattr(examples, "edits", lambda *a, **k: broken)
    with pytest.raises(ValueError, match=r"edit of train_mlp_nerf.py \(the step count\): 'max_steps = 50000' occurs 1 times, expected 2"):
        examples.prepare(tmp_path, "train_mlp_nerf.py", steps=1, size=SIZE, rays=1, samples=1)
    with pytest.raises(ValueError, match="script: expected one of"):
        real_edits("train_mlp_tnerf.py", steps=1, size=SIZE, rays=1, samples=1)
    with pytest.raises(ValueError, match="steps: expected an integer >= 1, got 0"):
        real_edits("train_mlp_nerf.py", steps=0, size=SIZE, rays=1, samples=1)


@pytest.mark.parametrize("script,steps", RUNS)
def test_example_script_trains_through_nerfkern_run(script, steps, small_scene, tmp_path):
    """The script, unmodified but for the listed edits, finishes on the CPU with nerfacc and
    tinycudann on nerfkern's fronts; its loss falls and it evaluates the test view."""
    run = examples.run_example(script, small_scene, tmp_path, steps=steps, size=SIZE, rays=64, samples=1 << 10,
                               grid_resolution=16, warmup=2, timeout=900)
    assert run.returncode == 0, run.output[-4000:]
    assert run.steps == list(range(steps + 1)), run.output[-2000:]  # a log line for every step
    assert all(0 < loss < 1 for loss in run.losses) and min(run.losses[1:]) < run.losses[0], run.losses
    assert run.test_psnr is not None and run.test_psnr > 5.0, run.output[-2000:]
    assert "Please install tinycudann" not in run.output
