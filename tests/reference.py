"""Plain NumPy references of every mechanical term, written from the formulas (not from the kernels).

Volume exclusion is evaluated by Gauss–Legendre double quadrature of the integrand itself, so it is
independent of the closed form; it is accurate for pairs that are not much closer than the cylinder
length divided by the number of nodes. Each function returns (energy pN·nm, forces (beads, 3) pN).
"""

import numpy as np

MONOMER = 2.7
FULL = 108.0


def stretching(x, b0, b1, monomers, k):
    l0 = MONOMER * monomers
    kk = k * FULL / l0
    d = x[b1] - x[b0]
    length = np.linalg.norm(d, axis=1)
    energy = 0.5 * kk * (length - l0) ** 2
    f1 = -(kk * (length - l0) / length)[:, None] * d
    forces = np.zeros_like(x)
    np.add.at(forces, b1, f1)
    np.add.at(forces, b0, -f1)
    return energy.sum(), forces


def bending(x, b0, b1, nxt, monomers, k):
    c = np.nonzero(nxt >= 0)[0]
    n = nxt[c]
    kk = k * FULL / (MONOMER * monomers[n])
    p0, p1, p2 = x[b0[c]], x[b1[c]], x[b1[n]]
    forces = np.zeros_like(x)
    if len(c) == 0:
        return 0.0, forces
    a, b = p1 - p0, p2 - p1
    la, lb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    cos = np.einsum("ij,ij->i", a, b) / (la * lb)
    energy = kk * (1 - cos)
    dca = b / (la * lb)[:, None] - a * (cos / la**2)[:, None]
    dcb = a / (la * lb)[:, None] - b * (cos / lb**2)[:, None]
    np.add.at(forces, b0[c], -kk[:, None] * dca)
    np.add.at(forces, b1[c], kk[:, None] * (dca - dcb))
    np.add.at(forces, b1[n], kk[:, None] * dcb)
    return energy.sum(), forces


def _wall(d, eps, lam, a0):
    inside = d >= 0
    u = np.where(inside, eps * np.exp(-(np.where(inside, d, 0) - a0) / lam), eps * np.exp(a0 / lam) * (1 - d / lam))
    f = np.where(inside, u / lam, eps * np.exp(a0 / lam) / lam)
    return u, f


def boundary(x, shape, extent, radius, eps, lam, a0):
    energy = 0.0
    forces = np.zeros_like(x)
    if shape == "sphere":
        r = x - radius
        dist = np.linalg.norm(r, axis=1)
        u, f = _wall(radius - dist, eps, lam, a0)
        return u.sum(), -(f / dist)[:, None] * r
    axes = range(3)
    if shape == "cylinder":
        rxy = x[:, :2] - radius
        dist = np.linalg.norm(rxy, axis=1)
        u, f = _wall(radius - dist, eps, lam, a0)
        energy += u.sum()
        forces[:, :2] -= (f / dist)[:, None] * rxy
        axes = [2]
    for k in axes:
        ul, fl = _wall(x[:, k], eps, lam, a0)
        uh, fh = _wall(extent[k] - x[:, k], eps, lam, a0)
        energy += ul.sum() + uh.sum()
        forces[:, k] += fl - fh
    return energy, forces


def springs(x, b0, b1, end_cyl, end_frac, k, r0):
    c0, c1 = end_cyl[:, 0], end_cyl[:, 1]
    s0, s1 = end_frac[:, :1], end_frac[:, 1:]
    p = (1 - s0) * x[b0[c0]] + s0 * x[b1[c0]]
    q = (1 - s1) * x[b0[c1]] + s1 * x[b1[c1]]
    d = p - q
    length = np.linalg.norm(d, axis=1)
    energy = 0.5 * k * (length - r0) ** 2
    fp = -(k * (length - r0) / length)[:, None] * d
    forces = np.zeros_like(x)
    np.add.at(forces, b0[c0], (1 - s0) * fp)
    np.add.at(forces, b1[c0], s0 * fp)
    np.add.at(forces, b0[c1], -(1 - s1) * fp)
    np.add.at(forces, b1[c1], -s1 * fp)
    return energy.sum(), forces


def exclusion_pairs(x, b0, b1, filament, position, cutoff, skip=2, reach=np.inf):
    """All pairs i < j with midpoints closer than cutoff and closest approach below reach, minus
    same-filament neighbours (brute force)."""
    mid = 0.5 * (x[b0] + x[b1])
    i, j = np.triu_indices(len(b0), 1)
    close = np.linalg.norm(mid[i] - mid[j], axis=1) < cutoff
    close &= closest_approach(x[b0[i]], x[b1[i]], x[b0[j]], x[b1[j]]) < reach
    same = (filament[i] == filament[j]) & (np.abs(position[i] - position[j]) <= skip)
    keep = close & ~same
    return np.stack([i[keep], j[keep]], axis=1)


