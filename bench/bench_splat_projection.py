"""Benchmark cases for the Gaussian splatting projection against its twin.

* ``fully_fused_projection`` from quaternions and scales, 100k Gaussians (a cloud in front of
  one 256x256 pinhole camera; about four in five kept), ``calc_compensations=True``: forward
  alone, and forward+backward (random cotangents on means2d, depths, conics and
  compensations; gradients to means, quats, scales and viewmats).
* ``quat_scale_to_covar_preci`` (covariance and precision, 3x3), 100k Gaussians, forward+backward.

(The spherical-harmonics colours: :mod:`bench_splat_sh`.)

Bytes that must move (the bandwidth floor), projection forward: 10 floats in and 9 out (radii
as int32) per Gaussian; forward+backward also reads the inputs, conics, compensations and the
8 cotangents again and writes 10 gradients.
"""

from __future__ import annotations

import math

import torch

import nerfkern
import nerfkern.reference as reference

from .common import backward_of, compile_variants, compiled, no_grad

WIDTH = HEIGHT = 256


def scene(n: int, device: str = "cpu"):
    """``n`` Gaussians in front of one camera (float32), the camera's viewmat and K."""
    g = torch.Generator().manual_seed(5)
    means = torch.randn(n, 3, generator=g) * torch.tensor([1.5, 1.5, 1.0]) + torch.tensor([0.0, 0.0, 4.0])
    quats = torch.randn(n, 4, generator=g)
    scales = torch.exp(torch.empty(n, 3).uniform_(math.log(0.005), math.log(0.05), generator=g))
    vm = torch.eye(4)[None].clone()
    ks = torch.tensor([[[200.0, 0.0, 128.0], [0.0, 200.0, 128.0], [0.0, 0.0, 1.0]]])
    return [t.to(device) for t in (means, quats, scales, vm, ks)]


def cases(quick: bool = False, device: str = "cpu") -> list:
    """The projection cases (see the module docstring)."""
    n = 64 if quick else 100_000
    means, quats, scales, vm, ks = scene(n, device)
    leaves = [t.clone().requires_grad_() for t in (means, quats, scales, vm)]
    size = f"{n} Gaussians, 1 camera {WIDTH}x{HEIGHT}"

    def proj(fn):
        def f(m, q, s, v):
            r = fn(m, None, q, s, v, ks, WIDTH, HEIGHT, calc_compensations=True)
            return r[1], r[2], r[3], r[4]
        return f

    op, twin = proj(nerfkern.fully_fused_projection), proj(reference.fully_fused_projection)
    twin_c = compiled(twin)
    out = [
        {"name": "fully_fused_projection forward", "size": size,
         "fns": {"warp": no_grad(op, *leaves), "torch eager": no_grad(twin, *leaves),
                 **compile_variants(twin_c, lambda f: no_grad(f, *leaves), device)},
         "bytes": 4 * n * 19},
        {"name": "fully_fused_projection forward+backward", "size": size,
         "fns": {"warp": backward_of(op, leaves), "torch eager": backward_of(twin, leaves),
                 **compile_variants(twin_c, lambda f: backward_of(f, leaves), device)},
         "bytes": 4 * n * 56},
    ]

    def qsc(fn):
        return lambda q, s: fn(q, s)

    qs = [t.clone().requires_grad_() for t in (quats, scales)]
    qtwin_c = compiled(qsc(reference.quat_scale_to_covar_preci))
    out.append({"name": "quat_scale_to_covar_preci forward+backward", "size": f"{n} Gaussians",
                "fns": {"warp": backward_of(qsc(nerfkern.quat_scale_to_covar_preci), qs),
                        "torch eager": backward_of(qsc(reference.quat_scale_to_covar_preci), qs),
                        **compile_variants(qtwin_c, lambda f: backward_of(f, qs), device)},
                "bytes": 4 * n * (7 + 18) * 2})
    return out
