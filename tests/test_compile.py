"""torch.library.opcheck on every custom op (forward and backward), and torch.compile(fullgraph=True)
through the ops."""

import pytest
import torch

import nerfkern as nk
from nerfkern import (_op, contraction, encoding, grid, harmonics, hashgrid, losses, pack, pdf, rendering, sampling, scan,
                      splat_projection, splat_raster)
from nerfkern.pack import empty_layout
from nerfkern.testing import ragged_batch


def _cases():
    b = ragged_batch([4, 0, 6, 2], dtype=torch.float64, seed=0)
    rq = lambda x: x.clone().requires_grad_()  # noqa: E731
    g = lambda *shape: torch.randn(*shape, dtype=torch.float64)  # noqa: E731
    cpu = torch.device("cpu")
    n, n_rays = b.n_samples, b.n_rays
    vr = rendering._volume_render
    yield "volume_render/packed", vr.forward_op, (b.t_starts, b.t_ends, rq(b.sigmas), rq(b.rgbs), b.packed_info, 0,
                                                 True, 0.0)
    bb = ragged_batch([5] * 3, dtype=torch.float32, seed=1)
    ts, te, s, rgb = bb.batched()
    yield "volume_render/batched", vr.forward_op, (ts.reshape(-1), te.reshape(-1), rq(s.reshape(-1)),
                                                  rq(rgb.reshape(-1, 3)), empty_layout(cpu), 5, True, 0.01)
    n_used = torch.tensor([4, 0, 6, 2], dtype=torch.int32)
    for need_t in (False, True):
        for g_w in (g(n), g(0)):
            yield f"volume_render_backward/t={need_t}/w={g_w.numel()}", vr.backward_op, (
                b.t_starts, b.t_ends, b.sigmas, b.rgbs, b.packed_info, n_used, 0, True, 0.0, g(n_rays, 3), g(n_rays),
                g(n_rays), g_w, [need_t, need_t, True, True])
    for prod in (False, True):
        op = scan._scan_prod if prod else scan._scan_sum
        saved = (b.sigmas, b.sigmas.cumprod(0), b.packed_info) if prod else (b.packed_info,)
        for exclusive in (False, True):
            yield f"scan/{prod}/{exclusive}", op.forward_op, (rq(b.sigmas), b.packed_info, 0, prod, exclusive, True)
            yield f"scan_backward/{prod}/{exclusive}", op.backward_op, (*saved, 0, prod, exclusive, False, g(n), [True])
    yield "pack_info", pack._pack_info.forward_op, (b.ray_indices, n_rays)
    acc = rendering._accumulate
    for has_values in (False, True):
        v = rq(b.rgbs) if has_values else b.sigmas.view(-1, 1)
        yield f"accumulate/{has_values}", acc.forward_op, (rq(b.sigmas), v, b.packed_info, 0, True, has_values)
        yield f"accumulate_backward/{has_values}", acc.backward_op, (
            b.sigmas, v.detach(), b.packed_info, 0, has_values, has_values, g(n_rays, v.shape[1]), [True, has_values])
    dl = losses._distortion
    w = b.sigmas / 10
    yield "distortion_loss/packed", dl.forward_op, (rq(w), rq(b.t_starts), rq(b.t_ends), b.packed_info, 0, True)
    yield "distortion_loss/batched", dl.forward_op, (rq(w[:12]), b.t_starts[:12], b.t_ends[:12], empty_layout(cpu), 4,
                                                    True)
    gaps = torch.tensor([[0, 3], [4, 0], [5, 5], [11, 1]])
    yield "distortion_loss/gaps", dl.forward_op, (rq(w), b.t_starts, b.t_ends, gaps, 0, False)
    for info, covers, name in ((b.packed_info, True, "packed"), (gaps, False, "gaps")):
        totals = dl(w, b.t_starts, b.t_ends, info, 0, covers)[1]
        for need_t in (False, True):
            yield f"distortion_loss_backward/{name}/t={need_t}", dl.backward_op, (
                w, b.t_starts, b.t_ends, info, totals, 0, covers, g(n_rays), [True, need_t, need_t])
    pe = encoding._positional_encoding
    for dtype in (torch.float32, torch.float64):
        x = torch.randn(9, 3, dtype=dtype)
        for dim in (2, 3):
            xd = x[:, :dim].contiguous()
            yield f"positional_encoding/{dtype}/D={dim}", pe.forward_op, (rq(xd), 4, True)
            yield f"positional_encoding/{dtype}/D={dim}/no-input", pe.forward_op, (rq(xd), 2, False)
            yield f"positional_encoding_backward/{dtype}/D={dim}", pe.backward_op, (
                xd, 4, True, torch.randn(9, dim * 9, dtype=dtype), [True])
    hg = hashgrid._hash_grid_encoding
    for dtype in (torch.float32, torch.float64):
        x = torch.rand(11, 3, dtype=dtype) * 1.2 - 0.1
        table = torch.randn(3, 64, 2, dtype=dtype)  # N = 2, 3 dense, 5 hashed
        yield f"hash_grid_encoding/{dtype}", hg.forward_op, (rq(x), rq(table), 2, 1.6, True)
        yield f"hash_grid_encoding/{dtype}/table-only", hg.forward_op, (x, rq(table), 2, 1.6, False)
        for needs in ([True, True], [False, True], [True, False]):
            yield f"hash_grid_encoding_backward/{dtype}/{needs}", hg.backward_op, (
                x, table, 2, 1.6, True, torch.randn(11, 6, dtype=dtype), needs)
    yield "hash_grid_encoding/F=3", hg.forward_op, (rq(torch.rand(5, 3)), rq(torch.randn(2, 8, 3)), 1, 1.0, True)
    sh = harmonics._spherical_harmonics
    for dtype in (torch.float32, torch.float64):
        d = torch.nn.functional.normalize(torch.randn(7, 3, dtype=dtype), dim=-1)
        for degree in (1, 4):
            yield f"spherical_harmonics_encoding/{dtype}/{degree}", sh.forward_op, (rq(d), degree)
            yield f"spherical_harmonics_encoding_backward/{dtype}/{degree}", sh.backward_op, (
                d, degree, torch.randn(7, degree * degree, dtype=dtype), [True])
    ct = contraction._contract
    for dtype in (torch.float32, torch.float64):
        x = torch.randn(10, 3, dtype=dtype) * 2
        x[0, 0] = float("inf")
        for inf_norm in (0, 1):
            yield f"contract/{dtype}/{inf_norm}", ct.forward_op, (rq(x), inf_norm)
            yield f"contract_backward/{dtype}/{inf_norm}", ct.backward_op, (x, inf_norm, torch.randn(10, 3, dtype=dtype),
                                                                            [True])
    qs = splat_projection._quat_scale_to_covar_preci
    for dtype in (torch.float32, torch.float64):
        q, sc = torch.randn(6, 4, dtype=dtype), torch.rand(6, 3, dtype=dtype) + 0.2
        for cc, cp, triu in ((1, 1, 0), (1, 0, 1), (0, 1, 1)):
            k = 6 if triu else 9
            yield f"quat_scale_to_covar_preci/{dtype}/{cc}{cp}{triu}", qs.forward_op, (rq(q), rq(sc), cc, cp, triu)
            gc = torch.randn(6, k, dtype=dtype) if cc else torch.empty(0, dtype=dtype)
            gp = torch.randn(6, k, dtype=dtype) if cp else torch.empty(0, dtype=dtype)
            yield f"quat_scale_to_covar_preci_backward/{dtype}/{cc}{cp}{triu}", qs.backward_op, (
                q, sc, cc, cp, triu, gc, gp, [True, True])
    shc = splat_projection._spherical_harmonics
    for dtype in (torch.float32, torch.float64):
        d, co = torch.randn(7, 3, dtype=dtype), torch.randn(7, 26, 3, dtype=dtype)
        m = torch.tensor([True, True, False, True, True, True, False])
        for degree in (0, 3, 4):
            yield f"spherical_harmonics/{dtype}/{degree}", shc.forward_op, (rq(d), rq(co), m, degree)
        for needs in ([True, True], [False, True]):
            yield f"spherical_harmonics_backward/{dtype}/{needs}", shc.backward_op, (
                d, co, m, 3, torch.randn(7, 3, dtype=dtype), needs)
    fp = splat_projection._fully_fused_projection
    gen = torch.Generator().manual_seed(3)
    means = torch.randn(1, 8, 3, generator=gen, dtype=torch.float64) + torch.tensor([0.0, 0.0, 4.0], dtype=torch.float64)
    quats, scales = torch.randn(1, 8, 4, generator=gen, dtype=torch.float64), torch.full((1, 8, 3), 0.1, dtype=torch.float64)
    cov6 = torch.rand(1, 8, 6, generator=gen, dtype=torch.float64) * 0.01 + torch.tensor([0.05, 0, 0, 0.05, 0, 0.05], dtype=torch.float64)
    vm = torch.eye(4, dtype=torch.float64).repeat(1, 2, 1, 1)
    ks = torch.tensor([[50.0, 0.0, 16.0], [0.0, 50.0, 16.0], [0.0, 0.0, 1.0]], dtype=torch.float64).repeat(1, 2, 1, 1)
    none = torch.empty(0, dtype=torch.float64)
    opac = torch.rand(1, 8, generator=gen, dtype=torch.float64)
    for fused, comp, op_ in ((1, 1, none), (0, 0, opac)):
        c_, q_, s_ = (none, quats, scales) if fused else (cov6, none, none)
        args = (means, c_, q_, s_, op_, vm, ks, 32, 32, 0.3, 0.01, 1e10, 0.0, comp)
        yield f"fully_fused_projection/{fused}{comp}", fp.forward_op, (
            rq(means), rq(c_) if not fused else c_, rq(q_) if fused else q_, rq(s_) if fused else s_, op_, rq(vm),
            ks, *args[7:])
        _, _, conics, comps, radii = fp(*args)
        grads = (torch.randn(1, 2, 8, 2, dtype=torch.float64), torch.randn(1, 2, 8, dtype=torch.float64),
                 torch.randn(1, 2, 8, 3, dtype=torch.float64), torch.randn(comps.shape, dtype=torch.float64))
        yield f"fully_fused_projection_backward/{fused}{comp}", fp.backward_op, (
            means, c_, q_, s_, vm, ks, radii, conics, comps, *args[7:], *grads, [True, not fused, fused, fused, True])
    empty = empty_layout(cpu)
    seq = torch.sort(torch.rand(12, dtype=torch.float64), -1).values
    vals = torch.rand(9, dtype=torch.float64)
    ss = sampling._searchsorted.forward_op
    for right in (False, True):
        yield f"searchsorted/batched/{right}", ss, (seq, empty, 4, vals, empty, 3, True, 3, right)
        yield f"searchsorted/packed/{right}", ss, (seq, torch.tensor([[0, 5], [5, 0], [5, 7]]), 0, vals,
                                                   torch.tensor([[0, 2], [2, 4], [6, 3]]), 0, True, 3, right)
        yield f"searchsorted/gaps/{right}", ss, (seq, torch.tensor([[0, 5], [5, 0], [5, 7]]), 0, vals,
                                                 torch.tensor([[0, 2], [3, 2], [6, 1]]), 0, False, 3, right)
    sp = sampling._sample_pdf.forward_op
    bins = torch.sort(torch.rand(4, 7), dim=-1).values
    w4 = torch.rand(4, 6) * (torch.rand(4, 6) > 0.3)
    u = lambda rows, dtype: torch.sort(torch.rand(rows, 7, dtype=dtype), -1).values  # noqa: E731
    yield "sample_pdf/rows", sp, (bins, w4, u(4, torch.float32), 0.0)
    yield "sample_pdf/shared", sp, (bins.double(), w4.double(), u(1, torch.float64), 0.01)
    ms = sampling._merge_sorted
    a_, b_ = torch.sort(g(3, 5), -1).values, torch.sort(g(3, 4), -1).values
    yield "merge_sorted", ms.forward_op, (rq(a_), rq(b_))
    yield "merge_sorted/empty", ms.forward_op, (a_[:, :0], rq(b_))
    _, ia, ib = ms(a_, b_)
    yield "merge_sorted_backward", ms.backward_op, (ia, ib, g(3, 9), [True, True])
    yield from _grid_cases()
    yield from _pdf_cases()


