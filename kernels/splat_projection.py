"""3D Gaussian splatting projection (gsplat 1.5.3's semantics, pinhole camera), forward and
hand-written backward kernels. Every array is flat (row-major), in one float type.

Covariance from a quaternion ``q = (w, x, y, z)`` (normalised first) and scales ``s``::

    R = R(q / |q|),  M = R diag(s),  covar = M M^T,  preci = R diag(1/s)^2 R^T

Projection of Gaussian ``n`` into camera ``c`` (viewmat ``[R_c | t_c]``, intrinsics
``fx, fy, cx, cy``)::

    p = R_c mean + t_c,  V = R_c covar R_c^T
    u = (fx x / z + cx, fy y / z + cy)
    J = [[fx / z, 0, -fx tx / z^2], [0, fy / z, -fy ty / z^2]]
        with tx = z clamp(x / z, -lim_x_neg, lim_x_pos), ty likewise (the 1.3x fov clamp:
        lim_x_pos = (W - cx) / fx + 0.3 W / (2 fx), lim_x_neg = cx / fx + 0.3 W / (2 fx))
    S = J V J^T + eps2d I,  conic = S^-1 (upper triangle a, b, c),
    compensation = sqrt(max(0, det(J V J^T) / det(S)))
    radius = ceil(e sqrt(S_00)), ceil(e sqrt(S_11)),  e = 3.33 (or, with opacities o,
        min(3.33, sqrt(2 log(o / (1/255)))) with o scaled by the compensation when computed)

culled (radius 0 and every other output 0) when ``z < near`` or ``z > far``, ``det(S) <= 0``,
``o < 1/255``, both radii ``<= radius_clip``, or the box ``u +- radius`` misses the image.

View-dependent colour: one thread per point evaluates gsplat's real spherical-harmonics basis of
the normalised direction and contracts it with the point's coefficients (vec3 arrays: dirs
``[N]``, coeffs ``[N, K]``); the backward kernel gives the coefficients' and the directions'
gradients (see ``spherical_harmonics_fwd_kernel`` / ``spherical_harmonics_bwd_kernel``).

Tile binning (``isect_tiles`` sorted, on the CPU): ``isect_tiles_box_kernel`` gives each
Gaussian's tile box (``tile_box`` of :mod:`nerfkern.kernels.splat_raster`) and tile count, in
index order. With the Gaussians sorted by (image, depth bits, index) and that order cut into
``n_parts`` contiguous parts, ``isect_tiles_hist_kernel`` copies the boxes into sorted order
and counts each part's Gaussians per (image, tile) bucket (the four corners of each box in a
2D difference table, one table per part, integrated by running sums); after an exclusive scan
of the counts over (bucket, part), ``isect_tiles_scatter_kernel`` walks each part's Gaussians
in order and writes each intersection at the part's own cursor in its bucket (a stable
counting sort; no two parts write one place). Within a bucket the entries then follow depth
bits, ties by index: the order of a stable sort of gsplat's 64-bit keys.
``isect_offset_encode_scan_kernel`` finds the tile offsets of sorted ids and, in the same
launch, flags an unsorted pair.
"""

from typing import Any

import warp as wp

from .common import FLOAT_TYPES
from .splat_raster import tile_box, tile_start

_ALPHA_THRESHOLD = wp.constant(wp.float64(1.0 / 255.0))
_EXTEND = wp.constant(wp.float64(3.33))
_RADIUS_MAX = wp.constant(wp.float64(2147483520.0))  # the largest float32 below 2^31


@wp.func
def quat_rotmat(w: Any, x: Any, y: Any, z: Any):
    """The rotation matrix of the normalised quaternion ``(w, x, y, z) / |q|``."""
    one = type(w)(1.0)
    two = type(w)(2.0)
    inv = one / wp.sqrt(w * w + x * x + y * y + z * z)
    w = w * inv
    x = x * inv
    y = y * inv
    z = z * inv
    return wp.matrix(
        one - two * (y * y + z * z), two * (x * y - w * z), two * (x * z + w * y),
        two * (x * y + w * z), one - two * (x * x + z * z), two * (y * z - w * x),
        two * (x * z - w * y), two * (y * z + w * x), one - two * (x * x + y * y), shape=(3, 3))


@wp.func
def quat_rotmat_vjp(w: Any, x: Any, y: Any, z: Any, g: Any):
    """``d <g, R(q / |q|)> / d q`` (the unnormalised quaternion)."""
    two = type(w)(2.0)
    inv = type(w)(1.0) / wp.sqrt(w * w + x * x + y * y + z * z)
    w = w * inv
    x = x * inv
    y = y * inv
    z = z * inv
    # dR/d(w, x, y, z) of the unit quaternion, contracted with g (row-major R[i, j])
    gw = two * (x * (g[2, 1] - g[1, 2]) + y * (g[0, 2] - g[2, 0]) + z * (g[1, 0] - g[0, 1]))
    gx = two * (-two * x * (g[1, 1] + g[2, 2]) + y * (g[1, 0] + g[0, 1]) + z * (g[2, 0] + g[0, 2])
                + w * (g[2, 1] - g[1, 2]))
    gy = two * (x * (g[1, 0] + g[0, 1]) - two * y * (g[0, 0] + g[2, 2]) + z * (g[2, 1] + g[1, 2])
                + w * (g[0, 2] - g[2, 0]))
    gz = two * (x * (g[2, 0] + g[0, 2]) + y * (g[2, 1] + g[1, 2]) - two * z * (g[0, 0] + g[1, 1])
                + w * (g[1, 0] - g[0, 1]))
    d = gw * w + gx * x + gy * y + gz * z
    return wp.vector((gw - d * w) * inv, (gx - d * x) * inv, (gy - d * y) * inv, (gz - d * z) * inv)


@wp.func
def scaled_rotation(r: Any, s0: Any, s1: Any, s2: Any):
    """``R diag(s)``."""
    return wp.matrix(r[0, 0] * s0, r[0, 1] * s1, r[0, 2] * s2,
                     r[1, 0] * s0, r[1, 1] * s1, r[1, 2] * s2,
                     r[2, 0] * s0, r[2, 1] * s1, r[2, 2] * s2, shape=(3, 3))


@wp.func
def load_sym6(a: wp.array(dtype=Any), o: int):
    """The symmetric matrix of the upper triangle ``a[o : o + 6]`` (xx, xy, xz, yy, yz, zz)."""
    return wp.matrix(a[o], a[o + 1], a[o + 2], a[o + 1], a[o + 3], a[o + 4], a[o + 2], a[o + 4], a[o + 5],
                     shape=(3, 3))


