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

Culling, which changes no result: ``rasterize_to_pixels_prepare_kernel`` writes one row
per Gaussian (``[M, 7 + C]``: ``mx, my, a, b, c, o, skip``, then the colours) and its pixel
box (``[M, 4]``: ``x0, x1, y0, y1``); ``rasterize_to_pixels_pack_kernel`` copies them per
intersection in list order (``isect_data [n, 7 + C]``, ``isect_boxes [n, 4]``), which the
backward reads; a forward without a backward walks the per-Gaussian rows through the
flatten ids instead (the same values, so the same results).
With ``L = ln(255 o) + 1e-3`` (``skip``; ``alpha < 1/255`` wherever ``sigma > L``), the box
is the bounding box of the ellipse ``sigma <= L`` (half extents ``sqrt(2 L c / det)``,
``sqrt(2 L a / det)``, ``det = a c - b^2``) widened by 0.1% + 0.01 pixel, over the pixels
whose centres it holds; empty for ``o < 1/255`` (never visible), the whole image where the
conic is not clearly positive definite (``a, c > 0``, ``det > 1e-4 (a + c)^2``) or a value is
not finite. The walks then go Gaussian by Gaussian over the tile's list, each over the pixels
of its box in the tile in row-major order, so every pixel still meets its Gaussians front
to back (forward) or back to front (backward) with the same arithmetic, and each
intersection's gradient is still summed over pixels in row-major order: the results are
those of the per-pixel walk, bit for bit. The forward ends a tile's walk once all its pixels
have stopped.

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
The gradients are written per intersection (one tile thread owns its list) and summed per
Gaussian outside the kernels, so no atomics and a fixed summation order; a launch that walks
every tile on one thread instead adds each intersection's gradient to its Gaussian's row as
it goes, in the same (intersection) order, so the same sums bit for bit.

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


@wp.func
def tile_start(isect_ids: wp.array(dtype=wp.int64), n: int, r: int, n_tiles: int, tile_n_bits: int):
    """The number of the first ``n`` sorted ``isect_ids`` whose ``(image, tile)`` part (``id >>
    32``) is below tile ray ``r = image T + tile``'s (a binary search; ``n <= len(isect_ids)``)."""
    image = r / n_tiles
    tile = r - image * n_tiles
    key = (wp.int64(image) << wp.int64(tile_n_bits)) | wp.int64(tile)
    lo = int(0)
    hi = n
    while lo < hi:
        mid = lo + (hi - lo) / 2
        if (isect_ids[mid] >> wp.int64(32)) < key:
            lo = mid + 1
        else:
            hi = mid
    return lo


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
    offsets[r] = wp.int32(tile_start(isect_ids, isect_ids.shape[0], r, n_tiles, tile_n_bits))


@wp.func
def tile_range(offsets: wp.array(dtype=wp.int32), r: int, n_rays: int, n: int):
    """``(start, end)`` of tile ray ``r``'s list, clamped into ``[0, n]`` with ``start <= end``."""
    start = wp.clamp(int(offsets[r]), 0, n)
    end = n
    if r + 1 < n_rays:
        end = wp.clamp(int(offsets[r + 1]), 0, n)
    return start, wp.max(end, start)


@wp.func
def gaussian_alpha(mx: Any, my: Any, a: Any, b: Any, c: Any, o: Any, skip: Any, px: Any, py: Any):
    """``(sigma, alpha, vis, dx, dy)`` of a Gaussian at a pixel centre, ``vis = exp(-sigma)``
    (0 when the Gaussian is skipped without computing it: ``sigma < 0``, or ``sigma > skip``,
    the Gaussian's ``ln(255 o) + 1e-3``, where ``alpha < 1/255`` for certain) and ``alpha`` 0
    when skipped."""
    zero = type(mx)(0.0)
    dx = mx - px
    dy = my - py
    sigma = type(mx)(0.5) * (a * dx * dx + c * dy * dy) + b * dx * dy
    vis = zero
    alpha = zero
    if sigma >= zero and not (sigma > skip):
        vis = wp.exp(-sigma)
        alpha = wp.min(type(mx)(0.999), o * vis)
        if alpha < type(mx)(1.0 / 255.0):
            alpha = zero
    return sigma, alpha, vis, dx, dy


