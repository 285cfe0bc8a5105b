"""Kernel arguments: tensors marked as Warp arrays, Warp scalars, the argument list of a
kernel (by position or by name), the Warp types that pick an overload, and kernel outputs
(allocation, fake mode)."""

from __future__ import annotations

import contextlib
import ctypes
import mmap
import operator
import os
import sys
import threading
from collections.abc import Mapping

import torch
import warp as wp

import nerfkern.kernels  # noqa: F401  (initialises Warp quietly)
from nerfkern._launch import warp_abi

_WP_SCALAR = {torch.float32: wp.float32, torch.float64: wp.float64}
_WP_ELEMENT = {torch.float32: wp.float32, torch.float64: wp.float64, torch.int64: wp.int64, torch.int32: wp.int32,
               torch.bool: wp.bool}
_array_types: dict = {}
_overloads: dict = {}
_param_names: dict = {}
_getters: dict = {}
_local = threading.local()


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


# ------------------------------------------------------------------ arguments by name


def kernel_params(kernel) -> tuple:
    """The names of ``kernel``'s declared parameters, in order."""
    names = _param_names.get(kernel)
    if names is None:
        names = _param_names[kernel] = tuple(a.label for a in kernel.adj.args)
    return names


def ordered_args(kernel, args, skip: int) -> list:
    """``args`` as the positional list of ``kernel``'s parameters after the first ``skip``.

    A list is returned as it is; a mapping must name exactly those parameters (a missing or
    unknown name raises ``TypeError`` naming the kernel and the parameters).
    """
    if not isinstance(args, Mapping):
        return args
    key = (kernel, skip)
    getter = _getters.get(key)
    if getter is None:
        names = kernel_params(kernel)[skip:]
        getter = _getters[key] = (operator.itemgetter(*names) if len(names) > 1 else
                                  (lambda d, n=names: tuple(d[k] for k in n)), len(names))
    get, count = getter
    try:
        values = list(get(args))
    except KeyError:
        values = None
    if values is None or len(args) != count:
        names = kernel_params(kernel)[skip:]
        missing = [n for n in names if n not in args]
        unknown = [n for n in args if n not in names]
        raise TypeError(f"{kernel.key}: arguments do not match its parameters"
                        + (f"; missing {missing}" if missing else "") + (f"; unknown {unknown}" if unknown else ""))
    return values


# ------------------------------------------------------------------ Warp types, overloads


def array_type(element, ndim: int):
    key = (element, ndim)
    t = _array_types.get(key)
    if t is None:
        t = _array_types[key] = wp.array(dtype=element, ndim=ndim)
    return t


def vec_element(a: VecArray):
    return wp.types.vector(a.n, _WP_ELEMENT[a.t.dtype])


def types_of(args: list) -> list:
    """The Warp types of kernel arguments, after an ``int`` for a leading ``ray_offset``."""
    types = [int]
    for a in args:
        if isinstance(a, VecArray):
            types.append(array_type(vec_element(a), a.t.dim() - 1))
        elif isinstance(a, torch.Tensor):
            types.append(array_type(_WP_ELEMENT[a.dtype], a.dim()))
        elif isinstance(a, (bool, int)):
            types.append(int)
        elif type(a) in (wp.float32, wp.float64):
            types.append(type(a))
        else:
            raise TypeError(f"kernel arguments are tensors, ints or scalar(); got {type(a).__name__}")
    return types


def overload(kernel, types: list):
    """The kernel overload for argument types (the kernel itself when not generic)."""
    key = (kernel, tuple(id(t) if not isinstance(t, type) else t for t in types))
    k = _overloads.get(key)
    if k is None:
        k = _overloads[key] = kernel.get_overload(types) if kernel.is_generic else kernel
    return k


