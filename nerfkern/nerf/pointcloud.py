"""A small reader of point-cloud PLY files: the ``vertex`` element's ``x``, ``y``, ``z`` and, when
present, ``red``, ``green``, ``blue`` (what nerfstudio's ``ns-process-data`` writes as a
capture's sparse points, ``transforms.json``'s ``ply_file_path``, and what most point-cloud
tools export).

Formats: ``ascii 1.0``, ``binary_little_endian 1.0`` and ``binary_big_endian 1.0``; scalar
property types ``char uchar short ushort int uint float double`` and their sized names
(``int8`` ... ``float64``). Other elements (faces, edges, ...) are skipped: any number after
the vertices, and before them only elements of scalar properties in a binary file or any in
an ASCII file. Colours of an integer type are taken as 0-255, of a float type as 0-1.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Tuple

import numpy as np

__all__ = ["read_points_ply"]

_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
          "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
          "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


def _header(path: Path, data: bytes):
    if not data.startswith(b"ply"):
        raise ValueError(f"{path}: not a PLY file (it does not start with 'ply')")
    end = data.find(b"end_header")
    if end < 0:
        raise ValueError(f"{path}: PLY header has no 'end_header' line")
    nl = data.find(b"\n", end)
    body_start = len(data) if nl < 0 else nl + 1
    try:
        lines = data[:end].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: PLY header is not ASCII text") from None
    fmt, elements = None, []  # elements: [name, count, [(prop name, type or ('list', count type, item type))]]
    for no, raw in enumerate(lines[1:], start=2):
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        where = f"{path}: header line {no} ({raw.strip()!r})"
        if words[0] == "format":
            if len(words) != 3 or words[1] not in _FORMATS or words[2] != "1.0":
                raise ValueError(f"{where}: unsupported format (ascii, binary_little_endian, binary_big_endian 1.0)")
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise ValueError(f"{where}: expected 'element <name> <count>'")
            elements.append([words[1], int(words[2]), []])
        elif words[0] == "property":
            if not elements:
                raise ValueError(f"{where}: a property before any element")
            if len(words) == 5 and words[1] == "list" and words[2] in _TYPES and words[3] in _TYPES:
                elements[-1][2].append((words[4], ("list", _TYPES[words[2]], _TYPES[words[3]])))
            elif len(words) == 3 and words[1] in _TYPES:
                elements[-1][2].append((words[2], _TYPES[words[1]]))
            else:
                raise ValueError(f"{where}: unsupported property (scalar types: {', '.join(sorted(_TYPES))})")
        else:
            raise ValueError(f"{where}: unknown header keyword {words[0]!r}")
    if fmt is None:
        raise ValueError(f"{path}: PLY header has no 'format' line")
    return fmt, elements, body_start


def read_points_ply(path) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """``(xyz [P, 3] float64, rgb [P, 3] uint8 or None)``: the vertices of the PLY file ``path``
    (module docstring) and their colours (None when the file has none).

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a PLY file, an unsupported format or property type, no ``vertex``
            element with ``x``, ``y``, ``z``, a file shorter than its header says, or
            non-finite coordinates (naming the file and what is wrong).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"point cloud {path} not found")
    data = path.read_bytes()
    fmt, elements, pos = _header(path, data)
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise ValueError(f"{path}: PLY file has no 'vertex' element")
    vi = names.index("vertex")
    _, n, props = elements[vi]
    pnames = [p[0] for p in props]
    for axis in "xyz":
        if axis not in pnames:
            raise ValueError(f"{path}: the 'vertex' element has no {axis!r} property (it has {pnames})")
    if any(isinstance(t, tuple) for _, t in props):
        raise ValueError(f"{path}: the 'vertex' element has a list property; a point cloud's vertices have scalars")
    if fmt == "ascii":
        table = _ascii_vertices(path, data[pos:], elements, vi)
    else:
        table = _binary_vertices(path, data, pos, _FORMATS[fmt], elements, vi)
    xyz = np.stack([table[:, pnames.index(a)] for a in "xyz"], axis=1).astype(np.float64)
    if not np.all(np.isfinite(xyz)):
        bad = int(np.nonzero(~np.isfinite(xyz).all(axis=1))[0][0])
        raise ValueError(f"{path}: vertex {bad} has a non-finite coordinate {xyz[bad].tolist()}")
    rgb = None
    if all(c in pnames for c in ("red", "green", "blue")):
        cols = np.stack([table[:, pnames.index(c)] for c in ("red", "green", "blue")], axis=1)
        kind = props[pnames.index("red")][1]
        if kind.startswith("f"):
            cols = np.round(np.clip(cols, 0.0, 1.0) * 255.0)
        rgb = np.clip(cols, 0, 255).astype(np.uint8)
    return xyz, rgb


def _ascii_vertices(path: Path, body: bytes, elements: List, vi: int) -> np.ndarray:
    lines = body.decode("ascii", errors="replace").splitlines()
    lines = [ln for ln in lines if ln.strip()]
    skip = sum(e[1] for e in elements[:vi])
    n, n_props = elements[vi][1], len(elements[vi][2])
    rows = lines[skip:skip + n]
    if len(rows) < n:
        raise ValueError(f"{path}: the header declares {n} vertices, the file holds {len(rows)}")
    out = np.empty((n, n_props), dtype=np.float64)
    for k, ln in enumerate(rows):
        words = ln.split()
        if len(words) != n_props:
            raise ValueError(f"{path}: vertex {k} has {len(words)} values, the header declares {n_props}")
        try:
            out[k] = [float(w) for w in words]
        except ValueError:
            raise ValueError(f"{path}: vertex {k}: not numbers: {ln.strip()!r}") from None
    return out


def _binary_vertices(path: Path, data: bytes, pos: int, endian: str, elements: List, vi: int) -> np.ndarray:
    for name, count, props in elements[:vi]:  # elements before the vertices: fixed-size rows only
        if any(isinstance(t, tuple) for _, t in props):
            raise ValueError(f"{path}: element {name!r} before the vertices has a list property (unsupported)")
        pos += count * sum(np.dtype(t).itemsize for _, t in props)
    _, n, props = elements[vi]
    dt = np.dtype([(f"p{k}", endian + t) for k, (_, t) in enumerate(props)])
    if pos + n * dt.itemsize > len(data):
        have = max(0, (len(data) - pos) // dt.itemsize)
        raise ValueError(f"{path}: the header declares {n} vertices, the file holds {have}")
    rec = np.frombuffer(data, dtype=dt, count=n, offset=pos)
    return np.stack([rec[f"p{k}"].astype(np.float64) for k in range(len(props))], axis=1) if n else \
        np.zeros((0, len(props)))
