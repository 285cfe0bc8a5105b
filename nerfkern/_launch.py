"""The one place that turns tensors into Warp arrays, picks device and stream, and launches.

On CUDA a launch is enqueued on torch's current stream for the tensors' device (inside
``torch.cuda.device(index)`` when that is not torch's current device). On the CPU, Warp
runs a launch on one thread but releases the GIL, so large launches are split along the ray
dimension into ``torch.get_num_threads()`` chunks run in parallel. Every ray
is computed by exactly one thread with the same code, so results are bitwise identical for
every thread count.

The chunks run on torch's own OpenMP team when torch uses GNU OpenMP (its Linux builds):
``GOMP_parallel`` with a callback that launches one chunk per team thread. After each
parallel region, libgomp's idle workers spin-wait for a while; a separate thread pool of
ours would fight them for the cores (measured: ``volume_render`` forward at 4096 x 192,
7.8 ms from a pool against 4.6 ms on the OpenMP team, 3.7 ms of which is the kernel).
Elsewhere (no libgomp in the process, or ``NERFKERN_OPENMP=0``) a thread pool runs them.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib
import itertools
import os
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple, Optional

import torch
import warp as wp

import nerfkern.kernels  # noqa: F401  (initialises Warp quietly)

#: Split a CPU launch only when each chunk gets at least this many samples (waking the
#: OpenMP team costs tens of microseconds: measured no gain at 24576 samples, 1.6x at 196608).
MIN_SAMPLES_PER_CHUNK = 16384

_WP_SCALAR = {torch.float32: wp.float32, torch.float64: wp.float64}
_WP_ELEMENT = {torch.float32: wp.float32, torch.float64: wp.float64, torch.int64: wp.int64, torch.int32: wp.int32,
               torch.bool: wp.bool}
_pool: ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()
_local = threading.local()
_array_types: dict = {}
_overloads: dict = {}


def _find_gomp():
    """``GOMP_parallel`` of the libgomp torch runs on, or None (not Linux, not GNU OpenMP)."""
    if os.environ.get("NERFKERN_OPENMP", "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    if not sys.platform.startswith("linux") or "OpenMP" not in torch.__config__.parallel_info():
        return None
    try:
        with open("/proc/self/maps") as f:
            paths = sorted({line.split()[-1] for line in f if "libgomp" in line.rsplit("/", 1)[-1]})
        if not paths:
            return None
        torch_lib = os.path.join(os.path.dirname(torch.__file__), "lib")
        path = next((p for p in paths if p.startswith(torch_lib)), paths[0])
        fn = ctypes.CDLL(path).GOMP_parallel  # CDLL: the GIL is released during the call
    except (OSError, AttributeError):  # pragma: no cover - platform dependent
        return None
    fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_uint, ctypes.c_uint]
    fn.restype = None
    return fn


class _OpenMPTeam:
    """Runs ``n`` chunk callables on an OpenMP team: each team thread takes chunk indices
    from a shared counter until none is left, so a smaller team (nested parallelism, a
    dynamic team size) still runs every chunk exactly once."""

    def __init__(self, gomp_parallel) -> None:
        self._parallel = gomp_parallel
        self._tasks: dict = {}
        self._ids = itertools.count(1)
        self._body = ctypes.CFUNCTYPE(None, ctypes.c_void_p)(self._run_chunks)  # keep a reference

    def _run_chunks(self, task_id) -> None:
        run, n, counter, errors = self._tasks[task_id]
        while True:
            k = next(counter)  # atomic under the GIL
            if k >= n:
                return
            try:
                run(k)
            except BaseException as exc:  # noqa: BLE001 - re-raised by the caller's thread
                errors.append(exc)

    def run(self, run, n: int) -> None:
        task_id, errors = next(self._ids), []
        self._tasks[task_id] = (run, n, itertools.count(), errors)
        try:
            self._parallel(self._body, task_id, n, 0)
        finally:
            del self._tasks[task_id]
        if errors:
            raise errors[0]


_team: "_OpenMPTeam | None | bool" = False  # False: not looked up yet


def _get_team():
    global _team
    if _team is False:
        with _pool_lock:
            if _team is False:
                gomp = _find_gomp()
                _team = _OpenMPTeam(gomp) if gomp is not None else None
    return _team


def _get_pool() -> ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=max(1, os.cpu_count() or 1), thread_name_prefix="nerfkern")
        return _pool


def scalar(value: float, dtype: torch.dtype):
    """A Python number as the Warp scalar matching a float tensor dtype."""
    return _WP_SCALAR[dtype](value)


def arr(t: torch.Tensor) -> torch.Tensor:
    """Mark a contiguous tensor as a kernel array argument (``launch`` converts it).

    1-D tensors become ``wp.array``, 2-D ``wp.array2d``; the element type follows the dtype.
    The conversion never touches ``t.grad``.
    """
    return t


def _find_array_descriptor():
    """Warp's ctypes array descriptor (``array_t``), or None where this Warp hides it."""
    for module in ("warp._src.types", "warp.types"):
        try:
            t = getattr(importlib.import_module(module), "array_t", None)
        except ImportError:  # pragma: no cover - depends on the Warp version
            continue
        if t is not None:
            return t
    return None  # pragma: no cover


