"""Definitional per-ray Python-loop oracles (float64, one sample at a time).

They verify the reference on small cases; the reference then verifies the kernels.
Everything is written from the formulas, with no vectorisation and no shared code.
"""

import math


def rays(packed_info):
    return [(int(s), int(c)) for s, c in packed_info.tolist()]


def scan(x, packed_info, prod, exclusive):
    x = x.tolist()
    out = [0.0] * len(x)
    for s, c in rays(packed_info):
        acc = 1.0 if prod else 0.0
        for i in range(s, s + c):
            if exclusive:
                out[i] = acc
            acc = acc * x[i] if prod else acc + x[i]
            if not exclusive:
                out[i] = acc
    return out


def transmittance_from_density(t_starts, t_ends, sigmas, packed_info):
    ts, te, sg = t_starts.tolist(), t_ends.tolist(), sigmas.tolist()
    trans, alphas = [0.0] * len(sg), [0.0] * len(sg)
    for s, c in rays(packed_info):
        total = 0.0
        for i in range(s, s + c):
            tau = sg[i] * (te[i] - ts[i]) if te[i] > ts[i] else 0.0
            trans[i] = math.exp(-total)
            alphas[i] = -math.expm1(-tau)
            total += tau
    return trans, alphas


def transmittance_from_alpha(alphas, packed_info):
    a = alphas.tolist()
    trans = [0.0] * len(a)
    for s, c in rays(packed_info):
        t = 1.0
        for i in range(s, s + c):
            trans[i] = t
            t *= 1.0 - a[i]
    return trans


def accumulate(weights, values, packed_info):
    w = weights.tolist()
    v = values.tolist() if values is not None else [[1.0] for _ in w]
    d = len(v[0]) if v else (values.shape[1] if values is not None else 1)
    out = []
    for s, c in rays(packed_info):
        out.append([sum(w[i] * v[i][k] for i in range(s, s + c)) for k in range(d)])
    return out


def volume_render(t_starts, t_ends, sigmas, rgbs, packed_info, background=None, early_stop_eps=0.0):
    ts, te, sg, rgb = t_starts.tolist(), t_ends.tolist(), sigmas.tolist(), rgbs.tolist()
    colors, opac, depth, weights = [], [], [], [0.0] * len(sg)
    for s, c in rays(packed_info):
        col, o, dep, total = [0.0, 0.0, 0.0], 0.0, 0.0, 0.0
        for i in range(s, s + c):
            trans = math.exp(-total)
            if trans < early_stop_eps:
                break
            tau = sg[i] * (te[i] - ts[i]) if te[i] > ts[i] else 0.0
            w = trans * -math.expm1(-tau)
            weights[i] = w
            col = [col[k] + w * rgb[i][k] for k in range(3)]
            o += w
            dep += w * 0.5 * (ts[i] + te[i])
            total += tau
        if background is not None:
            col = [col[k] + background[k] * (1.0 - o) for k in range(3)]
        colors.append(col)
        opac.append([o])
        depth.append([dep])
    return colors, opac, depth, weights
