"""Benchmark cases for Gaussian-splatting tile intersection and rasterization against their twins.

The scene: 100k projected Gaussians on a 256 x 256 image, tile 16, three colour channels;
means uniform over the image, covariances ``R diag(s^2) R^T`` with log-uniform ``s`` from 0.7 to
10 pixels (radii ``ceil(3 s_max)``: 3 to 30 pixels), opacities ``sigmoid(N(0, 1))``, depths
uniform, a background colour.

* ``isect_tiles`` + ``isect_offset_encode`` (sorted): the tile lists;
* ``rasterize_to_pixels`` forward, and forward+backward (fixed random cotangents on colours
  and alphas; gradients to means, conics, colours, opacities, backgrounds);
* the same two at the ``splat`` preset's size: 20k Gaussians on a 100 x 100 image (the built-in
  scene's), ``s`` from 0.5 to 4 pixels (radii 2 to 12), opacities ``sigmoid(N(1, 1))``;
* the ``splat`` preset's test-view render: ``GaussianModel.render`` without gradients (the
  trusted path) of 17,750 3D Gaussians with degree-3 spherical harmonics into a 100 x 100
  camera, against ``rasterization`` (the checked front with the model's arguments) and the same
  composition over the pure-torch twins (``rasterize_with(reference_ops(), ...)``).

``torch.compile`` of the twins is not timed: the intersection twin has data-dependent shapes
and the rasterization twin loops over groups of tiles in Python (one graph per group shape).
"""

from __future__ import annotations

import math

import torch

import nerfkern
import nerfkern.reference as reference

from .common import backward_of, no_grad


def scene(n: int, width: int, height: int, seed: int = 0, device: str = "cpu", s_range=(0.7, 10.0),
          opacity_mean: float = 0.0) -> dict:
    """Projected Gaussians as described in the module docstring (float32); ``s`` log-uniform in
    ``s_range`` pixels, opacities ``sigmoid(N(opacity_mean, 1))``."""
    g = torch.Generator().manual_seed(seed)
    means2d = torch.rand(1, n, 2, generator=g) * torch.tensor([float(width), float(height)])
    s = torch.exp(torch.empty(1, n, 2).uniform_(math.log(s_range[0]), math.log(s_range[1]), generator=g))
    th = torch.rand(1, n, generator=g) * math.pi
    c, si = torch.cos(th), torch.sin(th)
    rot = torch.stack([c, -si, si, c], -1).reshape(1, n, 2, 2)
    cov = rot @ torch.diag_embed(s * s) @ rot.transpose(-1, -2)
    inv = torch.linalg.inv(cov)
    conics = torch.stack([inv[..., 0, 0], inv[..., 0, 1], inv[..., 1, 1]], -1)
    radius = torch.ceil(3.0 * s.amax(-1))
    radii = torch.stack([radius, radius], -1).int()
    out = dict(means2d=means2d, conics=conics, radii=radii, depths=torch.rand(1, n, generator=g) * 10 + 0.1,
               colors=torch.rand(1, n, 3, generator=g),
               opacities=torch.sigmoid(torch.randn(1, n, generator=g) + opacity_mean),
               backgrounds=torch.rand(1, 3, generator=g))
    return {k: v.to(device) for k, v in out.items()}


def _lists(ops, sc, tile_size, tw, th):
    _, ids, flat = ops.isect_tiles(sc["means2d"], sc["radii"], sc["depths"], tile_size, tw, th)
    return ops.isect_offset_encode(ids, 1, tw, th), flat


def _raster_cases(sc, size: int, tile_size: int, label: str, suffix: str = "") -> list:
    tw = th = math.ceil(size / tile_size)
    offsets, flat = _lists(nerfkern, sc, tile_size, tw, th)
    label = f"{label}, {flat.numel()} isects"
    xs = [sc[k].clone().requires_grad_() for k in ("means2d", "conics", "colors", "opacities", "backgrounds")]

    def raster(ops):
        def run(m, c, col, o, bg):
            return ops.rasterize_to_pixels(m, c, col, o, size, size, tile_size, offsets, flat, backgrounds=bg)

        return run

    fwd = {"warp": no_grad(raster(nerfkern), *xs), "torch eager": no_grad(raster(reference), *xs)}
    fb = {"warp": backward_of(raster(nerfkern), xs), "torch eager": backward_of(raster(reference), xs)}
    return [{"name": f"rasterize_to_pixels forward{suffix}", "size": label, "fns": fwd},
            {"name": f"rasterize_to_pixels forward+backward{suffix}", "size": label, "fns": fb}]