@wp.func
def store_mat(out: wp.array(dtype=Any), o: int, m: Any, triu: int):
    """``m`` at ``out[o:]``: 9 entries row-major, or the upper triangle ``(m + m^T) / 2`` (6)."""
    if triu != 0:
        h = out.dtype(0.5)
        out[o] = m[0, 0]
        out[o + 1] = (m[0, 1] + m[1, 0]) * h
        out[o + 2] = (m[0, 2] + m[2, 0]) * h
        out[o + 3] = m[1, 1]
        out[o + 4] = (m[1, 2] + m[2, 1]) * h
        out[o + 5] = m[2, 2]
    else:
        for i in range(3):
            for j in range(3):
                out[o + 3 * i + j] = m[i, j]


@wp.func
def load_grad_mat(g: wp.array(dtype=Any), o: int, triu: int):
    """The cotangent of a stored matrix as a 3x3 matrix (an upper-triangle entry split evenly)."""
    if triu != 0:
        h = g.dtype(0.5)
        return wp.matrix(g[o], g[o + 1] * h, g[o + 2] * h, g[o + 1] * h, g[o + 3], g[o + 4] * h, g[o + 2] * h,
                         g[o + 4] * h, g[o + 5], shape=(3, 3))
    return wp.matrix(g[o], g[o + 1], g[o + 2], g[o + 3], g[o + 4], g[o + 5], g[o + 6], g[o + 7], g[o + 8],
                     shape=(3, 3))


@wp.func
def covar_vjp(r: Any, s0: Any, s1: Any, s2: Any, g: Any):
    """For ``C = M M^T``, ``M = R diag(s)``: ``(dL/dR, dL/ds)`` given ``G = dL/dC``."""
    m = scaled_rotation(r, s0, s1, s2)
    vm = (g + wp.transpose(g)) * m
    vr = scaled_rotation(vm, s0, s1, s2)
    vs = wp.vector(
        r[0, 0] * vm[0, 0] + r[1, 0] * vm[1, 0] + r[2, 0] * vm[2, 0],
        r[0, 1] * vm[0, 1] + r[1, 1] * vm[1, 1] + r[2, 1] * vm[2, 1],
        r[0, 2] * vm[0, 2] + r[1, 2] * vm[1, 2] + r[2, 2] * vm[2, 2])
    return vr, vs


@wp.kernel(enable_backward=False)
def quat_scale_to_covar_preci_fwd_kernel(
    ray_offset: int,
    quats: wp.array(dtype=Any),
    scales: wp.array(dtype=Any),
    compute_covar: int,
    compute_preci: int,
    triu: int,
    # outputs
    covars: wp.array(dtype=Any),
    precis: wp.array(dtype=Any),
):
    """Element ``i``: ``covars[i]``, ``precis[i]`` (9 or 6 entries each) from ``quats[4i:]``, ``scales[3i:]``."""
    i = wp.tid() + ray_offset
    one = quats.dtype(1.0)
    r = quat_rotmat(quats[4 * i], quats[4 * i + 1], quats[4 * i + 2], quats[4 * i + 3])
    s0 = scales[3 * i]
    s1 = scales[3 * i + 1]
    s2 = scales[3 * i + 2]
    k = 9
    if triu != 0:
        k = 6
    if compute_covar != 0:
        m = scaled_rotation(r, s0, s1, s2)
        store_mat(covars, k * i, m * wp.transpose(m), triu)
    if compute_preci != 0:
        p = scaled_rotation(r, one / s0, one / s1, one / s2)
        store_mat(precis, k * i, p * wp.transpose(p), triu)


@wp.kernel(enable_backward=False)
def quat_scale_to_covar_preci_bwd_kernel(
    ray_offset: int,
    quats: wp.array(dtype=Any),
    scales: wp.array(dtype=Any),
    grad_covars: wp.array(dtype=Any),
    grad_precis: wp.array(dtype=Any),
    has_covar: int,
    has_preci: int,
    triu: int,
    # outputs
    grad_quats: wp.array(dtype=Any),
    grad_scales: wp.array(dtype=Any),
):
    """Element ``i``: the gradients of ``<g_covar, covar> + <g_preci, preci>``."""
    i = wp.tid() + ray_offset
    one = quats.dtype(1.0)
    w = quats[4 * i]
    x = quats[4 * i + 1]
    y = quats[4 * i + 2]
    z = quats[4 * i + 3]
    r = quat_rotmat(w, x, y, z)
    s0 = scales[3 * i]
    s1 = scales[3 * i + 1]
    s2 = scales[3 * i + 2]
    k = 9
    if triu != 0:
        k = 6
    zero = quats.dtype(0.0)
    vr = wp.matrix(zero, zero, zero, zero, zero, zero, zero, zero, zero, shape=(3, 3))
    vs = wp.vector(zero, zero, zero)
    if has_covar != 0:
        a, b = covar_vjp(r, s0, s1, s2, load_grad_mat(grad_covars, k * i, triu))
        vr = vr + a
        vs = vs + b
    if has_preci != 0:
        i0 = one / s0
        i1 = one / s1
        i2 = one / s2
        a, b = covar_vjp(r, i0, i1, i2, load_grad_mat(grad_precis, k * i, triu))
        vr = vr + a
        vs = vs + wp.vector(-i0 * i0 * b[0], -i1 * i1 * b[1], -i2 * i2 * b[2])
    vq = quat_rotmat_vjp(w, x, y, z, vr)
    for j in range(4):
        grad_quats[4 * i + j] = vq[j]
    for j in range(3):
        grad_scales[3 * i + j] = vs[j]


@wp.func
def world_covar(means: wp.array(dtype=Any), covars: wp.array(dtype=Any), quats: wp.array(dtype=Any),
                scales: wp.array(dtype=Any), g: int, use_covars: int):
    """The world covariance of Gaussian ``g`` (flat index over batch and Gaussians)."""
    if use_covars != 0:
        return load_sym6(covars, 6 * g)
    r = quat_rotmat(quats[4 * g], quats[4 * g + 1], quats[4 * g + 2], quats[4 * g + 3])
    m = scaled_rotation(r, scales[3 * g], scales[3 * g + 1], scales[3 * g + 2])
    return m * wp.transpose(m)


@wp.func
def view_rotation(viewmats: wp.array(dtype=Any), v: int):
    return wp.matrix(viewmats[v], viewmats[v + 1], viewmats[v + 2], viewmats[v + 4], viewmats[v + 5],
                     viewmats[v + 6], viewmats[v + 8], viewmats[v + 9], viewmats[v + 10], shape=(3, 3))


@wp.func
def fov_limits(fx: Any, fy: Any, cx: Any, cy: Any, width: Any, height: Any):
    """``(lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg)``: the clamp of ``x/z``, ``y/z``."""
    h = type(fx)(0.5)
    k = type(fx)(0.3)
    tfx = h * width / fx
    tfy = h * height / fy
    return (width - cx) / fx + k * tfx, cx / fx + k * tfx, (height - cy) / fy + k * tfy, cy / fy + k * tfy