@wp.func
def pixel_span(lo: Any, hi: Any, n: int):
    """``[p0, p1)``: the pixels ``p`` of ``[0, n)`` whose centre ``p + 0.5`` lies in
    ``[lo, hi]`` (``p0 = ceil(lo - 0.5)``, ``p1 = floor(hi - 0.5) + 1``, clamped)."""
    half = type(lo)(0.5)
    p0 = tile_clamp(wp.ceil(lo - half), n)
    p1 = tile_clamp(wp.floor(hi - half) + type(lo)(1.0), n)
    return p0, wp.max(p1, p0)


@wp.kernel(enable_backward=False)
def rasterize_to_pixels_prepare_kernel(
    ray_offset: int,
    means2d: wp.array(dtype=Any),
    conics: wp.array(dtype=Any),
    colors: wp.array(dtype=Any),
    opacities: wp.array(dtype=Any),
    channels: int,
    image_width: int,
    image_height: int,
    # outputs
    gauss_data: wp.array(dtype=Any),
    gauss_boxes: wp.array(dtype=wp.int32),
):
    """Gaussian ``g``: ``gauss_data[g (7 + C) :]`` = ``mx, my, a, b, c, o, skip``, then the ``C``
    colours, and its pixel box ``gauss_boxes[4 g :] = (x0, x1, y0, y1)`` (module docstring:
    every pixel outside it has ``alpha < 1/255``)."""
    g = wp.tid() + ray_offset
    stride = 7 + channels
    db = g * stride
    zero = opacities.dtype(0.0)
    x0 = int(0)
    x1 = image_width
    y0 = int(0)
    y1 = image_height
    mx = means2d[2 * g]
    my = means2d[2 * g + 1]
    a = conics[3 * g]
    b = conics[3 * g + 1]
    c = conics[3 * g + 2]
    o = opacities[g]
    gauss_data[db] = mx
    gauss_data[db + 1] = my
    gauss_data[db + 2] = a
    gauss_data[db + 3] = b
    gauss_data[db + 4] = c
    gauss_data[db + 5] = o
    # sigma beyond which alpha < 1/255 for certain (NaN, never skipping, for a NaN o)
    skip = wp.log(opacities.dtype(255.0) * o) + opacities.dtype(1e-3)
    if o <= zero:
        skip = opacities.dtype(-1.0)
    gauss_data[db + 6] = skip
    cb = g * channels
    for k in range(channels):
        gauss_data[db + 7 + k] = colors[cb + k]
    det = a * c - b * b
    trace = a + c
    if o < opacities.dtype(1.0 / 255.0):
        x1 = 0
        y1 = 0
    elif a > zero and c > zero and det > opacities.dtype(1e-4) * trace * trace:
        # sigma <= ln(255 o) (+ 1e-3) on the ellipse, whose half extents are
        # sqrt(2 L c / det), sqrt(2 L a / det); widened by 1e-3 relative + 0.01 pixel
        lim = opacities.dtype(2.0) * skip / det
        ex = wp.sqrt(lim * c) * opacities.dtype(1.001) + opacities.dtype(0.01)
        ey = wp.sqrt(lim * a) * opacities.dtype(1.001) + opacities.dtype(0.01)
        if wp.isfinite(mx) and wp.isfinite(my) and wp.isfinite(ex) and wp.isfinite(ey):
            x0, x1 = pixel_span(mx - ex, mx + ex, image_width)
            y0, y1 = pixel_span(my - ey, my + ey, image_height)
    bb = 4 * g
    gauss_boxes[bb] = wp.int32(x0)
    gauss_boxes[bb + 1] = wp.int32(x1)
    gauss_boxes[bb + 2] = wp.int32(y0)
    gauss_boxes[bb + 3] = wp.int32(y1)


