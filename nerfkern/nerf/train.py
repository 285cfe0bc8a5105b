"""Training of a NeRF on a dataset of any supported format (:mod:`nerfkern.nerf.formats`:
Blender, nerfstudio, COLMAP, LLFF), on nerfkern's ops.

:func:`train` runs the whole job into a run folder::

    <out_dir>/<name>/
        config.json          the resolved configuration
        checkpoint.pt        networks, optimiser, scheduler, step, RNG states, history
        history.json         training curve: step, loss, PSNR, learning rate, wall time
        training_curve.png   loss and PSNR against the step
        metrics.json         per-view and mean PSNR / SSIM (and depth error) on the test split,
                             timings (s), iteration speed and rendering speed (fps)
        test/r_<k>.png       ground truth | prediction | depth, side by side

It is a :class:`Trainer` in three phases: setup (``Trainer(...)``: run folder, dataset, the
model (:func:`~nerfkern.nerf.model.build_model`), optimiser, training rays, checkpoint to
resume), :meth:`Trainer.run` (the loop of :meth:`Trainer.next_batch` and
:meth:`Trainer.step`, with logging, checkpoints and the time limit) and
:meth:`Trainer.finish` (final checkpoint, history, curve, evaluation, metrics).

One step's data path, top to bottom (nothing is handed back up):
``Trainer.next_batch`` -> :class:`RayBatch` -> ``Trainer.step(batch)`` ->
``model.before_step`` (the sampler's upkeep) -> ``model(origins, directions, image_ids=)`` (bounds ->
sampler -> field -> renderer; :mod:`nerfkern.nerf.model`) -> ``ModelOutputs`` ->
``model.loss(outputs, batch.rgb)`` (:mod:`nerfkern.nerf.losses`) -> ``LossTerms`` ->
backward, Adam, scheduler.

Training: Adam, learning rate decayed exponentially from ``lr`` to ``lr_final`` over
``steps`` (times a linear warm-up from 1% to 100% over the first ``lr_warmup_steps``); each
step a batch of ``batch_rays`` rays drawn uniformly (with replacement) from all training
pixels whose ray meets the scene box (chosen once at setup; the others render as pure
background whatever the networks do, so they add a constant to the loss and nothing to its
gradient); the loss of :mod:`nerfkern.nerf.losses`. A step reads nothing back to the host;
the loss is read every ``log_every`` steps.

The dataset's format and normalisation are resolved at setup and stored in ``config.json``
(``data.format``, ``data.transform``), so evaluation (:func:`evaluate_run`) and resumed runs
read the data exactly as training did.

The scene box comes with the dataset (``data.aabb == "auto"``:
:attr:`BlenderDataset.aabb <nerfkern.nerf.data.BlenderDataset>`) or from the
configuration. Presets and checks: :mod:`nerfkern.nerf.config`; evaluation:
:mod:`nerfkern.nerf.evaluate`.

``checkpoint.pt`` holds format :data:`CHECKPOINT_FORMAT`; checkpoints of earlier releases
(format 1: a flat configuration, the state under ``"renderer"``) resume too, their state
renamed to this release's parts.
"""

from __future__ import annotations

import dataclasses
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, List, Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from .config import TrainConfig, make_config, validate_config
from .data import BlenderDataset, has_depth_maps
from .evaluate import evaluate
from .formats import load_dataset
from .fields import count_parameters
from .io import save_torch, write_json
from .metrics import mse_to_psnr
from .model import NeRFModel, build_model
from .runtime import ThreadGovernor

__all__ = ["RayBatch", "Trainer", "TrainResult", "train", "evaluate_run", "load_split", "data_bounds",
           "open_run", "CHECKPOINT_FORMAT"]

