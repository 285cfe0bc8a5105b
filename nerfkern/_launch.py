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
ours would fight them for the cores (bench/README.md, *Measurements behind implementation
choices*, has the figures behind this and the other choices here).
Elsewhere (no libgomp in the process, or ``NERFKERN_OPENMP=0``) a thread pool runs them.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib
import itertools
import os
import struct
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple, Optional

import torch
import warp as wp

import nerfkern.kernels  # noqa: F401  (initialises Warp quietly)

#: Split a CPU launch only when each chunk gets at least this many samples (waking the
#: OpenMP team has a fixed cost that smaller chunks do not repay).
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


class VecArray:
    """A tensor ``[..., n]`` passed to a kernel as an array of Warp vectors ``vector(n, T)``
    (one dim fewer); made by ``arr(t, vec=n)``."""

    __slots__ = ("t", "n")

    def __init__(self, t: torch.Tensor, n: int) -> None:
        if t.dim() < 2 or t.shape[-1] != n:
            raise ValueError(f"a vec={n} kernel array needs a tensor [..., {n}], got {list(t.shape)}")
        if t.stride(-1) != 1 and t.numel() > 0:
            raise ValueError("a vector kernel array needs a unit stride in its last dim")
        self.t = t
        self.n = n

    def __getitem__(self, rows) -> "VecArray":
        return VecArray(self.t[rows], self.n)


def arr(t: torch.Tensor, vec: int | None = None):
    """Mark a contiguous tensor as a kernel array argument (``launch`` converts it).

    1-D tensors become ``wp.array``, 2-D ``wp.array2d``; the element type follows the dtype.
    With ``vec=n``, a tensor ``[N, n]`` becomes a 1-D array of ``N`` Warp vectors
    ``wp.types.vector(n, T)`` (shape ``[N]``, byte stride ``n * itemsize``).
    The conversion never touches ``t.grad``.
    """
    return t if vec is None else VecArray(t, vec)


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
    """A ctypes view of a tensor for a kernel argument (no gradient), built directly: the
    same descriptor as ``wp.from_torch(..., return_ctype=True)`` without its checks."""
    if _ARRAY_T is None:  # pragma: no cover - depends on the Warp version
        return wp.from_torch(a, dtype=element, requires_grad=False, return_ctype=True)
    size = a.element_size()
    desc = _ARRAY_T(a.data_ptr(), 0, a.dim(), a.shape, [s * size for s in a.stride()])
    desc._ref = a  # keep the storage alive as long as the descriptor
    return desc


def _array_type(element, ndim: int):
    key = (element, ndim)
    t = _array_types.get(key)
    if t is None:
        t = _array_types[key] = wp.array(dtype=element, ndim=ndim)
    return t


def _vec_element(a: VecArray):
    return wp.types.vector(a.n, _WP_ELEMENT[a.t.dtype])


def _convert(args: list):
    """Kernel argument values (ctypes views of tensors) and the matching Warp types (to pick
    the overload without inference)."""
    values, types = [0], [int]
    for a in args:
        if isinstance(a, VecArray):
            t = a.t
            size = t.element_size()
            desc = _ARRAY_T(t.data_ptr(), 0, t.dim() - 1, t.shape[:-1], [s * size for s in t.stride()[:-1]])
            desc._ref = t
            values.append(desc)
            types.append(_array_type(_vec_element(a), t.dim() - 1))
        elif isinstance(a, torch.Tensor):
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


def _types_of(args: list) -> tuple:
    """The Warp types of kernel arguments (``_convert``'s second result, without building views)."""
    types = [int]
    for a in args:
        if isinstance(a, VecArray):
            types.append(_array_type(_vec_element(a), a.t.dim() - 1))
        elif isinstance(a, torch.Tensor):
            types.append(_array_type(_WP_ELEMENT[a.dtype], a.dim()))
        elif isinstance(a, (bool, int)):
            types.append(int)
        elif type(a) in (wp.float32, wp.float64):
            types.append(type(a))
        else:
            raise TypeError(f"kernel arguments are tensors, ints or scalar(); got {type(a).__name__}")
    return types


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


