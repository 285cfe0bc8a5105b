"""Reference twins of the Gaussian-splatting tile intersection and rasterization (pure torch,
no Warp, no validation; gsplat 1.5.3's ``_torch_impl`` semantics, vectorised).

``rasterize_to_pixels`` evaluates every (pixel, Gaussian) pair of each tile's list at once,
a few tiles at a time (the tiles padded to the longest list of their group), with the
transmittance as a cumulative product and early termination as a mask; under autograd each
group is checkpointed, so memory stays that of one group.
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

#: (pixel, Gaussian) pairs evaluated together (per group of tiles)
PAIRS_PER_GROUP = 1 << 21


def _clamp_tiles(v: Tensor, hi: int) -> Tensor:
    return torch.nan_to_num(v, nan=0.0).clamp(0, hi).to(torch.int64)


def isect_tiles(means2d: Tensor, radii: Tensor, depths: Tensor, tile_size: int, tile_width: int, tile_height: int,
                sort: bool = True, segmented: bool = False, packed: bool = False, n_images: Optional[int] = None,
                image_ids: Optional[Tensor] = None,
                gaussian_ids: Optional[Tensor] = None) -> Tuple[Tensor, Tensor, Tensor]:
    """Twin of :func:`nerfkern.isect_tiles`: each Gaussian's tile box (``floor(m / s - r / s)``
    to ``ceil(m / s + r / s)``, clamped; none unless both radii are positive), one
    intersection per tile (row-major within the box, Gaussian by Gaussian), id
    ``image << (32 + tile_bits) | tile << 32 | float32 depth bits``, optionally stably sorted."""
    lead = means2d.shape[:-1]
    device = means2d.device
    m2 = means2d.reshape(-1, 2)
    r = radii.reshape(-1, 2)
    m = m2.shape[0]
    rf = r.to(means2d.dtype) / tile_size
    t = m2 / tile_size
    lo = torch.floor(t - rf)
    hi = torch.ceil(t + rf)
    x0, y0 = _clamp_tiles(lo[:, 0], tile_width), _clamp_tiles(lo[:, 1], tile_height)
    x1, y1 = _clamp_tiles(hi[:, 0], tile_width), _clamp_tiles(hi[:, 1], tile_height)
    ok = (r > 0).all(-1)
    x1 = torch.where(ok, torch.maximum(x1, x0), x0)
    y1 = torch.where(ok, torch.maximum(y1, y0), y0)
    w = x1 - x0
    counts = w * (y1 - y0)
    gauss = torch.repeat_interleave(torch.arange(m, device=device), counts)
    k = torch.arange(gauss.shape[0], device=device) - (torch.cumsum(counts, 0) - counts)[gauss]
    x = x0[gauss] + k % w[gauss].clamp(min=1)
    y = y0[gauss] + k // w[gauss].clamp(min=1)
    tile_bits = (tile_width * tile_height).bit_length()
    image = image_ids.reshape(-1).to(torch.int64)[gauss] if packed else gauss // max(lead[-1], 1)
    depth_bits = depths.reshape(-1).to(torch.float32).view(torch.int32).to(torch.int64) & 0xFFFFFFFF
    isect_ids = (image << (32 + tile_bits)) | ((y * tile_width + x) << 32) | depth_bits[gauss]
    flatten_ids = gauss.to(torch.int32)
    if sort:
        isect_ids, order = torch.sort(isect_ids, stable=True)
        flatten_ids = flatten_ids[order]
    return counts.to(torch.int32).reshape(lead), isect_ids, flatten_ids


def isect_offset_encode(isect_ids: Tensor, n_images: int, tile_width: int, tile_height: int) -> Tensor:
    """Twin of :func:`nerfkern.isect_offset_encode`: ``offsets[i, y, x]`` = the number of
    (sorted) ids whose ``id >> 32`` is below ``i << tile_bits | (y tile_width + x)``."""
    tile_bits = (tile_width * tile_height).bit_length()
    device = isect_ids.device
    keys = ((torch.arange(n_images, device=device)[:, None] << tile_bits)
            | torch.arange(tile_width * tile_height, device=device)[None, :])
    offsets = torch.searchsorted(isect_ids >> 32, keys.reshape(-1), right=False)
    return offsets.to(torch.int32).reshape(n_images, tile_height, tile_width)


def _composite(means: Tensor, conics: Tensor, colors: Tensor, opacities: Tensor, g: Tensor, valid: Tensor,
               px: Tensor, py: Tensor) -> Tuple[Tensor, Tensor]:
    """Tiles ``[B]`` with lists ``g [B, L]`` (``valid`` marks real entries) at pixel centres
    ``px, py [B, P]``: ``(sum of alpha T c [B, P, C], final T [B, P])``."""
    mean = means[g]  # [B, L, 2]
    con = conics[g]
    dx = mean[:, None, :, 0] - px[:, :, None]  # [B, P, L]
    dy = mean[:, None, :, 1] - py[:, :, None]
    a, b, c = con[:, None, :, 0], con[:, None, :, 1], con[:, None, :, 2]
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    alpha = torch.clamp_max(opacities[g][:, None, :] * torch.exp(-sigma), 0.999)
    keep = valid[:, None, :] & (sigma >= 0) & (alpha >= 1.0 / 255.0)
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    alive = keep & (torch.cumprod(1.0 - alpha.detach(), -1) > 1e-4)  # stop before T falls to 1e-4
    alpha = torch.where(alive, alpha, torch.zeros_like(alpha))
    trans = torch.cumprod(1.0 - alpha, -1)
    t_front = torch.cat([torch.ones_like(trans[..., :1]), trans[..., :-1]], -1)
    color = torch.einsum("bpl,blc->bpc", alpha * t_front, colors[g])
    return color, trans[..., -1]


def rasterize_to_pixels(means2d: Tensor, conics: Tensor, colors: Tensor, opacities: Tensor, image_width: int,
                        image_height: int, tile_size: int, isect_offsets: Tensor, flatten_ids: Tensor,
                        backgrounds: Optional[Tensor] = None, masks: Optional[Tensor] = None, packed: bool = False,
                        absgrad: bool = False) -> Tuple[Tensor, Tensor]:
    """Twin of :func:`nerfkern.rasterize_to_pixels` (same blending rules; ``absgrad`` is not
    computed). Out-of-range list bounds are clamped and out-of-range flatten ids skipped, as
    the kernels do."""
    image_dims = isect_offsets.shape[:-2]
    th, tw = isect_offsets.shape[-2:]
    channels = colors.shape[-1]
    n_images, n_tiles = math.prod(image_dims), th * tw
    device, dtype = means2d.device, colors.dtype
    means = means2d.reshape(-1, 2)
    con = conics.reshape(-1, 3)
    col = colors.reshape(-1, channels)
    op = opacities.reshape(-1)
    m, n = means.shape[0], flatten_ids.shape[0]
    offs = isect_offsets.reshape(-1).to(torch.int64)
    starts = offs.clamp(0, n)
    ends = torch.cat([offs[1:], offs.new_full((1,), n)]).clamp(0, n)
    ends = torch.maximum(ends, starts)
    counts = (ends - starts).tolist()
    starts_l = starts.tolist()
    ts = tile_size
    pix = torch.arange(ts * ts, device=device)
    local_y, local_x = pix // ts, pix % ts
    fids = flatten_ids.to(torch.int64)
    n_rays = n_images * n_tiles
    use_ckpt = torch.is_grad_enabled() and any(t.requires_grad for t in (means2d, conics, colors, opacities))
    color_parts, t_parts = [], []
    r = 0
    while r < n_rays:
        e, longest = r, 0
        while e < n_rays and (e == r or (e - r + 1) * ts * ts * max(longest, counts[e]) <= PAIRS_PER_GROUP):
            longest = max(longest, counts[e])
            e += 1
        rays = torch.arange(r, e, device=device)
        tile = rays % n_tiles
        px = ((tile % tw)[:, None] * ts + local_x[None, :]).to(dtype) + 0.5
        py = ((tile // tw)[:, None] * ts + local_y[None, :]).to(dtype) + 0.5
        if longest == 0:
            color_parts.append(torch.zeros((e - r, ts * ts, channels), dtype=dtype, device=device))
            t_parts.append(torch.ones((e - r, ts * ts), dtype=dtype, device=device))
        else:
            k = torch.arange(longest, device=device)
            idx = torch.tensor(starts_l[r:e], device=device)[:, None] + k[None, :]
            valid = k[None, :] < torch.tensor(counts[r:e], device=device)[:, None]
            g = fids[idx.clamp(max=max(n - 1, 0))]
            valid = valid & (g >= 0) & (g < m)
            g = torch.where(valid, g, torch.zeros_like(g))
            args = (means, con, col, op, g, valid, px, py)
            out = checkpoint(_composite, *args, use_reentrant=False) if use_ckpt else _composite(*args)
            color_parts.append(out[0])
            t_parts.append(out[1])
        r = e
    color = torch.cat(color_parts).reshape(n_images, n_tiles, ts * ts, channels)
    t_final = torch.cat(t_parts).reshape(n_images, n_tiles, ts * ts)
    alpha = 1.0 - t_final
    if masks is not None:
        keep = masks.reshape(n_images, n_tiles, 1)
        color = torch.where(keep[..., None], color, torch.zeros_like(color))
        t_final = torch.where(keep, t_final, torch.ones_like(t_final))
        alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    if backgrounds is not None:
        color = color + t_final[..., None] * backgrounds.reshape(n_images, 1, 1, channels)

    def image(x: Tensor, c: int) -> Tensor:
        x = x.reshape(n_images, th, tw, ts, ts, c).permute(0, 1, 3, 2, 4, 5).reshape(n_images, th * ts, tw * ts, c)
        return x[:, :image_height, :image_width].reshape(image_dims + (image_height, image_width, c))

    return image(color, channels), image(alpha, 1)
