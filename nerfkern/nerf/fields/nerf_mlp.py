"""The canonical NeRF MLP (Mildenhall et al. 2020), with width, depth and skips configurable.

Architecture (defaults: the paper's, 595,844 trainable parameters)::

    gamma(x)  = positional_encoding(x, L_pos=10)              63 values for 3-D points
    gamma(d)  = positional_encoding(d / |d|, L_dir=4)         27 values
    h_0 = relu(W_0 gamma(x))
    h_i = relu(W_i h_{i-1})                 for i = 1 .. depth-1, except that a layer
                                            listed in ``skips`` has its output
                                            concatenated with gamma(x): the next layer
                                            reads [gamma(x), h_i]  (the paper: skips=(4,),
                                            so the sixth layer's input is 63 + 256 wide)
    sigma  = act(W_sigma h)                 view-independent density >= 0 (ReLU, or softplus)
    f      = W_f h                          256-d feature (no activation)
    c      = sigmoid(W_c2 relu(W_c1 [f, gamma(d)]))   128-unit colour head

The article's listing sizes the widened layer by ``i in skip_layers`` but concatenates
after layer ``i``, so the widened layer is one too early and its forward raises a shape
error; here the layer after a skip is the one that is widened (as in the original code).

The direction enters only the colour head, and through a linear layer: the product
``W_c1 [f, gamma(d)] = W_c1[:, :256] f + W_c1[:, 256:] gamma(d)`` is evaluated as written
on the right, so ``gamma(d)`` and its projection are computed once per ray (directions
``[..., 1, 3]`` broadcast over the samples) instead of once per sample. Same parameters,
same function, less work.
"""

from __future__ import annotations

from typing import Sequence, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from nerfkern._checks import check_bool, check_choice, check_int

from .. import backend as B
from ..config import DENSITY_ACTIVATIONS
from ..runtime import native_bf16

__all__ = ["NeRFMLP", "DENSITY_ACTIVATIONS"]


