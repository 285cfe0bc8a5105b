"""One NeRF training step of the demo preset, on the warp backend and on the torch backend.

    python -m nerfkern.bench.bench_nerf [--steps N] [--quick] [--device cuda]   # median step time per backend

Both backends run the very same model (:class:`nerfkern.nerf.model.NeRFModel`)
with the same networks, rays and seeds; only the ops differ (nerfkern's Warp ops vs their
twins in :mod:`nerfkern.reference`). ``cases()`` follows the suite's convention (see
:mod:`nerfkern.bench`); standalone, the backends' steps are interleaved.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

from nerfkern.nerf.config import make_config
from nerfkern.nerf.model import NeRFModel, build_model
from nerfkern.nerf.runtime import tune_allocator

from .measure import synchronize


def _rays(n: int, seed: int = 0):
    """Rays of cameras on a radius-4 sphere looking at the origin (through the demo's scene box)."""
    g = torch.Generator().manual_seed(seed)
    eye = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1) * 4.0
    target = (torch.rand(n, 3, generator=g) - 0.5) * 1.0  # inside the box: every ray meets it
    return eye, torch.nn.functional.normalize(target - eye, dim=-1), torch.rand(n, 3, generator=g)


def make_step(backend: str, preset: str = "demo", batch_rays: int | None = None, seed: int = 0, device: str = "cpu",
              **overrides):
    """A zero-argument callable running one optimisation step (forward, loss, backward, Adam) on ``device``."""
    cfg = make_config(preset, backend=backend, **({"batch_rays": batch_rays} if batch_rays else {}), **overrides)
    torch.manual_seed(seed)
    model: NeRFModel = build_model(cfg, 2.0, 6.0, aabb=(-1.0, -1.0, -0.85, 1.1, 1.1, 0.65)).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.optim.lr)
    rays_o, rays_d, rgb = (t.to(device) for t in _rays(cfg.optim.batch_rays, seed))
    gen = torch.Generator(device=device).manual_seed(seed)

    def step():
        loss = model.loss(model(rays_o, rays_d, perturb=True, generator=gen), rgb).total
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def cases(quick: bool = False, device: str = "cpu") -> list:
    batch = 64 if quick else None
    return [{
        "name": "NeRF training step (demo preset)",
        "size": f"{batch or make_config('demo').optim.batch_rays} rays",
        "fns": {"warp": make_step("warp", batch_rays=batch, device=device),
                "torch eager": make_step("torch", batch_rays=batch, device=device)},
    }]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m nerfkern.bench.bench_nerf", description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=20, help="timed steps per backend (after 3 warm-up steps)")
    p.add_argument("--quick", action="store_true", help="64-ray batches, 2 steps")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    args = p.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda: no CUDA device available (torch.cuda.is_available() is False)")
    tune_allocator()
    torch.set_num_threads(args.threads)
    steps = 2 if args.quick else args.steps
    for case in cases(args.quick, args.device):
        print(f"{case['name']} [{case['size']}], {args.threads} threads, median of {steps} steps")
        times = {}
        # interleave the backends so that background load hits both alike
        fns = case["fns"]
        for fn in fns.values():
            for _ in range(1 if args.quick else 3):
                fn()
        samples = {k: [] for k in fns}
        for _ in range(steps):
            for k, fn in fns.items():
                synchronize(args.device)
                t0 = time.perf_counter()
                fn()
                synchronize(args.device)
                samples[k].append(time.perf_counter() - t0)
        for k, v in samples.items():
            times[k] = statistics.median(v)
            print(f"  {k:<12} {times[k] * 1e3:8.1f} ms/step")
        print(f"  warp / torch = {times['warp'] / times['torch eager']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
