"""The configuration of a NeRF training run, one dataclass per component, and the presets that
compose them.

A :class:`TrainConfig` holds the ``preset`` name, the ``backend`` and one configuration per part
of the system:

* ``data`` - :class:`DataConfig`: the scene box and the image downscale;
* ``field`` - the radiance field: :class:`NeRFFieldConfig` (the article's MLP) or
  :class:`NGPFieldConfig` (Instant-NGP's hash grid);
* ``sampler`` - where the field is evaluated: :class:`HierarchicalConfig` (coarse strata +
  ``sample_pdf``), :class:`OccGridConfig` (an occupancy grid) or :class:`ProposalConfig`
  (proposal density networks);
* ``optim`` - :class:`OptimConfig`: steps, rays per step, Adam and the learning-rate schedule;
* ``loss`` - :class:`LossConfig`: the weights of the loss terms;
* ``run`` - :class:`RuntimeConfig`: seed, threads, time limit, logging, checkpoints, evaluation.

:data:`PRESETS` are compositions of these. :func:`make_config` takes a preset name and
overrides by their flat names (the command line's: ``n_coarse``, ``grid_resolution``,
``lr``, ...; :data:`FLAT_NAMES` maps each onto its component), or whole components
(``field="ngp"`` / ``sampler="occgrid"``: that kind with its defaults, or a component object).
An override that belongs to a part the configuration does not have (``n_coarse`` with the
occupancy-grid sampler) is a ``ValueError`` naming both.

``config.json`` holds :meth:`TrainConfig.to_dict` (format :data:`CONFIG_FORMAT`, nested by
component); :meth:`TrainConfig.from_dict` also reads the flat dictionaries of earlier
releases (format 1), so their run folders still resume.

Importing this module imports neither torch nor Warp (the command line builds its parser
without them); the checks load :mod:`nerfkern._scalars` when they run.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from typing import ClassVar, Dict, Optional, Tuple, Union

__all__ = ["DataConfig", "NeRFFieldConfig", "NGPFieldConfig", "HierarchicalConfig", "OccGridConfig", "ProposalConfig",
           "GaussianFieldConfig", "DefaultStrategyConfig", "OptimConfig", "LossConfig", "RuntimeConfig", "TrainConfig",
           "PRESETS", "FIELDS", "SAMPLERS", "FLAT_NAMES", "CONFIG_FORMAT", "DENSITY_ACTIVATIONS", "DATA_FORMATS",
           "NORMALIZATIONS", "APPEARANCE_EVALS", "make_config", "validate_config"]

#: The format of :meth:`TrainConfig.to_dict` (1: the flat dictionary of earlier releases).
CONFIG_FORMAT = 2
#: The dataset formats (:mod:`nerfkern.nerf.formats`; "auto": detected from the folder).
DATA_FORMATS = ("auto", "blender", "nerfstudio", "colmap", "llff")
#: The scene normalisations (:func:`nerfkern.nerf.formats.normalization_transform`).
NORMALIZATIONS = ("auto", "none", "poses", "llff")
#: What views without a trained appearance embedding use (:class:`NGPFieldConfig`).
APPEARANCE_EVALS = ("mean", "zero")
#: The NeRF MLP's density activations (:class:`~nerfkern.nerf.fields.NeRFMLP`).
DENSITY_ACTIVATIONS = ("relu", "softplus")


def _checks():
    from nerfkern import _scalars

    return _scalars


def _check_ints(name: str, value, ge: int) -> Tuple[int, ...]:
    if isinstance(value, (str, bytes)) or not isinstance(value, (tuple, list)):
        raise TypeError(f"{name} must be a sequence of ints, got {type(value).__name__}")
    return tuple(_checks().check_int(f"{name}[{k}]", v, ge=ge) for k, v in enumerate(value))


class _Component:
    """Shared by the component dataclasses: the JSON round trip (tuples as lists) and the checks."""

    #: the kind of part (fields and samplers; ``""`` for the others)
    kind: ClassVar[str] = ""

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d = {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}
        return {"kind": self.kind, **d} if self.kind else d

    @classmethod
    def from_dict(cls, d: dict, where: str):
        d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k != "kind"}
        unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"unknown {where} config keys: {unknown}")
        return cls(**d)

    def validate(self) -> None:  # pragma: no cover - every component overrides it
        raise NotImplementedError


@dataclass
class DataConfig(_Component):
    """The dataset side: ``aabb`` the scene box, ``"auto"`` (the dataset's, when it records one:
    a Blender transforms JSON's ``aabb``, a COLMAP capture's sparse points), 6 numbers
    ``(xmin, ymin, zmin, xmax, ymax, zmax)`` or None (the dataset's near/far only; fields and
    samplers that need a box then take the dataset's); ``downscale`` of the images;
    ``format`` of the dataset folder (``"auto"``: detected; ``"blender"``, ``"nerfstudio"``,
    ``"colmap"``, ``"llff"``); ``normalize`` the scene normalisation (``"auto"``, ``"none"``,
    ``"poses"``, ``"llff"``, see :mod:`nerfkern.nerf.formats`); ``transform`` the
    normalisation itself (12 numbers, the rows of a 3x4 similarity; None: computed from the
    cameras; a run stores the one it used, so evaluation and resumed runs reuse it); ``ndc``
    the original NeRF code's NDC rays (LLFF); ``near`` / ``far`` override the dataset's
    z-depth bounds (None: the dataset's)."""

    aabb: Optional[object] = "auto"
    downscale: int = 1
    format: str = "auto"
    normalize: str = "auto"
    transform: Optional[Tuple[float, ...]] = None
    ndc: bool = False
    near: Optional[float] = None
    far: Optional[float] = None

    def validate(self) -> None:
        C = _checks()
        C.check_int("downscale", self.downscale, ge=1)
        if isinstance(self.aabb, str):
            if self.aabb != "auto":
                raise ValueError(f"aabb must be 'auto', None or 6 numbers, got {self.aabb!r}")
        elif self.aabb is not None:
            from .bounds import check_aabb

            check_aabb("aabb", self.aabb)
        C.check_choice("format", self.format, DATA_FORMATS)
        C.check_choice("normalize", self.normalize, NORMALIZATIONS)
        C.check_bool("ndc", self.ndc)
        if self.transform is not None:
            if isinstance(self.transform, (str, bytes)) or not isinstance(self.transform, (tuple, list)) \
                    or len(self.transform) != 12:
                raise TypeError(f"transform must be 12 numbers (the rows of a 3x4 similarity), got {self.transform!r}")
            for k, v in enumerate(self.transform):
                C.check_real(f"transform[{k}]", v, finite=True)
        for name in ("near", "far"):
            if getattr(self, name) is not None:
                C.check_real(name, getattr(self, name), ge=0, finite=True)
        if self.near is not None and self.far is not None and not self.near < self.far:
            raise ValueError(f"near ({self.near}) must be smaller than far ({self.far})")


@dataclass
class NeRFFieldConfig(_Component):
    """The article's NeRF MLP (:class:`~nerfkern.nerf.fields.NeRFMLP`): ``depth`` x ``width``
    trunk with ``skips``, ``pos_freqs`` / ``dir_freqs`` encoding frequencies, ``color_width``
    (None: ``width // 2``), ``density_activation``, ``autocast_bf16`` (bfloat16 linear layers:
    True, False, or ``"auto"``: where the device has bfloat16 units)."""

    kind: ClassVar[str] = "nerf"
    depth: int = 4
    width: int = 64
    skips: Tuple[int, ...] = (2,)
    pos_freqs: int = 10
    dir_freqs: int = 4
    color_width: Optional[int] = None
    density_activation: str = "softplus"
    autocast_bf16: Union[bool, str] = "auto"

    def validate(self) -> None:
        C = _checks()
        C.check_int("depth", self.depth, ge=1)
        C.check_int("width", self.width, ge=1)
        C.check_int("pos_freqs", self.pos_freqs, ge=0)
        C.check_int("dir_freqs", self.dir_freqs, ge=0)
        if self.color_width is not None:
            C.check_int("color_width", self.color_width, ge=1)
        _check_ints("skips", self.skips, ge=0)
        C.check_choice("density_activation", self.density_activation, DENSITY_ACTIVATIONS)
        C.check_choice("autocast_bf16", self.autocast_bf16, (True, False, "auto"))


@dataclass
class NGPFieldConfig(_Component):
    """Instant-NGP's field (:class:`~nerfkern.nerf.fields.NGPField`) over the scene box: a hash
    grid of ``hash_levels`` levels of ``2**hash_log2_size`` rows of ``hash_features``
    features, resolutions ``hash_base_resolution`` to ``hash_max_resolution``; ``sh_degree``
    direction bands, hidden ``width``, ``density_bias``, ``autocast_bf16`` (True, False, or
    ``"auto"``: bfloat16 linear layers only where the device multiplies bfloat16 natively,
    :func:`~nerfkern.nerf.runtime.native_bf16`); ``contraction``
    None (the grid covers the scene box; the model clips rays to it) or ``"inf"`` / ``"l2"``
    (Mip-NeRF 360's contraction of the box's outside: the grid covers all space, rays run
    over the dataset's ``[near, far]`` unclipped, and the box - the run's ``aabb``, else
    ``[-1, 1]^3`` - is only the contraction's inner region; hash-grid proposal networks take
    the same box and contraction); ``appearance_dim`` the length of a learned per-image
    appearance embedding fed to the colour network (nerfstudio nerfacto's; 0: none), one per
    training image, and ``appearance_eval`` what views without one (the test views) use:
    ``"mean"`` (the mean of the training images' embeddings, nerfacto's default) or
    ``"zero"`` (the zero vector); ``fused_mlp``: each MLP as one autograd node (in-place
    activations, the same products: bitwise the results of the ``nn.Sequential`` modules);
    ``reuse_density_mlp``: the visibility test's density-network values at the kept samples
    handed on with their encoding (``NGPField.density_and_encoding``)."""

    kind: ClassVar[str] = "ngp"
    hash_levels: int = 16
    hash_features: int = 2
    hash_log2_size: int = 17
    hash_base_resolution: int = 16
    hash_max_resolution: float = 512.0
    width: int = 64
    sh_degree: int = 4
    density_bias: float = -1.0
    autocast_bf16: Union[bool, str] = "auto"
    contraction: Optional[str] = None
    appearance_dim: int = 0
    appearance_eval: str = "mean"
    fused_mlp: bool = True
    reuse_density_mlp: bool = True

    def validate(self) -> None:
        C = _checks()
        C.check_bool("fused_mlp", self.fused_mlp)
        C.check_bool("reuse_density_mlp", self.reuse_density_mlp)
        C.check_choice("contraction", self.contraction, (None, "inf", "l2"))
        C.check_int("appearance_dim", self.appearance_dim, ge=0)
        C.check_choice("appearance_eval", self.appearance_eval, APPEARANCE_EVALS)
        C.check_int("hash_levels", self.hash_levels, ge=1)
        C.check_int("hash_features", self.hash_features, ge=1)
        C.check_int("hash_log2_size", self.hash_log2_size, ge=0, le=30)
        C.check_int("hash_base_resolution", self.hash_base_resolution, ge=1)
        C.check_real("hash_max_resolution", self.hash_max_resolution, ge=self.hash_base_resolution, finite=True)
        C.check_int("width", self.width, ge=1)
        C.check_int("sh_degree", self.sh_degree, ge=1, le=4)
        C.check_real("density_bias", self.density_bias, finite=True)
        C.check_choice("autocast_bf16", self.autocast_bf16, (True, False, "auto"))


@dataclass
class HierarchicalConfig(_Component):
    """The article's sampler (:class:`~nerfkern.nerf.samplers.HierarchicalSampler`):
    ``n_coarse`` stratified samples, ``n_fine`` importance samples of the coarse weights (plus
    ``pdf_padding``); ``fine_network``: a second field for the fine pass (else the coarse
    field serves both, its coarse outputs reused)."""

    kind: ClassVar[str] = "hierarchical"
    n_coarse: int = 24
    n_fine: int = 24
    pdf_padding: float = 1e-5
    fine_network: bool = False

    def validate(self) -> None:
        C = _checks()
        C.check_int("n_coarse", self.n_coarse, ge=2)
        C.check_int("n_fine", self.n_fine, ge=0)
        C.check_real("pdf_padding", self.pdf_padding, ge=0, finite=True)
        C.check_bool("fine_network", self.fine_network)


@dataclass
class OccGridConfig(_Component):
    """The occupancy-grid sampler (:class:`~nerfkern.nerf.samplers.OccGridSampler`) over the
    scene box: ``resolution`` voxels per axis, ``levels``, marching ``step_size`` (None: box
    diagonal / 256), ``early_stop_eps``, ``alpha_thre``, ``cone_angle``; refreshed from the
    field's density every ``update_every`` steps (all cells during the first
    ``warmup_steps``) with threshold ``occ_thre`` and decay ``ema_decay``."""

    kind: ClassVar[str] = "occgrid"
    resolution: int = 64
    levels: int = 1
    step_size: Optional[float] = None
    early_stop_eps: float = 1e-4
    alpha_thre: float = 0.0
    cone_angle: float = 0.0
    update_every: int = 16
    warmup_steps: int = 256
    occ_thre: float = 0.01
    ema_decay: float = 0.95

    def validate(self) -> None:
        C = _checks()
        for name in ("resolution", "levels", "update_every"):
            C.check_int(f"grid_{name}", getattr(self, name), ge=1)
        C.check_int("grid_warmup_steps", self.warmup_steps, ge=0)
        if self.step_size is not None:
            C.check_real("grid_step_size", self.step_size, gt=0, finite=True)
        for name in ("early_stop_eps", "alpha_thre", "occ_thre", "ema_decay"):
            C.check_real(f"grid_{name}", getattr(self, name), ge=0, le=1)
        C.check_real("grid_cone_angle", self.cone_angle, ge=0, finite=True)


@dataclass
class ProposalConfig(_Component):
    """The proposal sampler (:class:`~nerfkern.nerf.samplers.ProposalSampler`): one density
    network (``depth`` x ``width``, ``pos_freqs``) per entry of ``samples`` (intervals per ray
    at each level), ``nerf_samples`` intervals of the radiance field's pass,
    ``sampling_type`` ``"uniform"`` or ``"lindisp"``; the interlevel loss trains the networks
    on the steps of nerfacc's ``get_proposal_requires_grad_fn(update_target, update_steps)``."""

    kind: ClassVar[str] = "proposal"
    samples: Tuple[int, ...] = (64,)
    nerf_samples: int = 32
    depth: int = 2
    width: int = 32
    pos_freqs: int = 5
    sampling_type: str = "uniform"
    update_target: float = 5.0
    update_steps: int = 1000
    #: "mlp" (DensityMLP: depth, width, pos_freqs) or "hashgrid" (nerfacto's HashDensityField)
    network: str = "mlp"

    def validate(self) -> None:
        C = _checks()
        samples = _check_ints("proposal_samples", self.samples, ge=1)
        if len(samples) == 0:
            raise ValueError("proposal_samples must hold one sample count per proposal network (>= 1), got []")
        for name in ("nerf_samples", "depth", "width", "update_steps"):
            C.check_int(f"proposal_{name}", getattr(self, name), ge=1)
        C.check_int("proposal_pos_freqs", self.pos_freqs, ge=0)
        C.check_choice("proposal_sampling_type", self.sampling_type, ("uniform", "lindisp", "piecewise"))
        C.check_real("proposal_update_target", self.update_target, ge=0, finite=True)
        C.check_choice("proposal_network", self.network, ("mlp", "hashgrid"))


@dataclass
class OptimConfig(_Component):
    """``steps`` of ``batch_rays`` rays; Adam (``adam_eps``, ``adam_betas``, ``adam_fused``:
    torch's fused kernel); learning rate ``lr`` -> ``lr_final`` (exponential, after a linear
    warm-up from ``lr / 100`` over ``lr_warmup_steps``)."""

    steps: int = 2500
    batch_rays: int = 1024
    lr: float = 5e-3
    lr_final: float = 5e-4
    adam_eps: float = 1e-8
    adam_betas: Tuple[float, float] = (0.9, 0.999)
    adam_fused: bool = False
    lr_warmup_steps: int = 0

    def validate(self) -> None:
        C = _checks()
        C.check_int("steps", self.steps, ge=1)
        C.check_int("batch_rays", self.batch_rays, ge=1)
        C.check_int("lr_warmup_steps", self.lr_warmup_steps, ge=0)
        for name in ("lr", "lr_final", "adam_eps"):
            C.check_real(name, getattr(self, name), gt=0, finite=True)
        if isinstance(self.adam_betas, (str, bytes)) or not isinstance(self.adam_betas, (tuple, list)) \
                or len(self.adam_betas) != 2:
            raise TypeError(f"adam_betas must be 2 numbers, got {self.adam_betas!r}")
        for k, b in enumerate(self.adam_betas):
            C.check_real(f"adam_betas[{k}]", b, ge=0, lt=1)
        C.check_bool("adam_fused", self.adam_fused)


@dataclass
class LossConfig(_Component):
    """Weights of the loss terms (:mod:`nerfkern.nerf.losses`; 0 turns a term off):
    ``coarse_weight`` (the coarse pass's MSE, hierarchical sampler), ``distortion_weight``
    (Mip-NeRF 360's distortion loss), ``opacity_weight`` (L1 on the accumulated opacity),
    ``interlevel_weight`` (the proposal sampler's interlevel loss)."""

    coarse_weight: float = 0.1
    distortion_weight: float = 0.0
    opacity_weight: float = 0.0
    interlevel_weight: float = 1.0

    def validate(self) -> None:
        C = _checks()
        for name in ("coarse_weight", "distortion_weight", "opacity_weight", "interlevel_weight"):
            C.check_real(name, getattr(self, name), ge=0, finite=True)


@dataclass
class RuntimeConfig(_Component):
    """How a run runs (nothing here changes what is learnt, except through ``seed``):
    ``seed``; ``threads`` (``torch.set_num_threads``; None: torch's default);
    ``adaptive_threads`` (a :class:`~nerfkern.nerf.runtime.ThreadGovernor` drops to one
    thread while that is faster; ``thread_first_probe``: the step of its first trial, None:
    step 100; ``thread_probe_backoff``); ``max_train_seconds`` (None: no limit);
    ``log_every``; ``checkpoint_every`` (0: at the end); ``eval_chunk`` rays per chunk at
    evaluation; ``eval_views`` (None: the whole test split)."""

    seed: int = 0
    threads: Optional[int] = 2
    adaptive_threads: bool = True
    thread_first_probe: Optional[int] = None
    thread_probe_backoff: bool = False
    max_train_seconds: Optional[float] = 240.0
    log_every: int = 10
    checkpoint_every: int = 0
    eval_chunk: int = 8192
    eval_views: Optional[int] = None

    def validate(self) -> None:
        C = _checks()
        for name in ("log_every", "eval_chunk"):
            C.check_int(name, getattr(self, name), ge=1)
        for name in ("checkpoint_every", "seed"):
            C.check_int(name, getattr(self, name), ge=0)
        for name in ("threads", "eval_views", "thread_first_probe"):
            if getattr(self, name) is not None:
                C.check_int(name, getattr(self, name), ge=1)
        for name in ("adaptive_threads", "thread_probe_backoff"):
            C.check_bool(name, getattr(self, name))
        if self.max_train_seconds is not None:
            C.check_real("max_train_seconds", self.max_train_seconds, gt=0)


@dataclass
class GaussianFieldConfig(_Component):
    """3D Gaussians (:class:`~nerfkern.nerf.splat.GaussianModel`) in place of a radiance
    field, rendered by rasterization (:func:`nerfkern.gsplat.rasterization`). ``init_points``
    random points in the scene box (or the points handed to the model), each a Gaussian of
    opacity ``init_opacity`` and scale ``init_scale`` times the mean distance to its 3 nearest
    neighbours; spherical harmonics up to ``sh_degree``, one more band every
    ``sh_degree_interval`` steps; Adam learning rates per parameter (``means_lr`` times the
    scene scale, decayed to 1% over the run; the others constant); the loss
    ``(1 - ssim_lambda) L1 + ssim_lambda (1 - SSIM)``; ``tile_size`` of the rasterizer."""

    kind: ClassVar[str] = "gaussians"
    init_points: int = 5000
    init_opacity: float = 0.1
    init_scale: float = 1.0
    sh_degree: int = 3
    sh_degree_interval: int = 1000
    means_lr: float = 1.6e-4
    scales_lr: float = 5e-3
    quats_lr: float = 1e-3
    opacities_lr: float = 5e-2
    sh0_lr: float = 2.5e-3
    shN_lr: float = 2.5e-3 / 20
    ssim_lambda: float = 0.2
    tile_size: int = 16

    def validate(self) -> None:
        C = _checks()
        C.check_int("init_points", self.init_points, ge=1)
        C.check_real("init_opacity", self.init_opacity, gt=0, lt=1)
        C.check_real("init_scale", self.init_scale, gt=0, finite=True)
        C.check_int("sh_degree", self.sh_degree, ge=0, le=4)
        C.check_int("sh_degree_interval", self.sh_degree_interval, ge=1)
        for name in ("means_lr", "scales_lr", "quats_lr", "opacities_lr", "sh0_lr", "shN_lr"):
            C.check_real(name, getattr(self, name), ge=0, finite=True)
        C.check_real("ssim_lambda", self.ssim_lambda, ge=0, le=1)
        C.check_int("tile_size", self.tile_size, ge=1)


@dataclass
class DefaultStrategyConfig(_Component):
    """gsplat's default densification (:class:`~nerfkern.nerf.splat.DefaultStrategy`), in
    place of a sampler: from step ``refine_start_iter`` to ``refine_stop_iter``, every
    ``refine_every`` steps, Gaussians whose mean screen-space gradient exceeds
    ``grow_grad2d`` are cloned (largest scale <= ``grow_scale3d`` x scene scale) or split in
    two (larger); those of opacity < ``prune_opa`` (and, after the first reset, larger than
    ``prune_scale3d`` x scene scale) are removed; every ``reset_every`` steps opacities are
    clamped to ``2 * prune_opa``; no refinement for ``pause_refine_after_reset`` steps after a
    reset. ``absgrad``: the absolute gradient; ``revised_opacity``: split opacities as
    Rota Bulò et al. 2024."""

    kind: ClassVar[str] = "default"
    prune_opa: float = 0.005
    grow_grad2d: float = 0.0002
    grow_scale3d: float = 0.01
    prune_scale3d: float = 0.1
    refine_start_iter: int = 500
    refine_stop_iter: int = 15_000
    reset_every: int = 3000
    refine_every: int = 100
    pause_refine_after_reset: int = 0
    absgrad: bool = False
    revised_opacity: bool = False

    def validate(self) -> None:
        C = _checks()
        C.check_real("prune_opa", self.prune_opa, gt=0, lt=0.5)
        for name in ("grow_grad2d", "grow_scale3d", "prune_scale3d"):
            C.check_real(name, getattr(self, name), gt=0, finite=True)
        for name in ("refine_start_iter", "refine_stop_iter", "pause_refine_after_reset"):
            C.check_int(name, getattr(self, name), ge=0)
        for name in ("reset_every", "refine_every"):
            C.check_int(name, getattr(self, name), ge=1)
        C.check_bool("absgrad", self.absgrad)
        C.check_bool("revised_opacity", self.revised_opacity)


#: The radiance fields by kind.
FIELD_CONFIGS: Dict[str, type] = {c.kind: c for c in (NeRFFieldConfig, NGPFieldConfig, GaussianFieldConfig)}
#: The samplers by kind.
SAMPLER_CONFIGS: Dict[str, type] = {c.kind: c for c in (HierarchicalConfig, OccGridConfig, ProposalConfig,
                                                        DefaultStrategyConfig)}
#: The radiance-field kinds: ``"nerf"`` and ``"ngp"`` (``"gaussians"``, the splatting
#: preset's, is in :data:`FIELD_CONFIGS` beside them).
FIELDS = ("nerf", "ngp")
#: The sampler kinds: ``"hierarchical"``, ``"occgrid"`` and ``"proposal"`` (``"default"``, the
#: Gaussians' densification strategy in the sampler's place, is in :data:`SAMPLER_CONFIGS`).
SAMPLERS = ("hierarchical", "occgrid", "proposal")
FieldConfig = Union[NeRFFieldConfig, NGPFieldConfig, GaussianFieldConfig]
SamplerConfig = Union[HierarchicalConfig, OccGridConfig, ProposalConfig, DefaultStrategyConfig]

#: Component attribute -> its dataclass (fields and samplers: by kind, above).
_PLAIN = {"data": DataConfig, "optim": OptimConfig, "loss": LossConfig, "run": RuntimeConfig}

#: Flat names (the command line's, and the keys of format-1 ``config.json``) -> ``(component,
#: field)``. A name absent here is the field of that name in the one component that has it.
_RENAMED = {
    "grid_resolution": ("sampler", "resolution"), "grid_levels": ("sampler", "levels"),
    "grid_step_size": ("sampler", "step_size"), "grid_early_stop_eps": ("sampler", "early_stop_eps"),
    "grid_alpha_thre": ("sampler", "alpha_thre"), "grid_cone_angle": ("sampler", "cone_angle"),
    "grid_update_every": ("sampler", "update_every"), "grid_warmup_steps": ("sampler", "warmup_steps"),
    "grid_occ_thre": ("sampler", "occ_thre"), "grid_ema_decay": ("sampler", "ema_decay"),
    "proposal_samples": ("sampler", "samples"), "proposal_nerf_samples": ("sampler", "nerf_samples"),
    "proposal_depth": ("sampler", "depth"), "proposal_width": ("sampler", "width"),
    "proposal_pos_freqs": ("sampler", "pos_freqs"), "proposal_sampling_type": ("sampler", "sampling_type"),
    "proposal_update_target": ("sampler", "update_target"), "proposal_update_steps": ("sampler", "update_steps"),
    "proposal_network": ("sampler", "network"),
}
#: Format-1 names that this release calls otherwise.
_FORMAT1_NAMES = {"proposal_loss_weight": "interlevel_weight"}


def _flat_names() -> Dict[str, Tuple[str, str, Tuple[str, ...]]]:
    """``flat name -> (component, field, kinds that have it)`` (kinds empty: every config has it)."""
    renamed = {target: flat for flat, target in _RENAMED.items()}
    names: Dict[str, Tuple[str, str, Tuple[str, ...]]] = {}
    parts = [(comp, "", cls) for comp, cls in _PLAIN.items()]
    parts += [(comp, kind, cls) for comp, table in (("field", FIELD_CONFIGS), ("sampler", SAMPLER_CONFIGS))
              for kind, cls in table.items()]
    for comp, kind, cls in parts:
        for f in dataclasses.fields(cls):
            flat = renamed.get((comp, f.name), f.name)
            seen_comp, seen_name, kinds = names.get(flat, (comp, f.name, ()))
            if (seen_comp, seen_name) != (comp, f.name):  # pragma: no cover - a naming mistake in this module
                raise AssertionError(f"flat name {flat!r} maps to {seen_comp}.{seen_name} and {comp}.{f.name}")
            names[flat] = (comp, f.name, kinds + ((kind,) if kind else ()))
    return names


#: Every flat override name -> ``(component, field, kinds)``: the component attribute of
#: :class:`TrainConfig`, the field's name there, and (fields and samplers) the kinds that have it.
FLAT_NAMES: Dict[str, Tuple[str, str, Tuple[str, ...]]] = _flat_names()


@dataclass
class TrainConfig:
    """Every setting of a training run, by component (see the module docstring)."""

    preset: str = "demo"
    backend: str = "warp"
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    field: FieldConfig = dataclasses.field(default_factory=NeRFFieldConfig)
    sampler: SamplerConfig = dataclasses.field(default_factory=HierarchicalConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)
    run: RuntimeConfig = dataclasses.field(default_factory=RuntimeConfig)

    def to_dict(self) -> dict:
        """JSON-ready, nested by component (format :data:`CONFIG_FORMAT`)."""
        d = {"format": CONFIG_FORMAT, "preset": self.preset, "backend": self.backend}
        for comp in ("data", "field", "sampler", "optim", "loss", "run"):
            d[comp] = getattr(self, comp).to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        """Inverse of :meth:`to_dict`; also reads the flat dictionaries of format 1 (earlier
        releases' ``config.json``). Unknown keys raise ``ValueError``."""
        if not isinstance(d, dict):
            raise TypeError(f"a config must be a dict, got {type(d).__name__}")
        fmt = d.get("format", 1)
        if fmt == 1:
            return _from_flat(d)
        if fmt != CONFIG_FORMAT:
            raise ValueError(f"config format {fmt!r} is not known to this release (it reads formats 1 and "
                             f"{CONFIG_FORMAT}); a newer nerfkern wrote it")
        unknown = sorted(set(d) - {"format", "preset", "backend", "data", "field", "sampler", "optim", "loss", "run"})
        if unknown:
            raise ValueError(f"unknown config keys: {unknown}")
        parts = {comp: c.from_dict(d.get(comp, {}), comp) for comp, c in _PLAIN.items()}
        for comp, table in (("field", FIELD_CONFIGS), ("sampler", SAMPLER_CONFIGS)):
            sub = d.get(comp, {})
            kind = sub.get("kind", None)
            if kind not in table:
                raise ValueError(f"config {comp}.kind must be one of {list(table)}, got {kind!r}")
            parts[comp] = table[kind].from_dict(sub, comp)
        return cls(preset=d.get("preset", "demo"), backend=d.get("backend", "warp"), **parts)


def _component(comp: str, value, table: Dict[str, type]):
    """A field or sampler override: a kind name (its defaults) or a component object."""
    if isinstance(value, str):
        from nerfkern._scalars import check_choice

        return table[check_choice(comp, value, tuple(table))]()
    if not isinstance(value, tuple(table.values())):
        raise TypeError(f"{comp} must be one of {list(table)} or a {' / '.join(c.__name__ for c in table.values())}, "
                        f"got {type(value).__name__}")
    return value


def _apply(cfg: TrainConfig, overrides: dict, *, strict: bool) -> TrainConfig:
    """``cfg`` with flat ``overrides`` set on their components. With ``strict`` an override of
    a part ``cfg`` does not have (``n_coarse`` with the occupancy-grid sampler) is a
    ``ValueError``; otherwise it is dropped (format-1 configs hold every part's settings)."""
    changes: Dict[str, dict] = {}
    for flat, value in overrides.items():
        if flat not in FLAT_NAMES:
            raise ValueError(f"unknown config key {flat!r}")
        comp, name, kinds = FLAT_NAMES[flat]
        part = getattr(cfg, comp)
        if kinds and part.kind not in kinds:
            if strict:
                raise ValueError(f"{flat} is a setting of the {' / '.join(kinds)} {comp}, but this configuration's "
                                 f"{comp} is {part.kind!r}")
            continue
        changes.setdefault(comp, {})[name] = value
    return dataclasses.replace(cfg, **{comp: dataclasses.replace(getattr(cfg, comp), **kw)
                                       for comp, kw in changes.items()})


def _from_flat(d: dict) -> TrainConfig:
    """A format-1 (flat) dictionary: its field and sampler kinds, then every other key on the
    component that has it (keys of the parts the run did not use had no effect: dropped)."""
    d = dict(d)
    d.pop("format", None)
    preset, backend = d.pop("preset", "demo"), d.pop("backend", "warp")
    field_kind, sampler_kind = d.pop("field", "nerf"), d.pop("sampler", "hierarchical")
    cfg = TrainConfig(preset=preset, backend=backend, field=_component("field", field_kind, FIELD_CONFIGS),
                      sampler=_component("sampler", sampler_kind, SAMPLER_CONFIGS))
    d = {_FORMAT1_NAMES.get(k, k): tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    return _apply(cfg, d, strict=False)


#: Named presets, each a composition of components.
PRESETS: Dict[str, TrainConfig] = {
    # For 2 CPU cores and the built-in 100x100 scene: one 4x64 network serves both passes
    # (Mip-NeRF style, its coarse outputs reused among the merged samples), bf16 autocast
    # for the MLP where the CPU or GPU has bf16 units (float32 elsewhere), 24 + 24 samples inside the scene box, 2500 steps of 1024 rays, training
    # capped at 240 s.
    "demo": TrainConfig(preset="demo"),
    # The paper's configuration, for a GPU: two 8x256 networks, 64 + 128 samples in [near, far].
    "vanilla": TrainConfig(
        preset="vanilla",
        data=DataConfig(aabb=None),
        field=NeRFFieldConfig(depth=8, width=256, skips=(4,), density_activation="relu", autocast_bf16=False),
        sampler=HierarchicalConfig(n_coarse=64, n_fine=128, fine_network=True),
        optim=OptimConfig(steps=200_000, batch_rays=4096, lr=5e-4, lr_final=5e-5),
        loss=LossConfig(coarse_weight=1.0),
        run=RuntimeConfig(threads=None, adaptive_threads=False, max_train_seconds=None, log_every=100,
                          checkpoint_every=10_000, eval_chunk=16384)),
    # Instant-NGP (Müller et al. 2022), sized for 2 CPU cores and the built-in scene: a hash
    # grid over the scene box (12 levels, F = 2, T = 2^16 rows per level, resolutions 16 to
    # 511, N_max = 512; 1,581,760 parameters in all), degree-4 spherical harmonics of the
    # direction, a 1 x 64 density and a 2 x 64 colour MLP (no biases; bf16 autocast where the
    # CPU multiplies bf16 natively, float32 elsewhere: emulated bf16 was 18x slower),
    # trunc_exp density; the occupancy grid (64^3 over the box, marching step 0.025,
    # refreshed from the density every 32 steps, EMA decay 0.8) with early ray termination
    # (transmittance < 1e-3), on white; Adam betas (0.9, 0.99), eps 1e-15 (fused), lr 1e-2
    # after a 100-step linear warm-up, decayed to 1e-3; 900 steps of 1024 rays; the thread
    # governor tries one thread at step 4 already, and probes less often while the other
    # thread count stays > 2x slower.
    "ngp": TrainConfig(
        preset="ngp",
        field=NGPFieldConfig(hash_levels=12, hash_log2_size=16, width=64, autocast_bf16="auto"),
        sampler=OccGridConfig(step_size=0.025, update_every=32, ema_decay=0.8, early_stop_eps=1e-3),
        optim=OptimConfig(steps=900, batch_rays=1024, lr=1e-2, lr_final=1e-3, lr_warmup_steps=100,
                          adam_betas=(0.9, 0.99), adam_eps=1e-15, adam_fused=True),
        run=RuntimeConfig(thread_first_probe=4, thread_probe_backoff=True, max_train_seconds=240.0)),
    # Mip-NeRF 360 / nerfstudio's nerfacto, sized for 2 CPU cores and unbounded scenes: the
    # cameras normalised into [-1, 1]^3 (normalize "poses"), the Instant-NGP field over the
    # L-inf contraction of that cube (12 levels, T = 2^16, resolutions 16 to 1024 over the
    # contracted [-2, 2]^3; float32 linear layers: bfloat16 autocast was about 2x slower per
    # step here on a CPU without bf16 units), the proposal sampler with two hash-grid
    # proposal networks (32 and 16 intervals, then 16 for the field) in nerfstudio's
    # uniform-then-disparity spacing over the dataset's [near, far], trained on nerfacc's
    # schedule over 200 steps, the interlevel loss (weight 1) and the distortion loss
    # (0.002); Adam as ngp's, 1500 steps of 1024 rays (lr 1e-2 after a 50-step warm-up, to
    # 1e-3), training capped at 300 s.
    "nerfacto": TrainConfig(
        preset="nerfacto",
        data=DataConfig(aabb=None, normalize="poses"),
        field=NGPFieldConfig(hash_levels=12, hash_log2_size=16, hash_max_resolution=1024.0, width=64,
                             autocast_bf16=False, contraction="inf"),
        sampler=ProposalConfig(samples=(32, 16), nerf_samples=16, sampling_type="piecewise", network="hashgrid",
                               update_steps=200),
        optim=OptimConfig(steps=1500, batch_rays=1024, lr=1e-2, lr_final=1e-3, lr_warmup_steps=50,
                          adam_betas=(0.9, 0.99), adam_eps=1e-15, adam_fused=True),
        loss=LossConfig(coarse_weight=0.0, interlevel_weight=1.0, distortion_weight=0.002),
        run=RuntimeConfig(thread_first_probe=4, thread_probe_backoff=True, max_train_seconds=300.0)),
    # 3D Gaussian splatting (Kerbl et al. 2023) with gsplat's default strategy, sized for 2
    # CPU cores and the built-in scene: 3000 random points in the scene box, SH degree 3 (one
    # band more every 100 steps), the original per-parameter learning rates (torch's fused
    # Adam), L1 + 0.2 D-SSIM, one training view per step; densification every 50 steps from
    # step 100 to 850 at a mean screen-space gradient above 0.0003 (gsplat's 0.0002 grew about
    # 24k Gaussians here, this about 17.5k, at the same test PSNR with 150 more steps), one
    # opacity reset at step 400, 1200 steps (at or above ngp's test PSNR with seeds 0-2, in
    # 0.87x the training CPU time of the 1050-step configuration before it), capped at 240 s.
    "splat": TrainConfig(
        preset="splat",
        field=GaussianFieldConfig(init_points=3000, sh_degree_interval=100),
        sampler=DefaultStrategyConfig(grow_grad2d=0.0003, refine_start_iter=100, refine_stop_iter=850,
                                      reset_every=400, refine_every=50),
        optim=OptimConfig(steps=1200, batch_rays=1, adam_fused=True),
        run=RuntimeConfig(adaptive_threads=False, max_train_seconds=240.0, log_every=10)),
    # Unit tests and smoke runs: 2x32 networks, 8 + 8 samples, 100 steps of 256 rays (fp32,
    # fixed threads: reproducible).
    "tiny": TrainConfig(
        preset="tiny",
        field=NeRFFieldConfig(depth=2, width=32, skips=(), pos_freqs=4, dir_freqs=2, autocast_bf16=False),
        sampler=HierarchicalConfig(n_coarse=8, n_fine=8, fine_network=True),
        optim=OptimConfig(steps=100, batch_rays=256, lr=1e-2, lr_final=1e-3),
        loss=LossConfig(coarse_weight=1.0),
        run=RuntimeConfig(adaptive_threads=False, max_train_seconds=None, log_every=5, eval_chunk=4096)),
}

def make_config(preset: str = "demo", **overrides) -> TrainConfig:
    """A :class:`TrainConfig` from a preset and overrides (``None`` values are ignored),
    checked with :func:`validate_config`.

    ``field`` / ``sampler`` (a kind name or a component object) and ``data`` / ``optim`` /
    ``loss`` / ``run`` (component objects) replace that part; a kind name equal to the
    preset's keeps the preset's settings. Every other keyword is a flat name
    (:data:`FLAT_NAMES`) set on its component.

    >>> make_config("ngp", steps=100).optim.steps
    100
    >>> make_config("demo", sampler="occgrid", grid_resolution=32).sampler
    OccGridConfig(resolution=32, levels=1, step_size=None, early_stop_eps=0.0001, alpha_thre=0.0, cone_angle=0.0, update_every=16, warmup_steps=256, occ_thre=0.01, ema_decay=0.95)
    """
    from nerfkern._scalars import check_choice

    check_choice("preset", preset, tuple(PRESETS))
    overrides = {k: v for k, v in overrides.items() if v is not None}
    cfg = copy.deepcopy(PRESETS[preset])  # the caller's own components, never the table's
    if "backend" in overrides:
        cfg = dataclasses.replace(cfg, backend=overrides.pop("backend"))
    for comp, table in (("field", FIELD_CONFIGS), ("sampler", SAMPLER_CONFIGS)):
        if comp in overrides:
            value = overrides.pop(comp)
            if not (isinstance(value, str) and value == getattr(cfg, comp).kind):
                cfg = dataclasses.replace(cfg, **{comp: _component(comp, value, table)})
    for comp, cls in _PLAIN.items():
        if comp in overrides:
            value = overrides.pop(comp)
            if not isinstance(value, cls):
                raise TypeError(f"{comp} must be a {cls.__name__}, got {type(value).__name__}")
            cfg = dataclasses.replace(cfg, **{comp: value})
    cfg = _apply(cfg, overrides, strict=True)
    validate_config(cfg)
    return cfg


def validate_config(cfg: TrainConfig) -> None:
    """Check every component of ``cfg``: ``TypeError``/``ValueError`` naming the setting."""
    C = _checks()
    if not isinstance(cfg, TrainConfig):
        raise TypeError(f"cfg must be a TrainConfig, got {type(cfg).__name__}")
    if not isinstance(cfg.preset, str):
        raise TypeError(f"preset must be a str, got {type(cfg.preset).__name__}")
    from .backend import BACKENDS

    C.check_choice("backend", cfg.backend, BACKENDS)
    for comp, cls in _PLAIN.items():
        if not isinstance(getattr(cfg, comp), cls):
            raise TypeError(f"{comp} must be a {cls.__name__}, got {type(getattr(cfg, comp)).__name__}")
    for comp, table in (("field", FIELD_CONFIGS), ("sampler", SAMPLER_CONFIGS)):
        if not isinstance(getattr(cfg, comp), tuple(table.values())):
            raise TypeError(f"{comp} must be one of {[c.__name__ for c in table.values()]}, "
                            f"got {type(getattr(cfg, comp)).__name__}")
    for comp in ("data", "field", "sampler", "optim", "loss", "run"):
        getattr(cfg, comp).validate()
    if getattr(cfg.field, "appearance_dim", 0) and isinstance(cfg.sampler, HierarchicalConfig):
        raise ValueError(f"appearance_dim={cfg.field.appearance_dim} needs a sampler that leaves the final pass to the "
                         "model (proposal or occgrid): the hierarchical sampler evaluates the colour itself, "
                         "without the image index")
    if isinstance(cfg.field, GaussianFieldConfig) != isinstance(cfg.sampler, DefaultStrategyConfig):
        raise ValueError(f"field {cfg.field.kind!r} and sampler {cfg.sampler.kind!r} do not go together: the "
                         "'gaussians' field is rasterized and densified by the 'default' strategy, which serves "
                         "no other field")