# --------------------------------------------------------------------- direct CPU calls
#
# ``wp.launch`` re-checks and re-packs every argument on every call, on top of building the
# array views (bench/README.md has the costs). On the CPU a launch is one call of the
# module's entry point ``fn(&bounds, &args)`` with ``args`` the kernel's argument struct.
# ``_CpuEntry`` learns that struct's layout once per overload (from Warp's own recorded
# launch) and packs it with :mod:`struct` in one call; the first launch of each overload
# checks the packed bytes against the struct Warp itself builds and falls back to
# ``wp.launch`` for good where they differ or where this Warp lacks the pieces.

_SCALAR_CODES = {ctypes.c_int32: "i", ctypes.c_int64: "q", ctypes.c_float: "f", ctypes.c_double: "d",
                 ctypes.c_uint32: "I", ctypes.c_uint64: "Q"}
_cpu_entries: dict = {}


class _CpuEntry:
    """One kernel overload's CPU entry point and a packer for its argument struct.

    ``pack(values)`` is generated once per overload: a flat ``struct.pack`` call that reads
    each tensor's pointer, shape and strides (bytes) and writes Warp's array descriptor
    (``data, grad, shape[4], strides[4], ndim, flags``) in place, constants folded in.
    """

    def __init__(self, k_overload) -> None:
        from warp._src.context import Launch  # noqa: PLC0415 - private API, guarded by the caller

        cmd = Launch(kernel=k_overload, device=wp.get_device("cpu"))
        self.module_exec = cmd.module_exec  # keeps the compiled module loaded
        self.fn = cmd.hooks.forward
        self.bounds_type = type(cmd.params[0])
        params = cmd.params[1:]
        fields = [(f"a{i}", type(p)) for i, p in enumerate(params)]
        self.struct_type = type("Args", (ctypes.Structure,), {"_fields_": fields})
        fmt, pos, exprs, row_exprs = ["<"], 0, [], []
        for i, (p, arg) in enumerate(zip(params, k_overload.adj.args)):
            t = type(p)
            off = getattr(self.struct_type, f"a{i}").offset
            if off > pos:
                fmt.append(f"{off - pos}x")
            v = f"v[{i}]"
            if t is _ARRAY_T:
                ndim, max_dims = arg.type.ndim, len(p.shape)
                dtype = arg.type.dtype
                if wp.types.type_is_vector(dtype):  # passed as VecArray: strides of the tensor's outer dims
                    v = f"{v}.t"
                    dtype = dtype._wp_scalar_type_
                size = wp.types.type_size_in_bytes(dtype)
                pad = f"{4 * (max_dims - ndim)}x" if max_dims > ndim else ""
                fmt.append(f"Q8x{ndim}i{pad}{ndim}i{pad}H2x")
                shape = [f"{v}.shape[{d}]" for d in range(ndim)]
                strides = [f"{v}.stride({d}) * {size}" for d in range(ndim)]
                exprs += [f"{v}.data_ptr()", *shape, *strides, str(ndim)]
                # rows [a, a + n) of the array: a view, as the element-wise launches split them
                row_exprs += [f"{v}.data_ptr() + a * {strides[0]}", "n", *shape[1:], *strides, str(ndim)]
                used = 16 + 8 * max_dims + 4
            elif t in _SCALAR_CODES:
                fmt.append(_SCALAR_CODES[t])
                exprs.append(f"_num({v})")
                row_exprs.append(f"_num({v})")
                used = ctypes.sizeof(t)
            else:
                raise TypeError(f"no direct packing for {t}")
            if used < ctypes.sizeof(t):
                fmt.append(f"{ctypes.sizeof(t) - used}x")
            pos = off + ctypes.sizeof(t)
        if ctypes.sizeof(self.struct_type) > pos:
            fmt.append(f"{ctypes.sizeof(self.struct_type) - pos}x")
        packer = struct.Struct("".join(fmt))
        if packer.size != ctypes.sizeof(self.struct_type):
            raise TypeError("argument struct layout not understood")
        self.n_args = len(params)
        scope = {"_pack": packer.pack, "_num": _num}
        exec(f"def pack(v):\n    return _pack({', '.join(exprs)})\n"  # noqa: S102 - generated from the layout above
             f"def pack_rows(v, a, n):\n    return _pack({', '.join(row_exprs)})\n", scope)
        self.pack = scope["pack"]
        self.pack_rows = scope["pack_rows"]
        self.checked = False

    def call(self, dim: int, values: list) -> None:
        self.fn(ctypes.byref(self.bounds_type((dim,))), self.pack(values))

    def run_parallel(self, packed: list) -> None:
        """Run prepared ``(dim, packed args)`` launches in parallel, one per chunk (the
        callback on each thread only makes the call)."""
        fn, byref = self.fn, ctypes.byref
        calls = [(self.bounds_type((dim,)), buf) for dim, buf in packed]

        def run(k: int) -> None:
            b, buf = calls[k]
            fn(byref(b), buf)

        _run_chunks(run, len(calls))

    def check(self, values: list, wp_values: list) -> bool:
        """Whether the packed bytes equal Warp's own struct for the same arguments."""
        ref = [v if isinstance(v, (_ARRAY_T, int, float)) else v.value for v in wp_values]
        ok = len(values) == self.n_args and self.pack(values) == bytes(self.struct_type(*ref))
        self.checked = True
        return ok


