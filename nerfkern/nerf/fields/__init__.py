"""Radiance fields: what the samplers query and the renderer composites.

Two protocols, structural (``typing.Protocol``), so that any module with these methods plugs in:

* :class:`DensityField` - ``density(x [..., 3]) -> sigma [...] >= 0``: what an occupancy grid
  is refreshed from, what a visibility test or a proposal level evaluates.
* :class:`Field` - a :class:`DensityField` that also gives colour:
  ``field(x [..., 3], d [..., 3]) -> (rgb [..., 3], sigma [...])`` where the leading dims of
  ``d`` broadcast against ``x``'s, and ``field(x, d)[1] == field.density(x)``.

The fields here: :class:`NeRFMLP` (the article's MLP), :class:`NGPField` (Instant-NGP's hash
grid and spherical harmonics), :class:`DensityMLP` (a density-only MLP: the proposal
sampler's networks) and :class:`HashDensityField` (nerfacto's hash-grid proposal network). :func:`make_field` builds a :class:`Field` from its configuration.
"""

from __future__ import annotations

from typing import Optional, Protocol, Sequence, Tuple, runtime_checkable

from torch import Tensor, nn

from ..config import NeRFFieldConfig, NGPFieldConfig
from .density import DensityMLP
from .hash_density import HashDensityField
from .nerf_mlp import NeRFMLP
from .ngp import NGPField, trunc_exp

#: The contraction's inner region where a contracting field is given no box.
UNIT_BOX = (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)

__all__ = ["UNIT_BOX", "DensityField", "Field", "NeRFMLP", "NGPField", "DensityMLP", "HashDensityField", "trunc_exp", "make_field",
           "count_parameters"]


@runtime_checkable
class DensityField(Protocol):
    """Anything with ``density(x [..., 3]) -> sigma [...]``."""

    def density(self, x: Tensor) -> Tensor: ...


@runtime_checkable
class Field(DensityField, Protocol):
    """A :class:`DensityField` that is also called as ``field(x, d) -> (rgb, sigma)``."""

    def __call__(self, x: Tensor, d: Tensor) -> Tuple[Tensor, Tensor]: ...


def make_field(cfg, box: Optional[Sequence[float]], backend: str = "warp", n_images: Optional[int] = None) -> nn.Module:
    """The :class:`Field` of a field configuration (:class:`~nerfkern.nerf.config.NeRFFieldConfig`
    or :class:`~nerfkern.nerf.config.NGPFieldConfig`); ``box`` is the scene box, which the
    Instant-NGP field needs (its hash grid covers it); ``n_images`` the training images, which
    an appearance embedding needs (``appearance_dim > 0``: one row each)."""
    if isinstance(cfg, NGPFieldConfig):
        if box is None and cfg.contraction is not None:
            box = UNIT_BOX  # the contraction's inner region
        if box is None:
            raise ValueError("field 'ngp' needs a scene box: set aabb (6 numbers), or use a dataset whose "
                             "transforms JSON records one with aabb='auto'")
        return NGPField(box, n_levels=cfg.hash_levels, n_features_per_level=cfg.hash_features,
                        log2_hashmap_size=cfg.hash_log2_size, base_resolution=cfg.hash_base_resolution,
                        max_resolution=cfg.hash_max_resolution, width=cfg.width, sh_degree=cfg.sh_degree,
                        density_bias=cfg.density_bias, backend=backend, autocast_bf16=cfg.autocast_bf16,
                        contraction=cfg.contraction, appearance_dim=cfg.appearance_dim,
                        n_images=n_images if cfg.appearance_dim else None, appearance_eval=cfg.appearance_eval,
                        fused_mlp=cfg.fused_mlp, reuse_density_mlp=cfg.reuse_density_mlp)
    if isinstance(cfg, NeRFFieldConfig):
        return NeRFMLP(depth=cfg.depth, width=cfg.width, skips=cfg.skips, pos_freqs=cfg.pos_freqs,
                       dir_freqs=cfg.dir_freqs, color_width=cfg.color_width,
                       density_activation=cfg.density_activation, backend=backend, autocast_bf16=cfg.autocast_bf16)
    raise TypeError(f"cfg must be a NeRFFieldConfig or an NGPFieldConfig, got {type(cfg).__name__}")


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters (``requires_grad``) of a module."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
