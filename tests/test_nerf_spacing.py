"""The proposal sampler's spacings: uniform, disparity ("lindisp") and nerfstudio's
uniform-then-disparity ("piecewise"), rays to infinity, the spacing's inverse, the config."""

import math

import pytest
import torch

from nerfkern.nerf.config import ProposalConfig, make_config
from nerfkern.nerf.fields import DensityMLP, NeRFMLP
from nerfkern.nerf.model import NeRFModel
from nerfkern.nerf.samplers import ProposalSampler, make_sampler
from nerfkern.nerf.samplers.proposal import SAMPLING_TYPES, piecewise_spacing, piecewise_spacing_inv

INF = math.inf


def _sampler(sampling_type, samples=(16,), num=8, near=0.5):
    torch.manual_seed(0)
    nets = [DensityMLP(depth=1, width=8, pos_freqs=2) for _ in samples]
    return ProposalSampler(nets, samples, num, sampling_type=sampling_type, near=near)


def _s_grid(dtype):
    """Sorted s in [0, 1], dense at both ends (next to 0 and 1 included)."""
    eps = torch.finfo(dtype).eps
    s = torch.cat([torch.linspace(0, 1, 257, dtype=torch.float64), torch.tensor([eps / 4, eps, 1 - eps / 2, 1 - eps]),
                   1 - torch.logspace(-15, -1, 40, dtype=torch.float64), torch.logspace(-15, -1, 40, dtype=torch.float64)])
    return torch.sort(s.to(dtype).clamp(0, 1)).values


def test_piecewise_spacing_is_nerfstudios_and_its_inverse_is_exact_to_rounding():
    t = torch.cat([torch.tensor([0.0, 0.25, 0.5, 1.0, 2.0, 4.0], dtype=torch.float64),
                   torch.logspace(-8, 30, 400, dtype=torch.float64)])
    g = piecewise_spacing(t)
    ns = torch.where(t < 1, t / 2, 1 - 1 / (2 * t))  # nerfstudio's spacing_fn
    assert torch.equal(g, ns)
    assert g[:6].tolist() == [0.0, 0.125, 0.25, 0.5, 0.75, 0.875]
    back = piecewise_spacing_inv(g)
    assert back[:6].tolist() == t[:6].tolist()
    # t -> g -> t: exact below 1 (halving and doubling), a few ulps beyond up to where g rounds to 1
    # (the relative error of 1/(2 - 2g) is 1/(1 - g) ulps of g: t ulps; judged where t <= 1e6)
    rel = ((back - t).abs() / t.clamp_min(1e-300))
    assert torch.equal(back[t < 1], t[t < 1])
    assert rel[(t >= 1) & (t <= 1e6)].max().item() <= 1e6 * 2**-52 * 4
    assert (rel[(t >= 1) & (t <= 100)] <= 100 * 2**-52 * 2).all()
    y = torch.linspace(0, 1, 1001, dtype=torch.float64)[:-1]
    assert (piecewise_spacing(piecewise_spacing_inv(y)) - y).abs().max().item() <= 4 * 2**-52
    assert piecewise_spacing(torch.tensor([INF])).item() == 1.0 and piecewise_spacing_inv(torch.tensor([1.0])).item() == INF
    assert (piecewise_spacing(t.sort().values).diff() >= 0).all() and (piecewise_spacing_inv(y).diff() > 0).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("sampling_type", SAMPLING_TYPES)
def test_s_to_t_is_monotone_and_tiles_near_far(sampling_type, dtype):
    sampler = _sampler(sampling_type)
    s = _s_grid(dtype)[None, :].expand(5, -1)
    near = torch.tensor([[0.5], [0.01], [0.9], [2.0], [0.5]], dtype=dtype)
    far = torch.tensor([[0.5001], [3.0], [1.2], [1e4], [0.50000006]], dtype=dtype)
    t = sampler.s_to_t(s, near, far)
    assert torch.isfinite(t).all() and (t.diff(dim=-1) >= 0).all()
    # lindisp's 1/near + s (1/far - 1/near) cancels near s = 1: relative error ~ eps far / near
    rtol = 4 * torch.finfo(dtype).eps * (far / near if sampling_type == "lindisp" else 1.0)
    assert (t >= near * (1 - rtol)).all() and (t <= far * (1 + rtol)).all()
    if sampling_type == "piecewise":  # endpoints pinned, every value clamped inside
        assert torch.equal(t[:, 0:1], near) and torch.equal(t[:, -1:], far)
        assert (t >= near).all() and (t <= far).all()
    else:
        assert ((t[:, 0:1] - near).abs() <= rtol * near).all() and ((t[:, -1:] - far).abs() <= rtol * far).all()


