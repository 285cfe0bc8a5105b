"""NeRF's hierarchical volume renderer, on nerfkern's ops or on their pure-torch twins.

One ray ``r(t) = o + t d`` with the un-normalised directions of
:func:`nerfkern.nerf.cameras.get_rays` (camera-space z = -1, so ``t`` is the z-depth):

1. **Bounds** (:meth:`NeRFRenderer.ray_bounds`). ``[near, far]`` per ray: the dataset's
   z-depth bounds, optionally tightened to the segment inside an axis-aligned scene box
   (``aabb``, slab test in ``t``: :func:`~nerfkern.nerf.bounds.ray_aabb`). A ray that
   misses the box gets an empty interval (``near == far``): every sample interval has
   zero length, its weights are exactly 0 and it renders as pure background, with no
   data-dependent branch (no host synchronisation).
2. **Coarse samples.** ``n_coarse`` stratified points: one per equal stratum of
   ``[near, far]``, uniformly jittered in training (``perturb``), at the stratum centre
   otherwise.
3. **Intervals.** Points ``t_0 < ... < t_{n-1}`` own the intervals between midpoints,
   ``[near, (t_0 + t_1)/2], ..., [(t_{n-2} + t_{n-1})/2, far]``: they tile ``[near, far]``
   exactly (no 1e10 last interval, so nothing beyond ``far`` turns opaque). Densities are
   multiplied by ``|d|``, so ``tau_i = sigma_i * |d| * (t_end_i - t_start_i)`` is density x
   Euclidean length while depths stay z-depths. Each pass builds its interval edges once
   (:func:`points_to_intervals`) and keeps them in its :class:`PassResult`.
4. **Coarse pass.** The coarse MLP at the coarse points, then
   ``volume_render`` -> coarse colour, depth, opacity and weights ``w_c``.
5. **Fine samples.** ``sample_pdf(bins = the coarse pass's edges, weights = w_c,
   n_fine)`` (detached; stratified in training), then ``merge_sorted`` of the coarse and
   the fine points.
6. **Fine pass.** The fine MLP at all ``n_coarse + n_fine`` merged points (it is a
   different network, so nothing is reused), ``volume_render`` -> fine outputs. When one
   network serves both passes (``fine=None``, as in Mip-NeRF) its coarse outputs are
   exact for the coarse points, so only the ``n_fine`` new points are evaluated and the
   coarse outputs are placed with ``merge_sorted``'s index (gradients flow to both).

**Occupancy-grid sampler** (``sampler="occgrid"``, nerfacc's Instant-NGP-style sampling,
replacing steps 2-6): an :class:`~nerfkern.OccGridEstimator` over the scene box
(``grid_resolution`` voxels per axis, ``grid_levels`` levels) marches each ray (unit
direction, Euclidean ``t``) through the occupied voxels inside its ``[near, far]`` in steps of
``grid_step_size`` (default: the box diagonal / 256), evaluates the coarse network's density
at the marched samples (``sigma_fn``, no gradient) and keeps the visible ones
(transmittance ``>= early_stop_eps``, ``alpha >= alpha_thre``); one pass of the coarse
network at the kept samples, then ``volume_render`` over the packed samples
(``ray_indices``), with the same ``t`` = z-depth and ``sigma * |d|`` conventions. There is no
fine pass (``n_coarse``, ``n_fine`` and a fine network are not used). The grid starts
empty; training refreshes it from the coarse network's density with
:meth:`NeRFRenderer.update_grid` (nerfacc's ``update_every_n_steps``), and it is saved in the
renderer's ``state_dict``.

**Proposal sampler** (``sampler="proposal"``, Mip-NeRF 360 / nerfacto, replacing steps 2-6):
a :class:`~nerfkern.nerf.proposal.ProposalSampler` (one or more small density networks and
a :class:`~nerfkern.PropNetEstimator`) importance-samples each ray's ``[near, far]`` level by
level and places ``num_samples`` contiguous intervals; one pass of the coarse network at
their midpoints, then ``volume_render`` (same ``t`` = z-depth and ``sigma * |d|``
conventions; no fine pass, ``n_coarse``/``n_fine`` and a fine network are not used). With
``proposal_grad=True`` (training, on nerfacc's schedule) the proposal networks run with
gradients and :attr:`RenderResult.interlevel` holds the interlevel loss of the pass's
weights, which trains them. The proposal networks are in the renderer's ``state_dict``.

The ops come from :func:`nerfkern.nerf.backend.ops`: ``backend="warp"`` uses
:mod:`nerfkern` (``volume_render``, ``sample_pdf``, ``merge_sorted``, ``distortion_loss``,
``positional_encoding`` in the MLPs), ``backend="torch"`` the same-named twins in
:mod:`nerfkern.reference`, in this very code path. Outputs are colours composited on
``background`` (white by default).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor, nn

from nerfkern._checks import check_bool, check_choice, check_int, check_real

from . import backend as B
from .bounds import RayBounds, check_aabb, full_bounds, ray_aabb
from .model import NeRFMLP
from .ngp import NGPField

__all__ = ["RayOutputs", "PassResult", "PackedPassResult", "RenderResult", "points_to_intervals", "stratified_samples",
           "NeRFRenderer", "SAMPLERS"]

#: The renderer's samplers: ``"hierarchical"`` (coarse strata + ``sample_pdf``, the default)
#: ``"occgrid"`` (an occupancy grid: empty space skipped) and ``"proposal"`` (proposal density
#: networks, see the module docstring).
SAMPLERS = ("hierarchical", "occgrid", "proposal")


def stratified_samples(near: Tensor, far: Tensor, n: int, perturb: bool,
                       generator: Optional[torch.Generator] = None) -> Tensor:
    """``n`` sorted points per ray, one per equal stratum of ``[near, far]`` (``[R]`` each).

    ``t_k = near + (k + u_k) (far - near) / n`` with ``u_k ~ U[0, 1)`` when ``perturb``,
    else ``u_k = 1/2``. Returns ``[R, n]``.
    """
    r = near.shape[0]
    if perturb:
        u = torch.rand((r, n), generator=generator, dtype=near.dtype, device=near.device)
    else:
        u = torch.full((r, n), 0.5, dtype=near.dtype, device=near.device)
    k = torch.arange(n, dtype=near.dtype, device=near.device)
    return near[:, None] + (k + u) * ((far - near)[:, None] / n)


def points_to_intervals(t: Tensor, near: Tensor, far: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """Intervals owned by sorted points ``t [R, n]``: between midpoints, ends at ``near``/``far``.

    Returns ``(t_starts [R, n], t_ends [R, n], edges [R, n + 1])`` with
    ``edges = [near, (t_0 + t_1)/2, ..., (t_{n-2} + t_{n-1})/2, far]`` and the starts and
    ends views of it (``edges[:, :-1]``, ``edges[:, 1:]``).
    """
    mids = 0.5 * (t[:, 1:] + t[:, :-1])
    edges = torch.cat([near[:, None], mids, far[:, None]], dim=-1)
    return edges[:, :-1], edges[:, 1:], edges


def _check_rays(rays_o: Tensor, rays_d: Tensor) -> None:
    if rays_o.dim() != 2 or rays_o.shape[-1] != 3 or rays_d.shape != rays_o.shape:
        raise ValueError(f"rays_o and rays_d must both be [R, 3], got {list(rays_o.shape)} and {list(rays_d.shape)}")


@dataclass(frozen=True)
class RayOutputs:
    """Per-ray outputs of a pass: ``rgb [R, 3]`` (composited on the background), ``depth [R]``
    (``sum_i w_i (t_start_i + t_end_i) / 2``, a z-depth not divided by the opacity) and
    ``acc [R]`` (opacity ``sum_i w_i``)."""

    rgb: Tensor
    depth: Tensor
    acc: Tensor


@dataclass(frozen=True)
class PassResult(RayOutputs):
    """One volume-rendering pass over ``R`` rays of ``n`` samples each: the per-ray outputs of
    :class:`RayOutputs`, the sample weights ``weights [R, n]``, the sample points
    ``t [R, n]`` and their intervals: ``edges [R, n + 1]`` with ``t_starts = edges[:, :-1]``
    and ``t_ends = edges[:, 1:]`` (built once, by :func:`points_to_intervals`)."""

    weights: Tensor
    t: Tensor
    edges: Tensor
    t_starts: Tensor
    t_ends: Tensor


@dataclass(frozen=True)
class PackedPassResult(RayOutputs):
    """The occupancy-grid sampler's single pass over ``R`` rays with ``N`` packed samples in
    all: the per-ray outputs of :class:`RayOutputs`, the sample weights ``weights [N]``,
    ``ray_indices [N]`` (int64, sorted), the intervals ``t_starts [N]``, ``t_ends [N]``
    (z-depths), and ``marched``: how many samples the grid gave before the visibility test
    (the density was evaluated at each)."""

    weights: Tensor
    ray_indices: Tensor
    t_starts: Tensor
    t_ends: Tensor
    marched: int


@dataclass(frozen=True)
class RenderResult:
    """What :meth:`NeRFRenderer.forward` returns.

    Attributes:
        coarse: the coarse pass (the :class:`PackedPassResult` of the occupancy-grid sampler).
        fine: the fine pass (None when ``n_fine == 0`` or with the occupancy-grid sampler).
        bounds: the rays' sampling bounds (``bounds.hit``: the ray meets the box).
        distortion: ``[R]`` distortion loss of the final pass (measured in units of
            ``far - near`` of each ray), when asked for; else None.
        final: the pass whose colours are the result: ``fine`` if present, else ``coarse``.
        interlevel: the proposal sampler's interlevel loss (0-d) when rendered with
            ``proposal_grad=True``; else None.
    """

    coarse: Union[PassResult, PackedPassResult]
    fine: Optional[PassResult]
    bounds: RayBounds
    distortion: Optional[Tensor] = None
    interlevel: Optional[Tensor] = None

    @property
    def final(self) -> Union[PassResult, PackedPassResult]:
        return self.coarse if self.fine is None else self.fine


class NeRFRenderer(nn.Module):
    """Hierarchical (coarse-to-fine) NeRF renderer; see the module docstring for the algorithm.

    Args:
        coarse: the coarse :class:`~nerfkern.nerf.model.NeRFMLP` (or an Instant-NGP
            :class:`~nerfkern.nerf.ngp.NGPField`: any field with ``forward(x, d)``,
            ``density(x)`` and ``set_encoding_backend``).
        fine: the fine network; ``None`` makes ``coarse`` serve both passes (its coarse
            outputs are then reused among the merged samples).
        n_coarse: coarse samples per ray (>= 2).
        n_fine: fine samples per ray (>= 0; 0 renders the coarse pass only).
        near, far: z-depth bounds (``0 <= near < far``).
        aabb: optional scene box ``(xmin, ymin, zmin, xmax, ymax, zmax)`` to tighten the
            bounds per ray (:func:`~nerfkern.nerf.bounds.ray_aabb`); checked here, once.
        background: ``[3]`` colour composited behind every ray (``None``: black, no
            compositing). Default white.
        backend: ``"warp"`` or ``"torch"``; also sets the networks' encoding backend (and
            the occupancy grid's ops: :class:`nerfkern.OccGridEstimator` or its twin).
        pdf_padding: added to every coarse weight before ``sample_pdf``.
        sampler: ``"hierarchical"`` (default) or ``"occgrid"`` (needs ``aabb``; see the
            module docstring).
        grid_resolution, grid_levels: the occupancy grid's voxels per axis and levels.
        grid_step_size: its marching step in world units (None: the box diagonal / 256).
        early_stop_eps, alpha_thre, cone_angle: :meth:`nerfkern.OccGridEstimator.sampling`'s.
        proposal: the :class:`~nerfkern.nerf.proposal.ProposalSampler` of ``sampler="proposal"``
            (required then, with ``fine=None``; its backend is switched with the renderer's).
    """

    def __init__(self, coarse: NeRFMLP, fine: Optional[NeRFMLP] = None, *, n_coarse: int = 64, n_fine: int = 128,
                 near: float = 2.0, far: float = 6.0, aabb: Optional[Sequence[float]] = None,
                 background: Optional[Sequence[float]] = (1.0, 1.0, 1.0), backend: str = "warp",
                 pdf_padding: float = 1e-5, sampler: str = "hierarchical", grid_resolution: int = 64,
                 grid_levels: int = 1, grid_step_size: Optional[float] = None, early_stop_eps: float = 1e-4,
                 alpha_thre: float = 0.0, cone_angle: float = 0.0, proposal=None) -> None:
        super().__init__()
        if not isinstance(coarse, (NeRFMLP, NGPField)):
            raise TypeError(f"coarse must be a NeRFMLP or an NGPField, got {type(coarse).__name__}")
        if fine is not None and not isinstance(fine, (NeRFMLP, NGPField)):
            raise TypeError(f"fine must be a NeRFMLP, an NGPField or None, got {type(fine).__name__}")
        self.coarse = coarse
        self.fine = fine
        self.n_coarse = check_int("n_coarse", n_coarse, ge=2)
        self.n_fine = check_int("n_fine", n_fine, ge=0)
        self.near = check_real("near", near, ge=0, finite=True)
        self.far = check_real("far", far, finite=True)
        if not self.near < self.far:
            raise ValueError(f"need 0 <= near < far, got near={near}, far={far}")
        self.pdf_padding = check_real("pdf_padding", pdf_padding, ge=0, finite=True)
        self.aabb = None if aabb is None else check_aabb("aabb", aabb)
        self._boxes: Dict[Tuple[torch.dtype, torch.device], Tensor] = {}
        if background is not None:
            bg = torch.as_tensor(background, dtype=torch.float32).reshape(-1)
            if bg.shape != (3,):
                raise ValueError(f"background must have 3 values, got {list(bg.shape)}")
            self.register_buffer("background", bg, persistent=False)
        else:
            self.background = None
        self.sampler = check_choice("sampler", sampler, SAMPLERS)
        self.estimator = None
        if self.sampler == "occgrid":
            if self.aabb is None:
                raise ValueError("sampler='occgrid' needs a scene box (aabb): the occupancy grid covers it")
            self.grid_resolution = check_int("grid_resolution", grid_resolution, ge=1)
            self.grid_levels = check_int("grid_levels", grid_levels, ge=1)
            if grid_step_size is None:
                lo, hi = self.aabb[:3], self.aabb[3:]
                grid_step_size = sum((b - a) ** 2 for a, b in zip(lo, hi)) ** 0.5 / 256
            self.grid_step_size = check_real("grid_step_size", grid_step_size, gt=0, finite=True)
            self.early_stop_eps = check_real("early_stop_eps", early_stop_eps, ge=0, le=1)
            self.alpha_thre = check_real("alpha_thre", alpha_thre, ge=0, le=1)
            self.cone_angle = check_real("cone_angle", cone_angle, ge=0, finite=True)
        self.proposal = None
        if self.sampler == "proposal":
            self._init_proposal(proposal)
        elif proposal is not None:
            raise ValueError(f"proposal is only used by sampler='proposal', got sampler={self.sampler!r}")
        self.set_backend(backend)

    def _init_proposal(self, proposal) -> None:
        from .proposal import ProposalSampler, proposal_bounds_check

        if not isinstance(proposal, ProposalSampler):
            raise TypeError(f"sampler='proposal' needs proposal: a ProposalSampler, got {type(proposal).__name__}")
        if self.fine is not None:
            raise ValueError("sampler='proposal' renders one pass of the coarse network: fine must be None")
        proposal_bounds_check(proposal.sampling_type, self.near)
        self.proposal = proposal

    @property
    def shared(self) -> bool:
        """True when one network serves both passes."""
        return self.fine is None

    def set_backend(self, backend: str) -> None:
        """Switch every op (and the networks' encoding) between ``"warp"`` and ``"torch"``."""
        self.ops = B.ops(backend)
        self.backend = backend
        self.coarse.set_encoding_backend(backend)
        if self.fine is not None:
            self.fine.set_encoding_backend(backend)
        if self.sampler == "occgrid":
            self._set_estimator(backend)
        if self.proposal is not None:
            self.proposal.set_backend(backend)

    def _set_estimator(self, backend: str) -> None:
        """The occupancy grid on ``backend``'s ops (its state carried over on a switch)."""
        if backend == "warp":
            from nerfkern.estimators.occ_grid import OccGridEstimator
        else:
            from nerfkern.reference.estimators.occ_grid import OccGridEstimator
        old = self.estimator
        if old is not None and type(old) is OccGridEstimator:
            return
        est = OccGridEstimator(list(self.aabb), resolution=self.grid_resolution, levels=self.grid_levels)
        if old is not None:
            est = est.to(old.aabbs.device)
            est.load_state_dict(old.state_dict())
            est.train(old.training)
        self.estimator = est

    @torch.no_grad()
    def update_grid(self, step: int, occ_thre: float = 0.01, ema_decay: float = 0.95, warmup_steps: int = 256,
                    n: int = 16) -> None:
        """Refresh the occupancy grid from the coarse network's density (occupancy = density x
        ``grid_step_size``), every ``n`` steps: :meth:`nerfkern.OccGridEstimator.update_every_n_steps`
        (call it every training step, in training mode). A no-op for the hierarchical sampler."""
        if self.estimator is None:
            return
        step_size, net = self.grid_step_size, self.coarse

        def occ_eval_fn(x: Tensor) -> Tensor:
            return net.density(x)[..., None] * step_size

        self.estimator.update_every_n_steps(step, occ_eval_fn, occ_thre=occ_thre, ema_decay=ema_decay,
                                            warmup_steps=warmup_steps, n=n)

    # ------------------------------------------------------------------ bounds
    def _box(self, like: Tensor) -> Tensor:
        """The checked ``aabb`` as a ``[6]`` tensor of ``like``'s dtype and device (made once)."""
        key = (like.dtype, like.device)
        box = self._boxes.get(key)
        if box is None:
            box = self._boxes[key] = torch.tensor(self.aabb, dtype=like.dtype, device=like.device)
        return box

    def ray_bounds(self, rays_o: Tensor, rays_d: Tensor) -> RayBounds:
        """Per-ray :class:`~nerfkern.nerf.bounds.RayBounds` ``(near [R], far [R], hit [R])``:
        the global bounds, clipped to ``aabb`` if set (misses: ``near == far``)."""
        if self.aabb is None:
            return full_bounds(rays_o, self.near, self.far)
        return ray_aabb(rays_o, rays_d, self._box(rays_o), self.near, self.far)

    # ------------------------------------------------------------------ passes
    def _composite(self, rgb: Tensor, sigma: Tensor, t: Tensor, near: Tensor, far: Tensor, dnorm: Tensor) -> PassResult:
        ts, te, edges = points_to_intervals(t, near, far)
        bg = None if self.background is None else self.background.to(rgb.dtype)
        out = self.ops.volume_render(ts, te, (sigma * dnorm).contiguous(), rgb.contiguous(), background=bg)
        return PassResult(rgb=out.colors, depth=out.depths[:, 0], acc=out.opacities[:, 0], weights=out.weights, t=t,
                          edges=edges, t_starts=ts, t_ends=te)

    def _render(self, rays_o: Tensor, rays_d: Tensor, near: Tensor, far: Tensor, perturb: bool,
                generator: Optional[torch.Generator]) -> Tuple[PassResult, Optional[PassResult]]:
        dnorm = torch.linalg.vector_norm(rays_d, dim=-1, keepdim=True)
        dirs = rays_d[:, None, :]
        t_c = stratified_samples(near, far, self.n_coarse, perturb, generator)
        pts = rays_o[:, None, :] + t_c[..., None] * dirs
        rgb_c, sigma_c = self.coarse(pts, dirs)
        coarse = self._composite(rgb_c, sigma_c, t_c, near, far, dnorm)
        if self.n_fine == 0:
            return coarse, None
        t_f = self.ops.sample_pdf(coarse.edges.detach(), coarse.weights.detach(), self.n_fine, stratified=perturb,
                                  generator=generator, padding=self.pdf_padding)
        t_all, index_c, index_f = self.ops.merge_sorted(t_c, t_f)
        if self.fine is not None:
            pts = rays_o[:, None, :] + t_all[..., None] * dirs
            rgb_all, sigma_all = self.fine(pts, dirs)
        else:
            pts = rays_o[:, None, :] + t_f[..., None] * dirs
            rgb_f, sigma_f = self.coarse(pts, dirs)
            # inverse permutation: merged position k holds entry perm[k] of cat([coarse, fine])
            n = t_all.shape[1]
            perm = torch.empty_like(index_c[:, :1].expand(-1, n))
            src = torch.arange(n, device=perm.device).expand(perm.shape[0], n)
            perm.scatter_(1, torch.cat([index_c, index_f], dim=1), src)
            sigma_all = torch.cat([sigma_c, sigma_f], dim=1).gather(1, perm)
            rgb_all = torch.cat([rgb_c, rgb_f], dim=1).gather(1, perm[..., None].expand(-1, -1, 3))
        fine = self._composite(rgb_all, sigma_all, t_all, near, far, dnorm)
        return coarse, fine

    def forward(self, rays_o: Tensor, rays_d: Tensor, *, perturb: bool = False,
                generator: Optional[torch.Generator] = None, distortion: bool = False,
                bounds: Optional[RayBounds] = None, proposal_grad: bool = False) -> RenderResult:
        """Render rays ``rays_o, rays_d [R, 3]`` (``rays_d`` un-normalised, ``t`` = z-depth).

        Every ray is rendered; a ray that misses the box has an empty interval and gets the
        background colour, zero depth and zero opacity (and no gradient). Nothing here
        reads a tensor on the host.

        Args:
            perturb: stratified jitter of the coarse points and of ``sample_pdf``'s strata
                (training); deterministic otherwise.
            generator: ``torch.Generator`` for the jitter.
            distortion: also compute the per-ray distortion loss of the final pass.
            bounds: the rays' :meth:`ray_bounds`, if the caller has them already.
            proposal_grad: (proposal sampler) run the proposal networks with gradients and
                return the interlevel loss in ``.interlevel``.

        Returns:
            :class:`RenderResult` (``.coarse``, ``.fine``, ``.final``, ``.bounds``,
            ``.distortion``, ``.interlevel``).
        """
        _check_rays(rays_o, rays_d)
        check_bool("perturb", perturb)
        check_bool("distortion", distortion)
        check_bool("proposal_grad", proposal_grad)
        if bounds is None:
            bounds = self.ray_bounds(rays_o, rays_d)
        near, far = bounds.near, bounds.far
        if self.sampler == "occgrid":
            packed = self._render_occgrid(rays_o, rays_d, near, far, perturb)
            dist = None
            if distortion:
                ri = packed.ray_indices
                span = (far - near).clamp_min(1e-12)[ri]
                s0, s1 = (packed.t_starts - near[ri]) / span, (packed.t_ends - near[ri]) / span
                dist = self.ops.distortion_loss(packed.weights, s0, s1, ray_indices=ri, n_rays=rays_o.shape[0])
            return RenderResult(coarse=packed, fine=None, bounds=bounds, distortion=dist)
        interlevel = None
        if self.sampler == "proposal":
            coarse, fine = self._render_proposal(rays_o, rays_d, near, far, perturb, proposal_grad), None
            if proposal_grad:
                interlevel = self.proposal.loss(coarse.weights)
        else:
            coarse, fine = self._render(rays_o, rays_d, near, far, perturb, generator)
        dist = None
        if distortion:
            last = coarse if fine is None else fine
            s = (last.edges - near[:, None]) / (far - near).clamp_min(1e-12)[:, None]
            dist = self.ops.distortion_loss(last.weights, s[:, :-1].contiguous(), s[:, 1:].contiguous())
        return RenderResult(coarse=coarse, fine=fine, bounds=bounds, distortion=dist, interlevel=interlevel)

    def _render_proposal(self, rays_o: Tensor, rays_d: Tensor, near: Tensor, far: Tensor, perturb: bool,
                         requires_grad: bool) -> PassResult:
        """The proposal sampler's pass (module docstring): proposal levels, one network pass."""
        edges = self.proposal.sample(rays_o, rays_d, near, far, stratified=perturb, requires_grad=requires_grad)
        edges = edges.to(rays_o.dtype)
        ts, te = edges[:, :-1], edges[:, 1:]
        t = (ts + te) * 0.5
        dnorm = torch.linalg.vector_norm(rays_d, dim=-1, keepdim=True)
        dirs = rays_d[:, None, :]
        rgb, sigma = self.coarse(rays_o[:, None, :] + t[..., None] * dirs, dirs)
        bg = None if self.background is None else self.background.to(rgb.dtype)
        out = self.ops.volume_render(ts, te, (sigma * dnorm).contiguous(), rgb.contiguous(), background=bg)
        return PassResult(rgb=out.colors, depth=out.depths[:, 0], acc=out.opacities[:, 0], weights=out.weights, t=t,
                          edges=edges, t_starts=ts, t_ends=te)

    def _render_occgrid(self, rays_o: Tensor, rays_d: Tensor, near: Tensor, far: Tensor,
                        perturb: bool) -> PackedPassResult:
        """The occupancy-grid pass (module docstring): march, visibility test, one network pass."""
        r = rays_o.shape[0]
        dnorm = torch.linalg.vector_norm(rays_d, dim=-1)
        d_unit = rays_d / dnorm.clamp_min(1e-12)[:, None]
        net = self.coarse
        marched = [0]

        def sigma_fn(t_starts: Tensor, t_ends: Tensor, ray_indices: Tensor) -> Tensor:
            marched[0] = t_starts.shape[0]
            x = rays_o[ray_indices] + d_unit[ray_indices] * ((t_starts + t_ends) * 0.5)[:, None]
            return net.density(x)

        ri, ts, te = self.estimator.sampling(rays_o, d_unit, sigma_fn=sigma_fn, t_min=near * dnorm, t_max=far * dnorm,
                                             render_step_size=self.grid_step_size, early_stop_eps=self.early_stop_eps,
                                             alpha_thre=self.alpha_thre, stratified=perturb,
                                             cone_angle=self.cone_angle)
        if marched[0] == 0:  # sigma_fn not called: no visibility test (no samples, or both thresholds 0)
            marched[0] = ts.shape[0]
        dn = dnorm[ri]
        x = rays_o[ri] + d_unit[ri] * ((ts + te) * 0.5)[:, None]
        rgb, sigma = net(x, d_unit[ri])
        ts, te = ts / dn, te / dn  # z-depths, as in the hierarchical passes
        bg = None if self.background is None else self.background.to(rgb.dtype)
        out = self.ops.volume_render(ts, te, (sigma * dn).contiguous(), rgb.contiguous(), ray_indices=ri, n_rays=r,
                                     background=bg)
        return PackedPassResult(rgb=out.colors, depth=out.depths[:, 0], acc=out.opacities[:, 0], weights=out.weights,
                                ray_indices=ri, t_starts=ts, t_ends=te, marched=marched[0])

    def _background(self, r: int, like: Tensor) -> Tensor:
        if self.background is None:
            return like.new_zeros((r, 3))
        return self.background.to(like.dtype).expand(r, 3)

    @torch.no_grad()
    def render_rays_chunked(self, rays_o: Tensor, rays_d: Tensor, chunk: int = 8192) -> RayOutputs:
        """Render many rays in chunks of ``chunk`` rays, without autograd (bounded memory).

        Evaluation, not training: each chunk's rays that miss the box are left out of the
        networks (their outputs are the background, 0 and 0, as :meth:`forward` gives
        them). Returns the final pass's :class:`RayOutputs` over all rays.
        """
        chunk = check_int("chunk", chunk, ge=1)
        _check_rays(rays_o, rays_d)
        rgb, depth, acc = [], [], []
        for start in range(0, rays_o.shape[0], chunk):
            o, d = rays_o[start:start + chunk], rays_d[start:start + chunk]
            if self.sampler == "occgrid":  # a ray that misses the box gets no samples anyway
                out = self.forward(o, d).final
                rgb.append(out.rgb), depth.append(out.depth), acc.append(out.acc)
                continue
            bounds = self.ray_bounds(o, d)
            idx = bounds.hit.nonzero()[:, 0]
            if idx.numel() == o.shape[0]:
                out = self.forward(o, d, bounds=bounds).final
                rgb.append(out.rgb), depth.append(out.depth), acc.append(out.acc)
                continue
            r = o.shape[0]
            c_rgb, c_depth, c_acc = self._background(r, o).clone(), o.new_zeros(r), o.new_zeros(r)
            if idx.numel() > 0:
                sub = RayBounds(bounds.near[idx], bounds.far[idx], bounds.hit[idx])
                out = self.forward(o[idx], d[idx], bounds=sub).final
                c_rgb = c_rgb.index_copy(0, idx, out.rgb)
                c_depth = c_depth.index_copy(0, idx, out.depth)
                c_acc = c_acc.index_copy(0, idx, out.acc)
            rgb.append(c_rgb), depth.append(c_depth), acc.append(c_acc)
        if not rgb:
            return RayOutputs(rays_o.new_zeros((0, 3)), rays_o.new_zeros(0), rays_o.new_zeros(0))
        return RayOutputs(torch.cat(rgb), torch.cat(depth), torch.cat(acc))
