"""Segmented scans: inclusive/exclusive sum and product along rays.

One forward and one backward kernel serve all four scans (flags ``prod``, ``exclusive``).
The product backward never divides by the input: with ``y`` the forward output it runs a
reverse sweep carrying ``R_i = sum_{k>i} g_k prod_{i<j<k} x_j``, exact when an input is 0
(that is, at alpha == 1 for transmittance ``prod (1 - alpha)``).
"""

from typing import Any

import warp as wp

from .common import FLOAT_TYPES, ray_span


@wp.kernel(enable_backward=False)
def scan_fwd_kernel(
    ray_offset: int,
    packed_info: wp.array2d(dtype=wp.int64),
    stride: int,
    inputs: wp.array(dtype=Any),
    prod: int,
    exclusive: int,
    # outputs
    outputs: wp.array(dtype=Any),
):
    ray = wp.tid() + ray_offset
    start, end = ray_span(packed_info, stride, ray, inputs.shape[0])
    acc = inputs.dtype(0.0)
    if prod != 0:
        acc = inputs.dtype(1.0)
    for i in range(start, end):
        x = inputs[i]
        if exclusive != 0:
            outputs[i] = acc
        if prod != 0:
            acc = acc * x
        else:
            acc = acc + x
        if exclusive == 0:
            outputs[i] = acc


@wp.kernel(enable_backward=False)
def scan_bwd_kernel(
    ray_offset: int,
    packed_info: wp.array2d(dtype=wp.int64),
    stride: int,
    inputs: wp.array(dtype=Any),
    outputs: wp.array(dtype=Any),
    grad_outputs: wp.array(dtype=Any),
    prod: int,
    exclusive: int,
    # outputs
    grad_inputs: wp.array(dtype=Any),
):
    """Reverse sweep. Sums: suffix sums of ``g``. Products (``y`` = forward output):

    * exclusive ``y_i = prod_{j<i} x_j``: ``dL/dx_i = y_i R_i``, ``R_{i-1} = g_i + x_i R_i``;
    * inclusive ``y_i = prod_{j<=i} x_j``: ``dL/dx_i = y_{i-1} R'_i``,
      ``R'_i = g_i + x_{i+1} R'_{i+1}`` (``y_{-1} = 1``).
    """
    ray = wp.tid() + ray_offset
    start, end = ray_span(packed_info, stride, ray, grad_outputs.shape[0])
    one = grad_outputs.dtype(1.0)
    acc = grad_outputs.dtype(0.0)
    x_next = one
    i = end - 1
    while i >= start:
        g = grad_outputs[i]
        if prod == 0:
            if exclusive != 0:
                grad_inputs[i] = acc
                acc = acc + g
            else:
                acc = acc + g
                grad_inputs[i] = acc
        else:
            x = inputs[i]
            if exclusive != 0:
                grad_inputs[i] = outputs[i] * acc
                acc = g + x * acc
            else:
                acc = g + x_next * acc
                y_prev = one
                if i > start:
                    y_prev = outputs[i - 1]
                grad_inputs[i] = y_prev * acc
                x_next = x
        i -= 1


for _T in FLOAT_TYPES:
    _a = wp.array(dtype=_T)
    wp.overload(scan_fwd_kernel, {"inputs": _a, "outputs": _a})
    wp.overload(scan_bwd_kernel, {"inputs": _a, "outputs": _a, "grad_outputs": _a, "grad_inputs": _a})
