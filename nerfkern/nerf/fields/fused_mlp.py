"""Small bias-free ReLU MLPs as one autograd node: :func:`relu_mlp`.

For rows ``x_1 [N, K_1], ..., x_p [N, K_p]`` (the parts of the first layer's input, as
:class:`~nerfkern.nerf.fields.NGPField`'s colour network reads ``[h, s(d)]``), a first weight
``W_0 [H_0, K_1 + ... + K_p]`` split by columns into ``W_0 = [W_0^1, ..., W_0^p]``, and
weights ``W_1 [H_1, H_0], ..., W_n [H_n, H_{n-1}]``::

    z_0 = (x_1 W_0^1^T + x_2 W_0^2^T) + ...        (the parts' products added left to right)
    z_i = relu(z_{i-1}) W_i^T                      i = 1..n
    y   = z_n, or sigmoid(z_n)                     (``sigmoid=True``)

which is ``nn.Sequential(Linear, ReLU, Linear, ...)`` with ``bias=False`` layers (and
``F.linear`` of each part, summed, for a split first layer). The forward applies each ReLU and
the sigmoid in place on the product it just computed; the backward masks each gradient in
place (``threshold_backward`` into its own buffer) and computes the weight and input gradients
with the same matrix products, operands and layouts as torch's autograd of those modules, so
the outputs and every gradient are bitwise those of the modules (the tests check this in
float32 and float64). First derivatives only: a double backward raises.

``given``: the hidden activations ``relu(z_0), ..., relu(z_{n-1})`` and the output ``y``
computed already (without gradients) from the same inputs and weights: the forward then
returns ``y`` as it is and the backward uses them; nothing of the forward is computed again.
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

__all__ = ["relu_mlp", "relu_mlp_with_hidden"]

_threshold_backward_ = torch.ops.aten.threshold_backward.grad_input
_sigmoid_backward = torch.ops.aten.sigmoid_backward


def _parts(w: Tensor, widths: Sequence[int]) -> Tuple[Tensor, ...]:
    if len(widths) == 1:
        return (w,)
    out, c = [], 0
    for k in widths:
        out.append(w[:, c:c + k])
        c += k
    return tuple(out)


def _grad_weight(g: Tensor, x: Tensor, w: Tensor) -> Tensor:
    """The gradient of ``w`` where ``y = x.mm(w.t())`` and ``g = dL/dy``: torch's ``mm``
    backward for its second operand ``w.t()`` (which picks the product by that operand's
    layout), transposed back."""
    m2 = w.t()
    if m2.stride(0) == 1 and m2.stride(1) == m2.size(0):  # w contiguous: m2 column-major
        return g.t().mm(x)
    return x.t().mm(g).t()


def _grad_input(g: Tensor, x: Tensor, w: Tensor) -> Tensor:
    """The gradient of ``x`` where ``y = x.mm(w.t())``: torch's ``mm`` backward for its first
    operand (by ``x``'s layout)."""
    if x.stride(0) == 1 and x.stride(1) == x.size(0):  # x column-major
        return w.t().mm(g.t()).t()
    return g.mm(w)


def _forward(xs: Sequence[Tensor], w0: Tensor, ws: Sequence[Tensor], sigmoid: bool):
    parts = _parts(w0, [x.shape[1] for x in xs])
    z = xs[0].mm(parts[0].t())
    for x, w in zip(xs[1:], parts[1:]):
        z.add_(x.mm(w.t()))
    hidden = []
    for w in ws:
        z.relu_()
        hidden.append(z)
        z = z.mm(w.t())
    if sigmoid:
        z.sigmoid_()
    return hidden, z


class _ReluMLP(torch.autograd.Function):
    @staticmethod
    def forward(ctx, n_in: int, n_w: int, sigmoid: bool, given: bool, *args: Tensor) -> Tensor:
        xs, w0, ws = args[:n_in], args[n_in], args[n_in + 1:n_in + 1 + n_w]
        if given:
            hidden, y = list(args[n_in + 1 + n_w:-1]), args[-1]
        else:
            hidden, y = _forward(xs, w0, ws, sigmoid)
        ctx.nk = (n_in, n_w, sigmoid)
        ctx.save_for_backward(*xs, w0, *ws, *hidden, y if sigmoid else None)
        return y.view_as(y) if given else y

    @staticmethod
    @once_differentiable
    def backward(ctx, g: Tensor):
        n_in, n_w, sigmoid = ctx.nk
        saved = ctx.saved_tensors
        xs, w0, ws = saved[:n_in], saved[n_in], saved[n_in + 1:n_in + 1 + n_w]
        hidden, y = saved[n_in + 1 + n_w:n_in + 1 + 2 * n_w], saved[-1]
        needs = ctx.needs_input_grad[4:]
        g_xs = [None] * n_in
        g_ws = [None] * n_w
        if sigmoid:
            g = _sigmoid_backward(g, y)
        for i in reversed(range(n_w)):
            a, w = hidden[i], ws[i]
            if needs[n_in + 1 + i]:
                g_ws[i] = _grad_weight(g, a, w)
            g = _grad_input(g, a, w)
            _threshold_backward_(g, a, 0, grad_input=g)  # the ReLU's mask, in place
        parts = _parts(w0, [x.shape[1] for x in xs])
        g_w0 = None
        if needs[n_in]:
            pieces = [_grad_weight(g, x, w) for x, w in zip(xs, parts)]
            g_w0 = pieces[0] if n_in == 1 else torch.cat(pieces, dim=1)
        for j, (x, w) in enumerate(zip(xs, parts)):
            if needs[j]:
                g_xs[j] = _grad_input(g, x, w)
        n_given = len(ctx.needs_input_grad) - (4 + n_in + 1 + n_w)  # hidden activations and output, if given
        return (None, None, None, None, *g_xs, g_w0, *g_ws) + (None,) * n_given


def _check(xs: Sequence[Tensor], w0: Tensor, ws: Sequence[Tensor]) -> None:
    if not xs:
        raise ValueError("relu_mlp needs at least one input part")
    for x in xs:
        if x.dim() != 2 or x.shape[0] != xs[0].shape[0]:
            raise ValueError(f"every input part must be [N, K] with the same N, got "
                             f"{[list(v.shape) for v in xs]}")
    if w0.dim() != 2 or w0.shape[1] != sum(x.shape[1] for x in xs):
        raise ValueError(f"first weight must be [H, {sum(x.shape[1] for x in xs)}] (the parts' widths summed), "
                         f"got {list(w0.shape)}")
    prev = w0.shape[0]
    for w in ws:
        if w.dim() != 2 or w.shape[1] != prev:
            raise ValueError(f"weights must chain: expected [*, {prev}], got {list(w.shape)}")
        prev = w.shape[0]


def relu_mlp(inputs: Sequence[Tensor], first_weight: Tensor, weights: Sequence[Tensor] = (), *,
             sigmoid: bool = False) -> Tensor:
    """``y [N, H_n]`` of the MLP in the module docstring (one autograd node).

    Args:
        inputs: the first layer's input parts ``x_j [N, K_j]`` (differentiable).
        first_weight: ``W_0 [H_0, sum K_j]`` (differentiable).
        weights: ``W_1 [H_1, H_0], ...`` (differentiable); a ReLU before each.
        sigmoid: apply a sigmoid to the output.
    """
    xs, ws = tuple(inputs), tuple(weights)
    _check(xs, first_weight, ws)
    return _ReluMLP.apply(len(xs), len(ws), bool(sigmoid), False, *xs, first_weight, *ws)


def relu_mlp_with_hidden(inputs: Sequence[Tensor], first_weight: Tensor, weights: Sequence[Tensor] = (), *,
                         sigmoid: bool = False, given: Optional[Tuple[Sequence[Tensor], Tensor]] = None
                         ) -> Tuple[Tensor, Tuple[Tensor, ...]]:
    """``(y, hidden)``: :func:`relu_mlp`'s output and its hidden activations
    ``relu(z_0), ..., relu(z_{n-1})`` (detached; ``[N, H_i]``). With ``given = (hidden, y)``
    (the values computed earlier from the same inputs and weights, e.g. rows of a pass over
    more points without gradients), ``y`` is returned as it is, with the gradients of the MLP
    at those activations: nothing is computed again. The caller vouches for ``given``; only its
    shapes are checked."""
    xs, ws = tuple(inputs), tuple(weights)
    _check(xs, first_weight, ws)
    if given is None:
        with torch.no_grad():
            hidden, y = _forward(xs, first_weight, ws, sigmoid)
        given = (hidden, y)
    hidden, y = tuple(given[0]), given[1]
    n = xs[0].shape[0]
    widths = [first_weight.shape[0]] + [w.shape[0] for w in ws[:-1]]
    if len(hidden) != len(ws) or any(tuple(a.shape) != (n, k) for a, k in zip(hidden, widths)) or \
            tuple(y.shape) != (n, (ws[-1] if ws else first_weight).shape[0]):
        raise ValueError(f"given must be (hidden [{', '.join(f'[{n}, {k}]' for k in widths)}], y "
                         f"[{n}, {(ws[-1] if ws else first_weight).shape[0]}])")
    out = _ReluMLP.apply(len(xs), len(ws), bool(sigmoid), True, *xs, first_weight, *ws, *hidden, y)
    return out, hidden
