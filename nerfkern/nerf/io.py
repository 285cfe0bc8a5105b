"""Atomic file writes for run folders and generated scenes.

Every file that a reader may open while it is being written (checkpoints, configurations,
metrics, a scene's transforms and marker) is written to a sibling ``<name>.tmp`` first and
then moved over the target with :func:`os.replace`, so a reader sees the old file or the new
one, never a partial one.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable

__all__ = ["atomic_write", "write_text", "write_json", "save_torch"]


def atomic_write(path, writer: Callable[[Path], object]) -> Path:
    """Call ``writer(tmp)`` to write the sibling file ``tmp = <path>.tmp``, then move it over
    ``path`` (:func:`os.replace`). On failure the temporary file is removed and ``path`` is
    left as it was. Returns ``Path(path)``."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        writer(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_text(path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def write_json(path, obj, *, indent: int = 2, sort_keys: bool = False) -> Path:
    """Write ``json.dumps(obj, indent=indent, sort_keys=sort_keys)`` plus a newline to ``path`` atomically."""
    return write_text(path, json.dumps(obj, indent=indent, sort_keys=sort_keys) + "\n")


def save_torch(path, obj) -> Path:
    """``torch.save(obj)`` to ``path`` atomically."""
    import torch

    return atomic_write(path, lambda tmp: torch.save(obj, tmp))
