"""isect_tiles / isect_offset_encode / rasterize_to_pixels (gsplat 1.5.3's semantics): hand-computed
cases, a per-pixel Python-loop oracle for the twin, the kernels against the twin (float64 to rounding,
float32 within the tolerance), float64 gradcheck, gsplat's test_basic.py cases (test_isect,
test_rasterize_to_pixels) ported to the CPU, properties, validation, malformed lists."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import nerfkern
import nerfkern.reference.splat_raster as R
from nerfkern import splat_raster as S
from nerfkern._checks import set_value_checks
from nerfkern.testing import assert_close

F64 = torch.float64


# ----------------------------------------------------------------------------- builders


def _project(means, covars, K, width, height, eps2d=0.3, near=0.01, far=1e10):
    """gsplat 1.5.3's ``_fully_fused_projection`` (pinhole, camera at the origin looking down +z):
    ``(radii, means2d, depths, conics)``."""
    tx, ty, tz = means.unbind(-1)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    tx = tz * torch.clamp(tx / tz, min=-(cx / fx + 0.3 * tan_x), max=(width - cx) / fx + 0.3 * tan_x)
    ty = tz * torch.clamp(ty / tz, min=-(cy / fy + 0.3 * tan_y), max=(height - cy) / fy + 0.3 * tan_y)
    o = torch.zeros_like(tz)
    J = torch.stack([fx / tz, o, -fx * tx / tz**2, o, fy / tz, -fy * ty / tz**2], -1).reshape(*tz.shape, 2, 3)
    cov2d = J @ covars @ J.transpose(-1, -2) + torch.eye(2, dtype=means.dtype) * eps2d
    means2d = torch.einsum("ij,...j->...i", K[:2, :3], means) / means[..., 2:3]
    det = (cov2d[..., 0, 0] * cov2d[..., 1, 1] - cov2d[..., 0, 1] * cov2d[..., 1, 0]).clamp(min=1e-10)
    conics = torch.stack([cov2d[..., 1, 1] / det, -(cov2d[..., 0, 1] + cov2d[..., 1, 0]) / 2 / det,
                          cov2d[..., 0, 0] / det], -1)
    depths = means[..., 2]
    radius = torch.stack([torch.ceil(3.33 * cov2d[..., 0, 0].sqrt()), torch.ceil(3.33 * cov2d[..., 1, 1].sqrt())], -1)
    valid = (det > 0) & (depths > near) & (depths < far)
    inside = ((means2d[..., 0] + radius[..., 0] > 0) & (means2d[..., 0] - radius[..., 0] < width)
              & (means2d[..., 1] + radius[..., 1] > 0) & (means2d[..., 1] - radius[..., 1] < height))
    radius = torch.where((valid & inside)[..., None], radius, torch.zeros_like(radius))
    return radius.int(), means2d, depths, conics


def _projected_scene(n, width, height, channels=3, images=1, seed=0, dtype=F64, scale=0.1):
    """Random 3D Gaussians in front of a pinhole camera, projected with gsplat's formulas, per image."""
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[width * 0.8, 0, width / 2], [0, width * 0.8, height / 2], [0, 0, 1]], dtype=F64)
    out = []
    for _ in range(images):
        means = torch.stack([torch.rand(n, generator=g, dtype=F64) * 2 - 1, torch.rand(n, generator=g, dtype=F64) * 2
                             - 1, torch.rand(n, generator=g, dtype=F64) * 3 + 1.5], -1)
        q = torch.nn.functional.normalize(torch.randn(n, 4, generator=g, dtype=F64), dim=-1)
        w, x, y, z = q.unbind(-1)
        rot = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                           2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                           2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).reshape(n, 3, 3)
        s = torch.exp(torch.randn(n, 3, generator=g, dtype=F64) * 0.5) * scale
        covars = rot @ torch.diag_embed(s * s) @ rot.transpose(-1, -2)
        out.append(_project(means, covars, K, width, height))
    radii, means2d, depths, conics = (torch.stack(t) for t in zip(*out))
    colors = torch.rand(images, n, channels, generator=g, dtype=F64)
    opacities = torch.rand(images, n, generator=g, dtype=F64)
    cast = lambda t: t.to(dtype)  # noqa: E731
    return dict(means2d=cast(means2d), conics=cast(conics), colors=cast(colors), opacities=cast(opacities),
                radii=radii, depths=cast(depths))


def _random_scene(images, n, width, height, channels=3, seed=0, dtype=F64, max_radius=8.0):
    """Random 2D Gaussians: means over (and a little beyond) the image, SPD conics, radii 3 sigma."""
    g = torch.Generator().manual_seed(seed)
    means2d = (torch.rand(images, n, 2, generator=g, dtype=F64) * 1.2 - 0.1) * torch.tensor([width, height])
    L = torch.randn(images, n, 2, 2, generator=g, dtype=F64) * (max_radius / 6)
    cov = L @ L.transpose(-1, -2) + torch.eye(2, dtype=F64) * 0.3
    inv = torch.linalg.inv(cov)
    conics = torch.stack([inv[..., 0, 0], inv[..., 0, 1], inv[..., 1, 1]], -1)
    radii = torch.stack([torch.ceil(3 * cov[..., 0, 0].sqrt()), torch.ceil(3 * cov[..., 1, 1].sqrt())], -1).int()
    depths = torch.rand(images, n, generator=g, dtype=F64) * 4 + 0.5
    colors = torch.rand(images, n, channels, generator=g, dtype=F64)
    opacities = torch.rand(images, n, generator=g, dtype=F64)
    cast = lambda t: t.to(dtype)  # noqa: E731
    return dict(means2d=cast(means2d), conics=cast(conics), colors=cast(colors), opacities=cast(opacities),
                radii=radii, depths=cast(depths))


def _tiles(width, height, tile_size):
    return math.ceil(width / tile_size), math.ceil(height / tile_size)


def _lists(ops, sc, width, height, tile_size, images):
    tw, th = _tiles(width, height, tile_size)
    _, ids, flat = ops.isect_tiles(sc["means2d"], sc["radii"], sc["depths"], tile_size, tw, th)
    offsets = ops.isect_offset_encode(ids, images, tw, th).reshape(sc["means2d"].shape[:-2] + (th, tw))
    return offsets, flat


