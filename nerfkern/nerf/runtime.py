"""Process-level tuning of a CPU training run: the allocator and the torch thread count."""

from __future__ import annotations

from typing import Dict, List, Optional

import torch

from nerfkern._checks import check_bool, check_int, env_flag

__all__ = ["tune_allocator", "native_bf16", "ThreadGovernor"]


def tune_allocator() -> bool:
    """Keep large freed blocks in glibc's heap instead of unmapping them (Linux/glibc only).

    By default glibc serves allocations of 32 MiB or more with fresh ``mmap`` pages and
    returns them on free, so every large activation of a training step is page-faulted
    again on first write. This raises ``M_MMAP_THRESHOLD`` and ``M_TRIM_THRESHOLD`` to
    1 GiB (``mallopt``), so the pages are reused. Process-wide; returns False where it does
    not apply. Set ``NERFKERN_TUNE_MALLOC=0`` to skip it.
    """
    if not env_flag("NERFKERN_TUNE_MALLOC"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3
        return bool(libc.mallopt(m_mmap_threshold, 1 << 30)) and bool(libc.mallopt(m_trim_threshold, 1 << 30))
    except (OSError, AttributeError):
        return False


_native_bf16: Dict[str, bool] = {}


def native_bf16(device) -> bool:
    """Whether bfloat16 matrix products run on native instructions on ``device``: a CUDA device
    that supports bfloat16 (``torch.cuda.is_bf16_supported()``), a CPU with AVX512-BF16 or AMX
    tiles (``torch.cpu``'s checks). Elsewhere torch emulates bfloat16 products (on an AVX2 CPU
    the ``ngp`` preset's linear layers ran 18x slower than float32; docs/benchmarks.md).
    Cached per device type."""
    kind = torch.device(device).type
    hit = _native_bf16.get(kind)
    if hit is None:
        if kind == "cuda":
            hit = bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
        elif kind == "cpu":
            checks = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
            hit = any(bool(getattr(torch.cpu, name, lambda: False)()) for name in checks)
        else:
            hit = False
        _native_bf16[kind] = hit
    return hit


class ThreadGovernor:
    """Chooses between ``threads`` and 1 torch thread, step by step, by measured step time.

    When another process occupies a core, torch's OpenMP threads, if they spin-wait (libgomp's
    default: a program that imported torch before nerfkern, or ``OMP_WAIT_POLICY=ACTIVE``),
    spin against it and one thread can be several times faster than two; with the passive
    policy that ``import nerfkern`` sets (:mod:`nerfkern._omp`) two threads measured no
    slower than one, and the governor is the safeguard where that does not hold. The governor keeps the median of the last ``window``
    step times of each choice, re-times the other choice for two steps every
    ``probe_every`` steps (the first time after ``first_probe`` steps, default
    ``probe_every``; sooner after three steps in a row slower than twice the current
    median) and uses the faster. With ``backoff``, a probe that finds the other choice more
    than twice as slow doubles the interval to the next one (up to ``8 * probe_every``;
    back to ``probe_every`` otherwise), so that a machine busy for long pays less for
    probing. Results do not depend on the thread count beyond floating-point summation
    order.

    Use: ``before_step()`` (sets the thread count), run the step, ``after_step(seconds)``.
    """

    def __init__(self, threads: int, probe_every: int = 100, window: int = 3,
                 first_probe: Optional[int] = None, backoff: bool = False) -> None:
        threads = check_int("threads", threads, ge=1)
        self.options = [threads, 1] if threads > 1 else [threads]
        self.probe_every = check_int("probe_every", probe_every, ge=1)
        self.first_probe = self.probe_every if first_probe is None else check_int("first_probe", first_probe, ge=1)
        self.window = check_int("window", window, ge=1)
        self.backoff = check_bool("backoff", backoff)
        self.interval = self.probe_every
        self.times: Dict[int, List[float]] = {t: [] for t in self.options}
        self.current = self.options[0]
        self.switches = 0
        self._step = 0
        self._last_probe = 0
        self._probe_left = 0
        self._slow = 0
        self._used = self.current

    def median_ms(self, t: int) -> Optional[float]:
        """Median of the last ``window`` step times (ms) with ``t`` threads; None before any."""
        v = sorted(self.times[t][-self.window:])
        return 1e3 * v[len(v) // 2] if v else None

    def before_step(self) -> int:
        """Pick (and apply with ``torch.set_num_threads``) the thread count of the next step."""
        self._step += 1
        other = [t for t in self.options if t != self.current]
        every = self.first_probe if self._last_probe == 0 else self.interval
        if other and self._probe_left == 0 and self._step > 3 and (
                self._step - self._last_probe >= every or self._slow >= 3):
            self._probe_left, self._last_probe, self._slow = 2, self._step, 0
        use = other[0] if other and self._probe_left > 0 else self.current
        if self._probe_left > 0:
            self._probe_left -= 1
        if torch.get_num_threads() != use:
            torch.set_num_threads(use)
        self._used = use
        return use

    def after_step(self, seconds: float) -> None:
        """Record the duration of the step just run (the first step is not counted)."""
        if self._step <= 1:  # the first step pays one-time costs
            return
        med = self.median_ms(self._used)
        self.times[self._used].append(seconds)
        if self._used == self.current and med is not None:
            self._slow = self._slow + 1 if 1e3 * seconds > 2.0 * med else 0
        if len(self.options) > 1 and all(self.times[t] for t in self.options) and self._probe_left == 0:
            probed = self._used != self.current  # the last step of a probe
            best = min(self.options, key=lambda t: self.median_ms(t))
            if best != self.current:
                self.current = best
                self.switches += 1
            if self.backoff and probed:
                other = [t for t in self.options if t != self.current][0]
                slower = self.median_ms(other) > 2.0 * self.median_ms(self.current)
                self.interval = min(2 * self.interval, 8 * self.probe_every) if slower else self.probe_every
