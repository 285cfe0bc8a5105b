"""The defaults ``nerfkern train --data DIR`` picks by itself when no ``--preset`` is given.

For a COLMAP capture (:func:`choose_scene_model`) the choice between a bounded scene box and a
contracted, unbounded space comes from the cameras and the sparse points: with ``c`` the mean
camera position and ``R`` the largest camera distance from it, the capture is **unbounded**
when more than :data:`UNBOUNDED_FRACTION` of the points lie farther than ``R`` from ``c``
(a scene that reaches beyond the cameras: ground to the horizon, a forward-facing view),
**bounded** otherwise (the cameras surround what they see). Unbounded captures train the
``nerfacto`` preset (cameras normalised into ``[-1, 1]^3``, the field over the contraction of
that cube), bounded ones the ``ngp`` preset over the points' box (the dataset's ``aabb``).
Other formats keep the ``demo`` preset (a Blender dataset records its box itself).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["SceneChoice", "UNBOUNDED_FRACTION", "choose_scene_model", "choose_preset"]

#: More than this fraction of the sparse points beyond the cameras' radius: unbounded.
UNBOUNDED_FRACTION = 0.05


@dataclass(frozen=True)
class SceneChoice:
    """``preset`` (``"nerfacto"`` or ``"ngp"``), ``unbounded``, ``beyond`` (the fraction of
    points beyond the cameras' radius) and ``reason`` (one line saying why)."""

    preset: str
    unbounded: bool
    beyond: float
    reason: str


def choose_scene_model(model) -> SceneChoice:
    """The choice for a :class:`~nerfkern.nerf.colmap.ColmapModel` (module docstring)."""
    from .colmap import qvec_to_rotmat

    if not model.images:
        raise ValueError("the COLMAP model has no registered images: cannot choose between a box and a contraction")
    centres = np.stack([-qvec_to_rotmat(im.qvec).T @ np.asarray(im.tvec, dtype=np.float64)
                        for im in model.images.values()])
    c = centres.mean(axis=0)
    radius = float(np.linalg.norm(centres - c, axis=1).max())
    xyz = np.asarray(model.points.xyz, dtype=np.float64).reshape(-1, 3)
    if len(xyz) == 0 or radius <= 0:
        return SceneChoice("nerfacto", True, float("nan"),
                           "no sparse points or a single camera position: contraction (unbounded)")
    beyond = float((np.linalg.norm(xyz - c, axis=1) > radius).mean())
    what = (f"{100 * beyond:.1f} % of the {len(xyz)} sparse points lie beyond the cameras' radius "
            f"({radius:.3g} around their centre; unbounded above {100 * UNBOUNDED_FRACTION:.0f} %)")
    if beyond > UNBOUNDED_FRACTION:
        return SceneChoice("nerfacto", True, beyond, f"{what}: unbounded, contraction (preset nerfacto)")
    return SceneChoice("ngp", False, beyond, f"{what}: bounded, the points' box (preset ngp)")


def choose_preset(root, fmt: str = "auto"):
    """``(preset, message)`` for the dataset folder ``root`` read as ``fmt``: a COLMAP capture
    by :func:`choose_scene_model`, anything else ``"demo"``."""
    from . import colmap as _colmap
    from .formats import detect_format

    root = Path(root)
    fmt = detect_format(root) if fmt == "auto" else fmt
    if fmt != "colmap":
        return "demo", f"{fmt} dataset: preset demo (pass --preset to choose)"
    folder = _colmap.find_model(root)
    if folder is None:
        return "demo", "no COLMAP sparse model found: preset demo"
    choice = choose_scene_model(_colmap.read_model(folder))
    return choice.preset, f"COLMAP capture: {choice.reason}"