#: The format of ``checkpoint.pt`` (1: earlier releases, whose ``"renderer"`` state is renamed on load).
CHECKPOINT_FORMAT = 2
#: Earlier releases' state-dict prefixes -> this release's (format 1 -> 2).
_STATE_PREFIXES = (("coarse.", "field."), ("fine.", "fine_field."), ("estimator.", "sampler.estimator."),
                   ("proposal.", "sampler."))


@dataclass(frozen=True)
class RayBatch:
    """One training batch: ``origins [B, 3]``, ``directions [B, 3]`` (un-normalised), the
    target colours ``rgb [B, 3]`` and ``image_ids`` (int64 ``[B]``: the training image of each
    ray, its index in the train split; what an appearance embedding reads)."""

    origins: Tensor
    directions: Tensor
    rgb: Tensor
    image_ids: Optional[Tensor] = None


def _lr_at(cfg: TrainConfig, step: int) -> float:
    o = cfg.optim
    lr = o.lr * (o.lr_final / o.lr) ** (min(step, o.steps) / o.steps)
    if step < o.lr_warmup_steps:  # linear warm-up from 1% (nerfacc's Instant-NGP example)
        lr *= 0.01 + 0.99 * step / o.lr_warmup_steps
    return lr


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def _training_rays(ds: BlenderDataset, model: NeRFModel) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """All training rays ``(rays_o, rays_d, rgb)`` ``[M, 3]`` each that meet the model's box
    (every ray without a box), and the image of each, int64 ``[M]``. Setup, once: the
    selection reads the hit mask on the host."""
    rays_o, rays_d = ds.rays()
    rays_o, rays_d, rgb = rays_o.reshape(-1, 3), rays_d.reshape(-1, 3), ds.images.reshape(-1, 3)
    ids = torch.arange(len(ds), dtype=torch.int64).repeat_interleave(ds.height * ds.width)
    if ds.masks is not None:  # masked-out pixels (mask < 0.5) are not trained on
        keep = (ds.masks.reshape(-1) >= 0.5).nonzero()[:, 0]
        rays_o, rays_d, rgb, ids = rays_o[keep], rays_d[keep], rgb[keep], ids[keep]
    if model.aabb is not None:
        idx = model.rays(rays_o, rays_d).hit.nonzero()[:, 0]
        if idx.numel() < rays_o.shape[0]:
            rays_o, rays_d, rgb, ids = rays_o[idx], rays_d[idx], rgb[idx], ids[idx]
    return rays_o.contiguous(), rays_d.contiguous(), rgb.contiguous(), ids.contiguous()


def load_split(data, split: str, cfg: TrainConfig) -> BlenderDataset:
    """One split of the dataset at ``data`` as ``cfg.data`` reads it (format, downscale,
    normalisation or the stored transform, NDC); Blender depth maps when they are there."""
    d = cfg.data
    fmt = d.format
    if fmt == "auto":
        from .formats import detect_format

        fmt = detect_format(data)
    depth = fmt == "blender" and split == "test" and has_depth_maps(data)
    return load_dataset(data, split, format=fmt, downscale=d.downscale, normalize=d.normalize,
                        transform=d.transform, ndc=d.ndc, load_depth=depth)


def data_bounds(ds: BlenderDataset, cfg: TrainConfig) -> Tuple[float, float]:
    """The z-depth bounds of the run: ``cfg.data.near`` / ``far`` where set, else the dataset's."""
    near = ds.near if cfg.data.near is None else cfg.data.near
    far = ds.far if cfg.data.far is None else cfg.data.far
    if not near < far:
        raise ValueError(f"near ({near}) must be smaller than far ({far}) (the dataset's bounds: {ds.near}, {ds.far})")
    return near, far