def closest_approach(x1, x2, y1, y2):
    """Distance of the closest points of segments x1→x2 and y1→y2 (arrays (..., 3)): the minimum of the
    convex f(s, t) = |w + s u − t v|² over [0, 1]² is at its stationary point if that lies inside the
    square, else on an edge, where it is the clamped minimum of a convex parabola. All five are formed
    and the smallest kept."""
    u, v, w = x2 - x1, y2 - y1, x1 - y1
    a, b, c = (u * u).sum(-1), (u * v).sum(-1), (v * v).sum(-1)
    d, e = (u * w).sum(-1), (v * w).sum(-1)
    f = lambda s, t: ((w + s[..., None] * u - t[..., None] * v) ** 2).sum(-1)  # noqa: E731
    zero, one = np.zeros_like(a), np.ones_like(a)
    best = np.minimum.reduce([f(zero, np.clip(e / c, 0, 1)), f(one, np.clip((e + b) / c, 0, 1)),
                              f(np.clip(-d / a, 0, 1), zero), f(np.clip((b - d) / a, 0, 1), one)])
    det = a * c - b * b  # ∂f/∂s = 0 = ∂f/∂t:  a s − b t = −d,  −b s + c t = e
    with np.errstate(divide="ignore", invalid="ignore"):
        s, t = (b * e - c * d) / det, (a * e - b * d) / det
    inside = (det > 1e-12 * a * c) & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
    best = np.where(inside, np.minimum(best, f(np.where(inside, s, 0), np.where(inside, t, 0))), best)
    return np.sqrt(best)


def range_switch(d, reach, width=2.0):
    """The smoothstep S that takes a pair's energy off over the last ``width`` nm below ``reach``: 1 up to
    reach − width, then 1 − 10τ³ + 15τ⁴ − 6τ⁵ (τ the fraction of the width crossed), 0 from reach on."""
    tau = np.clip((d - (reach - width)) / width, 0.0, 1.0)
    return 1.0 - tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)


def midpoint_distance(x1, x2, y1, y2):
    """|mid|, mid = (x1 + x2 − y1 − y2)/2: the distance of the cylinders' midpoints."""
    return np.linalg.norm(0.5 * (x1 + x2 - y1 - y2))


def volume_exclusion(x, b0, b1, pairs, k, delta, nodes=96, reach=None, cutoff=None):
    """k ∬ dl_i dl_j / (r² + δ²)² by Gauss–Legendre quadrature, with forces from the differentiated
    integrand. With ``reach`` each pair's energy U is S(d) U (:func:`range_switch` of its closest approach
    d); with ``cutoff`` instead (the model before the range) S(m) U of its midpoints' distance m. Its
    forces are S F − U ∇S, ∇S by central differences of S(distance) in each coordinate."""
    if reach is not None:
        distance, end = closest_approach, reach
    elif cutoff is not None:
        distance, end = midpoint_distance, cutoff
    else:
        distance = None
    g, w = np.polynomial.legendre.leggauss(nodes)
    s = 0.5 * (g + 1)
    w = 0.5 * w
    S, T = np.meshgrid(s, s, indexing="ij")
    W = np.outer(w, w)
    energy = 0.0
    forces = np.zeros_like(x)
    for ci, cj in pairs:
        x1, x2, y1, y2 = x[b0[ci]], x[b1[ci]], x[b0[cj]], x[b1[cj]]
        u, v, wv = x2 - x1, y2 - y1, x1 - y1
        la, lb = np.linalg.norm(u), np.linalg.norm(v)
        r = wv + S[..., None] * u - T[..., None] * v
        q = np.einsum("...k,...k", r, r) + delta**2
        J = np.sum(W / q**2)
        energy += k * la * lb * J
        g3 = W / q**3  # ∂(q⁻²)/∂r = −4 r q⁻³
        dr = lambda coef: -4.0 * np.einsum("ij,ij,ijk->k", g3, coef, r)  # noqa: E731
        dx1 = k * (-u / la * lb * J + la * lb * dr(1 - S))
        dx2 = k * (u / la * lb * J + la * lb * dr(S))
        dy1 = k * (-v / lb * la * J - la * lb * dr(1 - T))
        dy2 = k * (v / lb * la * J - la * lb * dr(T))
        grads = [dx1, dx2, dy1, dy2]
        if distance is not None:
            pair = k * la * lb * J
            ends = np.array([x1, x2, y1, y2])
            switch = range_switch(distance(*ends), end)
            energy += (switch - 1.0) * pair
            h = 1e-6
            for e in range(4):
                for c in range(3):
                    plus, minus = ends.copy(), ends.copy()
                    plus[e, c] += h
                    minus[e, c] -= h
                    d_switch = (range_switch(distance(*plus), end) - range_switch(distance(*minus), end)) / (2 * h)
                    grads[e][c] = switch * grads[e][c] + pair * d_switch
        for bead, grad in zip((b0[ci], b1[ci], b0[cj], b1[cj]), grads):
            forces[bead] -= grad
    return energy, forces