_ARRAY_T = _find_array_descriptor()


def _descriptor(a: torch.Tensor, element):
    """A ctypes view of a tensor for a kernel argument (no gradient): built directly, ~1 us,
    where ``wp.from_torch(..., return_ctype=True)`` takes ~3 us of checks we do not need."""
    if _ARRAY_T is None:  # pragma: no cover - depends on the Warp version
        return wp.from_torch(a, dtype=element, requires_grad=False, return_ctype=True)
    size = a.element_size()
    desc = _ARRAY_T(a.data_ptr(), 0, a.dim(), a.shape, [s * size for s in a.stride()])
    desc._ref = a  # keep the storage alive as long as the descriptor
    return desc


def _convert(args: list):
    """Kernel argument values (ctypes views of tensors) and the matching Warp types (to pick
    the overload without inference)."""
    values, types = [0], [int]
    for a in args:
        if isinstance(a, torch.Tensor):
            element = _WP_ELEMENT[a.dtype]
            key = (element, a.dim())
            t = _array_types.get(key)
            if t is None:
                t = _array_types[key] = wp.array(dtype=element, ndim=a.dim())
            values.append(_descriptor(a, element))
            types.append(t)
        elif isinstance(a, (bool, int)):
            values.append(int(a))
            types.append(int)
        elif type(a) in (wp.float32, wp.float64):
            values.append(a)
            types.append(type(a))
        else:
            raise TypeError(f"kernel arguments are tensors, ints or scalar(); got {type(a).__name__}")
    return values, types


def _overload(kernel, types: list):
    key = (kernel, tuple(id(t) if not isinstance(t, type) else t for t in types))
    k = _overloads.get(key)
    if k is None:
        k = _overloads[key] = kernel.get_overload(types) if kernel.is_generic else kernel
    return k


@contextlib.contextmanager
def fake_mode():
    """Within this context :func:`launch` launches nothing and :func:`empty_output` touches no
    memory: a launch function then only allocates its outputs, which is what a custom op's
    fake (meta) implementation must do (see :mod:`nerfkern._op`)."""
    previous = getattr(_local, "fake", False)
    _local.fake = True
    try:
        yield
    finally:
        _local.fake = previous


def in_fake_mode() -> bool:
    return getattr(_local, "fake", False)


def per_sample_like(t: torch.Tensor, covers_all: bool) -> torch.Tensor:
    """A per-sample output buffer: uninitialised when every sample belongs to a ray (the
    kernel writes it all), zero-filled when the layout may have gaps no ray writes."""
    return empty_output(t.shape, t.dtype, t.device) if covers_all else torch.zeros_like(t)