@wp.func
def ewa_jacobian(p: Any, fx: Any, fy: Any, lxp: Any, lxn: Any, lyp: Any, lyn: Any):
    """The 2x3 EWA Jacobian at camera point ``p`` (rows padded to 3x3 with a zero last row)."""
    z = p[2]
    rz = type(z)(1.0) / z
    rz2 = rz * rz
    tx = z * wp.min(lxp, wp.max(-lxn, p[0] * rz))
    ty = z * wp.min(lyp, wp.max(-lyn, p[1] * rz))
    zero = type(z)(0.0)
    return wp.matrix(fx * rz, zero, -fx * tx * rz2, zero, fy * rz, -fy * ty * rz2, zero, zero, zero, shape=(3, 3))


@wp.kernel(enable_backward=False)
def fully_fused_projection_fwd_kernel(
    ray_offset: int,
    means: wp.array(dtype=Any),
    covars: wp.array(dtype=Any),
    quats: wp.array(dtype=Any),
    scales: wp.array(dtype=Any),
    opacities: wp.array(dtype=Any),
    viewmats: wp.array(dtype=Any),
    ks: wp.array(dtype=Any),
    n_cameras: int,
    n_gaussians: int,
    width: int,
    height: int,
    eps2d: Any,
    near_plane: Any,
    far_plane: Any,
    radius_clip: Any,
    use_covars: int,
    use_opacities: int,
    calc_compensations: int,
    # outputs
    radii: wp.array(dtype=wp.int32),
    means2d: wp.array(dtype=Any),
    depths: wp.array(dtype=Any),
    conics: wp.array(dtype=Any),
    compensations: wp.array(dtype=Any),
):
    """Element ``idx = (b C + c) N + n``: Gaussian ``n`` of batch ``b`` in camera ``c`` (module docstring)."""
    idx = wp.tid() + ray_offset
    b = idx / (n_cameras * n_gaussians)
    c = (idx / n_gaussians) % n_cameras
    n = idx % n_gaussians
    g = b * n_gaussians + n
    cam = b * n_cameras + c
    zero = means.dtype(0.0)
    radii[2 * idx] = 0
    radii[2 * idx + 1] = 0
    means2d[2 * idx] = zero
    means2d[2 * idx + 1] = zero
    depths[idx] = zero
    conics[3 * idx] = zero
    conics[3 * idx + 1] = zero
    conics[3 * idx + 2] = zero
    if calc_compensations != 0:
        compensations[idx] = zero
    rot = view_rotation(viewmats, 16 * cam)
    t = wp.vector(viewmats[16 * cam + 3], viewmats[16 * cam + 7],
                                                     viewmats[16 * cam + 11])
    p = rot * wp.vector(means[3 * g], means[3 * g + 1], means[3 * g + 2]) + t
    z = p[2]
    if z < near_plane or z > far_plane:
        return
    vc = rot * world_covar(means, covars, quats, scales, g, use_covars) * wp.transpose(rot)
    fx = ks[9 * cam]
    cx = ks[9 * cam + 2]
    fy = ks[9 * cam + 4]
    cy = ks[9 * cam + 5]
    fw = means.dtype(width)
    fh = means.dtype(height)
    lxp, lxn, lyp, lyn = fov_limits(fx, fy, cx, cy, fw, fh)
    jac = ewa_jacobian(p, fx, fy, lxp, lxn, lyp, lyn)
    s = jac * vc * wp.transpose(jac)
    det_orig = s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]
    a = s[0, 0] + eps2d
    d = s[1, 1] + eps2d
    det = a * d - s[0, 1] * s[1, 0]
    if det <= zero:
        return
    comp = wp.sqrt(wp.max(zero, det_orig / det))
    extend = means.dtype(_EXTEND)
    if use_opacities != 0:
        o = opacities[g]
        if calc_compensations != 0:
            o = o * comp
        thr = means.dtype(_ALPHA_THRESHOLD)
        if o < thr:
            return
        extend = wp.min(extend, wp.sqrt(means.dtype(2.0) * wp.log(o / thr)))
    rx = wp.ceil(extend * wp.sqrt(a))
    ry = wp.ceil(extend * wp.sqrt(d))
    if rx <= radius_clip and ry <= radius_clip:
        return
    rz = means.dtype(1.0) / z
    ux = fx * p[0] * rz + cx
    uy = fy * p[1] * rz + cy
    if ux + rx <= zero or ux - rx >= fw or uy + ry <= zero or uy - ry >= fh:
        return
    big = means.dtype(_RADIUS_MAX)
    radii[2 * idx] = int(wp.min(rx, big))
    radii[2 * idx + 1] = int(wp.min(ry, big))
    means2d[2 * idx] = ux
    means2d[2 * idx + 1] = uy
    depths[idx] = z
    conics[3 * idx] = d / det
    conics[3 * idx + 1] = -s[0, 1] / det
    conics[3 * idx + 2] = a / det
    if calc_compensations != 0:
        compensations[idx] = comp


