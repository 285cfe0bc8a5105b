"""nerfacto's hash-grid proposal network (HashDensityField): the contraction into the grid, the
backends, the proposal sampler and config that select it, training through the interlevel loss."""

import math

import pytest
import torch

import nerfkern
from nerfkern.nerf.config import ProposalConfig, make_config
from nerfkern.nerf.fields import DensityField, HashDensityField
from nerfkern.nerf.samplers import ProposalSampler, make_sampler
from nerfkern.nerf.scene import make_scene
from nerfkern.nerf.train import Trainer

BOX = (-1.0, -2.0, 0.0, 3.0, 2.0, 1.0)


def _points(n=200, seed=0, scale=5.0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 3, generator=g) * scale


def _field(**kw):
    torch.manual_seed(0)
    f = HashDensityField(BOX, **kw)
    with torch.no_grad():
        f.encoding.table.normal_(0.0, 0.5)  # a non-trivial table
    return f


def test_contracted_positions_cover_all_space():
    f = _field()
    x = _points()
    x[0] = torch.tensor([math.inf, 0.0, 0.0])
    x[1] = torch.tensor([1.0, 0.0, 0.5])  # the box centre
    u = f.unit_positions(x)
    center = torch.tensor([1.0, 0.0, 0.5])
    half = torch.tensor([2.0, 2.0, 0.5])
    want = (nerfkern.contract((x - center) / half) + 2) / 4
    assert torch.equal(u, want)
    assert (u >= 0).all() and (u <= 1).all() and torch.equal(u[1], torch.full((3,), 0.5))
    inside = ((x - center).abs() <= half).all(-1)
    assert inside.any() and torch.allclose(u[inside], ((x[inside] - center) / half + 2) / 4)
    sigma = f(x)
    assert sigma.shape == (200,) and torch.isfinite(sigma).all() and (sigma > 0).all()
    assert sigma.unique().numel() > 100  # the grid's features differ from point to point


def test_without_contraction_only_the_box_has_density():
    f = _field(contraction=None)
    x = _points(seed=1)
    lo, hi = torch.tensor(BOX[:3]), torch.tensor(BOX[3:])
    inside = ((x >= lo) & (x <= hi)).all(-1)
    sigma = f.density(x)
    assert inside.any() and (~inside).any()
    assert torch.equal(sigma[~inside], torch.zeros(int((~inside).sum()))) and (sigma[inside] > 0).all()
    assert torch.allclose(f.unit_positions(torch.tensor(BOX[:3])[None]), torch.zeros(1, 3))
    assert isinstance(f, DensityField)


@pytest.mark.parametrize("contraction", ["inf", "l2"])
def test_backends_agree_values_and_gradients(contraction):
    f = _field(contraction=contraction)
    x = _points(64, seed=2).requires_grad_()
    out = []
    for backend in ("warp", "torch"):
        f.set_backend(backend)
        f.zero_grad(set_to_none=True)
        sigma = f(x)
        (gx,) = torch.autograd.grad(sigma.sum(), x, retain_graph=True)
        sigma.sum().backward()
        out.append((sigma.detach(), gx, f.encoding.table.grad.clone()))
    assert f.backend == "torch"
    for a, b in zip(*out):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6)
    assert out[0][2].abs().sum() > 0 and out[0][1].abs().sum() > 0


def test_validation():
    with pytest.raises(ValueError, match="contraction"):
        HashDensityField(contraction="linf")
    with pytest.raises(ValueError, match="width"):
        HashDensityField(width=0)
    with pytest.raises(ValueError, match="aabb"):
        HashDensityField((0.0, 0.0, 0.0, -1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="x must have shape"):
        HashDensityField()(torch.zeros(4, 2))


def test_selected_in_the_proposal_config():
    assert ProposalConfig().network == "mlp"  # the default is unchanged
    cfg = make_config("tiny", sampler="proposal", proposal_samples=(24, 12), proposal_network="hashgrid")
    sampler = make_sampler(cfg.sampler, near=2.0, box=BOX)
    assert isinstance(sampler, ProposalSampler)
    assert [type(n) for n in sampler.nets] == [HashDensityField, HashDensityField]
    assert [n.aabb for n in sampler.nets] == [BOX, BOX]
    assert [round(n.encoding.per_level_scale ** 4 * 16) for n in sampler.nets] == [128, 256]  # nerfacto's sizes
    sampler.set_backend("torch")
    assert all(n.backend == "torch" for n in sampler.nets)
    with pytest.raises(ValueError, match="proposal_network"):
        make_config("tiny", sampler="proposal", proposal_network="tcnn")


def test_training_moves_the_hash_grid_proposal_network(tmp_path):
    scene = make_scene(tmp_path / "scene", n_train=4, n_val=1, n_test=1, size=16, supersample=1)
    cfg = make_config("tiny", steps=8, threads=1, eval_views=1, log_every=1, sampler="proposal",
                      proposal_samples=(24,), proposal_nerf_samples=12, proposal_network="hashgrid")
    trainer = Trainer(scene, cfg, out_dir=tmp_path, name="hash-prop", log=lambda *_: None)
    net = trainer.model.sampler.nets[0]
    assert isinstance(net, HashDensityField)
    before = net.encoding.table.detach().clone()
    trainer.run(progress=False)
    res = trainer.finish()
    assert len(res.history) == 8 and all(math.isfinite(h["loss"]) for h in res.history)
    assert not torch.equal(before, net.encoding.table.detach())
