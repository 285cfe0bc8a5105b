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

Bounds-checked builds: with the environment variable ``NERFKERN_WARP_DEBUG=1`` set before
this package is first imported (``pytest --warp-debug`` sets it), every kernel is built in
Warp's debug mode (``wp.config.mode = "debug"``), in which, on the CPU, every array index is
asserted and the first out-of-bounds one ends the process (SIGILL, after printing
``Assertion failed: 'i >= -arr.shape[0] && i < arr.shape[0]'``). Debug builds are cached
apart from release builds.

Importing this package initialises Warp. On a machine without an NVIDIA driver Warp's
native code prints "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver" on
every start; that one line is dropped (only when the driver library is indeed absent), and
everything else Warp prints is passed on.
"""

import ctypes
import logging
import os
import sys
import tempfile

import warp as wp

NO_DRIVER_LINE = "Could not find or load the NVIDIA CUDA driver"


def cuda_driver_present() -> bool:
    """Whether the NVIDIA driver library that Warp loads (libcuda / nvcuda) can be loaded."""
    names = {"win32": ("nvcuda.dll",)}.get(sys.platform, ("libcuda.so", "libcuda.so.1"))
    for name in names:
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            continue
    return False


def init_without_driver_warning(init=wp.init) -> None:
    """Run ``init`` with the process's stderr (file descriptor 2) captured, then write the
    captured text back to stderr without the lines that report the missing CUDA driver."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no usable stderr: nothing to filter
        init()
        return
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            text = captured.read().decode("utf-8", errors="replace")
            kept = "".join(line for line in text.splitlines(keepends=True) if NO_DRIVER_LINE not in line)
            if kept:
                sys.stderr.write(kept)
                sys.stderr.flush()


#: True when the kernels are built bounds-checked (``NERFKERN_WARP_DEBUG=1``).
WARP_DEBUG = os.environ.get("NERFKERN_WARP_DEBUG", "").strip().lower() in ("1", "true", "yes", "on")
if WARP_DEBUG:
    wp.config.mode = "debug"  # read when a module builds: no kernel of ours has built yet
    # On x86-64 every CPU launch points one process-wide static at its stack tile storage; a
    # debug build dereferences it again at kernel exit, so concurrent launches (the launcher's
    # chunks on the OpenMP team) crash at random. These kernels use no tiles: static storage.
    wp.config.enable_tiles_in_stack_memory = False

wp.config.log_level = logging.WARNING
if cuda_driver_present():
    wp.init()
else:
    init_without_driver_warning()
