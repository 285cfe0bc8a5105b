"""The sampler protocol and its typed outputs (see :mod:`nerfkern.nerf.samplers`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Protocol, Tuple, runtime_checkable

import torch
from torch import Tensor

from ..rays import Rays, Samples

__all__ = ["Sampler", "SamplerOutput", "SampleStats"]


@dataclass(frozen=True)
class SampleStats:
    """Counts of one batch (shapes: reading them needs no host synchronisation).

    Attributes:
        rays: rays sampled.
        samples: samples of the final pass.
        marched: occupancy grid: samples the grid gave before the visibility test (the field's
            density was evaluated at each); None for the other samplers.
        proposal: proposal sampler: density evaluations of the proposal networks; else None.
    """

    rays: int
    samples: int
    marched: Optional[int] = None
    proposal: Optional[int] = None


@dataclass(frozen=True)
class SamplerOutput:
    """What a :class:`Sampler` returns.

    Attributes:
        samples: the final pass's :class:`~nerfkern.nerf.rays.Samples`.
        stats: the batch's :class:`SampleStats`.
        field_outputs: ``(rgb, sigma)`` at ``samples`` when the sampler computed them already
            (the hierarchical sampler reusing its coarse outputs); None: the model evaluates
            its field there.
        coarse: the hierarchical sampler's coarse :class:`~nerfkern.nerf.renderer.PassResult`
            (for the coarse loss term), when there is a fine pass after it.
        proposal_levels: the proposal sampler's levels ``((intervals, cdfs), ...,
            (final_intervals, None))`` on its update steps, for the interlevel loss; else empty.
    """

    samples: Samples
    stats: SampleStats
    field_outputs: Optional[Tuple[Tensor, Tensor]] = None
    coarse: Optional[object] = None
    proposal_levels: Tuple = ()


@runtime_checkable
class Sampler(Protocol):
    """The sampler protocol (:mod:`nerfkern.nerf.samplers`); ``skips_missed_rays``: the sampler
    places no samples on rays that miss the scene box (so evaluation need not drop them)."""

    skips_missed_rays: bool

    def sample(self, rays: Rays, field, renderer, *, perturb: bool = False,
               generator: Optional[torch.Generator] = None) -> SamplerOutput: ...

    def before_step(self, step: int, field) -> None: ...
