"""The 3DGS training run: a :class:`~nerfkern.nerf.train.Trainer` whose model is a
:class:`~nerfkern.nerf.splat.GaussianModel` and whose step renders one training view.

Setup: the Gaussians from ``points`` (e.g. a COLMAP reconstruction's, with colours) when
given, else ``init_points`` random points in the scene box; one Adam with a parameter group
per Gaussian parameter (the original's learning rates; ``means`` times the scene scale -
the largest camera distance from the cameras' centroid times 1.1, as gsplat - decayed
exponentially to 1% over ``steps``); the :class:`DefaultStrategy`. A step: the next view of
a shuffled pass over the training views, the SH degree of the step, render, L1 + D-SSIM,
backward, the strategy's statistics and refinement, Adam. The loop, the time limit, the
history, the curve, the evaluation and ``metrics.json`` are the :class:`Trainer`'s; the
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
from ..io import write_json
from ..train import Trainer, TrainResult, load_split
from .loss import splat_loss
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

    def __init__(self, data, cfg: TrainConfig, *, out_dir="runs", name: Optional[str] = None, resume: bool = False,
                 log: Callable[[str], None] = print, points=None, colors=None) -> None:
        self.t_start = time.perf_counter()
        validate_config(cfg)
        if not isinstance(cfg.field, GaussianFieldConfig):
            raise ValueError(f"SplatTrainer needs the 'gaussians' field, got {cfg.field.kind!r}")
        if resume:
            raise ValueError("resume is not supported for the 'gaussians' field yet: start a new run")
        self.data, self.log, self.cfg = Path(data), log, cfg
        name = name or f"{cfg.preset}-{cfg.backend}-{time.strftime('%Y%m%d-%H%M%S')}"
        run_dir = Path(out_dir) / name
        if (run_dir / "checkpoint.pt").exists():
            raise FileExistsError(f"{run_dir} already holds a run (checkpoint.pt): choose another name")
        run_dir.mkdir(parents=True, exist_ok=True)
        self.run_dir, self.start_step = run_dir, 0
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
        if points is None and ds.points is not None and len(ds.points) > 0:  # a COLMAP capture's sparse points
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
        o = cfg.optim
        lrs = {"means": f.means_lr * self.scene_scale, "scales": f.scales_lr, "quats": f.quats_lr,
               "opacities": f.opacities_lr, "sh0": f.sh0_lr, "shN": f.shN_lr}
        groups = [{"params": [self.model.params[n]], "lr": lrs[n], "name": n} for n in GaussianModel.PARAM_NAMES]
        self.optimizer = torch.optim.Adam(groups, eps=1e-15, betas=tuple(o.adam_betas))
        steps = o.steps
        decay = [lambda s: 0.01 ** (min(s, steps) / steps)] + [lambda s: 1.0] * (len(groups) - 1)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, decay)
        self.strategy = DefaultStrategy(cfg.sampler, self.scene_scale)
        self.strategy.check_sanity(self.model, self.optimizer)
        self.gen = torch.Generator().manual_seed(cfg.run.seed)
        self.strategy.generator = self.gen
        self.cameras = [view_camera(ds, k) for k in range(len(ds))]
        self._order: List[int] = []
        self.history: List[dict] = []
        self.global_step, self.train_time = 0, 0.0
        self.counts = {"rays": 0, "samples": 0, "marched": 0, "proposal": 0}
        write_json(run_dir / "config.json", cfg.to_dict())
        self.n_params = sum(p.numel() for p in self.model.parameters())
        self.governor = None
        self.loop_time, self.first_step_time, self.stopped_early = 0.0, None, False
        log(f"run folder: {run_dir}")
        log(f"training {cfg.preset} on {self.data}: {len(ds)} views {ds.width}x{ds.height}, 3D Gaussians from {init}, "
            f"SH degree {f.sh_degree}, scene scale {self.scene_scale:.3f}, {o.steps} steps x 1 view")

    # ------------------------------------------------------------------ step
    def next_batch(self) -> ViewBatch:
        """The next training view of a shuffled pass over all of them (the trainer's generator)."""
        if not self._order:
            self._order = torch.randperm(len(self.train_ds), generator=self.gen).tolist()
        k = self._order.pop()
        viewmat, K = self.cameras[k]
        return ViewBatch(k, viewmat, K, self.train_ds.images[k].to(torch.float32))

    def step(self, batch: ViewBatch):
        """Render ``batch``'s view, L1 + D-SSIM, backward, densification, Adam. Returns the
        detached ``(loss, mse)``."""
        f, ds, m = self.cfg.field, self.train_ds, self.model
        step = self.global_step
        m.set_sh_degree_for_step(step, f.sh_degree_interval)
        rgb, _, _, info = m.render(batch.viewmat, batch.K, ds.width, ds.height, absgrad=self.cfg.sampler.absgrad)
        loss, mse = splat_loss(rgb, batch.rgb, f.ssim_lambda)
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
