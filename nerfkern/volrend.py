"""nerfacc 0.5.3's ``rendering``: render rays through a radiance field given as a callback.

It lives in its own module (nerfacc's name, ``volrend``) because the top-level name
``nerfkern.rendering`` is the module of the rendering ops.

The density path runs on nerfkern's fused :func:`~nerfkern.volume_render` (colour,
opacity, depth and weights in one kernel, one backward kernel for all of them); the opacity
path on :func:`~nerfkern.render_weight_from_alpha` and
:func:`~nerfkern.accumulate_along_rays`.
"""

from __future__ import annotations

from collections.abc import MutableMapping
from typing import Callable, Dict, Optional, Tuple

import torch
from torch import Tensor

from nerfkern import _checks as C
from nerfkern.rendering import (accumulate_along_rays, render_transmittance_from_density, render_weight_from_alpha,
                                volume_render)

__all__ = ["rendering", "RenderExtras"]


class RenderExtras(MutableMapping):
    """The ``extras`` of :func:`rendering`: a dict whose ``"trans"`` and ``"alphas"`` (density
    path) are computed on first access, so that a caller who does not read them pays
    nothing for them. Behaves like a ``dict`` (``copy()`` returns one, with every value)."""

    def __init__(self, values: dict, lazy: Optional[Callable[[], dict]] = None, lazy_keys=()) -> None:
        self._values = dict(values)
        self._lazy = lazy
        self._lazy_keys = tuple(lazy_keys)
        self._order = list(self._values) + [k for k in self._lazy_keys if k not in self._values]

    def _force(self) -> None:
        if self._lazy is not None:
            computed, self._lazy = self._lazy(), None
            for k in self._lazy_keys:
                self._values.setdefault(k, computed[k])

    def __getitem__(self, key):
        if key not in self._values and key in self._lazy_keys and self._lazy is not None:
            self._force()
        return self._values[key]

    def __setitem__(self, key, value) -> None:
        if key not in self._order:
            self._order.append(key)
        self._values[key] = value

    def __delitem__(self, key) -> None:
        if key not in self._order:
            raise KeyError(key)
        self._order.remove(key)
        self._values.pop(key, None)
        self._lazy_keys = tuple(k for k in self._lazy_keys if k != key)

    def __iter__(self):
        return iter(list(self._order))

    def __len__(self) -> int:
        return len(self._order)

    def copy(self) -> dict:
        return {k: self[k] for k in self}

    def __repr__(self) -> str:
        return f"RenderExtras({list(self._order)})"


def _check_callback_outputs(name: str, rgbs, values, t_starts: Tensor) -> None:
    if not isinstance(rgbs, Tensor) or rgbs.shape != (*t_starts.shape, 3):
        got = C.shape_str(rgbs) if isinstance(rgbs, Tensor) else type(rgbs).__name__
        raise ValueError(f"rgbs from {name} must have shape {list(t_starts.shape) + [3]}, got {got}")
    if not isinstance(values, Tensor) or values.shape != t_starts.shape:
        what = "sigmas" if name == "rgb_sigma_fn" else "alphas"
        got = C.shape_str(values) if isinstance(values, Tensor) else type(values).__name__
        raise ValueError(f"{what} from {name} must have the shape of t_starts {C.shape_str(t_starts)}, got {got}")


