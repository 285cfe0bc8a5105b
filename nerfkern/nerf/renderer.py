"""The renderer: volume-rendering compositing of a field's outputs at a sampler's samples, and
nothing else.

:class:`VolumeRenderer` takes ``rgb`` and ``sigma`` at :class:`~nerfkern.nerf.rays.Samples`
and composites them front to back with the backend's ``volume_render`` (the optical depth of a
sample is ``sigma * sigma_scale * (t_end - t_start)``, see :mod:`nerfkern.nerf.rays`), onto
``background`` (white by default; None: black, no compositing). It returns a
:class:`PassResult`: per-ray colour, depth and opacity, per-sample weights, and the intervals.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import torch
from torch import Tensor, nn

from . import backend as B
from .rays import Samples

__all__ = ["RayOutputs", "PassResult", "VolumeRenderer"]


@dataclass(frozen=True)
class RayOutputs:
    """Per-ray outputs: ``rgb [R, 3]`` (composited on the background), ``depth [R]``
    (``sum_i w_i (t_start_i + t_end_i) / 2``, a z-depth not divided by the opacity) and
    ``acc [R]`` (opacity ``sum_i w_i``)."""

    rgb: Tensor
    depth: Tensor
    acc: Tensor


@dataclass(frozen=True)
class PassResult(RayOutputs):
    """One compositing pass: the per-ray outputs of :class:`RayOutputs`, the sample weights
    (``[R, n]`` batched, ``[N]`` packed) and the samples they belong to."""

    weights: Tensor
    samples: Samples

    @property
    def t_starts(self) -> Tensor:
        return self.samples.t_starts

    @property
    def t_ends(self) -> Tensor:
        return self.samples.t_ends


class VolumeRenderer(B.UsesOps, nn.Module):
    """Composites ``rgb`` / ``sigma`` at :class:`~nerfkern.nerf.rays.Samples` (module docstring).

    Args:
        background: ``[3]`` colour behind every ray (None: black, no compositing).
        backend: ``"warp"`` or ``"torch"`` (:func:`nerfkern.nerf.backend.set_backend`).
    """

    def __init__(self, background: Optional[Sequence[float]] = (1.0, 1.0, 1.0), backend: str = "warp") -> None:
        super().__init__()
        self.ops = B.ops(backend)
        if background is not None:
            bg = torch.as_tensor(background, dtype=torch.float32).reshape(-1)
            if bg.shape != (3,):
                raise ValueError(f"background must have 3 values, got {list(bg.shape)}")
            self.register_buffer("background", bg, persistent=False)
        else:
            self.background = None

    def forward(self, rgb: Tensor, sigma: Tensor, samples: Samples) -> PassResult:
        """Composite ``rgb`` (``[R, n, 3]`` / ``[N, 3]``) and ``sigma`` (``[R, n]`` / ``[N]``)."""
        bg = None if self.background is None else self.background.to(rgb.dtype)
        tau_scale = (sigma * samples.sigma_scale).contiguous()
        if samples.packed:
            out = self.ops.volume_render(samples.t_starts, samples.t_ends, tau_scale, rgb.contiguous(),
                                         ray_indices=samples.ray_indices, n_rays=samples.n_rays, background=bg)
        else:
            out = self.ops.volume_render(samples.t_starts, samples.t_ends, tau_scale, rgb.contiguous(), background=bg)
        return PassResult(rgb=out.colors, depth=out.depths[:, 0], acc=out.opacities[:, 0], weights=out.weights,
                          samples=samples)

    def background_like(self, n_rays: int, like: Tensor) -> Tensor:
        """The background colour of ``n_rays`` rays, ``[n_rays, 3]`` in ``like``'s dtype."""
        if self.background is None:
            return like.new_zeros((n_rays, 3))
        return self.background.to(like.dtype).expand(n_rays, 3)
