"""The 3DGS training run: a :class:`~nerfkern.nerf.train.Trainer` whose model is a
:class:`~nerfkern.nerf.splat.GaussianModel` and whose step renders one training view.

Setup: the Gaussians from ``points`` (e.g. a COLMAP reconstruction's, with colours) when
given, else ``init_points`` random points in the scene box; one Adam with a parameter group
per Gaussian parameter (the original's learning rates; ``means`` times the scene scale -
the largest camera distance from the cameras' centroid times 1.1, as gsplat - decayed
exponentially to 1% over ``steps``; torch's fused kernel with ``adam_fused``); the
:class:`DefaultStrategy`. A step: the next view of a shuffled pass over the training views,
the SH degree of the step, render, L1 + D-SSIM (each image's two blurred SSIM maps made once,
:class:`~nerfkern.nerf.splat.loss.SSIMTarget`), backward, the strategy's statistics and
refinement, Adam. The loop, the time limit, the history, the curve, the evaluation and ``metrics.json`` are the :class:`Trainer`'s; the
run folder also gets ``point_cloud.ply`` (:func:`~nerfkern.nerf.splat.export_ply`) and
``metrics.json`` the strategy's refinements and the Gaussian count.
"""

from __future__ import annotations

import random
import time
from pathlib import Path
from typing import Callable, List, Optional

import numpy as np
import torch

from ..config import GaussianFieldConfig, TrainConfig, validate_config
from ..io import save_torch, write_json
from ..train import CHECKPOINT_FORMAT, Trainer, TrainResult, _rng_state, load_split, open_run
from .loss import SSIMTarget, splat_loss
from .model import GaussianModel, view_camera
from .ply import export_ply
from .strategy import DefaultStrategy

__all__ = ["SplatTrainer", "ViewBatch", "train_splat"]


class ViewBatch:
    """One training view: ``viewmat [4, 4]``, ``K [3, 3]``, ``rgb [H, W, 3]``."""

    def __init__(self, index: int, viewmat, K, rgb) -> None:
        self.index, self.viewmat, self.K, self.rgb = index, viewmat, K, rgb


