"""Fused Fourier positional encoding ``gamma(x)``, a torch custom op over a Warp kernel.

The plain torch version (the NeRF article's listing) builds ``2L + 1`` tensors and
concatenates them, and autograd saves the ``L`` scaled inputs of ``sin``/``cos`` for the
backward. The fused op writes the encoding once, saves only ``x`` and recomputes the
sines and cosines in its hand-written backward kernel.
"""

from __future__ import annotations

import torch
from torch import Tensor

from nerfkern import _checks as C
from nerfkern._launch import arr, empty_output, launch
from nerfkern._op import KernelOp
from nerfkern.kernels import encoding as K

__all__ = ["positional_encoding", "encoding_dim"]


def encoding_dim(in_dim: int, num_freqs: int, include_input: bool = True) -> int:
    """Width of :func:`positional_encoding`'s output: ``in_dim * (2 * num_freqs + include_input)``."""
    return in_dim * (2 * num_freqs + int(bool(include_input)))


def _work(n_points: int, dim: int, num_freqs: int) -> int:
    # the launcher splits a CPU launch above MIN_SAMPLES_PER_CHUNK "samples" per chunk; one
    # coordinate-frequency pair costs about as much as one compositing sample (bench/README.md)
    return n_points * dim * max(num_freqs, 1)


# float32 is computed in float64 and rounded once: one exact anchor per 16 octaves keeps the
# recurrence error below 2e-11; float64 re-anchors every 3 octaves (error <= 2e-15).
_ANCHOR_EVERY = {torch.float32: 16, torch.float64: 3}


def _threads(n: int, dim: int) -> int:
    # the kernels run three flat input elements per thread
    return (n * dim + 2) // 3


def _launch_fwd(x: Tensor, out: Tensor, num_freqs: int, include_input: bool) -> None:
    n, dim = x.shape
    args = [arr(x.reshape(-1)), dim, num_freqs, int(include_input), _ANCHOR_EVERY[x.dtype], arr(out.reshape(-1))]
    launch(K.positional_encoding_fwd_kernel, _threads(n, dim), args, x.device, _work(n, dim, num_freqs))


def _launch_bwd(x: Tensor, grad_out: Tensor, grad_x: Tensor, num_freqs: int, include_input: bool) -> None:
    n, dim = x.shape
    args = [arr(x.reshape(-1)), arr(grad_out.reshape(-1)), dim, num_freqs, int(include_input), _ANCHOR_EVERY[x.dtype],
            arr(grad_x.reshape(-1))]
    launch(K.positional_encoding_bwd_kernel, _threads(n, dim), args, x.device, _work(n, dim, num_freqs))


def _encoding_forward(x: Tensor, num_freqs: int, include_input: bool) -> Tensor:
    out = empty_output((x.shape[0], encoding_dim(x.shape[1], num_freqs, include_input)), x.dtype, x.device)
    _launch_fwd(x, out, num_freqs, include_input)
    return out


def _encoding_backward(saved, grads, needs) -> dict:
    grad_x = torch.empty_like(saved.x)
    _launch_bwd(saved.x, grads.out, grad_x, saved.num_freqs, saved.include_input)
    return {"x": grad_x}


_positional_encoding = KernelOp("positional_encoding", _encoding_forward, outputs=("out",),
                                backward=_encoding_backward, differentiable=("x",), save=("x",))


def _check_encoding_args(x, num_freqs, include_input) -> None:
    C.check_floats(x=x)
    if x.dim() < 1 or x.shape[-1] < 1:
        raise ValueError(f"x must have shape [..., D] with D >= 1, got {list(x.shape)}")
    C.check_int("num_freqs", num_freqs, ge=0, le=60)  # 2^k x must stay finite
    C.check_bool("include_input", include_input)
    if num_freqs == 0 and not include_input:
        raise ValueError("num_freqs=0 with include_input=False gives an empty encoding")
    if x.numel() // x.shape[-1] * encoding_dim(x.shape[-1], num_freqs, include_input) > 2**31 - 1:
        raise ValueError("positional_encoding output would exceed 2**31 - 1 elements; encode in chunks")


def positional_encoding(x: Tensor, num_freqs: int, include_input: bool = True) -> Tensor:
    """Fourier positional encoding ``gamma(x)`` of NeRF, fused into one kernel (and one backward).

    For every coordinate ``x_d`` (``d < D``) and frequency ``k < L = num_freqs``::

        gamma(x) = [x,  sin(2^0 pi x), cos(2^0 pi x),  sin(2^1 pi x), cos(2^1 pi x),  ...,
                        sin(2^{L-1} pi x), cos(2^{L-1} pi x)]

    where each entry is a block of ``D`` values (all coordinates of one function), the
    raw ``x`` block only when ``include_input``. ``L = 10`` on 3-D positions gives 63
    values, ``L = 4`` on directions 27.

    The sines and cosines are evaluated in float64 after an exact argument reduction
    (``2^k x mod 2``) and rounded once, so they are accurate for every ``k``: float32
    results agree with the float64 encoding of the same float32 inputs to one float32
    rounding (bound 6e-8 absolute; measured 3.0e-8 over ``|x| <= 4``, ``L = 16``), float64
    results to 2e-15. The naive float32 ``sin(2^k * pi * x)`` errs by about one ulp of
    ``2^k pi |x|`` (4e-4 at ``k = 9``, ``|x| <= 4``; 0.03 at ``k = 15``).

    Args:
        x: ``[..., D]`` float32 or float64, cpu or cuda (any strides). Differentiable.
        num_freqs: ``L``, an int in ``[0, 60]``.
        include_input: prepend the raw ``x`` block.

    Returns:
        ``[..., D * (2L + 1)]`` (``[..., D * 2L]`` without the input), dtype and device of ``x``.
        First derivatives flow back to ``x`` through a hand-written backward kernel (no
        second derivatives).

    Example:
        >>> x = torch.tensor([[0.25, -1.0]], dtype=torch.float64)
        >>> g = positional_encoding(x, 2)
        >>> g.shape
        torch.Size([1, 10])
        >>> [round(v, 6) + 0.0 for v in g[0].tolist()]
        [0.25, -1.0, 0.707107, 0.0, 0.707107, -1.0, 1.0, 0.0, 0.0, 1.0]
    """
    _check_encoding_args(x, num_freqs, include_input)
    lead = x.shape[:-1]
    dim = x.shape[-1]
    flat = x.contiguous().reshape(-1, dim)
    out = _positional_encoding(flat, num_freqs, include_input)
    return out.reshape(*lead, out.shape[-1])
