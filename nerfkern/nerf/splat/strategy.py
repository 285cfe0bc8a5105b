"""gsplat's default densification strategy (``gsplat.strategy.DefaultStrategy``, 1.5.3) for a
:class:`~nerfkern.nerf.splat.GaussianModel` trained by one Adam whose parameter groups are
the model's parameters (group ``"name"`` = parameter name).

Every step after backward, the norm of each visible Gaussian's screen-space mean gradient
(scaled to pixels: ``x * width / 2``, ``y * height / 2``) is accumulated in ``state["grad2d"]``
and its visibility in ``state["count"]``. Every ``refine_every`` steps in
``(refine_start_iter, refine_stop_iter)``:

* **clone** the Gaussians of mean gradient > ``grow_grad2d`` and largest scale <=
  ``grow_scale3d * scene_scale`` (an identical copy, fresh optimiser moments);
* **split** those of high gradient and larger scale into two, sampled from the Gaussian,
  scales / 1.6 (the original is removed);
* **prune** those of opacity < ``prune_opa`` and, once opacities have been reset, those larger
  than ``prune_scale3d * scene_scale``;

then the accumulators restart. Every ``reset_every`` steps opacities are clamped to at most
``2 * prune_opa`` (their Adam moments zeroed).
"""

from __future__ import annotations

from typing import Callable, Dict, Optional

import torch
from torch import Tensor, nn

__all__ = ["DefaultStrategy", "duplicate", "split", "remove", "reset_opacity"]


def _update(model, optimizer, param_fn: Callable[[str, Tensor], Tensor],
            optim_fn: Callable[[str, Tensor], Tensor], names=None) -> None:
    """Replace each parameter by ``param_fn(name, p)`` and its Adam moments by ``optim_fn``."""
    names = model.PARAM_NAMES if names is None else names
    for group in optimizer.param_groups:
        name = group.get("name")
        if name not in names:
            continue
        old = group["params"][0]
        new = nn.Parameter(param_fn(name, old.detach()).contiguous())
        st = optimizer.state.pop(old, None)
        if st:
            st = {k: v if k == "step" else optim_fn(k, v) for k, v in st.items()}
            optimizer.state[new] = st
        group["params"][0] = new
        model.params[name] = new


def _quat_to_rotmat(q: Tensor) -> Tensor:
    w, x, y, z = torch.nn.functional.normalize(q, dim=-1).unbind(-1)
    return torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], dim=-1).reshape(-1, 3, 3)


@torch.no_grad()
def duplicate(model, optimizer, state: Dict[str, Tensor], mask: Tensor) -> None:
    """Append a copy of the Gaussians of ``mask``."""
    sel = mask.nonzero()[:, 0]
    _update(model, optimizer, lambda n, p: torch.cat([p, p[sel]]),
            lambda k, v: torch.cat([v, torch.zeros_like(v[sel])]))
    for k, v in state.items():
        if isinstance(v, Tensor):
            state[k] = torch.cat([v, v[sel]])


@torch.no_grad()
def split(model, optimizer, state: Dict[str, Tensor], mask: Tensor, revised_opacity: bool = False,
          generator: Optional[torch.Generator] = None) -> None:
    """Replace each Gaussian of ``mask`` by two, centred on samples of it, scales / 1.6."""
    sel = mask.nonzero()[:, 0]
    rest = (~mask).nonzero()[:, 0]
    p = model.params
    scales = torch.exp(p["scales"][sel])
    rot = _quat_to_rotmat(p["quats"][sel])
    noise = torch.randn(2, len(sel), 3, generator=generator)
    samples = torch.einsum("nij,nj,bnj->bni", rot, scales, noise)

    def param_fn(name: str, v: Tensor) -> Tensor:
        reps = [2] + [1] * (v.dim() - 1)
        if name == "means":
            new = (v[sel] + samples).reshape(-1, 3)
        elif name == "scales":
            new = torch.log(scales / 1.6).repeat(2, 1)
        elif name == "opacities" and revised_opacity:
            new = torch.logit(1.0 - torch.sqrt(1.0 - torch.sigmoid(v[sel]))).repeat(reps)
        else:
            new = v[sel].repeat(reps)
        return torch.cat([v[rest], new])

    _update(model, optimizer, param_fn,
            lambda k, v: torch.cat([v[rest], torch.zeros((2 * len(sel),) + v.shape[1:], dtype=v.dtype)]))
    for k, v in state.items():
        if isinstance(v, Tensor):
            state[k] = torch.cat([v[rest], v[sel].repeat([2] + [1] * (v.dim() - 1))])


@torch.no_grad()
def remove(model, optimizer, state: Dict[str, Tensor], mask: Tensor) -> None:
    """Drop the Gaussians of ``mask``."""
    sel = (~mask).nonzero()[:, 0]
    _update(model, optimizer, lambda n, p: p[sel], lambda k, v: v[sel])
    for k, v in state.items():
        if isinstance(v, Tensor):
            state[k] = v[sel]


@torch.no_grad()
def reset_opacity(model, optimizer, value: float) -> None:
    """Clamp every opacity to at most ``value`` and zero the opacities' Adam moments."""
    limit = float(torch.logit(torch.tensor(value)))
    _update(model, optimizer, lambda n, p: p.clamp_max(limit), lambda k, v: torch.zeros_like(v),
            names=("opacities",))


