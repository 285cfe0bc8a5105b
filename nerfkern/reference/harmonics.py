"""Reference twin of the spherical-harmonics encoding (pure torch, no Warp, no validation)."""

from __future__ import annotations

import torch
from torch import Tensor


def spherical_harmonics_encoding(dirs: Tensor, degree: int) -> Tensor:
    """Twin: tiny-cuda-nn's real SH polynomials ``Y_0 .. Y_{degree^2 - 1}`` of ``(x, y, z)``,
    stacked along the last dim (see :func:`nerfkern.spherical_harmonics_encoding`).

    Args:
        dirs: ``[N, 3]`` float tensor (not renormalised). Differentiable.
        degree: 1..4.

    Returns:
        ``[N, degree**2]``.
    """
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, 0.28209479177387814)]
    if degree > 1:
        out += [-0.4886025119029199 * y, 0.4886025119029199 * z, -0.4886025119029199 * x]
    if degree > 2:
        x2, y2, z2 = x * x, y * y, z * z
        out += [1.0925484305920792 * (x * y), -1.0925484305920792 * (y * z),
                0.94617469575756 * z2 - 0.31539156525252, -1.0925484305920792 * (x * z),
                0.5462742152960396 * x2 - 0.5462742152960396 * y2]
        if degree > 3:
            out += [0.5900435899266435 * y * (-3.0 * x2 + y2), 2.8906114426405543 * (x * y) * z,
                    0.4570457994644657 * y * (1.0 - 5.0 * z2), 0.3731763325901154 * z * (5.0 * z2 - 3.0),
                    0.4570457994644657 * x * (1.0 - 5.0 * z2), 1.4453057213202771 * z * (x2 - y2),
                    0.5900435899266435 * x * (-x2 + 3.0 * y2)]
    return torch.stack(out, -1)