def _num(v):
    """A Python number for a scalar kernel argument (an int, or a Warp float scalar)."""
    return v if isinstance(v, (int, float)) else v.value


def _cpu_entry(k_overload):
    """The direct entry of an overload, or None where it cannot be used (then ``wp.launch``)."""
    e = _cpu_entries.get(k_overload, False)
    if e is False:
        try:
            e = _CpuEntry(k_overload) if _ARRAY_T is not None and os.environ.get("NERFKERN_DIRECT", "1") != "0" else None
        except Exception:  # noqa: BLE001 - any mismatch with this Warp's internals: use wp.launch
            e = None
        _cpu_entries[k_overload] = e
    return e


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


def _plan(device: torch.device, n_rays: int, n_samples: int) -> LaunchPlan:
    cuda = device.type == "cuda"
    return launch_plan(device.type, device.index, n_rays, n_samples,
                       num_threads=1 if cuda else torch.get_num_threads(),
                       current_cuda_device=torch.cuda.current_device() if cuda else 0)


def _cuda(k_overload, dim: int, values: list, plan: LaunchPlan) -> None:
    if plan.switch_device:
        with torch.cuda.device(plan.device_index):
            _launch_cuda(k_overload, dim, values, plan.device_index)
    else:
        _launch_cuda(k_overload, dim, values, plan.device_index)


def _run_chunks(run, n_chunks: int) -> None:
    team = _get_team()
    if team is not None:
        team.run(run, n_chunks)
        return
    futures = [_get_pool().submit(run, k) for k in range(1, n_chunks)]
    run(0)
    for f in futures:
        f.result()


_Tensor = torch.Tensor
_launchers: dict = {}


def _cpu_launcher(kernel, args: list, offset: bool = True):
    """``(overload, entry)`` for a CPU launch of ``kernel`` with ``args`` (after ``ray_offset``
    when ``offset``), cached by the arguments' dtypes and dims."""
    sig = (kernel, offset, *[(a.dtype, a.dim()) if isinstance(a, _Tensor) else
                             (a.t.dtype, a.t.dim(), a.n) if isinstance(a, VecArray) else type(a) for a in args])
    hit = _launchers.get(sig)
    if hit is None:
        types = _types_of(args)
        k_overload = _overload(kernel, types if offset else types[1:])
        hit = _launchers[sig] = (k_overload, _cpu_entry(k_overload))
    k_overload, entry = hit
    if entry is not None and _cpu_entries.get(k_overload) is None:  # fell back since
        hit = _launchers[sig] = (k_overload, None)
    return hit


def _cpu_call(k_overload, entry, dim: int, values: list) -> None:
    """One CPU launch: the direct entry when it is known to agree with Warp, else ``wp.launch``."""
    if entry is not None and entry.checked:
        entry.call(dim, values)
        return
    wp_values, _ = _convert(values[1:])
    wp_values[0] = values[0]
    if entry is not None and not entry.check(values, wp_values):
        _cpu_entries[k_overload] = None  # this Warp packs differently: wp.launch from now on
    wp.launch(k_overload, dim=dim, inputs=wp_values, device="cpu")


