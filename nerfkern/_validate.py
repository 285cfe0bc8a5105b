"""Input validation shared by every public op. Runs before any kernel is launched.

Two kinds of checks:

* **structural** (types, dtypes, devices, shapes): free, always on;
* **value** checks (``packed_info`` ranges and order, sorted ``ray_indices`` in range,
  ``t_ends >= t_starts``, non-negative densities, ...): each is a reduction over the input
  and, on CUDA, a device-to-host sync. They are on by default; turn them off with
  :func:`set_value_checks` or the environment variable ``NERFKERN_CHECK_VALUES=0``. They are
  skipped while ``torch.compile`` traces (data-dependent branches would break the graph).

The kernels clamp every segment into the buffers, so with value checks off malformed input
gives meaningless numbers but never an out-of-bounds access.
"""

from __future__ import annotations

import numbers
import os
from dataclasses import dataclass
from typing import Optional

import torch

_FLOATS = (torch.float32, torch.float64)
_INT32_MAX = 2**31 - 1
_value_checks = os.environ.get("NERFKERN_CHECK_VALUES", "1").strip().lower() not in ("0", "false", "no", "off")


def set_value_checks(enabled: bool) -> bool:
    """Enable or disable the value checks (those that cost a reduction and a device sync).

    Returns the previous setting, so a caller can restore it.
    """
    global _value_checks
    previous, _value_checks = _value_checks, bool(enabled)
    return previous


def value_checks_enabled() -> bool:
    """Whether value checks run now (never while ``torch.compile`` traces)."""
    return _value_checks and not torch.compiler.is_compiling()


def _shape(t: torch.Tensor) -> str:
    return "[" + ", ".join(str(s) for s in t.shape) + "]"


