"""Argument checks shared by the whole package: the leaf of the import graph (torch only).

Three kinds:

* **scalar** arguments (:func:`check_int`, :func:`check_real`, :func:`check_bool`,
  :func:`check_choice`, defined in the torch-free :mod:`nerfkern._scalars` so that the CLI
  can check its options without importing torch): the one validator for every int, float,
  flag and choice that nerfkern, its NeRF system and its CLI take;
* **structural** tensor checks (types, dtypes, devices, shapes): free, always on;
* **value** checks (``packed_info`` ranges and order, sorted ``ray_indices``,
  ``t_ends >= t_starts``, non-negative densities, ...): reductions over the input. A
  public op collects all of its value checks in one :class:`ValueChecks` and evaluates
  them with a single device-to-host transfer (on CUDA, one sync per call instead of one per
  check). They are on by default; turn them off with :func:`set_value_checks` or the
  environment variable ``NERFKERN_CHECK_VALUES=0``. They are skipped while
  ``torch.compile`` traces (data-dependent branches would break the graph) and while a CUDA
  graph is captured. :func:`trusted_inputs` turns them off on one thread for a block of
  calls whose inputs nerfkern produced itself a moment before (the NeRF model's visibility
  test and renderer), where they would check nerfkern's own outputs.

Every failure raises ``TypeError`` (wrong kind of thing) or ``ValueError`` (wrong value)
with a message that names the argument. The kernels clamp every segment into the buffers,
so with value checks off malformed input gives meaningless numbers but never an
out-of-bounds access.
"""

from __future__ import annotations

import contextlib
import os
import threading
from typing import Callable, Iterator, Optional, Union

import torch

from nerfkern._scalars import check_bool, check_choice, check_int, check_real  # noqa: F401  (one validator)

FLOATS = (torch.float32, torch.float64)
INT32_MAX = 2**31 - 1
_OFF = ("0", "false", "no", "off")
_value_checks = os.environ.get("NERFKERN_CHECK_VALUES", "1").strip().lower() not in _OFF
_trusted = threading.local()  # .depth > 0: inside trusted_inputs() on this thread


def env_flag(name: str, default: bool = True) -> bool:
    """An on/off environment variable: off for ``0``, ``false``, ``no``, ``off`` (any case)."""
    value = os.environ.get(name)
    if value is None:
        return default
    return value.strip().lower() not in _OFF


# ------------------------------------------------------------------------------ tensors


def shape_str(t: torch.Tensor) -> str:
    """``[2, 3]`` for a tensor of shape (2, 3)."""
    return "[" + ", ".join(str(s) for s in t.shape) + "]"


