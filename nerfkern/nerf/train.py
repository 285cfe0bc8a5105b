"""Training of a NeRF on a Blender-format dataset, on nerfkern's ops.

:func:`train` runs the whole job into a run folder::

    <out_dir>/<name>/
        config.json          the resolved configuration
        checkpoint.pt        networks, optimiser, scheduler, step, RNG states, history
        history.json         training curve: step, loss, PSNR, learning rate, wall time
        training_curve.png   loss and PSNR against the step
        metrics.json         per-view and mean PSNR / SSIM (and depth error) on the test split,
                             timings (s) and iteration speed
        test/r_<k>.png       ground truth | prediction | depth, side by side

It is a :class:`Trainer` in three phases: setup (``Trainer(...)``: run folder, dataset,
networks, optimiser, training rays, checkpoint to resume), :meth:`Trainer.run` (the loop
of :meth:`Trainer.step`, with logging, checkpoints and the time limit) and
:meth:`Trainer.finish` (final checkpoint, history, curve, evaluation, metrics).

Training: Adam, learning rate decayed exponentially from ``lr`` to ``lr_final`` over
``steps`` (times a linear warm-up from 1% to 100% over the first ``lr_warmup_steps``); each step a batch of ``batch_rays`` rays drawn uniformly (with replacement) from
all training pixels whose ray meets the scene box (chosen once at setup; the others render
as pure background whatever the networks do, so they add a constant to the loss and
nothing to its gradient); loss ``coarse_weight * MSE(coarse) + MSE(fine)`` plus the
optional ``distortion_weight * mean(distortion)`` (Mip-NeRF 360) and ``opacity_weight *
mean(opacity)`` (an L1 penalty on each ray's accumulated opacity, against floaters). A
step reads nothing back to the host; the loss is read every ``log_every`` steps.

The scene box comes with the dataset (``cfg.aabb == "auto"``:
:attr:`BlenderDataset.aabb <nerfkern.nerf.data.BlenderDataset>`) or from the
configuration. Presets and checks: :mod:`nerfkern.nerf.config`; evaluation:
:mod:`nerfkern.nerf.evaluate`.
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

from .config import RUN_FIELDS, TrainConfig, make_config, validate_config
from .data import BlenderDataset, has_depth_maps, load_blender
from .evaluate import evaluate
from .io import save_torch, write_json
from .metrics import mse_to_psnr
from .model import NeRFMLP, count_parameters
from .ngp import NGPField
from .renderer import NeRFRenderer, RenderResult
from .runtime import ThreadGovernor

__all__ = ["build_renderer", "training_loss", "Trainer", "TrainResult", "train"]


def build_renderer(cfg: TrainConfig, near: float, far: float, aabb=None) -> NeRFRenderer:
    """The networks and the renderer of a configuration (seeded by the caller). With
    ``sampler="occgrid"`` there is one network (no fine pass) and the box is required.

    ``aabb`` overrides ``cfg.aabb`` (pass the resolved box when ``cfg.aabb == "auto"``, for
    instance the dataset's); with neither, the renderer samples ``[near, far]``.
    """
    box = aabb if aabb is not None else (None if isinstance(cfg.aabb, str) else cfg.aabb)
    if cfg.field == "ngp" and box is None:
        raise ValueError("field='ngp' needs a scene box: set aabb (6 numbers), or use a dataset whose "
                         "transforms JSON records one with aabb='auto'")

    def net():
        if cfg.field == "ngp":
            return NGPField(box, n_levels=cfg.hash_levels, n_features_per_level=cfg.hash_features,
                            log2_hashmap_size=cfg.hash_log2_size, base_resolution=cfg.hash_base_resolution,
                            max_resolution=cfg.hash_max_resolution, width=cfg.width, sh_degree=cfg.sh_degree,
                            density_bias=cfg.density_bias, encoding_backend=cfg.backend,
                            autocast_bf16=cfg.autocast_bf16)
        return NeRFMLP(depth=cfg.depth, width=cfg.width, skips=cfg.skips, pos_freqs=cfg.pos_freqs,
                       dir_freqs=cfg.dir_freqs, color_width=cfg.color_width,
                       density_activation=cfg.density_activation, encoding_backend=cfg.backend,
                       autocast_bf16=cfg.autocast_bf16)

    coarse = net()
    occgrid = cfg.sampler == "occgrid"
    fine = net() if cfg.fine_network and cfg.n_fine > 0 and cfg.sampler == "hierarchical" else None
    if occgrid and box is None:
        raise ValueError("sampler='occgrid' needs a scene box: set aabb (6 numbers), or use a dataset whose "
                         "transforms JSON records one with aabb='auto'")
    return NeRFRenderer(coarse, fine, n_coarse=cfg.n_coarse, n_fine=cfg.n_fine, near=near, far=far, aabb=box,
                        backend=cfg.backend, pdf_padding=cfg.pdf_padding, sampler=cfg.sampler,
                        grid_resolution=cfg.grid_resolution, grid_levels=cfg.grid_levels,
                        grid_step_size=cfg.grid_step_size, early_stop_eps=cfg.grid_early_stop_eps,
                        alpha_thre=cfg.grid_alpha_thre, cone_angle=cfg.grid_cone_angle,
                        proposal=_proposal(cfg) if cfg.sampler == "proposal" else None)


def _proposal(cfg: TrainConfig):
    """The proposal sampler of ``cfg`` (``sampler="proposal"``): one density network per level."""
    from .proposal import DensityMLP, ProposalSampler

    nets = [DensityMLP(depth=cfg.proposal_depth, width=cfg.proposal_width, pos_freqs=cfg.proposal_pos_freqs,
                       encoding_backend=cfg.backend) for _ in cfg.proposal_samples]
    return ProposalSampler(nets, cfg.proposal_samples, cfg.proposal_nerf_samples,
                           sampling_type=cfg.proposal_sampling_type, backend=cfg.backend)


def training_loss(cfg: TrainConfig, out: RenderResult, target: Tensor) -> Tuple[Tensor, Tensor]:
    """``(loss, mse)`` of one batch: ``mse = MSE(final pass, target)`` and ``loss = mse``
    ``+ coarse_weight * MSE(coarse)`` (with a fine pass) ``+ distortion_weight *
    mean(distortion) + opacity_weight * mean(final opacity)`` (the terms whose weight is > 0)
    ``+ proposal_loss_weight * interlevel`` (proposal sampler, on its update steps)."""
    mse = torch.mean((out.final.rgb - target) ** 2)
    loss = mse
    if out.fine is not None and cfg.coarse_weight > 0:
        loss = loss + cfg.coarse_weight * torch.mean((out.coarse.rgb - target) ** 2)
    if cfg.distortion_weight > 0:
        loss = loss + cfg.distortion_weight * out.distortion.mean()
    if cfg.opacity_weight > 0:
        loss = loss + cfg.opacity_weight * out.final.acc.mean()
    if out.interlevel is not None and cfg.proposal_loss_weight > 0:
        loss = loss + cfg.proposal_loss_weight * out.interlevel
    return loss, mse


def _lr_at(cfg: TrainConfig, step: int) -> float:
    lr = cfg.lr * (cfg.lr_final / cfg.lr) ** (min(step, cfg.steps) / cfg.steps)
    if step < cfg.lr_warmup_steps:  # linear warm-up from 1% (nerfacc's Instant-NGP example)
        lr *= 0.01 + 0.99 * step / cfg.lr_warmup_steps
    return lr


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def _training_rays(ds: BlenderDataset, renderer: NeRFRenderer) -> Tuple[Tensor, Tensor, Tensor]:
    """All training rays ``(rays_o, rays_d, rgb)`` ``[M, 3]`` each that meet the renderer's box
    (every ray without a box). Setup, once: the selection reads the hit mask on the host."""
    rays_o, rays_d = ds.rays()
    rays_o, rays_d, rgb = rays_o.reshape(-1, 3), rays_d.reshape(-1, 3), ds.images.reshape(-1, 3)
    if renderer.aabb is not None:
        idx = renderer.ray_bounds(rays_o, rays_d).hit.nonzero()[:, 0]
        if idx.numel() < rays_o.shape[0]:
            rays_o, rays_d, rgb = rays_o[idx], rays_d[idx], rgb[idx]
    return rays_o.contiguous(), rays_d.contiguous(), rgb.contiguous()


@dataclass
class TrainResult:
    """What :func:`train` returns: the run folder, the final metrics and the history."""

    run_dir: Path
    metrics: dict
    history: List[dict] = field(default_factory=list)
    renderer: Optional[NeRFRenderer] = None


class Trainer:
    """One training run; see the module docstring. ``Trainer(...)`` sets it up (arguments as
    :func:`train`), :meth:`run` trains, :meth:`finish` writes the results."""

    def __init__(self, data, cfg: Optional[TrainConfig] = None, *, out_dir="runs", name: Optional[str] = None,
                 resume: bool = False, log: Callable[[str], None] = print) -> None:
        self.t_start = time.perf_counter()
        self.data = Path(data)
        self.log = log
        given = cfg
        cfg = cfg or make_config("demo")
        validate_config(cfg)
        out_dir = Path(out_dir)
        ckpt = None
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
                cfg = dataclasses.replace(cfg, **{k: getattr(given, k) for k in RUN_FIELDS})
            if cfg.steps < ckpt["step"]:
                raise ValueError(f"cannot resume to steps={cfg.steps}: "
                                 f"the checkpoint is already at step {ckpt['step']}")
        else:
            name = name or f"{cfg.preset}-{cfg.backend}-{time.strftime('%Y%m%d-%H%M%S')}"
            run_dir = out_dir / name
            if (run_dir / "checkpoint.pt").exists():
                raise FileExistsError(f"{run_dir} already holds a run (checkpoint.pt): "
                                      "resume it, or choose another name")
        run_dir.mkdir(parents=True, exist_ok=True)
        self.cfg, self.run_dir, self.start_step = cfg, run_dir, 0 if ckpt is None else ckpt["step"]

        if cfg.threads is not None:
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed)
        random.seed(cfg.seed)

        t0 = time.perf_counter()
        self.train_ds = load_blender(self.data, "train", downscale=cfg.downscale)
        self.t_load = time.perf_counter() - t0
        aabb = self.train_ds.aabb if isinstance(cfg.aabb, str) else cfg.aabb
        if aabb is None and (cfg.sampler == "occgrid" or cfg.field == "ngp"):  # these need a box: the dataset's
            aabb = self.train_ds.aabb
        self.renderer = build_renderer(cfg, self.train_ds.near, self.train_ds.far, aabb)
        self.optimizer = torch.optim.Adam(list(self.renderer.parameters()), lr=cfg.lr, eps=cfg.adam_eps,
                                          betas=tuple(cfg.adam_betas), fused=cfg.adam_fused or None)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lambda s: _lr_at(cfg, s) / cfg.lr)
        self.rays_o, self.rays_d, self.rgb = _training_rays(self.train_ds, self.renderer)
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.history: List[dict] = []
        self.global_step = 0
        self.train_time = 0.0
        self.samples_kept = self.samples_marched = self.rays_rendered = 0
        if ckpt is not None:
            self.renderer.load_state_dict(ckpt["renderer"])
            self.optimizer.load_state_dict(ckpt["optimizer"])
            self.scheduler.load_state_dict(ckpt["scheduler"])
            self.gen.set_state(ckpt["generator"])
            torch.set_rng_state(ckpt["rng"]["torch"])
            np.random.set_state(ckpt["rng"]["numpy"])
            random.setstate(ckpt["rng"]["python"])
            self.global_step, self.history, self.train_time = ckpt["step"], ckpt["history"], ckpt.get("train_time", 0.0)
            log(f"resumed {run_dir} at step {self.global_step}")
        self.proposal_grad_fn = None
        if cfg.sampler == "proposal":  # nerfacc's schedule, continued on resume
            from .proposal import proposal_requires_grad_fn

            self.proposal_grad_fn = proposal_requires_grad_fn(cfg.proposal_update_target, cfg.proposal_update_steps,
                                                              self.global_step)
        write_json(run_dir / "config.json", cfg.to_dict())
        self.n_params = count_parameters(self.renderer)
        self.governor: Optional[ThreadGovernor] = None
        self.loop_time, self.first_step_time, self.stopped_early = 0.0, None, False
        ds = self.train_ds
        log(f"run folder: {run_dir}")
        if isinstance(cfg.aabb, str) and ds.aabb is None:
            log(f"{self.data / 'transforms_train.json'} records no scene box (aabb): sampling [near, far]")
        field = ("" if cfg.field == "nerf" else
                 f"hash grid {cfg.hash_levels} x 2^{cfg.hash_log2_size} x {cfg.hash_features}, ")
        sampling = (f"{cfg.n_coarse}+{cfg.n_fine} samples" if self.renderer.estimator is None else
                    f"occupancy grid {cfg.grid_resolution}^3, step {self.renderer.grid_step_size:.3g}")
        log(f"training {cfg.preset} on {self.data}: {len(ds)} views {ds.width}x{ds.height}, "
            f"{self.rays_o.shape[0]} rays in the scene box, {field}{self.n_params} parameters, backend={cfg.backend}, "
            f"{sampling}, {cfg.steps} steps x {cfg.batch_rays} rays")

    # ------------------------------------------------------------------ step
    def step(self) -> Tuple[Tensor, Tensor]:
        """One optimisation step on ``batch_rays`` random training rays (forward, loss,
        backward, Adam, scheduler). Returns the detached ``(loss, mse)``, unread."""
        cfg = self.cfg
        idx = torch.randint(0, self.rays_o.shape[0], (cfg.batch_rays,), generator=self.gen)
        if self.renderer.sampler == "occgrid":  # nerfacc's examples: refresh the grid, then render
            self.renderer.update_grid(self.global_step, occ_thre=cfg.grid_occ_thre, ema_decay=cfg.grid_ema_decay,
                                      warmup_steps=cfg.grid_warmup_steps, n=cfg.grid_update_every)
        prop_grad = self.proposal_grad_fn is not None and self.proposal_grad_fn(self.global_step)
        out = self.renderer(self.rays_o[idx], self.rays_d[idx], perturb=True, generator=self.gen,
                            distortion=cfg.distortion_weight > 0, proposal_grad=prop_grad)
        loss, mse = training_loss(cfg, out, self.rgb[idx])
        if self.renderer.sampler == "occgrid":  # sample counts are shapes: no host sync
            self.samples_kept += out.final.t_starts.shape[0]
            self.samples_marched += out.final.marched
            self.rays_rendered += cfg.batch_rays
        elif self.renderer.sampler == "proposal":
            self.samples_kept += out.final.t_starts.numel()
            self.rays_rendered += cfg.batch_rays
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.scheduler.step()
        self.global_step += 1
        return loss.detach(), mse.detach()

    def save_checkpoint(self) -> None:
        """Write ``checkpoint.pt`` (atomically)."""
        save_torch(self.run_dir / "checkpoint.pt",
                   {"config": self.cfg.to_dict(), "renderer": self.renderer.state_dict(),
                    "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                    "generator": self.gen.get_state(), "rng": _rng_state(), "step": self.global_step,
                    "history": self.history, "train_time": self.train_time})

    # ------------------------------------------------------------------ loop
    def run(self, *, stop_at: Optional[int] = None, progress: bool = True) -> None:
        """Train up to ``cfg.steps`` (or ``stop_at``), stopping early after ``max_train_seconds``."""
        cfg = self.cfg
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=cfg.steps, initial=self.global_step, desc="train", dynamic_ncols=True, leave=True)
        loop_start = time.perf_counter()
        self.renderer.train()
        self.governor = (ThreadGovernor(torch.get_num_threads(), first_probe=cfg.thread_first_probe,
                                        backoff=cfg.thread_probe_backoff) if cfg.adaptive_threads else None)
        end = cfg.steps if stop_at is None else min(cfg.steps, int(stop_at))
        while self.global_step < end:
            if self.governor is not None:
                self.governor.before_step()
            ts = time.perf_counter()
            loss, mse = self.step()
            dt = time.perf_counter() - ts
            if self.governor is not None:
                self.governor.after_step(dt)
            self.train_time += dt
            if self.first_step_time is None:
                self.first_step_time = dt
            step = self.global_step
            if step % cfg.log_every == 0 or step == cfg.steps:
                lv, mv = float(loss), float(mse)
                self.history.append({"step": step, "loss": lv, "mse": mv, "psnr": mse_to_psnr(max(mv, 1e-12)),
                                     "lr": self.optimizer.param_groups[0]["lr"], "time": self.train_time})
                if bar is not None:
                    bar.set_postfix(loss=f"{lv:.4f}", psnr=f"{self.history[-1]['psnr']:.2f}")
            if bar is not None:
                bar.update(1)
            if cfg.checkpoint_every and step % cfg.checkpoint_every == 0 and step < cfg.steps:
                self.save_checkpoint()
            if cfg.max_train_seconds is not None and time.perf_counter() - loop_start > cfg.max_train_seconds:
                self.stopped_early = step < cfg.steps
                if self.stopped_early:
                    self.log(f"stopping at step {step}: max_train_seconds={cfg.max_train_seconds} reached")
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
        if self.rays_rendered:
            timing["samples_per_ray_mean"] = self.samples_kept / self.rays_rendered
            if cfg.sampler == "proposal":  # the proposal networks' density evaluations per ray
                timing["proposal_samples_per_ray"] = sum(cfg.proposal_samples)
            else:
                timing["marched_per_ray_mean"] = self.samples_marched / self.rays_rendered
        if governor is not None:
            timing["thread_governor"] = {"switches": governor.switches, "final_choice": governor.current,
                                         "median_step_ms": {str(t): governor.median_ms(t) for t in governor.options}}
        metrics = {"config": cfg.to_dict(), "parameters": self.n_params, "timing": timing}
        if evaluate_after:
            test_ds = load_blender(self.data, "test", downscale=cfg.downscale, load_depth=has_depth_maps(self.data))
            t0 = time.perf_counter()
            metrics.update(evaluate(self.renderer, test_ds, run_dir, cfg, log=log))
            timing["eval_s"] = time.perf_counter() - t0
        timing["total_s"] = time.perf_counter() - self.t_start
        if governor is not None and cfg.threads is not None:
            torch.set_num_threads(cfg.threads)
        write_json(run_dir / "metrics.json", metrics)
        if evaluate_after:
            log(f"test PSNR {metrics['psnr_mean']:.2f} dB, SSIM {metrics['ssim_mean']:.4f} over {metrics['n_views']} "
                f"views; train {loop_time:.1f} s ({timing['step_ms_mean']:.0f} ms/step), eval {timing['eval_s']:.1f} s")
        log(f"results in {run_dir}")
        return TrainResult(run_dir, metrics, self.history, self.renderer)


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
    trainer = Trainer(data, cfg, out_dir=out_dir, name=name, resume=resume, log=log)
    trainer.run(stop_at=stop_at, progress=progress)
    return trainer.finish(evaluate_after=evaluate_after)