def check_tensor(name: str, t, *, dtype: Optional[torch.dtype] = None, dim: Optional[int] = None) -> torch.Tensor:
    """Check that ``t`` is a tensor (optionally of a dtype and a number of dims)."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if dtype is not None and t.dtype != dtype:
        raise TypeError(f"{name} must have dtype {dtype}, got {t.dtype}")
    if dim is not None and t.dim() != dim:
        raise ValueError(f"{name} must be {dim}-D, got shape {_shape(t)}")
    if t.numel() > _INT32_MAX:
        raise ValueError(f"{name} has {t.numel()} elements; nerfkern supports at most 2**31 - 1")
    return t


def check_floats(**tensors: Optional[torch.Tensor]) -> tuple[torch.dtype, torch.device]:
    """Check that the given tensors share one float dtype (float32/float64) and one device.

    ``None`` entries are skipped. Returns ``(dtype, device)`` of the first tensor.
    """
    first_name, first = None, None
    for name, t in tensors.items():
        if t is None:
            continue
        check_tensor(name, t)
        if t.dtype not in _FLOATS:
            raise TypeError(f"{name} must be float32 or float64, got {t.dtype}")
        if first is None:
            first_name, first = name, t
            continue
        if t.dtype != first.dtype:
            raise TypeError(f"mixed dtypes: {name} is {t.dtype} but {first_name} is {first.dtype}")
        if t.device != first.device:
            raise ValueError(f"mixed devices: {name} is on {t.device} but {first_name} is on {first.device}")
    if first is None:
        raise TypeError("no input tensor given")
    if first.device.type not in ("cpu", "cuda"):
        raise ValueError(f"{first_name} is on {first.device}; nerfkern supports cpu and cuda tensors")
    return first.dtype, first.device


def check_same_shape(ref_name: str, ref: torch.Tensor, **tensors: Optional[torch.Tensor]) -> None:
    for name, t in tensors.items():
        if t is not None and t.shape != ref.shape:
            raise ValueError(f"{name} must have the shape of {ref_name}: {name} is {_shape(t)}, "
                             f"{ref_name} is {_shape(ref)}")


def check_values(condition: torch.Tensor, message: str) -> None:
    """Raise ``ValueError(message)`` unless the boolean tensor is all true (a value check)."""
    if value_checks_enabled() and condition.numel() > 0 and not bool(condition.all()):
        raise ValueError(message)


def check_range(message: str, x: torch.Tensor, low: float = 0.0, high: Optional[float] = None) -> None:
    """Value check: ``low <= x`` (and ``x <= high``) everywhere, no NaN; else ``ValueError(message)``.

    One min (or min-max) reduction, which propagates NaN, so NaN fails: 0.09 ms over 786k
    float32 values on 2 CPU threads, where ``(x >= low).all()`` takes 0.40 ms (it writes a
    boolean tensor first).
    """
    if not value_checks_enabled() or x.numel() == 0:
        return
    x = x.detach()
    if high is None:
        ok = bool(x.min() >= low)
    else:
        lo, hi = torch.aminmax(x)
        ok = bool((lo >= low) & (hi <= high))
    if not ok:
        raise ValueError(message)


def check_ordered(message: str, low: torch.Tensor, high: torch.Tensor) -> None:
    """Value check: ``low <= high`` elementwise (NaN fails); else ``ValueError(message)``.

    One min-reduction of ``high - low`` (0.28 ms over 786k float32 pairs, against 0.40 ms for
    ``(high >= low).all()``); only when that fails does the exact comparison decide, since
    ``inf - inf`` is NaN although ``inf <= inf``.
    """
    if not value_checks_enabled() or high.numel() == 0:
        return
    if not bool((high.detach() - low.detach()).min() >= 0):
        check_values(high >= low, message)


def check_real(name: str, value, *, low: Optional[float] = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    value = float(value)
    if value != value or (low is not None and value < low):
        raise ValueError(f"{name} must be a number >= {low}, got {value}")
    return value


@dataclass(frozen=True)
class Layout:
    """Where each ray's samples live in a flat buffer of ``n_samples`` samples.

    What the kernels see: ``stride > 0``, ray ``r`` owns ``[r*stride, (r+1)*stride)`` and
    ``packed_info`` is an empty placeholder; ``stride == 0``, ``packed_info`` int64
    ``[n_rays, 2]`` gives (start, count). ``batched`` says what the caller passed (a batched
    input with 0 samples per ray runs as all-empty packed rays); ``batch_shape`` is the
    leading shape of a batched input (``()`` when packed). ``covers_all`` is True when every
    sample is known to belong to a ray; otherwise (a packed layout with gaps, or value checks
    off) per-sample outputs must be zero-initialised, since no ray writes the gaps.
    """

    n_rays: int
    n_samples: int
    packed_info: torch.Tensor
    stride: int
    batched: bool
    batch_shape: tuple
    covers_all: bool = True


def check_packed_info(packed_info, n_samples: int, device: torch.device) -> tuple[torch.Tensor, bool]:
    """Check ``packed_info``; return it contiguous and whether its segments cover every sample
    (known only when value checks run; they are ordered and disjoint, so coverage means the
    counts add up to ``n_samples``)."""
    check_tensor("packed_info", packed_info, dtype=torch.int64)
    if packed_info.dim() != 2 or packed_info.shape[1] != 2:
        raise ValueError(f"packed_info must have shape [n_rays, 2], got {_shape(packed_info)}")
    if packed_info.device != device:
        raise ValueError(f"packed_info is on {packed_info.device} but the samples are on {device}")
    if value_checks_enabled() and packed_info.shape[0] > 0:
        starts, counts = packed_info[:, 0], packed_info[:, 1]
        check_values(counts >= 0, "packed_info counts must be >= 0")
        check_values(starts >= 0, "packed_info starts must be >= 0")
        check_values(starts + counts <= n_samples, f"packed_info segments must lie within the {n_samples} samples")
        nonempty = counts > 0
        s, e = starts[nonempty], (starts + counts)[nonempty]
        check_values(s[1:] >= e[:-1], "packed_info segments must be in ray order and must not overlap")
        covers_all = int(counts.sum()) == n_samples
    else:
        covers_all = n_samples == 0
    return packed_info.contiguous(), covers_all


def check_ray_indices(ray_indices, n_samples: int, n_rays, device: torch.device) -> int:
    """Check sorted ``ray_indices`` and return ``n_rays`` (inferred as max + 1 if None: a sync)."""
    check_tensor("ray_indices", ray_indices, dtype=torch.int64, dim=1)
    if ray_indices.shape[0] != n_samples:
        raise ValueError(f"ray_indices must have one entry per sample ({n_samples}), got {ray_indices.shape[0]}")
    if ray_indices.device != device:
        raise ValueError(f"ray_indices is on {ray_indices.device} but the samples are on {device}")
    if n_rays is None:
        n_rays = int(ray_indices.max()) + 1 if n_samples > 0 else 0
    if isinstance(n_rays, bool) or not isinstance(n_rays, int):
        raise TypeError(f"n_rays must be an int, got {type(n_rays).__name__}")
    if n_rays < 0:
        raise ValueError(f"n_rays must be >= 0, got {n_rays}")
    if value_checks_enabled() and n_samples > 0:
        check_values(ray_indices[1:] >= ray_indices[:-1], "ray_indices must be sorted (non-decreasing)")
        check_values((ray_indices >= 0) & (ray_indices < n_rays), f"ray_indices must lie in [0, n_rays={n_rays})")
    return n_rays


def resolve_layout(
    name: str,
    x: torch.Tensor,
    packed_info=None,
    ray_indices=None,
    n_rays=None,
    *,
    batched_dims: Optional[int] = None,
    value_dims: int = 0,
) -> Layout:
    """Resolve the sample layout of per-sample tensor ``x`` named ``name``.

    Packed when ``packed_info`` or ``ray_indices`` is given: ``x`` is ``[n_samples, *value]``.
    Otherwise batched: ``x`` is ``[..., n_samples_per_ray, *value]`` (exactly
    ``batched_dims`` leading dims if given). ``value_dims`` trailing dims are per-sample values.
    """
    device = x.device
    if packed_info is not None and ray_indices is not None:
        raise ValueError("give either packed_info or ray_indices, not both")
    if packed_info is None and ray_indices is None:
        if n_rays is not None:
            raise ValueError("n_rays is only used with ray_indices")
        n_lead = x.dim() - value_dims
        if n_lead < 1 or (batched_dims is not None and n_lead != batched_dims):
            want = f"{batched_dims}" if batched_dims is not None else "at least 1"
            raise ValueError(
                f"{name} must be batched with {want} sample dim(s) (or packed: pass packed_info or ray_indices), "
                f"got shape {_shape(x)}"
            )
        batch_shape = tuple(x.shape[: n_lead - 1])
        stride = x.shape[n_lead - 1]
        rays = 1
        for s in batch_shape:
            rays *= s
        if stride == 0:  # rays without samples: express as an all-empty packed layout
            info = torch.zeros((rays, 2), dtype=torch.int64, device=device)
            return Layout(rays, 0, info, 0, True, batch_shape)
        from nerfkern._launch import empty_layout

        return Layout(rays, rays * stride, empty_layout(device), stride, True, batch_shape)
    if x.dim() != 1 + value_dims:
        raise ValueError(f"packed {name} must be {1 + value_dims}-D [n_samples{', ...' if value_dims else ''}], got {_shape(x)}")
    n_samples = x.shape[0]
    if packed_info is not None:
        info, covers_all = check_packed_info(packed_info, n_samples, device)
        return Layout(info.shape[0], n_samples, info, 0, False, (), covers_all)
    n_rays = check_ray_indices(ray_indices, n_samples, n_rays, device)
    from nerfkern.scan import _pack_info

    # sorted indices in [0, n_rays) put every sample in a ray; unchecked ones may not
    covers_all = value_checks_enabled() or n_samples == 0
    return Layout(n_rays, n_samples, _pack_info(ray_indices.contiguous(), n_rays), 0, False, (), covers_all)


def check_int(name: str, value, *, low: Optional[int] = None) -> int:
    """Check that ``value`` is an integer (a Python or numpy int, not a bool), optionally
    ``>= low``; returns it as a Python int."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if low is not None and value < low:
        raise ValueError(f"{name} must be >= {low}, got {value}")
    return int(value)


