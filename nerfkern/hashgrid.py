"""Multiresolution hash-grid encoding (Instant-NGP), a torch custom op over Warp kernels, and
:class:`HashGridEncoding`, the ``nn.Module`` holding its table.

The definition is the paper's (Müller et al. 2022, eq. 1-4 without tiny-cuda-nn's half-cell
offset); :func:`hash_grid_encoding` documents it exactly and
:func:`nerfkern.reference.hashgrid.hash_grid_encoding` is its pure-torch twin.
"""

from __future__ import annotations

import math
from typing import Optional

import torch
from torch import Tensor, nn

from nerfkern import _checks as C
from nerfkern._launch import arr, empty_output, in_fake_mode, launch
from nerfkern._op import KernelOp
from nerfkern.kernels import hashgrid as K

__all__ = ["hash_grid_encoding", "level_resolutions", "HashGridEncoding"]

#: Largest level resolution accepted (coordinates ``N_l + 1`` stay below ``2^31``).
MAX_RESOLUTION = 2**30
#: Largest ``N * L`` (point-levels) of one call: the CUDA deterministic backward sorts ``8 N L``
#: int32-indexed keys.
MAX_POINT_LEVELS = (2**31 - 1) // 8


def level_resolutions(n_levels: int, base_resolution: int, per_level_scale: float) -> list:
    """``N_l = floor(base_resolution * per_level_scale ** l)`` for ``l = 0 .. n_levels - 1``,
    evaluated in float64 (Python floats), as ints. The twin computes them with the same
    expression."""
    return [math.floor(base_resolution * per_level_scale ** level) for level in range(n_levels)]


_res_cache: dict = {}


def _resolutions(n_levels: int, base_resolution: int, per_level_scale: float, device: torch.device) -> Tensor:
    """The int32 ``[L]`` tensor of :func:`level_resolutions` on ``device``, cached (one host
    to device copy per configuration, none while a CUDA graph is captured after warm-up)."""
    if in_fake_mode():
        return torch.empty((n_levels,), dtype=torch.int32, device=device)
    key = (n_levels, base_resolution, per_level_scale, device)
    t = _res_cache.get(key)
    if t is None:
        if len(_res_cache) >= 256:
            _res_cache.clear()
        values = level_resolutions(n_levels, base_resolution, per_level_scale)
        t = _res_cache[key] = torch.tensor(values, dtype=torch.int32, device=device)
    return t


# ---------------------------------------------------------------------- table gradient

#: How the table gradient is scattered: ``None`` picks by device and ``deterministic``
#: (CPU: "levels"; CUDA: "sorted" if deterministic else "atomic"). Tests set it to run every
#: strategy on the CPU ("atomic" then runs on one CPU thread, where adds are sequential).
_TABLE_GRAD_STRATEGY: Optional[str] = None


def _strategy(device: torch.device, deterministic: bool) -> str:
    if _TABLE_GRAD_STRATEGY is not None:
        return _TABLE_GRAD_STRATEGY
    if device.type == "cpu":
        return "levels"
    return "sorted" if deterministic else "atomic"


#: Whether ``F = 2`` runs the kernels that read and write rows as 2-vectors (the same results,
#: bit for bit): ``None`` on the CPU. Tests set it to False to run the scalar kernels on ``F = 2``.
_PAIRS: Optional[bool] = None


def _pairs(device: torch.device, n_features: int) -> bool:
    return n_features == 2 and (device.type == "cpu" if _PAIRS is None else _PAIRS)