def check_tensor(name: str, t, *, dtype: Optional[torch.dtype] = None, dim: Optional[int] = None) -> torch.Tensor:
    """Check that ``t`` is a tensor (optionally of a dtype and a number of dims) of at most
    ``2**31 - 1`` elements (the kernels index with 32-bit ints)."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if dtype is not None and t.dtype != dtype:
        raise TypeError(f"{name} must have dtype {dtype}, got {t.dtype}")
    if dim is not None and t.dim() != dim:
        raise ValueError(f"{name} must be {dim}-D, got shape {shape_str(t)}")
    if t.numel() > INT32_MAX:
        raise ValueError(f"{name} has {t.numel()} elements; nerfkern supports at most 2**31 - 1")
    return t


def check_floats(**tensors: Optional[torch.Tensor]) -> tuple[torch.dtype, torch.device]:
    """Check that the given tensors share one float dtype (float32/float64) and one device
    (cpu or cuda). ``None`` entries are skipped. Returns ``(dtype, device)`` of the first."""
    first_name, first = None, None
    for name, t in tensors.items():
        if t is None:
            continue
        check_tensor(name, t)
        if t.dtype not in FLOATS:
            raise TypeError(f"{name} must be float32 or float64, got {t.dtype}")
        if first is None:
            first_name, first = name, t
            continue
        if t.dtype != first.dtype:
            raise TypeError(f"mixed dtypes: {name} is {t.dtype} but {first_name} is {first.dtype}")
        if t.device != first.device:
            raise ValueError(f"mixed devices: {name} is on {t.device} but {first_name} is on {first.device}")
    if first is None:
        raise TypeError("no input tensor given")
    if first.device.type not in ("cpu", "cuda"):
        raise ValueError(f"{first_name} is on {first.device}; nerfkern supports cpu and cuda tensors")
    return first.dtype, first.device


def check_same_shape(ref_name: str, ref: torch.Tensor, **tensors: Optional[torch.Tensor]) -> None:
    """Check that every given tensor (``None`` skipped) has the shape of ``ref``."""
    for name, t in tensors.items():
        if t is not None and t.shape != ref.shape:
            raise ValueError(f"{name} must have the shape of {ref_name}: {name} is {shape_str(t)}, "
                             f"{ref_name} is {shape_str(ref)}")


def check_device(name: str, t: torch.Tensor, device: torch.device, what: str = "the samples") -> None:
    if t.device != device:
        raise ValueError(f"{name} is on {t.device} but {what} are on {device}")


def check_generator(name: str, generator, device: Optional[torch.device] = None) -> Optional[torch.Generator]:
    """``generator`` if it is None or a ``torch.Generator`` (on ``device``'s type, if given:
    torch draws on the generator's device)."""
    if generator is None:
        return None
    if not isinstance(generator, torch.Generator):
        raise TypeError(f"{name} must be a torch.Generator or None, got {type(generator).__name__}")
    if device is not None and generator.device.type != device.type:
        raise ValueError(f"{name} is a {generator.device.type} generator but the samples are on {device}")
    return generator


# ------------------------------------------------------------------------- value checks


def set_value_checks(enabled: bool) -> bool:
    """Enable or disable the value checks (those that cost a reduction and a device sync).

    Returns the previous setting, so a caller can restore it.
    """
    global _value_checks
    previous, _value_checks = _value_checks, bool(enabled)
    return previous


@contextlib.contextmanager
def trusted_inputs() -> Iterator[None]:
    """Within the block, on this thread only, value checks do not run (the structural checks
    do): for calls whose inputs are outputs of nerfkern's own ops and parts, such as a
    march's samples and the densities a field computed at them. As with value checks off,
    malformed values give meaningless numbers, never an out-of-bounds access. Nests."""
    _trusted.depth = getattr(_trusted, "depth", 0) + 1
    try:
        yield
    finally:
        _trusted.depth -= 1


def value_checks_enabled() -> bool:
    """Whether value checks run now: never while ``torch.compile`` traces or a CUDA graph is
    being captured (a check reads its result on the host, which neither allows), nor inside
    :func:`trusted_inputs` on this thread."""
    if not _value_checks or getattr(_trusted, "depth", 0) > 0 or torch.compiler.is_compiling():
        return False
    return not (torch.cuda.is_initialized() and torch.cuda.is_current_stream_capturing())


class ValueChecks:
    """The value checks of one call, evaluated together by :meth:`run`.

    Each check adds a 0-d tensor to a list (a reduction, no sync); :meth:`run` moves them to
    the host in one transfer and raises ``ValueError`` for the first failed check in the
    order they were added. :meth:`fetch` adds a host value to the same transfer (for
    instance "do the segments cover every sample"). When value checks are off every method
    is a no-op and fetched callbacks are never called.
    """

    def __init__(self) -> None:
        self.enabled = value_checks_enabled()
        self._items: list = []  # (0-d tensor, message or None, fallback or callback)

    def require(self, ok: torch.Tensor, message: Union[str, Callable[[], str]],
                fallback: Optional[Callable[[], bool]] = None) -> None:
        """Fail with ``message`` (a string, or a function making it, called on failure only)
        unless the 0-d tensor ``ok`` is true (or ``fallback()``, called only then, is True)."""
        if self.enabled:
            self._items.append((ok, message, fallback))

    def all(self, condition: torch.Tensor, message: str) -> None:
        """Fail with ``message`` unless the boolean tensor is all true."""
        if self.enabled and condition.numel() > 0:
            self.require(condition.all(), message)

    def range(self, message: str, x: torch.Tensor, low: float = 0.0, high: Optional[float] = None) -> None:
        """Fail unless ``low <= x`` (and ``x <= high``) everywhere, with no NaN.

        One min (or min-max) reduction, which propagates NaN, so NaN fails; cheaper than
        ``(x >= low).all()``, which writes a boolean tensor first.
        """
        if not self.enabled or x.numel() == 0:
            return
        x = x.detach()
        if high is None:
            self.require(x.min() >= low, message)
        else:
            lo, hi = torch.aminmax(x)
            self.require((lo >= low) & (hi <= high), message)

    def ordered(self, message: str, low: torch.Tensor, high: torch.Tensor) -> None:
        """Fail unless ``low <= high`` elementwise (NaN fails).

        One min-reduction of ``high - low``; only if that fails does the exact comparison
        decide (``inf - inf`` is NaN although ``inf <= inf``).
        """
        if not self.enabled or high.numel() == 0:
            return
        low, high = low.detach(), high.detach()
        self.require((high - low).min() >= 0, message, lambda: bool((high >= low).all()))

    def fetch(self, value: torch.Tensor, callback: Callable[[object], None]) -> None:
        """Call ``callback(value.item())`` after the transfer (only when value checks run)."""
        if self.enabled:
            self._items.append((value, None, callback))

    def run(self) -> None:
        """Evaluate every check with one device-to-host transfer; raise the first failure."""
        items, self._items = self._items, []
        if not items:
            return
        values = torch.stack([t.reshape(()).to(torch.float64) for t, _, _ in items]).tolist()
        for v, (_, message, extra) in zip(values, items):
            if message is None:
                extra(v)
            elif not v and (extra is None or not extra()):
                raise ValueError(message if isinstance(message, str) else message())