class DefaultStrategy:
    """gsplat's ``DefaultStrategy`` (see the module docstring); ``cfg`` a
    :class:`~nerfkern.nerf.config.DefaultStrategyConfig`, ``scene_scale`` the scale the 3D
    thresholds are relative to. :attr:`state` holds ``grad2d [N]`` and ``count [N]``;
    :attr:`history` one ``{step, cloned, split, pruned, reset, gaussians}`` per refinement."""

    def __init__(self, cfg, scene_scale: float = 1.0) -> None:
        cfg.validate()
        self.cfg = cfg
        self.scene_scale = float(scene_scale)
        self.state: Dict[str, Optional[Tensor]] = {"grad2d": None, "count": None}
        self.history = []
        self.generator: Optional[torch.Generator] = None

    def check_sanity(self, model, optimizer) -> None:
        names = {g.get("name") for g in optimizer.param_groups}
        missing = set(model.PARAM_NAMES) - names
        if missing:
            raise ValueError(f"the optimiser needs one parameter group per Gaussian parameter (named); "
                             f"missing {sorted(missing)}")

    def step_pre_backward(self, info: dict) -> None:
        """Keep the screen-space means' gradient (``info`` the rasterizer's ``meta``)."""
        info["means2d"].retain_grad()

    @torch.no_grad()
    def step_post_backward(self, model, optimizer, step: int, info: dict) -> dict:
        """Accumulate the gradient statistics and refine / reset at their steps (``step`` the
        0-based step just computed, as gsplat's trainer passes). Returns what it did."""
        cfg = self.cfg
        done = {"cloned": 0, "split": 0, "pruned": 0, "reset": False}
        if step >= cfg.refine_stop_iter:
            return done
        self._update_state(model, info)
        if step > cfg.refine_start_iter and step % cfg.refine_every == 0 \
                and step % cfg.reset_every >= cfg.pause_refine_after_reset:
            done["cloned"], done["split"] = self._grow(model, optimizer, step)
            done["pruned"] = self._prune(model, optimizer, step)
            self.state["grad2d"].zero_()
            self.state["count"].zero_()
        if step % cfg.reset_every == 0 and step > 0:
            reset_opacity(model, optimizer, value=cfg.prune_opa * 2.0)
            done["reset"] = True
        if done["cloned"] or done["split"] or done["pruned"] or done["reset"]:
            self.history.append({"step": step, **done, "gaussians": model.num_gaussians})
        return done

    def _update_state(self, model, info: dict) -> None:
        m2d = info["means2d"]
        grads = m2d.absgrad if self.cfg.absgrad else m2d.grad
        if grads is None:
            raise ValueError("the screen-space means carry no gradient: call step_pre_backward before backward"
                             + (" (and render with absgrad=True)" if self.cfg.absgrad else ""))
        grads = grads.clone()
        n_cams = info["n_cameras"]
        grads[..., 0] *= info["width"] / 2.0 * n_cams
        grads[..., 1] *= info["height"] / 2.0 * n_cams
        n = model.num_gaussians
        if self.state["grad2d"] is None or self.state["grad2d"].shape[0] != n:
            self.state["grad2d"] = torch.zeros(n)
            self.state["count"] = torch.zeros(n)
        radii = info["radii"]
        vis = (radii > 0).all(dim=-1) if radii.dim() == grads.dim() else radii > 0  # [C, N]
        gs_ids = vis.nonzero()[:, -1]
        self.state["grad2d"].index_add_(0, gs_ids, grads[vis].norm(dim=-1).to(torch.float32))
        self.state["count"].index_add_(0, gs_ids, torch.ones_like(gs_ids, dtype=torch.float32))

    def _grow(self, model, optimizer, step: int):
        count = self.state["count"]
        grads = self.state["grad2d"] / count.clamp_min(1)
        high = grads > self.cfg.grow_grad2d
        small = torch.exp(model.params["scales"]).max(dim=-1).values <= self.cfg.grow_scale3d * self.scene_scale
        is_dupli = high & small
        n_dupli = int(is_dupli.sum())
        if n_dupli:
            duplicate(model, optimizer, self.state, is_dupli)
        is_split = high & ~small
        is_split = torch.cat([is_split, torch.zeros(n_dupli, dtype=torch.bool)])
        n_split = int(is_split.sum())
        if n_split:
            split(model, optimizer, self.state, is_split, self.cfg.revised_opacity, generator=self.generator)
        return n_dupli, n_split

    def _prune(self, model, optimizer, step: int) -> int:
        p = model.params
        is_prune = torch.sigmoid(p["opacities"]) < self.cfg.prune_opa
        if step > self.cfg.reset_every:
            is_prune |= torch.exp(p["scales"]).max(dim=-1).values > self.cfg.prune_scale3d * self.scene_scale
        n = int(is_prune.sum())
        if n:
            remove(model, optimizer, self.state, is_prune)
        return n

    def state_dict(self) -> dict:
        return {"state": dict(self.state), "history": list(self.history), "scene_scale": self.scene_scale}

    def load_state_dict(self, d: dict) -> None:
        self.state = dict(d["state"])
        self.history = list(d["history"])
        self.scene_scale = float(d["scene_scale"])
