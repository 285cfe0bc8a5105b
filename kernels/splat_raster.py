"""3D Gaussian splatting: tile intersection and rasterization (gsplat 1.5.3's semantics),
forward and hand-written backward.

Layout. Every array is flat (1-D): ``means2d [2 M]``, ``conics [3 M]`` (``a, b, c`` of the
inverse 2D covariance ``[[a, b], [b, c]]``), ``colors [M C]``, ``opacities [M]`` for the ``M``
projected Gaussians of all images together (``I N`` dense, ``nnz`` packed); images are
``I`` row-major ``H x W`` grids of ``C`` channels, cut into ``tile_width x tile_height``
tiles of ``tile_size`` pixels. Tile ``t`` of image ``i`` is "tile ray" ``r = i T + t``
(``T = tile_width tile_height``); its sorted Gaussians are ``flatten_ids[offsets[r] :
offsets[r + 1]]`` (the last tile ray ends at ``n_isects``).

Tiles of a Gaussian (``tile_box``): with ``s = tile_size``, the tiles ``[x0, x1) x [y0, y1)``,
``x0 = clamp(floor(mx / s - rx / s), 0, tile_width)``, ``x1 = clamp(ceil(mx / s + rx / s), 0,
tile_width)`` (``y`` alike), none when a radius is ``<= 0``; a non-finite bound clamps to 0.

Compositing of pixel ``(px, py)`` (centre ``+ 0.5``) over its tile's list, front to back,
``T = 1``: with ``d = mean - (px + 0.5, py + 0.5)``,
``sigma = 0.5 (a dx^2 + c dy^2) + b dx dy`` and ``alpha = min(0.999, o exp(-sigma))``,
a Gaussian is skipped when ``sigma < 0`` or ``alpha < 1/255``; the walk stops (without it)
at the first Gaussian with ``T (1 - alpha) <= 1e-4``; otherwise ``color += alpha T c`` and
``T *= 1 - alpha``. Out: ``color + T background``, ``alpha = 1 - T``, the final ``T``, and
``end`` = one past the last contributor's list index (the list start when none).

Backward, back to front from ``end - 1`` over the same contributors (the same tests), with
``g`` the colour cotangent and ``g_a`` the alpha one: carrying ``P`` (the product of
``1 - alpha`` behind the current Gaussian, from 1) and ``r`` (their composite of ``c . g``
relative to the transmittance in front of them, from 0), Gaussian ``k`` has
``T_k = T_final / (P (1 - alpha_k))`` and
``dL/dalpha_k = T_k (c_k . g - r + P (g_a - background . g))``, ``dL/dc_k = alpha_k T_k g``;
then ``r <- alpha_k (c_k . g) + (1 - alpha_k) r``, ``P <- P (1 - alpha_k)``. No division by
``1 - alpha`` (``P >= T_final``). Through ``alpha = o exp(-sigma)`` (zero where the 0.999
cap is active): ``dL/do = exp(-sigma) dL/dalpha``, ``v = dL/dsigma = -alpha dL/dalpha``,
``dL/dconic = v (dx^2 / 2, dx dy, dy^2 / 2)``, ``dL/dmean = v (a dx + b dy, b dx + c dy)``.
The gradients are written per intersection (one tile thread owns its list), and summed per
Gaussian outside the kernels, so no atomics and a fixed summation order.

Malformed input never reads or writes out of bounds: list ranges are clamped into
``[0, n_isects]``, a flatten id outside ``[0, M)`` is skipped, intersection writes outside
the output are dropped.
"""

from typing import Any

import warp as wp

from .common import FLOAT_TYPES


@wp.func
def tile_clamp(v: Any, hi: int):
    """``clamp(v, 0, hi)`` of an integral float as an int; NaN gives 0."""
    r = int(0)
    if v >= type(v)(hi):
        r = hi
    elif v > type(v)(0.0):
        r = int(v)
    return r


@wp.func
def tile_box(mx: Any, my: Any, rx: int, ry: int, tile_size: int, tile_width: int, tile_height: int):
    """``(x0, y0, x1, y1)``: the tiles ``[x0, x1) x [y0, y1)`` a Gaussian touches (module docstring)."""
    s = type(mx)(tile_size)
    tx = mx / s
    ty = my / s
    trx = type(mx)(rx) / s
    try_ = type(mx)(ry) / s
    x0 = tile_clamp(wp.floor(tx - trx), tile_width)
    y0 = tile_clamp(wp.floor(ty - try_), tile_height)
    x1 = tile_clamp(wp.ceil(tx + trx), tile_width)
    y1 = tile_clamp(wp.ceil(ty + try_), tile_height)
    if rx <= 0 or ry <= 0:
        x1 = x0
        y1 = y0
    return x0, y0, wp.max(x1, x0), wp.max(y1, y0)


