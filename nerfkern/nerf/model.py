"""The NeRF model: a field, a sampler and the renderer, joined by one data path.

One forward pass of :class:`NeRFModel` reads straight down, each part called once with what
the one before returned and nothing handed back up:

1. :meth:`NeRFModel.rays`: each ray's sampling bounds, ``[near, far]`` (z-depths), clipped
   to the scene box with the backend's ``ray_aabb_intersect`` when the model has a box
   (:class:`~nerfkern.nerf.rays.Rays`; a ray that misses the box gets ``near == far``, so its
   intervals have zero length and it renders as the background);
2. ``sampler.sample(rays, field, renderer)`` (:mod:`nerfkern.nerf.samplers`): the samples of
   the final pass, and what the sampler computed on the way (a coarse pass, proposal levels,
   counts);
3. the field (``fine_field`` when the model has one, else ``field``) at the samples, unless
   the sampler returned its outputs there already (given the samples' ``encoding``, which the
   sampler's field computed while sampling, ``field`` starts from it instead of encoding the
   positions again);
4. ``renderer`` (:class:`~nerfkern.nerf.renderer.VolumeRenderer`): the final pass, without
   the value checks of its inputs (the sampler's samples and the field's outputs, produced a
   moment before: :func:`nerfkern._checks.trusted_inputs`; the structural checks run).

The result is :class:`ModelOutputs`, from which :class:`~nerfkern.nerf.losses.NeRFLoss`
(``model.loss``) computes the training loss. :func:`build_model` assembles a model from a
:class:`~nerfkern.nerf.config.TrainConfig`. ``model.set_backend("torch")``
(:func:`nerfkern.nerf.backend.set_backend`) moves every part between the Warp ops and their twins.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn

from nerfkern._checks import check_bool, check_int, check_real, trusted_inputs

from . import backend as B
from .bounds import RayBounds, check_aabb, clip_to_box, full_bounds
from .config import HierarchicalConfig, TrainConfig
from .fields import make_field
from .losses import NeRFLoss
from .rays import Rays
from .renderer import PassResult, RayOutputs, VolumeRenderer
from .samplers import SampleStats, make_sampler

__all__ = ["ModelOutputs", "NeRFModel", "build_model"]


@dataclass(frozen=True)
class ModelOutputs:
    """What :meth:`NeRFModel.forward` returns.

    Attributes:
        final: the final pass (:class:`~nerfkern.nerf.renderer.PassResult`): its colours are
            the model's.
        coarse: the hierarchical sampler's coarse pass, when there is a fine pass after it.
        rays: the rays with their bounds (``rays.hit``: the ray meets the box).
        proposal_levels: the proposal sampler's levels for the interlevel loss (on its update
            steps; else empty).
        stats: the sampler's :class:`~nerfkern.nerf.samplers.SampleStats`.
    """

    final: PassResult
    coarse: Optional[PassResult]
    rays: Rays
    proposal_levels: Tuple
    stats: SampleStats


def _check_rays(rays_o: Tensor, rays_d: Tensor) -> None:
    if rays_o.dim() != 2 or rays_o.shape[-1] != 3 or rays_d.shape != rays_o.shape:
        raise ValueError(f"rays_o and rays_d must both be [R, 3], got {list(rays_o.shape)} and {list(rays_d.shape)}")


class NeRFModel(B.UsesOps, nn.Module):
    """A radiance field, its sampler and the renderer (module docstring).

    Args:
        field: the :class:`~nerfkern.nerf.fields.Field` the sampler queries (and the final
            pass evaluates, without ``fine_field``).
        sampler: a :class:`~nerfkern.nerf.samplers.Sampler`.
        fine_field: a second field for the final pass (the article's fine network), or None.
        near, far: z-depth bounds (``0 <= near < far``).
        aabb: optional scene box ``(xmin, ymin, zmin, xmax, ymax, zmax)`` that clips the
            bounds per ray.
        background: ``[3]`` colour behind every ray (None: black). Default white.
        loss: the :class:`~nerfkern.nerf.losses.NeRFLoss` of :meth:`loss` (default weights if None).
        backend: ``"warp"`` or ``"torch"``, for every part (:func:`~nerfkern.nerf.backend.set_backend`).
    """

    #: render without the value checks of the renderer's inputs (module docstring, step 4)
    trusted_render = True

    def __init__(self, field: nn.Module, sampler: nn.Module, *, fine_field: Optional[nn.Module] = None,
                 near: float = 2.0, far: float = 6.0, aabb: Optional[Sequence[float]] = None,
                 background: Optional[Sequence[float]] = (1.0, 1.0, 1.0), loss: Optional[NeRFLoss] = None,
                 backend: str = "warp") -> None:
        super().__init__()
        from .fields import Field
        from .samplers import Sampler

        if not isinstance(field, Field):
            raise TypeError(f"field must be a Field (density(x) and field(x, d)), got {type(field).__name__}")
        if fine_field is not None and not isinstance(fine_field, Field):
            raise TypeError(f"fine_field must be a Field or None, got {type(fine_field).__name__}")
        if not isinstance(sampler, Sampler):
            raise TypeError(f"sampler must be a Sampler (sample and before_step), got {type(sampler).__name__}")
        self.field = field
        self.fine_field = fine_field
        self.sampler = sampler
        self.renderer = VolumeRenderer(background)
        self.loss = NeRFLoss() if loss is None else loss
        self.near = check_real("near", near, ge=0, finite=True)
        self.far = check_real("far", far, finite=True)
        if not self.near < self.far:
            raise ValueError(f"need 0 <= near < far, got near={near}, far={far}")
        self.aabb = None if aabb is None else check_aabb("aabb", aabb)
        self._boxes: Dict[Tuple[torch.dtype, torch.device], Tensor] = {}
        self.set_backend(backend)  # every part on the model's backend

    @property
    def final_field(self) -> nn.Module:
        """The field of the final pass: ``fine_field`` if set, else ``field``."""
        return self.field if self.fine_field is None else self.fine_field

    def before_step(self, step: int) -> None:
        """Training-time upkeep before step ``step`` (the sampler's: grid refresh, proposal schedule)."""
        self.sampler.before_step(step, self.field)

    def rays(self, rays_o: Tensor, rays_d: Tensor) -> Rays:
        """:class:`~nerfkern.nerf.rays.Rays` with each ray's bounds: ``[near, far]``, clipped
        to ``aabb`` if set (misses: ``near == far``)."""
        if self.aabb is None:
            b = full_bounds(rays_o, self.near, self.far)
        else:
            key = (rays_o.dtype, rays_o.device)
            box = self._boxes.get(key)
            if box is None:
                box = self._boxes[key] = torch.tensor([self.aabb], dtype=rays_o.dtype, device=rays_o.device)
            b = clip_to_box(rays_o, rays_d, box, self.near, self.far, self.ops.ray_aabb_intersect)
        return Rays(rays_o, rays_d, b.near, b.far, b.hit)

    def forward(self, rays_o: Tensor, rays_d: Tensor, *, perturb: bool = False,
                generator: Optional[torch.Generator] = None, bounds: Optional[RayBounds] = None,
                image_ids: Optional[Tensor] = None) -> ModelOutputs:
        """Render rays ``rays_o, rays_d [R, 3]`` (``rays_d`` un-normalised, ``t`` = z-depth).

        Every ray is rendered; a ray that misses the box gets the background colour, zero
        depth and zero opacity (and no gradient). Nothing here reads a tensor on the host.

        Args:
            perturb: stratified jitter of the samples (training); deterministic otherwise.
            generator: ``torch.Generator`` for the hierarchical sampler's jitter.
            bounds: the rays' bounds (:meth:`rays`), if the caller has them already.
            image_ids: int64 ``[R]``, the image of each ray, for a final field with an
                appearance embedding (``appearance_dim > 0``; ignored by other fields). None:
                the field's choice for views without an embedding.
        """
        _check_rays(rays_o, rays_d)
        if image_ids is not None and (not isinstance(image_ids, Tensor) or image_ids.shape != rays_o.shape[:1]):
            raise ValueError(f"image_ids must be a tensor [R] = [{rays_o.shape[0]}], got "
                             f"{list(image_ids.shape) if isinstance(image_ids, Tensor) else type(image_ids).__name__}")
        check_bool("perturb", perturb)
        rays = self.rays(rays_o, rays_d) if bounds is None else Rays(rays_o, rays_d, *bounds)
        sampled = self.sampler.sample(rays, self.field, self.renderer, perturb=perturb, generator=generator)
        s = sampled.samples
        if sampled.field_outputs is not None:
            rgb, sigma = sampled.field_outputs
        else:
            kw = {}
            if image_ids is not None and getattr(self.final_field, "appearance_dim", 0):
                kw["image_ids"] = image_ids[s.ray_indices] if s.packed else image_ids[:, None].expand(s.directions.shape[:-1])
            if s.encoding is not None and self.fine_field is None:  # the sampler's field encoded them already
                kw["encoding"] = s.encoding
            d = s.directions
            if s.ray_directions is not None and getattr(self.final_field, "per_ray_directions", False):
                d, kw["ray_indices"] = s.ray_directions, s.ray_indices  # the field works once per ray
            rgb, sigma = self.final_field(s.positions, d, **kw)
        with trusted_inputs() if self.trusted_render else contextlib.nullcontext():  # nerfkern's own tensors
            final = self.renderer(rgb, sigma, sampled.samples)
        return ModelOutputs(final, sampled.coarse, rays, sampled.proposal_levels, sampled.stats)

    @torch.no_grad()
    def render_rays_chunked(self, rays_o: Tensor, rays_d: Tensor, chunk: int = 8192) -> RayOutputs:
        """Render many rays in chunks of ``chunk`` rays, without autograd (bounded memory).

        Evaluation, not training: unless the sampler places no samples on them anyway
        (``sampler.skips_missed_rays``), each chunk's rays that miss the box are left out of
        the forward pass (their outputs are the background, 0 and 0, as :meth:`forward` gives
        them). Returns the final pass's :class:`~nerfkern.nerf.renderer.RayOutputs`.
        """
        chunk = check_int("chunk", chunk, ge=1)
        _check_rays(rays_o, rays_d)
        rgb, depth, acc = [], [], []
        for start in range(0, rays_o.shape[0], chunk):
            o, d = rays_o[start:start + chunk], rays_d[start:start + chunk]
            rays = self.rays(o, d)
            bounds = RayBounds(rays.near, rays.far, rays.hit)
            idx = None if self.sampler.skips_missed_rays else rays.hit.nonzero()[:, 0]
            if idx is None or idx.numel() == o.shape[0]:
                out = self.forward(o, d, bounds=bounds).final
                rgb.append(out.rgb), depth.append(out.depth), acc.append(out.acc)
                continue
            r = o.shape[0]
            c_rgb, c_depth, c_acc = self.renderer.background_like(r, o).clone(), o.new_zeros(r), o.new_zeros(r)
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


def build_model(cfg: TrainConfig, near: float, far: float, aabb=None, n_images: Optional[int] = None) -> NeRFModel:
    """The model of a configuration (seeded by the caller): its field (and the fine field of a
    hierarchical sampler with ``fine_network``), its sampler and its loss.

    ``aabb`` overrides ``cfg.data.aabb`` (pass the resolved box when it is ``"auto"``, for
    instance the dataset's); with neither, the model samples ``[near, far]``. A field with a
    ``contraction`` takes the box (default ``[-1, 1]^3``) as the contraction's inner region and
    the model samples ``[near, far]`` unclipped (except with the occupancy grid). ``n_images``:
    the training images, for a field with an appearance embedding (one row each).
    """
    data_box = cfg.data.aabb
    box = aabb if aabb is not None else (None if isinstance(data_box, str) else data_box)
    contraction = getattr(cfg.field, "contraction", None)
    if contraction is not None and box is None:
        from .fields import UNIT_BOX

        box = UNIT_BOX
    field = make_field(cfg.field, box, cfg.backend, n_images=n_images)
    s = cfg.sampler
    two_fields = isinstance(s, HierarchicalConfig) and s.fine_network and s.n_fine > 0
    fine = make_field(cfg.field, box, cfg.backend, n_images=n_images) if two_fields else None
    extra = {} if contraction is None else {"contraction": contraction}  # the proposal networks contract as the field
    sampler = make_sampler(s, near=near, box=box, backend=cfg.backend, **extra)
    # a contracting field covers all space: its box is the contraction's, the rays are not clipped to it
    # (the occupancy grid, which covers the box only, keeps the clipping)
    from .config import OccGridConfig

    clip = box if contraction is None or isinstance(s, OccGridConfig) else None
    return NeRFModel(field, sampler, fine_field=fine, near=near, far=far, aabb=clip,
                     loss=NeRFLoss(cfg.loss, cfg.backend), backend=cfg.backend)
