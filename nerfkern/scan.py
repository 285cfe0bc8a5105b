"""Segmented scans along rays, as torch custom ops over Warp kernels.

Names and signatures follow nerfacc 0.5 (``inclusive_sum(inputs, packed_info=None,
indices=None)``, ...). Layouts: batched ``inputs [..., n_samples]`` scanned along the last
dim, or packed ``inputs [n_samples]`` with ``packed_info`` int64 ``[n_rays, 2]`` or sorted
``indices`` int64 ``[n_samples]`` (the ray of each sample).
"""

from __future__ import annotations

from typing import Optional

from torch import Tensor

from nerfkern import _checks as C
from nerfkern._launch import arr, launch, per_sample_like
from nerfkern._op import KernelOp
from nerfkern.kernels import scan as K
from nerfkern.pack import Layout, n_rays, resolve_layout

__all__ = ["inclusive_sum", "exclusive_sum", "inclusive_prod", "exclusive_prod"]


def _scan_forward(inputs: Tensor, packed_info: Tensor, stride: int, prod: bool, exclusive: bool,
                  covers_all: bool) -> Tensor:
    out = per_sample_like(inputs, covers_all)
    launch(K.scan_fwd_kernel, n_rays(inputs, packed_info, stride),
           [arr(packed_info), stride, arr(inputs), int(prod), int(exclusive), arr(out)],
           inputs.device, inputs.shape[0])
    return out


def _scan_backward(saved, grads, needs) -> dict:
    g = grads.outputs
    grad = per_sample_like(g, saved.covers_all)
    # sums read neither inputs nor outputs: the cotangent stands in for both
    x, y = (saved.inputs, saved.outputs) if saved.prod else (g, g)
    launch(K.scan_bwd_kernel, n_rays(g, saved.packed_info, saved.stride),
           [arr(saved.packed_info), saved.stride, arr(x), arr(y), arr(g), int(saved.prod), int(saved.exclusive),
            arr(grad)], g.device, g.shape[0])
    return {"inputs": grad}


# Two ops over the same kernels: a product's backward reads its inputs and outputs, a sum's
# reads neither (so the sum op keeps nothing alive).
_scan_sum = KernelOp("scan_sum", _scan_forward, outputs=("outputs",), backward=_scan_backward,
                     differentiable=("inputs",), save=("packed_info",))
_scan_prod = KernelOp("scan_prod", _scan_forward, outputs=("outputs",), backward=_scan_backward,
                      differentiable=("inputs",), save=("inputs", "outputs", "packed_info"))


def segment_scan(x: Tensor, layout: Layout, prod: bool, exclusive: bool) -> Tensor:
    """Scan along rays of a per-sample tensor whose layout is already resolved (and checked)."""
    op = _scan_prod if prod else _scan_sum
    flat = x.contiguous().reshape(-1)
    return op(flat, layout.packed_info, layout.stride, prod, exclusive, layout.covers_all).reshape(x.shape)


def exclusive_scan(x: Tensor, layout: Layout, prod: bool) -> Tensor:
    """Exclusive sum or product along rays (see :func:`segment_scan`)."""
    return segment_scan(x, layout, prod, exclusive=True)


def _scan(inputs: Tensor, packed_info: Optional[Tensor], indices: Optional[Tensor], prod: bool, exclusive: bool) -> Tensor:
    C.check_floats(inputs=inputs)
    checks = C.ValueChecks()
    layout = resolve_layout("inputs", inputs, packed_info, indices, checks=checks)
    checks.run()
    return segment_scan(inputs, layout, prod, exclusive)


def inclusive_sum(inputs: Tensor, packed_info: Optional[Tensor] = None, indices: Optional[Tensor] = None) -> Tensor:
    """Inclusive sum along each ray: ``y_i = sum_{j<=i} x_j``.

    Args:
        inputs: float32/float64, batched ``[..., n_samples]`` (scanned along the last dim)
            or packed ``[n_samples]``. Differentiable.
        packed_info: int64 ``[n_rays, 2]`` rows of (start, count), for packed inputs.
        indices: sorted int64 ``[n_samples]`` ray index of each sample, for packed inputs.

    Returns:
        Tensor of the shape and dtype of ``inputs``.

    Example:
        >>> x = torch.tensor([1., 2., 3., 4., 5., 6., 7., 8., 9.])
        >>> inclusive_sum(x, torch.tensor([[0, 2], [2, 3], [5, 4]]))
        tensor([ 1.,  3.,  3.,  7., 12.,  6., 13., 21., 30.])
    """
    return _scan(inputs, packed_info, indices, prod=False, exclusive=False)


def exclusive_sum(inputs: Tensor, packed_info: Optional[Tensor] = None, indices: Optional[Tensor] = None) -> Tensor:
    """Exclusive sum along each ray: ``y_i = sum_{j<i} x_j`` (``y_0 = 0``).

    Shapes, dtypes and layouts as :func:`inclusive_sum`; differentiable in ``inputs``.

    Example:
        >>> x = torch.tensor([1., 2., 3., 4., 5., 6., 7., 8., 9.])
        >>> exclusive_sum(x, torch.tensor([[0, 2], [2, 3], [5, 4]]))
        tensor([ 0.,  1.,  0.,  3.,  7.,  0.,  6., 13., 21.])
    """
    return _scan(inputs, packed_info, indices, prod=False, exclusive=True)


def inclusive_prod(inputs: Tensor, packed_info: Optional[Tensor] = None, indices: Optional[Tensor] = None) -> Tensor:
    """Inclusive product along each ray: ``y_i = prod_{j<=i} x_j``.

    Shapes, dtypes and layouts as :func:`inclusive_sum`; differentiable in ``inputs``, with a
    backward that never divides by the input (exact where an input is 0).

    Example:
        >>> x = torch.tensor([1., 2., 3., 4., 5., 6., 7., 8., 9.])
        >>> inclusive_prod(x, torch.tensor([[0, 2], [2, 3], [5, 4]]))
        tensor([1.0000e+00, 2.0000e+00, 3.0000e+00, 1.2000e+01, 6.0000e+01, 6.0000e+00,
                4.2000e+01, 3.3600e+02, 3.0240e+03])
    """
    return _scan(inputs, packed_info, indices, prod=True, exclusive=False)


def exclusive_prod(inputs: Tensor, packed_info: Optional[Tensor] = None, indices: Optional[Tensor] = None) -> Tensor:
    """Exclusive product along each ray: ``y_i = prod_{j<i} x_j`` (``y_0 = 1``).

    Shapes, dtypes and layouts as :func:`inclusive_sum`; differentiable in ``inputs``, with a
    backward that never divides by the input (exact where an input is 0).

    Example:
        >>> x = torch.tensor([1., 2., 3., 4., 5., 6., 7., 8., 9.])
        >>> exclusive_prod(x, torch.tensor([[0, 2], [2, 3], [5, 4]]))
        tensor([  1.,   1.,   1.,   3.,  12.,   1.,   6.,  42., 336.])
    """
    return _scan(inputs, packed_info, indices, prod=True, exclusive=True)