@wp.kernel(enable_backward=False)
def fully_fused_projection_bwd_kernel(
    ray_offset: int,
    means: wp.array(dtype=Any),
    covars: wp.array(dtype=Any),
    quats: wp.array(dtype=Any),
    scales: wp.array(dtype=Any),
    viewmats: wp.array(dtype=Any),
    ks: wp.array(dtype=Any),
    radii: wp.array(dtype=wp.int32),
    conics: wp.array(dtype=Any),
    compensations: wp.array(dtype=Any),
    grad_means2d: wp.array(dtype=Any),
    grad_depths: wp.array(dtype=Any),
    grad_conics: wp.array(dtype=Any),
    grad_compensations: wp.array(dtype=Any),
    n_cameras: int,
    n_gaussians: int,
    width: int,
    height: int,
    eps2d: Any,
    use_covars: int,
    has_grad_compensations: int,
    want_viewmats: int,
    # outputs
    grad_means: wp.array(dtype=Any),
    grad_covars: wp.array(dtype=Any),
    grad_quats: wp.array(dtype=Any),
    grad_scales: wp.array(dtype=Any),
    grad_viewmats_part: wp.array(dtype=Any),
):
    """Gaussian ``g = b N + n``: its gradients summed over the cameras that keep it; with
    ``want_viewmats``, each element's ``[3, 4]`` contribution to ``d/d viewmats[b, c, :3, :]``
    at ``grad_viewmats_part[12 idx:]`` (zeros where culled)."""
    g = wp.tid() + ray_offset
    b = g / n_gaussians
    n = g % n_gaussians
    zero = means.dtype(0.0)
    one = means.dtype(1.0)
    mean = wp.vector(means[3 * g], means[3 * g + 1], means[3 * g + 2])
    cov = world_covar(means, covars, quats, scales, g, use_covars)
    v_mean = wp.vector(zero, zero, zero)
    v_cov = wp.matrix(zero, zero, zero, zero, zero, zero, zero, zero, zero, shape=(3, 3))
    fw = means.dtype(width)
    fh = means.dtype(height)
    for c in range(n_cameras):
        cam = b * n_cameras + c
        idx = cam * n_gaussians + n
        if want_viewmats != 0:
            for j in range(12):
                grad_viewmats_part[12 * idx + j] = zero
        if radii[2 * idx] > 0 and radii[2 * idx + 1] > 0:
            # conic = S^-1: dL/dS = -P G P with G the symmetric cotangent of (a, b, c)
            pa = conics[3 * idx]
            pb = conics[3 * idx + 1]
            pc = conics[3 * idx + 2]
            h = means.dtype(0.5)
            ga = grad_conics[3 * idx]
            gb = grad_conics[3 * idx + 1] * h
            gc = grad_conics[3 * idx + 2]
            # P G
            m00 = pa * ga + pb * gb
            m01 = pa * gb + pb * gc
            m10 = pb * ga + pc * gb
            m11 = pb * gb + pc * gc
            # -(P G) P
            vs00 = -(m00 * pa + m01 * pb)
            vs01 = -(m00 * pb + m01 * pc)
            vs10 = -(m10 * pa + m11 * pb)
            vs11 = -(m10 * pb + m11 * pc)
            if has_grad_compensations != 0:
                comp = compensations[idx]
                if comp > zero:
                    q = grad_compensations[idx] * h / comp
                    om = one - comp * comp
                    detp = pa * pc - pb * pb
                    vs00 = vs00 + q * (om * pa - eps2d * detp)
                    vs01 = vs01 + q * om * pb
                    vs10 = vs10 + q * om * pb
                    vs11 = vs11 + q * (om * pc - eps2d * detp)
            v_s = wp.matrix(vs00, vs01, zero, vs10, vs11, zero, zero, zero, zero, shape=(3, 3))
            rot = view_rotation(viewmats, 16 * cam)
            t = wp.vector(viewmats[16 * cam + 3], viewmats[16 * cam + 7],
                                                             viewmats[16 * cam + 11])
            p = rot * mean + t
            vc = rot * cov * wp.transpose(rot)
            fx = ks[9 * cam]
            cx = ks[9 * cam + 2]
            fy = ks[9 * cam + 4]
            cy = ks[9 * cam + 5]
            lxp, lxn, lyp, lyn = fov_limits(fx, fy, cx, cy, fw, fh)
            jac = ewa_jacobian(p, fx, fy, lxp, lxn, lyp, lyn)
            # S = J V J^T: dL/dV = J^T G J, dL/dJ = G J V^T + G^T J V
            v_vc = wp.transpose(jac) * v_s * jac
            v_j = v_s * jac * wp.transpose(vc) + wp.transpose(v_s) * jac * vc
            x = p[0]
            y = p[1]
            z = p[2]
            rz = one / z
            rz2 = rz * rz
            rz3 = rz2 * rz
            gu = grad_means2d[2 * idx]
            gv = grad_means2d[2 * idx + 1]
            tx = z * wp.min(lxp, wp.max(-lxn, x * rz))
            ty = z * wp.min(lyp, wp.max(-lyn, y * rz))
            vx = fx * rz * gu
            vy = fy * rz * gv
            vz = -(fx * x * gu + fy * y * gv) * rz2 + grad_depths[idx]
            if x * rz <= lxp and x * rz >= -lxn:
                vx = vx - fx * rz2 * v_j[0, 2]
            else:
                vz = vz - fx * rz3 * v_j[0, 2] * tx
            if y * rz <= lyp and y * rz >= -lyn:
                vy = vy - fy * rz2 * v_j[1, 2]
            else:
                vz = vz - fy * rz3 * v_j[1, 2] * ty
            vz = (vz - fx * rz2 * v_j[0, 0] - fy * rz2 * v_j[1, 1] + means.dtype(2.0) * fx * tx * rz3 * v_j[0, 2]
                  + means.dtype(2.0) * fy * ty * rz3 * v_j[1, 2])
            v_p = wp.vector(vx, vy, vz)
            v_mean = v_mean + wp.transpose(rot) * v_p
            v_cov = v_cov + wp.transpose(rot) * v_vc * rot
            if want_viewmats != 0:
                v_r = wp.outer(v_p, mean) + v_vc * rot * wp.transpose(cov) + wp.transpose(v_vc) * rot * cov
                for i in range(3):
                    for j in range(3):
                        grad_viewmats_part[12 * idx + 4 * i + j] = v_r[i, j]
                    grad_viewmats_part[12 * idx + 4 * i + 3] = v_p[i]
    for j in range(3):
        grad_means[3 * g + j] = v_mean[j]
    if use_covars != 0:
        grad_covars[6 * g] = v_cov[0, 0]
        grad_covars[6 * g + 1] = v_cov[0, 1] + v_cov[1, 0]
        grad_covars[6 * g + 2] = v_cov[0, 2] + v_cov[2, 0]
        grad_covars[6 * g + 3] = v_cov[1, 1]
        grad_covars[6 * g + 4] = v_cov[1, 2] + v_cov[2, 1]
        grad_covars[6 * g + 5] = v_cov[2, 2]
    else:
        w = quats[4 * g]
        qx = quats[4 * g + 1]
        qy = quats[4 * g + 2]
        qz = quats[4 * g + 3]
        r = quat_rotmat(w, qx, qy, qz)
        vr, vsc = covar_vjp(r, scales[3 * g], scales[3 * g + 1], scales[3 * g + 2], v_cov)
        vq = quat_rotmat_vjp(w, qx, qy, qz, vr)
        for j in range(4):
            grad_quats[4 * g + j] = vq[j]
        for j in range(3):
            grad_scales[3 * g + j] = vsc[j]


# Spherical-harmonics colour, gsplat's basis and literals (Sloan's "Efficient Spherical Harmonic
# Evaluation"), one thread per point: the basis of the normalised direction is evaluated and
# contracted with the point's coefficients in registers.
_SH0 = wp.constant(wp.float64(0.2820947917738781))
_SH1 = wp.constant(wp.float64(0.48860251190292))
_SH2A = wp.constant(wp.float64(0.5462742152960395))
_SH2B = wp.constant(wp.float64(-1.092548430592079))
_SH2Q1 = wp.constant(wp.float64(0.9461746957575601))
_SH2Q0 = wp.constant(wp.float64(-0.3153915652525201))
_SH3A = wp.constant(wp.float64(-0.5900435899266435))
_SH3B = wp.constant(wp.float64(1.445305721320277))
_SH3C1 = wp.constant(wp.float64(-2.285228997322329))
_SH3C0 = wp.constant(wp.float64(0.4570457994644658))
_SH3P1 = wp.constant(wp.float64(1.865881662950577))
_SH3P0 = wp.constant(wp.float64(-1.119528997770346))
_SH4A = wp.constant(wp.float64(0.6258357354491763))
_SH4B = wp.constant(wp.float64(-1.770130769779931))
_SH4C1 = wp.constant(wp.float64(3.31161143515146))
_SH4C0 = wp.constant(wp.float64(-0.47308734787878))
_SH4D1 = wp.constant(wp.float64(-4.683325804901025))
_SH4D0 = wp.constant(wp.float64(2.007139630671868))
_SH4K = wp.constant(wp.float64(1.984313483298443))
_SH4M = wp.constant(wp.float64(-1.006230589874905))


