"""Sampling kernels: per-ray binary search, inverse-CDF sampling, and a two-pointer merge.

* ``searchsorted_kernel``: one thread per ray; each of the ray's values is located by a
  binary search over the ray's sorted sequence (``common.lower_bound`` / ``upper_bound``), with
  exactly ``torch.searchsorted``'s comparisons and bisection order (``left``: advance while
  ``!(s[mid] >= v)``; ``right``: while ``!(s[mid] > v)``), so the result matches torch element for element, NaN included.
  Indices are ray-relative, in ``[0, count]``.
* ``sample_pdf_kernel``: one thread per ray, batched ``[n_rays, .]`` rows. One pass sums the
  (padded, clamped) weights; a second, merge-like pass walks the bins and the sorted ``u``
  together, so a ray costs O(S + n) instead of a binary search per sample.
* ``merge_sorted_fwd_kernel``: one thread per ray, a branch-free two-pointer merge (ties take
  ``a`` first, as a stable sort of ``cat([a, b])`` does).

Every loop bound comes from the array shapes or a clamped span, so no input values (unsorted,
NaN, malformed ``packed_info``) can make these kernels read or write out of bounds. Indices
are never negative (Warp wraps a negative index around, so ``min(i + 1, n - 1)`` is used only
where ``n > 0``).
"""

from typing import Any

import warp as wp

from .common import FLOAT_TYPES, lower_bound, ray_span, upper_bound


@wp.kernel(enable_backward=False)
def searchsorted_kernel(
    ray_offset: int,
    packed_info: wp.array2d(dtype=wp.int64),
    stride: int,
    sorted_sequence: wp.array(dtype=Any),
    values_packed_info: wp.array2d(dtype=wp.int64),
    values_stride: int,
    values: wp.array(dtype=Any),
    right: int,
    # outputs
    indices: wp.array(dtype=wp.int64),
):
    ray = wp.tid() + ray_offset
    s0, s1 = ray_span(packed_info, stride, ray, sorted_sequence.shape[0])
    v0, v1 = ray_span(values_packed_info, values_stride, ray, values.shape[0])
    for j in range(v0, v1):
        v = values[j]
        lo = int(0)
        if right != 0:
            lo = upper_bound(sorted_sequence, s0, s1, v)
        else:
            lo = lower_bound(sorted_sequence, s0, s1, v)
        indices[j] = wp.int64(lo - s0)


@wp.kernel(enable_backward=False)
def sample_pdf_kernel(
    ray_offset: int,
    bins: wp.array2d(dtype=Any),
    weights: wp.array2d(dtype=Any),
    u: wp.array2d(dtype=Any),
    padding: Any,
    # outputs
    samples: wp.array2d(dtype=Any),
):
    """Inverse-transform sampling of one ray's piecewise-constant PDF (linear CDF in a bin).

    With ``w_i = max(weights_i + padding, 0)`` (the bin widths instead if they sum to 0),
    ``P_i = sum_{j<i} w_j`` and ``W = P_S``, sample ``k`` is, for ``x = u_k W``::

        i = min(last i with P_i <= x, last bin with w_i > 0)      (0 <= i < S)
        f = clamp((x - P_i) / w_i, 0, 1)                          (0 if w_i == 0)
        t = clamp(bins_i + f (bins_{i+1} - bins_i), bins_i, bins_{i+1})

    and ``t = bins_0`` when even the widths sum to 0. ``u`` has one row per ray or a single
    row shared by every ray.
    """
    ray = wp.tid() + ray_offset
    n_bins = wp.min(weights.shape[1], bins.shape[1] - 1)
    n = samples.shape[1]
    u_row = wp.min(ray, u.shape[0] - 1)
    zero = bins.dtype(0.0)
    # pass 1: total weight and the last positive bin
    total = zero
    last = int(0)
    for i in range(n_bins):
        w = wp.max(weights[ray, i] + padding, zero)
        total += w
        if w > zero:
            last = i
    use_widths = int(0)
    if not (total > zero):
        use_widths = 1
        total = zero
        last = int(0)
        for i in range(n_bins):
            w = wp.max(bins[ray, i + 1] - bins[ray, i], zero)
            total += w
            if w > zero:
                last = i
    if not (total > zero) or n_bins < 1:
        b0 = zero
        if bins.shape[1] > 0:
            b0 = bins[ray, 0]
        for k in range(n):
            samples[ray, k] = b0
        return
    # pass 2: walk bins and the sorted u together
    i = int(0)
    lo = zero  # P_i
    w_i = zero
    if use_widths != 0:
        w_i = wp.max(bins[ray, 1] - bins[ray, 0], zero)
    else:
        w_i = wp.max(weights[ray, 0] + padding, zero)
    for k in range(n):
        x = u[u_row, k] * total
        while i < last and lo + w_i <= x:
            lo = lo + w_i
            i += 1
            if use_widths != 0:
                w_i = wp.max(bins[ray, i + 1] - bins[ray, i], zero)
            else:
                w_i = wp.max(weights[ray, i] + padding, zero)
        f = zero
        if w_i > zero:
            f = wp.min(wp.max((x - lo) / w_i, zero), bins.dtype(1.0))
        b_lo = bins[ray, i]
        b_hi = bins[ray, i + 1]
        t = b_lo + f * (b_hi - b_lo)
        samples[ray, k] = wp.min(wp.max(t, b_lo), b_hi)


