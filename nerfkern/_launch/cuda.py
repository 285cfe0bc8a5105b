"""CUDA launches: on torch's current stream of the tensors' device."""

from __future__ import annotations

import torch
import warp as wp

from nerfkern._launch.arrays import convert, overload

#: Wrapped torch streams kept before the cache is cleared (external streams come and go;
#: torch's own are pooled, so a cache this size holds every one of them).
MAX_CACHED_STREAMS = 256
_warp_streams: dict = {}


def launch_cuda(kernel, n_rays: int, values: list, index: int) -> None:
    """One launch on torch's current stream of CUDA device ``index``.

    Warp's native calls make the device's context current and leave it so (its context
    guard does not restore by default), both when a ``wp.Stream`` registers a stream handle
    and when a kernel launches: :func:`run` calls this inside ``torch.cuda.device(index)``
    when ``index`` is not torch's current device. The ``wp.Stream`` wrapping a torch stream is
    kept per (device, handle): making one registers the handle and creates an event, and
    dropping it unregisters the handle for every wrapper of that stream.
    """
    torch_stream = torch.cuda.current_stream(index)
    key = (index, torch_stream.cuda_stream)
    stream = _warp_streams.get(key)
    if stream is None:
        if len(_warp_streams) >= MAX_CACHED_STREAMS:
            _warp_streams.clear()
        stream = _warp_streams[key] = wp.stream_from_torch(torch_stream)
    wp.launch(kernel, dim=n_rays, inputs=values, device=stream.device, stream=stream)


def run(kernel, dim: int, args: list, plan, offset: bool = True) -> None:
    """Launch ``kernel`` over ``dim`` threads on the plan's device (``ray_offset`` 0 first
    when ``offset``), inside a device guard when the plan asks for one."""
    values, types = convert(args)
    if not offset:
        values, types = values[1:], types[1:]
    k_overload = overload(kernel, types)
    if plan.switch_device:
        with torch.cuda.device(plan.device_index):
            launch_cuda(k_overload, dim, values, plan.device_index)
    else:
        launch_cuda(k_overload, dim, values, plan.device_index)
