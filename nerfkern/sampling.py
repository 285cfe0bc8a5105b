"""Importance sampling along rays: ``searchsorted``, ``sample_pdf``, the article's
``sample_pdf_inverse_cdf`` and an O(Na + Nb) ``merge_sorted``, as torch custom ops over Warp
kernels (one thread per ray).

Layouts: batched tensors ``[..., n]`` hold one ray per row (leading dims are kept);
``searchsorted`` also takes packed ``[n]`` buffers described by ``packed_info`` int64
``[n_rays, 2]`` rows of (start, count), as in the rest of nerfkern.

Value checks (on by default, see :func:`nerfkern.set_value_checks`): "sorted along each ray"
is one Warp pass writing a flag per ray (:func:`nerfkern.pack.check_sorted`), run before
the op's kernel. With checks off, unsorted or NaN input gives meaningless numbers but never
an out-of-bounds access.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from nerfkern import _checks as C
from nerfkern._launch import arr, empty_output, launch, per_sample_like, scalar
from nerfkern._op import KernelOp
from nerfkern._strata import draw_u
from nerfkern.kernels import sampling as K
from nerfkern.pack import check_sorted, resolve_layout

__all__ = ["searchsorted", "sample_pdf", "sample_pdf_inverse_cdf", "merge_sorted"]


# ------------------------------------------------------------------------ searchsorted


def _searchsorted_forward(sorted_sequence: Tensor, packed_info: Tensor, stride: int, values: Tensor,
                          values_packed_info: Tensor, values_stride: int, covers_all: bool, n_rays: int,
                          right: bool) -> Tensor:
    # values outside every packed segment (possible only when not covers_all) get 0
    out = per_sample_like(values.new_empty(values.shape, dtype=torch.int64), covers_all)
    launch(K.searchsorted_kernel, n_rays,
           [arr(packed_info), stride, arr(sorted_sequence), arr(values_packed_info), values_stride, arr(values),
            int(right), arr(out)], values.device, values.shape[0] * 8)
    return out


_searchsorted = KernelOp("searchsorted", _searchsorted_forward, outputs=("indices",))


def searchsorted(sorted_sequence: Tensor, values: Tensor, side: str = "left", packed_info: Optional[Tensor] = None,
                 values_packed_info: Optional[Tensor] = None) -> Tensor:
    """Per-ray binary search: where each value would be inserted to keep its ray's sequence sorted.

    ``side="left"``: the first index ``i`` with ``sequence[i] >= v``; ``side="right"``: the
    first with ``sequence[i] > v`` (``count`` if none), with ``torch.searchsorted``'s exact
    comparisons, so values below / above the range, ties, repeats, ``inf`` and NaN values all
    match torch.

    Layouts (each side independently):

    * batched: ``sorted_sequence [..., M]`` and ``values [..., K]`` with the same leading dims
      (equal, element for element, to ``torch.searchsorted(sorted_sequence, values, side=side)``);
      a 1-D ``sorted_sequence [M]`` is searched for ``values`` of any shape, as in torch;
    * packed: ``sorted_sequence [n_seq]`` with ``packed_info`` int64 ``[n_rays, 2]``, and/or
      ``values [n_values]`` with ``values_packed_info`` int64 ``[n_rays, 2]``; the other side
      may be batched with ``n_rays`` rows.

    Indices are **ray-relative** (in ``[0, count_r]``, exactly the batched semantics for the
    same rays): add ``packed_info[r, 0]`` for a global position. Values outside every segment
    of ``values_packed_info`` get 0.

    One thread per ray runs a (branch-free) binary search per value: O(K log M) per ray.

    Args:
        sorted_sequence: float32/float64, sorted (non-decreasing, NaN-free) along each ray.
        values: the same dtype and device.
        side: ``"left"`` or ``"right"``.
        packed_info: layout of a packed ``sorted_sequence``.
        values_packed_info: layout of packed ``values``.

    Returns:
        int64 indices shaped like ``values``. Not differentiable.

    Given :class:`~nerfkern.RayIntervals` / :class:`~nerfkern.RaySamples` instead of tensors
    (``searchsorted(sorted_sequence, values)``), this is nerfacc's search and returns
    nerfacc's clamped ``(ids_left, ids_right)``: see :func:`nerfkern.searchsorted_segments`.

    Example:
        >>> seq = torch.tensor([[1.0, 2.0, 2.0, 3.0], [0.0, 0.5, 1.0, 1.5]])
        >>> v = torch.tensor([[2.0, 0.0, 4.0], [0.5, 0.7, 2.0]])
        >>> searchsorted(seq, v), searchsorted(seq, v, side="right")
        (tensor([[1, 0, 4],
                [1, 2, 4]]), tensor([[3, 0, 4],
                [2, 2, 4]]))
        >>> searchsorted(torch.tensor([1.0, 2.0, 0.0, 5.0, 6.0]), torch.tensor([1.5, 5.5, 9.0]),
        ...              packed_info=torch.tensor([[0, 2], [2, 3]]), values_packed_info=torch.tensor([[0, 1], [1, 2]]))
        tensor([1, 2, 3])
    """
    from nerfkern.data_specs import RayIntervals, RaySamples

    if isinstance(sorted_sequence, (RayIntervals, RaySamples)):
        if side != "left" or packed_info is not None or values_packed_info is not None:
            raise ValueError("searchsorted on RayIntervals/RaySamples (nerfacc's form) takes no side or packed_info")
        from nerfkern.pdf import searchsorted_segments

        return searchsorted_segments(sorted_sequence, values)
    C.check_floats(sorted_sequence=sorted_sequence, values=values)
    C.check_choice("side", side, ("left", "right"))
    if packed_info is None and sorted_sequence.dim() < 1:
        raise ValueError("sorted_sequence must have at least 1 dim [..., M]")
    checks = C.ValueChecks()
    seq = resolve_layout("sorted_sequence", sorted_sequence, packed_info, checks=checks)
    if values_packed_info is not None:
        val = resolve_layout("values", values, values_packed_info, checks=checks)
        if val.n_rays != seq.n_rays:
            raise ValueError(f"values_packed_info has {val.n_rays} rays but the sequence has {seq.n_rays}")
        flat_values = values.contiguous()
    else:
        if packed_info is None and sorted_sequence.dim() == 1:
            rows = values.reshape(1, -1)  # torch's rule: one sequence for every value
        else:
            lead = tuple(seq.batch_shape) if seq.batched else (seq.n_rays,)
            if values.dim() < 1 or tuple(values.shape[:-1]) != lead:
                want = ", ".join(str(d) for d in lead)
                raise ValueError(f"values must have shape [{want}, K] for some K (one row per ray of sorted_sequence), "
                                 f"got {C.shape_str(values)}")
            rows = values.reshape(seq.n_rays, values.shape[-1])
        val = resolve_layout("values", rows, batched_dims=2, checks=checks)
        flat_values = rows.contiguous().reshape(-1)
    check_sorted(checks, "sorted_sequence", sorted_sequence, None if seq.batched else seq.packed_info)
    checks.run()
    flat_seq = sorted_sequence.detach().contiguous().reshape(-1)
    out = _searchsorted(flat_seq, seq.packed_info, seq.stride, flat_values.detach().reshape(-1), val.packed_info,
                        val.stride, val.covers_all, seq.n_rays, side == "right")
    return out.reshape(values.shape)


# -------------------------------------------------------------------------- sample_pdf


def _sample_pdf_forward(bins: Tensor, weights: Tensor, u: Tensor, padding: float) -> Tensor:
    n_rays = weights.shape[0]
    out = empty_output((n_rays, u.shape[1]), bins.dtype, bins.device)
    launch(K.sample_pdf_kernel, n_rays, [arr(bins), arr(weights), arr(u), scalar(padding, bins.dtype), arr(out)],
           bins.device, n_rays * (weights.shape[1] + u.shape[1]))
    return out


_sample_pdf = KernelOp("sample_pdf", _sample_pdf_forward, outputs=("samples",))


def sample_pdf(bins: Tensor, weights: Tensor, n_samples: int, *, stratified: bool = False, u: Optional[Tensor] = None,
               generator: Optional[torch.Generator] = None, padding: float = 0.0) -> Tensor:
    """Inverse-transform sampling of the piecewise-constant PDF ``weights`` over bin edges ``bins``.

    Per ray, with ``w_i = max(weights_i + padding, 0)`` (if these sum to 0, the bin widths
    ``bins_{i+1} - bins_i``: such a ray samples uniformly over ``[bins_0, bins_S]``), the CDF
    is piecewise linear, rising by ``w_i / sum(w)`` across bin ``i``, and each sample is
    ``t = F^{-1}(u)``. Exactly, with ``P_i = sum_{j<i} w_j``, ``W = P_S`` and ``x = u W``::

        i = min(last i with P_i <= x, last bin with w_i > 0)
        t = clamp(bins_i + clamp((x - P_i) / w_i, 0, 1) (bins_{i+1} - bins_i), bins_i, bins_{i+1})

    so samples lie in ``[bins_0, bins_S]``, in bins of positive weight, and are sorted
    along the ray because ``u`` is. ``u`` (sorted, in ``[0, 1]``):

    * given: used as is, ``[..., n_samples]`` (one row per ray) or ``[n_samples]`` (shared);
    * ``stratified=False``: the centred strata ``u_k = (k + 0.5) / n_samples``;
    * ``stratified=True``: one jitter per stratum, ``u_k = (k + r_k) / n_samples`` with
      ``r = torch.rand(..., n_samples, generator=generator)``: reproducible from the
      generator's state (the reference twin draws the very same ``u``).

    The kernel builds each ray's CDF and inverts it for the sorted ``u`` in one merge-like
    sweep: O(S + n_samples) per ray, no binary search.

    Args:
        bins: float32/float64 ``[..., S + 1]``, sorted along the last dim.
        weights: ``[..., S]``, ``>= 0``, same leading dims, dtype and device.
        n_samples: samples per ray, ``>= 1`` (must equal ``u.shape[-1]`` when ``u`` is given).
        stratified: jitter within strata (ignored when ``u`` is given).
        u: optional sorted ``u`` in ``[0, 1]``.
        generator: ``torch.Generator`` for the stratified jitter.
        padding: ``>= 0``, added to every weight first (nerfstudio uses 0.01; the original
            NeRF code 1e-5).

    Returns:
        ``[..., n_samples]`` samples, sorted along the last dim. **Detached**: no gradient
        flows to ``bins`` or ``weights`` (as in NeRF, the samples are treated as constants).

    Example:
        >>> bins = torch.tensor([[0.0, 1.0, 2.0, 3.0]])
        >>> sample_pdf(bins, torch.tensor([[1.0, 0.0, 3.0]]), 4)
        tensor([[0.5000, 2.1667, 2.5000, 2.8333]])
        >>> sample_pdf(bins, torch.zeros(1, 3), 3)  # all-zero weights: uniform
        tensor([[0.5000, 1.5000, 2.5000]])
    """
    return _sample_pdf_checked(bins, weights, n_samples, stratified, u, generator, padding, C.ValueChecks(), True)


def _sample_pdf_checked(bins, weights, n_samples, stratified, u, generator, padding, checks: C.ValueChecks,
                        check_bins: bool) -> Tensor:
    """:func:`sample_pdf` adding its value checks to ``checks`` (``check_bins=False``: the caller
    knows the bins are sorted)."""
    dtype, device = C.check_floats(bins=bins, weights=weights, u=u)
    if weights.dim() < 1 or weights.shape[-1] < 1:
        raise ValueError(f"weights must be [..., S] with S >= 1 bins, got shape {C.shape_str(weights)}")
    want = [*weights.shape[:-1], weights.shape[-1] + 1]
    if list(bins.shape) != want:
        raise ValueError(f"bins must have shape [..., S + 1] = {want} for weights of shape {C.shape_str(weights)}, "
                         f"got {C.shape_str(bins)}")
    C.check_int("n_samples", n_samples, ge=1)
    C.check_bool("stratified", stratified)
    padding = C.check_real("padding", padding, ge=0.0)
    C.check_generator("generator", generator, device if stratified and u is None else None)
    batch = tuple(weights.shape[:-1])
    n_rays = weights.numel() // weights.shape[-1]
    if u is not None:
        if u.dim() < 1 or u.shape[-1] != n_samples:
            raise ValueError(f"u must have n_samples={n_samples} entries in its last dim, got shape {C.shape_str(u)}")
        if u.dim() > 1 and tuple(u.shape[:-1]) != batch:
            raise ValueError(f"u must have shape {list(batch) + [n_samples]} or [{n_samples}], got {C.shape_str(u)}")
    if check_bins:
        check_sorted(checks, "bins", bins)
    checks.range("weights must be >= 0 (and not NaN)", weights)
    if u is not None:
        check_sorted(checks, "u", u)
        checks.range("u must lie in [0, 1]", u, 0.0, 1.0)
    checks.run()
    if u is None:
        u = draw_u(batch, n_samples, stratified, generator, dtype, device)
    u_rows = u.detach().contiguous().reshape(-1, n_samples)
    if u_rows.shape[0] != n_rays:  # one shared row
        u_rows = u_rows[:1]
    n_bins = weights.shape[-1]
    out = _sample_pdf(bins.detach().contiguous().reshape(n_rays, n_bins + 1),
                      weights.detach().contiguous().reshape(n_rays, n_bins), u_rows, padding)
    return out.reshape(*batch, n_samples)


def sample_pdf_inverse_cdf(t_coarse: Tensor, weights: Tensor, num_fine_samples: int, *, stratified: bool = True,
                           generator: Optional[torch.Generator] = None, padding: float = 1e-5) -> Tensor:
    """Drop-in for the article's ``sample_pdf_inverse_cdf``, with the original NeRF code's semantics.

    The article's version expands ``t_coarse [R, Nc]`` to the ``Nc + 1`` columns of its CDF
    and raises a shape error. What it means, and what the original NeRF code does
    (``sample_pdf(z_vals_mid, weights[..., 1:-1], ...)``): the bins are the ``Nc - 1``
    midpoints between consecutive coarse samples, ``bins_i = (t_i + t_{i+1}) / 2``, so the
    ``Nc - 2`` bins are the intervals around the *interior* samples ``1..Nc-2`` and carry
    their weights ``weights[..., 1:-1]`` (the first and last coarse samples have no bin
    around them and are dropped). Then :func:`sample_pdf` with ``padding`` (the article's
    ``1e-5``) added to every weight.

    Deliberate differences from the original code: ``u`` is stratified (one jitter per
    stratum, sorted) instead of i.i.d. uniform; ``stratified=False`` uses the centred strata
    ``(k + 0.5) / n`` instead of ``linspace(0, 1, n)``; and there is no ``denom < 1e-5 -> 1``
    fudge (bins of tiny probability are inverted exactly). Given the same ``u`` (and bins of
    probability above 1e-5) it equals the original to rounding (see the tests).

    Args:
        t_coarse: float32/float64 ``[..., Nc]``, sorted along the last dim, ``Nc >= 3``.
        weights: ``[..., Nc]`` coarse weights ``>= 0`` (e.g. from ``volume_render_quadrature``).
        num_fine_samples: fine samples per ray, ``>= 1``.
        stratified, generator, padding: as :func:`sample_pdf`.

    Returns:
        ``[..., num_fine_samples]`` sorted fine samples in ``[bins_0, bins_{Nc-2}]``, detached.

    Example:
        >>> t = torch.tensor([[0.0, 1.0, 2.0, 3.0, 4.0]])
        >>> sample_pdf_inverse_cdf(t, torch.tensor([[0.0, 1.0, 0.0, 1.0, 9.0]]), 4, stratified=False, padding=0.0)
        tensor([[0.7500, 1.2500, 2.7500, 3.2500]])
    """
    C.check_floats(t_coarse=t_coarse, weights=weights)
    C.check_same_shape("t_coarse", t_coarse, weights=weights)
    if t_coarse.dim() < 1 or t_coarse.shape[-1] < 3:
        raise ValueError(f"t_coarse must be [..., Nc] with Nc >= 3 coarse samples, got shape {C.shape_str(t_coarse)}")
    C.check_int("num_fine_samples", num_fine_samples, ge=1)
    checks = C.ValueChecks()
    check_sorted(checks, "t_coarse", t_coarse)  # midpoints of sorted samples are sorted
    mids = 0.5 * (t_coarse[..., 1:] + t_coarse[..., :-1])
    return _sample_pdf_checked(mids, weights[..., 1:-1], num_fine_samples, stratified, None, generator, padding, checks,
                               False)


# ------------------------------------------------------------------------ merge_sorted


def _merge_sorted_forward(a: Tensor, b: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    n_rays = a.shape[0]
    merged = empty_output((n_rays, a.shape[1] + b.shape[1]), a.dtype, a.device)
    index_a = empty_output(a.shape, torch.int64, a.device)
    index_b = empty_output(b.shape, torch.int64, a.device)
    launch(K.merge_sorted_fwd_kernel, n_rays, [arr(a), arr(b), arr(merged), arr(index_a), arr(index_b)],
           a.device, merged.numel())
    return merged, index_a, index_b


def _merge_sorted_backward(saved, grads, needs) -> dict:
    """Values are only moved: gather each input's cotangent from its merged position."""
    g = grads.merged
    return {"a": torch.gather(g, 1, saved.index_a) if needs.a else None,
            "b": torch.gather(g, 1, saved.index_b) if needs.b else None}


