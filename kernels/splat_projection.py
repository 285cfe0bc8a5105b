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
"""

from typing import Any

import warp as wp

from .common import FLOAT_TYPES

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


# gsplat's degree-4 band (Sloan's "Efficient Spherical Harmonic Evaluation"), its literals
_S4A = wp.constant(wp.float64(0.6258357354491763))
_S4B = wp.constant(wp.float64(-1.770130769779931))
_S4C1 = wp.constant(wp.float64(3.31161143515146))
_S4C0 = wp.constant(wp.float64(-0.47308734787878))
_S4D1 = wp.constant(wp.float64(-4.683325804901025))
_S4D0 = wp.constant(wp.float64(2.007139630671868))
_S4K = wp.constant(wp.float64(1.984313483298443))
_S4M = wp.constant(wp.float64(-1.006230589874905))
_S3P1 = wp.constant(wp.float64(1.865881662950577))
_S3P0 = wp.constant(wp.float64(-1.119528997770346))
_S2Q1 = wp.constant(wp.float64(0.9461746957575601))
_S2Q0 = wp.constant(wp.float64(-0.3153915652525201))


@wp.kernel(enable_backward=False)
def spherical_harmonics_band4_fwd_kernel(
    ray_offset: int,
    dirs: wp.array(dtype=Any),
    # outputs
    out: wp.array(dtype=Any),
):
    """Direction ``p`` (a unit vector ``dirs[3p:]``): the nine degree-4 bases ``Y_16 .. Y_24`` at
    ``out[9p:]``; with ``c1 + i s1 = (x + i y)^2`` and likewise ``c2, s2`` (cube), ``c3, s3`` (4th power)::

        Y16..24 = a s3, b z s2, (c1 z^2 + c0) s1, d(z) y, k z^2 (p1 z^2 + p0) + m (q1 z^2 + q0),
                  d(z) x, (c1 z^2 + c0) c1, b z c2, a c3,     d(z) = z (d1 z^2 + d0)
    """
    p = wp.tid() + ray_offset
    x = dirs[3 * p]
    y = dirs[3 * p + 1]
    z = dirs[3 * p + 2]
    z2 = z * z
    c1 = x * x - y * y
    s1 = dirs.dtype(2.0) * x * y
    c2 = x * c1 - y * s1
    s2 = x * s1 + y * c1
    c3 = x * c2 - y * s2
    s3 = x * s2 + y * c2
    ta = dirs.dtype(_S4A)
    tb = dirs.dtype(_S4B) * z
    tc = dirs.dtype(_S4C1) * z2 + dirs.dtype(_S4C0)
    td = z * (dirs.dtype(_S4D1) * z2 + dirs.dtype(_S4D0))
    o = 9 * p
    out[o] = ta * s3
    out[o + 1] = tb * s2
    out[o + 2] = tc * s1
    out[o + 3] = td * y
    out[o + 4] = (dirs.dtype(_S4K) * z2 * (dirs.dtype(_S3P1) * z2 + dirs.dtype(_S3P0))
                  + dirs.dtype(_S4M) * (dirs.dtype(_S2Q1) * z2 + dirs.dtype(_S2Q0)))
    out[o + 5] = td * x
    out[o + 6] = tc * c1
    out[o + 7] = tb * c2
    out[o + 8] = ta * c3


@wp.kernel(enable_backward=False)
def spherical_harmonics_band4_bwd_kernel(
    ray_offset: int,
    dirs: wp.array(dtype=Any),
    grad_out: wp.array(dtype=Any),
    # outputs
    grad_dirs: wp.array(dtype=Any),
):
    """``grad_dirs[p] = sum_k grad_out[p, k] grad Y_{16+k}(dirs[p])`` (the polynomials' partials)."""
    p = wp.tid() + ray_offset
    x = dirs[3 * p]
    y = dirs[3 * p + 1]
    z = dirs[3 * p + 2]
    two = dirs.dtype(2.0)
    three = dirs.dtype(3.0)
    z2 = z * z
    x2 = x * x
    y2 = y * y
    c1 = x2 - y2
    s1 = two * x * y
    c2 = x * c1 - y * s1
    s2 = x * s1 + y * c1
    c3 = x * c2 - y * s2
    s3 = x * s2 + y * c2
    ta = dirs.dtype(_S4A)
    cb = dirs.dtype(_S4B)
    tb = cb * z
    c1z = dirs.dtype(_S4C1)
    tc = c1z * z2 + dirs.dtype(_S4C0)
    d1 = dirs.dtype(_S4D1)
    td = z * (d1 * z2 + dirs.dtype(_S4D0))
    dtd = three * d1 * z2 + dirs.dtype(_S4D0)
    dtc = two * c1z * z
    p1 = dirs.dtype(_S3P1)
    d20 = (dirs.dtype(_S4K) * (two * z * (p1 * z2 + dirs.dtype(_S3P0)) + two * p1 * z2 * z)
           + dirs.dtype(_S4M) * two * dirs.dtype(_S2Q1) * z)
    o = 9 * p
    g0 = grad_out[o]
    g1 = grad_out[o + 1]
    g2 = grad_out[o + 2]
    g3 = grad_out[o + 3]
    g4 = grad_out[o + 4]
    g5 = grad_out[o + 5]
    g6 = grad_out[o + 6]
    g7 = grad_out[o + 7]
    g8 = grad_out[o + 8]
    # partials of c2, s2, c3, s3 in x and y
    dc2x = three * c1
    dc2y = dirs.dtype(-6.0) * x * y
    dc3x = dirs.dtype(4.0) * c2
    dc3y = dirs.dtype(-4.0) * s2
    dx = (ta * (g0 * dirs.dtype(4.0) * s2 + g8 * dc3x) + tb * (g1 * (-dc2y) + g7 * dc2x)
          + tc * two * (g2 * y + g6 * x) + td * g5)
    dy = (ta * (g0 * dc3x + g8 * dc3y) + tb * (g1 * dc2x + g7 * dc2y) + tc * two * (g2 * x - g6 * y) + td * g3)
    dz = cb * (g1 * s2 + g7 * c2) + dtc * (g2 * s1 + g6 * c1) + dtd * (g3 * y + g5 * x) + d20 * g4
    grad_dirs[3 * p] = dx
    grad_dirs[3 * p + 1] = dy
    grad_dirs[3 * p + 2] = dz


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
    wp.overload(spherical_harmonics_band4_fwd_kernel, {"dirs": _a, "out": _a})
    wp.overload(spherical_harmonics_band4_bwd_kernel, {"dirs": _a, "grad_out": _a, "grad_dirs": _a})
