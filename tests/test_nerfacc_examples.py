"""nerfacc 0.5.3's examples/utils.py (tests/nerfacc_examples, unchanged) renders with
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

HERE = os.path.join(os.path.dirname(__file__), "nerfacc_examples")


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
