"""nerfacc 0.5.3's ``pdf`` ops and the proposal-network (interlevel) loss, as torch custom ops
over Warp kernels (one thread per ray).

* :func:`importance_sampling`: nerfacc's inverse-transform sampling of a CDF given at
  interval edges, returning new :class:`~nerfkern.RayIntervals` and
  :class:`~nerfkern.RaySamples`, batched or packed (per-ray sample counts);
* :func:`searchsorted_segments`: nerfacc's clamped ``(ids_left, ids_right)`` search on
  ``RayIntervals``/``RaySamples`` (:func:`nerfkern.searchsorted` dispatches to it when given
  those types, and keeps its tensor semantics otherwise);
* :func:`pdf_loss`: Mip-NeRF 360's outer-measure loss (nerfacc's ``_pdf_loss``), fused, with a
  hand-written backward; :func:`interlevel_loss`: nerfstudio's form on top of it.

Value checks (on by default, :func:`nerfkern.set_value_checks`): sorted edges/CDFs along each
ray and packed layouts, one transfer per call, before any kernel runs. With checks off,
malformed input gives meaningless numbers but never an out-of-bounds access.
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple, Union

import torch
from torch import Tensor

from nerfkern import _checks as C
from nerfkern._launch import arr, empty_output, launch, per_sample_like, scalar
from nerfkern._op import KernelOp
from nerfkern._pdf_layout import draw_jitter, packed_fields, packed_outputs
from nerfkern.data_specs import RayIntervals, RaySamples
from nerfkern.kernels import pdf as K
from nerfkern.pack import Layout, check_sorted, resolve_layout

__all__ = ["importance_sampling", "searchsorted_segments", "pdf_loss", "interlevel_loss"]

_Spec = Union[RayIntervals, RaySamples]


def spec_layout(name: str, spec, checks: C.ValueChecks, n_rays: Optional[int] = None,
                types=(RayIntervals, RaySamples)) -> Layout:
    """The layout of a ``RayIntervals``/``RaySamples``: batched when ``vals`` has >= 2 dims
    and neither ``packed_info`` nor ``ray_indices``; packed otherwise (``packed_info``
    preferred, as nerfacc does)."""
    if not isinstance(spec, types):
        raise TypeError(f"{name} must be a {' or '.join(t.__name__ for t in types)}, got {type(spec).__name__}")
    vals = spec.vals
    C.check_floats(**{f"{name}.vals": vals})
    packed_info = spec.packed_info
    ray_indices = None if packed_info is not None else spec.ray_indices
    if packed_info is None and ray_indices is None:
        if vals.dim() < 2:
            raise ValueError(f"{name}.vals is 1-D (packed) but {name} has neither packed_info nor ray_indices")
        return resolve_layout(f"{name}.vals", vals, checks=checks)
    return resolve_layout(f"{name}.vals", vals, packed_info, ray_indices, n_rays if ray_indices is not None else None,
                          checks=checks)


def _layout_info(layout: Layout) -> Tuple[Tensor, int]:
    return layout.packed_info, layout.stride


# -------------------------------------------------------------------- importance_sampling


def _importance_sampling_forward(vals: Tensor, cdfs: Tensor, packed_info: Tensor, stride: int, samples_info: Tensor,
                                 samples_stride: int, edges_info: Tensor, edges_stride: int, n_samples: int,
                                 n_edges: int, bias: Tensor, stratified: bool, n_rays: int) -> Tuple[Tensor, Tensor]:
    samples = empty_output((n_samples,), vals.dtype, vals.device)
    edges = empty_output((n_edges,), vals.dtype, vals.device)
    launch(K.importance_sampling_kernel, n_rays,
           [arr(packed_info), stride, arr(vals), arr(cdfs), arr(samples_info), samples_stride, arr(edges_info),
            edges_stride, arr(bias), int(stratified), arr(samples), arr(edges)],
           vals.device, vals.shape[0] + n_edges)
    return samples, edges


_importance_sampling = KernelOp("importance_sampling", _importance_sampling_forward, outputs=("samples", "edges"))


def importance_sampling(intervals: RayIntervals, cdfs: Tensor, n_intervals_per_ray: Union[Tensor, int],
                        stratified: bool = False, *, generator: Optional[torch.Generator] = None
                        ) -> Tuple[RayIntervals, RaySamples]:
    """nerfacc's inverse-transform sampling of the CDF ``cdfs`` given at the edges ``intervals.vals``.

    Per ray, with edges ``t_0 <= ... <= t_{m-1}``, CDF values ``c_0 <= ... <= c_{m-1}`` at
    them (not necessarily from 0 to 1) and ``n`` new intervals: the samples are
    ``s_k = F^{-1}(u_k)``, ``u_k = c_0 + (k + b) (c_{m-1} - c_0) / n``, ``k < n``, with
    ``F`` linear between edges (in a flat stretch, ``c_p1 - c_p0 < 1e-10``, the stretch's
    midpoint) and ``b = 0.5``, or with ``stratified`` one jitter ``b ~ U[0, 1)`` per ray
    (``torch.rand(n_rays, generator=generator)``). The new intervals' edges are the midpoints
    of consecutive samples plus the two outer edges ``max(s_0 - (s_1 - s_0) / 2, t_0)`` and
    ``min(s_{n-1} + (s_{n-1} - s_{n-2}) / 2, t_{m-1})`` (for ``n == 1``: ``(t_0, t_{m-1})``).
    Samples are sorted and lie in ``[t_0, t_{m-1}]``. ``intervals.is_left``/``is_right`` are
    ignored: the edges are taken as one continuous partition, as in nerfacc.

    Args:
        intervals: ``RayIntervals``: batched ``vals [..., m]`` or packed ``vals [n_edges]``
            with ``packed_info`` (or sorted ``ray_indices``); float32/float64, sorted per ray.
        cdfs: like ``intervals.vals``, sorted per ray.
        n_intervals_per_ray: an int ``>= 1`` (batched outputs), or an int64/int32 tensor
            ``[n_rays]`` of counts ``>= 0`` (packed outputs).
        stratified: one random jitter per ray.
        generator: ``torch.Generator`` for the jitter (nerfkern extension).

    Returns:
        ``(intervals, samples)``. For an int ``n``: ``RayIntervals(vals [..., n + 1])`` and
        ``RaySamples(vals [..., n])`` (``[n_rays, .]`` for packed input). For a tensor: packed
        outputs: samples with ``packed_info``, ``ray_indices``; intervals with ``packed_info``,
        ``ray_indices``, ``is_left``, ``is_right`` (``count + 1`` edges per ray with samples).
        Not differentiable.

    Example:
        >>> iv = RayIntervals(vals=torch.tensor([0.0, 1.0, 0.0, 1.0, 2.0]), packed_info=torch.tensor([[0, 2], [2, 3]]))
        >>> out_iv, out_s = importance_sampling(iv, torch.tensor([0.0, 0.5, 0.0, 0.5, 1.0]), 2)
        >>> out_iv.vals, out_s.vals
        (tensor([[0.0000, 0.5000, 1.0000],
                [0.0000, 1.0000, 2.0000]]), tensor([[0.2500, 0.7500],
                [0.5000, 1.5000]]))
    """
    checks = C.ValueChecks()
    layout = spec_layout("intervals", intervals, checks, types=(RayIntervals,))
    vals = intervals.vals
    C.check_floats(**{"intervals.vals": vals, "cdfs": cdfs})
    C.check_same_shape("intervals.vals", vals, cdfs=cdfs)
    C.check_bool("stratified", stratified)
    C.check_generator("generator", generator, vals.device if stratified else None)
    packed = isinstance(n_intervals_per_ray, Tensor)
    if packed:
        counts = n_intervals_per_ray
        C.check_tensor("n_intervals_per_ray", counts, dim=1)
        if counts.dtype not in (torch.int64, torch.int32):
            raise TypeError(f"n_intervals_per_ray must be an int or an int64/int32 tensor, got dtype {counts.dtype}")
        if counts.shape[0] != layout.n_rays:
            raise ValueError(f"n_intervals_per_ray has {counts.shape[0]} entries but intervals has {layout.n_rays} rays")
        C.check_device("n_intervals_per_ray", counts, vals.device, "intervals.vals")
        checks.range("n_intervals_per_ray must be >= 0", counts)
        s_info, e_info, totals = packed_outputs(counts)
        sizes: list = []
        checks.fetch(totals[0], sizes.append)  # the output sizes: read with the checks, in one transfer
        checks.fetch(totals[1], sizes.append)
    else:
        n = C.check_int("n_intervals_per_ray", n_intervals_per_ray, ge=1)
    info = None if layout.stride > 0 else layout.packed_info
    check_sorted(checks, "intervals.vals", vals, info)
    check_sorted(checks, "cdfs", cdfs, info)
    checks.run()
    bias = draw_jitter(layout.n_rays, stratified, generator, vals.dtype, vals.device)
    flat_vals = vals.detach().contiguous().reshape(-1)
    flat_cdfs = cdfs.detach().contiguous().reshape(-1)
    if packed:
        n_s, n_e = (int(sizes[0]), int(sizes[1])) if sizes else totals.tolist()
        samples, edges = _importance_sampling(flat_vals, flat_cdfs, layout.packed_info, layout.stride, s_info, 0,
                                              e_info, 0, n_s, n_e, bias, stratified, layout.n_rays)
        ray_s = packed_fields(s_info, n_s, edges=False)
        ray_e, is_left, is_right = packed_fields(e_info, n_e, edges=True)
        return (RayIntervals(vals=edges, packed_info=e_info, ray_indices=ray_e, is_left=is_left, is_right=is_right),
                RaySamples(vals=samples, packed_info=s_info, ray_indices=ray_s))
    lead = tuple(layout.batch_shape) if layout.batched else (layout.n_rays,)
    empty = layout.packed_info[:0]
    samples, edges = _importance_sampling(flat_vals, flat_cdfs, layout.packed_info, layout.stride, empty, n, empty,
                                          n + 1, layout.n_rays * n, layout.n_rays * (n + 1), bias, stratified,
                                          layout.n_rays)
    return RayIntervals(vals=edges.reshape(*lead, n + 1)), RaySamples(vals=samples.reshape(*lead, n))


# ------------------------------------------------------------------ searchsorted_segments


def _segment_searchsorted_forward(key: Tensor, key_info: Tensor, key_stride: int, query: Tensor, query_info: Tensor,
                                  query_stride: int, relative: bool, covers_all: bool, n_rays: int
                                  ) -> Tuple[Tensor, Tensor]:
    like = query.new_empty(query.shape, dtype=torch.int64)
    left, right = per_sample_like(like, covers_all), per_sample_like(like, covers_all)
    launch(K.segment_searchsorted_kernel, n_rays,
           [arr(key_info), key_stride, arr(key), arr(query_info), query_stride, arr(query), int(relative), arr(left),
            arr(right)], query.device, query.shape[0] * 4)
    return left, right


_segment_searchsorted = KernelOp("segment_searchsorted", _segment_searchsorted_forward,
                                 outputs=("ids_left", "ids_right"))


def searchsorted_segments(sorted_sequence: _Spec, values: _Spec) -> Tuple[Tensor, Tensor]:
    """nerfacc's ``searchsorted``: per ray, ``(ids_left, ids_right)`` with
    ``sorted_sequence.vals[ids_left] <= values.vals < sorted_sequence.vals[ids_right]``, the
    indices clamped to the ray's edges (as if ``values`` were clipped to its range).

    With the ray's key edges ``[kb, ke)``, ``last = ke - 1`` and ``p`` the first index in
    ``[kb, last)`` whose value is ``> v`` (``last`` if none): ``ids_left = clamp(p - 1, kb,
    last)``, ``ids_right = clamp(p, kb, last)`` (both ``kb`` for a ray without edges).
    Indices are relative to the ray (in ``[0, count)``) for batched ``values``, global
    positions in ``sorted_sequence.vals`` for packed ``values`` (nerfacc's convention), so
    ``sorted_sequence.vals.gather(-1, ids)`` reads the edges in both cases.

    Args:
        sorted_sequence: ``RayIntervals``/``RaySamples``, batched ``[..., m]`` or packed, its
            ``vals`` sorted per ray.
        values: ``RayIntervals``/``RaySamples`` with the same rays (batched, or packed with
            ``packed_info`` or sorted ``ray_indices``), same dtype and device.

    Returns:
        ``(ids_left, ids_right)``, int64, shaped like ``values.vals``. Not differentiable.

    Example:
        >>> key = RayIntervals(vals=torch.tensor([0.0, 1.0, 0.0, 1.0, 2.0]), packed_info=torch.tensor([[0, 2], [2, 3]]))
        >>> q = RayIntervals(vals=torch.tensor([0.5, 1.5, 2.5]), packed_info=torch.tensor([[0, 1], [1, 2]]))
        >>> searchsorted_segments(key, q)
        (tensor([0, 3, 3]), tensor([1, 4, 4]))
    """
    checks = C.ValueChecks()
    key = spec_layout("sorted_sequence", sorted_sequence, checks)
    q = spec_layout("values", values, checks, n_rays=key.n_rays)
    C.check_floats(**{"sorted_sequence.vals": sorted_sequence.vals, "values.vals": values.vals})
    if q.n_rays != key.n_rays:
        raise ValueError(f"values has {q.n_rays} rays but sorted_sequence has {key.n_rays}")
    check_sorted(checks, "sorted_sequence.vals", sorted_sequence.vals, None if key.stride > 0 else key.packed_info)
    checks.run()
    left, right = _segment_searchsorted(sorted_sequence.vals.detach().contiguous().reshape(-1), key.packed_info,
                                        key.stride, values.vals.detach().contiguous().reshape(-1), q.packed_info,
                                        q.stride, q.batched, q.covers_all, key.n_rays)
    return left.reshape(values.vals.shape), right.reshape(values.vals.shape)


# --------------------------------------------------------------------------------- pdf_loss


def _pdf_loss_forward(t_starts: Tensor, t_ends: Tensor, weights: Tensor, packed_info: Tensor, stride: int,
                      key: Tensor, key_cdfs: Tensor, key_info: Tensor, key_stride: int, eps: float, nerfstudio: bool,
                      covers_all: bool, n_rays: int) -> Tensor:
    loss = per_sample_like(weights, covers_all)
    launch(K.pdf_loss_fwd_kernel, n_rays,
           [arr(packed_info), stride, arr(t_starts), arr(t_ends), arr(weights), arr(key_info), key_stride, arr(key),
            arr(key_cdfs), scalar(eps, weights.dtype), int(nerfstudio), arr(loss)],
           weights.device, weights.shape[0] * 4)
    return loss


def _pdf_loss_backward(saved, grads, needs) -> dict:
    weights, key_cdfs = saved.weights, saved.key_cdfs
    grad_w = per_sample_like(weights, saved.covers_all) if needs.weights else weights.new_empty((0,))
    grad_c = torch.zeros_like(key_cdfs) if needs.key_cdfs else key_cdfs.new_empty((0,))
    launch(K.pdf_loss_bwd_kernel, saved.n_rays,
           [arr(saved.packed_info), saved.stride, arr(saved.t_starts), arr(saved.t_ends), arr(weights),
            arr(saved.key_info), saved.key_stride, arr(saved.key), arr(key_cdfs), scalar(saved.eps, weights.dtype),
            int(saved.nerfstudio), arr(grads.loss), int(needs.weights), int(needs.key_cdfs), arr(grad_w), arr(grad_c)],
           weights.device, weights.shape[0] * 4)
    return {"weights": grad_w if needs.weights else None, "key_cdfs": grad_c if needs.key_cdfs else None}


_pdf_loss = KernelOp("pdf_loss", _pdf_loss_forward, outputs=("loss",), backward=_pdf_loss_backward,
                     differentiable=("weights", "key_cdfs"),
                     save=("t_starts", "t_ends", "weights", "packed_info", "key", "key_cdfs", "key_info"))


def _pdf_loss_checked(t_starts, t_ends, weights, key_vals, key_cdfs, packed_info, key_packed_info, eps,
                      nerfstudio: bool) -> Tensor:
    C.check_floats(t_starts=t_starts, t_ends=t_ends, weights=weights, key_vals=key_vals, key_cdfs=key_cdfs)
    C.check_same_shape("weights", weights, t_starts=t_starts, t_ends=t_ends)
    C.check_same_shape("key_vals", key_vals, key_cdfs=key_cdfs)
    eps = C.check_real("eps", eps, ge=0.0, finite=True)
    checks = C.ValueChecks()
    q = resolve_layout("weights", weights, packed_info, checks=checks)
    k = resolve_layout("key_vals", key_vals, key_packed_info, checks=checks)
    if q.n_rays != k.n_rays:
        raise ValueError(f"key_vals has {k.n_rays} rays but weights has {q.n_rays}")
    if q.batched and k.batched and q.batch_shape != k.batch_shape:
        raise ValueError(f"key_vals must have the leading dims of weights {list(q.batch_shape)}, "
                         f"got shape {C.shape_str(key_vals)}")
    check_sorted(checks, "key_vals", key_vals, None if k.stride > 0 else k.packed_info)
    checks.run()
    flat = [x.contiguous().reshape(-1) for x in (t_starts.detach(), t_ends.detach(), weights)]
    loss = _pdf_loss(*flat, q.packed_info, q.stride, key_vals.detach().contiguous().reshape(-1),
                     key_cdfs.contiguous().reshape(-1), k.packed_info, k.stride, eps, nerfstudio, q.covers_all,
                     q.n_rays)
    return loss.reshape(weights.shape)


def pdf_loss(t_starts: Tensor, t_ends: Tensor, weights: Tensor, key_vals: Tensor, key_cdfs: Tensor,
             packed_info: Optional[Tensor] = None, key_packed_info: Optional[Tensor] = None,
             eps: float = 1e-7) -> Tensor:
    """Mip-NeRF 360's proposal loss: how far the weights ``w`` of the query intervals
    ``[t_starts, t_ends]`` exceed the outer measure of a key (proposal) distribution given
    by its CDF ``key_cdfs`` at its edges ``key_vals`` (nerfacc's ``_pdf_loss``)::

        loss_i = max(w_i - (C[hi_i] - C[lo_i]), 0)^2 / (w_i + eps)

    with ``lo_i``/``hi_i`` nerfacc's clamped search (see :func:`searchsorted_segments`) of
    ``t_starts_i`` (``ids_left``) and ``t_ends_i`` (``ids_right``) in the ray's key edges, so
    ``C[hi] - C[lo]`` is the key mass of every key interval that overlaps the query interval.
    Search and loss run in one kernel; the backward is hand-written (one thread per ray adds
    ``dL/dC`` into its own key edges, so it is deterministic)::

        d = max(w - w_outer, 0):  dL/dw = 2 d / (w + eps) - d^2 / (w + eps)^2,
        dL/dC[hi] = -2 d / (w + eps) = -dL/dC[lo]

    Args:
        t_starts, t_ends, weights: the query intervals and their weights: batched ``[..., S]``
            or packed ``[n_intervals]`` with ``packed_info``.
        key_vals: the key's edges, batched ``[..., M]`` (same leading dims) or packed
            ``[n_edges]`` with ``key_packed_info``; sorted per ray.
        key_cdfs: the key CDF at the edges, like ``key_vals``.
        eps: ``>= 0``.

    Returns:
        The loss per query interval, shaped like ``weights``. Differentiable in ``weights``
        and ``key_cdfs`` (the positions are constants, as in nerfacc).

    Example:
        >>> key = torch.tensor([[0.0, 0.5, 1.0]])  # key mass 0.1 on [0, 0.5], 0.9 on [0.5, 1]
        >>> pdf_loss(torch.tensor([[0.0, 0.25]]), torch.tensor([[0.25, 0.5]]), torch.tensor([[0.8, 0.2]]), key,
        ...          torch.tensor([[0.0, 0.1, 1.0]]))  # (0.8 - 0.1)^2 / 0.8; 0.2 <= 0.1 + 0.9
        tensor([[0.6125, 0.0000]])
    """
    return _pdf_loss_checked(t_starts, t_ends, weights, key_vals, key_cdfs, packed_info, key_packed_info, eps, False)


def _weights_2d(name: str, w: Tensor, sdist: Tensor) -> Tensor:
    C.check_floats(**{name: w})
    if w.dim() == sdist.dim() + 1 and w.shape[-1] == 1:
        w = w[..., 0]
    want = [*sdist.shape[:-1], sdist.shape[-1] - 1]
    if list(w.shape) != want:
        raise ValueError(f"{name} must have shape {want} (or {want + [1]}) for edges of shape {C.shape_str(sdist)}, "
                         f"got {C.shape_str(w)}")
    return w


def interlevel_loss(weights_list: Sequence[Tensor], sdist_list: Sequence[Tensor]) -> Tensor:
    """nerfstudio's ``interlevel_loss``: the proposal loss of every proposal level against the
    last (fine) level, ``sum_l mean(loss_l)``, on the fused :func:`pdf_loss` kernel.

    The fine level's edges ``c = sdist_list[-1]`` and weights ``w = weights_list[-1]`` are
    detached; each proposal level ``l`` is a key with CDF ``[0, cumsum(weights_l)]`` at its
    edges ``sdist_list[l]``, and the loss is nerfstudio's ``lossfun_outer(c, w, sdist_l,
    weights_l)`` (its ``outer`` search differs from :func:`pdf_loss`'s only where a fine
    interval ends before the key's first edge: there ``hi = 1``) with ``eps = 1e-7``.

    Args:
        weights_list: per level, weights ``[..., S_l]`` (or nerfstudio's ``[..., S_l, 1]``).
        sdist_list: per level, the edges ``[..., S_l + 1]`` (nerfstudio's
            ``ray_samples_to_sdist``: spacing starts plus the last end), sorted per ray.

    Returns:
        A 0-d tensor, differentiable in the proposal weights.

    Example:
        >>> prop, fine = torch.tensor([[0.0, 0.5, 1.0]]), torch.tensor([[0.0, 0.25, 0.5]])
        >>> interlevel_loss([torch.tensor([[0.1, 0.9]]), torch.tensor([[0.8, 0.2]])], [prop, fine])
        tensor(0.3062)
    """
    if not isinstance(weights_list, (list, tuple)) or not isinstance(sdist_list, (list, tuple)):
        raise TypeError("weights_list and sdist_list must be lists of tensors")
    if len(weights_list) != len(sdist_list) or len(weights_list) < 1:
        raise ValueError(f"weights_list and sdist_list need the same length >= 1, got {len(weights_list)} "
                         f"and {len(sdist_list)}")
    for i, s in enumerate(sdist_list):
        C.check_floats(**{f"sdist_list[{i}]": s})
        if s.dim() < 1 or s.shape[-1] < 2:
            raise ValueError(f"sdist_list[{i}] must be [..., S + 1] with S >= 1, got {C.shape_str(s)}")
    c = sdist_list[-1].detach()
    w = _weights_2d(f"weights_list[{len(weights_list) - 1}]", weights_list[-1], c).detach()
    loss = torch.zeros((), dtype=c.dtype, device=c.device)
    for i, (sdist, weights) in enumerate(zip(sdist_list[:-1], weights_list[:-1])):
        wp_ = _weights_2d(f"weights_list[{i}]", weights, sdist)
        cdf = torch.cat([torch.zeros_like(wp_[..., :1]), torch.cumsum(wp_, -1)], -1)
        loss = loss + _pdf_loss_checked(c[..., :-1], c[..., 1:], w, sdist, cdf, None, None, 1e-7, True).mean()
    return loss