@wp.func
def sh_color(d: Any, first: wp.array2d(dtype=Any), rest: wp.array2d(dtype=Any), i: int, k0: int, degree: int):
    """``sum_{k < (degree+1)^2} Y_k(d / |d|) coeff_k`` (3-vectors; the basis of
    ``spherical_harmonics_fwd_kernel``) with ``coeff_0 = first[i, 0]`` and ``coeff_k =
    rest[i, k - k0]`` for ``k >= 1``."""
    u = d[0]  # names the scalar type: type(u)
    r = first[i, 0] * type(u)(_SH0)
    if degree > 0:
        inv = type(u)(1.0) / wp.sqrt(wp.dot(d, d))
        x = d[0] * inv
        y = d[1] * inv
        z = d[2] * inv
        a1 = type(u)(_SH1)
        r += rest[i, 1 - k0] * (-a1 * y) + rest[i, 2 - k0] * (a1 * z) + rest[i, 3 - k0] * (-a1 * x)
        if degree > 1:
            z2 = z * z
            c1 = x * x - y * y
            s1 = type(u)(2.0) * x * y
            a2 = type(u)(_SH2A)
            tb = type(u)(_SH2B) * z
            q = type(u)(_SH2Q1) * z2 + type(u)(_SH2Q0)
            r += (rest[i, 4 - k0] * (a2 * s1) + rest[i, 5 - k0] * (tb * y) + rest[i, 6 - k0] * q
                  + rest[i, 7 - k0] * (tb * x) + rest[i, 8 - k0] * (a2 * c1))
            if degree > 2:
                c2 = x * c1 - y * s1
                s2 = x * s1 + y * c1
                a3 = type(u)(_SH3A)
                tb3 = type(u)(_SH3B) * z
                t3 = type(u)(_SH3C1) * z2 + type(u)(_SH3C0)
                pz = z * (type(u)(_SH3P1) * z2 + type(u)(_SH3P0))
                r += (rest[i, 9 - k0] * (a3 * s2) + rest[i, 10 - k0] * (tb3 * s1) + rest[i, 11 - k0] * (t3 * y)
                      + rest[i, 12 - k0] * pz + rest[i, 13 - k0] * (t3 * x) + rest[i, 14 - k0] * (tb3 * c1)
                      + rest[i, 15 - k0] * (a3 * c2))
                if degree > 3:
                    c3 = x * c2 - y * s2
                    s3 = x * s2 + y * c2
                    a4 = type(u)(_SH4A)
                    tb4 = type(u)(_SH4B) * z
                    t4 = type(u)(_SH4C1) * z2 + type(u)(_SH4C0)
                    td = z * (type(u)(_SH4D1) * z2 + type(u)(_SH4D0))
                    r += (rest[i, 16 - k0] * (a4 * s3) + rest[i, 17 - k0] * (tb4 * s2) + rest[i, 18 - k0] * (t4 * s1)
                          + rest[i, 19 - k0] * (td * y) + rest[i, 20 - k0] * (type(u)(_SH4K) * z * pz + type(u)(_SH4M) * q)
                          + rest[i, 21 - k0] * (td * x) + rest[i, 22 - k0] * (t4 * c1) + rest[i, 23 - k0] * (tb4 * c2)
                          + rest[i, 24 - k0] * (a4 * c3))
    return r


@wp.kernel(enable_backward=False)
def spherical_harmonics_fwd_kernel(
    dirs: wp.array(dtype=Any),
    coeffs: wp.array2d(dtype=Any),
    masks: wp.array(dtype=wp.bool),
    degree: int,
    # outputs
    colors: wp.array(dtype=Any),
):
    """Point ``i``: ``colors[i] = sum_{k < (degree+1)^2} Y_k(dirs[i] / |dirs[i]|) coeffs[i, k]``
    (each a 3-vector), 0 where ``masks[i]`` is False. With ``(x, y, z)`` the unit direction,
    ``c_m + i s_m = (x + i y)^(m+1)`` and ``z2 = z^2``, gsplat's basis::

        Y0 = 0.2820947917738781,  Y1..3 = 0.48860251190292 (-y, z, -x)
        Y4..8 = a2 s1, b2 z y, q(z), b2 z x, a2 c1,          q(z) = q1 z2 + q0
        Y9..15 = a3 s2, b3 z s1, t3(z) y, P(z), t3(z) x, b3 z c1, a3 c2,
                 t3 = c31 z2 + c30,  P = z (p1 z2 + p0)
        Y16..24 = a4 s3, b4 z s2, t4(z) s1, t(z) y, k z P(z) + m q(z), t(z) x, t4(z) c1,
                  b4 z c2, a4 c3,  t4 = c41 z2 + c40,  t = z (d1 z2 + d0)
    """
    i = wp.tid()
    d = dirs[i]
    u = d[0]  # names the scalar type: type(u)
    if not masks[i]:
        colors[i] = wp.vector(type(u)(0.0), type(u)(0.0), type(u)(0.0))
        return
    r = sh_color(d, coeffs, coeffs, i, 0, degree)
    colors[i] = r


@wp.kernel(enable_backward=False)
def spherical_harmonics_render_kernel(
    means: wp.array(dtype=Any),
    cam_x: Any,
    cam_y: Any,
    cam_z: Any,
    sh0: wp.array2d(dtype=Any),
    shn: wp.array2d(dtype=Any),
    radii: wp.array2d(dtype=wp.int32),
    depths: wp.array(dtype=Any),
    degree: int,
    with_depth: int,
    # outputs
    colors: wp.array2d(dtype=Any),
):
    """Gaussian ``i`` seen from the camera centre ``cam``: ``colors[i, :3] = max(sh + 0.5, 0)``
    (NaN stays NaN), ``sh`` the colour of ``spherical_harmonics_fwd_kernel`` for the direction
    ``means[i] - cam`` and the coefficients ``sh0[i, 0]``, ``shn[i, k - 1]``, or 0 where a radius
    ``radii[i]`` is ``<= 0``; with ``with_depth``, ``colors[i, 3] = depths[i]``."""
    i = wp.tid()
    m = means[i]
    u = m[0]  # names the scalar type: type(u)
    zero = type(u)(0.0)
    r = wp.vector(zero, zero, zero)
    if radii[i, 0] > 0 and radii[i, 1] > 0:
        d = m - wp.vector(cam_x, cam_y, cam_z)
        r = sh_color(d, sh0, shn, i, 1, degree)
    half = type(u)(0.5)
    for k in range(3):
        v = r[k] + half
        colors[i, k] = wp.where(v < zero, zero, v)
    if with_depth != 0:
        colors[i, 3] = depths[i]


