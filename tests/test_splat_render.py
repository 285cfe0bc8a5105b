"""The forward-only rendering paths: ``rasterize_to_pixels`` without a gradient to feed (the
per-Gaussian rows walked through the flatten ids, no backward state) against the op with
its backward, and the model's trusted render (``render_trusted``: no value checks, the
colours from one kernel) against ``rasterization``, bit for bit, on trained-like scenes
(opaque, crowded tiles where pixels stop) and on adversarial values; malformed lists stay in
bounds (run with --warp-debug)."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import nerfkern
from nerfkern import splat_projection as SP
from nerfkern import splat_raster as S
from nerfkern._checks import set_value_checks
from nerfkern.gsplat import rasterization
from nerfkern.gsplat.rendering import render_trusted
from nerfkern.nerf.splat import GaussianModel
from nerfkern.nerf.splat.model import camera_matrices

F64 = torch.float64


def _bits(t):
    """The tensor's bit patterns (NaN payloads included), for bitwise equality."""
    return t.contiguous().view({torch.float32: torch.int32, F64: torch.int64}.get(t.dtype, t.dtype))


def _same(a, b):
    assert a.shape == b.shape and a.dtype == b.dtype
    assert torch.equal(_bits(a), _bits(b))


def _scene(images, n, width, height, channels, seed, dtype, opaque=False, wild=False):
    """Projected Gaussians with SPD conics (radii 3 sigma); ``opaque``: opacities near 1 and
    large footprints (pixels stop, as on a trained view); ``wild``: some non-finite values,
    opacities <= 0 or > 1 and indefinite conics."""
    g = torch.Generator().manual_seed(seed)
    means2d = (torch.rand(images, n, 2, generator=g, dtype=F64) * 1.2 - 0.1) * torch.tensor([width, height])
    L = torch.randn(images, n, 2, 2, generator=g, dtype=F64) * (3.0 if opaque else 1.3)
    cov = L @ L.transpose(-1, -2) + torch.eye(2, dtype=F64) * 0.3
    inv = torch.linalg.inv(cov)
    conics = torch.stack([inv[..., 0, 0], inv[..., 0, 1], inv[..., 1, 1]], -1)
    radii = torch.stack([torch.ceil(3 * cov[..., 0, 0].sqrt()), torch.ceil(3 * cov[..., 1, 1].sqrt())], -1).int()
    depths = torch.rand(images, n, generator=g, dtype=F64) * 4 + 0.5
    colors = torch.rand(images, n, channels, generator=g, dtype=F64) * 1.4 - 0.2
    opacities = (0.9 + 0.1 * torch.rand(images, n, generator=g, dtype=F64) if opaque
                 else torch.rand(images, n, generator=g, dtype=F64))
    if wild:
        pick = lambda: torch.rand(images, n, generator=g) < 0.08  # noqa: E731
        opacities = torch.where(pick(), torch.tensor(-0.5, dtype=F64), opacities)
        opacities = torch.where(pick(), torch.tensor(1.7, dtype=F64), opacities)
        opacities = torch.where(pick(), torch.tensor(math.nan, dtype=F64), opacities)
        conics[..., 1] = torch.where(pick(), conics[..., 1] * 50, conics[..., 1])  # indefinite
        conics[..., 0] = torch.where(pick(), -conics[..., 0], conics[..., 0])
        means2d[..., 0] = torch.where(pick(), torch.tensor(math.inf, dtype=F64), means2d[..., 0])
        colors[..., 0] = torch.where(pick(), torch.tensor(math.nan, dtype=F64), colors[..., 0])
        colors[..., -1] = torch.where(pick(), torch.tensor(-math.inf, dtype=F64), colors[..., -1])
    cast = lambda t: t.to(dtype)  # noqa: E731
    return dict(means2d=cast(means2d), conics=cast(conics), colors=cast(colors), opacities=cast(opacities),
                radii=radii, depths=cast(depths))


def _lists(sc, width, height, tile_size, images):
    tw, th = math.ceil(width / tile_size), math.ceil(height / tile_size)
    _, ids, flat = nerfkern.isect_tiles(sc["means2d"], sc["radii"], sc["depths"], tile_size, tw, th)
    return nerfkern.isect_offset_encode(ids, images, tw, th).reshape(sc["means2d"].shape[:-2] + (th, tw)), flat


