"""CPU launches: the kernel's entry point called directly, its argument struct packed in one
:mod:`struct` call, and the chunks of a split launch run on torch's OpenMP team.

Direct entry points. ``wp.launch`` re-checks and re-packs every argument on every call; on
the CPU a launch is one call of the module's entry point ``fn(&bounds, &args)``, ``args``
being the kernel's argument struct. :class:`CpuEntry` learns that struct once per overload
from Warp's own ``Launch`` and packs it with a generated ``struct.pack`` (the array
descriptor's fields at the offsets ctypes reports for Warp's ``array_t``). Where
:mod:`nerfkern._launch.warp_abi` found this Warp different from what that assumes, or
``NERFKERN_DIRECT=0``, every launch goes through ``wp.launch``; the first launch of each
overload also compares the packed bytes with Warp's own struct and falls back for good on a
difference.

OpenMP team. After each parallel region libgomp's idle workers spin-wait for a while; a
thread pool of ours would fight them for the cores, so the chunks run on torch's own team
(``GOMP_parallel`` of the libgomp torch loaded, with a callback that launches chunks) where
torch runs on GNU OpenMP; elsewhere (or ``NERFKERN_OPENMP=0``) on a thread pool.
:func:`small_call_threads` keeps a small op call's own torch work on one thread.
bench/README.md (*Measurements behind implementation choices*) has the figures.
"""

from __future__ import annotations

import contextlib
import ctypes
import itertools
import logging
import os
import struct
import sys
import threading
from concurrent.futures import ThreadPoolExecutor

import torch
import warp as wp

from nerfkern._launch import warp_abi
from nerfkern._launch.arrays import VecArray, convert, overload, types_of

log = logging.getLogger("nerfkern.launch")

#: ctypes scalar -> :mod:`struct` code, little-endian standard sizes.
_STRUCT_CODES = {ctypes.c_int32: "i", ctypes.c_int64: "q", ctypes.c_float: "f", ctypes.c_double: "d",
                 ctypes.c_uint32: "I", ctypes.c_uint64: "Q", ctypes.c_uint16: "H"}
#: The shared library that ships GNU OpenMP (its soname), as torch's Linux wheels load it.
LIBGOMP_SONAME = "libgomp.so.1"

_lock = threading.Lock()
_pool: ThreadPoolExecutor | None = None
_cpu_entries: dict = {}
_launchers: dict = {}


# --------------------------------------------------------------------- OpenMP team


def _off(name: str) -> bool:
    return os.environ.get(name, "1").strip().lower() in ("0", "false", "no", "off")


def _find_gomp():
    """``GOMP_parallel`` of the libgomp torch runs on, or None (not Linux, not GNU OpenMP,
    ``NERFKERN_OPENMP=0``): the library torch already loaded, looked up without loading
    another (``RTLD_NOLOAD``), torch's own copy first."""
    if _off("NERFKERN_OPENMP"):
        return None
    if not sys.platform.startswith("linux") or "OpenMP" not in torch.__config__.parallel_info():
        log.debug("nerfkern: CPU chunks run on a thread pool (torch does not use GNU OpenMP here)")
        return None
    mode = getattr(os, "RTLD_NOLOAD", 0) | getattr(os, "RTLD_LAZY", 1)
    torch_lib = os.path.join(os.path.dirname(torch.__file__), "lib", LIBGOMP_SONAME)
    for name in (torch_lib, LIBGOMP_SONAME):
        try:
            fn = ctypes.CDLL(name, mode=mode).GOMP_parallel  # CDLL: the GIL is released during the call
        except (OSError, AttributeError):
            continue
        fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_uint, ctypes.c_uint]
        fn.restype = None
        return fn
    log.debug("nerfkern: CPU chunks run on a thread pool (no %s loaded)", LIBGOMP_SONAME)  # pragma: no cover
    return None  # pragma: no cover


class OpenMPTeam:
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