@wp.kernel(enable_backward=False)
def rasterize_to_pixels_pack_kernel(
    ray_offset: int,
    gauss_data: wp.array(dtype=Any),
    gauss_boxes: wp.array(dtype=wp.int32),
    flatten_ids: wp.array(dtype=wp.int32),
    channels: int,
    # outputs
    isect_data: wp.array(dtype=Any),
    isect_boxes: wp.array(dtype=wp.int32),
):
    """Intersection ``j``: the prepared row of its Gaussian ``g = flatten_ids[j]``
    (``rasterize_to_pixels_prepare_kernel``) copied into ``isect_data[j (7 + C) :]`` and
    ``isect_boxes[4 j :]``. A flatten id outside ``[0, M)`` gets zeros and an empty box."""
    j = wp.tid() + ray_offset
    m = gauss_boxes.shape[0] / 4
    stride = 7 + channels
    db = j * stride
    g = int(flatten_ids[j])
    bb = 4 * j
    if g < 0 or g >= m:
        for k in range(stride):
            isect_data[db + k] = isect_data.dtype(0.0)
        for k in range(4):
            isect_boxes[bb + k] = wp.int32(0)
    else:
        sb = g * stride
        for k in range(stride):
            isect_data[db + k] = gauss_data[sb + k]
        for k in range(4):
            isect_boxes[bb + k] = gauss_boxes[4 * g + k]


@wp.func
def clipped_box(isect_boxes: wp.array(dtype=wp.int32), j: int, tx0: int, x_end: int, ty0: int, y_end: int):
    """``(x0, x1, y0, y1)``: intersection ``j``'s pixel box clipped to the tile ``[tx0, x_end) x
    [ty0, y_end)`` (empty when ``x0 >= x1`` or ``y0 >= y1``)."""
    bb = 4 * j
    return (wp.max(int(isect_boxes[bb]), tx0), wp.min(int(isect_boxes[bb + 1]), x_end),
            wp.max(int(isect_boxes[bb + 2]), ty0), wp.min(int(isect_boxes[bb + 3]), y_end))


@wp.func
def packed_gaussian(isect_data: wp.array(dtype=Any), db: int, channels: int):
    """``(mx, my, a, b, c, o, skip, c0, c1, c2)`` of the packed entry at ``db``; the colour
    ``c0..c2`` (in registers) only for three channels, zeros otherwise."""
    zero = isect_data.dtype(0.0)
    c0 = zero
    c1 = zero
    c2 = zero
    if channels == 3:
        c0 = isect_data[db + 7]
        c1 = isect_data[db + 8]
        c2 = isect_data[db + 9]
    return (isect_data[db], isect_data[db + 1], isect_data[db + 2], isect_data[db + 3], isect_data[db + 4],
            isect_data[db + 5], isect_data[db + 6], c0, c1, c2)


