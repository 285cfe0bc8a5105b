"""Measurements of one callable on one device: median time, peak extra memory, copy bandwidth.

On CUDA every timed region is bracketed by ``torch.cuda.synchronize()``, so it covers the
kernels the callable queued, not only their launch.
"""

from __future__ import annotations

import statistics
import time
from typing import Callable, Optional

import torch


def synchronize(device: str) -> None:
    """Wait for the work queued on ``device`` (a no-op on the CPU)."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def copy_bandwidth(device: str = "cpu", n_bytes: int = 256 << 20, repeat: int = 7) -> float:
    """Copy bandwidth in bytes/s (read + write) into an existing buffer on ``device``, all threads."""
    src = torch.ones(n_bytes // 4, device=device)
    dst = torch.empty_like(src)
    dst.copy_(src)
    times = []
    for _ in range(repeat):
        synchronize(device)
        t0 = time.perf_counter()
        dst.copy_(src)
        synchronize(device)
        times.append(time.perf_counter() - t0)
    return 2 * n_bytes / min(times)


def time_interleaved(fns: dict, repeat: int, warmup: int = 2, device: str = "cpu",
                     before: Optional[Callable[[], object]] = None) -> dict:
    """Median seconds of each callable in ``fns`` (label -> callable), timed in rounds: every
    round calls each implementation once, in turn, so drifting machine load (another process,
    thermal state) affects all of them alike. ``before`` (optional) runs, untimed, before every
    call (warm-up calls included): the torch work a training step does between two calls of
    the measured op."""
    for _ in range(warmup):
        for fn in fns.values():
            if before is not None:
                before()
            fn()
    times: dict = {label: [] for label in fns}
    for _ in range(repeat):
        for label, fn in fns.items():
            if before is not None:
                before()
            synchronize(device)
            t0 = time.perf_counter()
            fn()
            synchronize(device)
            times[label].append(time.perf_counter() - t0)
    return {label: statistics.median(v) for label, v in times.items()}


def peak_memory(fn: Callable[[], object], device: str = "cpu") -> int:
    """Peak bytes allocated during one call of ``fn``, above what was allocated before it.

    CUDA: ``torch.cuda.max_memory_allocated`` after resetting the peak. CPU: the running total
    of the torch profiler's allocation events.
    """
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        fn()
        torch.cuda.synchronize()
        return torch.cuda.max_memory_allocated() - base
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    events = sorted((e for e in prof.profiler.kineto_results.events() if e.name() == "[memory]"),
                    key=lambda e: e.start_ns())
    cur = peak = 0
    for e in events:
        cur += e.nbytes()
        peak = max(peak, cur)
    return peak