def _both(args, kw):
    """``rasterize_to_pixels`` without gradients (the forward-only op) and with them (the op
    that keeps the backward's state)."""
    with torch.no_grad():
        fast = S.rasterize_to_pixels(*args, **kw)
    xs = [a.detach().clone().requires_grad_() for a in args[:4]]
    slow = S.rasterize_to_pixels(*xs, *args[4:], **kw)
    return fast, tuple(t.detach() for t in slow)


# ----------------------------------------------------------------------------- rasterize_to_pixels


@pytest.mark.parametrize("dtype", [torch.float32, F64], ids=["f32", "f64"])
@pytest.mark.parametrize("kind", ["plain", "opaque", "wild"])
def test_forward_only_matches_the_op_with_backward(dtype, kind):
    """Bitwise the same colours and alphas, with backgrounds and masks, over images and
    channel counts, on crowded opaque tiles (pixels stop, tiles finish early) and on
    non-finite and out-of-range values."""
    for images, n, channels, tile_size, seed in ((1, 300, 3, 16, 1), (2, 120, 1, 8, 2), (1, 200, 4, 5, 3)):
        w, h = 37, 29
        sc = _scene(images, n, w, h, channels, seed, dtype, opaque=kind == "opaque", wild=kind == "wild")
        offsets, flat = _lists(sc, w, h, tile_size, images)
        g = torch.Generator().manual_seed(seed)
        bg = torch.rand(images, channels, generator=g, dtype=F64).to(dtype)
        masks = torch.rand(offsets.shape, generator=g) < 0.8
        args = (sc["means2d"], sc["conics"], sc["colors"], sc["opacities"], w, h, tile_size, offsets, flat)
        for kw in ({}, {"backgrounds": bg}, {"backgrounds": bg, "masks": masks}):
            fast, slow = _both(args, kw)
            for a, b in zip(fast, slow):
                _same(a, b)


@settings(max_examples=25, deadline=None)
@given(n=st.integers(0, 60), channels=st.integers(1, 5), tile_size=st.integers(1, 12), seed=st.integers(0, 10**6),
       opaque=st.booleans(), wild=st.booleans())
def test_forward_only_matches_the_op_with_backward_property(n, channels, tile_size, seed, opaque, wild):
    w, h = 23, 17
    sc = _scene(1, n, w, h, channels, seed, torch.float32, opaque=opaque, wild=wild)
    offsets, flat = _lists(sc, w, h, tile_size, 1)
    fast, slow = _both((sc["means2d"], sc["conics"], sc["colors"], sc["opacities"], w, h, tile_size, offsets, flat),
                       {"backgrounds": torch.rand(1, channels)})
    for a, b in zip(fast, slow):
        _same(a, b)


def test_forward_only_with_no_intersections_gives_the_background():
    sc = _scene(1, 5, 10, 9, 2, 0, F64)
    offsets = torch.zeros(1, 3, 3, dtype=torch.int32)
    with torch.no_grad():
        rgb, alpha = S.rasterize_to_pixels(sc["means2d"], sc["conics"], sc["colors"], sc["opacities"], 10, 9, 4,
                                           offsets, torch.zeros(0, dtype=torch.int32),
                                           backgrounds=torch.tensor([[0.25, 0.5]], dtype=F64))
    assert torch.equal(rgb, torch.tensor([0.25, 0.5], dtype=F64).expand(1, 9, 10, 2)) and not alpha.any()


def test_forward_only_malformed_lists_stay_in_bounds():
    """With value checks off, offsets and flatten ids far out of range and decreasing offsets:
    finite results, no out-of-bounds access, and the same bits as the op with its backward."""
    sc = _scene(2, 20, 12, 10, 3, 14, F64)
    offsets, flat = _lists(sc, 12, 10, 4, 2)
    n = flat.numel()
    g = torch.Generator().manual_seed(0)
    previous = set_value_checks(False)
    try:
        for offs, ids in ((torch.randint(-50, n + 50, offsets.shape, generator=g, dtype=torch.int32), flat),
                          (offsets, torch.randint(-100, 100, (n,), generator=g, dtype=torch.int32)),
                          (offsets.flip(-1), flat),
                          (torch.full(offsets.shape, 2**31 - 1, dtype=torch.int32), flat[:0])):
            args = (sc["means2d"], sc["conics"], sc["colors"], sc["opacities"], 12, 10, 4, offs, ids)
            fast, slow = _both(args, {"backgrounds": torch.rand(2, 3, dtype=F64)})
            assert torch.isfinite(fast[0]).all()
            for a, b in zip(fast, slow):
                _same(a, b)
    finally:
        set_value_checks(previous)


