"""Sample layouts: where each ray's samples live, as nerfacc 0.5 defines them.

* **batched**: per-sample tensors ``[..., n_samples]`` (values ``[..., n_samples, D]``),
  one ray per row;
* **packed**: per-sample tensors ``[n_samples]`` (values ``[n_samples, D]``) with
  ``packed_info`` int64 ``[n_rays, 2]`` rows of (start, count), or with sorted
  ``ray_indices`` int64 ``[n_samples]`` (the ray of each sample) and ``n_rays``.

:func:`resolve_layout` checks a layout and turns it into a :class:`Layout`, the form every
per-ray kernel takes; :func:`pack_info` converts ``ray_indices`` to ``packed_info``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from nerfkern import _checks as C
from nerfkern._launch import arr, launch
from nerfkern._op import KernelOp
from nerfkern.kernels import checks as KC
from nerfkern.kernels import pack as K

__all__ = ["Layout", "resolve_layout", "pack_info", "n_rays", "empty_layout", "check_sorted"]


@dataclass
class Layout:
    """Where each ray's samples live in a flat buffer of ``n_samples`` samples.

    What the kernels see: ``stride > 0``, ray ``r`` owns ``[r*stride, (r+1)*stride)`` and
    ``packed_info`` is an empty placeholder; ``stride == 0``, ``packed_info`` int64
    ``[n_rays, 2]`` gives (start, count). ``batched`` says what the caller passed (a batched
    input with 0 samples per ray runs as all-empty packed rays); ``batch_shape`` is the
    leading shape of a batched input (``()`` when packed). ``covers_all`` is True when every
    sample is known to belong to a ray; otherwise (a packed layout with gaps, or value checks
    off) per-sample outputs must be zero-initialised, since no ray writes the gaps. For a
    ``packed_info`` layout it is known only after the call's value checks ran.
    """

    n_rays: int
    n_samples: int
    packed_info: Tensor
    stride: int
    batched: bool
    batch_shape: tuple
    covers_all: bool = True


def n_rays(x: Tensor, packed_info: Tensor, stride: int) -> int:
    """Number of rays of a kernel layout over the flat per-sample buffer ``x``."""
    return x.shape[0] // stride if stride > 0 else packed_info.shape[0]


def empty_layout(device: torch.device) -> Tensor:
    """Placeholder ``packed_info`` for batched launches (the kernels ignore it)."""
    return torch.empty((0, 2), dtype=torch.int64, device=device)


def _check_packed_info(packed_info, device: torch.device) -> None:
    C.check_tensor("packed_info", packed_info, dtype=torch.int64)
    if packed_info.dim() != 2 or packed_info.shape[1] != 2:
        raise ValueError(f"packed_info must have shape [n_rays, 2], got {C.shape_str(packed_info)}")
    C.check_device("packed_info", packed_info, device)


def _check_packed_info_values(layout: Layout, checks: C.ValueChecks) -> None:
    """Segments in range, in ray order and disjoint; sets ``layout.covers_all`` when known."""
    info, n_samples = layout.packed_info, layout.n_samples
    if not checks.enabled or info.shape[0] == 0:
        return
    starts, counts = info[:, 0], info[:, 1]
    checks.range("packed_info counts must be >= 0", counts)
    checks.range("packed_info starts must be >= 0", starts)
    ends = starts + counts
    checks.require(ends.max() <= n_samples, f"packed_info segments must lie within the {n_samples} samples")
    # every non-empty segment starts at or after the end of every earlier non-empty one (no
    # boolean-mask indexing: its data-dependent shape would sync a CUDA device)
    empty = counts <= 0
    reach = torch.cummax(torch.where(empty, torch.zeros_like(ends), ends), 0).values
    before = torch.cat([reach.new_zeros(1), reach[:-1]])
    checks.all(empty | (starts >= before), "packed_info segments must be in ray order and must not overlap")
    # ordered, disjoint and in range: the segments cover every sample iff the counts add up
    checks.fetch(counts.sum(), lambda total: setattr(layout, "covers_all", total == n_samples))


def _check_ray_indices(ray_indices, n_samples: int, n_rays, device: torch.device,
                       checks: Optional[C.ValueChecks]) -> int:
    """Structural checks of sorted ``ray_indices``; returns ``n_rays`` (inferred as max + 1
    when None: a device sync). Value checks go into ``checks``."""
    C.check_tensor("ray_indices", ray_indices, dtype=torch.int64, dim=1)
    if ray_indices.shape[0] != n_samples:
        raise ValueError(f"ray_indices must have one entry per sample ({n_samples}), got {ray_indices.shape[0]}")
    C.check_device("ray_indices", ray_indices, device)
    if n_rays is None:
        n_rays = int(ray_indices.max()) + 1 if n_samples > 0 else 0
    n_rays = C.check_int("n_rays", n_rays, ge=0)
    if checks is not None and n_samples > 0:
        checks.all(ray_indices[1:] >= ray_indices[:-1], "ray_indices must be sorted (non-decreasing)")
        lo, hi = torch.aminmax(ray_indices)
        checks.require((lo >= 0) & (hi < n_rays), f"ray_indices must lie in [0, n_rays={n_rays})")
    return n_rays


def resolve_layout(name: str, x: Tensor, packed_info=None, ray_indices=None, n_rays=None, *,
                   checks: C.ValueChecks, batched_dims: Optional[int] = None, value_dims: int = 0) -> Layout:
    """Resolve the sample layout of the per-sample tensor ``x`` named ``name``.

    Packed when ``packed_info`` or ``ray_indices`` is given: ``x`` is ``[n_samples, *value]``.
    Otherwise batched: ``x`` is ``[..., n_samples_per_ray, *value]`` (exactly
    ``batched_dims`` leading dims if given). ``value_dims`` trailing dims are per-sample
    values. Structural errors raise at once; value checks are added to ``checks`` (the
    caller runs them, together with its own, before launching).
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
                f"got shape {C.shape_str(x)}"
            )
        batch_shape = tuple(x.shape[: n_lead - 1])
        stride = x.shape[n_lead - 1]
        rays = 1
        for s in batch_shape:
            rays *= s
        if stride == 0:  # rays without samples: express as an all-empty packed layout
            info = torch.zeros((rays, 2), dtype=torch.int64, device=device)
            return Layout(rays, 0, info, 0, True, batch_shape)
        return Layout(rays, rays * stride, empty_layout(device), stride, True, batch_shape)
    if x.dim() != 1 + value_dims:
        raise ValueError(f"packed {name} must be {1 + value_dims}-D [n_samples{', ...' if value_dims else ''}], "
                         f"got {C.shape_str(x)}")
    n_samples = x.shape[0]
    if packed_info is not None:
        _check_packed_info(packed_info, device)
        layout = Layout(packed_info.shape[0], n_samples, packed_info.contiguous(), 0, False, (),
                        covers_all=n_samples == 0)
        _check_packed_info_values(layout, checks)
        return layout
    n_rays = _check_ray_indices(ray_indices, n_samples, n_rays, device, checks)
    # sorted indices in [0, n_rays) put every sample in a ray; unchecked ones may not
    return Layout(n_rays, n_samples, _pack_info(ray_indices.contiguous(), n_rays), 0, False, (),
                  covers_all=checks.enabled or n_samples == 0)


