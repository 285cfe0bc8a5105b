"""nerfacc 0.5.3's ``PropNetEstimator``: sampling from the CDFs of proposal density networks
(Mip-NeRF 360), trained with the interlevel (outer-measure) loss.

The importance sampling (:func:`nerfkern.importance_sampling`), the transmittance
(:func:`nerfkern.render_transmittance_from_density`) and the loss (:func:`nerfkern.pdf_loss`,
fused, hand-written backward) run on nerfkern's ops; the rest is nerfacc's torch logic. This
module imports no Warp: the ops are looked up on first use, so the reference twin
(:class:`nerfkern.reference.estimators.prop_net.PropNetEstimator`, the same class on the
reference ops) stays Warp-free.
"""

from __future__ import annotations

from typing import Callable, List, Optional, Tuple, Union

import torch
from torch import Tensor

from nerfkern import _checks as C
from nerfkern.data_specs import RayIntervals
from nerfkern.estimators.base import AbstractEstimator

__all__ = ["PropNetEstimator", "get_proposal_requires_grad_fn", "levels_loss"]


def _transform_stot(transform_type: str, s_vals: Tensor, t_min, t_max) -> Tensor:
    """Map normalised ``s`` in ``[0, 1]`` to distances: ``"uniform"``: ``t = s t_max + (1 - s)
    t_min``; ``"lindisp"``: linear in disparity, ``1/t = s/t_max + (1 - s)/t_min``."""
    if transform_type == "uniform":
        return s_vals * t_max + (1 - s_vals) * t_min
    if transform_type == "lindisp":
        s_min, s_max = 1 / t_min, 1 / t_max
        return 1 / (s_vals * s_max + (1 - s_vals) * s_min)
    raise ValueError(f"sampling_type must be 'uniform' or 'lindisp', got {transform_type!r}")