def _table_grad(x: Tensor, grad_out: Tensor, res: Tensor, shape, deterministic: bool) -> Tensor:
    n_levels, table_size, n_features = shape
    n = x.shape[0]
    flat_x, flat_g = arr(x.reshape(-1)), arr(grad_out.reshape(-1))
    strategy = _strategy(x.device, deterministic)
    if strategy == "levels":
        grad = empty_output(shape, x.dtype, x.device)  # each level thread zeroes its own level
        if _pairs(x.device, n_features):
            launch(K.hash_grid_encoding_bwd_table_pairs_kernel, n_levels,
                   [flat_x, arr(grad_out.reshape(-1, 2), vec=2), arr(res), n, n_levels, table_size, _prefetch(grad),
                    arr(grad.reshape(-1, 2), vec=2)], x.device, 8 * n * n_levels)
            return grad
        launch(K.hash_grid_encoding_bwd_table_kernel, n_levels,
               [flat_x, flat_g, arr(res), n, n_levels, table_size, n_features, _prefetch(grad),
                arr(grad.reshape(-1))], x.device, 8 * n * n_levels)
        return grad
    grad = torch.zeros(shape, dtype=x.dtype, device=x.device)
    if n == 0:
        return grad
    if strategy == "atomic":
        work = 0 if x.device.type == "cpu" else 8 * n * n_levels  # never split on the CPU
        launch(K.hash_grid_encoding_bwd_table_atomic_kernel, n * n_levels,
               [flat_x, flat_g, arr(res), n, n_levels, table_size, n_features, arr(grad.reshape(-1))], x.device, work)
        return grad
    # "sorted": keys of all 8 N L contributions, stable sort, one thread per run of equal keys
    keys = torch.empty((8 * n * n_levels,), dtype=torch.int32, device=x.device)
    launch(K.hash_grid_encoding_bwd_keys_kernel, n * n_levels, [flat_x, arr(res), n, table_size, arr(keys)],
           x.device, 2 * n * n_levels)
    sorted_keys, order = torch.sort(keys, stable=True)
    launch(K.hash_grid_encoding_bwd_segments_kernel, keys.shape[0],
           [flat_x, flat_g, arr(res), arr(sorted_keys), arr(order), n, n_levels, table_size, n_features,
            arr(grad.reshape(-1))], x.device, keys.shape[0])
    return grad


# ------------------------------------------------------------------------------ the op

#: Points per forward thread on the CPU (one level each; CUDA runs one point per thread).
_FWD_BLOCK = 64
#: CPU kernels prefetch the rows of the point this many ahead when a level's table has at least
#: PREFETCH_MIN_LEVEL_BYTES (the table gradient's scatter) or PREFETCH_MIN_LEVEL_BYTES_FORWARD
#: (the forward's gathers, which gained from it from 512 KiB levels on: figures in bench/README.md).
PREFETCH_DISTANCE = 8
PREFETCH_MIN_LEVEL_BYTES = 1 << 20
PREFETCH_MIN_LEVEL_BYTES_FORWARD = 1 << 19


def _prefetch(table: Tensor, forward: bool = False) -> int:
    level_bytes = table.shape[1] * table.shape[2] * table.element_size()
    least = PREFETCH_MIN_LEVEL_BYTES_FORWARD if forward else PREFETCH_MIN_LEVEL_BYTES
    return PREFETCH_DISTANCE if table.device.type == "cpu" and level_bytes >= least else 0