def _oracle(means2d, conics, colors, opacities, width, height, tile_size, offsets, flat, backgrounds=None,
            masks=None):
    """Definitional per-pixel Python loop (gsplat's CUDA forward, one pixel at a time), float64."""
    images = offsets.shape[0]
    th, tw = offsets.shape[-2:]
    ch = colors.shape[-1]
    means, con, col, op = (t.reshape(-1, k).double().tolist() for t, k in
                           ((means2d, 2), (conics, 3), (colors, ch), (opacities, 1)))
    offs, ids = offsets.reshape(-1).tolist(), flat.tolist()
    out = torch.zeros(images, height, width, ch, dtype=F64)
    alphas = torch.zeros(images, height, width, 1, dtype=F64)
    for i in range(images):
        for y in range(height):
            for x in range(width):
                r = i * tw * th + (y // tile_size) * tw + x // tile_size
                bg = [0.0] * ch if backgrounds is None else backgrounds[i].tolist()
                if masks is not None and not bool(masks.reshape(-1)[r]):
                    out[i, y, x] = torch.tensor(bg, dtype=F64)
                    continue
                end = offs[r + 1] if r + 1 < len(offs) else len(ids)
                t, acc = 1.0, [0.0] * ch
                for j in range(offs[r], end):
                    g = ids[j]
                    dx, dy = means[g][0] - (x + 0.5), means[g][1] - (y + 0.5)
                    a, b, c = con[g]
                    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
                    alpha = min(0.999, op[g][0] * math.exp(-sigma))
                    if sigma < 0 or alpha < 1 / 255:
                        continue
                    if t * (1 - alpha) <= 1e-4:
                        break
                    acc = [v + alpha * t * cc for v, cc in zip(acc, col[g])]
                    t *= 1 - alpha
                out[i, y, x] = torch.tensor([v + t * b for v, b in zip(acc, bg)], dtype=F64)
                alphas[i, y, x, 0] = 1 - t
    return out, alphas


def _raster_args(sc, width, height, tile_size, images, ops=S):
    offsets, flat = _lists(ops, sc, width, height, tile_size, images)
    return (sc["means2d"], sc["conics"], sc["colors"], sc["opacities"], width, height, tile_size, offsets, flat)


# ----------------------------------------------------------------------------- isect_tiles


def test_isect_golden():
    """Boxes by hand (tile 16, 2 x 2 tiles): (8, 8) r 3 -> tile 0; (20, 4) r (6, 2) -> tiles 0, 1;
    (30, 30) r 20 -> all four, clamped; radius 0 -> none; far outside -> none."""
    means2d = torch.tensor([[[8.0, 8.0], [20.0, 4.0], [30.0, 30.0], [10.0, 10.0], [100.0, 5.0]]])
    radii = torch.tensor([[[3, 3], [6, 2], [20, 20], [0, 5], [4, 4]]], dtype=torch.int32)
    depths = torch.tensor([[2.0, 1.0, 3.0, 0.5, 0.1]])
    tiles, ids, flat = nerfkern.isect_tiles(means2d, radii, depths, 16, 2, 2, sort=False)
    assert tiles.tolist() == [[1, 2, 4, 0, 0]] and tiles.dtype == torch.int32
    d = lambda v: torch.tensor([v]).view(torch.int32).item()  # noqa: E731
    want = [(0, d(2.0)), (0, d(1.0)), (1, d(1.0)), (0, d(3.0)), (1, d(3.0)), (2, d(3.0)), (3, d(3.0))]
    assert ids.tolist() == [(t << 32) | v for t, v in want] and ids.dtype == torch.int64
    assert flat.tolist() == [0, 1, 1, 2, 2, 2, 2] and flat.dtype == torch.int32
    _, ids_s, flat_s = nerfkern.isect_tiles(means2d, radii, depths, 16, 2, 2)
    assert flat_s.tolist() == [1, 0, 2, 1, 2, 2, 2]  # tile 0 by depth: 1.0, 2.0, 3.0; then tiles 1, 2, 3
    assert torch.equal(ids_s, torch.sort(ids).values)
    offsets = nerfkern.isect_offset_encode(ids_s, 1, 2, 2)
    assert offsets.tolist() == [[[0, 3], [5, 6]]] and offsets.dtype == torch.int32


def test_isect_image_bits_and_packed_golden():
    """Two images, 3 x 1 tiles (tile_n_bits 2): image 1's ids carry 1 << 34; packed gives the same
    intersections with flatten ids into nnz."""
    means2d = torch.tensor([[[4.0, 4.0], [20.0, 4.0]], [[12.0, 4.0], [4.0, 4.0]]], dtype=F64)
    radii = torch.full((2, 2, 2), 2, dtype=torch.int32)
    depths = torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=F64)
    tiles, ids, flat = nerfkern.isect_tiles(means2d, radii, depths, 8, 3, 1)
    assert tiles.tolist() == [[1, 1], [1, 1]]
    assert ((ids >> 32).tolist(), flat.tolist()) == ([0, 2, (1 << 2) | 0, (1 << 2) | 1], [0, 1, 3, 2])
    offsets = nerfkern.isect_offset_encode(ids, 2, 3, 1)
    assert offsets.tolist() == [[[0, 1, 1]], [[2, 3, 4]]]
    p = nerfkern.isect_tiles(means2d.reshape(4, 2), radii.reshape(4, 2), depths.reshape(4), 8, 3, 1, packed=True,
                             n_images=2, image_ids=torch.tensor([0, 0, 1, 1]), gaussian_ids=torch.tensor([0, 1, 0, 1]))
    assert p[0].tolist() == [1, 1, 1, 1] and torch.equal(p[1], ids) and torch.equal(p[2], flat)
    rp = R.isect_tiles(means2d.reshape(4, 2), radii.reshape(4, 2), depths.reshape(4), 8, 3, 1, packed=True,
                       n_images=2, image_ids=torch.tensor([0, 0, 1, 1]), gaussian_ids=torch.tensor([0, 1, 0, 1]))
    assert all(torch.equal(a, b) for a, b in zip(p, rp))