def _model_state(ckpt: dict) -> dict:
    """The model's state dict from a checkpoint of this format or of format 1 (renamed)."""
    if ckpt.get("format", 1) == CHECKPOINT_FORMAT:
        return ckpt["model"]
    if ckpt.get("format", 1) != 1 or "renderer" not in ckpt:
        raise ValueError(f"checkpoint format {ckpt.get('format')!r} is not known to this release (it reads formats 1 "
                         f"and {CHECKPOINT_FORMAT})")
    state = {}
    for key, value in ckpt["renderer"].items():
        for old, new in _STATE_PREFIXES:
            if key.startswith(old):
                key = new + key[len(old):]
                break
        state[key] = value
    return state


def _train_images(ckpt: dict) -> Optional[int]:
    """How many training images the run had: the checkpoint's ``train_images`` (earlier
    checkpoints: the rows of the field's appearance table if it has one, else None)."""
    if "train_images" in ckpt:
        return int(ckpt["train_images"])
    table = _model_state(ckpt).get("field.appearance.weight")
    return None if table is None else int(table.shape[0])


@dataclass
class TrainResult:
    """What :func:`train` returns: the run folder, the final metrics and the history."""

    run_dir: Path
    metrics: dict
    history: List[dict] = field(default_factory=list)
    model: Optional[NeRFModel] = None


def open_run(out_dir, name: Optional[str], cfg: TrainConfig, given: Optional[TrainConfig],
             resume: bool) -> Tuple[Path, Optional[dict], TrainConfig]:
    """The run folder, its checkpoint (``None`` for a new run) and the configuration to train
    with. Resuming reads ``<out_dir>/<name>/checkpoint.pt``: the model, rendering and loss
    settings come from it; ``steps``, ``backend`` and the runtime settings (not the seed) from
    ``given`` when given. A new run refuses a folder that already holds a checkpoint."""
    out_dir = Path(out_dir)
    if not resume:
        name = name or f"{cfg.preset}-{cfg.backend}-{time.strftime('%Y%m%d-%H%M%S')}"
        run_dir = out_dir / name
        if (run_dir / "checkpoint.pt").exists():
            raise FileExistsError(f"{run_dir} already holds a run (checkpoint.pt): resume it, or choose another name")
        return run_dir, None, cfg
    if not name:
        raise ValueError("resume=True needs the run name (the folder under out_dir holding checkpoint.pt)")
    run_dir = out_dir / name
    ckpt_path = run_dir / "checkpoint.pt"
    if not ckpt_path.is_file():
        raise FileNotFoundError(f"cannot resume: {ckpt_path} does not exist")
    ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    try:
        cfg = TrainConfig.from_dict(ckpt["config"])
    except (TypeError, ValueError) as exc:
        raise ValueError(f"cannot resume {run_dir}: its configuration cannot be read ({exc})") from None
    if given is not None:  # the model, rendering and loss come from the checkpoint; how to run, from the caller
        if (given.field.kind == "gaussians") != (cfg.field.kind == "gaussians"):
            raise ValueError(f"cannot resume {run_dir}: it trained the {cfg.field.kind!r} field ({cfg.preset} preset), "
                             f"not {given.field.kind!r}")
        cfg = dataclasses.replace(cfg, backend=given.backend,
                                  optim=dataclasses.replace(cfg.optim, steps=given.optim.steps),
                                  run=dataclasses.replace(given.run, seed=cfg.run.seed))
    validate_config(cfg)
    if cfg.optim.steps < ckpt["step"]:
        raise ValueError(f"cannot resume to steps={cfg.optim.steps}: the checkpoint is already at step {ckpt['step']}")
    return run_dir, ckpt, cfg


