"""3D Gaussian splatting: rasterization (gsplat 1.5.3's ``rasterize_to_pixels``, same name,
arguments, defaults, shapes and returns), a torch custom op over Warp kernels with a
hand-written backward. The tile lists it walks come from ``isect_tiles`` and
``isect_offset_encode`` (:mod:`nerfkern.splat_projection`).

The pipeline, for projected Gaussians (means, conics, opacities, radii, depths)::

    tiles_per_gauss, isect_ids, flatten_ids = isect_tiles(means2d, radii, depths, tile_size, tw, th)
    isect_offsets = isect_offset_encode(isect_ids, n_images, tw, th)
    render_colors, render_alphas = rasterize_to_pixels(means2d, conics, colors, opacities, W, H,
                                                       tile_size, isect_offsets, flatten_ids)
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
from torch import Tensor

from nerfkern import _checks as C
from nerfkern._launch import empty_output, launch, launch_plan
from nerfkern._op import KernelOp
from nerfkern.kernels import splat_raster as K
from nerfkern.splat_projection import _check_index, isect_offset_encode, isect_tiles

# the binning ops live in splat_projection; named here too, beside their twins in reference.splat_raster
__all__ = ["isect_tiles", "isect_offset_encode", "rasterize_to_pixels"]

# ------------------------------------------------------------------ rasterize_to_pixels


def _raster_forward(means2d: Tensor, conics: Tensor, colors: Tensor, opacities: Tensor, backgrounds: Tensor,
                    absgrad_sink: Tensor, masks: Tensor, isect_offsets: Tensor, flatten_ids: Tensor,
                    image_width: int, image_height: int, tile_size: int, tile_width: int,
                    n_images: int) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    channels = colors.shape[1]
    device = means2d.device
    n_pix = n_images * image_height * image_width
    n = flatten_ids.shape[0]
    render_colors = empty_output((n_images, image_height, image_width, channels), colors.dtype, device)
    render_alphas = empty_output((n_images, image_height, image_width, 1), colors.dtype, device)
    final_ts = empty_output((n_images, image_height, image_width), colors.dtype, device)
    ends = torch.empty((n_images, image_height, image_width), dtype=torch.int32, device=device)
    # each Gaussian's row and pixel box, copied per intersection in list order
    gauss_data, gauss_boxes = _prepare(means2d, conics, colors, opacities, image_width, image_height)
    isect_data = torch.empty((n, 7 + channels), dtype=colors.dtype, device=device)
    isect_boxes = torch.empty((n, 4), dtype=torch.int32, device=device)
    launch(K.rasterize_to_pixels_pack_kernel, n,
           [gauss_data.view(-1), gauss_boxes.view(-1), flatten_ids, channels, isect_data.view(-1),
            isect_boxes.view(-1)], device, 2 * n)
    n_rays = isect_offsets.shape[0]
    launch(K.rasterize_to_pixels_fwd_kernel, n_rays,
           [isect_data.view(-1), isect_boxes.view(-1), flatten_ids.new_empty((0,)), backgrounds.view(-1), masks,
            isect_offsets, channels, image_width, image_height, tile_size, tile_width, n_rays // max(n_images, 1),
            render_colors.view(-1), render_alphas.view(-1), final_ts.view(-1), ends.view(-1)], device,
           max(n_pix, n * tile_size))
    return render_colors, render_alphas, final_ts, ends, isect_data, isect_boxes


def _prepare(means2d: Tensor, conics: Tensor, colors: Tensor, opacities: Tensor, image_width: int,
             image_height: int) -> Tuple[Tensor, Tensor]:
    """Each Gaussian's row ``[M, 7 + C]`` and pixel box ``[M, 4]`` (kernels' module docstring)."""
    m, channels = colors.shape
    gauss_data = torch.empty((m, 7 + channels), dtype=colors.dtype, device=colors.device)
    gauss_boxes = torch.empty((m, 4), dtype=torch.int32, device=colors.device)
    launch(K.rasterize_to_pixels_prepare_kernel, m,
           [means2d.view(-1), conics.view(-1), colors.view(-1), opacities, channels, image_width, image_height,
            gauss_data.view(-1), gauss_boxes.view(-1)], colors.device, 4 * m)
    return gauss_data, gauss_boxes


def _render_forward(means2d: Tensor, conics: Tensor, colors: Tensor, opacities: Tensor, backgrounds: Tensor,
                    masks: Tensor, isect_offsets: Tensor, flatten_ids: Tensor, image_width: int, image_height: int,
                    tile_size: int, tile_width: int, n_images: int) -> Tuple[Tensor, Tensor]:
    """The forward alone (no backward to feed): the walk reads each Gaussian's prepared row
    through the flatten ids, and no per-intersection copy, ``ends`` or ``final_ts`` is kept.
    The same values in the same order as :func:`_raster_forward`, so the same bits."""
    channels = colors.shape[1]
    device = means2d.device
    n_pix = n_images * image_height * image_width
    render_colors = empty_output((n_images, image_height, image_width, channels), colors.dtype, device)
    render_alphas = empty_output((n_images, image_height, image_width, 1), colors.dtype, device)
    final_ts = empty_output((n_pix,), colors.dtype, device)
    gauss_data, gauss_boxes = _prepare(means2d, conics, colors, opacities, image_width, image_height)
    n_rays = isect_offsets.shape[0]
    if flatten_ids.shape[0] == 0:  # no list: an empty row index would mean "packed rows"
        flatten_ids = flatten_ids.new_full((1,), -1)
    launch(K.rasterize_to_pixels_fwd_kernel, n_rays,
           [gauss_data.view(-1), gauss_boxes.view(-1), flatten_ids, backgrounds.view(-1), masks, isect_offsets,
            channels, image_width, image_height, tile_size, tile_width, n_rays // max(n_images, 1),
            render_colors.view(-1), render_alphas.view(-1), final_ts, flatten_ids.new_empty((0,))], device,
           max(n_pix, flatten_ids.shape[0] * tile_size))
    return render_colors, render_alphas


def _per_gaussian(flatten_ids: Tensor, values: Tensor, m: int, width: int) -> Tensor:
    """``[m, width]``: the rows of ``values [n, width]`` summed per Gaussian ``flatten_ids``, in
    intersection order (one ``index_add_``; an id outside ``[0, m)``, whose rows are zeros,
    adds them to row 0)."""
    ids = flatten_ids.to(torch.int64)
    ids = torch.where((ids >= 0) & (ids < m), ids, torch.zeros_like(ids))
    return torch.zeros((m, width), dtype=values.dtype, device=values.device).index_add_(0, ids, values.view(-1, width))


def _raster_backward(saved, grads, needs) -> dict:
    means2d, colors, flatten_ids = saved.means2d, saved.colors, saved.flatten_ids
    m, channels, n = means2d.shape[0], colors.shape[1], flatten_ids.shape[0]
    dtype, device = means2d.dtype, means2d.device
    n_images, n_rays = saved.n_images, saved.isect_offsets.shape[0]
    absgrad = saved.absgrad_sink.numel() > 0
    # d/d (mx, my, a, b, c, o), then the colours: summed per Gaussian in the kernel when one
    # launch walks every tile on one thread, else per intersection and summed here
    width = 6 + channels
    work = n * saved.tile_size * saved.tile_size
    threads = 1 if device.type == "cuda" else torch.get_num_threads()
    per_gaussian = launch_plan(device.type, device.index, n_rays, work, num_threads=threads).path == "cpu"
    rows = m if per_gaussian else n
    isect = torch.zeros((rows * width,), dtype=dtype, device=device)
    isect_abs = torch.zeros((2 * rows if absgrad else 0,), dtype=dtype, device=device)
    scratch = torch.empty((8 * saved.final_ts.numel(),), dtype=dtype, device=device)
    launch(K.rasterize_to_pixels_bwd_kernel, n_rays,
           [saved.isect_data.view(-1), saved.isect_boxes.view(-1), saved.backgrounds.view(-1), saved.masks,
            saved.isect_offsets, saved.final_ts.view(-1), saved.ends.view(-1), grads.render_colors.view(-1),
            grads.render_alphas.view(-1), channels, saved.image_width, saved.image_height, saved.tile_size,
            saved.tile_width, n_rays // max(n_images, 1), int(absgrad), flatten_ids, int(per_gaussian), scratch,
            isect, isect_abs], device, work)
    if per_gaussian:
        sums, abs_sums = isect.view(m, width), isect_abs.view(-1, 2)
    else:
        sums = _per_gaussian(flatten_ids, isect, m, width)
        abs_sums = _per_gaussian(flatten_ids, isect_abs, m, 2) if absgrad and needs.absgrad_sink else None

    def part(cols) -> Tensor:  # the op's outputs may not alias one another: each its own copy
        return sums[:, cols].clone(memory_format=torch.contiguous_format)

    out = {"means2d": part(slice(0, 2)) if needs.means2d else None,
           "conics": part(slice(2, 5)) if needs.conics else None,
           "colors": part(slice(6, None)) if needs.colors else None,
           "opacities": part(5) if needs.opacities else None,
           "absgrad_sink": abs_sums if absgrad and needs.absgrad_sink else None}
    if needs.backgrounds and saved.backgrounds.numel() > 0:
        hw = saved.image_height * saved.image_width
        out["backgrounds"] = (grads.render_colors.view(n_images, hw, channels)
                              * saved.final_ts.view(n_images, hw, 1)).sum(1)
    return out


_raster_op = KernelOp("rasterize_to_pixels", _raster_forward,
                      outputs=("render_colors", "render_alphas", "final_ts", "ends", "isect_data", "isect_boxes"),
                      backward=_raster_backward,
                      differentiable=("means2d", "conics", "colors", "opacities", "backgrounds", "absgrad_sink"),
                      differentiable_outputs=("render_colors", "render_alphas"),
                      save=("means2d", "conics", "colors", "opacities", "backgrounds", "absgrad_sink", "masks",
                            "isect_offsets", "flatten_ids", "final_ts", "ends", "isect_data", "isect_boxes"))


_render_op = KernelOp("rasterize_to_pixels_render", _render_forward, outputs=("render_colors", "render_alphas"))


def rasterize_trusted(means2d: Tensor, conics: Tensor, colors: Tensor, opacities: Tensor, image_width: int,
                      image_height: int, tile_size: int, isect_offsets: Tensor,
                      flatten_ids: Tensor) -> Tuple[Tensor, Tensor]:
    """:func:`rasterize_to_pixels` of one image, forward only and without its checks (the
    caller's lists come from :func:`isect_tiles` and :func:`isect_offset_encode` of these
    Gaussians): ``means2d [M, 2]``, ``conics [M, 3]``, ``colors [M, C]``, ``opacities [M]``,
    ``isect_offsets [tile_height, tile_width]``, ``flatten_ids [n_isects]``; no backgrounds or
    masks. Returns ``render_colors [H, W, C]``, ``render_alphas [H, W, 1]``, the same bits."""
    m, channels = colors.shape
    tile_height, tile_width = isect_offsets.shape[-2:]
    rc, ra = _render_op(means2d.reshape(m, 2).contiguous(), conics.reshape(m, 3).contiguous(), colors.contiguous(),
                        opacities.reshape(m).contiguous(), means2d.new_zeros((0,)),
                        means2d.new_zeros((0,), dtype=torch.int32), isect_offsets.reshape(-1).to(torch.int32)
                        .contiguous(), flatten_ids.to(torch.int32).contiguous(), image_width, image_height, tile_size,
                        tile_width, 1)
    return rc.reshape(image_height, image_width, channels), ra.reshape(image_height, image_width, 1)


def rasterize_to_pixels(means2d: Tensor, conics: Tensor, colors: Tensor, opacities: Tensor, image_width: int,
                        image_height: int, tile_size: int, isect_offsets: Tensor, flatten_ids: Tensor,
                        backgrounds: Optional[Tensor] = None, masks: Optional[Tensor] = None, packed: bool = False,
                        absgrad: bool = False) -> Tuple[Tensor, Tensor]:
    """Front-to-back alpha blending of depth-sorted 2D Gaussians into pixels (gsplat's
    ``rasterize_to_pixels``).

    Pixel ``(x, y)`` of image ``i`` walks the list of its tile (``flatten_ids[isect_offsets
    [i, ty, tx] :]`` up to the next tile's offset), with ``T = 1``: for Gaussian ``g``,
    ``d = means2d[g] - (x + 0.5, y + 0.5)``, ``sigma = 0.5 (a dx^2 + c dy^2) + b dx dy``
    (``conics[g] = (a, b, c)``), ``alpha = min(0.999, opacities[g] exp(-sigma))``; skip it if
    ``sigma < 0`` or ``alpha < 1/255``; stop (without it) if ``T (1 - alpha) <= 1e-4``; else
    add ``alpha T colors[g]`` and ``T *= 1 - alpha``. Then ``render_colors = sum +
    T backgrounds[i]`` and ``render_alphas = 1 - T``. Pixels of a tile whose ``masks`` entry
    is False get the background (zero without one) and alpha 0.

    Any channel count ``>= 1`` works (depth can ride along as an extra channel). Gradients
    (hand-written, float64 gradchecked) flow to ``means2d``, ``conics``, ``colors``,
    ``opacities`` and ``backgrounds``; nothing flows where the 0.999 cap is active.
    ``absgrad=True`` also sets ``means2d.absgrad`` during backward: the per-Gaussian sum over
    pixels of ``|dL/dmean|`` (per pixel, per axis), as gsplat does.

    Without a gradient to compute (``torch.no_grad()``, or no input requiring one) a
    forward-only op runs: it keeps no state for a backward and gives the same bits.

    float64 is exact to rounding. In float32 a pixel where a decision lies within rounding of
    its threshold may take the other branch than the float64 twin: at the 1/255 skip that
    changes the pixel by at most 1/255 of the largest ``|colour| + |background|``, at the stop
    by at most ``T`` times that (``T`` the transmittance in front of that Gaussian, at most
    0.1); at the 0.999 cap the colours stay within rounding but that pixel's gradient through
    ``opacities[g] exp(-sigma)`` switches between zero and its value.

    Args:
        means2d: ``[..., N, 2]`` (``[nnz, 2]`` packed) float32 or float64.
        conics: ``[..., N, 3]`` (``[nnz, 3]``), same dtype.
        colors: ``[..., N, channels]`` (``[nnz, channels]``), same dtype.
        opacities: ``[..., N]`` (``[nnz]``), same dtype.
        image_width, image_height: ints ``>= 1``.
        tile_size: int ``>= 1``; ``tile_width tile_size >= image_width`` and
            ``tile_height tile_size >= image_height``.
        isect_offsets: ``[..., tile_height, tile_width]`` int32 or int64 (from
            :func:`isect_offset_encode`); its leading dims are the image dims (those of
            ``means2d`` when not packed).
        flatten_ids: ``[n_isects]`` int32 or int64, values in ``[0, I N)`` (``[0, nnz)``).
        backgrounds: ``[..., channels]`` (image dims), same dtype, or None.
        masks: ``[..., tile_height, tile_width]`` bool, or None.
        packed: the Gaussian inputs are ``[nnz, ...]``.
        absgrad: compute ``means2d.absgrad`` in backward.

    Returns:
        ``(render_colors, render_alphas)``: ``[..., image_height, image_width, channels]`` and
        ``[..., image_height, image_width, 1]``, dtype of ``colors``.

    Example:
        >>> means2d = torch.tensor([[[2.0, 2.0]]], dtype=torch.float64)
        >>> conics = torch.tensor([[[1.0, 0.0, 1.0]]], dtype=torch.float64)
        >>> colors = torch.tensor([[[1.0, 0.5]]], dtype=torch.float64)
        >>> opacities = torch.tensor([[0.5]], dtype=torch.float64)
        >>> offsets = torch.zeros((1, 1, 1), dtype=torch.int32)
        >>> rgb, alpha = rasterize_to_pixels(means2d, conics, colors, opacities, 4, 4, 4, offsets,
        ...                                  torch.zeros(1, dtype=torch.int32))
        >>> round(alpha[0, 1, 1, 0].item(), 6) == round(0.5 * math.exp(-0.25), 6), rgb.shape
        (True, torch.Size([1, 4, 4, 2]))
    """
    dtype, device = C.check_floats(means2d=means2d, conics=conics, colors=colors, opacities=opacities,
                                   backgrounds=backgrounds)
    image_width = C.check_int("image_width", image_width, ge=1)
    image_height = C.check_int("image_height", image_height, ge=1)
    tile_size = C.check_int("tile_size", tile_size, ge=1, le=1024)
    packed, absgrad = C.check_bool("packed", packed), C.check_bool("absgrad", absgrad)
    if packed:
        if means2d.dim() != 2 or means2d.shape[-1] != 2:
            raise ValueError(f"means2d must have shape [nnz, 2] when packed, got {C.shape_str(means2d)}")
        gauss_dims = means2d.shape[:1]
    else:
        if means2d.dim() < 2 or means2d.shape[-1] != 2:
            raise ValueError(f"means2d must have shape [..., N, 2], got {C.shape_str(means2d)}")
        gauss_dims = means2d.shape[:-1]
    if conics.shape != gauss_dims + (3,):
        raise ValueError(f"conics must have shape {list(gauss_dims) + [3]}, got {C.shape_str(conics)}")
    if colors.dim() != len(gauss_dims) + 1 or colors.shape[:-1] != gauss_dims:
        raise ValueError(f"colors must have shape {list(gauss_dims) + ['channels']}, got {C.shape_str(colors)}")
    channels = colors.shape[-1]
    if channels < 1:
        raise ValueError("colors must have at least one channel")
    if opacities.shape != gauss_dims:
        raise ValueError(f"opacities must have shape {list(gauss_dims)}, got {C.shape_str(opacities)}")
    C.check_tensor("isect_offsets", isect_offsets)
    if isect_offsets.dtype not in (torch.int32, torch.int64):
        raise TypeError(f"isect_offsets must be int32 or int64, got {isect_offsets.dtype}")
    if isect_offsets.dim() < 2:
        raise ValueError(f"isect_offsets must have shape [..., tile_height, tile_width], got "
                         f"{C.shape_str(isect_offsets)}")
    image_dims = isect_offsets.shape[:-2]
    tile_height, tile_width = isect_offsets.shape[-2:]
    if not packed and image_dims != gauss_dims[:-1]:
        raise ValueError(f"isect_offsets must have shape {list(gauss_dims[:-1])} + [tile_height, tile_width] "
                         f"(the image dims of means2d), got {C.shape_str(isect_offsets)}")
    if tile_width * tile_size < image_width or tile_height * tile_size < image_height:
        raise ValueError(f"isect_offsets' {tile_height} x {tile_width} tiles of tile_size {tile_size} do not cover "
                         f"a {image_height} x {image_width} image")
    _check_index("flatten_ids", flatten_ids, None)
    for name, t in (("isect_offsets", isect_offsets), ("flatten_ids", flatten_ids), ("masks", masks)):
        if t is not None and t.device != device:
            raise ValueError(f"mixed devices: {name} is on {t.device} but means2d is on {device}")
    if backgrounds is not None and backgrounds.shape != image_dims + (channels,):
        raise ValueError(f"backgrounds must have shape {list(image_dims) + [channels]}, got "
                         f"{C.shape_str(backgrounds)}")
    if masks is not None:
        C.check_tensor("masks", masks, dtype=torch.bool)
        if masks.shape != isect_offsets.shape:
            raise ValueError(f"masks must have the shape of isect_offsets {C.shape_str(isect_offsets)}, got "
                             f"{C.shape_str(masks)}")
    n_images = math.prod(image_dims)
    m = math.prod(gauss_dims)
    n_isects = flatten_ids.shape[0]
    if max(m * max(channels, 3), n_isects * max(channels, 3), n_images * image_height * image_width * channels,
           n_images * tile_height * tile_width) > C.INT32_MAX:
        raise ValueError("rasterize_to_pixels: the inputs or outputs exceed 2**31 - 1 elements; split the batch")
    checks = C.ValueChecks()
    checks.range(f"flatten_ids must lie in [0, {m})", flatten_ids, 0, m - 1)
    offs = isect_offsets.detach().reshape(-1)
    checks.range(f"isect_offsets must lie in [0, n_isects] = [0, {n_isects}]", offs, 0, n_isects)
    if offs.numel() > 1:
        checks.require((offs[1:] >= offs[:-1]).all(), "isect_offsets must be non-decreasing")
    checks.run()
    return _rasterize(means2d, conics, colors, opacities, image_width, image_height, tile_size, isect_offsets,
                      flatten_ids, backgrounds, masks, absgrad, m, channels, n_images, image_dims, tile_width)


def _rasterize(means2d, conics, colors, opacities, image_width, image_height, tile_size, isect_offsets, flatten_ids,
               backgrounds, masks, absgrad, m, channels, n_images, image_dims, tile_width) -> Tuple[Tensor, Tensor]:
    """:func:`rasterize_to_pixels` past its checks (``m`` Gaussians, ``n_images`` images of
    dims ``image_dims``): the custom op with its backward where a gradient can flow, else the
    forward alone (the same bits)."""
    dtype, device = means2d.dtype, means2d.device
    flat_masks = means2d.new_zeros((0,), dtype=torch.int32) if masks is None else masks.reshape(-1).to(torch.int32)
    flat_bgs = means2d.new_zeros((0,)) if backgrounds is None else backgrounds.reshape(n_images, channels).contiguous()
    args = (means2d.reshape(m, 2).contiguous(), conics.reshape(m, 3).contiguous(),
            colors.reshape(m, channels).contiguous(), opacities.reshape(m).contiguous())
    offsets = isect_offsets.reshape(-1).to(torch.int32).contiguous()
    flat_ids = flatten_ids.to(torch.int32).contiguous()
    if torch.is_grad_enabled() and any(t.requires_grad for t in (means2d, conics, colors, opacities, backgrounds)
                                       if t is not None):
        sink = means2d.new_zeros((0,))
        if absgrad and means2d.requires_grad:
            sink = torch.zeros((m, 2), dtype=dtype, device=device, requires_grad=True)
            sink.register_hook(lambda g: setattr(means2d, "absgrad", g.reshape(means2d.shape)))
        render_colors, render_alphas, *_ = _raster_op(*args, flat_bgs, sink, flat_masks, offsets, flat_ids,
                                                      image_width, image_height, tile_size, tile_width, n_images)
    else:
        render_colors, render_alphas = _render_op(*args, flat_bgs, flat_masks, offsets, flat_ids, image_width,
                                                  image_height, tile_size, tile_width, n_images)
    return (render_colors.reshape(image_dims + (image_height, image_width, channels)),
            render_alphas.reshape(image_dims + (image_height, image_width, 1)))