@wp.kernel(enable_backward=False)
def spherical_harmonics_bwd_kernel(
    dirs: wp.array(dtype=Any),
    coeffs: wp.array2d(dtype=Any),
    masks: wp.array(dtype=wp.bool),
    grad_colors: wp.array(dtype=Any),
    degree: int,
    want_dirs: int,
    # outputs
    grad_coeffs: wp.array2d(dtype=Any),
    grad_dirs: wp.array(dtype=Any),
):
    """Point ``i`` (``g = grad_colors[i]``): ``grad_coeffs[i, k] = Y_k g`` for ``k < (degree+1)^2``
    and 0 above; with ``want_dirs``, ``grad_dirs[i] = (v - (v . u) u) / |d|``, ``u = d / |d|``,
    ``v = sum_k (g . coeffs[i, k]) grad Y_k(u)`` (the polynomials' partials, with
    ``d c_m / dx = (m+1) c_{m-1}``, ``d c_m / dy = -(m+1) s_{m-1}``, ``d s_m / dx = (m+1) s_{m-1}``,
    ``d s_m / dy = (m+1) c_{m-1}``). Everything 0 where ``masks[i]`` is False."""
    i = wp.tid()
    g = grad_colors[i]
    d = dirs[i]
    u = d[0]  # names the scalar type: type(u)
    zero = wp.vector(type(u)(0.0), type(u)(0.0), type(u)(0.0))
    nb = (degree + 1) * (degree + 1)
    if not masks[i]:
        nb = 0
    for k in range(nb, grad_coeffs.shape[1]):
        grad_coeffs[i, k] = zero
    if nb == 0:
        if want_dirs != 0:
            grad_dirs[i] = zero
        return
    grad_coeffs[i, 0] = g * type(u)(_SH0)
    vx = type(u)(0.0)
    vy = type(u)(0.0)
    vz = type(u)(0.0)
    inv = type(u)(1.0)
    x = type(u)(0.0)
    y = type(u)(0.0)
    z = type(u)(0.0)
    if degree > 0:
        inv = type(u)(1.0) / wp.sqrt(wp.dot(d, d))
        x = d[0] * inv
        y = d[1] * inv
        z = d[2] * inv
        a1 = type(u)(_SH1)
        grad_coeffs[i, 1] = g * (-a1 * y)
        grad_coeffs[i, 2] = g * (a1 * z)
        grad_coeffs[i, 3] = g * (-a1 * x)
        vx = -a1 * wp.dot(g, coeffs[i, 3])
        vy = -a1 * wp.dot(g, coeffs[i, 1])
        vz = a1 * wp.dot(g, coeffs[i, 2])
        if degree > 1:
            two = type(u)(2.0)
            z2 = z * z
            c1 = x * x - y * y
            s1 = two * x * y
            a2 = type(u)(_SH2A)
            b2 = type(u)(_SH2B)
            tb = b2 * z
            q = type(u)(_SH2Q1) * z2 + type(u)(_SH2Q0)
            grad_coeffs[i, 4] = g * (a2 * s1)
            grad_coeffs[i, 5] = g * (tb * y)
            grad_coeffs[i, 6] = g * q
            grad_coeffs[i, 7] = g * (tb * x)
            grad_coeffs[i, 8] = g * (a2 * c1)
            g4 = wp.dot(g, coeffs[i, 4])
            g5 = wp.dot(g, coeffs[i, 5])
            g6 = wp.dot(g, coeffs[i, 6])
            g7 = wp.dot(g, coeffs[i, 7])
            g8 = wp.dot(g, coeffs[i, 8])
            vx += two * a2 * (g4 * y + g8 * x) + tb * g7
            vy += two * a2 * (g4 * x - g8 * y) + tb * g5
            vz += two * type(u)(_SH2Q1) * z * g6 + b2 * (g5 * y + g7 * x)
            if degree > 2:
                three = type(u)(3.0)
                c2 = x * c1 - y * s1
                s2 = x * s1 + y * c1
                a3 = type(u)(_SH3A)
                b3 = type(u)(_SH3B)
                tb3 = b3 * z
                t3 = type(u)(_SH3C1) * z2 + type(u)(_SH3C0)
                p1 = type(u)(_SH3P1)
                pz = z * (p1 * z2 + type(u)(_SH3P0))
                grad_coeffs[i, 9] = g * (a3 * s2)
                grad_coeffs[i, 10] = g * (tb3 * s1)
                grad_coeffs[i, 11] = g * (t3 * y)
                grad_coeffs[i, 12] = g * pz
                grad_coeffs[i, 13] = g * (t3 * x)
                grad_coeffs[i, 14] = g * (tb3 * c1)
                grad_coeffs[i, 15] = g * (a3 * c2)
                g9 = wp.dot(g, coeffs[i, 9])
                g10 = wp.dot(g, coeffs[i, 10])
                g11 = wp.dot(g, coeffs[i, 11])
                g12 = wp.dot(g, coeffs[i, 12])
                g13 = wp.dot(g, coeffs[i, 13])
                g14 = wp.dot(g, coeffs[i, 14])
                g15 = wp.dot(g, coeffs[i, 15])
                dt3 = two * type(u)(_SH3C1) * z
                dpz = three * p1 * z2 + type(u)(_SH3P0)
                vx += (three * a3 * (g9 * s1 + g15 * c1) + two * tb3 * (g10 * y + g14 * x) + t3 * g13)
                vy += (three * a3 * (g9 * c1 - g15 * s1) + two * tb3 * (g10 * x - g14 * y) + t3 * g11)
                vz += b3 * (g10 * s1 + g14 * c1) + dt3 * (g11 * y + g13 * x) + dpz * g12
                if degree > 3:
                    four = type(u)(4.0)
                    c3 = x * c2 - y * s2
                    s3 = x * s2 + y * c2
                    a4 = type(u)(_SH4A)
                    b4 = type(u)(_SH4B)
                    tb4 = b4 * z
                    c41 = type(u)(_SH4C1)
                    t4 = c41 * z2 + type(u)(_SH4C0)
                    d1 = type(u)(_SH4D1)
                    td = z * (d1 * z2 + type(u)(_SH4D0))
                    kk = type(u)(_SH4K)
                    grad_coeffs[i, 16] = g * (a4 * s3)
                    grad_coeffs[i, 17] = g * (tb4 * s2)
                    grad_coeffs[i, 18] = g * (t4 * s1)
                    grad_coeffs[i, 19] = g * (td * y)
                    grad_coeffs[i, 20] = g * (kk * z * pz + type(u)(_SH4M) * q)
                    grad_coeffs[i, 21] = g * (td * x)
                    grad_coeffs[i, 22] = g * (t4 * c1)
                    grad_coeffs[i, 23] = g * (tb4 * c2)
                    grad_coeffs[i, 24] = g * (a4 * c3)
                    g16 = wp.dot(g, coeffs[i, 16])
                    g17 = wp.dot(g, coeffs[i, 17])
                    g18 = wp.dot(g, coeffs[i, 18])
                    g19 = wp.dot(g, coeffs[i, 19])
                    g20 = wp.dot(g, coeffs[i, 20])
                    g21 = wp.dot(g, coeffs[i, 21])
                    g22 = wp.dot(g, coeffs[i, 22])
                    g23 = wp.dot(g, coeffs[i, 23])
                    g24 = wp.dot(g, coeffs[i, 24])
                    dtd = three * d1 * z2 + type(u)(_SH4D0)
                    dt4 = two * c41 * z
                    d20 = kk * (pz + z * dpz) + type(u)(_SH4M) * two * type(u)(_SH2Q1) * z
                    vx += (four * a4 * (g16 * s2 + g24 * c2) + three * tb4 * (g17 * s1 + g23 * c1)
                           + two * t4 * (g18 * y + g22 * x) + td * g21)
                    vy += (four * a4 * (g16 * c2 - g24 * s2) + three * tb4 * (g17 * c1 - g23 * s1)
                           + two * t4 * (g18 * x - g22 * y) + td * g19)
                    vz += (b4 * (g17 * s2 + g23 * c2) + dt4 * (g18 * s1 + g22 * c1) + dtd * (g19 * y + g21 * x)
                           + d20 * g20)
    if want_dirs != 0:
        vu = vx * x + vy * y + vz * z
        grad_dirs[i] = wp.vector((vx - vu * x) * inv, (vy - vu * y) * inv, (vz - vu * z) * inv)


