"""The one place that turns tensors into Warp arrays, picks device and stream, and launches.

On CUDA a launch is enqueued on torch's current stream for the tensors' device (inside
``torch.cuda.device(index)`` when that is not torch's current device). On the CPU, Warp
runs a launch on one thread but releases the GIL, so large launches are split along the ray
dimension into ``torch.get_num_threads()`` chunks run in parallel (on torch's OpenMP team).
Every ray is computed by exactly one thread with the same code, so results are bitwise
identical for every thread count, and on both CPU paths (direct entry points or
``wp.launch``).

By concern:

* :mod:`.plan`: :func:`launch_plan`, the pure choice of path and chunks;
* :mod:`.arrays`: kernel arguments (``arr``, ``scalar``, by position or by name), Warp
  types and overloads, outputs (``empty_output``, ``per_sample_like``, ``fake_mode``);
* :mod:`.warp_abi`: the private pieces of Warp the direct CPU path relies on, checked at
  import against the running Warp (version and layout); where they do not hold, every CPU
  launch goes through ``wp.launch`` and one line is logged at debug level (logger
  ``nerfkern.launch``); ``NERFKERN_DIRECT=0`` chooses ``wp.launch`` too;
* :mod:`.cpu`: direct entry points, argument-struct packing, the OpenMP team;
* :mod:`.cuda`: streams and device guards.
"""

from __future__ import annotations

import sys
import types
from collections.abc import Mapping

import torch

from nerfkern._launch import cpu, cuda, plan, warp_abi
from nerfkern._launch.arrays import (HUGE_PAGE_MIN_BYTES, VecArray, arr, empty_output, fake_mode, in_fake_mode,
                                     kernel_params, ordered_args, per_sample_like, scalar)
from nerfkern._launch.plan import LaunchPlan, launch_plan

__all__ = ["HUGE_PAGE_MIN_BYTES", "LaunchPlan", "MIN_SAMPLES_PER_CHUNK", "VecArray", "arr", "empty_output",
           "fake_mode", "in_fake_mode", "kernel_params", "launch", "launch_elementwise", "launch_plan",
           "per_sample_like", "scalar", "small_call_threads"]

#: The OpenMP team (None where chunks run on the thread pool); the name other modules' tests use.
_get_team = cpu.get_team
small_call_threads = cpu.small_call_threads


def _plan(device: torch.device, n_rays: int, n_samples: int) -> LaunchPlan:
    is_cuda = device.type == "cuda"
    return launch_plan(device.type, device.index, n_rays, n_samples,
                       num_threads=1 if is_cuda else torch.get_num_threads(),
                       current_cuda_device=torch.cuda.current_device() if is_cuda else 0)


def launch(kernel, n_rays: int, args, device: torch.device, n_samples: int = 0) -> None:
    """Launch a per-ray kernel whose first parameter is ``ray_offset``.

    ``args`` are the remaining kernel arguments: a list in the kernel's order, or a mapping
    from its parameter names (every one, no other; checked, ``TypeError`` otherwise). Values
    are tensors (``arr``), ints, and float scalars made with :func:`scalar`. ``n_samples`` is
    the work size used to decide whether to split a CPU launch. The path is
    :func:`launch_plan`'s.
    """
    if isinstance(args, Mapping):
        args = ordered_args(kernel, args, 1)
    if n_rays <= 0 or in_fake_mode():
        return
    p = _plan(device, n_rays, n_samples)
    if p.path == "cuda":
        cuda.run(kernel, n_rays, args, p)
    else:
        cpu.run_rays(kernel, n_rays, args, p.bounds)


def launch_elementwise(kernel, n: int, args, device: torch.device, work: int | None = None) -> None:
    """Launch an element-wise kernel (no offset parameter, ``i = wp.tid()``) over ``n`` elements.

    ``args`` as for :func:`launch` (a list, or a mapping of every parameter name). Every
    tensor in ``args`` has ``n`` rows; a split CPU launch gives each chunk the rows ``[a, b)``
    of every tensor (views, no copies), so the kernel indexes from 0 and Warp's CPU code
    generator can vectorise it. ``work`` (default ``n``) decides the split like ``launch``'s
    ``n_samples``.
    """
    if isinstance(args, Mapping):
        args = ordered_args(kernel, args, 0)
    if n <= 0 or in_fake_mode():
        return
    p = _plan(device, n, n if work is None else work)
    if p.path == "cuda":
        cuda.run(kernel, n, args, p, offset=False)
    else:
        cpu.run_elementwise(kernel, n, args, p.bounds)


# Settings that live in a submodule but are set on this package (``monkeypatch.setattr(
# nerfkern._launch, "MIN_SAMPLES_PER_CHUNK", 1)``, ``_team = None`` for the thread pool):
# reads and writes of these names go to the module that uses them (properties of the
# package's module type, so a monkeypatch restores them through the same route).
_FORWARDED = {"MIN_SAMPLES_PER_CHUNK": plan, "SERIAL_BELOW_SAMPLES": cpu, "_team": cpu, "_cpu_entries": cpu, "_launchers": cpu}


def _forward(name: str, module) -> property:
    return property(lambda self: getattr(module, name), lambda self, value: setattr(module, name, value),
                    doc=f"{module.__name__}.{name}")


class _Package(types.ModuleType):
    pass


for _name, _module in _FORWARDED.items():
    setattr(_Package, _name, _forward(_name, _module))
sys.modules[__name__].__class__ = _Package