@wp.kernel(enable_backward=False)
def isect_tiles_count_kernel(
    ray_offset: int,
    means2d: wp.array(dtype=Any),
    radii: wp.array(dtype=wp.int32),
    tile_size: int,
    tile_width: int,
    tile_height: int,
    # outputs
    tiles_per_gauss: wp.array(dtype=wp.int32),
):
    """Gaussian ``i``: the number of tiles of its box."""
    i = wp.tid() + ray_offset
    x0, y0, x1, y1 = tile_box(means2d[2 * i], means2d[2 * i + 1], int(radii[2 * i]), int(radii[2 * i + 1]),
                              tile_size, tile_width, tile_height)
    tiles_per_gauss[i] = wp.int32((x1 - x0) * (y1 - y0))


@wp.kernel(enable_backward=False)
def isect_tiles_write_kernel(
    ray_offset: int,
    means2d: wp.array(dtype=Any),
    radii: wp.array(dtype=wp.int32),
    depth_keys: wp.array(dtype=wp.int64),
    image_ids: wp.array(dtype=wp.int64),
    cum_tiles: wp.array(dtype=wp.int64),
    n_per_image: int,
    tile_size: int,
    tile_width: int,
    tile_height: int,
    tile_n_bits: int,
    # outputs
    isect_ids: wp.array(dtype=wp.int64),
    flatten_ids: wp.array(dtype=wp.int32),
):
    """Gaussian ``i``: its intersections at ``cum_tiles[i - 1] ...`` (row-major over its box),
    key ``image << (32 + tile_n_bits) | tile << 32 | depth_keys[i]``, value ``i``. The image is
    ``i // n_per_image`` (dense) or ``image_ids[i]`` (``n_per_image == 0``, packed)."""
    i = wp.tid() + ray_offset
    x0, y0, x1, y1 = tile_box(means2d[2 * i], means2d[2 * i + 1], int(radii[2 * i]), int(radii[2 * i + 1]),
                              tile_size, tile_width, tile_height)
    n = isect_ids.shape[0]
    pos = wp.int64(0)
    if i > 0:
        pos = cum_tiles[i - 1]
    image = wp.int64(0)
    if n_per_image > 0:
        image = wp.int64(i / n_per_image)
    else:
        image = image_ids[i]
    high = image << wp.int64(32 + tile_n_bits)
    depth = depth_keys[i]
    for y in range(y0, y1):
        for x in range(x0, x1):
            if pos >= wp.int64(0) and pos < wp.int64(n):
                p = int(pos)
                isect_ids[p] = high | (wp.int64(y * tile_width + x) << wp.int64(32)) | depth
                flatten_ids[p] = wp.int32(i)
            pos = pos + wp.int64(1)


@wp.kernel(enable_backward=False)
def isect_offset_encode_fwd_kernel(
    ray_offset: int,
    isect_ids: wp.array(dtype=wp.int64),
    n_tiles: int,
    tile_n_bits: int,
    # outputs
    offsets: wp.array(dtype=wp.int32),
):
    """Tile ray ``r = image T + tile``: the number of sorted ``isect_ids`` whose
    ``(image, tile)`` part (``id >> 32``) is below ``r``'s (a binary search)."""
    r = wp.tid() + ray_offset
    image = r / n_tiles
    tile = r - image * n_tiles
    key = (wp.int64(image) << wp.int64(tile_n_bits)) | wp.int64(tile)
    lo = int(0)
    hi = isect_ids.shape[0]
    while lo < hi:
        mid = lo + (hi - lo) / 2
        if (isect_ids[mid] >> wp.int64(32)) < key:
            lo = mid + 1
        else:
            hi = mid
    offsets[r] = wp.int32(lo)


@wp.func
def tile_range(offsets: wp.array(dtype=wp.int32), r: int, n_rays: int, n: int):
    """``(start, end)`` of tile ray ``r``'s list, clamped into ``[0, n]`` with ``start <= end``."""
    start = wp.clamp(int(offsets[r]), 0, n)
    end = n
    if r + 1 < n_rays:
        end = wp.clamp(int(offsets[r + 1]), 0, n)
    return start, wp.max(end, start)


@wp.func
def gaussian_alpha(mx: Any, my: Any, a: Any, b: Any, c: Any, o: Any, px: Any, py: Any):
    """``(sigma, alpha, vis, dx, dy)`` of a Gaussian at a pixel centre, ``vis = exp(-sigma)``
    (0 when the Gaussian is skipped without computing it: ``sigma < 0``, or ``sigma > 5.6``
    with ``o <= 1``, where ``alpha < exp(-5.6) < 1/255`` for certain) and ``alpha`` 0 when
    skipped."""
    zero = type(mx)(0.0)
    dx = mx - px
    dy = my - py
    sigma = type(mx)(0.5) * (a * dx * dx + c * dy * dy) + b * dx * dy
    vis = zero
    alpha = zero
    if sigma >= zero and not (sigma > type(mx)(5.6) and o <= type(mx)(1.0)):
        vis = wp.exp(-sigma)
        alpha = wp.min(type(mx)(0.999), o * vis)
        if alpha < type(mx)(1.0 / 255.0):
            alpha = zero
    return sigma, alpha, vis, dx, dy


