"""Segmented scans along rays and ``pack_info``, as torch custom ops over Warp kernels.

Names and signatures follow nerfacc 0.5 (``inclusive_sum(inputs, packed_info=None,
indices=None)``, ...). Layouts: batched ``inputs [..., n_samples]`` scanned along the last
dim, or packed ``inputs [n_samples]`` with ``packed_info`` int64 ``[n_rays, 2]`` or sorted
``indices`` int64 ``[n_samples]`` (the ray of each sample).
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from nerfkern import _validate as V
from nerfkern._launch import arr, launch, per_sample_like
from nerfkern.kernels import scan as K

__all__ = ["inclusive_sum", "exclusive_sum", "inclusive_prod", "exclusive_prod", "pack_info"]


def _n_rays(x: Tensor, packed_info: Tensor, stride: int) -> int:
    return x.shape[0] // stride if stride > 0 else packed_info.shape[0]


@torch.library.custom_op("nerfkern::scan_fwd", mutates_args=())
def _scan_fwd(inputs: Tensor, packed_info: Tensor, stride: int, prod: bool, exclusive: bool, covers_all: bool) -> Tensor:
    out = per_sample_like(inputs, covers_all)
    launch(K.scan_fwd_kernel, _n_rays(inputs, packed_info, stride),
           [arr(packed_info), stride, arr(inputs), int(prod), int(exclusive), arr(out)],
           inputs.device, inputs.shape[0])
    return out


@_scan_fwd.register_fake
def _(inputs, packed_info, stride, prod, exclusive, covers_all):
    return torch.empty_like(inputs)


@torch.library.custom_op("nerfkern::scan_bwd", mutates_args=())
def _scan_bwd(inputs: Tensor, outputs: Tensor, grad_outputs: Tensor, packed_info: Tensor, stride: int,
              prod: bool, exclusive: bool, covers_all: bool) -> Tensor:
    grad = per_sample_like(grad_outputs, covers_all)
    if not prod:  # sums do not read inputs/outputs: pass the gradient buffer as a stand-in
        inputs = outputs = grad_outputs
    launch(K.scan_bwd_kernel, _n_rays(grad_outputs, packed_info, stride),
           [arr(packed_info), stride, arr(inputs), arr(outputs), arr(grad_outputs), int(prod), int(exclusive),
            arr(grad)], grad_outputs.device, grad_outputs.shape[0])
    return grad


@_scan_bwd.register_fake
def _(inputs, outputs, grad_outputs, packed_info, stride, prod, exclusive, covers_all):
    return torch.empty_like(grad_outputs)


def _scan_setup(ctx, inputs, output):
    x, packed_info, stride, prod, exclusive, covers_all = inputs
    ctx.stride, ctx.prod, ctx.exclusive, ctx.covers_all = stride, prod, exclusive, covers_all
    if prod:
        ctx.save_for_backward(packed_info, x, output)
    else:
        ctx.save_for_backward(packed_info)


def _scan_backward(ctx, grad):
    if ctx.prod:
        packed_info, x, y = ctx.saved_tensors
    else:
        (packed_info,) = ctx.saved_tensors
        x = y = grad.new_empty(0)
    g = _scan_bwd(x, y, grad.contiguous(), packed_info, ctx.stride, ctx.prod, ctx.exclusive, ctx.covers_all)
    return g, None, None, None, None, None


_scan_fwd.register_autograd(_scan_backward, setup_context=_scan_setup)


def _scan(inputs: Tensor, packed_info: Optional[Tensor], indices: Optional[Tensor], prod: bool, exclusive: bool) -> Tensor:
    V.check_floats(inputs=inputs)
    layout = V.resolve_layout("inputs", inputs, packed_info, indices)
    flat = inputs.contiguous().reshape(-1)
    out = _scan_fwd(flat, layout.packed_info, layout.stride, prod, exclusive, layout.covers_all)
    return out.reshape(inputs.shape)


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


@torch.library.custom_op("nerfkern::pack_info", mutates_args=())
def _pack_info(ray_indices: Tensor, n_rays: int) -> Tensor:
    out = torch.empty((n_rays, 2), dtype=torch.int64, device=ray_indices.device)
    if n_rays > 0:
        # One thread per ray, two binary searches each: tiny work, never worth splitting.
        launch(K.pack_info_kernel, n_rays, [arr(ray_indices), arr(out)], ray_indices.device)
    return out


@_pack_info.register_fake
def _(ray_indices, n_rays):
    return ray_indices.new_empty((n_rays, 2))


def pack_info(ray_indices: Tensor, n_rays: Optional[int] = None) -> Tensor:
    """Convert sorted per-sample ``ray_indices`` to ``packed_info``.

    Args:
        ray_indices: int64 ``[n_samples]``, sorted (non-decreasing), values in ``[0, n_rays)``.
        n_rays: number of rays; inferred as ``ray_indices.max() + 1`` when None (a device sync).

    Returns:
        int64 ``[n_rays, 2]`` rows of (start, count); rays without samples get count 0.
        Not differentiable.

    Example:
        >>> pack_info(torch.tensor([0, 0, 2, 2, 2]), n_rays=4)
        tensor([[0, 2],
                [2, 0],
                [2, 3],
                [5, 0]])
    """
    V.check_tensor("ray_indices", ray_indices, dtype=torch.int64, dim=1)
    n_rays = V.check_ray_indices(ray_indices, ray_indices.shape[0], n_rays, ray_indices.device)
    return _pack_info(ray_indices.contiguous(), n_rays)
