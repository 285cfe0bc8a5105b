"""Evaluation of a trained model on a dataset split: PSNR, SSIM, depth error, images."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .config import TrainConfig
from .data import BlenderDataset
from .metrics import psnr, ssim
from .model import NeRFModel

__all__ = ["evaluate"]


@torch.no_grad()
def evaluate(model: NeRFModel, ds: BlenderDataset, run_dir, cfg: TrainConfig,
             log: Callable[[str], None] = print, write_images: bool = True) -> dict:
    """Render the views of ``ds`` and score them: PSNR and SSIM per view, and their means.

    Renders the first ``cfg.run.eval_views`` views (all with None) in chunks of
    ``cfg.run.eval_chunk`` rays and writes ``test/r_<k>.png`` (ground truth | prediction |
    depth) under ``run_dir``. With ground-truth depth maps, also reports the mean absolute
    z-depth error over pixels that both the ground truth and the prediction (opacity > 0.5)
    cover, with the predicted depth ``depth / opacity``.

    Returns ``{"psnr_mean", "psnr_min", "ssim_mean", "n_views", "views", "render_s", "fps",
    "resolution"[, "depth_mae_mean"]}`` with one dict per view (``view``, ``psnr``, ``ssim``[,
    ``depth_mae``]): ``render_s`` is the time spent rendering the views (the model's forward
    passes, not the ray generation, scoring or image writing), ``fps`` the views rendered per
    second of it at ``resolution`` ``[width, height]``.
    """
    from .viz import colorize_depth, save_png, side_by_side

    model.eval()
    run_dir = Path(run_dir)
    n = len(ds) if cfg.run.eval_views is None else min(cfg.run.eval_views, len(ds))
    views = []
    render_s = 0.0
    for k in range(n):
        if hasattr(model, "render_view"):  # a model that renders whole views (3D Gaussians)
            t0 = time.perf_counter()
            out = model.render_view(ds, k)
        else:
            rays_o, rays_d = ds.rays(k)
            t0 = time.perf_counter()
            out = model.render_rays_chunked(rays_o, rays_d, chunk=cfg.run.eval_chunk)
        render_s += time.perf_counter() - t0
        h, w = ds.height, ds.width
        pred = out.rgb.reshape(h, w, 3).clamp(0.0, 1.0)
        acc = out.acc.reshape(h, w)
        depth = out.depth.reshape(h, w) / acc.clamp_min(1e-6)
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
           "ssim_mean": float(np.mean(ss)) if ss else None, "n_views": n, "views": views,
           "render_s": render_s, "fps": n / render_s if render_s > 0 else None,
           "resolution": [ds.width, ds.height]}
    dm = [v["depth_mae"] for v in views if v.get("depth_mae") is not None]
    if dm:
        res["depth_mae_mean"] = float(np.mean(dm))
    model.train()
    return res