@wp.kernel(enable_backward=False)
def rasterize_to_pixels_fwd_kernel(
    ray_offset: int,
    means2d: wp.array(dtype=Any),
    conics: wp.array(dtype=Any),
    colors: wp.array(dtype=Any),
    opacities: wp.array(dtype=Any),
    backgrounds: wp.array(dtype=Any),
    masks: wp.array(dtype=wp.int32),
    offsets: wp.array(dtype=wp.int32),
    flatten_ids: wp.array(dtype=wp.int32),
    channels: int,
    image_width: int,
    image_height: int,
    tile_size: int,
    tile_width: int,
    n_tiles: int,
    # outputs
    render_colors: wp.array(dtype=Any),
    render_alphas: wp.array(dtype=Any),
    final_ts: wp.array(dtype=Any),
    ends: wp.array(dtype=wp.int32),
):
    """Tile ray ``r``: every pixel of its tile inside the image (module docstring).
    ``backgrounds`` and ``masks`` are empty when not given."""
    r = wp.tid() + ray_offset
    n_rays = offsets.shape[0]
    image = r / n_tiles
    tile = r - image * n_tiles
    ty = tile / tile_width
    tx = tile - ty * tile_width
    m = opacities.shape[0]
    n = flatten_ids.shape[0]
    start, end = tile_range(offsets, r, n_rays, n)
    has_bg = backgrounds.shape[0] > 0
    masked = False
    if masks.shape[0] > 0:
        masked = masks[r] == 0
    one = opacities.dtype(1.0)
    zero = opacities.dtype(0.0)
    t_min = opacities.dtype(1e-4)
    y_end = wp.min((ty + 1) * tile_size, image_height)
    x_end = wp.min((tx + 1) * tile_size, image_width)
    for y in range(ty * tile_size, y_end):
        for x in range(tx * tile_size, x_end):
            pix = (image * image_height + y) * image_width + x
            base = pix * channels
            for k in range(channels):
                render_colors[base + k] = zero
            t = one
            last = start
            if not masked:
                px = opacities.dtype(x) + opacities.dtype(0.5)
                py = opacities.dtype(y) + opacities.dtype(0.5)
                for j in range(start, end):
                    g = int(flatten_ids[j])
                    if g < 0 or g >= m:
                        continue
                    sigma, alpha, vis, dx, dy = gaussian_alpha(
                        means2d[2 * g], means2d[2 * g + 1], conics[3 * g], conics[3 * g + 1], conics[3 * g + 2],
                        opacities[g], px, py)
                    if alpha == zero:
                        continue
                    next_t = t * (one - alpha)
                    if next_t <= t_min:
                        break
                    w = alpha * t
                    cb = g * channels
                    for k in range(channels):
                        render_colors[base + k] = render_colors[base + k] + w * colors[cb + k]
                    t = next_t
                    last = j + 1
            if has_bg:
                bb = image * channels
                for k in range(channels):
                    render_colors[base + k] = render_colors[base + k] + t * backgrounds[bb + k]
            if masked:
                render_alphas[pix] = zero
            else:
                render_alphas[pix] = one - t
            final_ts[pix] = t
            ends[pix] = wp.int32(last)


