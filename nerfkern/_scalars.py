"""The one validator of scalar arguments (ints, reals, flags, choices): standard library only,
so the CLI can check its options before it imports torch. Re-exported by :mod:`nerfkern._checks`.

Every failure raises ``TypeError`` (wrong kind of value) or ``ValueError`` (out of range)
with a message that names the argument.
"""

from __future__ import annotations

import math
import numbers
from typing import Optional, Sequence


def _bounds_text(ge, gt, le, lt) -> str:
    parts = [f">= {ge}" if ge is not None else None, f"> {gt}" if gt is not None else None,
             f"<= {le}" if le is not None else None, f"< {lt}" if lt is not None else None]
    return " and ".join(p for p in parts if p)


def _check_bounds(name: str, value, ge, gt, le, lt) -> None:
    if ((ge is not None and not value >= ge) or (gt is not None and not value > gt)
            or (le is not None and not value <= le) or (lt is not None and not value < lt)):
        raise ValueError(f"{name} must be {_bounds_text(ge, gt, le, lt)}, got {value}")


def check_int(name: str, value, *, ge: Optional[int] = None, gt: Optional[int] = None, le: Optional[int] = None,
              lt: Optional[int] = None) -> int:
    """``value`` as a Python int: an integer (Python or numpy, not a bool) within the bounds.

    Example:
        >>> check_int("n_samples", 8, ge=1)
        8
        >>> check_int("n_samples", 0, ge=1)
        Traceback (most recent call last):
        ...
        ValueError: n_samples must be >= 1, got 0
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    value = int(value)
    _check_bounds(name, value, ge, gt, le, lt)
    return value


def check_real(name: str, value, *, ge: Optional[float] = None, gt: Optional[float] = None,
               le: Optional[float] = None, lt: Optional[float] = None, finite: bool = False) -> float:
    """``value`` as a Python float: a real number (not a bool, never NaN) within the bounds,
    and finite when ``finite``.

    Example:
        >>> check_real("lr", 5e-4, gt=0, finite=True)
        0.0005
        >>> check_real("lr", float("inf"), gt=0, finite=True)
        Traceback (most recent call last):
        ...
        ValueError: lr must be finite, got inf
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    value = float(value)
    if math.isnan(value):
        raise ValueError(f"{name} must be a number, got nan")
    if finite and math.isinf(value):
        raise ValueError(f"{name} must be finite, got {value}")
    _check_bounds(name, value, ge, gt, le, lt)
    return value


def check_bool(name: str, value) -> bool:
    """``value`` if it is a bool (``True``/``False`` only: not 0/1)."""
    if not isinstance(value, bool):
        raise TypeError(f"{name} must be a bool, got {type(value).__name__}")
    return value


def check_choice(name: str, value, choices: Sequence):
    """``value`` if it is one of ``choices`` (same type and equal: ``1`` is not ``True``).

    ``TypeError`` when no choice has the value's type, else ``ValueError``.
    """
    for c in choices:
        if type(value) is type(c) and value == c:
            return value
    listed = ", ".join(repr(c) for c in choices)
    error = ValueError if any(type(value) is type(c) for c in choices) else TypeError
    raise error(f"{name} must be one of {listed}, got {value!r}")
