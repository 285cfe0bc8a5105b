"""A density-only MLP: the proposal sampler's networks (a :class:`~nerfkern.nerf.fields.DensityField`).

``gamma(x) = positional_encoding(x, pos_freqs)`` (``3 (2 pos_freqs + 1)`` values), then
``depth`` ReLU layers of ``width`` units and ``sigma = softplus(W h + b - 1)`` (as the NeRF
MLP's softplus density). The proposal sampler's defaults (2 x 32 units, ``pos_freqs=5``) give
2,177 parameters per network.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from nerfkern._checks import check_int

from .. import backend as B

__all__ = ["DensityMLP"]


class DensityMLP(B.UsesOps, nn.Module):
    """``sigma [...] >= 0`` at points ``x [..., 3]`` (module docstring).

    Args:
        depth: ReLU layers (>= 1).
        width: their width (>= 1).
        pos_freqs: positional-encoding frequencies ``L`` (>= 0).
        backend: ``"warp"`` (:func:`nerfkern.positional_encoding`) or ``"torch"``.
    """

    def __init__(self, depth: int = 2, width: int = 32, pos_freqs: int = 5, backend: str = "warp") -> None:
        super().__init__()
        self.depth = check_int("depth", depth, ge=1)
        self.width = check_int("width", width, ge=1)
        self.pos_freqs = check_int("pos_freqs", pos_freqs, ge=0)
        self.ops = B.ops(backend)
        dims = [3 * (2 * self.pos_freqs + 1)] + [self.width] * self.depth
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.density_linear = nn.Linear(self.width, 1)

    def extra_repr(self) -> str:
        return f"depth={self.depth}, width={self.width}, pos_freqs={self.pos_freqs}, backend={self.backend}"

    def density(self, x: Tensor) -> Tensor:
        """``sigma [...]`` at ``x [..., 3]``."""
        if x.shape[-1] != 3:
            raise ValueError(f"x must have shape [..., 3], got {list(x.shape)}")
        h = self.ops.positional_encoding(x, self.pos_freqs)
        for layer in self.linears:
            h = F.relu(layer(h))
        return F.softplus(self.density_linear(h)[..., 0] - 1.0)

    forward = density
