"""The occupancy-grid sampler (nerfacc's Instant-NGP-style sampling).

An :class:`~nerfkern.OccGridEstimator` over the scene box (``resolution`` voxels per axis,
``levels`` levels) marches each ray (unit direction, Euclidean ``t``) through the occupied
voxels inside its ``[near, far]`` in steps of ``step_size`` (default: the box diagonal / 256)
(:meth:`~nerfkern.OccGridEstimator.march`), evaluates the field's density at the marched
samples (no gradient) and keeps the visible ones (transmittance ``>= early_stop_eps``,
``alpha >= alpha_thre``: :meth:`~nerfkern.OccGridEstimator.keep_visible`). The kept samples
are packed (``ray_indices``), with the same ``t`` = z-depth and ``sigma * |d|`` conventions as
the other samplers (:mod:`nerfkern.nerf.rays`); the model evaluates the field there once more,
with gradients, and composites.

The grid starts empty; :meth:`OccGridSampler.before_step` refreshes it during training from
the field's density (occupancy = density x ``step_size``; nerfacc's ``update_every_n_steps``
every ``update_every`` steps, all cells during the first ``warmup_steps``). It is saved in the
model's ``state_dict`` (``sampler.estimator.*``).
"""

from __future__ import annotations

import contextlib
from typing import Optional, Sequence

import torch
from torch import Tensor, nn

from nerfkern._checks import check_bool, check_int, check_real, trusted_inputs

from .. import backend as B
from ..bounds import check_aabb
from ..rays import Rays, Samples
from .base import SampleStats, SamplerOutput

__all__ = ["OccGridSampler"]