class Trainer:
    """One training run; see the module docstring. ``Trainer(...)`` sets it up (arguments as
    :func:`train`), :meth:`run` trains (:meth:`next_batch`, then :meth:`step`), :meth:`finish`
    writes the results."""

    def __init__(self, data, cfg: Optional[TrainConfig] = None, *, out_dir="runs", name: Optional[str] = None,
                 resume: bool = False, log: Callable[[str], None] = print) -> None:
        self.t_start = time.perf_counter()
        self.data = Path(data)
        self.log = log
        given = cfg
        cfg = cfg or make_config("demo")
        validate_config(cfg)
        if cfg.field.kind == "gaussians":
            raise ValueError("the 'gaussians' field (the splat preset) trains with nerfkern.nerf.splat.SplatTrainer "
                             "(nerfkern.nerf.splat.train_splat), not the NeRF Trainer")
        run_dir, ckpt, cfg = open_run(out_dir, name, cfg, given, resume)
        if cfg.field.kind == "gaussians":
            raise ValueError(f"cannot resume {run_dir} with the NeRF Trainer: it is a 3D Gaussian splatting run "
                             "(nerfkern.nerf.splat.train_splat resumes it)")
        run_dir.mkdir(parents=True, exist_ok=True)
        self.cfg, self.run_dir, self.start_step = cfg, run_dir, 0 if ckpt is None else ckpt["step"]

        if cfg.run.threads is not None:
            torch.set_num_threads(cfg.run.threads)
        torch.manual_seed(cfg.run.seed)
        np.random.seed(cfg.run.seed)
        random.seed(cfg.run.seed)

        t0 = time.perf_counter()
        self.train_ds = load_split(self.data, "train", cfg)
        self.t_load = time.perf_counter() - t0
        # the format read and the normalisation applied travel with the run (config.json, checkpoint)
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, format=self.train_ds.format,
                                                                transform=self.train_ds.transform))
        self.cfg = cfg
        aabb = self.train_ds.aabb if isinstance(cfg.data.aabb, str) else cfg.data.aabb
        if aabb is None and _needs_box(cfg):  # these parts need a box: the dataset's
            aabb = self.train_ds.aabb
        near, far = data_bounds(self.train_ds, cfg)
        if ckpt is not None and ckpt.get("train_images", len(self.train_ds)) != len(self.train_ds):
            raise ValueError(f"cannot resume {run_dir}: it was trained on {ckpt['train_images']} images, the train "
                             f"split of {self.data} has {len(self.train_ds)}")
        self.model = build_model(cfg, near, far, aabb, n_images=len(self.train_ds))
        o = cfg.optim
        self.optimizer = torch.optim.Adam(list(self.model.parameters()), lr=o.lr, eps=o.adam_eps,
                                          betas=tuple(o.adam_betas), fused=o.adam_fused or None)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lambda s: _lr_at(cfg, s) / o.lr)
        self.rays_o, self.rays_d, self.rgb, self.image_ids = _training_rays(self.train_ds, self.model)
        self.gen = torch.Generator().manual_seed(cfg.run.seed)
        self.history: List[dict] = []
        self.global_step = 0
        self.train_time = 0.0
        self.counts = {"rays": 0, "samples": 0, "marched": 0, "proposal": 0}
        if ckpt is not None:
            try:
                self.model.load_state_dict(_model_state(ckpt))
                self.optimizer.load_state_dict(ckpt["optimizer"])
            except (KeyError, RuntimeError, ValueError) as exc:
                raise ValueError(f"cannot resume {run_dir}: its checkpoint does not fit this release's model "
                                 f"({exc})") from None
            self.scheduler.load_state_dict(ckpt["scheduler"])
            self.gen.set_state(ckpt["generator"])
            torch.set_rng_state(ckpt["rng"]["torch"])
            np.random.set_state(ckpt["rng"]["numpy"])
            random.setstate(ckpt["rng"]["python"])
            self.global_step, self.history, self.train_time = ckpt["step"], ckpt["history"], ckpt.get("train_time", 0.0)
            log(f"resumed {run_dir} at step {self.global_step}")
        write_json(run_dir / "config.json", cfg.to_dict())
        self.n_params = count_parameters(self.model)
        self.governor: Optional[ThreadGovernor] = None
        self.loop_time, self.first_step_time, self.stopped_early = 0.0, None, False
        ds, m = self.train_ds, self.model
        log(f"run folder: {run_dir}")
        if isinstance(cfg.data.aabb, str) and ds.aabb is None:
            log(f"the {ds.format} dataset {self.data} records no scene box (aabb): sampling [near, far]")
        log(f"training {cfg.preset} on {self.data}: {len(ds)} views {ds.width}x{ds.height}, "
            f"{self.rays_o.shape[0]} rays{' in the scene box' if m.aabb is not None else ''}, "
            f"{type(m.field).__name__}({m.field.extra_repr()}), "
            f"{self.n_params} parameters, backend={cfg.backend}, {type(m.sampler).__name__}({m.sampler.extra_repr()}), "
            f"{o.steps} steps x {o.batch_rays} rays")

    # ------------------------------------------------------------------ step
    def next_batch(self) -> RayBatch:
        """``batch_rays`` training rays drawn uniformly, with replacement (the trainer's generator)."""
        idx = torch.randint(0, self.rays_o.shape[0], (self.cfg.optim.batch_rays,), generator=self.gen)
        rows = lambda t: t.index_select(0, idx)  # noqa: E731 (the rows t[idx], gathered faster)
        return RayBatch(rows(self.rays_o), rows(self.rays_d), rows(self.rgb), rows(self.image_ids))

    def step(self, batch: RayBatch) -> Tuple[Tensor, Tensor]:
        """One optimisation step on ``batch``: the model's upkeep (:meth:`NeRFModel.before_step`),
        forward, loss, backward, Adam, scheduler. Returns the detached ``(loss, mse)``, unread."""
        self.model.before_step(self.global_step)
        out = self.model(batch.origins, batch.directions, perturb=True, generator=self.gen, image_ids=batch.image_ids)
        terms = self.model.loss(out, batch.rgb)
        st = out.stats  # counts are shapes: no host sync
        self.counts["rays"] += st.rays
        self.counts["samples"] += st.samples
        self.counts["marched"] += st.marched or 0
        self.counts["proposal"] += st.proposal or 0
        self.optimizer.zero_grad(set_to_none=True)
        terms.total.backward()
        self.optimizer.step()
        self.scheduler.step()
        self.global_step += 1
        return terms.total.detach(), terms.mse.detach()

    def save_checkpoint(self) -> None:
        """Write ``checkpoint.pt`` (atomically)."""
        save_torch(self.run_dir / "checkpoint.pt",
                   {"format": CHECKPOINT_FORMAT, "config": self.cfg.to_dict(), "model": self.model.state_dict(),
                    "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                    "generator": self.gen.get_state(), "rng": _rng_state(), "step": self.global_step,
                    "history": self.history, "train_time": self.train_time, "train_images": len(self.train_ds)})

    # ------------------------------------------------------------------ loop
    def run(self, *, stop_at: Optional[int] = None, progress: bool = True) -> None:
        """Train up to ``optim.steps`` (or ``stop_at``), stopping early after ``max_train_seconds``."""
        cfg, rc = self.cfg, self.cfg.run
        steps = cfg.optim.steps
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=steps, initial=self.global_step, desc="train", dynamic_ncols=True, leave=True)
        loop_start = time.perf_counter()
        self.model.train()
        self.governor = (ThreadGovernor(torch.get_num_threads(), first_probe=rc.thread_first_probe,
                                        backoff=rc.thread_probe_backoff) if rc.adaptive_threads else None)
        end = steps if stop_at is None else min(steps, int(stop_at))
        while self.global_step < end:
            if self.governor is not None:
                self.governor.before_step()
            ts = time.perf_counter()
            loss, mse = self.step(self.next_batch())
            dt = time.perf_counter() - ts
            if self.governor is not None:
                self.governor.after_step(dt)
            self.train_time += dt
            if self.first_step_time is None:
                self.first_step_time = dt
            step = self.global_step
            if step % rc.log_every == 0 or step == steps:
                lv, mv = float(loss), float(mse)
                self.history.append({"step": step, "loss": lv, "mse": mv, "psnr": mse_to_psnr(max(mv, 1e-12)),
                                     "lr": self.optimizer.param_groups[0]["lr"], "time": self.train_time})
                if bar is not None:
                    bar.set_postfix(loss=f"{lv:.4f}", psnr=f"{self.history[-1]['psnr']:.2f}")
            if bar is not None:
                bar.update(1)
            if rc.checkpoint_every and step % rc.checkpoint_every == 0 and step < steps:
                self.save_checkpoint()
            if rc.max_train_seconds is not None and time.perf_counter() - loop_start > rc.max_train_seconds:
                self.stopped_early = step < steps
                if self.stopped_early:
                    self.log(f"stopping at step {step}: max_train_seconds={rc.max_train_seconds} reached")
                break
        if bar is not None:
            bar.close()
        self.loop_time = time.perf_counter() - loop_start

    # ------------------------------------------------------------------ results
    def finish(self, *, evaluate_after: bool = True) -> TrainResult:
        """Final checkpoint, ``history.json``, the training curve and, with
        ``evaluate_after``, the test split's metrics and images; writes ``metrics.json``."""
        cfg, run_dir, log, governor = self.cfg, self.run_dir, self.log, self.governor
        if governor is not None:  # evaluate with the thread count that was fastest at the end
            torch.set_num_threads(governor.current)
        self.save_checkpoint()
        write_json(run_dir / "history.json", self.history)
        if self.history:
            from .viz import plot_training_curve

            h = self.history
            plot_training_curve(run_dir / "training_curve.png", [e["step"] for e in h], [e["loss"] for e in h],
                                psnr=[e["psnr"] for e in h],
                                title=f"{cfg.preset} ({cfg.backend}): training loss and PSNR")
        steps_run = self.global_step - self.start_step
        loop_time = self.loop_time
        timing = {"load_s": self.t_load, "train_s": loop_time, "steps_run": steps_run,
                  "step_ms_mean": 1e3 * loop_time / max(steps_run, 1),
                  "step_ms_mean_after_first": 1e3 * (loop_time - (self.first_step_time or 0.0)) / max(steps_run - 1, 1),
                  "stopped_early": self.stopped_early, "steps": self.global_step, "threads": torch.get_num_threads()}
        c = self.counts
        if c["rays"]:
            timing["samples_per_ray_mean"] = c["samples"] / c["rays"]
            if c["marched"]:  # the occupancy grid: samples marched (and density-tested) per ray
                timing["marched_per_ray_mean"] = c["marched"] / c["rays"]
            if c["proposal"]:  # the proposal networks' density evaluations per ray
                timing["proposal_samples_per_ray"] = c["proposal"] / c["rays"]
        if governor is not None:
            timing["thread_governor"] = {"switches": governor.switches, "final_choice": governor.current,
                                         "median_step_ms": {str(t): governor.median_ms(t) for t in governor.options}}
        metrics = {"config": cfg.to_dict(), "parameters": self.n_params, "timing": timing}
        if evaluate_after:
            test_ds = load_split(self.data, "test", cfg)
            t0 = time.perf_counter()
            metrics.update(evaluate(self.model, test_ds, run_dir, cfg, log=log))
            timing["eval_s"] = time.perf_counter() - t0
        timing["total_s"] = time.perf_counter() - self.t_start
        if governor is not None and cfg.run.threads is not None:
            torch.set_num_threads(cfg.run.threads)
        write_json(run_dir / "metrics.json", metrics)
        if evaluate_after:
            log(f"test PSNR {metrics['psnr_mean']:.2f} dB, SSIM {metrics['ssim_mean']:.4f} over {metrics['n_views']} "
                f"views; train {loop_time:.1f} s ({timing['step_ms_mean']:.0f} ms/step), eval {timing['eval_s']:.1f} s, "
                f"rendering {metrics['fps']:.2f} fps at {ds_res(metrics)}")
        log(f"results in {run_dir}")
        return TrainResult(run_dir, metrics, self.history, self.model)