# ----------------------------------------------------------------------------- the model's render


def _gaussians(n, sh_degree, seed, opaque=False):
    """Gaussians in the box [-1, 1]^3 with random spherical harmonics, scales and opacities."""
    torch.manual_seed(seed)
    m = GaussianModel.random_in_box(n, (-1, -1, -1, 1, 1, 1), sh_degree=sh_degree)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        p = m.params
        p["sh0"].copy_(torch.randn(p["sh0"].shape, generator=g))
        p["shN"].copy_(torch.randn(p["shN"].shape, generator=g) * 0.3)
        p["opacities"].copy_(torch.randn(n, generator=g) * 2 + (3.0 if opaque else 0.0))
        p["scales"].copy_(torch.log(torch.rand(n, 3, generator=g) * (0.2 if opaque else 0.08) + 0.005))
        p["quats"].copy_(torch.randn(n, 4, generator=g))
    return m


def _cameras(width, height):
    """Cameras on a circle of radius 3 around the origin, looking at it (OpenGL poses)."""
    out = []
    for k, elev in ((0, 0.3), (1, -0.5), (2, 1.1)):
        a = 2 * math.pi * k / 3
        eye = torch.tensor([3 * math.cos(a) * math.cos(elev), 3 * math.sin(a) * math.cos(elev), 3 * math.sin(elev)])
        fwd = -eye / eye.norm()
        right = torch.linalg.cross(fwd, torch.tensor([0.0, 0.0, 1.0]))
        right = right / right.norm()
        up = torch.linalg.cross(right, fwd)
        c2w = torch.eye(4)
        c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, up, -fwd, eye
        out.append(camera_matrices(c2w, 0.9 * width, width, height))
    return out


@pytest.mark.parametrize("sh_degree, active, opaque", [(3, 3, True), (3, 1, False), (0, 0, False), (4, 4, True)])
def test_render_trusted_matches_rasterization(sh_degree, active, opaque):
    """Images, alphas and every meta entry bit for bit those of ``rasterization`` with the
    model's arguments (RGB and RGB+ED, active degree below the model's included)."""
    m = _gaussians(2500 if opaque else 600, sh_degree, seed=sh_degree + 7 * active, opaque=opaque)
    p = m.params
    args = (p["means"].detach(), p["quats"].detach(), torch.exp(p["scales"].detach()),
            torch.sigmoid(p["opacities"].detach()))
    colors = torch.cat([p["sh0"], p["shN"]], dim=1).detach()
    for viewmat, K in _cameras(45, 38):
        for mode in ("RGB", "RGB+ED"):
            with torch.no_grad():
                img, alpha, meta = render_trusted(*args, p["sh0"].detach(), p["shN"].detach(), viewmat, K, 45, 38,
                                                  sh_degree=active, tile_size=16, render_mode=mode)
            want = rasterization(*args, colors, viewmat[None], K[None], 45, 38, sh_degree=active, packed=False,
                                 tile_size=16, render_mode=mode)
            _same(img, want[0])
            _same(alpha, want[1])
            assert meta.keys() == want[2].keys()
            for key, v in want[2].items():
                if torch.is_tensor(v):
                    _same(meta[key], v)
                else:
                    assert meta[key] == v, key
            if opaque:
                assert (alpha > 0.999).any()  # pixels stopped: the stop and the early finish ran


def test_model_render_without_grad_matches_with_grad():
    """``GaussianModel.render`` under ``torch.no_grad`` (the trusted path) gives the training
    path's images, alphas and depths bit for bit."""
    m = _gaussians(1500, 3, seed=3, opaque=True)
    m.active_sh_degree = 2
    for viewmat, K in _cameras(40, 32)[:2]:
        for depth in (False, True):
            with torch.no_grad():
                fast = m.render(viewmat, K, 40, 32, depth=depth)
            slow = m.render(viewmat, K, 40, 32, depth=depth)
            for a, b in zip(fast[:3], slow[:3]):
                if b is None:
                    assert a is None
                else:
                    _same(a, b.detach())


