"""Result types shared by the Warp ops and their reference twins (no Warp import here)."""

from typing import NamedTuple

from torch import Tensor


class RenderOutput(NamedTuple):
    """Outputs of ``volume_render`` (a tuple: ``colors, opacities, depths, weights = ...``)."""

    colors: Tensor
    """``[n_rays, 3]`` composited colour (background included when given)."""
    opacities: Tensor
    """``[n_rays, 1]`` accumulated opacity ``sum_i w_i``."""
    depths: Tensor
    """``[n_rays, 1]`` expected depth ``sum_i w_i (t_start_i + t_end_i) / 2`` (not divided by opacity)."""
    weights: Tensor
    """Per-sample weights ``w_i = T_i alpha_i``, shaped like ``sigmas``."""