def _needs_box(cfg: TrainConfig) -> bool:
    """Whether the configuration's field or sampler needs a scene box (Instant-NGP's hash grid,
    the occupancy grid): then it takes the dataset's when ``aabb`` is None."""
    from .config import NGPFieldConfig, OccGridConfig

    if isinstance(cfg.sampler, OccGridConfig):
        return True
    # a contracting field covers all space: without a box it contracts [-1, 1]^3 (the normalised cameras')
    return isinstance(cfg.field, NGPFieldConfig) and cfg.field.contraction is None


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
    """Train a NeRF on the Blender-format dataset at ``data``, then evaluate it on the test split
    (the ``gaussians`` field, 3D Gaussians, trains with :func:`nerfkern.nerf.splat.train_splat`).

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
    trainer = Trainer(data, cfg, out_dir=out_dir, name=name, resume=resume, log=log)
    trainer.run(stop_at=stop_at, progress=progress)
    return trainer.finish(evaluate_after=evaluate_after)


def ds_res(metrics: dict) -> str:
    w, h = metrics.get("resolution", (0, 0))
    return f"{w}x{h}"


def evaluate_run(run_dir, data, *, format: Optional[str] = None, eval_views: Optional[int] = None,
                 backend: Optional[str] = None, log: Callable[[str], None] = print) -> dict:
    """Evaluate the trained run in ``run_dir`` (its ``checkpoint.pt``) on the test split of the
    dataset at ``data``, read as the run read it (``config.json``'s format and normalisation
    transform; ``format`` overrides the format). Writes ``eval/metrics.json`` and
    ``eval/test/r_<k>.png`` under ``run_dir`` and returns the metrics."""
    run_dir = Path(run_dir)
    ckpt_path = run_dir / "checkpoint.pt"
    if not ckpt_path.is_file():
        raise FileNotFoundError(f"cannot evaluate: {ckpt_path} does not exist")
    ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    try:
        cfg = TrainConfig.from_dict(ckpt["config"])
    except (TypeError, ValueError) as exc:
        raise ValueError(f"cannot evaluate {run_dir}: its configuration cannot be read ({exc})") from None
    changes = {}
    if format is not None:
        changes["data"] = dataclasses.replace(cfg.data, format=format)
    if eval_views is not None:
        changes["run"] = dataclasses.replace(cfg.run, eval_views=eval_views)
    if backend is not None:
        changes["backend"] = backend
    cfg = dataclasses.replace(cfg, **changes)
    validate_config(cfg)
    if cfg.run.threads is not None:
        torch.set_num_threads(cfg.run.threads)
    test_ds = load_split(data, "test", cfg)
    aabb = test_ds.aabb if isinstance(cfg.data.aabb, str) else cfg.data.aabb
    if aabb is None and _needs_box(cfg):
        aabb = test_ds.aabb
    near, far = data_bounds(test_ds, cfg)
    # an appearance embedding has one row per training image (the checkpoint says how many)
    model = build_model(cfg, near, far, aabb, n_images=_train_images(ckpt))
    try:
        model.load_state_dict(_model_state(ckpt))
    except (KeyError, RuntimeError, ValueError) as exc:
        raise ValueError(f"cannot evaluate {run_dir}: its checkpoint does not fit this release's model ({exc})") from None
    out = run_dir / "eval"
    metrics = evaluate(model, test_ds, out, cfg, log=log)
    metrics["step"] = ckpt["step"]
    write_json(out / "metrics.json", metrics)
    log(f"test PSNR {metrics['psnr_mean']:.2f} dB over {metrics['n_views']} views at step {ckpt['step']}, "
        f"rendering {metrics['fps']:.2f} fps at {ds_res(metrics)}; results in {out}")
    return metrics
