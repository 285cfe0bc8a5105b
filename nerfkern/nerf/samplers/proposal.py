"""The proposal sampler (Mip-NeRF 360 / nerfstudio's nerfacto): small density networks
propose where the radiance field is evaluated.

:class:`ProposalSampler` holds one :class:`~nerfkern.nerf.fields.DensityMLP` per proposal
level and a :class:`~nerfkern.PropNetEstimator` (or its reference twin on the torch backend).
:meth:`ProposalSampler.sample` runs :meth:`PropNetEstimator.sampling
<nerfkern.PropNetEstimator.sampling>`: from the uniform CDF on ``s in [0, 1]``, level ``i``
importance-samples ``samples[i]`` intervals of ``s``, maps them to the ray's ``t`` (z-depth,
:meth:`ProposalSampler.s_to_t`: ``"uniform"``: ``t = near + s (far - near)``; ``"lindisp"``:
linear in ``1/t``; ``"piecewise"``: nerfstudio's uniform-then-disparity spacing, linear in
:func:`piecewise_spacing` ``(t)``: uniform in ``t`` up to ``t = 1``, then linear in ``1/t``)
between the ray's own ``near`` and ``far`` (``far = inf`` allowed for ``"lindisp"`` and
``"piecewise"``: rays to infinity), evaluates network ``i``'s
density at the midpoints and takes the CDF ``1 - [T, 0]`` of the transmittance ``T`` of the
optical depths ``sigma |d| (t_end - t_start)`` (the estimator runs in ``s``: it is given
``sigma |d| dt / ds``); the last CDF is importance-sampled for the ``num_samples`` intervals of
the radiance field's pass (contiguous: ``edges [R, num_samples + 1]``), at whose midpoints the
model evaluates the field.

The proposal networks run with gradients only on the training steps where nerfacc's
:func:`~nerfkern.estimators.prop_net.get_proposal_requires_grad_fn` schedule
(``update_target``, ``update_steps``; :meth:`ProposalSampler.before_step`) says so; those
steps' levels are returned as :attr:`SamplerOutput.proposal_levels
<nerfkern.nerf.samplers.SamplerOutput>`, from which :mod:`nerfkern.nerf.losses` computes the
interlevel loss that trains them (the radiance loss never reaches them: the samples are drawn
without gradient).
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import Tensor, nn

from nerfkern._checks import check_choice, check_int, check_real

from .. import backend as B
from ..fields.density import DensityMLP
from ..fields.hash_density import HashDensityField
from ..rays import Rays, Samples
from .base import SampleStats, SamplerOutput

__all__ = ["ProposalSampler", "SAMPLING_TYPES", "proposal_requires_grad_fn", "piecewise_spacing",
           "piecewise_spacing_inv"]

#: How a proposal level maps ``s in [0, 1]`` to ``t``: ``PropNetEstimator.sampling``'s ``sampling_type``,
#: and nerfstudio's uniform-then-disparity ``"piecewise"`` spacing.
SAMPLING_TYPES = ("uniform", "lindisp", "piecewise")


def piecewise_spacing(t: Tensor) -> Tensor:
    """nerfstudio's uniform-then-disparity spacing function (``UniformLinDispPiecewiseSampler``):
    ``t / 2`` for ``t < 1``, ``1 - 1 / (2 t)`` beyond (``inf -> 1``); continuous and increasing,
    ``[0, inf] -> [0, 1]``."""
    return torch.where(t < 1, t / 2, 1 - 1 / (2 * t))


def piecewise_spacing_inv(y: Tensor) -> Tensor:
    """The inverse of :func:`piecewise_spacing`: ``2 y`` for ``y < 1/2``, ``1 / (2 - 2 y)`` beyond
    (``1 -> inf``); non-decreasing in ``y`` under rounding (``2 y < 1 <= 1 / (2 - 2 y)`` across
    the switch), and ``piecewise_spacing_inv(piecewise_spacing(t)) == t`` to a few ulps."""
    return torch.where(y < 0.5, 2 * y, 1 / (2 - 2 * y))


class ProposalSampler(B.UsesOps, nn.Module):
    """Proposal networks + :class:`~nerfkern.PropNetEstimator` (module docstring).

    Args:
        nets: one :class:`~nerfkern.nerf.fields.DensityMLP` (or nerfacto's hash-grid
            :class:`~nerfkern.nerf.fields.HashDensityField`) per proposal level (>= 1).
        samples: intervals per ray at each level (``len(samples) == len(nets)``, each >= 1).
        num_samples: intervals per ray of the final (radiance) pass (>= 1).
        sampling_type: ``"uniform"``, ``"lindisp"`` (needs ``near > 0``) or ``"piecewise"``
            (uniform up to ``t = 1``, then disparity). Rays with ``far = inf`` need one of the
            last two (uniform spacing gives non-finite edges there).
        near: the scene's near plane (checked against ``sampling_type``).
        update_target, update_steps: the proposal networks' update schedule (nerfacc's
            ``get_proposal_requires_grad_fn(target, num_steps)``).
        backend: ``"warp"`` or ``"torch"`` (the estimator's ops; the networks' encoding is
            switched with them by :func:`~nerfkern.nerf.backend.set_backend`).
    """

    #: rays that miss the box still get (zero-length) samples
    skips_missed_rays = False

    def __init__(self, nets: Sequence[DensityMLP], samples: Sequence[int], num_samples: int = 32,
                 sampling_type: str = "uniform", *, near: float = 0.0, update_target: float = 5.0,
                 update_steps: int = 1000, backend: str = "warp") -> None:
        super().__init__()
        if isinstance(nets, nn.Module) or not isinstance(nets, (list, tuple, nn.ModuleList)):
            raise TypeError(f"nets must be a sequence of DensityMLP, got {type(nets).__name__}")
        for i, net in enumerate(nets):
            if not isinstance(net, (DensityMLP, HashDensityField)):
                raise TypeError(f"nets[{i}] must be a DensityMLP or a HashDensityField, got {type(net).__name__}")
        if isinstance(samples, (str, bytes)) or not isinstance(samples, (list, tuple)):
            raise TypeError(f"samples must be a sequence of ints, got {type(samples).__name__}")
        samples = tuple(check_int(f"samples[{i}]", n, ge=1) for i, n in enumerate(samples))
        if len(nets) == 0 or len(samples) != len(nets):
            raise ValueError(f"need one sample count per proposal network (>= 1 network): got {len(nets)} networks "
                             f"and samples={list(samples)}")
        self.nets = nn.ModuleList(nets)
        self.samples = samples
        self.num_samples = check_int("num_samples", num_samples, ge=1)
        self.sampling_type = check_choice("sampling_type", sampling_type, SAMPLING_TYPES)
        near = check_real("near", near, finite=True)
        if self.sampling_type == "lindisp" and not near > 0:
            raise ValueError(f"proposal_sampling_type='lindisp' needs near > 0 (linear in 1/t), got near={near}")
        self.update_target = check_real("update_target", update_target, ge=0, finite=True)
        self.update_steps = check_int("update_steps", update_steps, ge=1)
        self._schedule = None
        self._update_now = False
        self.ops = B.ops(backend)
        self.estimator = self.ops.PropNetEstimator()

    def extra_repr(self) -> str:
        return (f"samples={list(self.samples)}, num_samples={self.num_samples}, "
                f"sampling_type={self.sampling_type!r}, backend={self.backend}")

    def backend_changed(self) -> None:
        """The estimator of the new backend."""
        if type(self.estimator) is not self.ops.PropNetEstimator:
            old = self.estimator
            self.estimator = self.ops.PropNetEstimator().to(old.device)

    def before_step(self, step: int, field) -> None:
        """Whether step ``step`` trains the proposal networks: nerfacc's schedule, started at the
        first step this sampler sees (so that a resumed run continues it)."""
        if self._schedule is None:
            self._schedule = proposal_requires_grad_fn(self.update_target, self.update_steps, step)
        self._update_now = self._schedule(step)

    def sample(self, rays: Rays, field, renderer, *, perturb: bool = False,
               generator: Optional[torch.Generator] = None) -> SamplerOutput:
        """Proposal levels, then the final intervals (module docstring). In training mode on the
        steps the schedule picks, the levels run with gradients and are returned for the
        interlevel loss. (``field`` and ``renderer`` are not used; the jitter comes from torch's
        global generator, as in nerfacc.)"""
        requires_grad = self.training and self._update_now
        o, d = rays.origins, rays.directions
        edges = self.edges(o, d, rays.near, rays.far, stratified=perturb, requires_grad=requires_grad).to(o.dtype)
        levels = tuple(self.estimator.prop_cache)
        self.estimator.prop_cache.clear()
        ts, te = edges[:, :-1], edges[:, 1:]
        t = (ts + te) * 0.5
        dnorm = torch.linalg.vector_norm(d, dim=-1, keepdim=True)
        dirs = d[:, None, :]
        samples = Samples(ts, te, o[:, None, :] + t[..., None] * dirs, dirs, dnorm, rays.n_rays, t=t, edges=edges)
        stats = SampleStats(rays.n_rays, samples.count, proposal=rays.n_rays * sum(self.samples))
        return SamplerOutput(samples, stats, proposal_levels=levels)

    def edges(self, rays_o: Tensor, rays_d: Tensor, near: Tensor, far: Tensor, *, stratified: bool = False,
              requires_grad: bool = False) -> Tensor:
        """The final pass's interval edges ``[R, num_samples + 1]`` (sorted z-depths in each ray's
        ``[near, far]``) for rays ``rays_o, rays_d [R, 3]`` with bounds ``near, far [R]``.

        With ``requires_grad`` the proposal networks run with gradients and the estimator keeps
        each level in its ``prop_cache``."""
        self.estimator.prop_cache.clear()
        dnorm = torch.linalg.vector_norm(rays_d, dim=-1, keepdim=True)
        near, far = near[:, None], far[:, None]

        span = far - near
        scale = dnorm * span  # uniform: dt/ds = far - near, so sigma_s = sigma |d| (far - near)

        def level_fn(net: DensityMLP):
            def sigma_fn(s_starts: Tensor, s_ends: Tensor) -> Tensor:
                if self.sampling_type == "uniform":
                    t_mid = near + (s_starts + s_ends) * (0.5 * span)
                    return net(rays_o[:, None, :] + t_mid[..., None] * rays_d[:, None, :]) * scale
                t_starts, t_ends = self.s_to_t(s_starts, near, far), self.s_to_t(s_ends, near, far)
                t_mid = (t_starts + t_ends) * 0.5
                # an interval to infinity (far = inf): its density at the point of its middle s
                t_mid = torch.where(torch.isinf(t_mid), self.s_to_t((s_starts + s_ends) * 0.5, near, far), t_mid)
                x = rays_o[:, None, :] + t_mid[..., None] * rays_d[:, None, :]
                sigma = net(x)
                tau = sigma * dnorm * (t_ends - t_starts)  # the interval's optical depth
                tau = torch.where(sigma > 0, tau, torch.zeros_like(tau))  # zero density over an infinite interval: 0
                ds = s_ends - s_starts
                return torch.where(ds > 0, tau / ds.clamp_min(1e-30), torch.zeros_like(tau))

            return sigma_fn

        # the estimator samples s in [0, 1] ("uniform" between 0 and 1: t = s); s -> t here, monotone
        zero = torch.zeros_like(near)
        ss, se = self.estimator.sampling([level_fn(net) for net in self.nets], list(self.samples), self.num_samples,
                                         rays_o.shape[0], zero, zero + 1, sampling_type="uniform",
                                         stratified=stratified, requires_grad=requires_grad)
        # the intervals are contiguous (nerfacc's t_vals[..., :-1], t_vals[..., 1:]): one edge tensor
        return self.s_to_t(torch.cat([ss, se[:, -1:]], dim=-1), near, far).contiguous()

    def s_to_t(self, s: Tensor, near: Tensor, far: Tensor) -> Tensor:
        """``s in [0, 1]`` to z-depths (``near, far [R, 1]``): ``"uniform"``: ``near + s (far - near)``;
        ``"lindisp"``: ``1 / (1/near + s (1/far - 1/near))``; ``"piecewise"``:
        ``g^-1(g(near) + s (g(far) - g(near)))`` with ``g`` :func:`piecewise_spacing` (its inverse's
        ``1 - y`` computed as ``(1 - g(far)) + (1 - s) (g(far) - g(near))``), clamped into
        ``[near, far]``, ``s = 0 -> near`` and ``s = 1 -> far`` exactly. All written so that
        rounding keeps them non-decreasing in ``s`` (nerfacc's ``s t_max + (1 - s) t_min`` is
        not: on a short interval two sorted ``s`` can map to decreasing ``t``). ``far = inf``:
        ``"lindisp"`` and ``"piecewise"`` map ``s = 1`` to ``inf``; ``"piecewise"`` maps every
        ``s < 1`` to a finite ``t``, ``"lindisp"`` every ``s`` below ``1 - `` a few ulps (its
        ``1/near + s (0 - 1/near)`` rounds to 0 just below ``s = 1``)."""
        if self.sampling_type == "uniform":
            return near + s * (far - near)
        if self.sampling_type == "lindisp":
            return 1.0 / (1.0 / near + s * (1.0 / far - 1.0 / near))
        g_near, g_far = piecewise_spacing(near), piecewise_spacing(far)
        span = g_far - g_near
        y = g_near + s * span
        # beyond t = 1, piecewise_spacing_inv(y) = 1 / (2 (1 - y)), with 1 - y written without the
        # cancellation: non-increasing in s, and > 0 for every s < 1 even when far = inf (g_far = 1)
        rest = (1 - g_far) + (1 - s) * span
        t = torch.where(y < 0.5, 2 * y, (1 / (2 * rest)).clamp_min(1.0))
        t = torch.minimum(torch.maximum(t, near), far)
        return torch.where(s <= 0, near.expand_as(t), torch.where(s >= 1, far.expand_as(t), t))


def proposal_requires_grad_fn(target: float, num_steps: int, start_step: int = 0):
    """nerfacc's :func:`~nerfkern.estimators.prop_net.get_proposal_requires_grad_fn` schedule,
    advanced through the steps ``0 .. start_step - 1`` (so that a resumed run continues it)."""
    from nerfkern.estimators.prop_net import get_proposal_requires_grad_fn

    fn = get_proposal_requires_grad_fn(target=target, num_steps=num_steps)
    for s in range(start_step):
        fn(s)
    return fn