def rendering(
    t_starts: Tensor,
    t_ends: Tensor,
    ray_indices: Optional[Tensor] = None,
    n_rays: Optional[int] = None,
    rgb_sigma_fn: Optional[Callable] = None,
    rgb_alpha_fn: Optional[Callable] = None,
    render_bkgd: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor, Tensor, Dict]:
    """Render rays through the field ``rgb_sigma_fn`` (or ``rgb_alpha_fn``), nerfacc's API.

    ``rgb_sigma_fn(t_starts, t_ends, ray_indices) -> (rgbs [..., 3], sigmas [...])`` gives
    colours and densities at the samples (``rgb_alpha_fn``: colours and opacities; used only
    without ``rgb_sigma_fn``). With ``w_i = T_i alpha_i``::

        colors    = sum_i w_i rgb_i + render_bkgd (1 - opacities)
        opacities = sum_i w_i
        depths    = sum_i w_i (t_start_i + t_end_i) / 2  /  max(opacities, eps)

    (``eps`` the float type's machine epsilon). Differentiable in everything the callback
    returns (and in ``render_bkgd``, ``t_starts``, ``t_ends``); the callback is not called
    when there are no samples.

    Args:
        t_starts, t_ends: ``[n_rays, n_samples]`` (any leading dims), or flattened
            ``[n_samples]`` with ``ray_indices``.
        ray_indices: sorted int64 ``[n_samples]``, for flattened samples (as from
            :meth:`~nerfkern.OccGridEstimator.sampling`).
        n_rays: number of rays with ``ray_indices`` (inferred as ``max + 1`` when None).
        rgb_sigma_fn, rgb_alpha_fn: the field (one of them).
        render_bkgd: background colour ``[3]``.

    Returns:
        ``(colors [n_rays, 3], opacities [n_rays, 1], depths [n_rays, 1], extras)`` (batched:
        the leading dims instead of ``n_rays``); ``extras`` has ``"weights"``, ``"alphas"``,
        ``"trans"``, ``"rgbs"`` and, on the density path, ``"sigmas"``, as in nerfacc.

    Example:
        >>> def field(t_starts, t_ends, ray_indices):
        ...     return torch.ones(t_starts.shape[0], 3), torch.full_like(t_starts, 2.0)
        >>> colors, opacities, depths, extras = rendering(
        ...     torch.tensor([0.0, 0.5, 0.0]), torch.tensor([0.5, 1.0, 0.5]), torch.tensor([0, 0, 1]), n_rays=2,
        ...     rgb_sigma_fn=field)
        >>> [round(v, 4) for v in opacities.flatten().tolist()], sorted(extras)
        ([0.8647, 0.6321], ['alphas', 'rgbs', 'sigmas', 'trans', 'weights'])
    """
    C.check_floats(t_starts=t_starts, t_ends=t_ends, render_bkgd=render_bkgd)
    C.check_same_shape("t_starts", t_starts, t_ends=t_ends)
    if ray_indices is not None:
        C.check_tensor("ray_indices", ray_indices)
        if ray_indices.shape != t_starts.shape:
            raise ValueError(f"t_starts, t_ends and ray_indices must have the same shape [n_samples] (as since "
                             f"nerfacc 0.5.0), got t_starts {C.shape_str(t_starts)} and ray_indices "
                             f"{C.shape_str(ray_indices)}")
    elif n_rays is not None:
        raise ValueError("n_rays is only used with ray_indices")
    if rgb_sigma_fn is None and rgb_alpha_fn is None:
        raise ValueError("At least one of `rgb_sigma_fn` and `rgb_alpha_fn` should be specified.")
    if render_bkgd is not None and render_bkgd.shape != (3,):
        raise ValueError(f"render_bkgd must have shape [3], got {C.shape_str(render_bkgd)}")
    packed = ray_indices is not None
    if not packed and t_starts.dim() < 1:
        raise ValueError(f"t_starts must be [..., n_samples] or flattened with ray_indices, got {C.shape_str(t_starts)}")
    lead = t_starts.shape[:-1] if not packed else None

    fn, name = (rgb_sigma_fn, "rgb_sigma_fn") if rgb_sigma_fn is not None else (rgb_alpha_fn, "rgb_alpha_fn")
    if t_starts.numel() != 0:
        rgbs, values = fn(t_starts, t_ends, ray_indices)
    else:
        rgbs = t_starts.new_empty((*t_starts.shape, 3))
        values = t_starts.new_empty(t_starts.shape)
    _check_callback_outputs(name, rgbs, values, t_starts)
    layout = {"ray_indices": ray_indices, "n_rays": n_rays} if packed else {}
    if not packed:  # rays as rows
        flat = lambda x: x.reshape(-1, x.shape[len(lead)])  # noqa: E731
        ts, te = flat(t_starts), flat(t_ends)
        rgb_in = rgbs.reshape(-1, t_starts.shape[-1], 3)
        val_in = flat(values)
    else:
        ts, te, rgb_in, val_in = t_starts, t_ends, rgbs, values
    eps = torch.finfo(t_starts.dtype).eps

    if rgb_sigma_fn is not None:
        colors, opacities, depths, weights = volume_render(ts, te, val_in, rgb_in, background=render_bkgd, **layout)
        depths = depths / opacities.clamp_min(eps)

        def trans_alphas(ts=ts, te=te, sigmas=val_in):
            trans, alphas = render_transmittance_from_density(ts, te, sigmas, **layout)
            return {"trans": _unflat(trans, lead, t_starts), "alphas": _unflat(alphas, lead, t_starts)}

        extras = RenderExtras({"weights": _unflat(weights, lead, t_starts)}, trans_alphas, ("alphas", "trans"))
        extras["sigmas"] = values
        extras["rgbs"] = rgbs
    else:
        weights, trans = render_weight_from_alpha(val_in, **layout)
        colors = accumulate_along_rays(weights, rgb_in, **layout)
        opacities = accumulate_along_rays(weights, None, **layout)
        depths = accumulate_along_rays(weights, ((ts + te) * 0.5)[..., None], **layout)
        depths = depths / opacities.clamp_min(eps)
        if render_bkgd is not None:
            colors = colors + render_bkgd * (1.0 - opacities)
        extras = RenderExtras({"weights": _unflat(weights, lead, t_starts), "trans": _unflat(trans, lead, t_starts),
                               "rgbs": rgbs, "alphas": values})
    if not packed:
        colors, opacities, depths = (x.reshape(*lead, x.shape[-1]) for x in (colors, opacities, depths))
    return colors, opacities, depths, extras


def _unflat(x: Tensor, lead, like: Tensor) -> Tensor:
    return x if lead is None else x.reshape(like.shape)
