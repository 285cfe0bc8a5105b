"""The launch plan: how one kernel launch runs (a pure function; no torch, no Warp)."""

from __future__ import annotations

from typing import NamedTuple, Optional

#: Split a CPU launch only when each chunk gets at least this many samples (waking the
#: OpenMP team has a fixed cost that smaller chunks do not repay). Read at call time, so
#: setting ``nerfkern._launch.MIN_SAMPLES_PER_CHUNK`` changes every later plan.
MIN_SAMPLES_PER_CHUNK = 16384


class LaunchPlan(NamedTuple):
    """How :func:`nerfkern._launch.launch` runs one kernel launch (what :func:`launch_plan`
    decides).

    ``path`` is ``"none"`` (no rays: nothing is launched), ``"cuda"``, ``"cpu"`` (one
    launch of every ray) or ``"cpu_chunked"`` (``len(bounds) - 1`` launches run in
    parallel, chunk ``k`` covering rays ``[bounds[k], bounds[k + 1])``).
    """

    path: str
    #: CUDA ordinal the kernel runs on (the input's device); -1 on the CPU.
    device_index: int = -1
    #: CUDA only: the input's device is not torch's current device, so the launch runs inside
    #: ``torch.cuda.device(device_index)`` (Warp's launch makes the kernel's context current and
    #: leaves it so; the guard hands torch's current device back afterwards).
    switch_device: bool = False
    #: cpu_chunked only: ray bounds of the chunks, ``0 = b_0 < b_1 < ... < b_k = n_rays``.
    bounds: tuple = ()

    @property
    def n_chunks(self) -> int:
        return max(1, len(self.bounds) - 1) if self.path != "none" else 0


def launch_plan(device_type: str, device_index: Optional[int], n_rays: int, n_samples: int = 0,
                num_threads: int = 1, current_cuda_device: int = 0,
                min_samples_per_chunk: Optional[int] = None) -> LaunchPlan:
    """Choose the launch path for ``n_rays`` rays of ``n_samples`` samples in all (pure).

    * ``n_rays <= 0``: ``"none"``.
    * CUDA: ``"cuda"`` on ``device_index`` (``None``, as in ``torch.device("cuda")``: the
      current device ``current_cuda_device``); one launch over every ray on torch's current
      stream of that device. No CPU machinery (OpenMP team, chunking) is involved.
    * CPU: ``k = min(num_threads, n_rays, n_samples // min_samples_per_chunk)`` chunks
      (``min_samples_per_chunk`` defaults to :data:`MIN_SAMPLES_PER_CHUNK`, read at call time);
      ``k <= 1`` is ``"cpu"``, otherwise ``"cpu_chunked"`` with ``bounds[j] = n_rays * j // k``
      (contiguous, non-empty, covering every ray once).

    Any other device type raises ``ValueError``.
    """
    if device_type not in ("cpu", "cuda"):
        raise ValueError(f"nerfkern runs on 'cpu' and 'cuda' tensors, got device type {device_type!r}")
    if n_rays <= 0:
        return LaunchPlan("none")
    if device_type == "cuda":
        index = current_cuda_device if device_index is None else int(device_index)
        return LaunchPlan("cuda", index, index != current_cuda_device)
    per_chunk = MIN_SAMPLES_PER_CHUNK if min_samples_per_chunk is None else min_samples_per_chunk
    n_chunks = min(max(1, int(num_threads)), n_rays, max(1, n_samples // max(1, per_chunk)))
    if n_chunks <= 1:
        return LaunchPlan("cpu")
    return LaunchPlan("cpu_chunked", bounds=tuple(n_rays * k // n_chunks for k in range(n_chunks + 1)))
