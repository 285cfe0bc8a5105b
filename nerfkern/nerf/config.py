"""The configuration of a NeRF training run: :class:`TrainConfig`, the :data:`PRESETS` and
:func:`make_config`, which checks every field (:func:`validate_config`).

Importing this module imports neither torch nor Warp (the command line builds its parser
from :data:`PRESETS`); the checks load :mod:`nerfkern._checks` when they run.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Dict, Optional, Tuple

__all__ = ["TrainConfig", "PRESETS", "RUN_FIELDS", "SAMPLERS", "FIELDS", "make_config", "validate_config"]

#: The renderer's samplers (:data:`nerfkern.nerf.renderer.SAMPLERS`, here without torch).
SAMPLERS = ("hierarchical", "occgrid", "proposal")
#: The radiance fields: ``"nerf"`` (:class:`~nerfkern.nerf.model.NeRFMLP`) and ``"ngp"``
#: (:class:`~nerfkern.nerf.ngp.NGPField`).
FIELDS = ("nerf", "ngp")


@dataclass
class TrainConfig:
    """Every knob of a training run (a preset fills them; keywords override).

    Model: ``depth``/``width``/``skips``/``pos_freqs``/``dir_freqs``/``color_width``/
    ``density_activation`` of both networks (see :class:`~nerfkern.nerf.model.NeRFMLP`);
    ``fine_network=False`` shares one network between the passes; ``autocast_bf16`` runs
    the MLPs' linear layers in bfloat16.
    Field: ``field`` ``"nerf"`` (:class:`~nerfkern.nerf.model.NeRFMLP`, the fields above) or
    ``"ngp"`` (:class:`~nerfkern.nerf.ngp.NGPField` over the scene box, which it needs, as
    the occupancy grid does: ``aabb``, or the dataset's when ``aabb`` is None; hash
    grid of ``hash_levels`` levels of ``2**hash_log2_size`` rows of ``hash_features``
    features, resolutions ``hash_base_resolution`` to ``hash_max_resolution``, ``sh_degree``
    direction bands, hidden ``width``, ``density_bias``; ``depth``, ``skips``, ``pos_freqs``,
    ``dir_freqs``, ``color_width`` and ``density_activation`` are then not used).
    Rendering: ``n_coarse``, ``n_fine`` samples per ray; ``aabb`` scene box: ``"auto"``
    (the dataset's box, :attr:`BlenderDataset.aabb <nerfkern.nerf.data.BlenderDataset>`,
    when its transforms JSON records one), 6 numbers, or None (the dataset's near/far
    only); ``pdf_padding``.
    Sampler: ``sampler`` ``"hierarchical"`` (coarse strata + ``sample_pdf``) or
    ``"occgrid"`` (an occupancy grid over the scene box skips empty space, nerfacc-style: one
    pass of the coarse network at the visible marched samples; it needs a box: ``aabb``, or
    the dataset's when ``aabb`` is None; ``n_coarse``/``n_fine``
    and ``fine_network`` are then not used; see :mod:`nerfkern.nerf.renderer`), with
    ``grid_resolution``, ``grid_levels``, ``grid_step_size`` (None: box diagonal / 256),
    ``grid_early_stop_eps``, ``grid_alpha_thre``, ``grid_cone_angle``, and the training-time
    refresh from the network's density every ``grid_update_every`` steps (all cells during
    the first ``grid_warmup_steps``), threshold ``grid_occ_thre``, decay ``grid_ema_decay``.
    Optimisation: ``steps``, ``batch_rays``, ``lr`` -> ``lr_final`` (exponential, after a
    linear warm-up from ``lr / 100`` over ``lr_warmup_steps``), Adam
    ``adam_eps``, ``adam_betas``, ``adam_fused`` (torch's fused Adam kernel: one pass over every
    parameter, for large hash tables), ``coarse_weight``, ``distortion_weight``, ``opacity_weight``.
    Run: ``seed``, ``threads`` (``torch.set_num_threads``), ``adaptive_threads`` (let a
    :class:`~nerfkern.nerf.runtime.ThreadGovernor` drop to one thread while that is
    faster; ``thread_first_probe``: the step of its first trial of the other thread count,
    None: its default, step 100; ``thread_probe_backoff``: its ``backoff``), ``max_train_seconds`` (stop training when exceeded; None: no limit),
    ``log_every``, ``checkpoint_every`` (0: only at the end), ``eval_chunk`` rays per chunk
    at evaluation, ``eval_views`` (None: the whole test split), ``downscale`` of the images.

    Proposal sampler (``sampler="proposal"``: Mip-NeRF 360 / nerfacto; proposal density
    networks place the samples of one pass of the coarse network, in ``[near, far]`` or the
    box's per-ray bounds; ``n_coarse``/``n_fine``/``fine_network`` not used;
    :mod:`nerfkern.nerf.proposal`): one :class:`~nerfkern.nerf.proposal.DensityMLP`
    (``proposal_depth`` x ``proposal_width``, ``proposal_pos_freqs``) per entry of
    ``proposal_samples`` (intervals per ray at each level), ``proposal_nerf_samples`` final
    intervals per ray, ``proposal_sampling_type`` ``"uniform"`` or ``"lindisp"``; the
    interlevel loss, weight ``proposal_loss_weight``, on the steps of nerfacc's
    ``get_proposal_requires_grad_fn(proposal_update_target, proposal_update_steps)``.
    """

    preset: str = "demo"
    backend: str = "warp"
    # model (the defaults are the demo preset)
    depth: int = 4
    width: int = 64
    skips: Tuple[int, ...] = (2,)
    pos_freqs: int = 10
    dir_freqs: int = 4
    color_width: Optional[int] = None
    density_activation: str = "softplus"
    fine_network: bool = False
    autocast_bf16: bool = True
    # field
    field: str = "nerf"
    hash_levels: int = 16
    hash_features: int = 2
    hash_log2_size: int = 17
    hash_base_resolution: int = 16
    hash_max_resolution: float = 512.0
    sh_degree: int = 4
    density_bias: float = -1.0
    # rendering
    n_coarse: int = 24
    n_fine: int = 24
    aabb: Optional[object] = "auto"
    pdf_padding: float = 1e-5
    # sampler
    sampler: str = "hierarchical"
    grid_resolution: int = 64
    grid_levels: int = 1
    grid_step_size: Optional[float] = None
    grid_early_stop_eps: float = 1e-4
    grid_alpha_thre: float = 0.0
    grid_cone_angle: float = 0.0
    grid_update_every: int = 16
    grid_warmup_steps: int = 256
    grid_occ_thre: float = 0.01
    grid_ema_decay: float = 0.95
    proposal_samples: Tuple[int, ...] = (64,)
    proposal_nerf_samples: int = 32
    proposal_depth: int = 2
    proposal_width: int = 32
    proposal_pos_freqs: int = 5
    proposal_sampling_type: str = "uniform"
    proposal_loss_weight: float = 1.0
    proposal_update_target: float = 5.0
    proposal_update_steps: int = 1000
    # optimisation
    steps: int = 2500
    batch_rays: int = 1024
    lr: float = 5e-3
    lr_final: float = 5e-4
    adam_eps: float = 1e-8
    adam_betas: Tuple[float, float] = (0.9, 0.999)
    adam_fused: bool = False
    lr_warmup_steps: int = 0
    coarse_weight: float = 0.1
    distortion_weight: float = 0.0
    opacity_weight: float = 0.0
    # run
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
    downscale: int = 1

    def to_dict(self) -> dict:
        """The fields as JSON-ready values (tuples as lists)."""
        d = dataclasses.asdict(self)
        d["skips"] = list(self.skips)
        d["adam_betas"] = list(self.adam_betas)
        d["aabb"] = self.aabb if self.aabb is None or isinstance(self.aabb, str) else list(self.aabb)
        d["proposal_samples"] = list(self.proposal_samples)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown config keys: {unknown}")
        d = dict(d)
        if "skips" in d:
            d["skips"] = tuple(d["skips"])
        if "adam_betas" in d:
            d["adam_betas"] = tuple(d["adam_betas"])
        if d.get("aabb") is not None and not isinstance(d["aabb"], str):
            d["aabb"] = tuple(d["aabb"])
        if "proposal_samples" in d:
            d["proposal_samples"] = tuple(d["proposal_samples"])
        return cls(**d)


#: Named presets: overrides of :class:`TrainConfig`'s defaults.
PRESETS: Dict[str, dict] = {
    # For 2 CPU cores and the built-in 100x100 scene: the defaults of TrainConfig. One 4x64
    # network serves both passes (Mip-NeRF style, its coarse outputs reused among the merged
    # samples), bf16 autocast for the MLP, 24 + 24 samples inside the scene box, 2500 steps
    # of 1024 rays, training capped at 240 s.
    "demo": dict(),
    # The paper's configuration, for a GPU: two 8x256 networks, 64 + 128 samples in [near, far].
    "vanilla": dict(depth=8, width=256, skips=(4,), density_activation="relu", fine_network=True, autocast_bf16=False,
                    n_coarse=64, n_fine=128, aabb=None, steps=200_000, batch_rays=4096, lr=5e-4, lr_final=5e-5,
                    coarse_weight=1.0, threads=None, adaptive_threads=False, max_train_seconds=None, log_every=100,
                    checkpoint_every=10_000, eval_chunk=16384),
    # Instant-NGP (Müller et al. 2022), sized for 2 CPU cores and the built-in scene: a hash
    # grid over the scene box (12 levels, F = 2, T = 2^16 rows per level, resolutions 16 to
    # 511, N_max = 512; 1,581,760 parameters in all), degree-4 spherical harmonics of the
    # direction, a 1 x 64 density and a 2 x 64 colour MLP (no biases, bf16 autocast),
    # trunc_exp density; the occupancy grid (64^3 over the box, marching step 0.025,
    # refreshed from the density every 32 steps, EMA decay 0.8) with early ray termination
    # (transmittance < 1e-3), on white; Adam betas (0.9, 0.99), eps 1e-15 (fused), lr 1e-2
    # after a 100-step linear warm-up, decayed to 1e-3; 900 steps of 1024 rays; the thread
    # governor tries one thread at step 4 already, and probes less often while the other
    # thread count stays > 2x slower.
    "ngp": dict(field="ngp", sampler="occgrid", hash_levels=12, hash_log2_size=16, width=64, autocast_bf16=True,
                grid_step_size=0.025, grid_update_every=32, grid_ema_decay=0.8, grid_early_stop_eps=1e-3,
                adam_betas=(0.9, 0.99), adam_eps=1e-15, adam_fused=True, lr=1e-2, lr_final=1e-3,
                lr_warmup_steps=100, steps=900, batch_rays=1024, thread_first_probe=4, thread_probe_backoff=True,
                max_train_seconds=240.0),
    # Unit tests and smoke runs: 2x32 networks, 8 + 8 samples, 100 steps of 256 rays (fp32,
    # fixed threads: reproducible).
    "tiny": dict(depth=2, width=32, skips=(), pos_freqs=4, dir_freqs=2, fine_network=True, autocast_bf16=False,
                 n_coarse=8, n_fine=8, steps=100, batch_rays=256, lr=1e-2, lr_final=1e-3, coarse_weight=1.0,
                 adaptive_threads=False, max_train_seconds=None, log_every=5, eval_chunk=4096),
}

#: Fields that a resumed run takes from the caller's configuration (the rest: from the checkpoint).
RUN_FIELDS = ("steps", "backend", "threads", "adaptive_threads", "max_train_seconds", "log_every", "checkpoint_every",
              "eval_chunk", "eval_views", "thread_first_probe", "thread_probe_backoff")


def make_config(preset: str = "demo", **overrides) -> TrainConfig:
    """A :class:`TrainConfig` from a preset name and keyword overrides (``None`` values are
    ignored), checked with :func:`validate_config`."""
    from nerfkern._checks import check_choice

    check_choice("preset", preset, tuple(PRESETS))
    values = {**PRESETS[preset], **{k: v for k, v in overrides.items() if v is not None}}
    cfg = TrainConfig(preset=preset, **values)
    validate_config(cfg)
    return cfg


def validate_config(cfg: TrainConfig) -> None:
    """Check every field of ``cfg``: ``TypeError``/``ValueError`` naming the field."""
    from nerfkern._checks import check_bool, check_choice, check_int, check_real

    from .backend import check_backend
    from .bounds import check_aabb
    from .model import DENSITY_ACTIVATIONS

    if not isinstance(cfg, TrainConfig):
        raise TypeError(f"cfg must be a TrainConfig, got {type(cfg).__name__}")
    if not isinstance(cfg.preset, str):
        raise TypeError(f"preset must be a str, got {type(cfg.preset).__name__}")
    for name in ("depth", "width", "steps", "batch_rays", "log_every", "eval_chunk", "downscale"):
        check_int(name, getattr(cfg, name), ge=1)
    check_int("n_coarse", cfg.n_coarse, ge=2)
    for name in ("n_fine", "pos_freqs", "dir_freqs", "checkpoint_every", "seed", "lr_warmup_steps"):
        check_int(name, getattr(cfg, name), ge=0)
    for name in ("threads", "eval_views", "color_width", "thread_first_probe"):
        if getattr(cfg, name) is not None:
            check_int(name, getattr(cfg, name), ge=1)
    if isinstance(cfg.skips, (str, bytes)) or not isinstance(cfg.skips, (tuple, list)):
        raise TypeError(f"skips must be a sequence of ints, got {type(cfg.skips).__name__}")
    for k, s in enumerate(cfg.skips):
        check_int(f"skips[{k}]", s, ge=0)
    check_backend(cfg.backend)
    check_choice("density_activation", cfg.density_activation, DENSITY_ACTIVATIONS)
    check_choice("field", cfg.field, FIELDS)
    check_int("hash_levels", cfg.hash_levels, ge=1)
    check_int("hash_features", cfg.hash_features, ge=1)
    check_int("hash_log2_size", cfg.hash_log2_size, ge=0, le=30)
    check_int("hash_base_resolution", cfg.hash_base_resolution, ge=1)
    check_real("hash_max_resolution", cfg.hash_max_resolution, ge=cfg.hash_base_resolution, finite=True)
    check_int("sh_degree", cfg.sh_degree, ge=1, le=4)
    check_real("density_bias", cfg.density_bias, finite=True)
    if isinstance(cfg.adam_betas, (str, bytes)) or not isinstance(cfg.adam_betas, (tuple, list)) \
            or len(cfg.adam_betas) != 2:
        raise TypeError(f"adam_betas must be 2 numbers, got {cfg.adam_betas!r}")
    for k, b in enumerate(cfg.adam_betas):
        check_real(f"adam_betas[{k}]", b, ge=0, lt=1)
    for name in ("fine_network", "autocast_bf16", "adaptive_threads", "adam_fused", "thread_probe_backoff"):
        check_bool(name, getattr(cfg, name))
    for name in ("lr", "lr_final", "adam_eps"):
        check_real(name, getattr(cfg, name), gt=0, finite=True)
    for name in ("coarse_weight", "distortion_weight", "opacity_weight", "pdf_padding"):
        check_real(name, getattr(cfg, name), ge=0, finite=True)
    if cfg.max_train_seconds is not None:
        check_real("max_train_seconds", cfg.max_train_seconds, gt=0)
    check_choice("sampler", cfg.sampler, SAMPLERS)
    for name in ("grid_resolution", "grid_levels", "grid_update_every"):
        check_int(name, getattr(cfg, name), ge=1)
    check_int("grid_warmup_steps", cfg.grid_warmup_steps, ge=0)
    if cfg.grid_step_size is not None:
        check_real("grid_step_size", cfg.grid_step_size, gt=0, finite=True)
    for name in ("grid_early_stop_eps", "grid_alpha_thre", "grid_occ_thre", "grid_ema_decay"):
        check_real(name, getattr(cfg, name), ge=0, le=1)
    check_real("grid_cone_angle", cfg.grid_cone_angle, ge=0, finite=True)
    _validate_proposal(cfg)
    if isinstance(cfg.aabb, str):
        if cfg.aabb != "auto":
            raise ValueError(f"aabb must be 'auto', None or 6 numbers, got {cfg.aabb!r}")
    elif cfg.aabb is not None:
        check_aabb("aabb", cfg.aabb)


def _validate_proposal(cfg: TrainConfig) -> None:
    """The proposal sampler's fields (checked whatever the sampler, like the grid's)."""
    from nerfkern._checks import check_choice, check_int, check_real

    ps = cfg.proposal_samples
    if isinstance(ps, (str, bytes)) or not isinstance(ps, (tuple, list)):
        raise TypeError(f"proposal_samples must be a sequence of ints, got {type(ps).__name__}")
    if len(ps) == 0:
        raise ValueError("proposal_samples must hold one sample count per proposal network (>= 1), got []")
    for k, n in enumerate(ps):
        check_int(f"proposal_samples[{k}]", n, ge=1)
    for name in ("proposal_nerf_samples", "proposal_depth", "proposal_width", "proposal_update_steps"):
        check_int(name, getattr(cfg, name), ge=1)
    check_int("proposal_pos_freqs", cfg.proposal_pos_freqs, ge=0)
    check_choice("proposal_sampling_type", cfg.proposal_sampling_type, ("uniform", "lindisp"))
    for name in ("proposal_loss_weight", "proposal_update_target"):
        check_real(name, getattr(cfg, name), ge=0, finite=True)