def _pdf_cases():
    gen = torch.Generator().manual_seed(6)
    rq = lambda x: x.clone().requires_grad_()  # noqa: E731
    vals = torch.sort(torch.rand(4, 6, generator=gen, dtype=torch.float64), -1).values
    cdfs = torch.sort(torch.rand(4, 6, generator=gen, dtype=torch.float64), -1).values
    info = torch.tensor([[0, 6], [6, 0], [6, 12], [18, 6]])
    empty = torch.empty((0, 2), dtype=torch.int64)
    bias = torch.rand(4, generator=gen, dtype=torch.float64)
    op = pdf._importance_sampling.forward_op
    flat_v, flat_c = vals.reshape(-1), cdfs.reshape(-1)
    yield "importance_sampling/batched", op, (flat_v, flat_c, empty, 6, empty, 5, empty, 6, 20, 24, bias[:0], False, 4)
    s_info = torch.tensor([[0, 3], [3, 0], [3, 1], [4, 5]])
    e_info = torch.tensor([[0, 4], [4, 0], [4, 2], [6, 6]])
    yield "importance_sampling/packed/f32", op, (flat_v.float(), flat_c.float(), info, 0, s_info, 0, e_info, 0, 9, 12,
                                                 bias.float(), True, 4)
    ss = pdf._segment_searchsorted.forward_op
    q = torch.rand(4, 5, generator=gen, dtype=torch.float64)
    yield "segment_searchsorted/batched", ss, (flat_v, empty, 6, q.reshape(-1), empty, 5, True, True, 4)
    yield "segment_searchsorted/packed", ss, (flat_v, info, 0, q.reshape(-1), s_info, 0, False, False, 4)
    pl = pdf._pdf_loss
    qs, qe = vals[:, :-1].reshape(-1), vals[:, 1:].reshape(-1)
    w = (cdfs[:, 1:] - cdfs[:, :-1]).reshape(-1)
    key_c = torch.sort(torch.rand(24, generator=gen, dtype=torch.float64), -1).values
    yield "pdf_loss/batched", pl.forward_op, (qs, qe, rq(w), empty, 5, flat_v, rq(flat_c), empty, 6, 1e-7, False, True, 4)
    q_info = torch.tensor([[0, 5], [5, 0], [5, 10], [15, 5]])
    yield "pdf_loss/packed/nerfstudio", pl.forward_op, (qs, qe, rq(w), q_info, 0, flat_v, rq(key_c), info, 0, 1e-7,
                                                         True, True, 4)
    for needs in ([True, True], [True, False], [False, True]):
        yield f"pdf_loss_backward/{needs}", pl.backward_op, (qs, qe, w, q_info, flat_v, key_c, info, 0, 0, 1e-7, False,
                                                             True, 4, torch.randn(20, generator=gen,
                                                                                  dtype=torch.float64), needs)