def check_sorted(name: str, x: torch.Tensor, packed_info: Optional[torch.Tensor] = None,
                 plus: Optional[torch.Tensor] = None) -> None:
    """Value check: ``x`` (or ``x + plus``) is non-decreasing and NaN-free along each ray.

    Batched ``x [..., n]`` along the last dim, or packed ``x [n_samples]`` within each
    ``packed_info`` segment (already validated). One Warp pass over the data writes a flag per
    ray (a fraction of the cost of torch comparisons over shifted views), then one small
    reduction (on CUDA, a device sync).
    """
    if not value_checks_enabled() or x.numel() == 0:
        return
    from nerfkern._launch import arr, launch
    from nerfkern.kernels import sampling as K

    if packed_info is None:
        stride = x.shape[-1]
        n_rays = x.numel() // stride
        packed_info = torch.empty((0, 2), dtype=torch.int64, device=x.device)
    else:
        stride, n_rays = 0, packed_info.shape[0]
    flat = x.detach().contiguous().reshape(-1)
    other = flat if plus is None else plus.detach().contiguous().reshape(-1)
    bad = torch.empty((n_rays,), dtype=torch.int32, device=x.device)
    launch(K.sorted_check_kernel, n_rays, [arr(packed_info), stride, arr(flat), arr(other), int(plus is not None),
                                           arr(bad)], x.device, flat.shape[0])
    if n_rays > 0 and bool(bad.any()):
        ray = int(bad.nonzero()[0, 0])
        raise ValueError(f"{name} must be sorted (non-decreasing, no NaN) along each ray; ray {ray} is not")
