"""NeRF's hierarchical volume renderer, on nerfkern's ops or on their pure-torch twins.

One ray ``r(t) = o + t d`` with the un-normalised directions of
:func:`nerfkern.nerf.cameras.get_rays` (camera-space z = -1, so ``t`` is the z-depth):

1. **Bounds.** ``[near, far]`` per ray: the dataset's z-depth bounds, optionally
   tightened to the segment inside an axis-aligned scene box (``aabb``, slab test in
   ``t``). A ray that misses the box renders as pure background and evaluates no network.
2. **Coarse samples.** ``n_coarse`` stratified points: one per equal stratum of
   ``[near, far]``, uniformly jittered in training (``perturb``), at the stratum centre
   otherwise.
3. **Intervals.** Points ``t_0 < ... < t_{n-1}`` own the intervals between midpoints,
   ``[near, (t_0 + t_1)/2], ..., [(t_{n-2} + t_{n-1})/2, far]``: they tile ``[near, far]``
   exactly (no 1e10 last interval, so nothing beyond ``far`` turns opaque). Densities are
   multiplied by ``|d|``, so ``tau_i = sigma_i * |d| * (t_end_i - t_start_i)`` is density x
   Euclidean length while depths stay z-depths.
4. **Coarse pass.** The coarse MLP at the coarse points, then
   ``volume_render`` -> coarse colour, depth, opacity and weights ``w_c``.
5. **Fine samples.** ``sample_pdf(bins = the coarse intervals' edges, weights = w_c,
   n_fine)`` (detached; stratified in training), then ``merge_sorted`` of the coarse and
   the fine points.
6. **Fine pass.** The fine MLP at all ``n_coarse + n_fine`` merged points (it is a
   different network, so nothing is reused), ``volume_render`` -> fine outputs. When one
   network serves both passes (``fine=None``, as in Mip-NeRF) its coarse outputs are
   exact for the coarse points, so only the ``n_fine`` new points are evaluated and the
   coarse outputs are placed with ``merge_sorted``'s index (gradients flow to both).

``backend="warp"`` uses :mod:`nerfkern` (``volume_render``, ``sample_pdf``,
``merge_sorted``, ``distortion_loss``, ``positional_encoding`` in the MLPs);
``backend="torch"`` uses the same-named twins in :mod:`nerfkern.reference`, in this very
code path. Outputs are colours composited on ``background`` (white by default).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Dict, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn

from nerfkern import _checks as V

from .model import NeRFMLP

__all__ = ["BACKENDS", "backend_ops", "ray_aabb", "points_to_intervals", "stratified_samples", "NeRFRenderer"]

BACKENDS = ("warp", "torch")
_OPS = ("volume_render", "sample_pdf", "merge_sorted", "distortion_loss", "positional_encoding")


def backend_ops(backend: str) -> SimpleNamespace:
    """The ops of a backend: ``volume_render``, ``sample_pdf``, ``merge_sorted``,
    ``distortion_loss`` and ``positional_encoding`` from :mod:`nerfkern` (``"warp"``) or
    :mod:`nerfkern.reference` (``"torch"``); same names, same signatures."""
    if backend == "warp":
        import nerfkern as mod
    elif backend == "torch":
        import nerfkern.reference as mod
    else:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    return SimpleNamespace(name=backend, **{name: getattr(mod, name) for name in _OPS})


def ray_aabb(rays_o: Tensor, rays_d: Tensor, aabb: Sequence[float], near: float, far: float
             ) -> Tuple[Tensor, Tensor, Tensor]:
    """Clip ``[near, far]`` to the segment of each ray inside an axis-aligned box (slab test).

    Args:
        rays_o, rays_d: ``[R, 3]`` (``t`` is measured along ``rays_d`` as given, e.g. z-depth).
        aabb: ``(xmin, ymin, zmin, xmax, ymax, zmax)``.
        near, far: global bounds.

    Returns:
        ``(t_near [R], t_far [R], hit [R] bool)`` with ``near <= t_near < t_far <= far`` where
        ``hit``; where the ray misses the box (or the box lies outside ``[near, far]``),
        ``hit`` is False and ``t_near == t_far``.
    """
    box = torch.as_tensor(aabb, dtype=rays_o.dtype, device=rays_o.device)
    if box.shape != (6,):
        raise ValueError(f"aabb must be (xmin, ymin, zmin, xmax, ymax, zmax), got {list(box.shape)} values")
    if not bool((box[:3] < box[3:]).all()):
        raise ValueError(f"aabb must have min < max on every axis, got {box.tolist()}")
    inv = 1.0 / torch.where(rays_d == 0, torch.full_like(rays_d, 1e-30), rays_d)
    t0 = (box[:3] - rays_o) * inv
    t1 = (box[3:] - rays_o) * inv
    t_near = torch.minimum(t0, t1).amax(-1).clamp(min=near)
    t_far = torch.maximum(t0, t1).amin(-1).clamp(max=far)
    hit = t_far > t_near
    t_near = torch.where(hit, t_near, t_far.clamp(min=near, max=far))
    t_far = torch.where(hit, t_far, t_near)
    return t_near, t_far, hit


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
    ``edges = [near, (t_0 + t_1)/2, ..., (t_{n-2} + t_{n-1})/2, far]``.
    """
    mids = 0.5 * (t[:, 1:] + t[:, :-1])
    edges = torch.cat([near[:, None], mids, far[:, None]], dim=-1)
    return edges[:, :-1], edges[:, 1:], edges


