"""nerfacto's hash-grid proposal network (nerfstudio's ``HashMLPDensityField``), a
:class:`~nerfkern.nerf.fields.DensityField`.

Points are mapped into the hash grid's unit cube in one of two ways:

* with a contraction (``contraction="inf"`` or ``"l2"``, nerfacto's ``SceneContraction``): the
  scene box is mapped onto ``[-1, 1]^3`` (centre and half-size), contracted
  (:func:`nerfkern.contract`: unbounded space into the radius-2 cube or ball) and mapped with
  ``(c + 2) / 4`` into ``[0, 1]^3``, so that every point, out to infinity, has a density;
* without (``contraction=None``): the box itself is the unit cube, and points outside it have
  density 0 (as :class:`~nerfkern.nerf.fields.NGPField`).

Then a small multiresolution hash grid (:class:`nerfkern.HashGridEncoding`; nerfacto's
proposal sizes: 5 levels of 2 features, ``T = 2^17``, resolutions 16 to 128), one hidden ReLU
layer (16 units) and ``sigma = trunc_exp(W h + b - 1)`` (nerfstudio's ``- 1``).
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nerfkern._checks import check_choice, check_int, check_real
from nerfkern.hashgrid import HashGridEncoding

from .. import backend as B
from ..bounds import check_aabb
from .contracted import CONTRACTIONS, contract_of, contracted_unit
from .ngp import trunc_exp

__all__ = ["HashDensityField", "CONTRACTIONS"]

class HashDensityField(B.UsesOps, nn.Module):
    """``sigma [...] >= 0`` at points ``x [..., 3]`` (module docstring).

    Args:
        aabb: the scene box ``(xmin, ymin, zmin, xmax, ymax, zmax)``; default ``[-1, 1]^3``.
        contraction: ``"inf"`` (nerfacto's), ``"l2"`` or None.
        n_levels, n_features_per_level, log2_hashmap_size, base_resolution, max_resolution:
            the hash grid (:class:`nerfkern.HashGridEncoding`).
        width: the hidden layer's width.
        backend: ``"warp"`` or ``"torch"`` (the hash grid and the contraction).
    """

    def __init__(self, aabb: Optional[Sequence[float]] = None, *, contraction: Optional[str] = "inf",
                 n_levels: int = 5, n_features_per_level: int = 2, log2_hashmap_size: int = 17,
                 base_resolution: int = 16, max_resolution: float = 128, width: int = 16,
                 backend: str = "warp") -> None:
        super().__init__()
        self.aabb = check_aabb("aabb", aabb if aabb is not None else (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0))
        self.contraction = check_choice("contraction", contraction, CONTRACTIONS)
        self.width = check_int("width", width, ge=1)
        check_real("max_resolution", max_resolution, gt=0, finite=True)
        self.encoding = HashGridEncoding(n_levels, n_features_per_level, log2_hashmap_size, base_resolution,
                                         max_resolution=max_resolution)
        lo, hi = self.aabb[:3], self.aabb[3:]
        self.register_buffer("box_center", torch.tensor([(a + b) / 2 for a, b in zip(lo, hi)]), persistent=False)
        self.register_buffer("box_half", torch.tensor([(b - a) / 2 for a, b in zip(lo, hi)]), persistent=False)
        self.hidden = nn.Linear(self.encoding.n_output_dims, self.width)
        self.density_linear = nn.Linear(self.width, 1)
        self.ops = B.ops(backend)
        self.backend_changed()

    def backend_changed(self) -> None:
        self.encoding.backend = self.ops.name
        self._contract = contract_of(self.ops.name)

    def extra_repr(self) -> str:
        return f"aabb={self.aabb}, contraction={self.contraction!r}, width={self.width}, backend={self.backend}"

    def unit_positions(self, x: Tensor) -> Tensor:
        """``x [..., 3]`` in the hash grid's coordinates (``[0, 1]^3`` for the points it covers)."""
        v = (x - self.box_center.to(x.dtype)) / self.box_half.to(x.dtype)  # the box -> [-1, 1]^3
        if self.contraction is None:
            return (v + 1.0) * 0.5
        return contracted_unit(self._contract, v, self.contraction)

    def density(self, x: Tensor) -> Tensor:
        """``sigma [...]`` at ``x [..., 3]``."""
        if x.shape[-1] != 3:
            raise ValueError(f"x must have shape [..., 3], got {list(x.shape)}")
        lead = x.shape[:-1]
        u = self.unit_positions(x).reshape(-1, 3)
        enc = self.encoding
        inside = ((u >= 0) & (u <= 1)).all(dim=-1)
        u = torch.where(inside[:, None], u, torch.zeros_like(u))  # the grid never sees inf or NaN
        e = self.ops.hash_grid_encoding(u.contiguous(), enc.table, enc.base_resolution, enc.per_level_scale)
        h = self.density_linear(F.relu(self.hidden(e)))[:, 0]
        sigma = trunc_exp(h - 1.0) * inside.to(h.dtype)
        return sigma.reshape(lead)

    forward = density