def test_piecewise_matches_nerfstudios_spaced_sampler():
    """nerfstudio's SpacedSampler: ``t = g^-1(x g(far) + (1 - x) g(near))``."""
    sampler = _sampler("piecewise")
    s = torch.linspace(0, 1, 65, dtype=torch.float64)[None, :]
    near = torch.tensor([[0.05], [0.5], [1.5]], dtype=torch.float64)
    far = torch.tensor([[1000.0], [0.8], [30.0]], dtype=torch.float64)
    g = lambda v: torch.where(v < 1, v / 2, 1 - 1 / (2 * v))  # noqa: E731
    g_inv = lambda v: torch.where(v < 0.5, 2 * v, 1 / (2 - 2 * v))  # noqa: E731
    want = g_inv(s * g(far) + (1 - s) * g(near))
    got = sampler.s_to_t(s, near, far)
    assert torch.allclose(got, want, rtol=1e-11, atol=0)
    # uniform up to t = 1: the first ray's samples below 1 are evenly spaced in t, beyond evenly in 1/t
    below = got[0][got[0] < 1]
    assert below.numel() > 2 and torch.allclose(below.diff(), below.diff()[:1].expand(below.numel() - 1), rtol=1e-9)
    beyond = got[0][(got[0] > 1) & torch.isfinite(got[0])]
    assert torch.allclose((1 / beyond).diff(), (1 / beyond).diff()[-1:].expand(beyond.numel() - 1), rtol=1e-7)


@pytest.mark.parametrize("sampling_type", ["lindisp", "piecewise"])
def test_rays_to_infinity(sampling_type):
    """far = inf: s = 1 is the only infinite edge; the proposal networks see finite points."""
    sampler = _sampler(sampling_type, samples=(24, 12), num=10)
    s = _s_grid(torch.float32)[None, :]
    near, far = torch.tensor([[0.5]]), torch.tensor([[INF]])
    t = sampler.s_to_t(s, near, far)
    assert t[0, -1].item() == INF and (t[:, 1:] >= t[:, :-1]).all()
    finite = s[0] < 1 if sampling_type == "piecewise" else s[0] <= 1 - 1e-6
    assert torch.isfinite(t[0, finite]).all() and torch.isinf(t[0, s[0] == 1]).all()
    assert t[0, 0].item() == pytest.approx(0.5, rel=1e-6)
    seen = []
    for net in sampler.nets:
        forward = net.forward
        net.forward = lambda x, forward=forward: (seen.append(x), forward(x))[1]
    g = torch.Generator().manual_seed(1)
    o = torch.randn(6, 3, generator=g)
    d = torch.nn.functional.normalize(torch.randn(6, 3, generator=g), dim=-1)
    near = torch.full((6,), 0.5)
    far = torch.tensor([INF, INF, 4.0, INF, 10.0, INF])
    for stratified in (False, True):
        edges = sampler.edges(o, d, near, far, stratified=stratified)
        assert edges.shape == (6, 11) and not torch.isnan(edges).any()
        assert (edges[:, 1:] >= edges[:, :-1]).all()
        assert (edges >= near[:, None] * (1 - 1e-6)).all()
        assert torch.isfinite(edges[:, :-1]).all() and (edges <= far[:, None]).all()
    assert seen and all(torch.isfinite(x).all() for x in seen)


@pytest.mark.parametrize("samples", [(16,), (16, 12)])
def test_piecewise_intervals_tile_inside_each_rays_bounds(samples):
    torch.manual_seed(0)
    net = NeRFMLP(depth=2, width=16, skips=(), pos_freqs=2, dir_freqs=1, density_activation="softplus")
    model = NeRFModel(net, _sampler("piecewise", samples, num=8, near=2.0), near=2.0, far=6.0,
                      aabb=(-1, -1, -1, 1, 1, 1))
    g = torch.Generator().manual_seed(0)
    o = torch.tensor([0.0, 0.0, 4.0]).expand(64, 3).clone()
    d = torch.cat([torch.rand(64, 2, generator=g) * 2.0 - 1.0, -torch.ones(64, 1)], -1)
    model.eval()
    out = model(o, d, perturb=True)
    edges = out.final.samples.edges
    near, far = out.rays.near[:, None], out.rays.far[:, None]
    assert edges.shape == (64, 9) and torch.isfinite(out.final.rgb).all()
    assert bool((edges >= near).all()) and bool((edges <= far).all())  # clamped into each ray's bounds
    assert bool((edges[:, 1:] >= edges[:, :-1]).all())
    assert torch.equal(out.final.t_starts[:, 1:], out.final.t_ends[:, :-1])  # contiguous: no gaps


def test_uniform_and_lindisp_are_unchanged():
    """The default spacing and lindisp compute exactly the formulas they always did."""
    s = torch.rand(4, 33, generator=torch.Generator().manual_seed(2)).sort(-1).values
    near, far = torch.tensor([[2.0], [0.1], [1.0], [3.0]]), torch.tensor([[6.0], [5.0], [1.5], [3.5]])
    assert torch.equal(_sampler("uniform").s_to_t(s, near, far), near + s * (far - near))
    assert torch.equal(_sampler("lindisp").s_to_t(s, near, far), 1.0 / (1.0 / near + s * (1.0 / far - 1.0 / near)))
    assert ProposalConfig().sampling_type == "uniform" and _sampler("uniform").sampling_type == "uniform"


def test_config_and_sampler_accept_piecewise():
    assert SAMPLING_TYPES == ("uniform", "lindisp", "piecewise")
    cfg = make_config("tiny", sampler="proposal", proposal_sampling_type="piecewise")
    assert cfg.sampler.sampling_type == "piecewise"
    assert make_sampler(cfg.sampler, near=0.0, box=None).sampling_type == "piecewise"  # near = 0 is fine here
    with pytest.raises(ValueError, match="proposal_sampling_type"):
        make_config("tiny", sampler="proposal", proposal_sampling_type="uniform_lindisp")
    with pytest.raises(ValueError, match="sampling_type"):
        ProposalSampler([DensityMLP()], [8], 4, "disparity")