_team: "OpenMPTeam | None | bool" = False  # False: not looked up yet; None: the thread pool


def get_team():
    global _team
    if _team is False:
        with _lock:
            if _team is False:
                gomp = _find_gomp()
                _team = OpenMPTeam(gomp) if gomp is not None else None
    return _team


def get_pool() -> ThreadPoolExecutor:
    global _pool
    with _lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=max(1, os.cpu_count() or 1), thread_name_prefix="nerfkern")
        return _pool


def run_chunks(run, n_chunks: int) -> None:
    """``run(k)`` for every ``k < n_chunks``, in parallel (OpenMP team, else the thread pool)."""
    team = get_team()
    if team is not None:
        team.run(run, n_chunks)
        return
    futures = [get_pool().submit(run, k) for k in range(1, n_chunks)]
    run(0)
    for f in futures:
        f.result()


# --------------------------------------------------------------------- torch's threads for small calls

#: Below this many samples an op runs its own torch work (value checks, element-wise
#: passes) on one thread: its launches stay on one thread there anyway (``volume_render``'s
#: first split is its backward scan's, from 65536 samples), and a torch parallel region of a
#: few tens of thousands of elements gains a few microseconds but waits long for the second
#: thread when another process holds the core (bench/README.md, *Measurements behind
#: implementation choices*). Read at call time.
SERIAL_BELOW_SAMPLES = 65536


class _OneThread:
    """Context: torch on one thread (its OpenMP setting for the calling thread) until exit."""

    __slots__ = ("old",)

    def __enter__(self):
        self.old = torch.get_num_threads()
        torch.set_num_threads(1)
        return self

    def __exit__(self, *exc) -> None:
        torch.set_num_threads(self.old)


def small_call_threads(n_samples: int, device: torch.device):
    """A context for the torch work of one op call of ``n_samples`` samples: one torch thread
    on the CPU below :data:`SERIAL_BELOW_SAMPLES` (when torch has more), else nothing (CUDA,
    large calls, one thread already, inside ``torch.compile``'s tracing)."""
    if (torch.compiler.is_compiling() or device.type != "cpu" or n_samples >= SERIAL_BELOW_SAMPLES
            or torch.get_num_threads() <= 1):
        return contextlib.nullcontext()  # the one context torch.compile traces through
    return _OneThread()


# --------------------------------------------------------------------- direct entry points