class PropNetEstimator(AbstractEstimator):
    """Proposal-network transmittance estimator (Mip-NeRF 360), nerfacc's API.

    Args:
        optimizer: optimizer of the proposal networks (needed by :meth:`update_every_n_steps`
            with ``requires_grad=True``).
        scheduler: its learning-rate scheduler, stepped on every update call.
    """

    def __init__(self, optimizer: Optional[torch.optim.Optimizer] = None,
                 scheduler: Optional[torch.optim.lr_scheduler.LRScheduler] = None) -> None:
        super().__init__()
        if optimizer is not None and not isinstance(optimizer, torch.optim.Optimizer):
            raise TypeError(f"optimizer must be a torch.optim.Optimizer or None, got {type(optimizer).__name__}")
        self.optimizer = optimizer
        self.scheduler = scheduler
        self.prop_cache: List = []

    def _ops(self):
        from nerfkern import pdf, rendering

        return pdf.importance_sampling, rendering.render_transmittance_from_density, pdf.pdf_loss

    @torch.no_grad()
    def sampling(self, prop_sigma_fns: List[Callable], prop_samples: List[int], num_samples: int, n_rays: int,
                 near_plane: Union[float, Tensor], far_plane: Union[float, Tensor], sampling_type: str = "lindisp",
                 stratified: bool = False, requires_grad: bool = False) -> Tuple[Tensor, Tensor]:
        """Sample ``num_samples`` intervals per ray, refining the CDF with each proposal network.

        Starting from the uniform CDF on ``s in [0, 1]``, for each level: importance-sample
        ``prop_samples[i]`` intervals (:func:`nerfkern.importance_sampling`), map ``s`` to ``t``
        (``sampling_type``: ``"uniform"`` or ``"lindisp"`` between ``near_plane`` and
        ``far_plane``), evaluate ``sigmas = prop_sigma_fns[i](t_starts, t_ends)``
        (``[n_rays, prop_samples[i]]``) and take the new CDF ``1 - [trans, 0]``. The final
        importance sampling gives the returned intervals. With ``requires_grad`` the proposal
        networks run with gradients and each level's ``(intervals, cdfs)`` is cached for
        :meth:`compute_loss`. Samples are on the estimator's device in the default dtype, or in
        ``near_plane``'s dtype and device when it is a float tensor (nerfkern extension).

        Returns:
            ``(t_starts, t_ends)``, each ``[n_rays, num_samples]``.
        """
        if not isinstance(prop_sigma_fns, (list, tuple)) or not isinstance(prop_samples, (list, tuple)):
            raise TypeError("prop_sigma_fns and prop_samples must be lists")
        if len(prop_sigma_fns) != len(prop_samples):
            raise ValueError(f"prop_sigma_fns has {len(prop_sigma_fns)} entries but prop_samples has "
                             f"{len(prop_samples)}: one sample count per proposal network")
        for i, fn in enumerate(prop_sigma_fns):
            if not callable(fn):
                raise TypeError(f"prop_sigma_fns[{i}] must be callable, got {type(fn).__name__}")
        for i, n in enumerate(prop_samples):
            C.check_int(f"prop_samples[{i}]", n, ge=1)
        C.check_int("num_samples", num_samples, ge=1)
        C.check_int("n_rays", n_rays, ge=0)
        C.check_choice("sampling_type", sampling_type, ("uniform", "lindisp"))
        C.check_bool("stratified", stratified)
        C.check_bool("requires_grad", requires_grad)
        for name, plane in (("near_plane", near_plane), ("far_plane", far_plane)):
            if not isinstance(plane, Tensor):
                C.check_real(name, plane)
        if sampling_type == "lindisp" and not isinstance(near_plane, Tensor) and not near_plane > 0:
            raise ValueError(f"near_plane must be > 0 for sampling_type='lindisp', got {near_plane}")
        importance_sampling, transmittance, _ = self._ops()
        # the uniform start: in near_plane's dtype and device when it is a float tensor
        plane_t = isinstance(near_plane, Tensor) and near_plane.is_floating_point()
        dtype = near_plane.dtype if plane_t else torch.get_default_dtype()
        device = near_plane.device if plane_t else self.device
        cdfs = torch.cat([torch.zeros((n_rays, 1), dtype=dtype, device=device),
                          torch.ones((n_rays, 1), dtype=dtype, device=device)], dim=-1)
        intervals = RayIntervals(vals=cdfs)
        for i, (level_fn, level_samples) in enumerate(zip(prop_sigma_fns, prop_samples)):
            intervals, _ = importance_sampling(intervals, cdfs, level_samples, stratified)
            t_vals = _transform_stot(sampling_type, intervals.vals, near_plane, far_plane)
            t_starts, t_ends = t_vals[..., :-1], t_vals[..., 1:]
            with torch.set_grad_enabled(requires_grad):
                sigmas = level_fn(t_starts, t_ends)
                if not isinstance(sigmas, Tensor) or sigmas.shape != t_starts.shape:
                    got = C.shape_str(sigmas) if isinstance(sigmas, Tensor) else type(sigmas).__name__
                    raise ValueError(f"prop_sigma_fns[{i}] must return densities of shape "
                                     f"{C.shape_str(t_starts)} (like t_starts), got {got}")
                if sigmas.dtype != t_starts.dtype:
                    t_starts, t_ends = t_starts.to(sigmas.dtype), t_ends.to(sigmas.dtype)
                    intervals = RayIntervals(vals=intervals.vals.to(sigmas.dtype))
                trans, _ = transmittance(t_starts, t_ends, sigmas)
                cdfs = 1.0 - torch.cat([trans, torch.zeros_like(trans[:, :1])], dim=-1)
                if requires_grad:
                    self.prop_cache.append((intervals, cdfs))
        intervals, _ = importance_sampling(intervals, cdfs.detach(), num_samples, stratified)
        t_vals = _transform_stot(sampling_type, intervals.vals, near_plane, far_plane)
        if requires_grad:
            self.prop_cache.append((intervals, None))
        return t_vals[..., :-1], t_vals[..., 1:]

    @torch.enable_grad()
    def compute_loss(self, trans: Tensor, loss_scaler: float = 1.0) -> Tensor:
        """The proposal loss: ``loss_scaler * sum_levels mean(pdf_loss)`` of the fine CDF
        ``1 - [trans, 0]`` (detached) against each cached proposal level's CDF; empties the
        cache. ``trans``: the fine samples' transmittance, ``[n_rays, num_samples]``.
        Returns a 0-d tensor (zero when nothing is cached)."""
        loss_scaler = C.check_real("loss_scaler", loss_scaler)
        if len(self.prop_cache) == 0:
            return torch.zeros((), device=self.device)
        loss = levels_loss(list(self.prop_cache), trans, self._ops()[2])
        self.prop_cache.clear()
        return loss * loss_scaler

    @torch.enable_grad()
    def update_every_n_steps(self, trans: Tensor, requires_grad: bool = False, loss_scaler: float = 1.0) -> float:
        """With ``requires_grad``: one optimizer step of the proposal networks on
        :meth:`compute_loss` (returns the loss as a float); otherwise only the scheduler
        steps (returns 0.0)."""
        C.check_bool("requires_grad", requires_grad)
        if requires_grad:
            return self._update(trans=trans, loss_scaler=loss_scaler)
        if self.scheduler is not None:
            self.scheduler.step()
        return 0.0

    @torch.enable_grad()
    def _update(self, trans: Tensor, loss_scaler: float = 1.0) -> float:
        if len(self.prop_cache) == 0:
            raise ValueError("update_every_n_steps(requires_grad=True) needs a sampling(..., requires_grad=True) first")
        if self.optimizer is None:
            raise ValueError("update_every_n_steps(requires_grad=True) needs the estimator's optimizer; none was given")
        loss = self.compute_loss(trans, loss_scaler)
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        if self.scheduler is not None:
            self.scheduler.step()
        return loss.item()