@pytest.mark.parametrize("batch_dims", [(), (2,), (1, 2)])
def test_gsplat_test_isect(batch_dims):
    """gsplat's tests/test_basic.py::test_isect on the CPU: C = 3 cameras x N = 1000 Gaussians, means
    N(0, 40^2) (most off-image), radii uniform in [0, 40), 40 x 60 image, tile 16, batch dims
    expanded; the kernels against the twin (exactly) and gsplat's own cumsum form of the offsets."""
    torch.manual_seed(42)
    C, N, width, height = 3, 1000, 40, 60
    images = math.prod(batch_dims) * C
    means2d = (torch.randn(C, N, 2) * width).expand(batch_dims + (C, N, 2))
    radii = torch.randint(0, width, (C, N, 2), dtype=torch.int32).expand(batch_dims + (C, N, 2))
    depths = torch.rand(C, N).expand(batch_dims + (C, N))
    tw, th = _tiles(width, height, 16)
    got = nerfkern.isect_tiles(means2d, radii, depths, 16, tw, th)
    want = R.isect_tiles(means2d, radii, depths, 16, tw, th)
    for a, b in zip(got, want):
        assert a.dtype == b.dtype and torch.equal(a, b)
    assert got[0].shape == batch_dims + (C, N) and got[1].numel() > 1000
    offsets = nerfkern.isect_offset_encode(got[1], images, tw, th)
    assert torch.equal(offsets, R.isect_offset_encode(want[1], images, tw, th))
    # gsplat's _isect_offset_encode: counts per (image, tile), exclusive cumsum
    tile_bits = (tw * th).bit_length()
    uq, counts = torch.unique_consecutive(got[1] >> 32, return_counts=True)
    tile_counts = torch.zeros(images, th, tw, dtype=torch.int64)
    tile_counts[uq >> tile_bits, (uq & ((1 << tile_bits) - 1)) // tw, (uq & ((1 << tile_bits) - 1)) % tw] = counts
    cum = torch.cumsum(tile_counts.flatten(), 0).reshape_as(tile_counts)
    assert torch.equal(offsets, (cum - tile_counts).int())


def test_isect_matches_twin(device, dtype):
    sc = _random_scene(3, 400, 50, 37, dtype=dtype, max_radius=20.0, seed=1)
    sc["depths"][0, :50] = 1.5  # depth ties within tiles
    sc["radii"][1, :30] = 0
    for sort in (True, False):
        got = nerfkern.isect_tiles(sc["means2d"].to(device), sc["radii"].to(device), sc["depths"].to(device), 8, 7, 5,
                                   sort=sort, segmented=sort)
        want = R.isect_tiles(sc["means2d"], sc["radii"], sc["depths"], 8, 7, 5, sort=sort)
        for a, b in zip(got, want):
            assert a.device.type == torch.device(device).type and torch.equal(a.cpu(), b)


def test_isect_depth_ties_keep_gaussian_order():
    """Equal depths in one tile: the stable sort keeps ascending flatten ids (gsplat's radix sort
    is stable too); a nearer Gaussian still goes first."""
    n = 300
    means2d = torch.full((1, n, 2), 8.0)
    radii = torch.full((1, n, 2), 2, dtype=torch.int32)
    depths = torch.full((1, n), 2.0)
    depths[0, 150] = 1.0
    _, ids, flat = nerfkern.isect_tiles(means2d, radii, depths, 16, 1, 1)
    assert flat.tolist() == [150] + [i for i in range(n) if i != 150]


def test_isect_radius_zero_or_outside_gives_no_tiles():
    means2d = torch.tensor([[[8.0, 8.0], [8.0, 8.0], [8.0, 8.0], [-40.0, 8.0], [8.0, 90.0], [float("nan"), 8.0],
                             [float("inf"), 3.0]]])
    radii = torch.tensor([[[0, 0], [0, 4], [4, -1], [10, 10], [10, 10], [4, 4], [4, 4]]], dtype=torch.int32)
    depths = torch.ones(1, 7)
    tiles, ids, flat = nerfkern.isect_tiles(means2d, radii, depths, 16, 2, 2)
    assert tiles.tolist() == [[0] * 7] and ids.numel() == 0 and flat.numel() == 0
    assert torch.equal(R.isect_tiles(means2d, radii, depths, 16, 2, 2)[0], tiles)
    empty = nerfkern.isect_tiles(torch.zeros(2, 0, 2), torch.zeros(2, 0, 2, dtype=torch.int32), torch.zeros(2, 0), 16,
                                 2, 2)
    assert empty[0].shape == (2, 0) and empty[1].shape == (0,) and empty[2].shape == (0,)
    assert nerfkern.isect_offset_encode(empty[1], 2, 2, 2).tolist() == [[[0, 0], [0, 0]]] * 2


@settings(deadline=None, max_examples=15)
@given(images=st.integers(1, 3), n=st.integers(0, 40), tile_size=st.sampled_from([1, 4, 16]),
       seed=st.integers(0, 2**16), packed=st.booleans())
def test_isect_and_offsets_property(images, n, tile_size, seed, packed):
    sc = _random_scene(images, n, 23, 17, seed=seed, max_radius=12.0, dtype=torch.float32)
    tw, th = _tiles(23, 17, tile_size)
    args = (sc["means2d"], sc["radii"], sc["depths"], tile_size, tw, th)
    kw = {}
    if packed:
        keep = torch.rand(images, n, generator=torch.Generator().manual_seed(seed)) > 0.3
        image_ids, gauss_ids = keep.nonzero(as_tuple=True)
        args = (sc["means2d"][keep], sc["radii"][keep], sc["depths"][keep], tile_size, tw, th)
        kw = dict(packed=True, n_images=images, image_ids=image_ids, gaussian_ids=gauss_ids)
    got, want = nerfkern.isect_tiles(*args, **kw), R.isect_tiles(*args, **kw)
    assert all(torch.equal(a, b) for a, b in zip(got, want))
    offsets = nerfkern.isect_offset_encode(got[1], images, tw, th)
    assert torch.equal(offsets, R.isect_offset_encode(got[1], images, tw, th))
    # every list is its tile's, in depth order
    tile_of = got[1] >> 32
    flat = offsets.reshape(-1).tolist() + [got[1].numel()]
    for r in range(images * tw * th):
        key = ((r // (tw * th)) << (tw * th).bit_length()) | (r % (tw * th))
        assert (tile_of[flat[r]:flat[r + 1]] == key).all()


# ----------------------------------------------------------------------------- rasterize


def test_twin_matches_per_pixel_oracle():
    """The twin against the definitional loop (float64, 2 images, backgrounds, a mask, early
    termination reached in some pixels)."""
    sc = _random_scene(2, 60, 13, 11, channels=2, seed=3)
    sc["opacities"] = sc["opacities"] * 0.5 + 0.5
    args = _raster_args(sc, 13, 11, 4, 2, ops=R)
    bg = torch.rand(2, 2, dtype=F64)
    masks = torch.ones(args[7].shape, dtype=torch.bool)
    masks[0, 1, 2] = False
    want = _oracle(*args, backgrounds=bg, masks=masks)
    got = R.rasterize_to_pixels(*args, backgrounds=bg, masks=masks)
    for a, b in zip(got, want):
        assert_close(a, b, F64)
    assert (want[1] > 0.99).any()  # some pixels terminate early
    k = nerfkern.rasterize_to_pixels(*args, backgrounds=bg, masks=masks)
    for a, b in zip(k, want):
        assert_close(a, b, F64)


@pytest.mark.parametrize("channels", [1, 3, 5])
def test_rasterize_matches_twin(device, dtype, channels):
    sc = _random_scene(2, 300, 29, 21, channels=channels, seed=4, dtype=dtype, max_radius=10.0)
    args = _raster_args(sc, 29, 21, 8, 2)
    bg = torch.rand(2, channels, dtype=dtype)
    moved = [a.to(device) if isinstance(a, torch.Tensor) else a for a in args]
    got = nerfkern.rasterize_to_pixels(*moved, backgrounds=bg.to(device))
    want = R.rasterize_to_pixels(*[a.double() if isinstance(a, torch.Tensor) and a.is_floating_point() else a
                                   for a in args], backgrounds=bg.double())
    for a, b in zip(got, want):
        assert a.dtype == dtype and a.device.type == torch.device(device).type
        assert_close(a.cpu(), b, dtype)


def _vjp(op, args, kw, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    xs = [args[i].to(dtype).detach().requires_grad_() for i in range(4)]
    bg = kw.get("backgrounds")
    extra = {}
    if bg is not None:
        extra["backgrounds"] = bg.to(dtype).detach().requires_grad_()
    kw2 = {**kw, **extra}
    outs = op(*xs, *args[4:], **kw2)
    cots = [torch.randn(o.shape, generator=g, dtype=F64).to(dtype) for o in outs]
    wrt = xs + list(extra.values())
    return torch.autograd.grad(outs, wrt, cots)


@pytest.mark.parametrize("case", ["plain", "background", "masks", "packed"])
def test_gradients_match_twin(dtype, case):
    sc = _random_scene(2, 120, 21, 18, channels=3, seed=5, max_radius=9.0)
    args = list(_raster_args(sc, 21, 18, 8, 2))
    kw = {}
    if case == "background":
        kw["backgrounds"] = torch.rand(2, 3, dtype=F64)
    if case == "masks":
        masks = torch.rand(args[7].shape, generator=torch.Generator().manual_seed(1)) > 0.3
        kw.update(masks=masks, backgrounds=torch.rand(2, 3, dtype=F64))
    if case == "packed":
        for i in range(4):
            args[i] = args[i].reshape((-1,) + args[i].shape[2:])
        kw["packed"] = True
    got = _vjp(nerfkern.rasterize_to_pixels, [a.to(dtype) if isinstance(a, torch.Tensor) and a.is_floating_point()
                                              else a for a in args], kw, dtype)
    args64 = [a.to(dtype).double() if isinstance(a, torch.Tensor) and a.is_floating_point() else a for a in args]
    want = _vjp(R.rasterize_to_pixels, args64, {k: (v.to(dtype).double() if v.is_floating_point() else v)
                                                 for k, v in kw.items() if isinstance(v, torch.Tensor)} |
                {k: v for k, v in kw.items() if not isinstance(v, torch.Tensor)}, F64)
    for a, b, name in zip(got, want, ["means2d", "conics", "colors", "opacities", "backgrounds"]):
        if dtype == F64:
            assert_close(a, b, F64, name=name)
        else:  # the documented float32 bound: 1e-4 of the gradient's scale
            scale = b.abs().max().item()
            assert (a.double() - b).abs().max().item() <= 1e-4 * max(scale, 1.0), name


def test_gradcheck():
    """float64 gradcheck through means2d, conics, colors, opacities and backgrounds (2 images,
    10 x 7 pixels, tile 4, a masked tile), away from the skip thresholds."""
    sc = _random_scene(2, 8, 10, 7, channels=2, seed=6, max_radius=6.0)
    sc["opacities"] = sc["opacities"] * 0.8 + 0.1
    args = _raster_args(sc, 10, 7, 4, 2)
    masks = torch.ones(args[7].shape, dtype=torch.bool)
    masks[1, 0, 0] = False
    bg = torch.rand(2, 2, dtype=F64, requires_grad=True)
    xs = [a.detach().clone().requires_grad_() for a in args[:4]]

    def f(m, c, col, o, b):
        return nerfkern.rasterize_to_pixels(m, c, col, o, *args[4:], backgrounds=b, masks=masks)

    assert torch.autograd.gradcheck(f, (*xs, bg), eps=1e-7, atol=1e-7, rtol=1e-5)


@pytest.mark.parametrize("channels, batch_dims", [(3, ()), (3, (2,)), (32, (1, 2)), (128, ())])
def test_gsplat_test_rasterize_to_pixels(channels, batch_dims):
    """gsplat's tests/test_basic.py::test_rasterize_to_pixels on the CPU, smaller: Gaussians projected
    with gsplat's formulas (3 cameras, 150 Gaussians, 48 x 40), colors rand(C, N, channels),
    rand backgrounds, tile 16 (4 above 32 channels), batch dims expanded; kernel against the twin
    (float32, against the twin in float64) with random cotangents on both outputs."""
    torch.manual_seed(42)
    width, height, cams = 48, 40, 3
    sc = _projected_scene(150, width, height, channels, cams, seed=7, dtype=torch.float32)
    tile_size = 16 if channels <= 32 else 4
    ex = lambda t: t.expand(batch_dims + t.shape)  # noqa: E731
    bg = torch.rand(cams, channels)
    args = [ex(sc[k]) for k in ("means2d", "conics", "colors", "opacities")]
    tw, th = _tiles(width, height, tile_size)
    images = math.prod(batch_dims) * cams
    _, ids, flat = nerfkern.isect_tiles(args[0], ex(sc["radii"]), ex(sc["depths"]), tile_size, tw, th)
    offsets = nerfkern.isect_offset_encode(ids, images, tw, th).reshape(batch_dims + (cams, th, tw))
    full = (*args, width, height, tile_size, offsets, flat)
    kw = {"backgrounds": ex(bg)}
    got = nerfkern.rasterize_to_pixels(*full, **kw)
    want = R.rasterize_to_pixels(*[a.double() for a in args], *full[4:], backgrounds=ex(bg).double())
    assert got[0].shape == batch_dims + (cams, height, width, channels) and got[1].shape[-1] == 1
    for a, b in zip(got, want):
        assert_close(a, b, torch.float32)
    gk = _vjp(nerfkern.rasterize_to_pixels, list(full), kw, torch.float32)
    gr = _vjp(R.rasterize_to_pixels, [a.double() if isinstance(a, torch.Tensor) and a.is_floating_point() else a
                                      for a in full], {"backgrounds": ex(bg).double()}, F64)
    for a, b in zip(gk, gr):
        assert (a.double() - b).abs().max().item() <= 1e-4 * max(b.abs().max().item(), 1.0)


def test_single_gaussian_closed_form():
    """One Gaussian, no early stop: alpha = o exp(-sigma) wherever >= 1/255, colour = alpha c +
    (1 - alpha) bg, gradients by hand at one pixel."""
    means2d = torch.tensor([[[5.3, 4.1]]], dtype=F64, requires_grad=True)
    conics = torch.tensor([[[0.5, 0.1, 0.3]]], dtype=F64, requires_grad=True)
    colors = torch.tensor([[[0.2, 0.9]]], dtype=F64, requires_grad=True)
    opac = torch.tensor([[0.7]], dtype=F64, requires_grad=True)
    bg = torch.tensor([[0.5, 0.25]], dtype=F64)
    offsets = torch.zeros(1, 1, 1, dtype=torch.int32)
    flat = torch.zeros(1, dtype=torch.int32)
    rgb, alpha = nerfkern.rasterize_to_pixels(means2d, conics, colors, opac, 12, 9, 16, offsets, flat,
                                              backgrounds=bg)
    ys, xs = torch.meshgrid(torch.arange(9, dtype=F64) + 0.5, torch.arange(12, dtype=F64) + 0.5, indexing="ij")
    dx, dy = 5.3 - xs, 4.1 - ys
    a = 0.7 * torch.exp(-(0.5 * (0.5 * dx**2 + 0.3 * dy**2) + 0.1 * dx * dy))
    a = torch.where(a >= 1 / 255, a, torch.zeros_like(a))
    assert_close(alpha[0, ..., 0], a, F64)
    assert_close(rgb[0], a[..., None] * torch.tensor([0.2, 0.9], dtype=F64) + (1 - a[..., None]) * bg[0], F64)
    # d rgb[y=3, x=6, channel 1] / d(...): alpha (c - bg), with dalpha/dmean = -alpha dsigma/dmean
    rgb[0, 3, 6, 1].backward()
    dx, dy, al = 5.3 - 6.5, 4.1 - 3.5, a[3, 6].item()
    k = 0.9 - 0.25
    assert_close(colors.grad[0, 0], torch.tensor([0.0, al], dtype=F64), F64)
    assert_close(opac.grad[0], torch.tensor([al / 0.7 * k], dtype=F64), F64)
    dsig = torch.tensor([0.5 * dx + 0.1 * dy, 0.1 * dx + 0.3 * dy], dtype=F64)
    assert_close(means2d.grad[0, 0], -al * k * dsig, F64)
    assert_close(conics.grad[0, 0], -al * k * torch.tensor([0.5 * dx * dx, dx * dy, 0.5 * dy * dy], dtype=F64), F64)


def test_invisible_gaussians_contribute_nothing():
    """A Gaussian whose radius is 0, or that lies wholly outside the image, gets no intersection,
    leaves the image as without it, and gets zero gradient."""
    sc = _random_scene(1, 30, 20, 20, seed=8)
    sc["radii"][0, 3] = 0
    sc["means2d"][0, 7] = torch.tensor([-60.0, 10.0], dtype=F64)
    sc["radii"][0, 7] = 5
    args = _raster_args(sc, 20, 20, 8, 1)
    assert not ((args[8] == 3) | (args[8] == 7)).any()
    xs = [a.detach().clone().requires_grad_() for a in args[:4]]
    out = nerfkern.rasterize_to_pixels(*xs, *args[4:])
    (out[0].sum() + out[1].sum()).backward()
    for x in xs:
        assert (x.grad[0, 3] == 0).all() and (x.grad[0, 7] == 0).all()
    keep = torch.tensor([i not in (3, 7) for i in range(30)])
    sub = {k: v[:, keep] for k, v in sc.items()}
    ref = nerfkern.rasterize_to_pixels(*_raster_args(sub, 20, 20, 8, 1))
    assert torch.equal(out[0].detach(), ref[0]) and torch.equal(out[1].detach(), ref[1])


def test_opacity_zero_and_one():
    """Opacity 0 contributes nothing; opacity 1 at its centre is capped at alpha = 0.999, where no
    gradient flows to the opacity and the conic; a second Gaussian behind then stops the walk."""
    means2d = torch.tensor([[[2.5, 2.5], [2.5, 2.5], [2.5, 2.5]]], dtype=F64)
    conics = torch.tensor([[[1.0, 0.0, 1.0]] * 3], dtype=F64)
    colors = torch.tensor([[[1.0], [0.5], [0.25]]], dtype=F64)
    opac = torch.tensor([[0.0, 1.0, 0.95]], dtype=F64, requires_grad=True)
    _, ids, flat = nerfkern.isect_tiles(means2d, torch.full((1, 3, 2), 3, dtype=torch.int32),
                                        torch.tensor([[1.0, 2.0, 3.0]], dtype=F64), 8, 1, 1)
    offsets = nerfkern.isect_offset_encode(ids, 1, 1, 1)
    rgb, alpha = nerfkern.rasterize_to_pixels(means2d, conics, colors, opac, 5, 5, 8, offsets, flat)
    assert alpha[0, 2, 2, 0].item() == pytest.approx(0.999, abs=1e-15)  # centre: capped, the third one stopped
    assert rgb[0, 2, 2, 0].item() == pytest.approx(0.999 * 0.5, abs=1e-15)
    (g,) = torch.autograd.grad(rgb[0, 2, 2, 0], opac, retain_graph=True)
    assert g[0, 1].item() == 0.0 and g[0, 2].item() == 0.0  # capped; behind the stop
    (g,) = torch.autograd.grad(rgb[0, 0, 0, 0], opac)  # off-centre: not capped, both contribute
    assert g[0, 1].item() != 0.0 and g[0, 2].item() != 0.0
    want = R.rasterize_to_pixels(means2d, conics, colors, opac, 5, 5, 8, offsets, flat)
    assert_close(rgb, want[0], F64) and assert_close(alpha, want[1], F64)


def test_empty_scene_gives_the_background():
    offsets = torch.zeros(2, 3, 2, dtype=torch.int32)
    bg = torch.tensor([[0.1, 0.2, 0.3], [1.0, 0.0, 0.5]], requires_grad=True)
    z = torch.zeros(2, 0, 2)
    rgb, alpha = nerfkern.rasterize_to_pixels(z, torch.zeros(2, 0, 3), torch.zeros(2, 0, 3), torch.zeros(2, 0), 11,
                                              17, 6, offsets, torch.zeros(0, dtype=torch.int32), backgrounds=bg)
    assert torch.equal(rgb, bg[:, None, None, :].expand(2, 17, 11, 3)) and (alpha == 0).all()
    rgb.sum().backward()
    assert torch.equal(bg.grad, torch.full((2, 3), 17.0 * 11))


def test_thousands_of_gaussians_in_one_tile_stop_early():
    """4000 overlapping Gaussians in one tile: every pixel stops where T would fall to 1e-4
    (1 - alpha >= 1e-4 left), the kernel agrees with the twin, and gradients stay finite."""
    n = 4000
    g = torch.Generator().manual_seed(9)
    means2d = (torch.rand(1, n, 2, generator=g, dtype=F64) * 16).requires_grad_()
    conics = torch.tensor([0.05, 0.0, 0.05], dtype=F64).expand(1, n, 3).clone().requires_grad_()
    colors = torch.rand(1, n, 3, generator=g, dtype=F64, requires_grad=True)
    opac = torch.full((1, n), 0.3, dtype=F64, requires_grad=True)
    radii = torch.full((1, n, 2), 8, dtype=torch.int32)
    _, ids, flat = nerfkern.isect_tiles(means2d, radii, torch.rand(1, n, generator=g, dtype=F64), 16, 1, 1)
    assert ids.numel() == n
    offsets = nerfkern.isect_offset_encode(ids, 1, 1, 1)
    rgb, alpha = nerfkern.rasterize_to_pixels(means2d, conics, colors, opac, 16, 16, 16, offsets, flat)
    assert (alpha < 1 - 1e-4).all() and (alpha > 1 - 1e-4 / 0.7 - 1e-12).all()
    want = R.rasterize_to_pixels(means2d, conics, colors, opac, 16, 16, 16, offsets, flat)
    assert_close(rgb, want[0], F64) and assert_close(alpha, want[1], F64)
    xs = (means2d, conics, colors, opac)
    cot = torch.randn(rgb.shape, generator=g, dtype=F64)
    got = torch.autograd.grad(rgb, xs, cot, retain_graph=True)
    ref = torch.autograd.grad(want[0], xs, cot)
    for a, b in zip(got, ref):
        assert torch.isfinite(a).all()
        assert_close(a, b, F64)
    assert (got[2].abs().sum(-1) == 0).sum() > n // 2  # most are behind every pixel's stop


@pytest.mark.parametrize("channels", [1, 2, 4, 17])
def test_any_channel_count_and_depth_as_a_channel(channels):
    """Any channel count works; appending depth as a channel (gsplat's "RGB+D") renders the same
    RGB and the alpha-weighted depth."""
    sc = _random_scene(1, 80, 19, 13, channels=channels, seed=10)
    args = list(_raster_args(sc, 19, 13, 8, 1))
    rgb, alpha = nerfkern.rasterize_to_pixels(*args)
    assert rgb.shape == (1, 13, 19, channels)
    args[2] = torch.cat([sc["colors"], sc["depths"][..., None]], -1)
    rgbd, alpha2 = nerfkern.rasterize_to_pixels(*args)
    assert torch.equal(rgbd[..., :channels], rgb) and torch.equal(alpha2, alpha)
    assert_close(rgbd[..., channels:], R.rasterize_to_pixels(*args)[0][..., channels:], F64)


def test_absgrad():
    """absgrad=True sets means2d.absgrad: the sum over pixels of |dL/dmean| per axis, which bounds
    |means2d.grad| and equals it for a single pixel's loss."""
    sc = _random_scene(1, 40, 16, 16, seed=11)
    args = _raster_args(sc, 16, 16, 8, 1)
    m = args[0].clone().requires_grad_()
    rgb, _ = nerfkern.rasterize_to_pixels(m, *args[1:], absgrad=True)
    cot = torch.randn(rgb.shape, generator=torch.Generator().manual_seed(0), dtype=F64)
    rgb.backward(cot)
    assert m.absgrad.shape == m.shape and (m.absgrad >= m.grad.abs() - 1e-12).all()
    assert (m.absgrad > m.grad.abs() + 1e-9).any()
    m2 = args[0].clone().requires_grad_()
    rgb, _ = nerfkern.rasterize_to_pixels(m2, *args[1:], absgrad=True)
    rgb[0, 5, 5].sum().backward()
    assert_close(m2.absgrad, m2.grad.abs(), F64)
    m3 = args[0].clone().requires_grad_()
    nerfkern.rasterize_to_pixels(m3, *args[1:])[0].sum().backward()
    assert not hasattr(m3, "absgrad")


@settings(deadline=None, max_examples=15)
@given(images=st.integers(1, 2), n=st.integers(0, 30), tile_size=st.sampled_from([2, 5, 8]),
       channels=st.integers(1, 4), seed=st.integers(0, 2**16), bg=st.booleans(), dense=st.booleans())
def test_rasterize_matches_twin_property(images, n, tile_size, channels, seed, bg, dense):
    sc = _random_scene(images, n, 11, 9, channels=channels, seed=seed, max_radius=7.0)
    if dense:
        sc["opacities"] = sc["opacities"] * 0.2 + 0.8
    args = _raster_args(sc, 11, 9, tile_size, images)
    kw = {"backgrounds": torch.rand(images, channels, dtype=F64)} if bg else {}
    got = nerfkern.rasterize_to_pixels(*args, **kw)
    want = R.rasterize_to_pixels(*args, **kw)
    for a, b in zip(got, want):
        assert_close(a, b, F64)
    if n == 0:
        return
    gk, gr = _vjp(nerfkern.rasterize_to_pixels, args, kw, F64, seed), _vjp(R.rasterize_to_pixels, args, kw, F64, seed)
    for a, b in zip(gk, gr):
        assert_close(a, b, F64)


# ----------------------------------------------------------------------------- validation, bounds


def test_validation():
    sc = _random_scene(1, 5, 8, 8, seed=13)
    m, r, d = sc["means2d"], sc["radii"], sc["depths"]
    with pytest.raises(TypeError, match="means2d must be float32 or float64"):
        nerfkern.isect_tiles(m.half(), r, d, 8, 1, 1)
    with pytest.raises(TypeError, match="radii must be int32 or int64"):
        nerfkern.isect_tiles(m, r.float(), d, 8, 1, 1)
    with pytest.raises(ValueError, match="radii must have shape"):
        nerfkern.isect_tiles(m, r[..., :1], d, 8, 1, 1)
    with pytest.raises(ValueError, match="depths must have shape"):
        nerfkern.isect_tiles(m, r, d[:, :3], 8, 1, 1)
    with pytest.raises(ValueError, match="means2d must have shape"):
        nerfkern.isect_tiles(m[..., :1], r, d, 8, 1, 1)
    for bad in (0, -2):
        with pytest.raises(ValueError, match="tile_size"):
            nerfkern.isect_tiles(m, r, d, bad, 1, 1)
    with pytest.raises(TypeError, match="tile_size"):
        nerfkern.isect_tiles(m, r, d, 8.0, 1, 1)
    with pytest.raises(ValueError, match="tile_width"):
        nerfkern.isect_tiles(m, r, d, 8, 0, 1)
    with pytest.raises(ValueError, match="bits of the intersection id"):
        nerfkern.isect_tiles(m, r, d, 8, 1 << 15, 1 << 15)
    with pytest.raises(ValueError, match="required when packed"):
        nerfkern.isect_tiles(m[0], r[0], d[0], 8, 1, 1, packed=True)
    with pytest.raises(ValueError, match="image_ids must lie in"):
        nerfkern.isect_tiles(m[0], r[0], d[0], 8, 1, 1, packed=True, n_images=1, image_ids=torch.ones(5).long(),
                             gaussian_ids=torch.arange(5))
    with pytest.raises(TypeError, match="sort must be a bool"):
        nerfkern.isect_tiles(m, r, d, 8, 1, 1, sort=1)
    _, ids, flat = nerfkern.isect_tiles(m, r, d, 8, 1, 1)
    with pytest.raises(TypeError, match="isect_ids must have dtype torch.int64"):
        nerfkern.isect_offset_encode(ids.int(), 1, 1, 1)
    with pytest.raises(ValueError, match="isect_ids must be sorted"):
        nerfkern.isect_offset_encode(torch.tensor([3, 1]) << 32, 1, 1, 1)
    with pytest.raises(ValueError, match="n_images"):
        nerfkern.isect_offset_encode(ids, 0, 1, 1)
    offs = nerfkern.isect_offset_encode(ids, 1, 1, 1)
    c, col, o = sc["conics"], sc["colors"], sc["opacities"]
    ok = (m, c, col, o, 8, 8, 8, offs, flat)

    def bad(i, value, err, match, **kw):
        args = list(ok)
        args[i] = value
        with pytest.raises(err, match=match):
            nerfkern.rasterize_to_pixels(*args, **kw)

    bad(1, c[..., :2], ValueError, "conics must have shape")
    bad(2, col[:, :4], ValueError, "colors must have shape")
    bad(2, col[..., :0], ValueError, "at least one channel")
    bad(3, o[:, None], ValueError, "opacities must have shape")
    bad(3, o.float(), TypeError, "mixed dtypes")
    bad(4, 0, ValueError, "image_width")
    bad(5, 9, ValueError, "do not cover")
    bad(6, 0, ValueError, "tile_size")
    bad(7, offs.float(), TypeError, "isect_offsets must be int32 or int64")
    bad(7, offs[0], ValueError, "isect_offsets must have shape")
    bad(7, offs + 100, ValueError, "isect_offsets must lie in")
    bad(8, flat.float(), TypeError, "flatten_ids must be int32 or int64")
    bad(8, flat + 5, ValueError, "flatten_ids must lie in")
    bad(8, flat[:, None], ValueError, "flatten_ids must have shape")
    bad(0, m, ValueError, "backgrounds must have shape", backgrounds=torch.zeros(3, dtype=F64))
    bad(0, m, TypeError, "masks must have dtype torch.bool", masks=torch.ones(1, 1, 1))
    bad(0, m, ValueError, "masks must have the shape", masks=torch.ones(1, 2, 1, dtype=torch.bool))
    bad(0, m, TypeError, "packed must be a bool", packed=1)
    if offs.numel() > 1:
        bad(7, offs.flip(-1), ValueError, "non-decreasing")


def test_malformed_lists_stay_in_bounds():
    """With value checks off, offsets and flatten ids far out of range, decreasing offsets and
    unsorted ids give finite numbers and no out-of-bounds access (run with --warp-debug)."""
    sc = _random_scene(2, 20, 12, 10, seed=14)
    args = list(_raster_args(sc, 12, 10, 4, 2))
    n = args[8].numel()
    g = torch.Generator().manual_seed(0)
    previous = set_value_checks(False)
    try:
        for offsets, flat in ((torch.randint(-50, n + 50, args[7].shape, generator=g, dtype=torch.int32), args[8]),
                              (args[7], torch.randint(-100, 100, (n,), generator=g, dtype=torch.int32)),
                              (args[7].flip(-1), args[8]),
                              (torch.full(args[7].shape, 2**31 - 1, dtype=torch.int32), args[8][:0])):
            xs = [a.detach().clone().requires_grad_() for a in args[:4]]
            rgb, alpha = nerfkern.rasterize_to_pixels(*xs, *args[4:7], offsets, flat,
                                                      backgrounds=torch.rand(2, 3, dtype=F64))
            (rgb.sum() + alpha.sum()).backward()
            assert torch.isfinite(rgb).all() and all(torch.isfinite(x.grad).all() for x in xs)
            want = R.rasterize_to_pixels(*xs, *args[4:7], offsets, flat, backgrounds=torch.rand(2, 3, dtype=F64) * 0)
            assert want[1].shape == alpha.shape
        ids = torch.randint(-2**40, 2**40, (50,), generator=g)
        assert nerfkern.isect_offset_encode(ids, 2, 3, 2).shape == (2, 2, 3)
        nerfkern.isect_tiles(sc["means2d"][0], sc["radii"][0], sc["depths"][0], 4, 3, 3, packed=True, n_images=2,
                             image_ids=torch.full((20,), 7), gaussian_ids=torch.arange(20))
    finally:
        set_value_checks(previous)


def test_per_gaussian_backward_skips_ids_outside_the_gaussians():
    """The one-thread backward that sums into the Gaussians' rows, handed flatten ids that
    disagree with the packed boxes (ids past the last Gaussian on intersections that do
    cover pixels): those intersections are dropped, nothing is written out of bounds (run with
    --warp-debug), and every Gaussian none of whose intersections was renamed keeps its
    gradient bit for bit (the walk still carries the pixels' state)."""
    for channels in (3, 2):
        _per_gaussian_bad_ids(channels)


def _per_gaussian_bad_ids(channels):
    from types import SimpleNamespace

    sc = _random_scene(1, 30, 16, 12, channels=channels, seed=21, dtype=torch.float32)
    means2d, conics, colors, opac, w, h, ts, offsets, flat = _raster_args(sc, 16, 12, 4, 1)
    m = means2d.shape[-2]
    md, cd, cc = (t.reshape(m, -1).contiguous() for t in (means2d, conics, colors))
    od = opac.reshape(m).contiguous()
    offs, flat = offsets.reshape(-1).to(torch.int32).contiguous(), flat.to(torch.int32).contiguous()
    e0, no_masks = md.new_zeros(0), torch.zeros(0, dtype=torch.int32)
    rc, ra, ft, ends, data, boxes = S._raster_forward(md, cd, cc, od, e0, e0, no_masks, offs, flat, w, h, ts,
                                                      offsets.shape[-1], 1)
    bad = flat.clone()
    bad[::3] += m  # past the last Gaussian, up to 2 m
    grads = SimpleNamespace(render_colors=torch.rand_like(rc), render_alphas=torch.rand_like(ra))
    needs = SimpleNamespace(means2d=True, conics=True, colors=True, opacities=True, backgrounds=False,
                            absgrad_sink=False)
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        for ids in (flat, bad):
            saved = SimpleNamespace(means2d=md, conics=cd, colors=cc, opacities=od, backgrounds=e0, absgrad_sink=e0,
                                    masks=no_masks, isect_offsets=offs, flatten_ids=ids, final_ts=ft, ends=ends,
                                    isect_data=data, isect_boxes=boxes, image_width=w, image_height=h, tile_size=ts,
                                    tile_width=offsets.shape[-1], n_images=1)
            out = S._raster_backward(saved, grads, needs)
            assert out["means2d"].shape == (m, 2) and all(torch.isfinite(out[k]).all() for k in
                                                          ("means2d", "conics", "colors", "opacities"))
            if ids is flat:
                full = out
        kept = torch.ones(m, dtype=torch.bool)
        kept[flat[::3].long()] = False
        assert kept.any() and all(torch.equal(out[k][kept], full[k][kept])
                                  for k in ("means2d", "conics", "colors", "opacities"))
        assert not torch.equal(out["conics"], full["conics"])
    finally:
        torch.set_num_threads(old)


def test_docstring_examples_run():
    import doctest

    result = doctest.testmod(S, extraglobs={"torch": torch, "math": math, **{k: getattr(S, k) for k in S.__all__}})
    assert result.failed == 0 and result.attempted >= 3


def test_indefinite_conics_and_opacities_above_one():
    """gsplat's rules hold off the usual domain too: pixels where an indefinite conic gives
    sigma < 0 are skipped, and opacities above 1 keep Gaussians out to sigma = ln(255 o) (the
    kernel's shortcut past sigma = 5.6 only applies to o <= 1); the oracle, the twin and the
    kernel agree, gradients too."""
    means2d = torch.tensor([[[6.2, 5.1], [9.3, 8.7], [3.0, 10.5]]], dtype=F64)
    conics = torch.tensor([[[0.3, 0.5, 0.2], [0.6, 0.0, 0.6], [0.2, -0.05, 0.3]]], dtype=F64)
    colors = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]]], dtype=F64)
    opac = torch.tensor([[0.8, 1.8, 0.9]], dtype=F64)
    offsets = torch.zeros(1, 1, 1, dtype=torch.int32)
    flat = torch.tensor([0, 1, 2], dtype=torch.int32)
    args = (means2d, conics, colors, opac, 14, 13, 16, offsets, flat)
    want = _oracle(*args)
    got = nerfkern.rasterize_to_pixels(*args)
    for a, b in zip(got, want):
        assert_close(a, b, F64)
    for a, b in zip(R.rasterize_to_pixels(*args), want):
        assert_close(a, b, F64)
    ys, xs = torch.meshgrid(torch.arange(13, dtype=F64) + 0.5, torch.arange(14, dtype=F64) + 0.5, indexing="ij")
    dx, dy = 6.2 - xs, 5.1 - ys
    neg = (0.5 * (0.3 * dx**2 + 0.2 * dy**2) + 0.5 * dx * dy) < 0
    assert neg.any()
    dx, dy = 9.3 - xs, 8.7 - ys
    sig = 0.3 * (dx**2 + dy**2)
    ring = (sig > 5.6) & (1.8 * torch.exp(-sig) >= 1 / 255)
    assert ring.any() and (got[0][0, ..., 1][ring] > 0).all()
    cot = torch.randn(got[0].shape, generator=torch.Generator().manual_seed(1), dtype=F64)
    xs_k = [a.clone().requires_grad_() for a in args[:4]]
    xs_r = [a.clone().requires_grad_() for a in args[:4]]
    gk = torch.autograd.grad(nerfkern.rasterize_to_pixels(*xs_k, *args[4:])[0], xs_k, cot)
    gr = torch.autograd.grad(R.rasterize_to_pixels(*xs_r, *args[4:])[0], xs_r, cot)
    for a, b in zip(gk, gr):
        assert_close(a, b, F64)