@wp.kernel(enable_backward=False)
def rasterize_to_pixels_bwd_kernel(
    ray_offset: int,
    means2d: wp.array(dtype=Any),
    conics: wp.array(dtype=Any),
    colors: wp.array(dtype=Any),
    opacities: wp.array(dtype=Any),
    backgrounds: wp.array(dtype=Any),
    masks: wp.array(dtype=wp.int32),
    offsets: wp.array(dtype=wp.int32),
    flatten_ids: wp.array(dtype=wp.int32),
    final_ts: wp.array(dtype=Any),
    ends: wp.array(dtype=wp.int32),
    grad_colors: wp.array(dtype=Any),
    grad_alphas: wp.array(dtype=Any),
    channels: int,
    image_width: int,
    image_height: int,
    tile_size: int,
    tile_width: int,
    n_tiles: int,
    absgrad: int,
    # outputs
    isect_means2d: wp.array(dtype=Any),
    isect_conics: wp.array(dtype=Any),
    isect_colors: wp.array(dtype=Any),
    isect_opacities: wp.array(dtype=Any),
    isect_absgrad: wp.array(dtype=Any),
):
    """Tile ray ``r``: the gradients of its list's intersections (zero-filled outputs,
    ``[2 n]``, ``[3 n]``, ``[C n]``, ``[n]``, ``[2 n]`` or empty), summed over its pixels in
    row-major order, each pixel back to front (module docstring)."""
    r = wp.tid() + ray_offset
    n_rays = offsets.shape[0]
    image = r / n_tiles
    tile = r - image * n_tiles
    ty = tile / tile_width
    tx = tile - ty * tile_width
    m = opacities.shape[0]
    n = flatten_ids.shape[0]
    start, end = tile_range(offsets, r, n_rays, n)
    masked = False
    if masks.shape[0] > 0:
        masked = masks[r] == 0
    has_bg = backgrounds.shape[0] > 0
    one = opacities.dtype(1.0)
    zero = opacities.dtype(0.0)
    cap = opacities.dtype(0.999)
    y_end = wp.min((ty + 1) * tile_size, image_height)
    x_end = wp.min((tx + 1) * tile_size, image_width)
    if not masked:
        for y in range(ty * tile_size, y_end):
            for x in range(tx * tile_size, x_end):
                pix = (image * image_height + y) * image_width + x
                base = pix * channels
                t_final = final_ts[pix]
                last = wp.clamp(int(ends[pix]), start, end)
                bgg = zero
                if has_bg:
                    bb = image * channels
                    for k in range(channels):
                        bgg = bgg + backgrounds[bb + k] * grad_colors[base + k]
                ga = grad_alphas[pix]
                px = opacities.dtype(x) + opacities.dtype(0.5)
                py = opacities.dtype(y) + opacities.dtype(0.5)
                p = one
                s = zero
                for jj in range(last - start):
                    j = last - 1 - jj
                    g = int(flatten_ids[j])
                    if g < 0 or g >= m:
                        continue
                    a = conics[3 * g]
                    b = conics[3 * g + 1]
                    c = conics[3 * g + 2]
                    o = opacities[g]
                    sigma, alpha, vis, dx, dy = gaussian_alpha(means2d[2 * g], means2d[2 * g + 1], a, b, c, o, px, py)
                    if alpha == zero:
                        continue
                    om = one - alpha
                    p_front = p * om
                    t_k = t_final / p_front
                    cb = g * channels
                    cdot = zero
                    w = alpha * t_k
                    for k in range(channels):
                        gk = grad_colors[base + k]
                        cdot = cdot + colors[cb + k] * gk
                        isect_colors[j * channels + k] = isect_colors[j * channels + k] + w * gk
                    v_alpha = t_k * (cdot - s + p * (ga - bgg))
                    if o * vis <= cap:
                        v_sigma = -o * vis * v_alpha
                        isect_opacities[j] = isect_opacities[j] + vis * v_alpha
                        isect_conics[3 * j] = isect_conics[3 * j] + opacities.dtype(0.5) * v_sigma * dx * dx
                        isect_conics[3 * j + 1] = isect_conics[3 * j + 1] + v_sigma * dx * dy
                        isect_conics[3 * j + 2] = isect_conics[3 * j + 2] + opacities.dtype(0.5) * v_sigma * dy * dy
                        gx = v_sigma * (a * dx + b * dy)
                        gy = v_sigma * (b * dx + c * dy)
                        isect_means2d[2 * j] = isect_means2d[2 * j] + gx
                        isect_means2d[2 * j + 1] = isect_means2d[2 * j + 1] + gy
                        if absgrad != 0:
                            isect_absgrad[2 * j] = isect_absgrad[2 * j] + wp.abs(gx)
                            isect_absgrad[2 * j + 1] = isect_absgrad[2 * j + 1] + wp.abs(gy)
                    s = alpha * cdot + om * s
                    p = p_front


for _T in FLOAT_TYPES:
    _a = wp.array(dtype=_T)
    wp.overload(isect_tiles_count_kernel, {"means2d": _a})
    wp.overload(isect_tiles_write_kernel, {"means2d": _a})
    wp.overload(rasterize_to_pixels_fwd_kernel,
                {"means2d": _a, "conics": _a, "colors": _a, "opacities": _a, "backgrounds": _a,
                 "render_colors": _a, "render_alphas": _a, "final_ts": _a})
    wp.overload(rasterize_to_pixels_bwd_kernel,
                {"means2d": _a, "conics": _a, "colors": _a, "opacities": _a, "backgrounds": _a, "final_ts": _a,
                 "grad_colors": _a, "grad_alphas": _a, "isect_means2d": _a, "isect_conics": _a, "isect_colors": _a,
                 "isect_opacities": _a, "isect_absgrad": _a})
