"""Scene contraction (Mip-NeRF 360, nerfstudio's ``SceneContraction``), a torch custom op over
Warp kernels, and nerfstudio's module wrapper."""

from __future__ import annotations

import math

from torch import Tensor, nn

from nerfkern import _checks as C
from nerfkern._launch import arr, empty_output, launch_elementwise
from nerfkern._op import KernelOp
from nerfkern.kernels import contraction as K

__all__ = ["contract", "SceneContraction"]


def _forward(x: Tensor, inf_norm: int) -> Tensor:
    out = empty_output(x.shape, x.dtype, x.device)
    launch_elementwise(K.contract_fwd_kernel, x.shape[0], [arr(x, vec=3), inf_norm, arr(out, vec=3)], x.device)
    return out


def _backward(saved, grads, needs) -> dict:
    x = saved.x
    grad = empty_output(x.shape, x.dtype, x.device)
    launch_elementwise(K.contract_bwd_kernel, x.shape[0],
                       [arr(x, vec=3), arr(grads.out, vec=3), saved.inf_norm, arr(grad, vec=3)], x.device)
    return {"x": grad}


_contract = KernelOp("contract", _forward, outputs=("out",), backward=_backward, differentiable=("x",), save=("x",))


def check_order(order) -> bool:
    """Validate a contraction's ``order`` (``float("inf")``, ``2`` or ``None``, the L2 norm as in
    ``torch.linalg.norm``); returns whether it is the L-inf norm."""
    if order is None:
        return False
    value = C.check_real("order", order)
    if value == math.inf:
        return True
    if value == 2.0:
        return False
    raise ValueError(f"order must be float('inf') (L-inf norm) or 2 (L2 norm), got {order!r}")


def contract(x: Tensor, order=float("inf")) -> Tensor:
    """Mip-NeRF 360's scene contraction of points ``x [..., 3]`` (nerfstudio's ``SceneContraction``)::

        contract(x) = x                         if |x| < 1
                      (2 - 1/|x|) x / |x|       otherwise

    with ``|x|`` the L-inf norm ``max_k |x_k|`` (``order=float("inf")``, the default, as
    nerfacto uses it: the contracted space is the cube ``[-2, 2]^3``) or the L2 norm
    (``order=2`` or ``None``: the ball of radius 2). The output lies in that cube or ball
    (on its boundary only for infinite inputs, and where rounding reaches it).

    Gradients: the Jacobian is the identity inside the unit ball and
    ``r (2 - r) I - 2 r (1 - r) (x/|x|) g^T`` outside (``r = 1/|x|``, ``g`` the norm's gradient),
    continuous across ``|x| = 1``. Where coordinates tie for the L-inf norm (``|x_0| = |x_1| =
    max``) the norm is not differentiable; its gradient is taken as the mean of the tied
    coordinates' one-sided gradients, ``sum_{k tied} sign(x_k) e_k / #tied`` (torch's subgradient
    of ``amax`` and ``vector_norm(ord=inf)``, so nerfstudio's autograd gives the same).

    Huge and infinite inputs: a point with an infinite coordinate maps to the boundary point
    ``2 v / |v|`` with ``v = sign(x)`` on its infinite coordinates and 0 elsewhere (the limit
    along the ray to it; ``(inf, 5, 0) -> (2, 0, 0)``), with gradient 0; an L2 norm whose square
    overflows is computed rescaled. No finite or infinite input gives NaN (NaN inputs give
    unspecified values). float32 results are within ``2^-21 * 2`` of the float64 values of
    the same inputs.

    Args:
        x: ``[..., 3]`` float32 or float64, cpu or cuda, any leading shape (zero points
            allowed). Differentiable.
        order: ``float("inf")`` or ``2`` (``None``: 2).

    Returns:
        ``[..., 3]``, dtype and device of ``x``.

    Example:
        >>> x = torch.tensor([[0.5, 0.0, 0.0], [4.0, 2.0, 0.0], [float("inf"), 1.0, 0.0]], dtype=torch.float64)
        >>> contract(x).tolist()
        [[0.5, 0.0, 0.0], [1.75, 0.875, 0.0], [2.0, 0.0, 0.0]]
        >>> contract(torch.tensor([[0.0, -2.0, 0.0], [3.0, 4.0, 0.0]], dtype=torch.float64), order=2).tolist()[0]
        [0.0, -1.5, 0.0]
    """
    C.check_floats(x=x)
    if x.dim() < 1 or x.shape[-1] != 3:
        raise ValueError(f"x must have shape [..., 3], got {C.shape_str(x)}")
    inf_norm = check_order(order)
    shape = x.shape
    flat = x.reshape(-1, 3).contiguous()
    if flat.shape[0] > C.INT32_MAX:
        raise ValueError("contract: x has more than 2**31 - 1 points; contract in chunks")
    return _contract(flat, int(inf_norm)).reshape(shape)


class SceneContraction(nn.Module):
    """nerfstudio's ``SceneContraction(order=None)`` on :func:`contract`: ``order=None`` (the
    default, as in nerfstudio: the L2 norm, the ball of radius 2), ``2``, or ``float("inf")``
    (nerfacto's, the cube ``[-2, 2]^3``). ``forward(positions [..., 3])`` returns the contracted
    positions. (nerfstudio's module also contracts ``Gaussians``; this one takes tensors only.)

    Example:
        >>> SceneContraction(order=float("inf"))(torch.tensor([[4.0, 2.0, 0.0]])).tolist()
        [[1.75, 0.875, 0.0]]
    """

    def __init__(self, order=None) -> None:
        super().__init__()
        check_order(order)
        self.order = order

    def forward(self, positions: Tensor) -> Tensor:
        return contract(positions, self.order)

    def extra_repr(self) -> str:
        return f"order={self.order!r}"
