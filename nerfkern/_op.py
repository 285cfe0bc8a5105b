"""Declare a torch custom op from the functions that launch its Warp kernels.

An op module writes, for each kernel op, a forward launch function and (if differentiable)
a backward launch function, and declares the op with :class:`KernelOp`::

    def _forward(x: Tensor, packed_info: Tensor, stride: int) -> Tuple[Tensor, Tensor]:
        y = per_sample_like(x, covers_all=True)             # allocate the outputs ...
        aux = torch.empty((n,), dtype=torch.int32, device=x.device)
        launch(K.my_fwd_kernel, n, [...], x.device, x.shape[0])   # ... and launch
        return y, aux

    def _backward(saved, grads, needs):                    # namespaces, by name
        grad_x = per_sample_like(saved.x, True)
        launch(K.my_bwd_kernel, ..., [..., arr(grads.y), ..., arr(grad_x)], ...)
        return {"x": grad_x}

    _my_op = KernelOp("my_op", _forward, outputs=("y", "aux"), backward=_backward,
                      differentiable=("x",), save=("x", "aux"))

From that :class:`KernelOp` registers

* ``nerfkern::<name>``: the forward as a ``torch.library.custom_op`` (schema from the
  forward's annotations);
* ``nerfkern::<name>_backward``: the backward as a second custom op, so
  ``torch.compile(fullgraph=True)`` traces through both and ``torch.library.opcheck``
  checks both;
* their fake (meta) implementations: the launch functions themselves, run under
  :func:`nerfkern._launch.fake_mode`, where launches do nothing, so the fakes allocate
  exactly what the real functions allocate (shapes, dtypes, and the input's device);
* the autograd formula joining them.

The backward receives ``saved`` (the tensors named in ``save``, from the forward's inputs
or outputs, plus every non-tensor argument of the forward), ``grads`` (one cotangent per
float output named in ``differentiable_outputs``, contiguous; a missing cotangent is zeros,
or an empty ``[0]`` tensor for outputs listed in ``optional_grads``, so a kernel can skip
it) and ``needs`` (whether each differentiable input needs its gradient). It returns a dict
from differentiable input names to gradients; absent or ``None`` entries mean no gradient.
"""

from __future__ import annotations

import inspect
import typing
from types import SimpleNamespace
from typing import Callable, Optional, Sequence

import torch
from torch import Tensor

from nerfkern._launch import fake_mode

_SCHEMA_TYPES = {Tensor: "Tensor", int: "SymInt", float: "float", bool: "bool"}


def _run_fake(fn: Callable):
    def fake(*args):
        with fake_mode():
            return fn(*args)

    return fake


