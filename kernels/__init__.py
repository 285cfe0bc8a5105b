"""Warp kernels of nerfkern (installed as ``nerfkern.kernels``).

Kernels only: no torch, no validation, no allocation. Every kernel is generic over
the float type and instantiated up front for float32 and float64 with ``wp.overload``;
every kernel has ``enable_backward=False`` because backward kernels are written by hand.

Per-ray kernels take ``ray_offset`` first (the launcher splits the ray dimension into
chunks), then the sample layout ``(packed_info, stride)``:

* ``stride > 0``: batched, ray ``r`` owns samples ``[r*stride, (r+1)*stride)``;
* ``stride == 0``: packed, ray ``r`` owns ``packed_info[r] = (start, count)``.

``ray_span`` clamps every segment into the sample buffer, so no input, however
malformed, makes a kernel read or write out of bounds.
"""

import logging

import warp as wp

wp.config.log_level = logging.WARNING
wp.init()