def _render_case(quick: bool) -> dict:
    """The model's test-view render (module docstring); CPU only, as the preset."""
    from nerfkern.gsplat.rendering import rasterization, rasterize_with, reference_ops
    from nerfkern.nerf.splat import GaussianModel

    n, size = (300, 24) if quick else (17_750, 100)
    torch.manual_seed(0)
    m = GaussianModel.random_in_box(n, (-1, -1, -1, 1, 1, 1), sh_degree=3)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        m.params["shN"].copy_(torch.randn(m.params["shN"].shape, generator=g) * 0.2)
        m.params["opacities"].copy_(torch.randn(n, generator=g) + 1.0)
        m.params["scales"].copy_(torch.log(torch.rand(n, 3, generator=g) * 0.03 + 0.005))
    m.active_sh_degree = 3
    angle = 0.4
    c2w = torch.eye(4)
    c2w[:3, :3] = torch.tensor([[math.cos(angle), 0.0, math.sin(angle)], [0.0, 1.0, 0.0],
                                [-math.sin(angle), 0.0, math.cos(angle)]])
    c2w[:3, 3] = c2w[:3, 2] * 3.5  # 3.5 from the origin, looking at it (OpenGL: -z forward)
    from nerfkern.nerf.splat.model import camera_matrices

    viewmat, K = camera_matrices(c2w, 1.1 * size, size, size)
    p = {k: v.detach() for k, v in m.params.items()}

    def front(ops=None):
        args = (p["means"], p["quats"], torch.exp(p["scales"]), torch.sigmoid(p["opacities"]),
                torch.cat([p["sh0"], p["shN"]], 1), viewmat[None], K[None], size, size)
        kw = dict(sh_degree=3, packed=False, tile_size=16)
        return rasterization(*args, **kw) if ops is None else rasterize_with(ops, *args, **kw)

    fns = {"warp": no_grad(m.render, viewmat, K, size, size), "warp, checked front": no_grad(front),
           "torch eager": no_grad(front, reference_ops())}
    return {"name": "GaussianModel.render test view (no grad)", "size": f"{n} Gaussians, SH degree 3, {size}x{size}",
            "fns": fns}


def cases(quick: bool = False, device: str = "cpu") -> list:
    """The splatting cases (see the module docstring)."""
    n, size, tile_size = (300, 32, 16) if quick else (100_000, 256, 16)
    tw = th = math.ceil(size / tile_size)
    sc = scene(n, size, size, device=device)
    _, flat = _lists(nerfkern, sc, tile_size, tw, th)
    label = f"{n} Gaussians, {size}x{size}, tile {tile_size}"
    isect = {"warp": no_grad(_lists, nerfkern, sc, tile_size, tw, th),
             "torch eager": no_grad(_lists, reference, sc, tile_size, tw, th)}
    out = [{"name": "isect_tiles + isect_offset_encode", "size": f"{label}, {flat.numel()} isects", "fns": isect}]
    out += _raster_cases(sc, size, tile_size, label)
    n_p, size_p = (200, 24) if quick else (20_000, 100)
    sc_p = scene(n_p, size_p, size_p, seed=1, device=device, s_range=(0.5, 4.0), opacity_mean=1.0)
    out += _raster_cases(sc_p, size_p, 16, f"{n_p} Gaussians, {size_p}x{size_p}, tile 16", " (preset size)")
    if device == "cpu":
        out.append(_render_case(quick))
    if not quick:  # the targets hold at the real size only
        for case in out:
            case["targets"] = {"time vs torch eager": 0.1}
    return out
