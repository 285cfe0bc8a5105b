"""Samplers: rays in; samples, the auxiliary passes and losses' inputs, and statistics out.

The :class:`Sampler` protocol:

* ``sample(rays, field, renderer, *, perturb, generator) -> SamplerOutput``: where along
  :class:`~nerfkern.nerf.rays.Rays` the final pass evaluates the field
  (:attr:`SamplerOutput.samples`), plus what the sampler computed on the way: the field's
  outputs there when it has them already (:attr:`SamplerOutput.field_outputs`), the
  hierarchical sampler's coarse pass (:attr:`SamplerOutput.coarse`), the proposal levels the
  interlevel loss needs (:attr:`SamplerOutput.proposal_levels`) and counts
  (:class:`SampleStats`). ``field`` is the model's (first) field, which a sampler may query;
  ``renderer`` composites a pass the sampler needs itself.
* ``before_step(step, field)``: training-time upkeep before step ``step`` (the occupancy
  grid's refresh, the proposal networks' update schedule); a no-op for the others.
* ``skips_missed_rays``: True when the sampler places no samples on rays that miss the scene
  box (evaluation then need not leave them out).

One file per sampler: :mod:`.hierarchical` (the article's coarse-to-fine sampling),
:mod:`.occgrid` (an occupancy grid over the scene box), :mod:`.proposal` (proposal density
networks). :func:`make_sampler` builds one from its configuration.
"""

from __future__ import annotations

from typing import Optional, Sequence

from torch import nn

from ..config import HierarchicalConfig, OccGridConfig, ProposalConfig
from .base import Sampler, SampleStats, SamplerOutput
from .hierarchical import HierarchicalSampler
from .occgrid import OccGridSampler
from .proposal import ProposalSampler

__all__ = ["Sampler", "SamplerOutput", "SampleStats", "make_sampler", "HierarchicalSampler", "OccGridSampler",
           "ProposalSampler"]


def make_sampler(cfg, *, near: float, box: Optional[Sequence[float]], backend: str = "warp",
                 contraction: Optional[str] = "inf") -> nn.Module:
    """The :class:`Sampler` of a sampler configuration. ``near`` is the dataset's near plane
    (the proposal sampler's ``"lindisp"`` needs it > 0); ``box`` the scene box (the occupancy
    grid covers it: required there); ``contraction`` that of the hash-grid proposal networks
    (the model passes its field's, when the field contracts)."""
    if isinstance(cfg, HierarchicalConfig):
        return HierarchicalSampler(cfg.n_coarse, cfg.n_fine, pdf_padding=cfg.pdf_padding,
                                   reuse_coarse=not cfg.fine_network, backend=backend)
    if isinstance(cfg, OccGridConfig):
        if box is None:
            raise ValueError("sampler 'occgrid' needs a scene box: set aabb (6 numbers), or use a dataset whose "
                             "transforms JSON records one with aabb='auto'")
        return OccGridSampler(box, resolution=cfg.resolution, levels=cfg.levels, step_size=cfg.step_size,
                              early_stop_eps=cfg.early_stop_eps, alpha_thre=cfg.alpha_thre, cone_angle=cfg.cone_angle,
                              update_every=cfg.update_every, warmup_steps=cfg.warmup_steps, occ_thre=cfg.occ_thre,
                              ema_decay=cfg.ema_decay, backend=backend)
    if isinstance(cfg, ProposalConfig):
        from ..fields import DensityMLP, HashDensityField

        if cfg.network == "hashgrid":  # nerfacto's: the i-th network's finest resolution 128 * 2^i
            nets = [HashDensityField(box, contraction=contraction, max_resolution=128 * 2**i, backend=backend) for i in range(len(cfg.samples))]
        else:
            nets = [DensityMLP(depth=cfg.depth, width=cfg.width, pos_freqs=cfg.pos_freqs, backend=backend)
                    for _ in cfg.samples]
        return ProposalSampler(nets, cfg.samples, cfg.nerf_samples, sampling_type=cfg.sampling_type, near=near,
                               update_target=cfg.update_target, update_steps=cfg.update_steps, backend=backend)
    raise TypeError(f"cfg must be a HierarchicalConfig, an OccGridConfig or a ProposalConfig, got {type(cfg).__name__}")