def _forward(x: Tensor, table: Tensor, base_resolution: int, per_level_scale: float, deterministic: bool) -> Tensor:
    n_levels, table_size, n_features = table.shape
    n = x.shape[0]
    out = empty_output((n, n_levels * n_features), x.dtype, x.device)
    res = _resolutions(n_levels, base_resolution, per_level_scale, x.device)
    block = _FWD_BLOCK if x.device.type == "cpu" else 1
    if _pairs(x.device, n_features):
        launch(K.hash_grid_encoding_fwd_pairs_kernel, n_levels * ((n + block - 1) // block),
               [arr(x.reshape(-1)), arr(table.reshape(-1, 2), vec=2), arr(res), n, n_levels, table_size, block,
                _prefetch(table, forward=True), arr(out.reshape(-1, 2), vec=2)], x.device, 4 * n * n_levels)
        return out
    launch(K.hash_grid_encoding_fwd_kernel, n_levels * ((n + block - 1) // block),
           [arr(x.reshape(-1)), arr(table.reshape(-1)), arr(res), n, n_levels, table_size, n_features, block,
            _prefetch(table, forward=True), arr(out.reshape(-1))], x.device, 4 * n * n_levels)
    return out


def _backward(saved, grads, needs) -> dict:
    x, table = saved.x, saved.table
    n_levels, table_size, n_features = table.shape
    res = _resolutions(n_levels, saved.base_resolution, saved.per_level_scale, x.device)
    result = {}
    if needs.table:
        result["table"] = _table_grad(x, grads.out, res, tuple(table.shape), saved.deterministic)
    if needs.x:
        grad_x = empty_output(x.shape, x.dtype, x.device)
        launch(K.hash_grid_encoding_bwd_x_kernel, x.shape[0],
               [arr(x.reshape(-1)), arr(table.reshape(-1)), arr(grads.out.reshape(-1)), arr(res), n_levels,
                table_size, n_features, arr(grad_x.reshape(-1))], x.device, 8 * x.shape[0] * n_levels)
        result["x"] = grad_x
    return result


_hash_grid_encoding = KernelOp("hash_grid_encoding", _forward, outputs=("out",), backward=_backward,
                               differentiable=("x", "table"), save=("x", "table"))


def _check_args(x, table, base_resolution, per_level_scale, deterministic) -> tuple:
    C.check_floats(x=x, table=table)
    if x.dim() != 2 or x.shape[1] != 3:
        raise ValueError(f"x must have shape [N, 3], got {C.shape_str(x)}")
    if table.dim() != 3:
        raise ValueError(f"table must be 3-D [n_levels, table_size, n_features], got shape {C.shape_str(table)}")
    n_levels, table_size, n_features = table.shape
    if n_levels < 1 or n_features < 1:
        raise ValueError(f"table needs at least one level and one feature, got shape {C.shape_str(table)}")
    if table_size < 1 or table_size & (table_size - 1):
        raise ValueError(f"table.shape[1] (the table size T) must be a power of two, got {table_size}")
    base_resolution = C.check_int("base_resolution", base_resolution, ge=1, le=MAX_RESOLUTION)
    per_level_scale = C.check_real("per_level_scale", per_level_scale, gt=0, finite=True)
    C.check_bool("deterministic", deterministic)
    for level, r in enumerate(level_resolutions(n_levels, base_resolution, per_level_scale)):
        if not 1 <= r <= MAX_RESOLUTION:
            raise ValueError(f"per_level_scale={per_level_scale} gives level {level} the resolution "
                             f"floor({base_resolution} * {per_level_scale}**{level}) = {r}; "
                             f"every level needs 1 <= N_l <= 2**30")
    if x.shape[0] * n_levels > MAX_POINT_LEVELS or x.shape[0] * n_levels * n_features > C.INT32_MAX:
        raise ValueError(f"hash_grid_encoding of {x.shape[0]} points x {n_levels} levels exceeds "
                         f"{MAX_POINT_LEVELS} point-levels per call; encode in chunks")
    return base_resolution, per_level_scale


def hash_grid_encoding(x: Tensor, table: Tensor, base_resolution: int, per_level_scale: float, *,
                       deterministic: bool = True) -> Tensor:
    """Multiresolution hash-grid encoding of 3-D points (Instant-NGP), ``[N, 3] -> [N, L*F]``.

    ``table`` is ``[L, T, F]``: ``L`` levels of ``T`` rows (a power of two) of ``F``
    features. Every coordinate is clamped to ``[0, 1]``; then for level ``l``::

        N_l = floor(base_resolution * per_level_scale ** l)     (float64 on the host)
        p = x N_l,  i0 = min(floor(p), N_l - 1),  f = p - i0    (per axis)
        corner c = (dx, dy, dz) in {0, 1}^3 at vertex v = i0 + d, weight
        w_c = prod_axes (f if d == 1 else 1 - f)
        row_c = vx + vy (N_l+1) + vz (N_l+1)^2                  if (N_l + 1)^3 <= T (dense)
              = (vx * 1 ^ vy * 2654435761 ^ vz * 805459861) mod T  otherwise (uint32 products)
        out[:, l F : (l+1) F] = sum_c w_c table[l, row_c]

    Differentiable in ``table`` and in ``x``. The gradient with respect to ``x`` is
    ``N_l`` times the derivative of each level's trilinear interpolant (one-sided at cell
    faces: the cell is the one ``i0`` picks), zero on an axis whose coordinate lies outside
    ``[0, 1]`` (there the clamp is active; at exactly 0 and 1 it passes, as
    ``torch.clamp``'s does). No second derivatives.

    The table gradient is a scatter (many points add into one row). With
    ``deterministic=True`` every row sums its contributions in one fixed order, ascending
    point then corner, so the gradient is bitwise reproducible across runs and CPU thread
    counts: on the CPU each thread owns whole levels; on CUDA the ``8 N L`` row keys are
    stably sorted and one thread sums each row (the cost: a stable sort of ``8 N L`` int32
    keys, 16 bytes of scratch per key plus the sort's own, against one atomic add per
    contribution). ``deterministic=False`` uses float atomics on CUDA (order decided by the
    scheduler); on the CPU both settings run the deterministic per-level kernel.

    Numerics: positions and fractions in float64 (exact for float32 inputs), the eight
    weights rounded once to the table's dtype, sums in that dtype. float64 results match
    the twin to rounding; float32 results are within ``2^-21 * max_c |table[l, row_c]|``
    of the float64 encoding of the same inputs (asserted by the tests).

    Args:
        x: ``[N, 3]`` float32 or float64, cpu or cuda. Differentiable. NaN coordinates give
            NaN features (and never index outside the table).
        table: ``[L, T, F]``, same dtype and device as ``x``, ``T`` a power of two.
            Differentiable.
        base_resolution: ``N_0``, an int ``>= 1``.
        per_level_scale: the growth factor ``b > 0`` (Instant-NGP:
            ``exp(log(N_max / N_0) / (L - 1))``); every ``N_l`` must lie in ``[1, 2^30]``.
        deterministic: the table-gradient scatter mode (see above).

    Returns:
        ``[N, L*F]``, dtype and device of ``x``; column ``l F + f`` is feature ``f`` of level ``l``.

    Example:
        >>> table = torch.arange(2 * 8 * 1, dtype=torch.float64).reshape(2, 8, 1)
        >>> x = torch.tensor([[0.5, 0.0, 1.0]], dtype=torch.float64)
        >>> hash_grid_encoding(x, table, 1, 1.0).tolist()  # N_l = 1: dense 2x2x2 grid, rows 0..7
        [[4.5, 12.5]]
    """
    base_resolution, per_level_scale = _check_args(x, table, base_resolution, per_level_scale, deterministic)
    return _hash_grid_encoding(x.contiguous(), table.contiguous(), base_resolution, per_level_scale, deterministic)


# ---------------------------------------------------------------------------- module


class HashGridEncoding(nn.Module):
    """Instant-NGP's multiresolution hash encoding of 3-D points in ``[0, 1]^3``, holding its table.

    ``forward(x)`` maps ``x [..., 3]`` to ``[..., n_levels * n_features_per_level]`` with
    :func:`hash_grid_encoding` (``backend="warp"``) or its twin (``backend="torch"``).

    Args:
        n_levels: ``L`` (16).
        n_features_per_level: ``F`` (2).
        log2_hashmap_size: ``T = 2 ** log2_hashmap_size`` rows per level (19).
        base_resolution: ``N_0`` (16).
        per_level_scale: the growth factor ``b``; or give ``max_resolution`` instead, and
            ``b = exp(log(max_resolution / base_resolution) / (L - 1))`` (Instant-NGP; ``b = 1``
            for one level). Neither given: ``max_resolution = 2048`` (Instant-NGP's NeRF).
        max_resolution: see ``per_level_scale``.
        backend: ``"warp"`` (the fused op) or ``"torch"`` (the twin).
        deterministic: passed to :func:`hash_grid_encoding`.
        dtype, device: of the table (float32 and the CPU by default).

    The table is an ``nn.Parameter`` ``[L, T, F]`` initialised uniform in ``[-1e-4, 1e-4]``
    (Instant-NGP) from torch's global generator.
    """

    def __init__(self, n_levels: int = 16, n_features_per_level: int = 2, log2_hashmap_size: int = 19,
                 base_resolution: int = 16, per_level_scale: Optional[float] = None,
                 max_resolution: Optional[float] = None, *, backend: str = "warp", deterministic: bool = True,
                 dtype: Optional[torch.dtype] = None, device=None) -> None:
        super().__init__()
        self.n_levels = C.check_int("n_levels", n_levels, ge=1)
        self.n_features_per_level = C.check_int("n_features_per_level", n_features_per_level, ge=1)
        self.log2_hashmap_size = C.check_int("log2_hashmap_size", log2_hashmap_size, ge=0, le=30)
        self.base_resolution = C.check_int("base_resolution", base_resolution, ge=1, le=MAX_RESOLUTION)
        if per_level_scale is not None and max_resolution is not None:
            raise ValueError("give per_level_scale or max_resolution, not both")
        if per_level_scale is None:
            max_resolution = 2048 if max_resolution is None else max_resolution
            max_resolution = C.check_real("max_resolution", max_resolution, ge=1, finite=True)
            per_level_scale = (math.exp(math.log(max_resolution / self.base_resolution) / (self.n_levels - 1))
                               if self.n_levels > 1 else 1.0)
        self.per_level_scale = C.check_real("per_level_scale", per_level_scale, gt=0, finite=True)
        self.max_resolution = max_resolution
        self.backend = C.check_choice("backend", backend, ("warp", "torch"))
        self.deterministic = C.check_bool("deterministic", deterministic)
        self.table_size = 2**self.log2_hashmap_size
        self.n_output_dims = self.n_levels * self.n_features_per_level
        for level, r in enumerate(self.resolutions):
            if not 1 <= r <= MAX_RESOLUTION:
                raise ValueError(f"level {level} would have resolution {r}; every level needs 1 <= N_l <= 2**30")
        dtype = torch.float32 if dtype is None else dtype
        if dtype not in C.FLOATS:
            raise TypeError(f"dtype must be float32 or float64, got {dtype}")
        shape = (self.n_levels, self.table_size, self.n_features_per_level)
        device = torch.device("cpu") if device is None else torch.device(device)
        self.table = nn.Parameter(empty_output(shape, dtype, device))
        self.reset_parameters()

    @property
    def resolutions(self) -> list:
        """``N_l`` of every level (:func:`level_resolutions`)."""
        return level_resolutions(self.n_levels, self.base_resolution, self.per_level_scale)

    def reset_parameters(self) -> None:
        """Table uniform in ``[-1e-4, 1e-4]``."""
        with torch.no_grad():
            self.table.uniform_(-1e-4, 1e-4)

    def forward(self, x: Tensor) -> Tensor:
        if not isinstance(x, Tensor) or x.dim() < 1 or x.shape[-1] != 3:
            shape = C.shape_str(x) if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(f"x must have shape [..., 3], got {shape}")
        lead = x.shape[:-1]
        flat = x.reshape(-1, 3)
        if self.backend == "warp":
            out = hash_grid_encoding(flat, self.table, self.base_resolution, self.per_level_scale,
                                     deterministic=self.deterministic)
        else:
            from nerfkern.reference.hashgrid import hash_grid_encoding as twin

            out = twin(flat, self.table, self.base_resolution, self.per_level_scale, deterministic=self.deterministic)
        return out.reshape(*lead, self.n_output_dims)

    def extra_repr(self) -> str:
        return (f"n_levels={self.n_levels}, n_features_per_level={self.n_features_per_level}, "
                f"log2_hashmap_size={self.log2_hashmap_size}, base_resolution={self.base_resolution}, "
                f"per_level_scale={self.per_level_scale:.6g}, backend={self.backend!r}")
