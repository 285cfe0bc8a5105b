"""Validation kernels: value checks too costly as torch reductions.

``sorted_check_kernel`` flags each ray whose values are not non-decreasing (or hold a NaN)
in one pass over the data: a fraction of the cost of torch comparisons over shifted views.
"""

from typing import Any

import warp as wp

from .common import FLOAT_TYPES, ray_span


@wp.kernel(enable_backward=False)
def sorted_check_kernel(
    ray_offset: int,
    packed_info: wp.array2d(dtype=wp.int64),
    stride: int,
    x: wp.array(dtype=Any),
    y: wp.array(dtype=Any),
    has_y: int,
    # outputs
    bad: wp.array(dtype=wp.int32),
):
    """``bad[ray] = 1`` unless ``x`` (``x + y`` with ``has_y``) is non-decreasing and NaN-free
    along the ray."""
    ray = wp.tid() + ray_offset
    start, end = ray_span(packed_info, stride, ray, x.shape[0])
    flag = int(0)
    if end > start:
        prev = x[start]
        if has_y != 0:
            prev = prev + y[start]
        if not (prev == prev):
            flag = 1
        for i in range(start + 1, end):
            cur = x[i]
            if has_y != 0:
                cur = cur + y[i]
            if not (cur >= prev):
                flag = 1
            prev = cur
    bad[ray] = flag


for _T in FLOAT_TYPES:
    _a = wp.array(dtype=_T)
    wp.overload(sorted_check_kernel, {"x": _a, "y": _a})
