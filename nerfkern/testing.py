"""Test fixtures for volume renderers: input builders, hypothesis strategies, tolerances.

Use them to property-test any NeRF renderer against :mod:`nerfkern.reference` in a few
lines::

    from hypothesis import given
    from nerfkern import reference
    from nerfkern.testing import assert_matches_reference, ragged_batches

    @given(ragged_batches())
    def test_my_renderer(batch):
        mine = my_volume_render(*batch.packed_args())           # (colors, opacities, ...)
        assert_matches_reference(mine, reference.volume_render, batch.packed_args())

Everything here is deterministic given its arguments (builders take a ``seed``).
Hypothesis is needed only for the strategies (install the ``test`` extra).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import torch
from torch import Tensor

__all__ = [
    "Tolerance",
    "TOLERANCES",
    "tolerance",
    "assert_close",
    "assert_matches_reference",
    "RayBatch",
    "ragged_batch",
    "batched_batch",
    "ragged_batches",
    "ray_counts",
    "EXTREME_SIGMAS",
    "sorted_rows",
]


# ------------------------------------------------------------------------- tolerances


@dataclass(frozen=True)
class Tolerance:
    """``|actual - expected| <= rtol * |expected| + atol * max(1, max |expected|)``.

    ``atol`` is relative to the scale of the whole tensor, so tiny entries (a transmittance
    of 1e-30 behind a wall) are compared on the tensor's scale, not on their own.
    """

    rtol: float
    atol: float


#: One tolerance per dtype, used by every nerfkern test. float32 results are compared with
#: the reference computed in float64 from the same (float32) inputs.
#: float64: the kernels and the reference agree to rounding (the 1e-12 contract).
#: float32: measured worst cases over the property tests are ~1e-6 relative; the bound
#: leaves 4x headroom for longer rays.
TOLERANCES = {
    torch.float64: Tolerance(rtol=1e-12, atol=1e-13),
    torch.float32: Tolerance(rtol=4e-6, atol=4e-6),
}


def tolerance(dtype: torch.dtype) -> Tolerance:
    """The tolerance of ``dtype`` in :data:`TOLERANCES`; a ``TypeError`` for any other dtype.

    >>> tolerance(torch.float32)
    Tolerance(rtol=4e-06, atol=4e-06)
    >>> tolerance(torch.float64).rtol
    1e-12
    >>> tolerance(torch.int64)
    Traceback (most recent call last):
    TypeError: no tolerance for dtype torch.int64; expected one of [torch.float64, torch.float32]
    """
    if dtype not in TOLERANCES:
        raise TypeError(f"no tolerance for dtype {dtype}; expected one of {list(TOLERANCES)}")
    return TOLERANCES[dtype]


def assert_close(actual: Tensor, expected: Tensor, dtype: Optional[torch.dtype] = None, *, name: str = "output",
                 tol: Optional[Tolerance] = None, relative: bool = False) -> None:
    """Assert ``actual`` matches ``expected`` within the tolerance of ``dtype`` (default: actual's).

    Shapes must match exactly; boolean/integer tensors must be equal; infinities and NaNs
    must sit in the same places. ``relative=True`` judges every value on its own magnitude,
    ``|actual - expected| <= rtol |expected|`` (``atol`` unused): for values far below 1
    whose contract is relative (``alpha = 1 - exp(-tau)`` at small ``tau``, say), which the
    default bound would pass at any relative error below ``atol``.

    >>> expected = torch.tensor([1.0, 2.0, float("inf")], dtype=torch.float64)
    >>> assert_close(expected.float(), expected)            # float32 rounding: within 4e-6
    >>> assert_close(torch.tensor([1.0, 2.001, float("inf")]), expected, name="colors")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    AssertionError: colors: 1 of 3 values exceed rtol=4e-06, atol=4e-06 (first at flat index 1: 2.00...
    >>> tiny = torch.tensor([1e-9])
    >>> assert_close(tiny * 1.5, tiny)                       # 50% off, but far below atol: passes
    >>> assert_close(tiny * 1.5, tiny, relative=True)        # doctest: +ELLIPSIS
    Traceback (most recent call last):
    AssertionError: output: 1 of 1 values exceed rtol=4e-06, relative ...
    """
    if actual.shape != expected.shape:
        raise AssertionError(f"{name}: shape {tuple(actual.shape)} != expected {tuple(expected.shape)}")
    if not actual.is_floating_point():
        if not torch.equal(actual.cpu(), expected.cpu().to(actual.dtype)):
            bad = (actual.cpu() != expected.cpu().to(actual.dtype)).nonzero()[:5].tolist()
            raise AssertionError(f"{name}: differs at {bad}")
        return
    tol = tol or tolerance(dtype or actual.dtype)
    a, e = actual.detach().double().cpu(), expected.detach().double().cpu()
    same_special = (torch.isnan(a) == torch.isnan(e)) & (torch.isinf(a) == torch.isinf(e))
    if not bool(same_special.all()):
        raise AssertionError(f"{name}: non-finite values differ at {(~same_special).nonzero()[:5].tolist()}")
    finite = torch.isfinite(e)
    if bool((torch.isinf(e) & (a != e)).any()):
        raise AssertionError(f"{name}: infinities of different sign")
    if not bool(finite.any()):
        return
    scale = max(1.0, float(e[finite].abs().max()))
    err = (a - e).abs()
    bound = tol.rtol * e.abs() + (0.0 if relative else tol.atol * scale)
    bad = finite & (err > bound)
    if bool(bad.any()):
        i = int(bad.flatten().nonzero()[0])
        worst = float((err[finite] / bound[finite].clamp_min(1e-300)).max())
        raise AssertionError(
            f"{name}: {int(bad.sum())} of {bad.numel()} values exceed rtol={tol.rtol}, "
            f"{'relative' if relative else f'atol={tol.atol}'} "
            f"(first at flat index {i}: {float(a.flatten()[i])!r} vs {float(e.flatten()[i])!r}; worst {worst:.3g}x the bound)"
        )


def _as_tuple(x):
    return tuple(x) if isinstance(x, (tuple, list)) else (x,)


def assert_matches_reference(actual, reference_fn: Callable, args: Sequence, kwargs: Optional[dict] = None,
                             dtype: Optional[torch.dtype] = None, names: Optional[Sequence[str]] = None) -> None:
    """Compare outputs ``actual`` with ``reference_fn(*args, **kwargs)`` evaluated in float64.

    Float tensors in ``args``/``kwargs`` are promoted to float64 (the reference is
    dtype-generic), so a float32 result is judged against the exact answer for its own
    float32 inputs. ``dtype`` picks the tolerance (default: the first float output's).

    >>> from nerfkern import reference
    >>> batch = ragged_batch([3, 0, 2], dtype=torch.float32)
    >>> out = reference.volume_render(*batch.packed_args())  # a float32 renderer under test
    >>> assert_matches_reference(out, reference.volume_render, batch.packed_args())
    >>> wrong = (out[0] * 1.01,) + tuple(out[1:])
    >>> assert_matches_reference(wrong, reference.volume_render, batch.packed_args(),
    ...                          names=["colors", "opacities", "depths", "weights"])  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    AssertionError: colors: ... values exceed rtol=4e-06, atol=4e-06 ...
    """
    kwargs = kwargs or {}
    up = lambda v: v.detach().double() if isinstance(v, Tensor) and v.is_floating_point() else v  # noqa: E731
    expected = _as_tuple(reference_fn(*[up(a) for a in args], **{k: up(v) for k, v in kwargs.items()}))
    actual = _as_tuple(actual)
    if len(actual) != len(expected):
        raise AssertionError(f"{len(actual)} outputs but the reference returns {len(expected)}")
    if dtype is None:
        dtype = next((a.dtype for a in actual if a.is_floating_point()), torch.float64)
    for k, (a, e) in enumerate(zip(actual, expected)):
        assert_close(a, e, dtype, name=names[k] if names else f"output {k}")


# ----------------------------------------------------------------------- input builders


@dataclass(frozen=True)
class RayBatch:
    """A batch of rays with per-sample intervals, densities and colours (packed layout).

    ``t_starts, t_ends, sigmas`` are ``[n_samples]``, ``rgbs`` ``[n_samples, 3]``,
    ``packed_info`` int64 ``[n_rays, 2]``, ``ray_indices`` int64 ``[n_samples]``.
    Within each ray intervals are sorted and contiguous (``t_end_i == t_start_{i+1}``).
    """

    t_starts: Tensor
    t_ends: Tensor
    sigmas: Tensor
    rgbs: Tensor
    packed_info: Tensor
    ray_indices: Tensor

    @property
    def n_rays(self) -> int:
        return self.packed_info.shape[0]

    @property
    def n_samples(self) -> int:
        return self.sigmas.shape[0]

    def to(self, dtype=None, device=None) -> "RayBatch":
        f = lambda t: t.to(device=device, dtype=dtype if t.is_floating_point() else t.dtype)  # noqa: E731
        i = lambda t: t.to(device=device)  # noqa: E731
        return RayBatch(f(self.t_starts), f(self.t_ends), f(self.sigmas), f(self.rgbs), i(self.packed_info),
                        i(self.ray_indices))

    def alphas(self) -> Tensor:
        """Per-sample opacity ``1 - exp(-sigma * delta)`` (float64 accurate, then cast)."""
        delta = (self.t_ends - self.t_starts).double()
        tau = torch.where(delta > 0, self.sigmas.double(), torch.zeros_like(delta)) * delta
        return (-torch.expm1(-tau)).to(self.sigmas.dtype)

    def packed_args(self):
        """``(t_starts, t_ends, sigmas, rgbs, packed_info)`` for ``volume_render``."""
        return self.t_starts, self.t_ends, self.sigmas, self.rgbs, self.packed_info

    def is_uniform(self) -> bool:
        """True when every ray has the same number of samples (so it has a batched form)."""
        counts = self.packed_info[:, 1]
        return self.n_rays > 0 and bool((counts == counts[0]).all())

    def batched(self):
        """``(t_starts [R,S], t_ends [R,S], sigmas [R,S], rgbs [R,S,3])`` of a uniform batch."""
        if not self.is_uniform():
            raise ValueError("only a batch whose rays all have the same sample count has a batched form")
        r, s = self.n_rays, int(self.packed_info[0, 1])
        return (self.t_starts.reshape(r, s), self.t_ends.reshape(r, s), self.sigmas.reshape(r, s),
                self.rgbs.reshape(r, s, 3))

    def permuted(self, perm: Tensor) -> "RayBatch":
        """The same rays in the order ``perm`` (a permutation of ``range(n_rays)``).

        >>> batch = ragged_batch([2, 0, 3])
        >>> moved = batch.permuted(torch.tensor([2, 0, 1]))
        >>> moved.packed_info.tolist(), moved.ray_indices.tolist()
        ([[0, 3], [3, 2], [5, 0]], [0, 0, 0, 1, 1])
        >>> torch.equal(moved.sigmas[:3], batch.sigmas[2:])
        True
        """
        starts, counts = self.packed_info[perm, 0], self.packed_info[perm, 1]
        index = torch.cat([torch.arange(int(s), int(s + c)) for s, c in zip(starts, counts)]) if self.n_samples else \
            torch.zeros(0, dtype=torch.int64)
        index = index.to(self.sigmas.device)
        new_starts = torch.cumsum(counts, 0) - counts
        info = torch.stack([new_starts, counts], dim=-1)
        return RayBatch(self.t_starts[index], self.t_ends[index], self.sigmas[index], self.rgbs[index], info,
                        torch.repeat_interleave(torch.arange(len(counts), device=counts.device), counts))


def _info_from_counts(counts: Tensor) -> Tensor:
    return torch.stack([torch.cumsum(counts, 0) - counts, counts], dim=-1)


def ragged_batch(counts: Sequence[int], *, dtype: torch.dtype = torch.float32, device="cpu", seed: int = 0,
                 near: float = 2.0, far: float = 6.0, sigma_max: float = 10.0, zero_intervals: float = 0.0,
                 ) -> RayBatch:
    """Build a deterministic packed batch with ``counts[r]`` samples on ray ``r``.

    Per ray, interval boundaries are sorted uniform draws in ``[near, far]``; a fraction
    ``zero_intervals`` of the intervals is made zero-length; densities are uniform in
    ``[0, sigma_max]``; colours uniform in ``[0, 1]``. Empty rays (count 0) are allowed.

    >>> batch = ragged_batch([2, 0, 3], dtype=torch.float64, seed=1)
    >>> batch.n_rays, batch.n_samples
    (3, 5)
    >>> batch.packed_info.tolist(), batch.ray_indices.tolist()
    ([[0, 2], [2, 0], [2, 3]], [0, 0, 2, 2, 2])
    >>> bool((batch.t_starts[1:2] == batch.t_ends[0:1]).all())   # contiguous within a ray
    True
    >>> bool(((batch.t_starts >= 2.0) & (batch.t_ends <= 6.0) & (batch.t_ends >= batch.t_starts)).all())
    True
    >>> torch.equal(ragged_batch([2, 0, 3], dtype=torch.float64, seed=1).sigmas, batch.sigmas)  # deterministic
    True
    >>> batch.is_uniform(), batched_batch(4, 8).batched()[0].shape
    (False, torch.Size([4, 8]))
    """
    g = torch.Generator().manual_seed(seed)
    counts_t = torch.as_tensor(list(counts), dtype=torch.int64)
    n = int(counts_t.sum())
    info = _info_from_counts(counts_t)
    ray_indices = torch.repeat_interleave(torch.arange(len(counts_t)), counts_t)
    # boundaries: per ray count+1 sorted points; intervals are consecutive pairs
    u = torch.rand(n + len(counts_t), generator=g, dtype=torch.float64)
    bounds = []
    offset = 0
    for c in counts_t.tolist():
        b = torch.sort(u[offset: offset + c + 1]).values * (far - near) + near
        if zero_intervals > 0 and c > 0:
            z = torch.rand(c, generator=g, dtype=torch.float64) < zero_intervals
            b = torch.cat([b[:1], torch.where(z, b[:-1], b[1:])])
            b = torch.cummax(b, 0).values
        bounds.append(b)
        offset += c + 1
    t_starts = torch.cat([b[:-1] for b in bounds]) if bounds else torch.zeros(0, dtype=torch.float64)
    t_ends = torch.cat([b[1:] for b in bounds]) if bounds else torch.zeros(0, dtype=torch.float64)
    sigmas = torch.rand(n, generator=g, dtype=torch.float64) * sigma_max
    rgbs = torch.rand(n, 3, generator=g, dtype=torch.float64)
    batch = RayBatch(t_starts, t_ends, sigmas, rgbs, info, ray_indices)
    return batch.to(dtype=dtype, device=device)


def batched_batch(n_rays: int, n_samples: int, **kwargs) -> RayBatch:
    """:func:`ragged_batch` with ``n_samples`` on every ray (use ``.batched()`` for ``[R, S]``)."""
    return ragged_batch([n_samples] * n_rays, **kwargs)


#: Densities that stress a renderer: none, huge, infinite.
EXTREME_SIGMAS = (0.0, 1e-30, 1e30, math.inf)


# ----------------------------------------------------------------- hypothesis strategies


def _st():
    try:
        from hypothesis import strategies as st
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("nerfkern.testing strategies need hypothesis: pip install 'nerfkern[test]'") from e
    return st


def ray_counts(max_rays: int = 8, max_samples: int = 12, min_rays: int = 0):
    """Strategy: a list of per-ray sample counts (zeros included: empty rays)."""
    st = _st()
    return st.lists(st.integers(0, max_samples), min_size=min_rays, max_size=max_rays)


def ragged_batches(max_rays: int = 8, max_samples: int = 12, *, dtype: torch.dtype = torch.float64,
                   extreme: bool = False, min_rays: int = 0, uniform: bool = False):
    """Strategy: :class:`RayBatch` objects of random ragged rays, drawn value by value (shrinkable).

    ``extreme=True`` mixes in :data:`EXTREME_SIGMAS`, zero-length intervals and colours at
    0 and 1. ``uniform=True`` draws rays of one common count (they have a batched form).
    """
    st = _st()

    @st.composite
    def build(draw):
        if uniform:
            n_rays = draw(st.integers(max(min_rays, 1), max_rays))
            counts = [draw(st.integers(1, max_samples))] * n_rays
        else:
            counts = draw(ray_counts(max_rays, max_samples, min_rays))
        n = sum(counts)
        delta_st = st.floats(0.0, 1.5, allow_nan=False, width=64)
        sigma_st = st.floats(0.0, 60.0, allow_nan=False, width=64)
        rgb_st = st.floats(0.0, 1.0, width=64)
        if extreme:
            delta_st = st.one_of(delta_st, st.just(0.0), st.just(1e10))
            sigma_st = st.one_of(sigma_st, st.sampled_from(EXTREME_SIGMAS))
            rgb_st = st.one_of(rgb_st, st.sampled_from([0.0, 1.0]))
        deltas = torch.tensor(draw(st.lists(delta_st, min_size=n, max_size=n)), dtype=torch.float64)
        sigmas = torch.tensor(draw(st.lists(sigma_st, min_size=n, max_size=n)), dtype=torch.float64)
        rgbs = torch.tensor(draw(st.lists(st.tuples(rgb_st, rgb_st, rgb_st), min_size=n, max_size=n)),
                            dtype=torch.float64).reshape(n, 3)
        counts_t = torch.tensor(counts, dtype=torch.int64)
        info = _info_from_counts(counts_t)
        ray_indices = torch.repeat_interleave(torch.arange(len(counts)), counts_t)
        near = draw(st.floats(0.0, 3.0, width=64))
        # per-ray cumulative sum of deltas (exclusive), starting at near
        t_starts = torch.empty(n, dtype=torch.float64)
        for s, c in info.tolist():
            if c:
                t_starts[s:s + c] = near + torch.cumsum(torch.cat([deltas.new_zeros(1), deltas[s:s + c - 1]]), 0)
        batch = RayBatch(t_starts, t_starts + deltas, sigmas, rgbs, info, ray_indices)
        return batch.to(dtype=dtype)

    return build()


def sorted_rows(max_rows: int = 6, max_len: int = 12, *, dtype: torch.dtype = torch.float64, min_rows: int = 0,
                min_len: int = 0, n_rows: Optional[int] = None, pool=None, nan: bool = False):
    """Strategy: a ``[n_rows, n]`` tensor sorted along the last dim (per-ray sorted sequences).

    Entries are drawn either from ``pool`` (default: a few small integers and +-inf, so
    repeated values, ties across rows and constant rows are common) or from arbitrary finite
    floats of ``dtype``'s width; each row is then sorted, and some rows are made constant.
    ``n_rows`` fixes the number of rows (to pair sequences with values drawn for the same
    rays). ``nan=True`` also draws NaN entries (sorted last, as ``torch.sort`` puts them):
    search values, not sequences. Use it for searchsorted / merge / sampler property tests.
    """
    st = _st()
    width = 32 if dtype == torch.float32 else 64
    pool = [-2.0, -1.0, 0.0, 0.5, 1.0, 3.0, math.inf, -math.inf] if pool is None else list(pool)
    entry = st.one_of(st.sampled_from(pool), st.floats(-1e6, 1e6, allow_nan=False, width=width))
    if nan:
        entry = st.one_of(entry, st.just(math.nan))

    @st.composite
    def build(draw):
        rows = n_rows if n_rows is not None else draw(st.integers(min_rows, max_rows))
        n = draw(st.integers(min_len, max_len))
        data = draw(st.lists(st.lists(entry, min_size=n, max_size=n), min_size=rows, max_size=rows))
        x = torch.tensor(data, dtype=dtype).reshape(rows, n)
        x = torch.sort(x, dim=-1).values
        if rows and n and draw(st.booleans()):
            r = draw(st.integers(0, rows - 1))
            x[r] = x[r, 0]
        return x

    return build()