class LaunchPlan(NamedTuple):
    """How :func:`launch` runs one kernel launch (what :func:`launch_plan` decides).

    ``path`` is ``"none"`` (no rays: nothing is launched), ``"cuda"``, ``"cpu"`` (one
    ``wp.launch`` of every ray) or ``"cpu_chunked"`` (``len(bounds) - 1`` launches run in
    parallel, chunk ``k`` covering rays ``[bounds[k], bounds[k + 1])``).
    """

    path: str
    #: CUDA ordinal the kernel runs on (the input's device); -1 on the CPU.
    device_index: int = -1
    #: CUDA only: the input's device is not torch's current device, so the launch runs inside
    #: ``torch.cuda.device(device_index)`` (Warp's launch makes the kernel's context current and
    #: leaves it so; the guard hands torch's current device back afterwards).
    switch_device: bool = False
    #: cpu_chunked only: ray bounds of the chunks, ``0 = b_0 < b_1 < ... < b_k = n_rays``.
    bounds: tuple = ()

    @property
    def n_chunks(self) -> int:
        return max(1, len(self.bounds) - 1) if self.path != "none" else 0


def launch_plan(device_type: str, device_index: Optional[int], n_rays: int, n_samples: int = 0,
                num_threads: int = 1, current_cuda_device: int = 0,
                min_samples_per_chunk: Optional[int] = None) -> LaunchPlan:
    """Choose the launch path for ``n_rays`` rays of ``n_samples`` samples in all (pure).

    * ``n_rays <= 0``: ``"none"``.
    * CUDA: ``"cuda"`` on ``device_index`` (``None``, as in ``torch.device("cuda")``: the
      current device ``current_cuda_device``); one launch over every ray on torch's current
      stream of that device. No CPU machinery (OpenMP team, chunking) is involved.
    * CPU: ``k = min(num_threads, n_rays, n_samples // min_samples_per_chunk)`` chunks
      (``min_samples_per_chunk`` defaults to :data:`MIN_SAMPLES_PER_CHUNK`, read at call time);
      ``k <= 1`` is ``"cpu"``, otherwise ``"cpu_chunked"`` with ``bounds[j] = n_rays * j // k``
      (contiguous, non-empty, covering every ray once).

    Any other device type raises ``ValueError``.
    """
    if device_type not in ("cpu", "cuda"):
        raise ValueError(f"nerfkern runs on 'cpu' and 'cuda' tensors, got device type {device_type!r}")
    if n_rays <= 0:
        return LaunchPlan("none")
    if device_type == "cuda":
        index = current_cuda_device if device_index is None else int(device_index)
        return LaunchPlan("cuda", index, index != current_cuda_device)
    per_chunk = MIN_SAMPLES_PER_CHUNK if min_samples_per_chunk is None else min_samples_per_chunk
    n_chunks = min(max(1, int(num_threads)), n_rays, max(1, n_samples // max(1, per_chunk)))
    if n_chunks <= 1:
        return LaunchPlan("cpu")
    return LaunchPlan("cpu_chunked", bounds=tuple(n_rays * k // n_chunks for k in range(n_chunks + 1)))


_warp_streams: dict = {}


def _launch_cuda(kernel, n_rays: int, values: list, index: int) -> None:
    """One launch on torch's current stream of CUDA device ``index``.

    Warp's native calls make the device's context current and leave it so (its context
    guard does not restore by default), both when a ``wp.Stream`` registers a stream handle
    and when a kernel launches: :func:`launch` calls this inside ``torch.cuda.device(index)``
    when ``index`` is not torch's current device. The ``wp.Stream`` wrapping a torch stream is
    kept per (device, handle): making one registers the handle and creates an event, and
    dropping it unregisters the handle for every wrapper of that stream.
    """
    torch_stream = torch.cuda.current_stream(index)
    key = (index, torch_stream.cuda_stream)
    stream = _warp_streams.get(key)
    if stream is None:
        if len(_warp_streams) >= 256:  # external streams come and go; torch's own are pooled
            _warp_streams.clear()
        stream = _warp_streams[key] = wp.stream_from_torch(torch_stream)
    wp.launch(kernel, dim=n_rays, inputs=values, device=stream.device, stream=stream)


def launch(kernel, n_rays: int, args: list, device: torch.device, n_samples: int = 0) -> None:
    """Launch a per-ray kernel whose first parameter is ``ray_offset``.

    ``args`` are the remaining kernel arguments in order: tensors (``arr``), ints, and float
    scalars made with :func:`scalar`. ``n_samples`` is the work size used to decide whether
    to split a CPU launch. The path is :func:`launch_plan`'s.
    """
    if n_rays <= 0 or in_fake_mode():
        return
    cuda = device.type == "cuda"
    plan = launch_plan(device.type, device.index, n_rays, n_samples,
                       num_threads=1 if cuda else torch.get_num_threads(),
                       current_cuda_device=torch.cuda.current_device() if cuda else 0)
    values, types = _convert(args)
    k_overload = _overload(kernel, types)
    if plan.path == "cuda":
        if plan.switch_device:
            with torch.cuda.device(plan.device_index):
                _launch_cuda(k_overload, n_rays, values, plan.device_index)
        else:
            _launch_cuda(k_overload, n_rays, values, plan.device_index)
        return
    if plan.path == "cpu":
        wp.launch(k_overload, dim=n_rays, inputs=values, device="cpu")
        return
    bounds, n_chunks = plan.bounds, plan.n_chunks

    def run(k: int) -> None:
        wp.launch(k_overload, dim=bounds[k + 1] - bounds[k], inputs=[bounds[k], *values[1:]], device="cpu")

    team = _get_team()
    if team is not None:
        team.run(run, n_chunks)
        return
    futures = [_get_pool().submit(run, k) for k in range(1, n_chunks)]
    run(0)
    for f in futures:
        f.result()


#: CPU outputs at least this large get transparent huge pages (see :func:`empty_output`).
HUGE_PAGE_MIN_BYTES = 32 << 20
_HUGE = 1 << 21
_madvise = None


def _get_madvise():
    global _madvise
    if _madvise is None:
        _madvise = False
        if sys.platform.startswith("linux") and os.environ.get("NERFKERN_HUGEPAGES", "1") != "0":
            try:
                libc = ctypes.CDLL(None, use_errno=True)
                fn = libc.madvise
                fn.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
                fn.restype = ctypes.c_int
                _madvise = fn
            except (OSError, AttributeError):  # pragma: no cover - platform dependent
                _madvise = False
    return _madvise


def empty_output(shape, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``torch.empty`` for a kernel output; large CPU buffers are advised to use huge pages.

    A fresh multi-MiB tensor is page-faulted 4 KiB at a time on its first write (measured
    ~5 GB/s here); ``madvise(MADV_HUGEPAGE)`` on the 2 MiB-aligned interior of the buffer,
    before anything touches it, cut that by 2-3x (100 MiB first write: 40 -> 22 ms and
    27 -> 9 ms in two runs; merge_sorted at 65536 x 192: 70 -> 45 ms). Only a
    hint on this tensor's own pages: a no-op where transparent huge pages are off, on other
    platforms, or with ``NERFKERN_HUGEPAGES=0``.
    """
    t = torch.empty(shape, dtype=dtype, device=device)
    nbytes = t.numel() * t.element_size()
    if device.type == "cpu" and nbytes >= HUGE_PAGE_MIN_BYTES and not in_fake_mode():
        madvise = _get_madvise()
        if madvise:
            p = t.data_ptr()
            start = (p + _HUGE - 1) & ~(_HUGE - 1)
            end = (p + nbytes) & ~(_HUGE - 1)
            if end > start:
                madvise(start, end - start, 14)  # MADV_HUGEPAGE; failure is harmless
    return t
