"""Real spherical-harmonics encoding of directions (tiny-cuda-nn's basis), a torch custom op over
Warp kernels."""

from __future__ import annotations

from torch import Tensor

from nerfkern import _checks as C
from nerfkern._launch import arr, empty_output, launch
from nerfkern._op import KernelOp
from nerfkern.kernels import harmonics as K

__all__ = ["spherical_harmonics_encoding"]


def _forward(dirs: Tensor, degree: int) -> Tensor:
    n = dirs.shape[0]
    out = empty_output((n, degree * degree), dirs.dtype, dirs.device)
    launch(K.spherical_harmonics_encoding_fwd_kernel, n, [arr(dirs.reshape(-1)), degree, arr(out.reshape(-1))],
           dirs.device, n * degree)
    return out


def _backward(saved, grads, needs) -> dict:
    dirs = saved.dirs
    grad = empty_output(dirs.shape, dirs.dtype, dirs.device)
    launch(K.spherical_harmonics_encoding_bwd_kernel, dirs.shape[0],
           [arr(dirs.reshape(-1)), arr(grads.out.reshape(-1)), saved.degree, arr(grad.reshape(-1))], dirs.device,
           dirs.shape[0] * saved.degree)
    return {"dirs": grad}


_spherical_harmonics = KernelOp("spherical_harmonics_encoding", _forward, outputs=("out",), backward=_backward,
                                differentiable=("dirs",), save=("dirs",))


def spherical_harmonics_encoding(dirs: Tensor, degree: int) -> Tensor:
    """Real spherical harmonics of directions up to ``degree`` bands, ``[N, 3] -> [N, degree**2]``.

    tiny-cuda-nn's basis and signs (also Instant-NGP's and, on unit vectors, 3D Gaussian
    Splatting's ``eval_sh``), as polynomials in ``(x, y, z)``::

        Y0 = 0.28209479177387814,
        Y1..3 = 0.4886025119029199 (-y, z, -x),
        Y4..8 = 1.0925484305920792 xy, -1.0925484305920792 yz, 0.94617469575756 z^2 - 0.31539156525252,
                -1.0925484305920792 xz, 0.5462742152960396 (x^2 - y^2),
        Y9..15 = 0.5900435899266435 y (-3x^2 + y^2), 2.8906114426405543 xyz,
                 0.4570457994644657 y (1 - 5z^2), 0.3731763325901154 z (5z^2 - 3),
                 0.4570457994644657 x (1 - 5z^2), 1.4453057213202771 z (x^2 - y^2),
                 0.5900435899266435 x (-x^2 + 3y^2)

    The constants are the closed forms (``1 / (2 sqrt(pi))``, ``sqrt(3) / (2 sqrt(pi))``, ...)
    correctly rounded to float64. ``out[:, k] = Y_k(dirs)`` for ``k < degree**2``. The directions are not renormalised: pass
    unit vectors (off the sphere the values are these polynomials, and so are the
    gradients). Computed in the input's dtype: float32 results are within
    ``2^-21 max(1, max_k |Y_k|)`` of the float64 values of the same inputs (measured 1.9e-7
    on unit vectors), float32 gradients within ``2^-20 sum_k |g_k|`` on unit vectors
    (measured 2.3e-7).

    Args:
        dirs: ``[N, 3]`` float32 or float64, cpu or cuda. Differentiable (first derivatives,
            the exact partials of the polynomials above).
        degree: number of bands, an int in ``1..4`` (1, 4, 9 or 16 outputs).

    Returns:
        ``[N, degree**2]``, dtype and device of ``dirs``.

    Example:
        >>> d = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
        >>> [round(v, 6) + 0.0 for v in spherical_harmonics_encoding(d, 2)[0].tolist()]
        [0.282095, 0.0, 0.488603, 0.0]
    """
    C.check_floats(dirs=dirs)
    if dirs.dim() != 2 or dirs.shape[1] != 3:
        raise ValueError(f"dirs must have shape [N, 3], got {C.shape_str(dirs)}")
    degree = C.check_int("degree", degree, ge=1, le=4)
    if dirs.shape[0] * degree * degree > C.INT32_MAX:
        raise ValueError("spherical_harmonics_encoding output would exceed 2**31 - 1 elements; encode in chunks")
    return _spherical_harmonics(dirs.contiguous(), degree)