class NeRFMLP(B.UsesOps, nn.Module):
    """NeRF's radiance-field MLP: ``(x, d) -> (rgb, sigma)``.

    Args:
        depth: number of trunk layers (8).
        width: trunk width (256).
        skips: trunk layers (0-based) whose output is concatenated with ``gamma(x)``
            before the next layer (``(4,)``: the sixth layer reads ``[gamma(x), h_4]``).
            Each must be in ``[0, depth - 2]``.
        pos_freqs: ``L`` for positions (10 -> 63 values with the raw input).
        dir_freqs: ``L`` for directions (4 -> 27 values).
        color_width: width of the colour head's hidden layer (default ``width // 2``).
        density_activation: ``"relu"`` (the paper) or ``"softplus"`` (``softplus(raw - 1)``,
            as Mip-NeRF: smooth, never stuck at zero gradient, starts near-transparent).
        backend: ``"warp"`` (the fused :func:`nerfkern.positional_encoding`) or
            ``"torch"`` (its twin in :mod:`nerfkern.reference`), from
            :func:`nerfkern.nerf.backend.ops` (switched with
            :func:`~nerfkern.nerf.backend.set_backend`).
        autocast_bf16: run the linear layers under bfloat16 autocast (float32 inputs on
            cpu/cuda); the outputs are float32. ``"auto"``: only on a device that multiplies
            bfloat16 natively (:func:`nerfkern.nerf.runtime.native_bf16`), float32 elsewhere.
        in_dim, dir_dim: coordinate dims of points and directions (3).

    Shapes: :meth:`forward` takes points ``x [..., in_dim]`` and directions
    ``d [..., dir_dim]`` whose leading dims broadcast against ``x``'s (e.g. ``x [R, S, 3]``
    with ``d [R, 1, 3]``); it returns ``rgb [..., 3]`` in ``(0, 1)`` and ``sigma [...]``
    ``>= 0`` over ``x``'s leading dims. Directions are normalised inside.
    """

    def __init__(
        self,
        depth: int = 8,
        width: int = 256,
        skips: Sequence[int] = (4,),
        pos_freqs: int = 10,
        dir_freqs: int = 4,
        color_width: int | None = None,
        density_activation: str = "relu",
        backend: str = "warp",
        in_dim: int = 3,
        dir_dim: int = 3,
        autocast_bf16: Union[bool, str] = False,
    ) -> None:
        super().__init__()
        self.depth = check_int("depth", depth, ge=1)
        self.width = check_int("width", width, ge=1)
        self.pos_freqs = check_int("pos_freqs", pos_freqs, ge=0)
        self.dir_freqs = check_int("dir_freqs", dir_freqs, ge=0)
        self.in_dim = check_int("in_dim", in_dim, ge=1)
        self.dir_dim = check_int("dir_dim", dir_dim, ge=1)
        self.color_width = self.width // 2 if color_width is None else check_int("color_width", color_width, ge=1)
        if self.color_width < 1:
            raise ValueError(f"color_width must be >= 1 (width // 2 is 0 for width={width}); pass color_width")
        if isinstance(skips, (str, bytes)) or not isinstance(skips, Sequence):
            raise TypeError(f"skips must be a sequence of ints, got {type(skips).__name__}")
        skips = tuple(check_int(f"skips[{k}]", s, ge=0) for k, s in enumerate(skips))
        for s in skips:
            if s > self.depth - 2:
                raise ValueError(f"skip layer {s} has no next trunk layer to feed (depth={self.depth}): "
                                 f"skips must lie in [0, {self.depth - 2}]")
        self.skips = tuple(sorted(set(skips)))
        self.density_activation = check_choice("density_activation", density_activation, DENSITY_ACTIVATIONS)
        self.ops = B.ops(backend)
        self.autocast_bf16 = check_choice("autocast_bf16", autocast_bf16, (True, False, "auto"))

        self.pos_dim = self.in_dim * (2 * self.pos_freqs + 1)
        self.dir_enc_dim = self.dir_dim * (2 * self.dir_freqs + 1)
        layers = [nn.Linear(self.pos_dim, self.width)]
        for i in range(1, self.depth):
            extra = self.pos_dim if (i - 1) in self.skips else 0
            layers.append(nn.Linear(self.width + extra, self.width))
        self.pts_linears = nn.ModuleList(layers)
        self.density_linear = nn.Linear(self.width, 1)
        self.feature_linear = nn.Linear(self.width, self.width)
        self.color_hidden = nn.Linear(self.width + self.dir_enc_dim, self.color_width)
        self.color_out = nn.Linear(self.color_width, 3)

    def extra_repr(self) -> str:
        return (f"depth={self.depth}, width={self.width}, skips={self.skips}, pos_freqs={self.pos_freqs}, "
                f"dir_freqs={self.dir_freqs}, density={self.density_activation}, backend={self.backend}")

    def density_from_features(self, h: Tensor) -> Tensor:
        raw = self.density_linear(h)[..., 0]
        if self.density_activation == "relu":
            return F.relu(raw)
        return F.softplus(raw - 1.0)

    def forward(self, x: Tensor, d: Tensor) -> Tuple[Tensor, Tensor]:
        """``rgb [..., 3]`` and ``sigma [...]`` at points ``x [..., 3]`` seen along ``d``."""
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"x must have shape [..., {self.in_dim}], got {list(x.shape)}")
        if d.shape[-1] != self.dir_dim:
            raise ValueError(f"d must have shape [..., {self.dir_dim}], got {list(d.shape)}")
        d_unit = d / torch.linalg.vector_norm(d, dim=-1, keepdim=True).clamp_min(1e-12)
        gx = self.ops.positional_encoding(x, self.pos_freqs)
        gd = self.ops.positional_encoding(d_unit, self.dir_freqs)
        if self._autocast(x):
            with torch.autocast(x.device.type, dtype=torch.bfloat16):
                # cast once: else every layer (and the skip's cat, which promotes) casts again
                rgb, sigma = self._heads(gx.to(torch.bfloat16), gd.to(torch.bfloat16))
            return rgb.float(), sigma.float()
        return self._heads(gx, gd)

    def _autocast(self, x: Tensor) -> bool:
        if self.autocast_bf16 is False or x.device.type not in ("cpu", "cuda") or x.dtype != torch.float32:
            return False
        return self.autocast_bf16 is True or native_bf16(x.device)

    def density(self, x: Tensor) -> Tensor:
        """``sigma [...]`` at points ``x [..., 3]``: the trunk and the density head of
        :meth:`forward` only (no colour head, no directions), e.g. to update an occupancy grid
        or to test visibility; equal to :meth:`forward`'s ``sigma``."""
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"x must have shape [..., {self.in_dim}], got {list(x.shape)}")
        gx = self.ops.positional_encoding(x, self.pos_freqs)
        if self._autocast(x):
            with torch.autocast(x.device.type, dtype=torch.bfloat16):
                return self.density_from_features(self._trunk(gx.to(torch.bfloat16))).float()
        return self.density_from_features(self._trunk(gx))

    def _trunk(self, gx: Tensor) -> Tensor:
        h = gx
        for i, layer in enumerate(self.pts_linears):
            h = F.relu(layer(h))
            if i in self.skips:
                h = torch.cat([gx, h], dim=-1)
        return h

    def _heads(self, gx: Tensor, gd: Tensor) -> Tuple[Tensor, Tensor]:
        h = gx
        for i, layer in enumerate(self.pts_linears):
            h = F.relu(layer(h))
            if i in self.skips:
                h = torch.cat([gx, h], dim=-1)
        sigma = self.density_from_features(h)
        feature = self.feature_linear(h)
        w = self.color_hidden.weight
        # W [f, gamma(d)] + b == W_f f + (W_d gamma(d) + b), the direction term once per ray
        dir_term = F.linear(gd, w[:, self.width:], self.color_hidden.bias)
        hidden = F.relu(F.linear(feature, w[:, : self.width]) + dir_term)
        rgb = torch.sigmoid(self.color_out(hidden))
        return rgb, sigma
