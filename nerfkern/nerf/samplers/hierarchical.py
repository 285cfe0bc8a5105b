"""The article's hierarchical (coarse-to-fine) sampler.

For rays ``r(t) = o + t d`` with bounds ``[near, far]`` (:class:`~nerfkern.nerf.rays.Rays`):

1. **Coarse samples.** ``n_coarse`` stratified points: one per equal stratum of
   ``[near, far]``, uniformly jittered in training (``perturb``), at the stratum centre
   otherwise (:func:`stratified_samples`).
2. **Intervals.** Points ``t_0 < ... < t_{n-1}`` own the intervals between midpoints,
   ``[near, (t_0 + t_1)/2], ..., [(t_{n-2} + t_{n-1})/2, far]``: they tile ``[near, far]``
   exactly (no 1e10 last interval, so nothing beyond ``far`` turns opaque;
   :func:`points_to_intervals`).
3. **Coarse pass.** The field at the coarse points, composited by the renderer: coarse
   colour, depth, opacity and weights ``w_c`` (:attr:`SamplerOutput.coarse`, which the coarse
   loss term reads).
4. **Fine samples.** ``sample_pdf(bins = the coarse edges, weights = w_c, n_fine)`` (detached;
   stratified in training), then ``merge_sorted`` of the coarse and the fine points: the
   final pass's samples. With ``n_fine == 0`` the coarse samples are the final ones (and no
   coarse pass is made here).
5. **Reuse** (``reuse_coarse``: one field serves both passes, as in Mip-NeRF): the field's
   coarse outputs are exact at the coarse points, so only the ``n_fine`` new points are
   evaluated, and the merged outputs are placed with ``merge_sorted``'s index (gradients flow
   to both); they are returned as :attr:`SamplerOutput.field_outputs`. Without reuse the
   model evaluates its fine field at all ``n_coarse + n_fine`` merged points.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor, nn

from nerfkern._checks import check_bool, check_int, check_real

from .. import backend as B
from ..rays import Rays, Samples
from .base import SampleStats, SamplerOutput

__all__ = ["HierarchicalSampler", "stratified_samples", "points_to_intervals"]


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


def _point_samples(rays: Rays, t: Tensor, dnorm: Tensor, with_positions: bool = True) -> Samples:
    """The batched samples at points ``t [R, n]``, with their intervals (and positions)."""
    ts, te, edges = points_to_intervals(t, rays.near, rays.far)
    dirs = rays.directions[:, None, :]
    pts = rays.origins[:, None, :] + t[..., None] * dirs if with_positions else None
    return Samples(ts, te, pts, dirs, dnorm, rays.n_rays, t=t, edges=edges)


class HierarchicalSampler(B.UsesOps, nn.Module):
    """Coarse strata, then importance samples of the coarse weights (module docstring).

    Args:
        n_coarse: coarse samples per ray (>= 2).
        n_fine: fine samples per ray (>= 0; 0: the coarse samples only).
        pdf_padding: added to every coarse weight before ``sample_pdf``.
        reuse_coarse: the model's one field serves both passes: evaluate it at the new
            points only and return the merged outputs.
        backend: ``"warp"`` or ``"torch"`` (``sample_pdf``, ``merge_sorted``).
    """

    #: rays that miss the box still get (zero-length) samples
    skips_missed_rays = False

    def __init__(self, n_coarse: int = 64, n_fine: int = 128, *, pdf_padding: float = 1e-5,
                 reuse_coarse: bool = False, backend: str = "warp") -> None:
        super().__init__()
        self.n_coarse = check_int("n_coarse", n_coarse, ge=2)
        self.n_fine = check_int("n_fine", n_fine, ge=0)
        self.pdf_padding = check_real("pdf_padding", pdf_padding, ge=0, finite=True)
        self.reuse_coarse = check_bool("reuse_coarse", reuse_coarse)
        self.ops = B.ops(backend)

    def extra_repr(self) -> str:
        return f"n_coarse={self.n_coarse}, n_fine={self.n_fine}, reuse_coarse={self.reuse_coarse}"

    def before_step(self, step: int, field) -> None:
        """Nothing to keep up."""

    def sample(self, rays: Rays, field, renderer, *, perturb: bool = False,
               generator: Optional[torch.Generator] = None) -> SamplerOutput:
        dnorm = torch.linalg.vector_norm(rays.directions, dim=-1, keepdim=True)
        t_c = stratified_samples(rays.near, rays.far, self.n_coarse, perturb, generator)
        coarse_samples = _point_samples(rays, t_c, dnorm)
        if self.n_fine == 0:
            return SamplerOutput(coarse_samples, SampleStats(rays.n_rays, coarse_samples.count))
        rgb_c, sigma_c = field(coarse_samples.positions, coarse_samples.directions)
        coarse = renderer(rgb_c, sigma_c, coarse_samples)
        t_f = self.ops.sample_pdf(coarse_samples.edges.detach(), coarse.weights.detach(), self.n_fine,
                                  stratified=perturb, generator=generator, padding=self.pdf_padding)
        t_all, index_c, index_f = self.ops.merge_sorted(t_c, t_f)
        final = _point_samples(rays, t_all, dnorm, with_positions=not self.reuse_coarse)
        stats = SampleStats(rays.n_rays, final.count)
        if not self.reuse_coarse:
            return SamplerOutput(final, stats, coarse=coarse)
        dirs = coarse_samples.directions
        rgb_f, sigma_f = field(rays.origins[:, None, :] + t_f[..., None] * dirs, dirs)
        # inverse permutation: merged position k holds entry perm[k] of cat([coarse, fine])
        n = t_all.shape[1]
        perm = torch.empty_like(index_c[:, :1].expand(-1, n))
        src = torch.arange(n, device=perm.device).expand(perm.shape[0], n)
        perm.scatter_(1, torch.cat([index_c, index_f], dim=1), src)
        sigma_all = torch.cat([sigma_c, sigma_f], dim=1).gather(1, perm)
        rgb_all = torch.cat([rgb_c, rgb_f], dim=1).gather(1, perm[..., None].expand(-1, -1, 3))
        return SamplerOutput(final, stats, field_outputs=(rgb_all, sigma_all), coarse=coarse)