_merge_sorted = KernelOp("merge_sorted", _merge_sorted_forward, outputs=("merged", "index_a", "index_b"),
                         backward=_merge_sorted_backward, differentiable=("a", "b"), differentiable_outputs=("merged",),
                         save=("index_a", "index_b"))


def merge_sorted(a: Tensor, b: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """Merge two per-ray sorted sample sets in O(Na + Nb) per ray (a two-pointer merge).

    ``merged`` equals ``torch.sort(torch.cat([a, b], -1), -1, stable=True).values``: ties keep
    ``a`` before ``b`` and each input's own order. ``index_a``/``index_b`` say where every input
    element went: ``merged[..., index_a[..., i]] == a[..., i]`` and likewise for ``b`` (use them
    to place values attached to the coarse samples, e.g. their network outputs, among the
    merged samples without re-evaluating them).

    The sortedness value check is one Warp pass per input before the merge. With value
    checks off, unsorted input still gives a permutation (``index_a``/``index_b`` place every
    element exactly once).

    Args:
        a: float32/float64 ``[..., Na]``, sorted (non-decreasing, NaN-free) along the last dim.
        b: ``[..., Nb]``, sorted, same leading dims, dtype and device.

    Returns:
        ``(merged [..., Na + Nb], index_a int64 [..., Na], index_b int64 [..., Nb])``.
        ``merged`` is differentiable w.r.t. ``a`` and ``b``: values are only moved, so the
        backward gathers ``grad_a = grad_merged[..., index_a]`` (likewise ``b``).

    Example:
        >>> merged, ia, ib = merge_sorted(torch.tensor([[1.0, 3.0]]), torch.tensor([[0.0, 3.0, 4.0]]))
        >>> merged, ia, ib
        (tensor([[0., 1., 3., 3., 4.]]), tensor([[1, 2]]), tensor([[0, 3, 4]]))
    """
    C.check_floats(a=a, b=b)
    if a.dim() < 1 or b.dim() < 1:
        raise ValueError(f"a and b must be [..., Na] and [..., Nb], got shapes {C.shape_str(a)} and {C.shape_str(b)}")
    if a.shape[:-1] != b.shape[:-1]:
        raise ValueError(f"b must have the leading dims of a {list(a.shape[:-1])}, got shape {C.shape_str(b)}")
    batch = tuple(a.shape[:-1])
    na, nb = a.shape[-1], b.shape[-1]
    n_rays = 1
    for s in batch:
        n_rays *= s
    checks = C.ValueChecks()
    check_sorted(checks, "a", a)
    check_sorted(checks, "b", b)
    checks.run()
    merged, index_a, index_b = _merge_sorted(a.contiguous().reshape(n_rays, na), b.contiguous().reshape(n_rays, nb))
    return merged.reshape(*batch, na + nb), index_a.reshape(*batch, na), index_b.reshape(*batch, nb)
