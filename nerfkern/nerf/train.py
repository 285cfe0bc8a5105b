"""Training and evaluation of a NeRF on a Blender-format dataset, on nerfkern's ops.

:func:`train` runs the whole job into a run folder::

    <out_dir>/<name>/
        config.json          the resolved configuration
        checkpoint.pt        networks, optimiser, scheduler, step, RNG states, history
        history.json         training curve: step, loss, PSNR, learning rate, wall time
        training_curve.png   loss and PSNR against the step
        metrics.json         per-view and mean PSNR / SSIM (and depth error) on the test split,
                             timings (s) and iteration speed
        test/r_<k>.png       ground truth | prediction | depth, side by side

Training: Adam, learning rate decayed exponentially from ``lr`` to ``lr_final`` over
``steps``; each step a batch of ``batch_rays`` rays drawn uniformly (with replacement) from
all training pixels whose ray meets the scene box (with ``aabb`` set; the others render as
pure background whatever the networks do, so they add a constant to the loss and nothing
to its gradient); loss ``coarse_weight * MSE(coarse) + MSE(fine)`` plus the optional
``distortion_weight * mean(distortion)`` (Mip-NeRF 360) and ``opacity_weight *
mean(opacity)`` (an L1 penalty on each ray's accumulated opacity, against floaters).

Presets (:data:`PRESETS`): ``demo`` sized for a 2-core laptop CPU (a few minutes on the
built-in 100x100 scene) and ``vanilla`` (the paper: 8x256 networks, 64 + 128 samples,
4096-ray batches, for a GPU).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from .data import BlenderDataset, load_blender
from .metrics import mse_to_psnr, psnr, ssim
from .model import DENSITY_ACTIVATIONS, NeRFMLP, count_parameters
from .renderer import BACKENDS, NeRFRenderer

__all__ = ["TrainConfig", "PRESETS", "make_config", "build_renderer", "train", "evaluate", "TrainResult", "ThreadGovernor",
           "builtin_scene_aabb", "resolve_aabb", "tune_allocator"]


def builtin_scene_aabb(margin: float = 0.05) -> Tuple[float, ...]:
    """The axis-aligned bounding box of the built-in scene's objects, grown by ``margin``.

    Computed from :func:`nerfkern.nerf.scene.describe_scene` (spheres, the yawed box, the
    capped cylinder), so it follows the scene's definition. Returns
    ``(xmin, ymin, zmin, xmax, ymax, zmax)``.
    """
    from .scene import describe_scene

    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for obj in describe_scene():
        if obj["type"] == "sphere":
            c, r = np.asarray(obj["center"]), obj["radius"]
            a, b = c - r, c + r
        elif obj["type"] == "box":
            c, h, yaw = np.asarray(obj["center"]), np.asarray(obj["half_extents"]), obj["yaw"]
            cs, sn = abs(math.cos(yaw)), abs(math.sin(yaw))
            ext = np.array([cs * h[0] + sn * h[1], sn * h[0] + cs * h[1], h[2]])
            a, b = c - ext, c + ext
        elif obj["type"] == "cylinder":
            cxy, r = np.asarray(obj["center_xy"]), obj["radius"]
            a = np.array([cxy[0] - r, cxy[1] - r, obj["z0"]])
            b = np.array([cxy[0] + r, cxy[1] + r, obj["z1"]])
        else:  # pragma: no cover - describe_scene lists only these
            raise ValueError(f"unknown object type {obj['type']!r}")
        lo, hi = np.minimum(lo, a), np.maximum(hi, b)
    return tuple(float(v) for v in np.concatenate([lo - margin, hi + margin]))


def resolve_aabb(aabb, data) -> Optional[Tuple[float, ...]]:
    """``"auto"`` -> the built-in scene's box if ``data`` holds that scene (its marker file
    ``nerfkern_scene.json``), else None; a 6-tuple or None is returned as is."""
    if isinstance(aabb, str):
        if aabb != "auto":
            raise ValueError(f"aabb must be 'auto', None or 6 numbers, got {aabb!r}")
        return builtin_scene_aabb() if (Path(data) / "nerfkern_scene.json").is_file() else None
    return None if aabb is None else tuple(float(v) for v in aabb)


def tune_allocator() -> bool:
    """Keep large freed blocks in glibc's heap instead of unmapping them (Linux/glibc only).

    By default glibc serves allocations of 32 MiB or more with fresh ``mmap`` pages and
    returns them on free, so every large activation of a training step is page-faulted
    again on first write (~5 GB/s instead of ~25 GB/s). Raising ``M_MMAP_THRESHOLD`` and
    ``M_TRIM_THRESHOLD`` to 1 GiB lets the pages be reused: measured 499 -> 372 ms per demo
    step. Process-wide; returns False where it does not apply. Set
    ``NERFKERN_TUNE_MALLOC=0`` to skip it.
    """
    if os.environ.get("NERFKERN_TUNE_MALLOC", "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3
        return bool(libc.mallopt(m_mmap_threshold, 1 << 30)) and bool(libc.mallopt(m_trim_threshold, 1 << 30))
    except (OSError, AttributeError):
        return False


@dataclass
class TrainConfig:
    """Every knob of a training run (a preset fills them; keywords override).

    Model: ``depth``/``width``/``skips``/``pos_freqs``/``dir_freqs``/``color_width``/
    ``density_activation`` of both networks (see :class:`~nerfkern.nerf.model.NeRFMLP`);
    ``fine_network=False`` shares one network between the passes.
    Rendering: ``n_coarse``, ``n_fine`` samples per ray; ``aabb`` scene box (None: the
    dataset's near/far only); ``pdf_padding``.
    Optimisation: ``steps``, ``batch_rays``, ``lr`` -> ``lr_final`` (exponential), Adam
    ``adam_eps``, ``coarse_weight``, ``distortion_weight``, ``opacity_weight``.
    Run: ``seed``, ``threads`` (``torch.set_num_threads``), ``adaptive_threads`` (let a
    :class:`ThreadGovernor` drop to one thread while that is faster, e.g. when another
    process occupies a core), ``max_train_seconds`` (stop
    training early when exceeded, e.g. to bound a demo's time; None: no limit),
    ``log_every``, ``checkpoint_every`` (0: only at the end), ``eval_chunk`` rays per chunk
    at evaluation, ``eval_views`` (None: the whole test split), ``downscale`` of the images.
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
    # rendering
    n_coarse: int = 24
    n_fine: int = 24
    aabb: Optional[object] = "auto"
    pdf_padding: float = 1e-5
    # optimisation
    steps: int = 2500
    batch_rays: int = 1024
    lr: float = 5e-3
    lr_final: float = 5e-4
    adam_eps: float = 1e-8
    coarse_weight: float = 0.1
    distortion_weight: float = 0.0
    opacity_weight: float = 0.0
    # run
    seed: int = 0
    threads: Optional[int] = 2
    adaptive_threads: bool = True
    max_train_seconds: Optional[float] = 240.0
    log_every: int = 10
    checkpoint_every: int = 0
    eval_chunk: int = 8192
    eval_views: Optional[int] = None
    downscale: int = 1

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["skips"] = list(self.skips)
        d["aabb"] = self.aabb if self.aabb is None or isinstance(self.aabb, str) else list(self.aabb)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown config keys: {unknown}")
        d = dict(d)
        if "skips" in d:
            d["skips"] = tuple(d["skips"])
        if d.get("aabb") is not None and not isinstance(d["aabb"], str):
            d["aabb"] = tuple(d["aabb"])
        return cls(**d)


#: Named presets: overrides of :class:`TrainConfig`'s defaults.
PRESETS: Dict[str, dict] = {
    # Sized for 5 minutes on 2 CPU cores (built-in 100x100 scene): the defaults of TrainConfig.
    # One 4x64 network serves both passes (Mip-NeRF style, its coarse outputs reused among the
    # merged samples), bf16 autocast for the MLP, 24 + 24 samples inside the scene box,
    # 2500 steps of 1024 rays, training capped at 240 s.
    "demo": dict(),
    # The paper's configuration, for a GPU: two 8x256 networks, 64 + 128 samples in [near, far].
    "vanilla": dict(depth=8, width=256, skips=(4,), density_activation="relu", fine_network=True, autocast_bf16=False,
                    n_coarse=64, n_fine=128, aabb=None, steps=200_000, batch_rays=4096, lr=5e-4, lr_final=5e-5,
                    coarse_weight=1.0, threads=None, adaptive_threads=False, max_train_seconds=None, log_every=100,
                    checkpoint_every=10_000, eval_chunk=16384),
    # A few seconds: unit tests and smoke runs (fp32, fixed threads: reproducible).
    "tiny": dict(depth=2, width=32, skips=(), pos_freqs=4, dir_freqs=2, fine_network=True, autocast_bf16=False,
                 n_coarse=8, n_fine=8, steps=100, batch_rays=256, lr=1e-2, lr_final=1e-3, coarse_weight=1.0,
                 adaptive_threads=False, max_train_seconds=None, log_every=5, eval_chunk=4096),
}


def make_config(preset: str = "demo", **overrides) -> TrainConfig:
    """A :class:`TrainConfig` from a preset name and keyword overrides (``None`` values are ignored)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    values = {**PRESETS[preset], **{k: v for k, v in overrides.items() if v is not None}}
    cfg = TrainConfig(preset=preset, **values)
    _validate(cfg)
    return cfg


def _validate(cfg: TrainConfig) -> None:
    def pos_int(name, low=1):
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, int):
            raise TypeError(f"{name} must be an int, got {type(v).__name__}")
        if v < low:
            raise ValueError(f"{name} must be >= {low}, got {v}")

    for name in ("depth", "width", "steps", "batch_rays", "log_every", "eval_chunk", "downscale"):
        pos_int(name)
    pos_int("n_coarse", 2)
    for name in ("n_fine", "pos_freqs", "dir_freqs", "checkpoint_every", "seed"):
        pos_int(name, 0)
    if cfg.backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {cfg.backend!r}")
    if cfg.density_activation not in DENSITY_ACTIVATIONS:
        raise ValueError(f"density_activation must be one of {DENSITY_ACTIVATIONS}, got {cfg.density_activation!r}")
    for name in ("lr", "lr_final", "adam_eps"):
        v = getattr(cfg, name)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not (v > 0 and math.isfinite(v)):
            raise ValueError(f"{name} must be a positive number, got {v!r}")
    for name in ("coarse_weight", "distortion_weight", "opacity_weight", "pdf_padding"):
        v = getattr(cfg, name)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not (v >= 0 and math.isfinite(v)):
            raise ValueError(f"{name} must be a number >= 0, got {v!r}")
    if cfg.threads is not None:
        pos_int("threads")
    if cfg.eval_views is not None:
        pos_int("eval_views")
    if cfg.max_train_seconds is not None and not cfg.max_train_seconds > 0:
        raise ValueError(f"max_train_seconds must be > 0 or None, got {cfg.max_train_seconds!r}")
    if isinstance(cfg.aabb, str):
        if cfg.aabb != "auto":
            raise ValueError(f"aabb must be 'auto', None or 6 numbers, got {cfg.aabb!r}")
    elif cfg.aabb is not None and (len(cfg.aabb) != 6 or not all(a < b for a, b in zip(cfg.aabb[:3], cfg.aabb[3:]))):
        raise ValueError(f"aabb must be 6 numbers (xmin, ymin, zmin, xmax, ymax, zmax) with min < max, got {cfg.aabb}")


def build_renderer(cfg: TrainConfig, near: float, far: float, aabb=None) -> NeRFRenderer:
    """The networks and the hierarchical renderer of a configuration (seeded by the caller).

    ``aabb`` overrides ``cfg.aabb`` (pass the resolved box when ``cfg.aabb == "auto"``).
    """
    box = aabb if aabb is not None else (None if isinstance(cfg.aabb, str) else cfg.aabb)
    def net():
        return NeRFMLP(depth=cfg.depth, width=cfg.width, skips=cfg.skips, pos_freqs=cfg.pos_freqs,
                       dir_freqs=cfg.dir_freqs, color_width=cfg.color_width,
                       density_activation=cfg.density_activation, encoding_backend=cfg.backend,
                       autocast_bf16=cfg.autocast_bf16)

    coarse = net()
    fine = net() if cfg.fine_network and cfg.n_fine > 0 else None
    return NeRFRenderer(coarse, fine, n_coarse=cfg.n_coarse, n_fine=cfg.n_fine, near=near, far=far, aabb=box,
                        backend=cfg.backend, pdf_padding=cfg.pdf_padding)


#: Fields that a resumed run takes from the caller's configuration (the rest: from the checkpoint).
_RUN_FIELDS = ("steps", "backend", "threads", "adaptive_threads", "max_train_seconds", "log_every", "checkpoint_every", "eval_chunk",
               "eval_views")


class ThreadGovernor:
    """Chooses between ``threads`` and 1 torch thread, step by step, by measured step time.

    With two cores and another busy process, torch's OpenMP threads spin against it: the
    demo's MLP step measured 432 ms with 2 threads against 47 ms with 1 (25 ms with 2 on a
    quiet machine). The governor keeps the median of the last ``window`` step times of each choice,
    re-times the other choice for two steps every ``probe_every`` steps (sooner after three
    steps in a row slower than twice the current median) and uses the faster. Results
    do not depend on the thread count beyond floating-point summation order.
    """

    def __init__(self, threads: int, probe_every: int = 100, window: int = 3) -> None:
        self.options = [threads, 1] if threads > 1 else [threads]
        self.probe_every = probe_every
        self.window = window
        self.times: Dict[int, List[float]] = {t: [] for t in self.options}
        self.current = self.options[0]
        self.switches = 0
        self._step = 0
        self._last_probe = 0
        self._probe_left = 0
        self._slow = 0
        self._used = self.current

    def median_ms(self, t: int) -> Optional[float]:
        v = sorted(self.times[t][-self.window:])
        return 1e3 * v[len(v) // 2] if v else None

    def before_step(self) -> int:
        """Pick (and apply with ``torch.set_num_threads``) the thread count of the next step."""
        self._step += 1
        other = [t for t in self.options if t != self.current]
        if other and self._probe_left == 0 and self._step > 3 and (
                self._step - self._last_probe >= self.probe_every or self._slow >= 3):
            self._probe_left, self._last_probe, self._slow = 2, self._step, 0
        use = other[0] if other and self._probe_left > 0 else self.current
        if self._probe_left > 0:
            self._probe_left -= 1
        if torch.get_num_threads() != use:
            torch.set_num_threads(use)
        self._used = use
        return use

    def after_step(self, seconds: float) -> None:
        if self._step <= 1:  # the first step pays one-time costs
            return
        med = self.median_ms(self._used)
        self.times[self._used].append(seconds)
        if self._used == self.current and med is not None:
            self._slow = self._slow + 1 if 1e3 * seconds > 2.0 * med else 0
        if len(self.options) > 1 and all(self.times[t] for t in self.options) and self._probe_left == 0:
            best = min(self.options, key=lambda t: self.median_ms(t))
            if best != self.current:
                self.current = best
                self.switches += 1


@dataclass
class TrainResult:
    """What :func:`train` returns: the run folder, the final metrics and the history."""

    run_dir: Path
    metrics: dict
    history: List[dict] = field(default_factory=list)
    renderer: Optional[NeRFRenderer] = None


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def _lr_at(cfg: TrainConfig, step: int) -> float:
    return cfg.lr * (cfg.lr_final / cfg.lr) ** (min(step, cfg.steps) / cfg.steps)


def _training_rays(ds: BlenderDataset, renderer: NeRFRenderer) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """All training rays ``(rays_o, rays_d, rgb)`` ``[M, 3]`` each, restricted to rays that hit the box."""
    rays_o, rays_d = ds.rays()
    rays_o, rays_d, rgb = rays_o.reshape(-1, 3), rays_d.reshape(-1, 3), ds.images.reshape(-1, 3)
    _, _, hit = renderer.ray_bounds(rays_o, rays_d)
    if not bool(hit.all()):
        idx = hit.nonzero()[:, 0]
        rays_o, rays_d, rgb = rays_o[idx], rays_d[idx], rgb[idx]
    return rays_o.contiguous(), rays_d.contiguous(), rgb.contiguous()


def _atomic_save(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def train(
    data,
    cfg: Optional[TrainConfig] = None,
    *,
    out_dir="runs",
    name: Optional[str] = None,
    resume: bool = False,
    progress: bool = True,
    evaluate_after: bool = True,
    stop_at: Optional[int] = None,
    log: Callable[[str], None] = print,
) -> TrainResult:
    """Train a NeRF on the Blender-format dataset at ``data``, then evaluate it on the test split.

    Args:
        data: dataset root (``transforms_{train,test}.json`` + images).
        cfg: configuration (default: the ``demo`` preset).
        out_dir: parent of the run folder.
        name: run folder name (default ``<preset>-<backend>-<timestamp>``).
        resume: continue from ``<run folder>/checkpoint.pt`` (``name`` must be given; without
            ``resume``, a folder that already holds a checkpoint is refused). The
            model, rendering and loss settings come from the checkpoint; ``steps``,
            ``backend``, ``threads``, ``max_train_seconds``, ``log_every``,
            ``checkpoint_every``, ``eval_chunk`` and ``eval_views`` from ``cfg`` when given
            (so ``steps`` can be raised to train on).
        progress: show a tqdm progress bar (loss and PSNR).
        evaluate_after: evaluate on the test split and write images and metrics.
        stop_at: end this call after this step (checkpoint written), as if interrupted; the
            schedule still spans ``cfg.steps``, and ``resume=True`` continues from there.
        log: where one-line messages go.

    Returns:
        :class:`TrainResult` with the run folder and the metrics (``metrics.json``'s content).
    """
    t_start = time.perf_counter()
    given = cfg
    cfg = cfg or make_config("demo")
    _validate(cfg)
    out_dir = Path(out_dir)
    if resume:
        if not name:
            raise ValueError("resume=True needs the run name (the folder under out_dir holding checkpoint.pt)")
        run_dir = out_dir / name
        ckpt_path = run_dir / "checkpoint.pt"
        if not ckpt_path.is_file():
            raise FileNotFoundError(f"cannot resume: {ckpt_path} does not exist")
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        cfg = TrainConfig.from_dict(ckpt["config"])
        if given is not None:  # the model, rendering and loss come from the checkpoint; how to run, from the caller
            cfg = dataclasses.replace(cfg, **{k: getattr(given, k) for k in _RUN_FIELDS})
        if cfg.steps < ckpt["step"]:
            raise ValueError(f"cannot resume to steps={cfg.steps}: the checkpoint is already at step {ckpt['step']}")
    else:
        ckpt = None
        name = name or f"{cfg.preset}-{cfg.backend}-{time.strftime('%Y%m%d-%H%M%S')}"
        run_dir = out_dir / name
        if (run_dir / "checkpoint.pt").exists():
            raise FileExistsError(f"{run_dir} already holds a run (checkpoint.pt): resume it, or choose another name")
    run_dir.mkdir(parents=True, exist_ok=True)

    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)

    t0 = time.perf_counter()
    train_ds = load_blender(data, "train", downscale=cfg.downscale)
    t_load = time.perf_counter() - t0
    aabb = resolve_aabb(cfg.aabb, data)
    renderer = build_renderer(cfg, train_ds.near, train_ds.far, aabb)
    params = list(renderer.parameters())
    optimizer = torch.optim.Adam(params, lr=cfg.lr, eps=cfg.adam_eps)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: _lr_at(cfg, s) / cfg.lr)
    rays_o, rays_d, rgb = _training_rays(train_ds, renderer)
    gen = torch.Generator().manual_seed(cfg.seed)
    history: List[dict] = []
    step = 0
    train_time = 0.0
    if ckpt is not None:
        renderer.load_state_dict(ckpt["renderer"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        gen.set_state(ckpt["generator"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        np.random.set_state(ckpt["rng"]["numpy"])
        random.setstate(ckpt["rng"]["python"])
        step, history, train_time = ckpt["step"], ckpt["history"], ckpt.get("train_time", 0.0)
        log(f"resumed {run_dir} at step {step}")
    _write_json(run_dir / "config.json", cfg.to_dict())
    n_params = count_parameters(renderer)
    log(f"run folder: {run_dir}")
    log(f"training {cfg.preset} on {data}: {len(train_ds)} views {train_ds.width}x{train_ds.height}, "
        f"{rays_o.shape[0]} rays in the scene box, {n_params} parameters, backend={cfg.backend}, "
        f"{cfg.n_coarse}+{cfg.n_fine} samples, {cfg.steps} steps x {cfg.batch_rays} rays")

    def save_checkpoint():
        _atomic_save({"config": cfg.to_dict(), "renderer": renderer.state_dict(), "optimizer": optimizer.state_dict(),
                      "scheduler": scheduler.state_dict(), "generator": gen.get_state(), "rng": _rng_state(),
                      "step": step, "history": history, "train_time": train_time}, run_dir / "checkpoint.pt")

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.steps, initial=step, desc="train", dynamic_ncols=True, leave=True)
    stopped_early = False
    loop_start = time.perf_counter()
    first_step_time = None
    n_rays = rays_o.shape[0]
    renderer.train()
    governor = ThreadGovernor(torch.get_num_threads()) if cfg.adaptive_threads else None
    end = cfg.steps if stop_at is None else min(cfg.steps, int(stop_at))
    while step < end:
        if governor is not None:
            governor.before_step()
        ts = time.perf_counter()
        idx = torch.randint(0, n_rays, (cfg.batch_rays,), generator=gen)
        out = renderer(rays_o[idx], rays_d[idx], perturb=True, generator=gen,
                       distortion=cfg.distortion_weight > 0)
        target = rgb[idx]
        key = "rgb_fine" if cfg.n_fine > 0 else "rgb_coarse"
        mse_f = torch.mean((out[key] - target) ** 2)
        loss = mse_f
        if cfg.n_fine > 0 and cfg.coarse_weight > 0:
            loss = loss + cfg.coarse_weight * torch.mean((out["rgb_coarse"] - target) ** 2)
        if cfg.distortion_weight > 0:
            loss = loss + cfg.distortion_weight * out["distortion"].mean()
        if cfg.opacity_weight > 0:
            loss = loss + cfg.opacity_weight * out["acc_fine" if cfg.n_fine > 0 else "acc_coarse"].mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
        step += 1
        dt = time.perf_counter() - ts
        if governor is not None:
            governor.after_step(dt)
        train_time += dt
        if first_step_time is None:
            first_step_time = dt
        if step % cfg.log_every == 0 or step == cfg.steps:
            lv, mv = float(loss.detach()), float(mse_f.detach())
            history.append({"step": step, "loss": lv, "mse": mv, "psnr": mse_to_psnr(max(mv, 1e-12)),
                            "lr": optimizer.param_groups[0]["lr"], "time": train_time})
            if bar is not None:
                bar.set_postfix(loss=f"{lv:.4f}", psnr=f"{history[-1]['psnr']:.2f}")
        if bar is not None:
            bar.update(1)
        if cfg.checkpoint_every and step % cfg.checkpoint_every == 0 and step < cfg.steps:
            save_checkpoint()
        if cfg.max_train_seconds is not None and time.perf_counter() - loop_start > cfg.max_train_seconds:
            stopped_early = step < cfg.steps
            if stopped_early:
                log(f"stopping at step {step}: max_train_seconds={cfg.max_train_seconds} reached")
            break
    if bar is not None:
        bar.close()
    loop_time = time.perf_counter() - loop_start
    if governor is not None:  # evaluate with the thread count that was fastest at the end
        torch.set_num_threads(governor.current)
    save_checkpoint()
    _write_json(run_dir / "history.json", history)
    if history:
        from .viz import plot_training_curve

        plot_training_curve(run_dir / "training_curve.png", [h["step"] for h in history], [h["loss"] for h in history],
                            psnr=[h["psnr"] for h in history],
                            title=f"{cfg.preset} ({cfg.backend}): training loss and PSNR")

    steps_run = step - (ckpt["step"] if ckpt is not None else 0)
    timing = {"load_s": t_load, "train_s": loop_time, "steps_run": steps_run,
              "step_ms_mean": 1e3 * loop_time / max(steps_run, 1),
              "step_ms_mean_after_first": 1e3 * (loop_time - (first_step_time or 0.0)) / max(steps_run - 1, 1),
              "stopped_early": stopped_early, "steps": step, "threads": torch.get_num_threads()}
    if governor is not None:
        timing["thread_governor"] = {"switches": governor.switches, "final_choice": governor.current,
                                     "median_step_ms": {str(t): governor.median_ms(t) for t in governor.options}}
    metrics = {"config": cfg.to_dict(), "parameters": n_params, "timing": timing}
    if evaluate_after:
        test_ds = load_blender(data, "test", downscale=cfg.downscale, load_depth=_has_depth(Path(data)))
        t0 = time.perf_counter()
        metrics.update(evaluate(renderer, test_ds, run_dir, cfg, log=log))
        timing["eval_s"] = time.perf_counter() - t0
    timing["total_s"] = time.perf_counter() - t_start
    if governor is not None and cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    _write_json(run_dir / "metrics.json", metrics)
    if evaluate_after:
        log(f"test PSNR {metrics['psnr_mean']:.2f} dB, SSIM {metrics['ssim_mean']:.4f} over {metrics['n_views']} views; "
            f"train {loop_time:.1f} s ({timing['step_ms_mean']:.0f} ms/step), eval {timing['eval_s']:.1f} s")
    log(f"results in {run_dir}")
    return TrainResult(run_dir, metrics, history, renderer)


def _has_depth(root: Path) -> bool:
    try:
        meta = json.loads((root / "transforms_test.json").read_text(encoding="utf-8"))
        first = meta["frames"][0]["file_path"]
    except (OSError, ValueError, KeyError, IndexError, TypeError):
        return False
    p = root / first
    if p.name.lower().endswith(".png"):
        p = p.with_name(p.name[:-4])
    return p.with_name(p.name + "_depth.npy").is_file()


@torch.no_grad()
def evaluate(renderer: NeRFRenderer, ds: BlenderDataset, run_dir, cfg: TrainConfig,
             log: Callable[[str], None] = print, write_images: bool = True) -> dict:
    """Render the views of ``ds`` and score them: PSNR and SSIM per view, and their means.

    Writes ``test/r_<k>.png`` (ground truth | prediction | depth) under ``run_dir``. With
    ground-truth depth maps, also reports the mean absolute z-depth error over pixels that
    both the ground truth and the prediction (opacity > 0.5) cover, with the predicted depth
    ``depth / opacity``.
    """
    from .viz import colorize_depth, save_png, side_by_side

    renderer.eval()
    run_dir = Path(run_dir)
    n = len(ds) if cfg.eval_views is None else min(cfg.eval_views, len(ds))
    views = []
    for k in range(n):
        rays_o, rays_d = ds.rays(k)
        out = renderer.render_rays_chunked(rays_o, rays_d, chunk=cfg.eval_chunk)
        h, w = ds.height, ds.width
        pred = out["rgb_fine"].reshape(h, w, 3).clamp(0.0, 1.0)
        acc = out["acc_fine"].reshape(h, w)
        depth = out["depth_fine"].reshape(h, w) / acc.clamp_min(1e-6)
        gt = ds.images[k]
        view = {"view": ds.file_names[k], "psnr": psnr(pred, gt), "ssim": ssim(pred, gt) if min(h, w) >= 11 else None}
        if ds.depths is not None:
            gt_d = ds.depths[k]
            mask = torch.isfinite(gt_d) & (acc > 0.5)
            view["depth_mae"] = float((depth[mask] - gt_d[mask]).abs().mean()) if bool(mask.any()) else None
        views.append(view)
        if write_images:
            depth_img = colorize_depth(torch.where(acc > 0.5, depth, torch.full_like(depth, float("inf"))),
                                       ds.near, ds.far, alpha=acc.clamp(0, 1))
            save_png(run_dir / "test" / f"r_{k}.png", side_by_side(gt, pred, depth_img))
    ps = [v["psnr"] for v in views]
    ss = [v["ssim"] for v in views if v["ssim"] is not None]
    res = {"psnr_mean": float(np.mean(ps)), "psnr_min": float(np.min(ps)),
           "ssim_mean": float(np.mean(ss)) if ss else None, "n_views": n, "views": views}
    dm = [v["depth_mae"] for v in views if v.get("depth_mae") is not None]
    if dm:
        res["depth_mae_mean"] = float(np.mean(dm))
    renderer.train()
    return res