@wp.kernel(enable_backward=False)
def rasterize_to_pixels_fwd_kernel(
    ray_offset: int,
    isect_data: wp.array(dtype=Any),
    isect_boxes: wp.array(dtype=wp.int32),
    isect_rows: wp.array(dtype=wp.int32),
    backgrounds: wp.array(dtype=Any),
    masks: wp.array(dtype=wp.int32),
    offsets: wp.array(dtype=wp.int32),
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
    """Tile ray ``r``: every pixel of its tile inside the image (module docstring), Gaussian
    by Gaussian over the tile's list, each over the pixels of its box in the tile; a pixel's
    running ``T`` lives in ``final_ts`` (negated once the pixel has stopped). ``backgrounds``
    and ``masks`` are empty when not given. With ``isect_rows`` empty, list entry ``j`` is row
    ``j`` of ``isect_data`` / ``isect_boxes`` (the packed intersections); otherwise those hold
    one prepared row per Gaussian and entry ``j`` is row ``isect_rows[j]`` (the flatten ids;
    one outside the rows is skipped). ``ends`` is empty when not wanted."""
    r = wp.tid() + ray_offset
    n_rays = offsets.shape[0]
    image = r / n_tiles
    tile = r - image * n_tiles
    ty = tile / tile_width
    tx = tile - ty * tile_width
    stride = 7 + channels
    n_data = isect_boxes.shape[0] / 4
    by_row = isect_rows.shape[0] > 0
    n = n_data
    if by_row:
        n = isect_rows.shape[0]
    has_ends = ends.shape[0] > 0
    start, end = tile_range(offsets, r, n_rays, n)
    has_bg = backgrounds.shape[0] > 0
    masked = False
    if masks.shape[0] > 0:
        masked = masks[r] == 0
    one = render_alphas.dtype(1.0)
    zero = render_alphas.dtype(0.0)
    t_min = render_alphas.dtype(1e-4)
    tx0 = tx * tile_size
    ty0 = ty * tile_size
    y_end = wp.min(ty0 + tile_size, image_height)
    x_end = wp.min(tx0 + tile_size, image_width)
    n_pix = wp.max(y_end - ty0, 0) * wp.max(x_end - tx0, 0)
    for y in range(ty0, y_end):
        for x in range(tx0, x_end):
            pix = (image * image_height + y) * image_width + x
            base = pix * channels
            for k in range(channels):
                render_colors[base + k] = zero
            final_ts[pix] = one
            if has_ends:
                ends[pix] = wp.int32(start)
    if not masked:
        done = int(0)
        for j in range(start, end):
            q = j
            if by_row:
                q = int(isect_rows[j])
                if q < 0 or q >= n_data:
                    continue
            x0, x1, y0, y1 = clipped_box(isect_boxes, q, tx0, x_end, ty0, y_end)
            if x0 >= x1 or y0 >= y1:
                continue
            db = q * stride
            mx, my, a, b, c, o, skip, c0, c1, c2 = packed_gaussian(isect_data, db, channels)
            # while loops: cheaper on the CPU than range() iterators, the same pixels in the same order
            y = y0
            while y < y1:
                py = render_alphas.dtype(y) + render_alphas.dtype(0.5)
                row = (image * image_height + y) * image_width
                y = y + 1
                x = x0 - 1
                while x < x1 - 1:
                    x = x + 1
                    pix = row + x
                    t = final_ts[pix]
                    if t < zero:
                        continue
                    px = render_alphas.dtype(x) + render_alphas.dtype(0.5)
                    sigma, alpha, vis, dx, dy = gaussian_alpha(mx, my, a, b, c, o, skip, px, py)
                    if alpha == zero:
                        continue
                    next_t = t * (one - alpha)
                    if next_t <= t_min:
                        final_ts[pix] = -t
                        done = done + 1
                        continue
                    w = alpha * t
                    base = pix * channels
                    if channels == 3:
                        render_colors[base] = render_colors[base] + w * c0
                        render_colors[base + 1] = render_colors[base + 1] + w * c1
                        render_colors[base + 2] = render_colors[base + 2] + w * c2
                    else:
                        for k in range(channels):
                            render_colors[base + k] = render_colors[base + k] + w * isect_data[db + 7 + k]
                    final_ts[pix] = next_t
                    if has_ends:
                        ends[pix] = wp.int32(j + 1)
            if done >= n_pix:
                break
    for y in range(ty0, y_end):
        for x in range(tx0, x_end):
            pix = (image * image_height + y) * image_width + x
            base = pix * channels
            t = wp.abs(final_ts[pix])
            if has_bg:
                bb = image * channels
                for k in range(channels):
                    render_colors[base + k] = render_colors[base + k] + t * backgrounds[bb + k]
            if masked:
                render_alphas[pix] = zero
            else:
                render_alphas[pix] = one - t
            final_ts[pix] = t


@wp.kernel(enable_backward=False)
def rasterize_to_pixels_bwd_kernel(
    ray_offset: int,
    isect_data: wp.array(dtype=Any),
    isect_boxes: wp.array(dtype=wp.int32),
    backgrounds: wp.array(dtype=Any),
    masks: wp.array(dtype=wp.int32),
    offsets: wp.array(dtype=wp.int32),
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
    flatten_ids: wp.array(dtype=wp.int32),
    per_gaussian: int,
    # outputs
    scratch: wp.array(dtype=Any),
    isect_grads: wp.array(dtype=Any),
    isect_absgrad: wp.array(dtype=Any),
):
    """Tile ray ``r``: the gradients of its list's intersections (zero-filled outputs:
    ``isect_grads [n (6 + C)]``, per intersection ``d/d (mx, my, a, b, c, o)`` then the ``C``
    colours, as ``isect_data`` without ``skip``; ``isect_absgrad [2 n]`` or empty), Gaussian
    by Gaussian from the back of the list, each summed over the pixels of its box in the tile
    in row-major order; a pixel takes part from its ``end - 1`` down (module docstring).
    ``scratch [8 P]`` (``P`` the pixel count) holds each pixel's record: its ``P`` and ``r``
    (carried), ``g_a - background . g``, the final ``T`` and, for three channels, ``g``.

    ``per_gaussian != 0``, for one launch over every tile ray on one thread only: the rows
    are ``isect_grads [M (6 + C)]`` and ``isect_absgrad [2 M]`` (or empty) of the Gaussians
    ``flatten_ids[j]`` instead, each intersection's gradient added to its Gaussian's row as
    it is found (an id outside ``[0, M)`` writes nothing; its walk still carries the pixels'
    state): tile rays in order, and a Gaussian at most
    once per tile, add them in intersection order, the sums ``index_add_`` forms from the
    per-intersection rows, bit for bit."""
    r = wp.tid() + ray_offset
    n_rays = offsets.shape[0]
    image = r / n_tiles
    tile = r - image * n_tiles
    ty = tile / tile_width
    tx = tile - ty * tile_width
    stride = 7 + channels
    n = isect_boxes.shape[0] / 4
    start, end = tile_range(offsets, r, n_rays, n)
    masked = False
    if masks.shape[0] > 0:
        masked = masks[r] == 0
    has_bg = backgrounds.shape[0] > 0
    one = final_ts.dtype(1.0)
    zero = final_ts.dtype(0.0)
    cap = final_ts.dtype(0.999)
    tx0 = tx * tile_size
    ty0 = ty * tile_size
    y_end = wp.min(ty0 + tile_size, image_height)
    x_end = wp.min(tx0 + tile_size, image_width)
    if not masked:
        last_max = start
        for y in range(ty0, y_end):
            for x in range(tx0, x_end):
                pix = (image * image_height + y) * image_width + x
                base = pix * channels
                bgg = zero
                if has_bg:
                    bb = image * channels
                    for k in range(channels):
                        bgg = bgg + backgrounds[bb + k] * grad_colors[base + k]
                sb = 8 * pix
                scratch[sb] = one
                scratch[sb + 1] = zero
                scratch[sb + 2] = grad_alphas[pix] - bgg
                scratch[sb + 3] = final_ts[pix]
                if channels == 3:
                    scratch[sb + 4] = grad_colors[base]
                    scratch[sb + 5] = grad_colors[base + 1]
                    scratch[sb + 6] = grad_colors[base + 2]
                last_max = wp.max(last_max, wp.clamp(int(ends[pix]), start, end))
        for jj in range(last_max - start):
            j = last_max - 1 - jj
            x0, x1, y0, y1 = clipped_box(isect_boxes, j, tx0, x_end, ty0, y_end)
            if x0 >= x1 or y0 >= y1:
                continue
            db = j * stride
            gb = j * (6 + channels)
            ab = 2 * j
            write = True
            if per_gaussian != 0:
                g = int(flatten_ids[j])
                write = g >= 0 and g < isect_grads.shape[0] / (6 + channels)
                gb = g * (6 + channels)
                ab = 2 * g
            mx, my, a, b, c, o, skip, c0, c1, c2 = packed_gaussian(isect_data, db, channels)
            g_mx = zero
            g_my = zero
            g_a = zero
            g_b = zero
            g_c = zero
            g_o = zero
            abs_x = zero
            abs_y = zero
            gc0 = zero
            gc1 = zero
            gc2 = zero
            for y in range(y0, y1):
                py = final_ts.dtype(y) + final_ts.dtype(0.5)
                row = (image * image_height + y) * image_width
                for x in range(x0, x1):
                    pix = row + x
                    if j >= wp.clamp(int(ends[pix]), start, end):
                        continue
                    px = final_ts.dtype(x) + final_ts.dtype(0.5)
                    sigma, alpha, vis, dx, dy = gaussian_alpha(mx, my, a, b, c, o, skip, px, py)
                    if alpha == zero:
                        continue
                    sb = 8 * pix
                    p = scratch[sb]
                    s = scratch[sb + 1]
                    om = one - alpha
                    p_front = p * om
                    t_k = scratch[sb + 3] / p_front
                    cdot = zero
                    w = alpha * t_k
                    if channels == 3:
                        g0 = scratch[sb + 4]
                        g1 = scratch[sb + 5]
                        g2 = scratch[sb + 6]
                        cdot = ((cdot + c0 * g0) + c1 * g1) + c2 * g2
                        gc0 = gc0 + w * g0
                        gc1 = gc1 + w * g1
                        gc2 = gc2 + w * g2
                    else:
                        base = pix * channels
                        for k in range(channels):
                            gk = grad_colors[base + k]
                            cdot = cdot + isect_data[db + 7 + k] * gk
                            if write:
                                isect_grads[gb + 6 + k] = isect_grads[gb + 6 + k] + w * gk
                    v_alpha = t_k * (cdot - s + p * scratch[sb + 2])
                    if o * vis <= cap:
                        v_sigma = -o * vis * v_alpha
                        g_o = g_o + vis * v_alpha
                        g_a = g_a + final_ts.dtype(0.5) * v_sigma * dx * dx
                        g_b = g_b + v_sigma * dx * dy
                        g_c = g_c + final_ts.dtype(0.5) * v_sigma * dy * dy
                        gx = v_sigma * (a * dx + b * dy)
                        gy = v_sigma * (b * dx + c * dy)
                        g_mx = g_mx + gx
                        g_my = g_my + gy
                        abs_x = abs_x + wp.abs(gx)
                        abs_y = abs_y + wp.abs(gy)
                    scratch[sb + 1] = alpha * cdot + om * s
                    scratch[sb] = p_front
            if not write:
                continue
            if channels == 3:
                isect_grads[gb + 6] = isect_grads[gb + 6] + gc0
                isect_grads[gb + 7] = isect_grads[gb + 7] + gc1
                isect_grads[gb + 8] = isect_grads[gb + 8] + gc2
            isect_grads[gb] = isect_grads[gb] + g_mx
            isect_grads[gb + 1] = isect_grads[gb + 1] + g_my
            isect_grads[gb + 2] = isect_grads[gb + 2] + g_a
            isect_grads[gb + 3] = isect_grads[gb + 3] + g_b
            isect_grads[gb + 4] = isect_grads[gb + 4] + g_c
            isect_grads[gb + 5] = isect_grads[gb + 5] + g_o
            if absgrad != 0:
                isect_absgrad[ab] = isect_absgrad[ab] + abs_x
                isect_absgrad[ab + 1] = isect_absgrad[ab + 1] + abs_y


for _T in FLOAT_TYPES:
    _a = wp.array(dtype=_T)
    wp.overload(isect_tiles_count_kernel, {"means2d": _a})
    wp.overload(isect_tiles_write_kernel, {"means2d": _a})
    wp.overload(rasterize_to_pixels_prepare_kernel,
                {"means2d": _a, "conics": _a, "colors": _a, "opacities": _a, "gauss_data": _a})
    wp.overload(rasterize_to_pixels_pack_kernel, {"gauss_data": _a, "isect_data": _a})
    wp.overload(rasterize_to_pixels_fwd_kernel,
                {"isect_data": _a, "backgrounds": _a, "render_colors": _a, "render_alphas": _a, "final_ts": _a})
    wp.overload(rasterize_to_pixels_bwd_kernel,
                {"isect_data": _a, "backgrounds": _a, "final_ts": _a, "grad_colors": _a, "grad_alphas": _a,
                 "scratch": _a, "isect_grads": _a, "isect_absgrad": _a})