# ------------------------------------------------------------------ tile binning


@wp.kernel(enable_backward=False)
def isect_tiles_box_kernel(
    means2d: wp.array(dtype=Any),
    radii: wp.array(dtype=wp.vec2i),
    tile_size: int,
    tile_width: int,
    tile_height: int,
    # outputs
    tiles_per_gauss: wp.array(dtype=wp.int32),
    boxes: wp.array(dtype=wp.vec4i),
):
    """Gaussian ``i`` (``means2d [M]`` vec2, ``radii [M]`` vec2i): its tile box ``boxes[i] =
    (x0, y0, x1, y1)`` (``tile_box``) and ``tiles_per_gauss[i]``, the number of its tiles."""
    i = wp.tid()
    mean = means2d[i]
    r = radii[i]
    x0, y0, x1, y1 = tile_box(mean[0], mean[1], int(r[0]), int(r[1]), tile_size, tile_width, tile_height)
    tiles_per_gauss[i] = wp.int32((x1 - x0) * (y1 - y0))
    boxes[i] = wp.vec4i(x0, y0, x1, y1)


@wp.func
def part_range(j: int, n_parts: int, m: int):
    """``(s0, s1)``: the sorted positions ``[m j / n_parts, m (j + 1) / n_parts)`` of part ``j``."""
    return (int(wp.int64(m) * wp.int64(j) / wp.int64(n_parts)),
            int(wp.int64(m) * wp.int64(j + 1) / wp.int64(n_parts)))


@wp.func
def box_in_grid(box: wp.vec4i, tile_width: int, tile_height: int):
    """Whether ``box = (x0, y0, x1, y1)`` is a non-empty box inside the tile grid."""
    return box[0] >= 0 and box[1] >= 0 and box[2] > box[0] and box[3] > box[1] and box[2] <= tile_width \
        and box[3] <= tile_height


@wp.kernel(enable_backward=False)
def isect_tiles_hist_kernel(
    ray_offset: int,
    order: wp.array(dtype=wp.int64),
    sorted_keys: wp.array(dtype=wp.int64),
    boxes: wp.array(dtype=wp.vec4i),
    n_images: int,
    n_parts: int,
    tile_width: int,
    tile_height: int,
    # outputs
    sorted_boxes: wp.array(dtype=wp.vec4i),
    corner_diffs: wp.array(dtype=wp.int32),
):
    """Part ``j`` of ``n_parts``: the sorted Gaussians ``s`` of ``part_range`` (``m`` the
    shortest of ``order``, ``sorted_keys``, ``sorted_boxes``), each Gaussian ``order[s]`` of
    image ``sorted_keys[s] >> 32``: its box in sorted order, ``sorted_boxes[s] =
    boxes[order[s]]`` (empty for an index outside ``boxes``), and, for a box inside the grid
    (``box_in_grid``), its four corners added to the part's own slab of ``corner_diffs``
    (``[n_parts, n_images, tile_height + 1, tile_width + 1]``): ``+1`` at ``(y0, x0)`` and
    ``(y1, x1)``, ``-1`` at ``(y0, x1)`` and ``(y1, x0)``. The 2D running sum of slab ``j`` is
    then part ``j``'s count per tile. Images outside ``[0, n_images)`` and writes outside the
    array are skipped."""
    j = wp.tid() + ray_offset
    m = wp.min(order.shape[0], wp.min(sorted_keys.shape[0], sorted_boxes.shape[0]))
    s0, s1 = part_range(j, n_parts, m)
    sx = wp.int64(tile_width + 1)
    sy = wp.int64(tile_height + 1) * sx
    slab = wp.int64(j) * wp.int64(n_images) * sy
    n_diffs = wp.int64(corner_diffs.shape[0])
    n_boxes = wp.int64(boxes.shape[0])
    for s in range(s0, s1):  # the gather alone first: its loads overlap
        g = order[s]
        box = wp.vec4i(0, 0, 0, 0)
        if g >= wp.int64(0) and g < n_boxes:
            box = boxes[int(g)]
        sorted_boxes[s] = box
    for s in range(s0, s1):
        box = sorted_boxes[s]
        image = sorted_keys[s] >> wp.int64(32)
        if image >= wp.int64(0) and image < wp.int64(n_images) and box_in_grid(box, tile_width, tile_height):
            at = slab + image * sy
            if at >= wp.int64(0) and at + sy <= n_diffs:
                r0 = int(at + wp.int64(box[1]) * sx)
                r1 = int(at + wp.int64(box[3]) * sx)
                wp.atomic_add(corner_diffs, r0 + box[0], 1)
                wp.atomic_sub(corner_diffs, r0 + box[2], 1)
                wp.atomic_sub(corner_diffs, r1 + box[0], 1)
                wp.atomic_add(corner_diffs, r1 + box[2], 1)