def get_proposal_requires_grad_fn(target: float = 5.0, num_steps: int = 1000) -> Callable[[int], bool]:
    """nerfacc's schedule of proposal updates: ``fn(step)`` is True when more than
    ``min(step / num_steps, 1) * target`` steps passed since the last True (so early steps
    update every time, later ones every ``target + 1``-th step)."""
    target = C.check_real("target", target)
    num_steps = C.check_int("num_steps", num_steps, ge=1)
    steps_since_last_grad = 0

    def proposal_requires_grad_fn(step: int) -> bool:
        nonlocal steps_since_last_grad
        requires_grad = steps_since_last_grad > min(step / num_steps, 1.0) * target
        if requires_grad:
            steps_since_last_grad = 0
        steps_since_last_grad += 1
        return requires_grad

    return proposal_requires_grad_fn


def levels_loss(levels: List, trans: Tensor, pdf_loss: Callable) -> Tensor:
    """The interlevel loss of the levels one :meth:`PropNetEstimator.sampling` with
    ``requires_grad=True`` cached (nerfkern extension; :meth:`PropNetEstimator.compute_loss`
    is this on its ``prop_cache``): ``sum_levels mean(pdf_loss)`` of the fine CDF
    ``1 - [trans, 0]`` (detached) against each proposal level's CDF.

    Args:
        levels: the cache's entries in order, ``[(intervals, cdfs), ..., (final_intervals, None)]``.
        trans: the fine samples' transmittance, ``[n_rays, num_samples]``.
        pdf_loss: :func:`nerfkern.pdf_loss` or its twin.
    """
    C.check_floats(trans=trans)
    intervals, _ = levels[-1]
    if trans.dim() != 2 or trans.shape[-1] + 1 != intervals.vals.shape[-1] or trans.shape[0] != intervals.vals.shape[0]:
        raise ValueError(f"trans must have shape [{intervals.vals.shape[0]}, {intervals.vals.shape[-1] - 1}] "
                         f"(the last sampling's intervals), got {C.shape_str(trans)}")
    cdfs = (1.0 - torch.cat([trans, torch.zeros_like(trans[:, :1])], dim=-1)).detach()
    q = intervals.vals.to(cdfs.dtype)
    w = cdfs[..., 1:] - cdfs[..., :-1]
    loss = torch.zeros((), dtype=cdfs.dtype, device=cdfs.device)
    for prop_intervals, prop_cdfs in reversed(levels[:-1]):
        key = prop_intervals.vals.to(cdfs.dtype)
        loss = loss + pdf_loss(q[..., :-1], q[..., 1:], w, key, prop_cdfs.to(cdfs.dtype)).mean()
    return loss
