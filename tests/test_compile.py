"""torch.library.opcheck on every custom op, and torch.compile(fullgraph=True) through the ops."""

import pytest
import torch

import nerfkern as nk
from nerfkern._launch import empty_layout
from nerfkern.rendering import _accumulate_bwd, _accumulate_fwd, _volume_render_bwd, _volume_render_fwd
from nerfkern.scan import _pack_info, _scan_bwd, _scan_fwd
from nerfkern.testing import ragged_batch


def _cases():
    b = ragged_batch([4, 0, 6, 2], dtype=torch.float64, seed=0)
    rq = lambda x: x.clone().requires_grad_()  # noqa: E731
    cpu = torch.device("cpu")
    n = b.n_samples
    n_rays = b.n_rays
    yield "volume_render_fwd/packed", _volume_render_fwd, (
        b.t_starts, b.t_ends, rq(b.sigmas), rq(b.rgbs), b.packed_info, 0, True, 0.0)
    bb = ragged_batch([5] * 3, dtype=torch.float32, seed=1)
    ts, te, s, rgb = bb.batched()
    yield "volume_render_fwd/batched", _volume_render_fwd, (
        ts.reshape(-1), te.reshape(-1), rq(s.reshape(-1)), rq(rgb.reshape(-1, 3)), empty_layout(cpu), 5, True, 0.01)
    n_used = torch.tensor([4, 0, 6, 2], dtype=torch.int32)
    g = lambda *shape: torch.randn(*shape, dtype=torch.float64)  # noqa: E731
    for need_t in (False, True):
        yield f"volume_render_bwd/t={need_t}", _volume_render_bwd, (
            b.t_starts, b.t_ends, b.sigmas, b.rgbs, b.packed_info, 0, need_t, n_used, g(n_rays, 3), g(n_rays), g(n_rays),
            g(n) if need_t else g(0), need_t)
    for prod in (False, True):
        for exclusive in (False, True):
            yield f"scan_fwd/{prod}/{exclusive}", _scan_fwd, (rq(b.sigmas), b.packed_info, 0, prod, exclusive, True)
            yield f"scan_bwd/{prod}/{exclusive}", _scan_bwd, (b.sigmas, b.sigmas.cumprod(0), g(n), b.packed_info, 0,
                                                               prod, exclusive, False)
    yield "pack_info", _pack_info, (b.ray_indices, n_rays)
    for has_values in (False, True):
        v = rq(b.rgbs) if has_values else b.sigmas.view(-1, 1)
        yield f"accumulate_fwd/{has_values}", _accumulate_fwd, (rq(b.sigmas), v, b.packed_info, 0, True, has_values)
        yield f"accumulate_bwd/{has_values}", _accumulate_bwd, (b.sigmas, v.detach(), g(n_rays, v.shape[1]),
                                                               b.packed_info, 0, has_values, has_values)


CASES = list(_cases())


@pytest.mark.parametrize("name, op, args", CASES, ids=[c[0] for c in CASES])
def test_opcheck(name, op, args):
    torch.library.opcheck(op, args)


def test_compiled_training_step_matches_eager():
    """A small training step using volume_render, traced with fullgraph=True, matches eager."""
    torch.manual_seed(0)
    b = ragged_batch([16] * 32, dtype=torch.float32, seed=2)
    ts, te, _, _ = b.batched()
    target = torch.rand(32, 3)
    bg = torch.ones(3)

    def make_model():
        torch.manual_seed(1)
        return torch.nn.Sequential(torch.nn.Linear(1, 16), torch.nn.ReLU(), torch.nn.Linear(16, 4))

    def loss_fn(model, ts, te):
        raw = model(((ts + te) * 0.5).unsqueeze(-1))
        sigmas = torch.nn.functional.softplus(raw[..., 0])
        rgbs = torch.sigmoid(raw[..., 1:])
        out = nk.volume_render(ts, te, sigmas, rgbs, background=bg)
        return ((out.colors - target) ** 2).mean() + 1e-3 * (out.weights ** 2).sum() + 1e-3 * out.depths.mean()

    eager_model, compiled_model = make_model(), make_model()
    eager_loss = loss_fn(eager_model, ts, te)
    eager_loss.backward()
    torch._dynamo.reset()
    compiled = torch.compile(loss_fn, fullgraph=True)  # forward and (AOT) backward graphs, custom ops inside
    compiled_loss = compiled(compiled_model, ts, te)
    compiled_loss.backward()
    assert torch.allclose(eager_loss, compiled_loss, rtol=1e-6, atol=1e-7)
    for p, q in zip(eager_model.parameters(), compiled_model.parameters()):
        assert torch.allclose(p.grad, q.grad, rtol=1e-5, atol=1e-7)


def test_compiled_packed_ops_fullgraph():
    b = ragged_batch([3, 0, 9, 4], dtype=torch.float64, seed=3)

    def f(ts, te, s, rgb, info):
        w, t, a = nk.render_weight_from_density(ts, te, s, info)
        acc = nk.accumulate_along_rays(w, rgb, packed_info=info)
        return acc, nk.exclusive_prod(1 - a, info), nk.volume_render(ts, te, s, rgb, info).colors

    torch._dynamo.reset()
    got = torch.compile(f, fullgraph=True)(b.t_starts, b.t_ends, b.sigmas, b.rgbs, b.packed_info)
    want = f(b.t_starts, b.t_ends, b.sigmas, b.rgbs, b.packed_info)
    for x, y in zip(got, want):
        assert torch.allclose(x, y, rtol=1e-12, atol=1e-14)