@wp.kernel(enable_backward=False)
def isect_tiles_scatter_kernel(
    ray_offset: int,
    order: wp.array(dtype=wp.int64),
    sorted_keys: wp.array(dtype=wp.int64),
    sorted_boxes: wp.array(dtype=wp.vec4i),
    n_images: int,
    n_parts: int,
    tile_width: int,
    tile_height: int,
    tile_n_bits: int,
    # outputs
    cursors: wp.array(dtype=wp.int32),
    isect_ids: wp.array(dtype=wp.int64),
    flatten_ids: wp.array(dtype=wp.int32),
):
    """Part ``j`` (the sorted Gaussians ``s`` of ``part_range``, as in the histogram): each
    tile of the box ``sorted_boxes[s]`` (one inside the grid, of an image ``image =
    sorted_keys[s] >> 32`` in ``[0, n_images)``), row-major: bucket ``b = image T + tile``
    (``T = tile_width tile_height``) takes position ``p = cursors[j B + b]`` (``B = n_images
    T``: part ``j``'s own cursors, from where its entries of the bucket start),
    ``cursors[j B + b] = p + 1``, ``isect_ids[p] = image << (32 + tile_n_bits) | tile << 32 |
    depth bits`` and ``flatten_ids[p] = order[s]``. Writes outside the arrays are skipped."""
    j = wp.tid() + ray_offset
    m = wp.min(order.shape[0], wp.min(sorted_keys.shape[0], sorted_boxes.shape[0]))
    s0, s1 = part_range(j, n_parts, m)
    n_tiles = wp.int64(tile_width) * wp.int64(tile_height)
    n_buckets = wp.int64(n_images) * n_tiles
    part = wp.int64(j) * n_buckets
    n = isect_ids.shape[0]
    if part >= wp.int64(0) and part + n_buckets <= wp.int64(cursors.shape[0]):
        for s in range(s0, s1):
            key = sorted_keys[s]
            image = key >> wp.int64(32)
            box = sorted_boxes[s]
            if image >= wp.int64(0) and image < wp.int64(n_images) and box_in_grid(box, tile_width, tile_height):
                low = (image << wp.int64(32 + tile_n_bits)) | (key & wp.int64(0xFFFFFFFF))
                g = wp.int32(order[s])
                base = int(part + image * n_tiles)
                w = box[2] - box[0]
                skip = tile_width - w
                tile = box[1] * tile_width + box[0]
                x = int(0)
                for k in range(w * (box[3] - box[1])):
                    p = wp.atomic_add(cursors, base + tile, 1)  # the part's own cursor: no other writer
                    if p >= 0 and p < n:
                        isect_ids[p] = low | (wp.int64(tile) << wp.int64(32))
                        flatten_ids[p] = g
                    x += 1
                    row_end = x == w
                    tile += wp.where(row_end, skip + 1, 1)
                    x = wp.where(row_end, 0, x)


#: ids read per load in the sortedness scan (one index computation per row of 8)
SCAN_ROW = 8
_SCAN_ROW = wp.constant(SCAN_ROW)


@wp.kernel(enable_backward=False)
def isect_offset_encode_scan_kernel(
    ray_offset: int,
    isect_ids: wp.array(dtype=wp.int64),
    id_rows: wp.array(dtype=wp.types.vector(SCAN_ROW, wp.int64)),
    n_parts: int,
    n_tiles: int,
    tile_n_bits: int,
    # outputs
    unsorted: wp.array(dtype=wp.int32),
    offsets: wp.array(dtype=wp.int32),
):
    """Part ``j`` of ``n_parts``: ``unsorted[j] = 1`` when an id is below the one before it
    among the rows ``part_range`` of ``id_rows`` (the first ``8 R`` ids as ``R = n / 8`` rows
    of 8, each row's first id compared with the id before the row; the last part also scans
    the ids after the last row), else 0; and, for the tile rays ``r`` of ``part_range`` over
    the ``offsets`` (``r = image T + tile``), the number of ``isect_ids`` whose ``(image,
    tile)`` part (``id >> 32``) is below ``r``'s (a binary search: a count for sorted ids)."""
    j = wp.tid() + ray_offset
    n = isect_ids.shape[0]
    n_rows = wp.min(id_rows.shape[0], n / _SCAN_ROW)
    bad = wp.int32(0)
    q0, q1 = part_range(j, n_parts, n_rows)
    if q1 > q0:
        prev = id_rows[q0][0]
        if q0 > 0:
            prev = isect_ids[_SCAN_ROW * q0 - 1]
        for q in range(q0, q1):
            row = id_rows[q]
            for k in range(_SCAN_ROW):
                bad = wp.where(row[k] < prev, wp.int32(1), bad)
                prev = row[k]
    if j == n_parts - 1 and n > 0:
        t0 = _SCAN_ROW * n_rows
        prev = isect_ids[wp.max(t0 - 1, 0)]
        for i in range(t0, n):
            cur = isect_ids[i]
            bad = wp.where(cur < prev, wp.int32(1), bad)
            prev = cur
    if j >= 0 and j < unsorted.shape[0]:
        unsorted[j] = bad
    r0, r1 = part_range(j, n_parts, offsets.shape[0])
    for r in range(r0, r1):
        offsets[r] = wp.int32(tile_start(isect_ids, n, r, n_tiles, tile_n_bits))


for _T in FLOAT_TYPES:
    _a = wp.array(dtype=_T)
    wp.overload(quat_scale_to_covar_preci_fwd_kernel, {"quats": _a, "scales": _a, "covars": _a, "precis": _a})
    wp.overload(quat_scale_to_covar_preci_bwd_kernel, {"quats": _a, "scales": _a, "grad_covars": _a,
                                                       "grad_precis": _a, "grad_quats": _a, "grad_scales": _a})
    wp.overload(fully_fused_projection_fwd_kernel, {
        "means": _a, "covars": _a, "quats": _a, "scales": _a, "opacities": _a, "viewmats": _a, "ks": _a,
        "eps2d": _T, "near_plane": _T, "far_plane": _T, "radius_clip": _T,
        "means2d": _a, "depths": _a, "conics": _a, "compensations": _a})
    wp.overload(fully_fused_projection_bwd_kernel, {
        "means": _a, "covars": _a, "quats": _a, "scales": _a, "viewmats": _a, "ks": _a, "conics": _a,
        "compensations": _a, "grad_means2d": _a, "grad_depths": _a, "grad_conics": _a, "grad_compensations": _a,
        "eps2d": _T, "grad_means": _a, "grad_covars": _a, "grad_quats": _a, "grad_scales": _a,
        "grad_viewmats_part": _a})
    _v = wp.array(dtype=wp.types.vector(3, _T))
    _v2 = wp.array2d(dtype=wp.types.vector(3, _T))
    wp.overload(spherical_harmonics_fwd_kernel, {"dirs": _v, "coeffs": _v2, "colors": _v})
    wp.overload(spherical_harmonics_render_kernel, {"means": _v, "cam_x": _T, "cam_y": _T, "cam_z": _T, "sh0": _v2,
                                                    "shn": _v2, "depths": _a, "colors": wp.array2d(dtype=_T)})
    wp.overload(spherical_harmonics_bwd_kernel, {"dirs": _v, "coeffs": _v2, "grad_colors": _v,
                                                 "grad_coeffs": _v2, "grad_dirs": _v})
    wp.overload(isect_tiles_box_kernel, {"means2d": wp.array(dtype=wp.types.vector(2, _T))})