class OccGridSampler(B.UsesOps, nn.Module):
    """Samples in the occupied cells of an occupancy grid (module docstring).

    Args:
        aabb: the scene box ``(xmin, ymin, zmin, xmax, ymax, zmax)`` the grid covers.
        resolution, levels: voxels per axis, levels.
        step_size: marching step in world units (None: the box diagonal / 256).
        early_stop_eps, alpha_thre, cone_angle: :meth:`nerfkern.OccGridEstimator.sampling`'s.
        update_every, warmup_steps, occ_thre, ema_decay: the training-time refresh
            (:meth:`nerfkern.OccGridEstimator.update_every_n_steps`'s ``n``, ``warmup_steps``,
            ``occ_thre``, ``ema_decay``).
        backend: ``"warp"`` (:class:`nerfkern.OccGridEstimator`) or ``"torch"`` (its twin);
            a switch carries the grid's state over.
        reuse_encoding: hand the visibility test's work at the kept samples on to the final
            pass: their positions, and, from a field with ``density_and_encoding`` (as
            :class:`~nerfkern.nerf.fields.NGPField`), their encoding
            (:attr:`~nerfkern.nerf.rays.Samples.encoding`, the kept rows of each tensor it
            returns), which the field then does not compute again. The results are the same
            either way, bit for bit, for the encoding; for the density network's values that
            :class:`~nerfkern.nerf.fields.NGPField` adds (``reuse_density_mlp``) within the
            rounding of a dot product (bit for bit in float32 at more than 3 kept samples).
    """

    #: a ray that misses the box meets no occupied cell: no samples
    skips_missed_rays = True
    #: run the visibility test without value checks (its inputs are the march's samples and
    #: the field's densities there; False: checked as any call)
    trusted_visibility = True

    def __init__(self, aabb: Sequence[float], *, resolution: int = 64, levels: int = 1,
                 step_size: Optional[float] = None, early_stop_eps: float = 1e-4, alpha_thre: float = 0.0,
                 cone_angle: float = 0.0, update_every: int = 16, warmup_steps: int = 256, occ_thre: float = 0.01,
                 ema_decay: float = 0.95, backend: str = "warp", reuse_encoding: bool = True) -> None:
        super().__init__()
        self.aabb = check_aabb("aabb", aabb)
        self.resolution = check_int("resolution", resolution, ge=1)
        self.levels = check_int("levels", levels, ge=1)
        if step_size is None:
            lo, hi = self.aabb[:3], self.aabb[3:]
            step_size = sum((b - a) ** 2 for a, b in zip(lo, hi)) ** 0.5 / 256
        self.step_size = check_real("step_size", step_size, gt=0, finite=True)
        self.early_stop_eps = check_real("early_stop_eps", early_stop_eps, ge=0, le=1)
        self.alpha_thre = check_real("alpha_thre", alpha_thre, ge=0, le=1)
        self.cone_angle = check_real("cone_angle", cone_angle, ge=0, finite=True)
        self.update_every = check_int("update_every", update_every, ge=1)
        self.warmup_steps = check_int("warmup_steps", warmup_steps, ge=0)
        self.occ_thre = check_real("occ_thre", occ_thre, ge=0, le=1)
        self.ema_decay = check_real("ema_decay", ema_decay, ge=0, le=1)
        self.reuse_encoding = check_bool("reuse_encoding", reuse_encoding)
        self.ops = B.ops(backend)
        self.estimator = self.ops.OccGridEstimator(list(self.aabb), resolution=self.resolution, levels=self.levels)

    def extra_repr(self) -> str:
        return f"resolution={self.resolution}, levels={self.levels}, step_size={self.step_size:.4g}"

    def backend_changed(self) -> None:
        """The estimator of the new backend, with the grid's state carried over."""
        cls = self.ops.OccGridEstimator
        old = self.estimator
        if type(old) is cls:
            return
        est = cls(list(self.aabb), resolution=self.resolution, levels=self.levels).to(old.aabbs.device)
        est.load_state_dict(old.state_dict())
        est.train(old.training)
        self.estimator = est

    @torch.no_grad()
    def before_step(self, step: int, field) -> None:
        """Refresh the grid from ``field.density`` (nerfacc's ``update_every_n_steps``; call it
        before every training step, in training mode)."""
        step_size = self.step_size

        def occ_eval_fn(x: Tensor) -> Tensor:
            return field.density(x)[..., None] * step_size

        self.estimator.update_every_n_steps(step, occ_eval_fn, occ_thre=self.occ_thre, ema_decay=self.ema_decay,
                                            warmup_steps=self.warmup_steps, n=self.update_every)

    def sample(self, rays: Rays, field, renderer, *, perturb: bool = False,
               generator: Optional[torch.Generator] = None) -> SamplerOutput:
        """March, test visibility with ``field.density``, pack the kept samples.
        (``renderer`` is not used; the jitter comes from torch's global generator, as in
        nerfacc, not from ``generator``.) The march checks the rays' values; the visibility
        test, whose inputs are the march's samples and the field's densities there, runs
        without value checks (:func:`nerfkern._checks.trusted_inputs`)."""
        o = rays.origins
        dnorm = torch.linalg.vector_norm(rays.directions, dim=-1)
        d_unit = rays.directions / dnorm.clamp_min(1e-12)[:, None]
        est = self.estimator
        ri, ts, te, packed_info = est.march(o, d_unit, t_min=rays.near * dnorm, t_max=rays.far * dnorm,
                                            render_step_size=self.step_size, stratified=perturb,
                                            cone_angle=self.cone_angle)
        marched = ts.shape[0]
        x = encoding = None
        if self.early_stop_eps > 0 or self.alpha_thre > 0:
            with torch.no_grad():
                if marched != 0:
                    x = o.index_select(0, ri) + d_unit.index_select(0, ri) * ((ts + te) * 0.5)[:, None]
                    if self.reuse_encoding and hasattr(field, "density_and_encoding"):  # Samples.encoding
                        sigmas, encoding = field.density_and_encoding(x)
                    else:
                        sigmas = field.density(x)
                else:
                    sigmas = torch.empty((0,), dtype=ts.dtype, device=ts.device)
            with trusted_inputs() if self.trusted_visibility else contextlib.nullcontext():  # nerfkern's own
                ri, ts, te, mask = est.keep_visible(ri, ts, te, packed_info, sigmas=sigmas,
                                                    early_stop_eps=self.early_stop_eps, alpha_thre=self.alpha_thre,
                                                    return_mask=True)
            if not self.reuse_encoding or (torch.is_grad_enabled() and (o.requires_grad or d_unit.requires_grad)):
                x = None  # positions computed again, below (with their gradients, if any)
            if ts.shape[0] != marched:  # the kept rows of what the test computed
                keep = mask.nonzero()[:, 0]
                x = None if x is None else x.index_select(0, keep)
                if isinstance(encoding, tuple):  # several tensors of rows
                    encoding = tuple(t.index_select(0, keep) for t in encoding)
                elif encoding is not None:
                    encoding = encoding.index_select(0, keep)
        # index_select: the rows of o[ri] etc., gathered faster than by advanced indexing
        d = d_unit.index_select(0, ri)
        if x is None:
            x = o.index_select(0, ri) + d * ((ts + te) * 0.5)[:, None]
        dn = dnorm.index_select(0, ri)
        samples = Samples(ts / dn, te / dn, x, d, dn, rays.n_rays, ray_indices=ri,  # z-depths
                          encoding=encoding, ray_directions=d_unit)
        return SamplerOutput(samples, SampleStats(rays.n_rays, ts.shape[0], marched=marched))
