"""Warp kernels of nerfkern (installed as ``nerfkern.kernels``).

Kernels only: no torch, no validation, no allocation. Every kernel is generic over
the float type and instantiated up front for float32 and float64 with ``wp.overload``;
every kernel has ``enable_backward=False`` because backward kernels are written by hand.

Per-ray kernels take ``ray_offset`` first (the launcher splits the ray dimension into
chunks), then the sample layout ``(packed_info, stride)``:

* ``stride > 0``: batched, ray ``r`` owns samples ``[r*stride, (r+1)*stride)``;
* ``stride == 0``: packed, ray ``r`` owns ``packed_info[r] = (start, count)``.

``packed_info`` is int64 ``[n_rays, 2]`` (read with ``ray_span``) or the same rows flattened
to ``[2 * n_rays]`` (``ray_span_flat``), for kernels that keep every array 1-D: those get
Warp's contiguous CPU specialization (strides known at compile time). ``ray_span`` and
``ray_span_flat`` clamp every segment into the sample buffer, so no input, however
malformed, makes a kernel read or write out of bounds.

Element-wise kernels (one thread per sample, ``i = wp.tid()``) take no offset: the
launcher (``launch_elementwise``) hands each chunk views of its rows, so the index runs
from 0 and Warp's CPU code generator can vectorise the loop. Arrays of Warp vectors
(``wp.types.vector(n, T)``, e.g. colours) are ``[N, n]`` tensors passed as ``arr(t, vec=n)``.
"""

import logging

import warp as wp

wp.config.log_level = logging.WARNING
wp.init()