def test_render_trusted_is_bitwise_the_same_split_over_threads(monkeypatch):
    import nerfkern._launch as launch

    m = _gaussians(800, 3, seed=5, opaque=True)
    p = {k: v.detach() for k, v in m.params.items()}
    viewmat, K = _cameras(33, 30)[0]

    def run():
        with torch.no_grad():
            img, alpha, _ = render_trusted(p["means"], p["quats"], torch.exp(p["scales"]),
                                           torch.sigmoid(p["opacities"]), p["sh0"], p["shN"], viewmat, K, 33, 30,
                                           sh_degree=3, tile_size=8, render_mode="RGB+ED")
        return img, alpha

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
        _same(a, b)


@pytest.mark.parametrize("dtype", [torch.float32, F64], ids=["f32", "f64"])
@pytest.mark.parametrize("degree", [0, 1, 2, 3, 4])
def test_sh_colors_trusted_matches_the_front(dtype, degree):
    """``clamp_min(spherical_harmonics(...) + 0.5, 0)`` with the directions, masks and
    concatenated coefficients the front forms, bit for bit (NaN and infinite coefficients,
    culled Gaussians, colours below 0 included), with the depth as a fourth channel."""
    g = torch.Generator().manual_seed(degree)
    n, k = 300, 25
    means = torch.randn(n, 3, generator=g, dtype=F64).to(dtype)
    campos = torch.tensor([0.3, -2.0, 1.5], dtype=dtype)
    sh0 = torch.randn(n, 1, 3, generator=g, dtype=F64).to(dtype) * 2
    shN = torch.randn(n, k - 1, 3, generator=g, dtype=F64).to(dtype)
    shN[5, 0, 1] = math.nan
    sh0[6, 0, 2] = math.inf
    sh0[7, 0, 0] = -math.inf
    sh0[8, 0, 1] = math.nan
    radii = torch.randint(0, 3, (n, 2), generator=g, dtype=torch.int32)
    radii[5:9] = 1
    depths = torch.rand(n, generator=g, dtype=F64).to(dtype)
    masks = (radii > 0).all(-1)
    sh = SP.spherical_harmonics(degree, means - campos, torch.cat([sh0, shN], 1), masks=masks)
    want = torch.clamp_min(sh + 0.5, 0.0)
    got = SP.sh_colors_trusted(degree, means, campos, sh0, shN, radii)
    _same(got, want)
    got4 = SP.sh_colors_trusted(degree, means, campos, sh0, shN[:, :(degree + 1) ** 2 - 1], radii, depths)
    _same(got4, torch.cat([want, depths[:, None]], -1))
    assert (want == 0).any() and torch.isnan(want).any()


def test_trusted_paths_reject_what_they_cannot_render():
    n = 4
    means, campos, radii = torch.zeros(n, 3), torch.ones(3), torch.ones(n, 2, dtype=torch.int32)
    with pytest.raises(ValueError, match="K >= 16"):
        SP.sh_colors_trusted(3, means, campos, torch.zeros(n, 1, 3), torch.zeros(n, 8, 3), radii)
    with pytest.raises(ValueError, match="sh_colors_trusted"):
        SP.sh_colors_trusted(0, means, campos, torch.zeros(n, 1, 3), torch.zeros(n, 0, 3), radii[:2])
    with pytest.raises(ValueError, match="degree"):
        SP.sh_colors_trusted(5, means, campos, torch.zeros(n, 1, 3), torch.zeros(n, 35, 3), radii)
    m = _gaussians(10, 1, seed=0)
    viewmat, K = _cameras(8, 8)[0]
    p = {k: v.detach() for k, v in m.params.items()}
    with pytest.raises(ValueError, match="render_trusted"):
        render_trusted(p["means"], p["quats"], p["scales"], p["opacities"], p["sh0"], p["shN"], viewmat, K, 8, 8,
                       sh_degree=1, render_mode="D")
    with torch.no_grad(), pytest.raises(ValueError, match="K >= 9"):
        m.render(viewmat, K, 8, 8, sh_degree=2)