def check_sorted(checks: C.ValueChecks, name: str, x: Tensor, packed_info: Optional[Tensor] = None,
                 plus: Optional[Tensor] = None) -> None:
    """Value check: ``x`` (or ``x + plus``) is non-decreasing and NaN-free along each ray.

    Batched ``x [..., n]`` along the last dim, or packed ``x [n_samples]`` within each
    ``packed_info`` segment. One Warp pass writes a flag per ray; the flags' maximum joins
    ``checks``.
    """
    if not checks.enabled or x.numel() == 0:
        return
    if packed_info is None:
        stride = x.shape[-1]
        rays = x.numel() // stride
        packed_info = empty_layout(x.device)
    else:
        stride, rays = 0, packed_info.shape[0]
    if rays == 0:
        return
    flat = x.detach().contiguous().reshape(-1)
    other = flat if plus is None else plus.detach().contiguous().reshape(-1)
    bad = torch.empty((rays,), dtype=torch.int32, device=x.device)
    launch(KC.sorted_check_kernel, rays, [arr(packed_info), stride, arr(flat), arr(other), int(plus is not None),
                                          arr(bad)], x.device, flat.shape[0])
    checks.require(bad.max() == 0, lambda: f"{name} must be sorted (non-decreasing, no NaN) along each ray; "
                                           f"ray {int(bad.nonzero()[0, 0])} is not")


# --------------------------------------------------------------------------- pack_info


def _pack_info_forward(ray_indices: Tensor, n_rays: int) -> Tensor:
    out = torch.empty((n_rays, 2), dtype=torch.int64, device=ray_indices.device)
    # One thread per ray, two binary searches each: tiny work, never worth splitting.
    launch(K.pack_info_kernel, n_rays, [arr(ray_indices), arr(out)], ray_indices.device)
    return out


_pack_info = KernelOp("pack_info", _pack_info_forward, outputs=("packed_info",))


def pack_info(ray_indices: Tensor, n_rays: Optional[int] = None) -> Tensor:
    """Convert sorted per-sample ``ray_indices`` to ``packed_info``.

    Args:
        ray_indices: int64 ``[n_samples]``, sorted (non-decreasing), values in ``[0, n_rays)``.
        n_rays: number of rays; inferred as ``ray_indices.max() + 1`` when None (a device sync).

    Returns:
        int64 ``[n_rays, 2]`` rows of (start, count); rays without samples get count 0.
        Not differentiable.

    Example:
        >>> pack_info(torch.tensor([0, 0, 2, 2, 2]), n_rays=4)
        tensor([[0, 2],
                [2, 0],
                [2, 3],
                [5, 0]])
    """
    C.check_tensor("ray_indices", ray_indices, dtype=torch.int64, dim=1)
    checks = C.ValueChecks()
    n_rays = _check_ray_indices(ray_indices, ray_indices.shape[0], n_rays, ray_indices.device, checks)
    checks.run()
    return _pack_info(ray_indices.contiguous(), n_rays)