class KernelOp:
    """A Warp-backed custom op; see the module docstring. Call it like its forward function.

    Args:
        name: op name (registered as ``nerfkern::<name>``).
        forward: the forward launch function: annotated parameters (``Tensor``, ``int``,
            ``float``, ``bool``), returns one tensor or a tuple of tensors.
        outputs: names of the forward's outputs, in order.
        backward: the backward launch function ``(saved, grads, needs) -> dict``, or None
            for an op without gradients.
        differentiable: names of the tensor inputs that can receive gradients.
        differentiable_outputs: names of the outputs whose cotangents the backward reads
            (default: every output).
        save: names of the inputs and outputs the backward reads.
        optional_grads: outputs whose missing cotangent arrives as an empty ``[0]`` tensor
            instead of zeros.
    """

    #: every KernelOp defined so far (the opcheck test covers each)
    registry: list = []

    def __init__(self, name: str, forward: Callable, *, outputs: Sequence[str], backward: Optional[Callable] = None,
                 differentiable: Sequence[str] = (), differentiable_outputs: Optional[Sequence[str]] = None,
                 save: Sequence[str] = (), optional_grads: Sequence[str] = ()) -> None:
        hints = typing.get_type_hints(forward)
        params = list(inspect.signature(forward).parameters)
        self.name = name
        self.outputs = tuple(outputs)
        self.params = params
        self.forward_op = torch.library.custom_op(f"nerfkern::{name}", forward, mutates_args=())
        self.forward_op.register_fake(_run_fake(forward))
        self.backward_op = None
        KernelOp.registry.append(self)
        if backward is None:
            return
        tensors = {p for p in params if hints[p] is Tensor}
        scalars = [p for p in params if p not in tensors]
        diff_out = tuple(self.outputs if differentiable_outputs is None else differentiable_outputs)
        for n in (*differentiable, *save, *diff_out, *optional_grads):
            if n not in params and n not in self.outputs:
                raise ValueError(f"{name}: {n!r} is neither an input nor an output")
        if set(params) & set(self.outputs):
            raise ValueError(f"{name}: inputs and outputs need distinct names")
        self._diff = tuple(differentiable)
        self._diff_index = [params.index(n) for n in self._diff]
        # saved tensors in the order of ``save``: ("in", index) or ("out", index)
        self._save = [("in", params.index(n)) if n in params else ("out", self.outputs.index(n)) for n in save]
        self._saved_names = list(save)
        self._scalar_index = [params.index(n) for n in scalars]
        self._grad_index = [self.outputs.index(n) for n in diff_out]
        self._optional = [n in optional_grads for n in diff_out]
        n_saved, n_scalars = len(self._saved_names), len(scalars)
        saved_names, diff = self._saved_names + scalars, self._diff

        def impl(*args):
            saved = SimpleNamespace(**dict(zip(saved_names, args[: n_saved + n_scalars])))
            grads = SimpleNamespace(**dict(zip(diff_out, args[n_saved + n_scalars: -1])))
            needs = SimpleNamespace(**dict(zip(diff, args[-1])))
            result = backward(saved, grads, needs)
            like = args[n_saved + n_scalars]  # no gradient: a fresh empty tensor (returns must not alias)
            return [result[n] if result.get(n) is not None else like.new_empty((0,)) for n in diff]

        signature = ([f"Tensor {n}" for n in self._saved_names]
                     + [f"{_SCHEMA_TYPES[hints[n]]} {n}" for n in scalars]
                     + [f"Tensor grad_{n}" for n in diff_out] + ["bool[] needs"])
        self.backward_op = torch.library.custom_op(f"nerfkern::{name}_backward", impl, mutates_args=(),
                                                   schema=f"({', '.join(signature)}) -> Tensor[]")
        self.backward_op.register_fake(_run_fake(impl))
        self.forward_op.register_autograd(self._autograd_backward, setup_context=self._setup_context)

    def __call__(self, *args):
        return self.forward_op(*args)

    def _setup_context(self, ctx, inputs, output) -> None:
        outs = output if isinstance(output, tuple) else (output,)
        ctx.set_materialize_grads(False)  # missing cotangents: zeros, or empty for optional ones
        ctx.nk_scalars = [inputs[i] for i in self._scalar_index]
        ctx.nk_grad_like = [(outs[i].shape, outs[i].dtype, outs[i].device) for i in self._grad_index]
        ctx.nk_input_shapes = [inputs[i].shape for i in self._diff_index]
        ctx.save_for_backward(*[inputs[i] if kind == "in" else outs[i] for kind, i in self._save])

    def _autograd_backward(self, ctx, *grads):
        cotangents = []
        for i, optional, (shape, dtype, device) in zip(self._grad_index, self._optional, ctx.nk_grad_like):
            g = grads[i]
            if g is None:
                g = torch.empty((0,), dtype=dtype, device=device) if optional else torch.zeros(shape, dtype=dtype,
                                                                                                device=device)
            cotangents.append(g.contiguous())
        needs = [bool(ctx.needs_input_grad[i]) for i in self._diff_index]
        if not any(needs):
            return (None,) * len(self.params)
        result = self.backward_op(*ctx.saved_tensors, *ctx.nk_scalars, *cotangents, needs)
        out: list = [None] * len(self.params)
        for k, (i, need, shape) in enumerate(zip(self._diff_index, needs, ctx.nk_input_shapes)):
            # the backward op returns an empty [0] tensor for "no gradient"
            if need and (result[k].shape == shape or result[k].shape != (0,)):
                out[i] = result[k]
        return tuple(out)