def _grid_cases():
    gen = torch.Generator().manual_seed(5)
    o = torch.randn(9, 3, generator=gen)
    d = torch.nn.functional.normalize(torch.randn(9, 3, generator=gen), dim=-1)
    base = torch.tensor([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0])
    aabbs = torch.stack([base * 2**i for i in range(2)])
    bins = torch.rand(2, 4, 5, 6, generator=gen) > 0.4
    inf = float("inf")
    yield "ray_aabb_intersect", grid._ray_aabb.forward_op, (o, d, aabbs, -inf, inf, inf)
    yield "ray_aabb_intersect/planes/f64", grid._ray_aabb.forward_op, (o.double(), d.double(), aabbs.double(), 0.5,
                                                                       2.0, -1.0)
    yield "grid_intersections", grid._grid_intersections.forward_op, (o, d, aabbs)
    t_sorted, t_indices, hits = grid._grid_intersections(o, d, aabbs)
    near, far = torch.zeros(9), torch.full((9,), inf)
    no_mask, mask = torch.empty(0, dtype=torch.bool), torch.arange(9) % 3 != 0
    common = (o, d, no_mask, bins, aabbs, t_sorted, t_indices, hits, near, far)
    yield "traverse_grids_count", grid._traverse_count.forward_op, (*common, 0.05, 0.0, -1)
    yield "traverse_grids_count/voxels/mask/limit", grid._traverse_count.forward_op, (o, d, mask, *common[3:], 0.0,
                                                                                      0.1, 3)
    ec, sc, _, res_f, res_i = grid._traverse_count(*common, 0.05, 0.0, -1)
    e_end, s_end = ec.cumsum(0), sc.cumsum(0)
    yield "traverse_grids_fill", grid._traverse_fill.forward_op, (*common, 0.05, 0.0, -1, e_end - ec, ec, s_end - sc,
                                                                  sc, res_f, res_i, int(e_end[-1]), int(s_end[-1]),
                                                                  False)
    yield "traverse_grids_samples", grid._traverse_samples.forward_op, (*common, 0.05, 0.0, -1, s_end - sc, sc, res_f,
                                                                        res_i, int(s_end[-1]))
    ec0, sc0, _, rf0, ri0 = grid._traverse_count(*common, 0.0, 0.0, -1)
    yield "traverse_grids_samples/voxels", grid._traverse_samples.forward_op, (*common, 0.0, 0.0, -1, sc0.cumsum(0) - sc0,
                                                                               sc0, rf0, ri0, int(sc0.sum()))
    ri, t0, t1, pinfo = grid.march_intervals(o, d, bins, aabbs, near, torch.full((9,), 10.0), 0.05, 0.0)
    keep = torch.rand(t0.shape[0], generator=gen) > 0.3
    yield "count_kept", grid._count_kept.forward_op, (keep, pinfo)
    kept = grid._count_kept(keep, pinfo)
    yield "compact_samples", grid._compact.forward_op, (keep, pinfo, kept.cumsum(0) - kept, t0, t1, int(kept.sum()))
    caps = mask.long() * 4
    yield "traverse_grids_fill/over_allocate", grid._traverse_fill.forward_op, (
        o, d, mask, *common[3:], 0.05, 0.0, 4, caps.cumsum(0) * 2 - caps * 2, caps * 2, caps.cumsum(0) - caps, caps,
        torch.empty(0, 5), torch.empty(0, 4, dtype=torch.int32), int(caps.sum()) * 2, int(caps.sum()), True)

    yield from _splat_cases()


