"""The NeRF renderer's proposal sampler (``sampler="proposal"``, Mip-NeRF 360 / nerfstudio's
nerfacto): small density networks propose where the radiance network is evaluated.

* :class:`DensityMLP`: a density-only MLP, ``x [..., 3] -> sigma [...]``:
  ``gamma(x) = positional_encoding(x, pos_freqs)`` (``3 (2 pos_freqs + 1)`` values), then
  ``depth`` ReLU layers of ``width`` units and ``sigma = softplus(W h + b - 1)`` (as the
  NeRF MLP's softplus density). Sizes are the configuration's ``proposal_depth``,
  ``proposal_width`` and ``proposal_pos_freqs`` (defaults 2 x 32 units, ``pos_freqs=5``:
  2,177 parameters per network).
* :class:`ProposalSampler`: one :class:`DensityMLP` per proposal level and a
  :class:`~nerfkern.PropNetEstimator` (or its reference twin on ``backend="torch"``).
  :meth:`ProposalSampler.sample` runs :meth:`PropNetEstimator.sampling
  <nerfkern.PropNetEstimator.sampling>`: from the uniform CDF on ``s in [0, 1]``, level ``i``
  importance-samples ``samples[i]`` intervals of ``s``, maps them to the ray's ``t``
  (z-depth, :meth:`ProposalSampler.s_to_t`: ``"uniform"``: ``t = near + s (far - near)``;
  ``"lindisp"``: linear in ``1/t``) between the ray's own ``near`` and ``far`` (the scene
  box's per-ray bounds when the renderer has a box), evaluates network ``i``'s density at the
  midpoints and takes the CDF ``1 - [T, 0]`` of the transmittance ``T`` of the optical depths
  ``sigma |d| (t_end - t_start)`` (the estimator runs in ``s``: it is given
  ``sigma |d| dt / ds``); the last CDF is importance-sampled for the ``num_samples`` intervals
  of the radiance network's pass (contiguous: ``edges [R, num_samples + 1]``).
  :meth:`ProposalSampler.loss` is the interlevel loss :meth:`PropNetEstimator.compute_loss
  <nerfkern.PropNetEstimator.compute_loss>` of the final pass's weights (their CDF
  detached, so the loss trains only the proposal networks).

The proposal networks run with gradients (and the loss exists) only on the steps where
nerfacc's :func:`~nerfkern.estimators.prop_net.get_proposal_requires_grad_fn` schedule says
so (``requires_grad``); the radiance loss never reaches them (the samples are drawn without
gradient).
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nerfkern._checks import check_choice, check_int

from . import backend as B

__all__ = ["DensityMLP", "ProposalSampler", "SAMPLING_TYPES", "proposal_requires_grad_fn", "proposal_bounds_check"]

#: How a proposal level maps ``s in [0, 1]`` to ``t``: ``PropNetEstimator.sampling``'s ``sampling_type``.
SAMPLING_TYPES = ("uniform", "lindisp")


class DensityMLP(nn.Module):
    """A proposal network: ``sigma [...] >= 0`` at points ``x [..., 3]`` (module docstring).

    Args:
        depth: ReLU layers (>= 1).
        width: their width (>= 1).
        pos_freqs: positional-encoding frequencies ``L`` (>= 0).
        encoding_backend: ``"warp"`` (:func:`nerfkern.positional_encoding`) or ``"torch"``.
    """

    def __init__(self, depth: int = 2, width: int = 32, pos_freqs: int = 5, encoding_backend: str = "warp") -> None:
        super().__init__()
        self.depth = check_int("depth", depth, ge=1)
        self.width = check_int("width", width, ge=1)
        self.pos_freqs = check_int("pos_freqs", pos_freqs, ge=0)
        self.set_encoding_backend(encoding_backend)
        dims = [3 * (2 * self.pos_freqs + 1)] + [self.width] * self.depth
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.density_linear = nn.Linear(self.width, 1)

    def set_encoding_backend(self, backend: str) -> None:
        """Switch the positional encoding between ``"warp"`` and ``"torch"``."""
        self._encode = B.ops(backend, name="encoding_backend").positional_encoding
        self.encoding_backend = backend

    def extra_repr(self) -> str:
        return f"depth={self.depth}, width={self.width}, pos_freqs={self.pos_freqs}, encoding={self.encoding_backend}"

    def forward(self, x: Tensor) -> Tensor:
        if x.shape[-1] != 3:
            raise ValueError(f"x must have shape [..., 3], got {list(x.shape)}")
        h = self._encode(x, self.pos_freqs)
        for layer in self.linears:
            h = F.relu(layer(h))
        return F.softplus(self.density_linear(h)[..., 0] - 1.0)


class ProposalSampler(nn.Module):
    """Proposal networks + :class:`~nerfkern.PropNetEstimator` (module docstring).

    Args:
        nets: one :class:`DensityMLP` per proposal level (>= 1).
        samples: intervals per ray at each level (``len(samples) == len(nets)``, each >= 1).
        num_samples: intervals per ray of the final (radiance) pass (>= 1).
        sampling_type: ``"uniform"`` or ``"lindisp"`` (needs ``near > 0``).
        backend: ``"warp"`` or ``"torch"`` (the estimator's ops and the networks' encoding).
    """

    def __init__(self, nets: Sequence[DensityMLP], samples: Sequence[int], num_samples: int = 32,
                 sampling_type: str = "uniform", backend: str = "warp") -> None:
        super().__init__()
        if isinstance(nets, nn.Module) or not isinstance(nets, (list, tuple, nn.ModuleList)):
            raise TypeError(f"nets must be a sequence of DensityMLP, got {type(nets).__name__}")
        for i, net in enumerate(nets):
            if not isinstance(net, DensityMLP):
                raise TypeError(f"nets[{i}] must be a DensityMLP, got {type(net).__name__}")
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
        self.estimator = None
        self.set_backend(backend)

    def set_backend(self, backend: str) -> None:
        """The estimator on ``backend``'s ops, the networks' encoding on ``backend``."""
        if B.check_backend(backend) == "warp":
            from nerfkern.estimators.prop_net import PropNetEstimator
        else:
            from nerfkern.reference.estimators.prop_net import PropNetEstimator
        for net in self.nets:
            net.set_encoding_backend(backend)
        if type(self.estimator) is not PropNetEstimator:
            old = self.estimator
            self.estimator = PropNetEstimator()
            if old is not None:
                self.estimator.to(old.device)

    def sample(self, rays_o: Tensor, rays_d: Tensor, near: Tensor, far: Tensor, *, stratified: bool = False,
               requires_grad: bool = False) -> Tensor:
        """The final pass's interval edges ``[R, num_samples + 1]`` (sorted z-depths in each ray's
        ``[near, far]``) for rays ``rays_o, rays_d [R, 3]`` with bounds ``near, far [R]``.

        With ``requires_grad`` the proposal networks run with gradients and each level is kept
        for :meth:`loss` (call it once after the pass, before the next ``sample``)."""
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
                x = rays_o[:, None, :] + ((t_starts + t_ends) * 0.5)[..., None] * rays_d[:, None, :]
                tau = net(x) * dnorm * (t_ends - t_starts)  # the interval's optical depth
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
        ``"lindisp"``: ``1 / (1/near + s (1/far - 1/near))``. Both written so that rounding keeps
        them non-decreasing in ``s`` (nerfacc's ``s t_max + (1 - s) t_min`` is not: on a short
        interval two sorted ``s`` can map to decreasing ``t``)."""
        if self.sampling_type == "uniform":
            return near + s * (far - near)
        return 1.0 / (1.0 / near + s * (1.0 / far - 1.0 / near))

    def loss(self, weights: Tensor) -> Tensor:
        """The interlevel loss (0-d) of the final pass's ``weights [R, num_samples]`` against the
        proposal levels kept by the last :meth:`sample` (``requires_grad=True``; zero
        otherwise): :meth:`PropNetEstimator.compute_loss <nerfkern.PropNetEstimator.compute_loss>`
        of the transmittance ``T_k = 1 - sum_{j<k} w_j``."""
        w = weights.detach()
        trans = 1.0 - (torch.cumsum(w, dim=-1) - w)
        return self.estimator.compute_loss(trans)

    @property
    def cached_levels(self) -> int:
        """How many levels the last :meth:`sample` kept for :meth:`loss` (0 after it)."""
        return len(self.estimator.prop_cache)


def proposal_requires_grad_fn(target: float, num_steps: int, start_step: int = 0):
    """nerfacc's :func:`~nerfkern.estimators.prop_net.get_proposal_requires_grad_fn` schedule,
    advanced through the steps ``0 .. start_step - 1`` (so that a resumed run continues it)."""
    from nerfkern.estimators.prop_net import get_proposal_requires_grad_fn

    fn = get_proposal_requires_grad_fn(target=target, num_steps=num_steps)
    for s in range(start_step):
        fn(s)
    return fn


def proposal_bounds_check(sampling_type: str, near: float) -> None:
    """``ValueError`` when ``sampling_type="lindisp"`` meets ``near <= 0`` (``1/t`` undefined)."""
    if sampling_type == "lindisp" and not near > 0:
        raise ValueError(f"proposal_sampling_type='lindisp' needs near > 0 (linear in 1/t), got near={near}")