class CpuEntry:
    """One kernel overload's CPU entry point and a packer for its argument struct.

    ``pack(values)`` is generated once per overload: one flat ``struct.pack`` call that reads
    each tensor's pointer, shape and strides (bytes) into Warp's array descriptor at the
    offsets of the checked ``array_t``, every other byte 0 (no gradient array, no flags).
    ``pack_rows(values, a, n)`` packs rows ``[a, a + n)`` of every array (views).
    """

    def __init__(self, k_overload, abi: warp_abi.WarpAbi) -> None:
        cmd = abi.launch(kernel=k_overload, device=wp.get_device("cpu"))
        self.module_exec = cmd.module_exec  # keeps the compiled module loaded
        self.fn = cmd.hooks.forward
        self.bounds_type = type(cmd.params[0])
        params = cmd.params[1:]
        self.struct_type = type("Args", (ctypes.Structure,), {"_fields_": [(f"a{i}", type(p)) for i, p in
                                                                           enumerate(params)]})
        off = abi.offsets
        items, row_items = [], []  # (byte offset, struct code, expression)
        for i, (p, arg) in enumerate(zip(params, k_overload.adj.args)):
            t, base, v = type(p), getattr(self.struct_type, f"a{i}").offset, f"v[{i}]"
            if t is abi.array_t:
                ndim, dtype = arg.type.ndim, arg.type.dtype
                if wp.types.type_is_vector(dtype):  # a VecArray: the tensor's outer dims
                    v, dtype = f"{v}.t", dtype._wp_scalar_type_
                size = wp.types.type_size_in_bytes(dtype)
                shape = [f"{v}.shape[{d}]" for d in range(ndim)]
                strides = [f"{v}.stride({d}) * {size}" for d in range(ndim)]
                for exprs, lst in (([f"{v}.data_ptr()", *shape], items),
                                   ([f"{v}.data_ptr() + a * {strides[0]}", "n", *shape[1:]], row_items)):
                    lst.append((base + off["data"], "Q", exprs[0]))
                    lst += [(base + off["shape"] + 4 * d, "i", e) for d, e in enumerate(exprs[1:])]
                    lst += [(base + off["strides"] + 4 * d, "i", e) for d, e in enumerate(strides)]
                    lst.append((base + off["ndim"], "H", str(ndim)))
            elif t in _STRUCT_CODES:
                items.append((base, _STRUCT_CODES[t], f"_num({v})"))
                row_items.append(items[-1])
            else:
                raise TypeError(f"no direct packing for {t}")
        size = ctypes.sizeof(self.struct_type)
        fmt, exprs = _layout(items, size)
        row_fmt, row_exprs = _layout(row_items, size)
        self.packer = struct.Struct(fmt)
        if self.packer.size != size or row_fmt != fmt:
            raise TypeError("argument struct layout not understood")
        self.n_args = len(params)
        scope = {"_pack": self.packer.pack, "_num": _num}
        # one generated function per overload: a flat call, about 2 us for 20 arguments
        exec(f"def pack(v):\n    return _pack({', '.join(exprs)})\n"  # noqa: S102 - generated from the checked layout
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

        run_chunks(run, len(calls))

    def check(self, values: list, wp_values: list) -> bool:
        """Whether the packed bytes equal Warp's own struct for the same arguments."""
        abi = warp_abi.current
        ref = [v if isinstance(v, (abi.array_t, int, float)) else v.value for v in wp_values]
        ok = len(values) == self.n_args and self.pack(values) == bytes(self.struct_type(*ref))
        self.checked = True
        return ok


def _layout(items: list, size: int):
    """A :mod:`struct` format (explicit pad bytes) and its value expressions, by offset."""
    fmt, exprs, pos = ["<"], [], 0
    for offset, code, expr in sorted(items, key=lambda it: it[0]):
        if offset < pos:
            raise TypeError("overlapping fields in the argument struct")
        if offset > pos:
            fmt.append(f"{offset - pos}x")
        fmt.append(code)
        exprs.append(expr)
        pos = offset + struct.calcsize("<" + code)
    if size > pos:
        fmt.append(f"{size - pos}x")
    return "".join(fmt), exprs


def _num(v):
    """A Python number for a scalar kernel argument (an int, or a Warp float scalar)."""
    return v if isinstance(v, (int, float)) else v.value


def cpu_entry(k_overload):
    """The direct entry of an overload, or None where it cannot be used (then ``wp.launch``)."""
    e = _cpu_entries.get(k_overload, False)
    if e is False:
        abi = warp_abi.current
        try:
            e = CpuEntry(k_overload, abi) if abi is not None else None
        except Exception as exc:  # noqa: BLE001 - any mismatch with this Warp's internals: use wp.launch
            log.debug("nerfkern: %s launches through wp.launch (%s: %s)", k_overload.key, type(exc).__name__, exc)
            e = None
        _cpu_entries[k_overload] = e
    return e


def set_direct(on: bool) -> None:
    """Turn the direct CPU path on (after checking this Warp again) or off (every CPU launch
    through ``wp.launch``); forgets the entries learnt so far."""
    warp_abi.select(*(warp_abi.check_warp() if on else (None, "switched off")))
    _cpu_entries.clear()
    _launchers.clear()


def cpu_launcher(kernel, args: list, offset: bool = True):
    """``(overload, entry)`` for a CPU launch of ``kernel`` with ``args`` (after ``ray_offset``
    when ``offset``), cached by the arguments' dtypes and dims."""
    sig = (kernel, offset, *[(a.dtype, a.dim()) if isinstance(a, torch.Tensor) else
                             (a.t.dtype, a.t.dim(), a.n) if isinstance(a, VecArray) else type(a) for a in args])
    hit = _launchers.get(sig)
    if hit is None:
        types = types_of(args)
        k_overload = overload(kernel, types if offset else types[1:])
        hit = _launchers[sig] = (k_overload, cpu_entry(k_overload))
    k_overload, entry = hit
    if entry is not None and _cpu_entries.get(k_overload) is None:  # fell back since
        hit = _launchers[sig] = (k_overload, None)
    return hit


def cpu_call(k_overload, entry, dim: int, values: list, offset: bool = True) -> None:
    """One CPU launch (``values`` start with ``ray_offset`` when ``offset``): the direct entry
    when it is known to agree with Warp, else ``wp.launch``."""
    if entry is not None and entry.checked:
        entry.call(dim, values)
        return
    wp_values, _ = convert(values[1:] if offset else values)
    if offset:
        wp_values[0] = values[0]
    else:
        wp_values = wp_values[1:]
    if entry is not None and not entry.check(values, wp_values):
        log.debug("nerfkern: %s launches through wp.launch (packed arguments differ from Warp's)", k_overload.key)
        _cpu_entries[k_overload] = None  # this Warp packs differently: wp.launch from now on
    wp.launch(k_overload, dim=dim, inputs=wp_values, device="cpu")


def run_rays(kernel, n_rays: int, args: list, bounds: tuple) -> None:
    """A per-ray kernel (first parameter ``ray_offset``) over ``n_rays``: one launch when
    ``bounds`` is empty, else chunk ``k`` over rays ``[bounds[k], bounds[k + 1])`` in parallel."""
    k_overload, entry = cpu_launcher(kernel, args)
    if not bounds:
        cpu_call(k_overload, entry, n_rays, [0, *args])
        return
    n_chunks = len(bounds) - 1
    if entry is not None and not entry.checked:
        cpu_call(k_overload, entry, 0, [0, *args])  # check the packing once, launching nothing
        entry = _cpu_entries[k_overload]
    if entry is not None:
        entry.run_parallel([(bounds[k + 1] - bounds[k], entry.pack([bounds[k], *args])) for k in range(n_chunks)])
        return

    def run(k: int) -> None:
        cpu_call(k_overload, None, bounds[k + 1] - bounds[k], [bounds[k], *args])

    run_chunks(run, n_chunks)


def run_elementwise(kernel, n: int, args: list, bounds: tuple) -> None:
    """An element-wise kernel (no offset parameter) over ``n`` rows: one launch when
    ``bounds`` is empty, else chunk ``k`` over the rows ``[bounds[k], bounds[k + 1])`` of every
    tensor (views), in parallel."""
    k_overload, entry = cpu_launcher(kernel, args, offset=False)
    if not bounds:
        cpu_call(k_overload, entry, n, args, offset=False)
        return
    n_chunks = len(bounds) - 1
    if entry is not None and entry.checked:
        entry.run_parallel([(bounds[k + 1] - bounds[k], entry.pack_rows(args, bounds[k], bounds[k + 1] - bounds[k]))
                            for k in range(n_chunks)])
        return

    def run(k: int) -> None:
        a, b = bounds[k], bounds[k + 1]
        part = [x[a:b] if isinstance(x, (torch.Tensor, VecArray)) else x for x in args]
        cpu_call(k_overload, _cpu_entries.get(k_overload), b - a, part, offset=False)

    if entry is not None:
        run(0)  # check the packing on the first chunk, then run the others in parallel
        rest = list(range(1, n_chunks))
        run_chunks(lambda j: run(rest[j]), len(rest))
        return
    run_chunks(run, n_chunks)