def _splat_cases():
    sr = splat_raster
    gen = torch.Generator().manual_seed(5)
    m2 = torch.rand(6, 2, generator=gen, dtype=torch.float64) * 12
    rad = torch.tensor([3, 3, 0, 2, 5, 1, 2, 2, 4, 4, 1, 6], dtype=torch.int32)
    sp = splat_projection
    yield "isect_tiles_count", sp._isect_count_op.forward_op, (m2.reshape(-1), rad, 4, 3, 3)
    tiles = sp._isect_count_op(m2.reshape(-1), rad, 4, 3, 3)
    cum = tiles.cumsum(0, dtype=torch.int64)
    keys = sp.depth_keys(torch.rand(6, generator=gen, dtype=torch.float64))
    no_ids = torch.zeros(0, dtype=torch.int64)
    yield "isect_tiles_write", sp._isect_write_op.forward_op, (m2.reshape(-1), rad, keys, no_ids, cum, int(cum[-1]), 3,
                                                               4, 3, 3, 4)
    ids = torch.sort(sp._isect_write_op(m2.reshape(-1), rad, keys, no_ids, cum, int(cum[-1]), 3, 4, 3, 3, 4)[0]).values
    for parts in (1, 2):
        yield f"isect_offset_encode/{parts}", sp._offset_encode_op.forward_op, (ids, 2, 3, 3, 4, parts)
    sorted_keys, order = torch.sort(keys, stable=True)
    yield "isect_tiles_box", sp._isect_box_op.forward_op, (m2.reshape(-1), rad, 4, 3, 3)
    tiles, boxes = sp._isect_box_op(m2.reshape(-1), rad, 4, 3, 3)
    for parts in (1, 2):
        yield f"isect_tiles_bin/{parts}", sp._isect_bin_op.forward_op, (
            order, sorted_keys, boxes, 1, 3, 3, 4, int(tiles.sum()), parts, 0)
    n = 6
    means = torch.rand(n, 2, generator=gen, dtype=torch.float64) * 8
    conics = torch.tensor([0.5, 0.1, 0.4], dtype=torch.float64).repeat(n, 1)
    colors = torch.rand(n, 2, generator=gen, dtype=torch.float64)
    opac = torch.rand(n, generator=gen, dtype=torch.float64)
    offsets = torch.tensor([0, 3, 5, 8], dtype=torch.int32)
    flat = torch.tensor([0, 1, 2, 2, 3, 4, 5, 0], dtype=torch.int32)
    rq = lambda x: x.clone().requires_grad_()  # noqa: E731
    e = torch.zeros(0, dtype=torch.float64)
    for bg, masks, sink in ((e, torch.zeros(0, dtype=torch.int32), e),
                            (torch.rand(1, 2, dtype=torch.float64), torch.tensor([1, 0, 1, 1], dtype=torch.int32),
                             torch.zeros(n, 2, dtype=torch.float64))):
        args = (means, conics, colors, opac, bg, sink, masks, offsets, flat, 8, 7, 4, 2, 1)
        yield f"rasterize_to_pixels/bg={bg.numel()}", sr._raster_op.forward_op, (
            rq(means), rq(conics), rq(colors), rq(opac), rq(bg) if bg.numel() else bg, sink, *args[6:])
        out = sr._raster_op(*args)
        g = lambda *shape: torch.randn(*shape, generator=gen, dtype=torch.float64)  # noqa: E731
        yield f"rasterize_to_pixels_backward/bg={bg.numel()}", sr._raster_op.backward_op, (
            means, conics, colors, opac, bg, sink, masks, offsets, flat, out[2], out[3], out[4], out[5], 8, 7, 4, 2,
            1,
            g(1, 7, 8, 2), g(1, 7, 8, 1), [True, True, True, True, bool(bg.numel()), bool(sink.numel())])
        yield f"rasterize_to_pixels_render/bg={bg.numel()}", sr._render_op.forward_op, (
            means, conics, colors, opac, bg, masks, offsets, flat, 8, 7, 4, 2, 1)
    coeffs = torch.rand(n, 9, 3, generator=gen, dtype=torch.float64)
    radii = torch.tensor([[1, 1], [0, 2], [3, 3], [1, 0], [2, 2], [1, 1]], dtype=torch.int32)
    for with_depth in (0, 1):
        yield f"spherical_harmonics_render/depth={with_depth}", sp._sh_render_op.forward_op, (
            torch.rand(n, 3, generator=gen, dtype=torch.float64), 0.5, -1.0, 2.0, coeffs[:, :1], coeffs[:, 1:], radii,
            opac, 2, with_depth)


CASES = list(_cases())


@pytest.mark.parametrize("name, op, args", CASES, ids=[c[0] for c in CASES])
def test_opcheck(name, op, args):
    torch.library.opcheck(op, args)


def test_every_kernel_op_is_opchecked():
    """A new KernelOp (forward or backward custom op) must get an opcheck case above."""
    checked = {op for _, op, _ in CASES}
    for kernel_op in _op.KernelOp.registry:
        assert kernel_op.forward_op in checked, kernel_op.name
        if kernel_op.backward_op is not None:
            assert kernel_op.backward_op in checked, kernel_op.name + "_backward"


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