def _descriptor(t: torch.Tensor, element, ndim: int):
    """A ctypes array descriptor of a tensor's first ``ndim`` dims (no gradient): built
    directly where :mod:`warp_abi` found Warp's ``array_t`` as expected (about 1 us),
    else by ``wp.from_torch(..., return_ctype=True)`` (about 3 us)."""
    abi = warp_abi.current
    if abi is None:
        return wp.from_torch(t, dtype=element, requires_grad=False, return_ctype=True)
    size = t.element_size()
    d = abi.array_t()
    d.data = t.data_ptr()
    d.ndim = ndim
    for k in range(ndim):
        d.shape[k] = t.shape[k]
        d.strides[k] = t.stride(k) * size
    d._ref = t  # keep the storage alive as long as the descriptor
    return d


def convert(args: list):
    """Values for ``wp.launch`` (ctypes views of tensors, after a 0 for ``ray_offset``) and
    the matching Warp types (to pick the overload without inference)."""
    values, types = [0], [int]
    for a in args:
        if isinstance(a, VecArray):
            element = vec_element(a)
            values.append(_descriptor(a.t, element, a.t.dim() - 1))
            types.append(array_type(element, a.t.dim() - 1))
        elif isinstance(a, torch.Tensor):
            element = _WP_ELEMENT[a.dtype]
            values.append(_descriptor(a, element, a.dim()))
            types.append(array_type(element, a.dim()))
        elif isinstance(a, (bool, int)):
            values.append(int(a))
            types.append(int)
        elif type(a) in (wp.float32, wp.float64):
            values.append(a)
            types.append(type(a))
        else:
            raise TypeError(f"kernel arguments are tensors, ints or scalar(); got {type(a).__name__}")
    return values, types


# ------------------------------------------------------------------ outputs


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


#: CPU outputs at least this large get transparent huge pages (see :func:`empty_output`).
HUGE_PAGE_MIN_BYTES = 32 << 20
#: The size of a transparent huge page on x86-64 and arm64 Linux.
HUGE_PAGE_BYTES = 2 << 20
#: ``madvise``'s advice for transparent huge pages (Python's own constant; None off Linux).
MADV_HUGEPAGE = getattr(mmap, "MADV_HUGEPAGE", None)
_madvise = None


def _get_madvise():
    global _madvise
    if _madvise is None:
        _madvise = False
        if (sys.platform.startswith("linux") and MADV_HUGEPAGE is not None
                and os.environ.get("NERFKERN_HUGEPAGES", "1") != "0"):
            try:
                fn = ctypes.CDLL(None, use_errno=True).madvise
                fn.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
                fn.restype = ctypes.c_int
                _madvise = fn
            except (OSError, AttributeError):  # pragma: no cover - platform dependent
                _madvise = False
    return _madvise


def empty_output(shape, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``torch.empty`` for a kernel output; large CPU buffers are advised to use huge pages.

    A fresh multi-MiB tensor is page-faulted 4 KiB at a time on its first write;
    ``madvise(MADV_HUGEPAGE)`` on the huge-page-aligned interior of the buffer, before
    anything touches it, lets the kernel fault it in 2 MiB pages instead. Only a hint on this
    tensor's own pages: a no-op where transparent huge pages are off, on other platforms, or
    with ``NERFKERN_HUGEPAGES=0``.
    """
    t = torch.empty(shape, dtype=dtype, device=device)
    nbytes = t.numel() * t.element_size()
    if device.type == "cpu" and nbytes >= HUGE_PAGE_MIN_BYTES and not in_fake_mode():
        madvise = _get_madvise()
        if madvise:
            p = t.data_ptr()
            start = (p + HUGE_PAGE_BYTES - 1) & ~(HUGE_PAGE_BYTES - 1)
            end = (p + nbytes) & ~(HUGE_PAGE_BYTES - 1)
            if end > start:
                madvise(start, end - start, MADV_HUGEPAGE)  # failure is harmless
    return t


def per_sample_like(t: torch.Tensor, covers_all: bool) -> torch.Tensor:
    """A per-sample output buffer: uninitialised when every sample belongs to a ray (the
    kernel writes it all), zero-filled when the layout may have gaps no ray writes."""
    return empty_output(t.shape, t.dtype, t.device) if covers_all else torch.zeros_like(t)