@wp.kernel(enable_backward=False)
def merge_sorted_fwd_kernel(
    ray_offset: int,
    a: wp.array2d(dtype=Any),
    b: wp.array2d(dtype=Any),
    # outputs
    merged: wp.array2d(dtype=Any),
    index_a: wp.array2d(dtype=wp.int64),
    index_b: wp.array2d(dtype=wp.int64),
):
    """Two-pointer merge of row ``ray``: ``merged[index_a[i]] = a[i]``, ``merged[index_b[j]] = b[j]``.

    Branch free: the next candidate of each side is loaded before the comparison resolves,
    and each step writes the current slot into *both* index arrays at the current positions;
    the entry of the side not taken is overwritten when that element is taken later, so only
    the final (correct) slot survives.
    """
    ray = wp.tid() + ray_offset
    na = a.shape[1]
    nb = b.shape[1]
    i = int(0)
    j = int(0)
    k = int(0)
    if na > 0 and nb > 0:
        av = a[ray, 0]
        bv = b[ray, 0]
        while i < na and j < nb:
            take_b = bv < av
            next_a = a[ray, wp.min(i + 1, na - 1)]
            next_b = b[ray, wp.min(j + 1, nb - 1)]
            v = wp.where(take_b, bv, av)
            merged[ray, k] = v
            index_a[ray, i] = wp.int64(k)
            index_b[ray, j] = wp.int64(k)
            i = wp.where(take_b, i, i + 1)
            j = wp.where(take_b, j + 1, j)
            av = wp.where(take_b, av, next_a)
            bv = wp.where(take_b, next_b, bv)
            k += 1
    while i < na:
        merged[ray, k] = a[ray, i]
        index_a[ray, i] = wp.int64(k)
        i += 1
        k += 1
    while j < nb:
        merged[ray, k] = b[ray, j]
        index_b[ray, j] = wp.int64(k)
        j += 1
        k += 1


for _T in FLOAT_TYPES:
    _a = wp.array(dtype=_T)
    _a2 = wp.array2d(dtype=_T)
    wp.overload(searchsorted_kernel, {"sorted_sequence": _a, "values": _a})
    wp.overload(sample_pdf_kernel, {"bins": _a2, "weights": _a2, "u": _a2, "padding": _T, "samples": _a2})
    wp.overload(merge_sorted_fwd_kernel, {"a": _a2, "b": _a2, "merged": _a2})