def test_chunked_launches_are_bitwise_identical(monkeypatch):
    """Every kernel split into chunks over threads (tile rays from ray_offset > 0) gives the
    one-thread results bit for bit, gradients included."""
    import nerfkern._launch as launch

    sc = _random_scene(2, 150, 30, 20, seed=15, dtype=torch.float32)
    bg = torch.rand(2, 3)

    def run():
        tiles, ids, flat = nerfkern.isect_tiles(sc["means2d"], sc["radii"], sc["depths"], 8, 4, 3)
        offsets = nerfkern.isect_offset_encode(ids, 2, 4, 3)
        xs = [sc[k].clone().requires_grad_() for k in ("means2d", "conics", "colors", "opacities")]
        rgb, alpha = nerfkern.rasterize_to_pixels(*xs, 30, 20, 8, offsets, flat, backgrounds=bg, absgrad=True)
        (rgb.square().sum() + alpha.sum()).backward()
        return [tiles, ids, flat, offsets, rgb, alpha] + [x.grad for x in xs] + [xs[0].absgrad]

    old = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = run()
        torch.set_num_threads(2)
        monkeypatch.setattr(launch, "MIN_SAMPLES_PER_CHUNK", 1)
        two = run()
    finally:
        torch.set_num_threads(old)
    for a, b in zip(one, two):
        assert torch.equal(a, b)


