"""Regularisation losses along rays, as torch custom ops over Warp kernels.

``distortion_loss`` is Mip-NeRF 360's distortion loss (the remedy for "floaters"), in the
O(N) prefix-sum form of DVGOv2, with a hand-written O(N) backward.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from nerfkern import _checks as C
from nerfkern._launch import arr, launch, per_sample_like
from nerfkern._op import KernelOp
from nerfkern.kernels import losses as K
from nerfkern.pack import check_sorted, n_rays, resolve_layout

__all__ = ["distortion_loss"]


def _distortion_forward(weights: Tensor, t_starts: Tensor, t_ends: Tensor, packed_info: Tensor, stride: int,
                        covers_all: bool) -> Tuple[Tensor, Tensor]:
    rays = n_rays(weights, packed_info, stride)
    loss = weights.new_empty((rays,))
    totals = weights.new_empty((rays, 2), dtype=torch.float64)
    launch(K.distortion_loss_fwd_kernel, rays,
           [arr(packed_info), stride, arr(weights), arr(t_starts), arr(t_ends), arr(loss), arr(totals)],
           weights.device, weights.shape[0])
    return loss, totals


def _distortion_backward(saved, grads, needs) -> dict:
    weights, covers_all = saved.weights, saved.covers_all
    need_t = needs.t_starts or needs.t_ends
    # samples outside every ray (gaps in a packed buffer) get zero gradient
    grad_w = per_sample_like(weights, covers_all)
    t_like = weights if need_t else weights.new_empty((0,))
    grad_ts = per_sample_like(t_like, covers_all)
    grad_te = per_sample_like(t_like, covers_all)
    launch(K.distortion_loss_bwd_kernel, saved.totals.shape[0],
           [arr(saved.packed_info), saved.stride, arr(weights), arr(saved.t_starts), arr(saved.t_ends),
            arr(saved.totals), arr(grads.loss), int(need_t), arr(grad_w), arr(grad_ts), arr(grad_te)],
           weights.device, weights.shape[0])
    out = {"weights": grad_w}
    if need_t:
        out.update(t_starts=grad_ts, t_ends=grad_te)
    return out


_distortion = KernelOp("distortion_loss", _distortion_forward, outputs=("loss", "totals"),
                       backward=_distortion_backward, differentiable=("weights", "t_starts", "t_ends"),
                       differentiable_outputs=("loss",), save=("weights", "t_starts", "t_ends", "packed_info", "totals"))


def distortion_loss(weights: Tensor, t_starts: Tensor, t_ends: Tensor, packed_info: Optional[Tensor] = None,
                    ray_indices: Optional[Tensor] = None, n_rays: Optional[int] = None) -> Tensor:
    """Mip-NeRF 360's distortion loss of each ray, in O(samples) forward and backward.

    With midpoints ``m_i = (t_start_i + t_end_i) / 2`` and lengths ``delta_i = t_end_i - t_start_i``::

        L = sum_{i,j} w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 delta_i

    computed, for samples sorted along the ray, as ``2 sum_i w_i (m_i W_<i - M_<i) + 1/3 sum_i
    w_i^2 delta_i`` with the exclusive prefix sums ``W_<i = sum_{j<i} w_j`` and
    ``M_<i = sum_{j<i} w_j m_j``. The forward kernel also keeps the per-ray totals ``W``,
    ``M`` (O(n_rays) state), so the backward is a single sweep per ray. The form subtracts
    terms of size ~``m W``, so the kernels sum in float64 for float32 inputs too (results are
    rounded once, to within a few float32 ulps, even far from the origin).

    Value checks (``t_ends >= t_starts``; midpoints sorted along each ray, no NaN: one Warp
    pass) run before the kernel, as everywhere in nerfkern.

    Differentiable in ``weights`` and in ``t_starts``/``t_ends`` (``dL/dm_k = 2 w_k (W_<k -
    W_>k)``, ``dL/ddelta_k = w_k^2 / 3``; where two midpoints are equal ``|m_i - m_j|`` has a
    kink and this is a one-sided derivative). The t gradients are computed only when
    ``t_starts`` or ``t_ends`` requires grad (usually the samples are detached, as in NeRF).

    Args:
        weights: float32/float64 rendering weights, batched ``[..., n_samples]`` or packed
            ``[n_samples]``.
        t_starts, t_ends: interval bounds, same shape, ``t_ends >= t_starts``, sorted along
            each ray (non-decreasing midpoints; samples from nerfkern's samplers are).
        packed_info: int64 ``[n_rays, 2]`` (start, count), for packed inputs.
        ray_indices: sorted int64 ``[n_samples]``, for packed inputs (with ``n_rays``).
        n_rays: number of rays, with ``ray_indices``.

    Returns:
        The loss per ray: ``[...]`` (the leading dims; ``[n_rays]`` for ``[n_rays, n_samples]``)
        or ``[n_rays]`` when packed. Average it yourself (e.g. ``.mean()``).

    Example:
        >>> t = torch.tensor([[0.0, 1.0, 2.0, 3.0]])
        >>> distortion_loss(torch.tensor([[0.5, 0.0, 0.5]]), t[:, :-1], t[:, 1:])  # 2 * .25 * 2 + (.25 + .25) / 3
        tensor([1.1667])
    """
    C.check_floats(weights=weights, t_starts=t_starts, t_ends=t_ends)
    C.check_same_shape("weights", weights, t_starts=t_starts, t_ends=t_ends)
    checks = C.ValueChecks()
    layout = resolve_layout("weights", weights, packed_info, ray_indices, n_rays, checks=checks)
    checks.ordered("t_ends must be >= t_starts for every sample", t_starts, t_ends)
    check_sorted(checks, "the midpoints (t_starts + t_ends) / 2", t_starts,
                 None if layout.stride > 0 else layout.packed_info, plus=t_ends)
    checks.run()
    loss, _ = _distortion(weights.contiguous().reshape(-1), t_starts.contiguous().reshape(-1),
                              t_ends.contiguous().reshape(-1), layout.packed_info, layout.stride, layout.covers_all)
    return loss.reshape(layout.batch_shape) if layout.batched else loss