class SplatTrainer(Trainer):
    """A 3DGS run (see the module docstring); arguments as :class:`Trainer`, plus ``points``
    ``[N, 3]`` (and ``colors`` ``[N, 3]`` in [0, 1]) to start from."""

    #: The most float32 elements the training images' SSIM targets
    #: (:class:`~nerfkern.nerf.splat.loss.SSIMTarget`, two blurred maps per channel) may hold
    #: together to be kept between steps (64 Mi elements, 256 MiB).
    SSIM_TARGET_CACHE_ELEMENTS = 1 << 26

    def __init__(self, data, cfg: TrainConfig, *, out_dir="runs", name: Optional[str] = None, resume: bool = False,
                 log: Callable[[str], None] = print, points=None, colors=None) -> None:
        self.t_start = time.perf_counter()
        validate_config(cfg)
        if not isinstance(cfg.field, GaussianFieldConfig):
            raise ValueError(f"SplatTrainer needs the 'gaussians' field, got {cfg.field.kind!r}")
        run_dir, ckpt, cfg = open_run(out_dir, name, cfg, cfg, resume)
        self.data, self.log, self.cfg = Path(data), log, cfg
        run_dir.mkdir(parents=True, exist_ok=True)
        self.run_dir, self.start_step = run_dir, 0 if ckpt is None else ckpt["step"]
        if cfg.run.threads is not None:
            torch.set_num_threads(cfg.run.threads)
        torch.manual_seed(cfg.run.seed)
        np.random.seed(cfg.run.seed)
        random.seed(cfg.run.seed)

        t0 = time.perf_counter()
        ds = self.train_ds = load_split(self.data, "train", cfg)
        self.t_load = time.perf_counter() - t0
        f = cfg.field
        cams = ds.poses[:, :3, 3].to(torch.float32)
        self.scene_scale = float((cams - cams.mean(0)).norm(dim=1).max()) * 1.1
        kw = dict(sh_degree=f.sh_degree, init_opacity=f.init_opacity, init_scale=f.init_scale, tile_size=f.tile_size)
        if ckpt is not None:  # the checkpoint's Gaussians replace these (one point is enough to build the model)
            points, colors = torch.zeros(1, 3), None
        elif points is None and ds.points is not None and len(ds.points) > 0:  # a COLMAP capture's sparse points
            points = ds.points.to(torch.float32)
            colors = None if ds.point_colors is None else ds.point_colors.to(torch.float32) / 255.0
        if points is not None:
            self.model = GaussianModel.from_points(points, colors, **kw)
            init = f"{self.model.num_gaussians} given points"
        else:
            aabb = ds.aabb if isinstance(cfg.data.aabb, str) else cfg.data.aabb
            if aabb is None:
                r = self.scene_scale
                aabb = (-r, -r, -r, r, r, r)
            self.model = GaussianModel.random_in_box(f.init_points, aabb, **kw)
            init = f"{f.init_points} random points in the box {tuple(round(v, 3) for v in aabb)}"
        if ckpt is not None:
            self._load_model(ckpt)
            init = f"the checkpoint's {self.model.num_gaussians}"
        o = cfg.optim
        lrs = {"means": f.means_lr * self.scene_scale, "scales": f.scales_lr, "quats": f.quats_lr,
               "opacities": f.opacities_lr, "sh0": f.sh0_lr, "shN": f.shN_lr}
        groups = [{"params": [self.model.params[n]], "lr": lrs[n], "name": n} for n in GaussianModel.PARAM_NAMES]
        self.optimizer = torch.optim.Adam(groups, eps=1e-15, betas=tuple(o.adam_betas), fused=o.adam_fused or None)
        steps = o.steps
        decay = [lambda s: 0.01 ** (min(s, steps) / steps)] + [lambda s: 1.0] * (len(groups) - 1)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, decay)
        self.strategy = DefaultStrategy(cfg.sampler, self.scene_scale)
        self.strategy.check_sanity(self.model, self.optimizer)
        self.gen = torch.Generator().manual_seed(cfg.run.seed)
        self.strategy.generator = self.gen
        self.cameras = [view_camera(ds, k) for k in range(len(ds))]
        self._order: List[int] = []
        # each training image's SSIM target (its two blurred maps), made the first time it is drawn;
        # kept while they fit in SSIM_TARGET_CACHE_ELEMENTS, made afresh every step beyond that
        h, w = max(ds.height - 10, 0), max(ds.width - 10, 0)
        self._cache_targets = len(ds) * 6 * h * w <= self.SSIM_TARGET_CACHE_ELEMENTS
        self._targets: dict = {}
        self.history: List[dict] = []
        self.global_step, self.train_time = 0, 0.0
        self.counts = {"rays": 0, "samples": 0, "marched": 0, "proposal": 0}
        if ckpt is not None:
            self._load_training_state(ckpt)
            log(f"resumed {run_dir} at step {self.global_step}")
        write_json(run_dir / "config.json", cfg.to_dict())
        self.n_params = sum(p.numel() for p in self.model.parameters())
        self.governor = None
        self.loop_time, self.first_step_time, self.stopped_early = 0.0, None, False
        log(f"run folder: {run_dir}")
        log(f"training {cfg.preset} on {self.data}: {len(ds)} views {ds.width}x{ds.height}, 3D Gaussians from {init}, "
            f"SH degree {f.sh_degree}, scene scale {self.scene_scale:.3f}, {o.steps} steps x 1 view")

    # ------------------------------------------------------------------ checkpoint
    def _unfit(self, why: str) -> ValueError:
        return ValueError(f"cannot resume {self.run_dir}: its checkpoint does not fit this run ({why})")

    def _load_model(self, ckpt: dict) -> None:
        """The checkpoint's Gaussians (their count is the checkpoint's)."""
        if ckpt.get("kind") != "gaussians":
            raise self._unfit("it holds no 3D Gaussians")
        state = ckpt["model"]
        k = (self.cfg.field.sh_degree + 1) ** 2 - 1
        shn = state.get("params.shN")
        if shn is None or shn.dim() != 3 or shn.shape[1] != k:
            raise self._unfit(f"SH degree {self.cfg.field.sh_degree} needs shN [N, {k}, 3], the checkpoint has "
                              f"{None if shn is None else list(shn.shape)}")
        try:
            self.model.load_state_dict(state)
        except (KeyError, RuntimeError) as exc:
            raise self._unfit(str(exc)) from None
        n = self.model.num_gaussians
        for name, p in self.model.params.items():
            if p.shape[0] != n:
                raise self._unfit(f"{name} has {p.shape[0]} rows for {n} Gaussians")

    def _load_training_state(self, ckpt: dict) -> None:
        """Optimiser (per-parameter moments), scheduler, strategy, the view order, RNG states,
        step, SH degree and history from ``ckpt``."""
        try:
            names = [g["name"] for g in ckpt["optimizer"]["param_groups"]]
            if names != list(GaussianModel.PARAM_NAMES):
                raise ValueError(f"optimiser groups {names}")
            self.optimizer.load_state_dict(ckpt["optimizer"])
            for group in self.optimizer.param_groups:
                p = group["params"][0]
                for key, v in self.optimizer.state.get(p, {}).items():
                    if key != "step" and v.shape != p.shape:
                        raise ValueError(f"the {group['name']} moment {key} is {list(v.shape)}, the parameter "
                                         f"{list(p.shape)}")
            self.scheduler.load_state_dict(ckpt["scheduler"])
            self.strategy.load_state_dict(ckpt["strategy"])
            for key, v in self.strategy.state.items():
                if v is not None and v.shape[0] != self.model.num_gaussians:
                    raise ValueError(f"the strategy's {key} has {v.shape[0]} rows")
            self.gen.set_state(ckpt["generator"])
        except (KeyError, RuntimeError, ValueError) as exc:
            raise self._unfit(str(exc)) from None
        torch.set_rng_state(ckpt["rng"]["torch"])
        np.random.set_state(ckpt["rng"]["numpy"])
        random.setstate(ckpt["rng"]["python"])
        self._order = list(ckpt["order"])
        self.model.active_sh_degree = int(ckpt["active_sh_degree"])
        self.global_step, self.history, self.train_time = ckpt["step"], ckpt["history"], ckpt.get("train_time", 0.0)

    def save_checkpoint(self) -> None:
        """Write ``checkpoint.pt`` (atomically): :meth:`Trainer.save_checkpoint`'s content (the
        Gaussians, whatever their count, and Adam's moments for each) plus the strategy's
        state, the order of the views left in this pass and the active SH degree."""
        save_torch(self.run_dir / "checkpoint.pt",
                   {"format": CHECKPOINT_FORMAT, "kind": "gaussians", "config": self.cfg.to_dict(),
                    "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                    "scheduler": self.scheduler.state_dict(), "strategy": self.strategy.state_dict(),
                    "order": list(self._order), "active_sh_degree": self.model.active_sh_degree,
                    "generator": self.gen.get_state(), "rng": _rng_state(), "step": self.global_step,
                    "history": self.history, "train_time": self.train_time})

    # ------------------------------------------------------------------ step
    def next_batch(self) -> ViewBatch:
        """The next training view of a shuffled pass over all of them (the trainer's generator)."""
        if not self._order:
            self._order = torch.randperm(len(self.train_ds), generator=self.gen).tolist()
        k = self._order.pop()
        viewmat, K = self.cameras[k]
        return ViewBatch(k, viewmat, K, self.train_ds.images[k].to(torch.float32))

    def _ssim_target(self, batch: ViewBatch) -> Optional[SSIMTarget]:
        """``batch``'s SSIM target: the cached one of its image, else made (and cached while the
        targets fit); None without an SSIM term."""
        if self.cfg.field.ssim_lambda == 0:
            return None
        target = self._targets.get(batch.index)
        if target is None or not (target.gt is batch.rgb or (target.gt.shape == batch.rgb.shape
                                                              and torch.equal(target.gt, batch.rgb))):
            target = SSIMTarget(batch.rgb)
            if self._cache_targets:
                self._targets[batch.index] = target
        return target

    def step(self, batch: ViewBatch):
        """Render ``batch``'s view, L1 + D-SSIM, backward, densification, Adam. Returns the
        detached ``(loss, mse)``."""
        f, ds, m = self.cfg.field, self.train_ds, self.model
        step = self.global_step
        m.set_sh_degree_for_step(step, f.sh_degree_interval)
        rgb, _, _, info = m.render(batch.viewmat, batch.K, ds.width, ds.height, absgrad=self.cfg.sampler.absgrad)
        loss, mse = splat_loss(rgb, batch.rgb, f.ssim_lambda, self._ssim_target(batch))
        self.strategy.step_pre_backward(info)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.strategy.step_post_backward(m, self.optimizer, step, info)
        self.optimizer.step()
        self.scheduler.step()
        self.global_step += 1
        return loss.detach(), mse.detach()

    # ------------------------------------------------------------------ results
    def finish(self, *, evaluate_after: bool = True) -> TrainResult:
        """As :meth:`Trainer.finish`, plus ``point_cloud.ply`` and the strategy's record."""
        self.model.active_sh_degree = self.model.sh_degree if self.global_step >= \
            self.model.sh_degree * self.cfg.field.sh_degree_interval else self.model.active_sh_degree
        self.n_params = sum(p.numel() for p in self.model.parameters())
        t0 = time.perf_counter()
        export_ply(self.model, self.run_dir / "point_cloud.ply")
        ply_s = time.perf_counter() - t0
        result = super().finish(evaluate_after=evaluate_after)
        res = result.metrics
        res["gaussians"] = self.model.num_gaussians
        res["refinements"] = self.strategy.history
        res["timing"]["ply_s"] = ply_s
        if evaluate_after:
            res["render_fps"] = self.render_fps()
        write_json(self.run_dir / "metrics.json", res)
        self.log(f"{self.model.num_gaussians} Gaussians; {self.run_dir / 'point_cloud.ply'}; "
                 f"test-view render {res.get('render_fps', float('nan')):.1f} fps")
        return result

    @torch.no_grad()
    def render_fps(self, repeats: int = 20) -> float:
        """Frames per second rendering the first test view (RGB only), after one warm-up."""
        test = load_split(self.data, "test", self.cfg)
        viewmat, K = view_camera(test, 0)
        self.model.render(viewmat, K, test.width, test.height)
        t0 = time.perf_counter()
        for _ in range(repeats):
            self.model.render(viewmat, K, test.width, test.height)
        return repeats / (time.perf_counter() - t0)


def train_splat(data, cfg: TrainConfig, *, out_dir="runs", name: Optional[str] = None, resume: bool = False,
                progress: bool = True, evaluate_after: bool = True, stop_at: Optional[int] = None,
                log: Callable[[str], None] = print, points=None, colors=None) -> TrainResult:
    """:func:`nerfkern.nerf.train.train` for the ``gaussians`` field (same arguments, plus
    ``points`` / ``colors`` to start from): a :class:`SplatTrainer` set up, run and finished."""
    trainer = SplatTrainer(data, cfg, out_dir=out_dir, name=name, resume=resume, log=log, points=points,
                           colors=colors)
    trainer.run(stop_at=stop_at, progress=progress)
    return trainer.finish(evaluate_after=evaluate_after)