# ----------------------------------------------------------------------------- pixel boxes


def _pack(means2d, conics, colors, opacities, width, height, flat=None):
    """The forward's per-intersection copy and pixel boxes for one tile covering the image,
    listing every Gaussian once (or ``flat``)."""
    m = opacities.shape[0]
    flat = torch.arange(m, dtype=torch.int32) if flat is None else flat
    tile = max(width, height)
    out = S._raster_op(means2d.contiguous(), conics.contiguous(), colors.contiguous(), opacities.contiguous(),
                       means2d.new_zeros(0), means2d.new_zeros(0), torch.zeros(0, dtype=torch.int32),
                       torch.zeros(1, dtype=torch.int32), flat, width, height, tile, 1, 1)
    return out[4], out[5]


def _visible(means2d, conics, opacities, width, height):
    """``[M, H, W]``: where gsplat's rules give ``alpha >= 1/255`` (in the inputs' dtype, the
    kernels' arithmetic)."""
    dt = means2d.dtype
    ys, xs = torch.meshgrid(torch.arange(height, dtype=dt) + 0.5, torch.arange(width, dtype=dt) + 0.5,
                            indexing="ij")
    dx = means2d[:, 0, None, None] - xs
    dy = means2d[:, 1, None, None] - ys
    a, b, c = (conics[:, k, None, None] for k in range(3))
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    alpha = torch.clamp_max(opacities[:, None, None] * torch.exp(-sigma), 0.999)
    return (sigma >= 0) & (alpha >= 1.0 / 255.0), sigma


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_pixel_boxes_hold_every_visible_pixel_and_little_more(dtype):
    """The forward's pixel box of a Gaussian holds every pixel where it has alpha >= 1/255
    (so culling by it changes nothing), its skip threshold lies above every visible sigma,
    and, for well-conditioned conics, the box is the ellipse sigma = ln(255 o)'s bounding box
    widened by at most 1% + 1 pixel per side."""
    g = torch.Generator().manual_seed(21)
    m, w, h = 400, 40, 36
    means2d = (torch.rand(m, 2, generator=g, dtype=F64) * 1.4 - 0.2) * torch.tensor([w, h])
    L = torch.randn(m, 2, 2, generator=g, dtype=F64) * torch.exp(torch.randn(m, 1, 1, generator=g, dtype=F64))
    cov = L @ L.transpose(-1, -2) + torch.eye(2, dtype=F64) * 0.3
    inv = torch.linalg.inv(cov)
    conics = torch.stack([inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 1]], -1)
    opac = torch.exp(torch.empty(m, dtype=F64).uniform_(math.log(1 / 300), math.log(3.0), generator=g))
    opac[:20] = 1.0 / 255.0 * (1 + torch.linspace(-1e-3, 1e-3, 20, dtype=F64))  # at the threshold itself
    colors = torch.rand(m, 3, generator=g, dtype=F64)
    means2d, conics, opac, colors = (t.to(dtype) for t in (means2d, conics, opac, colors))
    data, boxes = _pack(means2d, conics, colors, opac, w, h)
    assert torch.equal(data[:, :6], torch.cat([means2d, conics, opac[:, None]], 1))
    assert torch.equal(data[:, 7:], colors)
    vis, sigma = _visible(means2d, conics, opac, w, h)
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    bx = boxes.long()[:, :, None, None]
    inside = (xs >= bx[:, 0]) & (xs < bx[:, 1]) & (ys >= bx[:, 2]) & (ys < bx[:, 3])
    assert vis.any(dim=(1, 2)).sum() > m // 3
    assert not (vis & ~inside).any()
    skip = data[:, 6, None, None]
    assert not (vis & (sigma > skip)).any()
    faint = opac < 1.0 / 255.0
    assert faint.any() and (boxes[faint, 1] == boxes[faint, 0]).all()  # never visible: empty boxes
    c64, o64, m64 = conics.double(), opac.double(), means2d.double()
    det = c64[:, 0] * c64[:, 2] - c64[:, 1] ** 2
    lim = 2 * torch.log(255 * o64).clamp_min(0) / det
    ex, ey = (lim * c64[:, 2]).sqrt(), (lim * c64[:, 0]).sqrt()
    want = torch.stack([torch.ceil(m64[:, 0] - ex - 0.5), torch.floor(m64[:, 0] + ex - 0.5) + 1,
                        torch.ceil(m64[:, 1] - ey - 0.5), torch.floor(m64[:, 1] + ey - 0.5) + 1], 1)
    want = torch.minimum(torch.maximum(want, torch.zeros(1, dtype=F64)), torch.tensor([w, w, h, h], dtype=F64))
    ok = o64 >= 1.0 / 255.0
    slack = torch.stack([-(0.01 * ex + 1), 0.01 * ex + 1, -(0.01 * ey + 1), 0.01 * ey + 1], 1)
    lo, hi = torch.minimum(want, want + slack), torch.maximum(want, want + slack)
    b = boxes.double()
    assert ((b >= lo - 1e-9) & (b <= hi + 1e-9))[ok].all()