def launch(kernel, n_rays: int, args: list, device: torch.device, n_samples: int = 0) -> None:
    """Launch a per-ray kernel whose first parameter is ``ray_offset``.

    ``args`` are the remaining kernel arguments in order: tensors (``arr``), ints, and float
    scalars made with :func:`scalar`. ``n_samples`` is the work size used to decide whether
    to split a CPU launch. The path is :func:`launch_plan`'s.
    """
    if n_rays <= 0 or in_fake_mode():
        return
    plan = _plan(device, n_rays, n_samples)
    if plan.path == "cuda":
        values, types = _convert(args)
        _cuda(_overload(kernel, types), n_rays, values, plan)
        return
    k_overload, entry = _cpu_launcher(kernel, args)
    if plan.path == "cpu":
        _cpu_call(k_overload, entry, n_rays, [0, *args])
        return
    bounds, n_chunks = plan.bounds, plan.n_chunks
    if entry is not None and not entry.checked:
        _cpu_call(k_overload, entry, 0, [0, *args])  # check the packing once, launching nothing
        entry = _cpu_entries[k_overload]
    if entry is not None:
        entry.run_parallel([(bounds[k + 1] - bounds[k], entry.pack([bounds[k], *args])) for k in range(n_chunks)])
        return

    def run(k: int) -> None:
        _cpu_call(k_overload, entry, bounds[k + 1] - bounds[k], [bounds[k], *args])

    _run_chunks(run, n_chunks)


def launch_elementwise(kernel, n: int, args: list, device: torch.device, work: int | None = None) -> None:
    """Launch an element-wise kernel (no offset parameter, ``i = wp.tid()``) over ``n`` elements.

    Every tensor in ``args`` has ``n`` rows; a split CPU launch gives each chunk the rows
    ``[a, b)`` of every tensor (views, no copies), so the kernel indexes from 0 and Warp's
    CPU code generator can vectorise it. ``work`` (default ``n``) decides the split like
    ``launch``'s ``n_samples``.
    """
    if n <= 0 or in_fake_mode():
        return
    plan = _plan(device, n, n if work is None else work)
    if plan.path == "cuda":
        values, types = _convert(args)
        _cuda(_overload(kernel, types[1:]), n, values[1:], plan)
        return
    k_overload, entry = _cpu_launcher(kernel, args, offset=False)
    if plan.path == "cpu":
        _elementwise_checked_call(k_overload, entry, n, args)
        return
    bounds, n_chunks = plan.bounds, plan.n_chunks
    if entry is not None and entry.checked:
        entry.run_parallel([(bounds[k + 1] - bounds[k], entry.pack_rows(args, bounds[k], bounds[k + 1] - bounds[k]))
                            for k in range(n_chunks)])
        return

    def run(k: int) -> None:
        a, b = bounds[k], bounds[k + 1]
        part = [x[a:b] if isinstance(x, (torch.Tensor, VecArray)) else x for x in args]
        _elementwise_checked_call(k_overload, _cpu_entries.get(k_overload), b - a, part)

    if entry is not None and not entry.checked:
        run(0)  # check the packing on the first chunk, then run the others in parallel
        rest = list(range(1, n_chunks))
        _run_chunks(lambda j: run(rest[j]), len(rest))
        return
    _run_chunks(run, n_chunks)


def _elementwise_checked_call(k_overload, entry, n: int, args: list) -> None:
    if entry is not None and entry.checked:
        entry.call(n, args)
        return
    wp_values, _ = _convert(args)
    wp_values = wp_values[1:]
    if entry is not None and not entry.check(args, wp_values):
        _cpu_entries[k_overload] = None
    wp.launch(k_overload, dim=n, inputs=wp_values, device="cpu")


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

    A fresh multi-MiB tensor is page-faulted 4 KiB at a time on its first write;
    ``madvise(MADV_HUGEPAGE)`` on the 2 MiB-aligned interior of the buffer, before anything
    touches it, lets the kernel fault it in 2 MiB pages instead. Only a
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
