"""The private pieces of Warp that the direct CPU launch relies on, checked against the
running Warp at import.

The direct path (:mod:`nerfkern._launch.cpu`) calls a kernel's compiled CPU entry point
``fn(&bounds, &args)`` itself, with ``args`` packed as Warp's argument struct. That needs
three things Warp does not promise:

* ``warp._src.context.Launch``, which loads a kernel overload's module and exposes its entry
  point (``hooks.forward``) and Warp's own argument values for it (``params``);
* the ctypes layout of Warp's array descriptor ``array_t`` (:data:`ARRAY_T_FIELDS`);
* a Warp release in :data:`TESTED_WARP_VERSIONS`, the series the suite has run on.

:func:`check_warp` tests all three and returns a :class:`WarpAbi` or the reason it cannot;
when any fails every CPU launch goes through ``wp.launch`` (same results, about 24 us more
per launch). The first launch of every overload also compares the packed bytes with the
struct Warp builds itself, so a layout change the checks miss still lands on ``wp.launch``.
"""

from __future__ import annotations

import ctypes
import importlib
import logging
import os
import re
from typing import NamedTuple, Optional

import warp as wp

#: ``(major, minor)`` release series of warp-lang the direct CPU path is tested on; any
#: other release launches through ``wp.launch``.
TESTED_WARP_VERSIONS = ((1, 19), (1, 20))

#: Warp's array descriptor as the packer writes it: field name, ctypes type (the shape and
#: strides arrays hold :data:`ARRAY_MAX_DIMS` entries). Only ``data``, ``shape``, ``strides``
#: and ``ndim`` are written; ``grad`` and ``flags`` stay 0 (no gradient array, no flags).
ARRAY_MAX_DIMS = 4
ARRAY_T_FIELDS = (
    ("data", ctypes.c_uint64),
    ("grad", ctypes.c_uint64),
    ("shape", ctypes.c_int32 * ARRAY_MAX_DIMS),
    ("strides", ctypes.c_int32 * ARRAY_MAX_DIMS),
    ("ndim", ctypes.c_uint16),
    ("flags", ctypes.c_uint16),
)

#: Where this project's Warp releases keep the two private names.
_ARRAY_T_MODULES = ("warp._src.types", "warp.types")
_LAUNCH_MODULES = ("warp._src.context", "warp.context")


class WarpAbi(NamedTuple):
    """The checked private pieces: the descriptor type and the ``Launch`` class."""

    array_t: type
    launch: type
    #: field name -> byte offset in ``array_t`` (from ctypes, not assumed).
    offsets: dict


def _find(modules, name):
    for module in modules:
        try:
            obj = getattr(importlib.import_module(module), name, None)
        except ImportError:
            continue
        if obj is not None:
            return obj
    return None


def _same_ctype(a, b) -> bool:
    if a is b:
        return True
    if issubclass(a, ctypes.Array) and issubclass(b, ctypes.Array):
        return a._length_ == b._length_ and a._type_ is b._type_
    return False


def release_series(version: str) -> tuple:
    """``"1.20.1"`` -> ``(1, 20)``; ``()`` where the text does not start with two numbers."""
    m = re.match(r"(\d+)\.(\d+)", str(version))
    return (int(m.group(1)), int(m.group(2))) if m else ()


def check_warp(version: Optional[str] = None, array_t: Optional[type] = None,
               launch: Optional[type] = None) -> tuple[Optional[WarpAbi], str]:
    """``(WarpAbi, "")`` when the running Warp (or the pieces given, for tests) has what the
    direct CPU path assumes, else ``(None, reason)``."""
    version = wp.config.version if version is None else version
    series = release_series(version)
    if series not in TESTED_WARP_VERSIONS:
        tested = ", ".join(f"{a}.{b}" for a, b in TESTED_WARP_VERSIONS)
        return None, f"warp-lang {version} is not a tested release ({tested})"
    array_t = _find(_ARRAY_T_MODULES, "array_t") if array_t is None else array_t
    if array_t is None or not (isinstance(array_t, type) and issubclass(array_t, ctypes.Structure)):
        return None, "Warp's array descriptor array_t was not found"
    fields = tuple(getattr(array_t, "_fields_", ()))
    if len(fields) != len(ARRAY_T_FIELDS) or any(
            f[0] != name or not _same_ctype(f[1], t) for f, (name, t) in zip(fields, ARRAY_T_FIELDS)):
        return None, f"Warp's array_t layout changed: {[(f[0], getattr(f[1], '__name__', f[1])) for f in fields]}"
    launch = _find(_LAUNCH_MODULES, "Launch") if launch is None else launch
    if launch is None or not callable(launch):
        return None, "warp._src.context.Launch was not found"
    offsets = {name: getattr(array_t, name).offset for name, _ in ARRAY_T_FIELDS}
    return WarpAbi(array_t, launch, offsets), ""


log = logging.getLogger("nerfkern.launch")

#: The checked pieces the direct CPU path uses, or None: every CPU launch through ``wp.launch``.
current: Optional[WarpAbi] = None
#: Why :data:`current` is None ("" when it is not).
reason = ""


def select(abi: Optional[WarpAbi], why: str = "") -> None:
    """Use ``abi`` for direct CPU launches from now on (None: ``wp.launch``); a fallback is
    logged once, at debug level, with its reason."""
    global current, reason
    current, reason = abi, ("" if abi is not None else why)
    if abi is None:
        log.debug("nerfkern: CPU kernels launch through wp.launch (%s)", why)


def _direct_wanted() -> bool:
    """``NERFKERN_DIRECT=0`` (or false/no/off) turns the direct CPU path off."""
    return os.environ.get("NERFKERN_DIRECT", "1").strip().lower() not in ("0", "false", "no", "off")


select(*(check_warp() if _direct_wanted() else (None, "NERFKERN_DIRECT=0")))