@dataclass
class _Pass:
    rgb: Tensor
    depth: Tensor
    acc: Tensor
    weights: Tensor
    t_starts: Tensor
    t_ends: Tensor


class NeRFRenderer(nn.Module):
    """Hierarchical (coarse-to-fine) NeRF renderer; see the module docstring for the algorithm.

    Args:
        coarse: the coarse :class:`~nerfkern.nerf.model.NeRFMLP`.
        fine: the fine network; ``None`` makes ``coarse`` serve both passes (its coarse
            outputs are then reused among the merged samples).
        n_coarse: coarse samples per ray (>= 2).
        n_fine: fine samples per ray (>= 0; 0 renders the coarse pass only).
        near, far: z-depth bounds (``0 <= near < far``).
        aabb: optional scene box ``(xmin, ymin, zmin, xmax, ymax, zmax)`` to tighten the
            bounds per ray (:func:`ray_aabb`).
        background: ``[3]`` colour composited behind every ray (``None``: black, no
            compositing). Default white.
        backend: ``"warp"`` or ``"torch"``; also sets the networks' encoding backend.
        pdf_padding: added to every coarse weight before ``sample_pdf``.
    """

    def __init__(self, coarse: NeRFMLP, fine: Optional[NeRFMLP] = None, *, n_coarse: int = 64, n_fine: int = 128,
                 near: float = 2.0, far: float = 6.0, aabb: Optional[Sequence[float]] = None,
                 background: Optional[Sequence[float]] = (1.0, 1.0, 1.0), backend: str = "warp",
                 pdf_padding: float = 1e-5) -> None:
        super().__init__()
        if not isinstance(coarse, NeRFMLP):
            raise TypeError(f"coarse must be a NeRFMLP, got {type(coarse).__name__}")
        if fine is not None and not isinstance(fine, NeRFMLP):
            raise TypeError(f"fine must be a NeRFMLP or None, got {type(fine).__name__}")
        self.coarse = coarse
        self.fine = fine
        self.n_coarse = V.check_int("n_coarse", n_coarse, ge=2)
        self.n_fine = V.check_int("n_fine", n_fine, ge=0)
        for name, v in (("near", near), ("far", far), ("pdf_padding", pdf_padding)):
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
                raise TypeError(f"{name} must be a finite real number, got {v!r}")
        if not 0.0 <= near < far:
            raise ValueError(f"need 0 <= near < far, got near={near}, far={far}")
        if pdf_padding < 0:
            raise ValueError(f"pdf_padding must be >= 0, got {pdf_padding}")
        self.near, self.far, self.pdf_padding = float(near), float(far), float(pdf_padding)
        if aabb is not None:
            aabb = tuple(float(v) for v in aabb)
            if len(aabb) != 6 or not all(lo < hi for lo, hi in zip(aabb[:3], aabb[3:])):
                raise ValueError(f"aabb must be (xmin, ymin, zmin, xmax, ymax, zmax) with min < max, got {aabb}")
        self.aabb = aabb
        if background is not None:
            bg = torch.as_tensor(background, dtype=torch.float32).reshape(-1)
            if bg.shape != (3,):
                raise ValueError(f"background must have 3 values, got {list(bg.shape)}")
            self.register_buffer("background", bg, persistent=False)
        else:
            self.background = None
        self.set_backend(backend)

    @property
    def shared(self) -> bool:
        """True when one network serves both passes."""
        return self.fine is None

    def set_backend(self, backend: str) -> None:
        """Switch every op (and the networks' encoding) between ``"warp"`` and ``"torch"``."""
        self.ops = backend_ops(backend)
        self.backend = backend
        self.coarse.set_encoding_backend(backend)
        if self.fine is not None:
            self.fine.set_encoding_backend(backend)

    # ------------------------------------------------------------------ one pass
    def _composite(self, rgb: Tensor, sigma: Tensor, t: Tensor, near: Tensor, far: Tensor, dnorm: Tensor) -> _Pass:
        ts, te, _ = points_to_intervals(t, near, far)
        bg = None if self.background is None else self.background.to(rgb.dtype)
        out = self.ops.volume_render(ts, te, (sigma * dnorm).contiguous(), rgb.contiguous(), background=bg)
        return _Pass(out.colors, out.depths[:, 0], out.opacities[:, 0], out.weights, ts, te)

    def _render_hits(self, rays_o: Tensor, rays_d: Tensor, near: Tensor, far: Tensor, perturb: bool,
                     generator: Optional[torch.Generator]) -> Tuple[_Pass, Optional[_Pass]]:
        dnorm = torch.linalg.vector_norm(rays_d, dim=-1, keepdim=True)
        dirs = rays_d[:, None, :]
        t_c = stratified_samples(near, far, self.n_coarse, perturb, generator)
        pts = rays_o[:, None, :] + t_c[..., None] * dirs
        rgb_c, sigma_c = self.coarse(pts, dirs)
        coarse = self._composite(rgb_c, sigma_c, t_c, near, far, dnorm)
        if self.n_fine == 0:
            return coarse, None
        edges = torch.cat([coarse.t_starts, coarse.t_ends[:, -1:]], dim=-1)
        t_f = self.ops.sample_pdf(edges.detach(), coarse.weights.detach(), self.n_fine, stratified=perturb,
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

    def ray_bounds(self, rays_o: Tensor, rays_d: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        """Per-ray ``(near [R], far [R], hit [R])``: the global bounds, clipped to ``aabb`` if set."""
        r = rays_o.shape[0]
        if self.aabb is None:
            near = rays_o.new_full((r,), self.near)
            far = rays_o.new_full((r,), self.far)
            return near, far, torch.ones(r, dtype=torch.bool, device=rays_o.device)
        return ray_aabb(rays_o, rays_d, self.aabb, self.near, self.far)

    def forward(self, rays_o: Tensor, rays_d: Tensor, *, perturb: bool = False,
                generator: Optional[torch.Generator] = None, distortion: bool = False) -> Dict[str, Tensor]:
        """Render rays ``rays_o, rays_d [R, 3]`` (``rays_d`` un-normalised, ``t`` = z-depth).

        Args:
            perturb: stratified jitter of the coarse points and of ``sample_pdf``'s strata
                (training); deterministic otherwise.
            generator: ``torch.Generator`` for the jitter.
            distortion: also return the per-ray distortion loss of the last pass.

        Returns:
            dict of ``rgb_coarse [R, 3]``, ``depth_coarse [R]``, ``acc_coarse [R]`` and, with
            ``n_fine > 0``, ``rgb_fine``, ``depth_fine``, ``acc_fine``; ``hit [R]`` (ray meets
            the box); ``distortion [R]`` if asked (measured in units of ``far - near`` of
            each ray). Depths are ``sum_i w_i (t_start_i + t_end_i) / 2`` (z-depth, not
            divided by the opacity); colours include the background.
        """
        if rays_o.dim() != 2 or rays_o.shape[-1] != 3 or rays_d.shape != rays_o.shape:
            raise ValueError(f"rays_o and rays_d must both be [R, 3], got {list(rays_o.shape)} and {list(rays_d.shape)}")
        near, far, hit = self.ray_bounds(rays_o, rays_d)
        all_hit = bool(hit.all())
        idx = None
        if not all_hit:
            idx = hit.nonzero()[:, 0]
            rays_o, rays_d, near, far = rays_o[idx], rays_d[idx], near[idx], far[idx]
        coarse, fine = self._render_hits(rays_o, rays_d, near, far, perturb, generator)
        out: Dict[str, Tensor] = {"hit": hit}
        passes = [("coarse", coarse)] + ([("fine", fine)] if fine is not None else [])
        r = hit.shape[0]
        for name, p in passes:
            for key, value, empty in (("rgb", p.rgb, self._bg(r, p.rgb)), ("depth", p.depth, None),
                                      ("acc", p.acc, None)):
                out[f"{key}_{name}"] = value if all_hit else self._scatter(value, idx, r, empty)
        if distortion:
            last = passes[-1][1]
            span = (far - near).clamp_min(1e-12)[:, None]
            s0 = (last.t_starts - near[:, None]) / span
            s1 = (last.t_ends - near[:, None]) / span
            d = self.ops.distortion_loss(last.weights, s0.contiguous(), s1.contiguous())
            out["distortion"] = d if all_hit else self._scatter(d, idx, r, None)
        return out

    def _bg(self, r: int, like: Tensor) -> Tensor:
        if self.background is None:
            return like.new_zeros((r, 3))
        return self.background.to(like.dtype).expand(r, 3)

    @staticmethod
    def _scatter(value: Tensor, idx: Tensor, r: int, fill: Optional[Tensor]) -> Tensor:
        base = value.new_zeros((r, *value.shape[1:])) if fill is None else fill.clone()
        return base.index_copy(0, idx, value)

    @torch.no_grad()
    def render_rays_chunked(self, rays_o: Tensor, rays_d: Tensor, chunk: int = 8192,
                            keys: Sequence[str] = ("rgb_fine", "depth_fine", "acc_fine")) -> Dict[str, Tensor]:
        """Render many rays in chunks of ``chunk`` rays, without autograd (bounded memory).

        ``keys`` selects the outputs to keep (``*_fine`` falls back to ``*_coarse`` when
        ``n_fine == 0``). Returns the same shapes as :meth:`forward`, over all rays.
        """
        chunk = V.check_int("chunk", chunk, ge=1)
        lookup = {k: k[: -len("_fine")] + "_coarse" if self.n_fine == 0 and k.endswith("_fine") else k for k in keys}
        parts: Dict[str, list] = {k: [] for k in keys}
        for start in range(0, max(rays_o.shape[0], 1), chunk):
            out = self.forward(rays_o[start:start + chunk], rays_d[start:start + chunk], perturb=False)
            for k in keys:
                parts[k].append(out[lookup[k]])
        return {k: torch.cat(v) for k, v in parts.items()}