def test_pixel_boxes_fall_back_to_the_image():
    """Indefinite, degenerate and badly conditioned conics, non-finite means and opacities
    above any bound get the whole image (nothing is culled); an opacity below 1/255 and a
    flatten id out of range get an empty box (never visible; an id out of range is also
    zeros in the copy)."""
    means2d = torch.tensor([[5.0, 5.0], [5.0, 5.0], [5.0, 5.0], [5.0, 5.0], [math.nan, 5.0], [5.0, math.inf],
                            [5.0, 5.0], [5.0, 5.0], [5.0, 5.0]], dtype=F64)
    conics = torch.tensor([[0.3, 0.5, 0.2], [-1.0, 0.0, 1.0], [1.0, 1.0, 1.0], [1.0, 0.99995, 1.0],
                           [1.0, 0.0, 1.0], [1.0, 0.0, 1.0], [1.0, 0.0, 1.0], [1.0, 0.0, 1.0], [1.0, 0.0, 1.0]],
                          dtype=F64)
    opac = torch.tensor([0.5, 0.5, 0.5, 0.5, 0.5, 0.5, math.inf, 0.99 / 255, 0.5], dtype=F64)
    colors = torch.ones(9, 2, dtype=F64)
    full = [0, 12, 0, 10]
    _, boxes = _pack(means2d, conics, colors, opac, 12, 10)
    assert boxes[:7].tolist() == [full] * 7
    assert boxes[7, 1] == boxes[7, 0] and boxes[7, 3] == boxes[7, 2]
    b8 = boxes[8].tolist()
    assert 0 < b8[0] < 5 < b8[1] < 12 and 0 < b8[2] < 5 < b8[3] < 10
    previous = set_value_checks(False)
    try:
        data, boxes = _pack(means2d, conics, colors, opac, 12, 10,
                            flat=torch.tensor([8, -1, 9, 8], dtype=torch.int32))
    finally:
        set_value_checks(previous)
    assert boxes[1].tolist() == [0, 0, 0, 0] and boxes[2].tolist() == [0, 0, 0, 0]
    assert (data[1:3] == 0).all() and torch.equal(boxes[0], boxes[3]) and torch.equal(data[0], data[3])
    assert data[0, 6].item() == pytest.approx(math.log(255 * 0.5) + 1e-3, rel=1e-12)


def test_culled_walk_matches_the_oracle_on_long_opaque_lists():
    """Many overlapping Gaussians of all sizes (boxes from one pixel to beyond the tile), most
    pixels stopping early and tiles whose every pixel stops (the walk ends there): the kernels
    equal the definitional loop, float64, gradients the twin's."""
    sc = _random_scene(1, 250, 24, 20, channels=2, seed=22, max_radius=12.0)
    sc["opacities"] = sc["opacities"] * 0.6 + 0.4
    sc["conics"][0, :40] = sc["conics"][0, :40] * 30.0  # small ones
    args = _raster_args(sc, 24, 20, 8, 1)
    bg = torch.rand(1, 2, dtype=F64)
    want = _oracle(*args, backgrounds=bg)
    got = nerfkern.rasterize_to_pixels(*args, backgrounds=bg)
    for a, b in zip(got, want):
        assert_close(a, b, F64)
    assert (want[1] > 0.9998).float().mean() > 0.2  # many pixels stop early
    cot = torch.randn(got[0].shape, generator=torch.Generator().manual_seed(2), dtype=F64)
    cota = torch.randn(got[1].shape, generator=torch.Generator().manual_seed(3), dtype=F64)
    xs_k = [a.clone().requires_grad_() for a in args[:4]]
    xs_r = [a.clone().requires_grad_() for a in args[:4]]
    bk, br = bg.clone().requires_grad_(), bg.clone().requires_grad_()
    outk = nerfkern.rasterize_to_pixels(*xs_k, *args[4:], backgrounds=bk)
    outr = R.rasterize_to_pixels(*xs_r, *args[4:], backgrounds=br)
    gk = torch.autograd.grad((outk[0] * cot).sum() + (outk[1] * cota).sum(), xs_k + [bk])
    gr = torch.autograd.grad((outr[0] * cot).sum() + (outr[1] * cota).sum(), xs_r + [br])
    for a, b in zip(gk, gr):
        assert_close(a, b, F64)


# ----------------------------------------------------------------------------- float32 threshold decisions

def _one_pixel_images(opacities, dists, conic=50.0, lead=None):
    """Images of one pixel (tile 1), one Gaussian each at distance ``dist`` right of the pixel
    centre (conic ``(A, 0, A)``, sigma = A dist^2 / 2), optionally behind a centred Gaussian of
    opacity ``lead`` (then two per image, the lead in front); float32 inputs, colours and
    backgrounds random."""
    n_img = len(opacities)
    k = 1 if lead is None else 2
    g = torch.Generator().manual_seed(31)
    means = torch.full((n_img, k, 2), 0.5, dtype=F64)
    means[:, -1, 0] += dists
    ops = opacities.reshape(n_img, 1) if lead is None else torch.stack([lead, opacities], -1)
    sc = dict(means2d=means.float(), conics=torch.tensor([conic, 0.0, conic]).expand(n_img, k, 3).float(),
              colors=torch.rand(n_img, k, 3, generator=g, dtype=F64).float(), opacities=ops.float(),
              radii=torch.ones(n_img, k, 2, dtype=torch.int32),
              depths=torch.arange(1, k + 1, dtype=torch.float32).expand(n_img, k).contiguous())
    args = list(_raster_args(sc, 1, 1, 1, n_img))
    bg = torch.rand(n_img, 3, generator=g, dtype=F64).float()
    got = nerfkern.rasterize_to_pixels(*args, backgrounds=bg)
    want = R.rasterize_to_pixels(*[a.double() if isinstance(a, torch.Tensor) and a.is_floating_point() else a
                                   for a in args], backgrounds=bg.double())
    return sc, bg.double(), got, want


def _flips(got, want):
    """Pixels (images) whose colour or alpha is outside the float32 tolerance of the twin's."""
    tol = 4e-6 * (want[0].abs() + 1.0)
    return (((got[0].double() - want[0]).abs() > tol).any(-1) | ((got[1].double() - want[1]).abs() > 8e-6)[..., 0]
            ).reshape(len(want[0]))


def test_float32_decisions_at_their_thresholds_flip_by_at_most_the_documented_amount():
    """float32 against the float64 twin where a decision sits within rounding of its threshold
    (2000 one-pixel images, the value swept across the threshold by +-3e-6 relative):
    a flip of the 1/255 skip changes the pixel by at most ``|c - background| / 255`` (alpha by
    1/255); of the stop test (``T (1 - alpha) <= 1e-4``), by at most ``T |c - background|`` with
    ``T`` the transmittance in front of that Gaussian (0.005-0.045 here); the 0.999 cap never moves the
    forward beyond the tolerance. Every other pixel is within the tolerance, and flips occur."""
    n = 2000
    delta = torch.linspace(-3e-6, 3e-6, n, dtype=F64)
    # the 1/255 skip: o exp(-sigma) = (1 + delta) / 255
    o = torch.rand(n, generator=torch.Generator().manual_seed(30), dtype=F64) * 0.5 + 0.45
    dist = torch.sqrt(2.0 * (torch.log(255.0 * o) - torch.log1p(delta)) / 50.0)
    sc, bg, got, want = _one_pixel_images(o, dist)
    flip = _flips(got, want)
    c = sc["colors"].double()[:, -1]
    bound = (c - bg).abs() / 255.0 * (1.0 + 1e-3) + 1e-6
    assert ((got[0].double() - want[0]).reshape(n, 3).abs() <= bound).all()
    assert ((got[1].double() - want[1]).abs() <= 1.0 / 255.0 * (1.0 + 1e-3) + 1e-6).all()
    assert flip.any() and (~flip).sum() > n // 2
    # the stop test: a centred lead of opacity 0.955-0.995 in front (T = 1 - lead), then
    # T (1 - alpha) = 1e-4 (1 + delta)
    lead = (torch.rand(n, generator=torch.Generator().manual_seed(32), dtype=F64) * 0.04 + 0.955).float().double()
    t_front = 1.0 - lead
    alpha2 = 1.0 - 1e-4 * (1.0 + delta) / t_front
    o2 = torch.full((n,), 0.9985, dtype=F64)
    dist = torch.sqrt(2.0 * torch.log(o2 / alpha2) / 50.0)
    sc, bg, got, want = _one_pixel_images(o2, dist, lead=lead)
    flip = _flips(got, want)
    c = sc["colors"].double()[:, -1]
    bound = t_front[:, None] * (1.0 + 1e-3) * (c - bg).abs() + 1e-6
    assert ((got[0].double() - want[0]).reshape(n, 3).abs() <= bound).all()
    assert flip.any() and (~flip).sum() > n // 2
    # the 0.999 cap: o exp(-sigma) = 0.999 (1 + delta): alpha is continuous there
    o3 = torch.full((n,), 0.9995, dtype=F64)
    dist = torch.sqrt(2.0 * (torch.log(o3 / 0.999) - torch.log1p(delta)) / 50.0)
    sc, bg, got, want = _one_pixel_images(o3, dist)
    assert not _flips(got, want).any()
