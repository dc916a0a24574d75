"""Cylinder–cylinder volume exclusion: U = k ∬ dl_i dl_j / (r² + δ²)² over arc length, in closed form.

Cylinder i is x(s) = x1 + s u, cylinder j is y(t) = y1 + t v (s, t ∈ [0, 1]); r = w + s u − t v with
w = x1 − y1, and q = |r|² + δ². Arc length gives U = k |u| |v| I with I = ∬ ds dt / q².

Closed form (derived for warpmedyan, see docs/mechanics.md). Let n = u × v, h the distance between the
two infinite lines (h² = (w·n)²/|n|²) and α0, β0 the coordinates of the in-plane part of w,
w − h n̂ = α0 u − β0 v, i.e. α0 = n·(w × v)/|n|², β0 = n·(w × u)/|n|². The fields α = s + α0,
β = t + β0 satisfy ∂_s(α/q) + ∂_t(β/q) = 2(h² + δ²)/q², so by Green's theorem

    I = [(1 + α0) L(x2) − α0 L(x1) + (1 + β0) M(y2) − β0 M(y1)] / (2 (h² + δ²)),

where L(p) = ∫ dt / (|p − y(t)|² + δ²) and M(p) = ∫ ds / (|p − x(s)|² + δ²) are the endpoint-to-segment
integrals g(A, B, C) = ∫₀¹ dλ / (Aλ² + 2Bλ + C) = atan2(R, C + B) / R, R = √(AC − B²).

The regularization δ > 0 (default 0.1 nm) keeps touching, crossing and coincident pairs finite and
removes the coplanar 0/0 (h → 0). The remaining singularity is parallel cylinders (|n| → 0), where α0
and β0 grow like 1/sin θ and cancel; below sin²θ = PARALLEL_SIN2 the exact formula for parallel
segments is used instead, ∬ dξ dη / (D² + (ξ − η)²)² = Σ ±Φ(ξ − η) over the four corners with
Φ(z) = z atan(z/D) / (2 D³) (see parallel_pair for the cancellation-free arrangement).

Forces are the exact gradient of the same energy (reverse-mode by hand through the formula), computed
in float64 whatever the run's precision and cast back. A pair counts while its closest approach is below
the range, its energy switched smoothly to 0 over the range's last 2 nm (:func:`range_switch`); where the
range is at or beyond the midpoint cutoff, over the cutoff's last 2 nm of the midpoints' distance.
"""

from typing import Any

import warp as wp

from .precision import overload_precisions
from .reduction import replica_bin

wp.set_module_options({"enable_backward": False})

PARALLEL_SIN2 = wp.constant(wp.float64(1.0e-14))
"""sin²θ below which a pair is treated as parallel (float64 cancellation ~1e-16/sin θ above it)."""

RANGE_SWITCH = wp.constant(wp.float64(2.0))
"""nm below ``volume_range`` (or ``volume_cutoff``, where it ends the pairs) over which a pair's energy is
switched off (:func:`range_switch`): a sharp range made the energy jump there, and a minimization could
stall at the jump (docs/mechanics.md §2.4)."""


@wp.func
def closest_points(u: wp.vec3d, v: wp.vec3d, w: wp.vec3d):
    """Parameters (s, t) of the closest points of the segments x(s) = x1 + s u and y(t) = y1 + t v,
    s, t ∈ [0, 1], with w = x1 − y1. The minimum of the convex |w + s u − t v|² over the unit square
    (Ericson, Real-Time Collision Detection, §5.1.9): s of the two lines' closest points clamped to
    [0, 1] (s = 0 for parallel lines), t the best for that s, and if t had to be clamped, s the best for
    the clamped t. Needs |u|, |v| > 0."""
    a = wp.dot(u, u)
    e = wp.dot(v, v)
    b = wp.dot(u, v)
    c = wp.dot(u, w)
    f = wp.dot(v, w)
    zero, one = wp.float64(0.0), wp.float64(1.0)
    denom = a * e - b * b
    s = zero
    if denom > PARALLEL_SIN2 * a * e:
        s = wp.clamp((b * f - c * e) / denom, zero, one)
    t = (b * s + f) / e
    if t < zero:
        t = zero
        s = wp.clamp(-c / a, zero, one)
    elif t > one:
        t = one
        s = wp.clamp((b - c) / a, zero, one)
    return s, t


@wp.func
def closest_separation(u: wp.vec3d, v: wp.vec3d, w: wp.vec3d):
    """(s, t, r): the closest points' parameters (:func:`closest_points`) and their separation
    r = x(s) − y(t) = w + s u − t v (nm)."""
    s, t = closest_points(u, v, w)
    return s, t, w + s * u - t * v


@wp.func
def closest_approach2(u: wp.vec3d, v: wp.vec3d, w: wp.vec3d):
    """Squared distance of the closest points of the two segments (:func:`closest_separation`), nm²."""
    s, t, r = closest_separation(u, v, w)
    return wp.dot(r, r)


@wp.func
def pair_positions(x: wp.array(dtype=Any), cyl_bead0: wp.array(dtype=wp.int32), cyl_bead1: wp.array(dtype=wp.int32),
                   ci: int, cj: int):
    """The bead positions x1, x2 of cylinder ci and y1, y2 of cylinder cj, in float64 (nm)."""
    return (wp.vec3d(x[cyl_bead0[ci]]), wp.vec3d(x[cyl_bead1[ci]]), wp.vec3d(x[cyl_bead0[cj]]),
            wp.vec3d(x[cyl_bead1[cj]]))


@wp.func
def in_reach(x1: wp.vec3d, x2: wp.vec3d, y1: wp.vec3d, y2: wp.vec3d, cutoff: wp.float64, reach: wp.float64):
    """Whether the pair of cylinders x1 → x2, y1 → y2 counts: midpoints closer than ``cutoff`` and closest
    approach (:func:`closest_approach2`) below ``reach`` (nm). The closest approach is never more than the
    midpoints' distance, so it is tested only where reach < cutoff."""
    mid = wp.float64(0.5) * (x1 + x2 - y1 - y2)
    if wp.dot(mid, mid) >= cutoff * cutoff:
        return False
    if reach < cutoff:
        if closest_approach2(x2 - x1, y2 - y1, x1 - y1) >= reach * reach:
            return False
    return True


@wp.func
def range_switch(d: wp.float64, reach: wp.float64):
    """(S, dS/dd) of the switch that takes a pair's energy to 0 at the range: S = 1 up to
    d_on = reach − w, then S = 1 − 10τ³ + 15τ⁴ − 6τ⁵ = (1 − τ)³ (1 + 3τ + 6τ²) with τ = (d − d_on)/w (the
    factored form, free of cancellation, keeps S ≥ 0), which is 0 at the reach with its first two derivatives
    (C² in d, so forces and curvatures stay continuous where d is smooth); w = min(RANGE_SWITCH, reach/4)."""
    w = wp.min(RANGE_SWITCH, wp.float64(0.25) * reach)
    tau = (d - (reach - w)) / w
    one = wp.float64(1.0)
    if tau <= wp.float64(0.0):
        return one, wp.float64(0.0)
    if tau >= one:
        return wp.float64(0.0), wp.float64(0.0)
    rest = one - tau
    S = rest * rest * rest * (one + wp.float64(3.0) * tau + wp.float64(6.0) * tau * tau)
    dS = -wp.float64(30.0) * tau * tau * rest * rest / w
    return S, dS


QUARTER_PI = wp.constant(wp.float64(0.78539816339744830962))
HALF_PI = wp.constant(wp.float64(1.5707963267948966192))
PI = wp.constant(wp.float64(3.1415926535897932385))


@wp.func
def atan_reduced(t: wp.float64):
    """atan t for |t| ≤ 1/2, as t + t z P(z), z = t²: P of degree 11, fitted to a relative error of 4.5e-18
    over z ∈ [0, 1/4] (least squares at 400 Chebyshev nodes, weighted to the relative error, in 40-digit
    arithmetic); far below float64's half ulp, so the float64 evaluation is within about 1 ulp of atan t."""
    z = t * t
    p = wp.float64(0.010082059759526048093)
    p = p * z - wp.float64(0.027382486591658002455)
    p = p * z + wp.float64(0.041830405935385082572)
    p = p * z - wp.float64(0.051206910952083897136)
    p = p * z + wp.float64(0.058579821802629259381)
    p = p * z - wp.float64(0.066637601629381905106)
    p = p * z + wp.float64(0.076920685448132015099)
    p = p * z - wp.float64(0.090908958683578282289)
    p = p * z + wp.float64(0.11111110642892403357)
    p = p * z - wp.float64(0.14285714275946937206)
    p = p * z + wp.float64(0.19999999999897229458)
    p = p * z - wp.float64(0.33333333333332953029)
    return t + t * z * p


@wp.func
def arctan2(y: wp.float64, x: wp.float64):
    """atan2(y, x) ∈ [−π, π] (0 where both are 0; y = −0 counts as +0) for |x|, |y| below about 1e307, within
    2 ulp of the C library's and in about half its time on the CPU (14 against 28 ns on random arguments
    here; segment_integral takes four per pair). With r = |y|/|x|, one division brings the angle to |t| ≤ 1/2:
    t = |y|/|x| for r ≤ 1/2; t = (|y| − |x|)/(|y| + |x|) about π/4 for 1/2 < r < 2 (π/4 + atan t =
    atan((1 + t)/(1 − t)); the difference is exact there, by Sterbenz's lemma); t = −|x|/|y| for r ≥ 2
    (π/2 + atan(−1/u) = atan u); then :func:`atan_reduced`, reflected into the quadrant of (x, y)."""
    ax = wp.abs(x)
    ay = wp.abs(y)
    angle = wp.float64(0.0)
    if ay > wp.float64(0.0):
        if ay <= wp.float64(0.5) * ax:
            angle = atan_reduced(ay / ax)
        elif ay >= wp.float64(2.0) * ax:
            angle = HALF_PI + atan_reduced(-ax / ay)
        else:
            angle = QUARTER_PI + atan_reduced((ay - ax) / (ay + ax))
    if x < wp.float64(0.0):
        angle = PI - angle
    if y < wp.float64(0.0):
        angle = -angle
    return angle


@wp.func
def segment_integral(A: wp.float64, B: wp.float64, C: wp.float64):
    """g = ∫₀¹ dλ / (Aλ² + 2Bλ + C) and its partials (g, ∂g/∂A, ∂g/∂B, ∂g/∂C); needs AC > B², A > 0."""
    R = wp.sqrt(A * C - B * B)
    phi = arctan2(R, C + B)
    inv_R = wp.float64(1.0) / R  # two divisions instead of eight
    inv_P = wp.float64(1.0) / (C * (A + wp.float64(2.0) * B + C))
    g = phi * inv_R
    kappa = ((C + B) * inv_P - g) * inv_R
    half_kappa = wp.float64(0.5) * kappa * inv_R
    gA = half_kappa * C
    gB = -wp.float64(2.0) * half_kappa * B - inv_P
    gC = half_kappa * A - inv_P
    return g, gA, gB, gC


@wp.func
def corner(z: wp.float64, D: wp.float64):
    """ψ(z) = |z| atan(D/|z|) and its partials ∂ψ/∂z, ∂ψ/∂D (see parallel_pair)."""
    az = wp.abs(z)
    at = arctan2(D, az)
    r2 = z * z + D * D
    dz = at - az * D / r2
    if z < wp.float64(0.0):
        dz = -dz
    return az * at, dz, z * z / r2


@wp.func
def parallel_pair(u: wp.vec3d, v: wp.vec3d, w: wp.vec3d, k: wp.float64, delta2: wp.float64):
    """Parallel segments: U = k ∬ dξ dη / (D² + (ξ − η)²)² along x's axis, D² the mean squared
    distance of y's ends from x's line plus δ². Returns (U, ∂U/∂u, ∂U/∂v, ∂U/∂w).

    With corners z = (l_x − η1, −η1, l_x − η2, −η2) and signs s = (+, −, −, +),
    U = ±k [π/4 Σ s|z| − ½ Σ s ψ(z)] / D³ (Φ(z) = z atan(z/D)/(2D³) = (π|z|/4 − ψ(z)/2)/D³): the sum
    Σ s|z| is formed before scaling by 1/D³, so it cancels exactly for separated segments.
    """
    a = wp.dot(u, u)
    d = wp.dot(u, v)
    e = wp.dot(u, w)
    la = wp.sqrt(a)
    eta1 = -e / la
    eta2 = (d - e) / la
    # squared distances of y1 and y2 from x's line, from cross products (no cancellation when small)
    q = v - w
    m1 = wp.cross(u, w)
    m2 = wp.cross(u, q)
    p1 = wp.dot(m1, m1) / a
    p2 = wp.dot(m2, m2) / a
    D = wp.sqrt(wp.float64(0.5) * (p1 + p2) + delta2)
    ks = k
    if d < wp.float64(0.0):
        ks = -k
    z1 = la - eta1
    z2 = -eta1
    z3 = la - eta2
    z4 = -eta2
    ps1, dz1, dD1 = corner(z1, D)
    ps2, dz2, dD2 = corner(z2, D)
    ps3, dz3, dD3 = corner(z3, D)
    ps4, dz4, dD4 = corner(z4, D)
    A = (wp.abs(z1) - wp.abs(z2)) - (wp.abs(z3) - wp.abs(z4))
    B = (ps1 - ps2) - (ps3 - ps4)
    D3 = D * D * D
    bracket = QUARTER_PI * A - wp.float64(0.5) * B
    energy = ks * bracket / D3
    # ∂U/∂z_k = ks s_k [π/4 sgn(z_k) − ½ ψ'(z_k)] / D³
    g1 = ks * (QUARTER_PI * wp.sign(z1) - wp.float64(0.5) * dz1) / D3
    g2 = -ks * (QUARTER_PI * wp.sign(z2) - wp.float64(0.5) * dz2) / D3
    g3 = -ks * (QUARTER_PI * wp.sign(z3) - wp.float64(0.5) * dz3) / D3
    g4 = ks * (QUARTER_PI * wp.sign(z4) - wp.float64(0.5) * dz4) / D3
    D_b = -wp.float64(3.0) * energy / D - ks * wp.float64(0.5) * ((dD1 - dD2) - (dD3 - dD4)) / D3
    la_b = g1 + g3
    eta1_b = -g1 - g2
    eta2_b = -g3 - g4
    s_b = D_b / (wp.float64(2.0) * D) * wp.float64(0.5)  # bar of p1 and of p2
    a_b = la_b / (wp.float64(2.0) * la)
    # eta1 = -e/la, eta2 = (d - e)/la
    e_b = -eta1_b / la - eta2_b / la
    d_b = eta2_b / la
    a_b += (eta1_b * e - eta2_b * (d - e)) / (la * la) / (wp.float64(2.0) * la)
    # p1 = |u × w|²/a, p2 = |u × q|²/a with q = v − w
    two_s = wp.float64(2.0) * s_b / a
    gq = two_s * wp.cross(m2, u)
    gu = two_s * (wp.cross(w, m1) + wp.cross(q, m2)) - two_s * (p1 + p2) * u
    gu += wp.float64(2.0) * a_b * u + d_b * v + e_b * w
    gv = gq + d_b * u
    gw = two_s * wp.cross(m1, u) - gq + e_b * u
    return energy, gu, gv, gw


@wp.func
def exclusion_pair(x1: wp.vec3d, x2: wp.vec3d, y1: wp.vec3d, y2: wp.vec3d, k: wp.float64, delta: wp.float64):
    """U = k ∬ dl_i dl_j / (r² + δ²)² for cylinders x1→x2 and y1→y2 (nm; k in pN·nm³).

    Returns (U, F_x1, F_x2, F_y1, F_y2), forces in pN.
    """
    u = x2 - x1
    v = y2 - y1
    w = x1 - y1
    delta2 = delta * delta
    a = wp.dot(u, u)
    b = wp.dot(v, v)
    c = wp.dot(w, w)
    d = wp.dot(u, v)
    e = wp.dot(u, w)
    f = wp.dot(v, w)
    n = wp.cross(u, v)
    n2 = wp.dot(n, n)
    gu = wp.vec3d(0.0, 0.0, 0.0)
    gv = wp.vec3d(0.0, 0.0, 0.0)
    gw = wp.vec3d(0.0, 0.0, 0.0)
    energy = wp.float64(0.0)
    if n2 <= PARALLEL_SIN2 * a * b:
        energy, gu, gv, gw = parallel_pair(u, v, w, k, delta2)
    else:
        wxv = wp.cross(w, v)
        wxu = wp.cross(w, u)
        T = wp.dot(w, n)
        num_a = wp.dot(n, wxv)
        num_b = wp.dot(n, wxu)
        inv_n2 = wp.float64(1.0) / n2  # one division for the eight by n2 (and one for the three by den)
        alpha0 = num_a * inv_n2
        beta0 = num_b * inv_n2
        h2 = T * T * inv_n2
        den = wp.float64(2.0) * (h2 + delta2)
        inv_den = wp.float64(1.0) / den
        L1, L1A, L1B, L1C = segment_integral(b, -f, c + delta2)
        L2, L2A, L2B, L2C = segment_integral(b, -(f + d), a + wp.float64(2.0) * e + c + delta2)
        M1, M1A, M1B, M1C = segment_integral(a, e, c + delta2)
        M2, M2A, M2B, M2C = segment_integral(a, e - d, b - wp.float64(2.0) * f + c + delta2)
        S = (wp.float64(1.0) + alpha0) * L2 - alpha0 * L1 + (wp.float64(1.0) + beta0) * M2 - beta0 * M1
        integral = S * inv_den
        lij = wp.sqrt(a * b)
        energy = k * lij * integral
        # reverse mode
        I_b = k * lij
        lij_b = k * integral
        S_b = I_b * inv_den
        den_b = -S_b * integral
        h2_b = wp.float64(2.0) * den_b
        T_b = h2_b * wp.float64(2.0) * T * inv_n2
        n2_b = -h2_b * h2 * inv_n2
        alpha0_b = S_b * (L2 - L1)
        beta0_b = S_b * (M2 - M1)
        L2_b = S_b * (wp.float64(1.0) + alpha0)
        L1_b = -S_b * alpha0
        M2_b = S_b * (wp.float64(1.0) + beta0)
        M1_b = -S_b * beta0
        num_a_b = alpha0_b * inv_n2
        num_b_b = beta0_b * inv_n2
        n2_b += -(alpha0_b * alpha0 + beta0_b * beta0) * inv_n2
        half_lij_b = wp.float64(0.5) * lij_b / lij
        a_b = half_lij_b * b
        b_b = half_lij_b * a
        c_b = wp.float64(0.0)
        d_b = wp.float64(0.0)
        e_b = wp.float64(0.0)
        f_b = wp.float64(0.0)
        # L1 = g(b, -f, c + δ²)
        b_b += L1_b * L1A
        f_b -= L1_b * L1B
        c_b += L1_b * L1C
        # L2 = g(b, -(f + d), a + 2e + c + δ²)
        b_b += L2_b * L2A
        f_b -= L2_b * L2B
        d_b -= L2_b * L2B
        a_b += L2_b * L2C
        e_b += wp.float64(2.0) * L2_b * L2C
        c_b += L2_b * L2C
        # M1 = g(a, e, c + δ²)
        a_b += M1_b * M1A
        e_b += M1_b * M1B
        c_b += M1_b * M1C
        # M2 = g(a, e - d, b - 2f + c + δ²)
        a_b += M2_b * M2A
        e_b += M2_b * M2B
        d_b -= M2_b * M2B
        b_b += M2_b * M2C
        f_b -= wp.float64(2.0) * M2_b * M2C
        c_b += M2_b * M2C
        # vector quantities: n2 = n·n, T = w·n, num_a = n·(w×v), num_b = n·(w×u)
        n_b = wp.float64(2.0) * n2_b * n + T_b * w + num_a_b * wxv + num_b_b * wxu
        gw = T_b * n + num_a_b * wp.cross(v, n) + num_b_b * wp.cross(u, n)
        gv = num_a_b * wp.cross(n, w)
        gu = num_b_b * wp.cross(n, w)
        # n = u × v
        gu += wp.cross(v, n_b)
        gv += wp.cross(n_b, u)
        # dot products a..f
        gu += wp.float64(2.0) * a_b * u + d_b * v + e_b * w
        gv += wp.float64(2.0) * b_b * v + d_b * u + f_b * w
        gw += wp.float64(2.0) * c_b * w + e_b * u + f_b * v
    # u = x2 − x1, v = y2 − y1, w = x1 − y1; F = −∂U/∂x
    return energy, gu - gw, -gu, gv + gw, -gv


@wp.kernel
def exclusion_forces(
    x: wp.array(dtype=Any),
    cyl_bead0: wp.array(dtype=wp.int32),
    cyl_bead1: wp.array(dtype=wp.int32),
    pairs: wp.array2d(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    k: wp.float64,
    delta: wp.float64,
    cutoff: wp.float64,
    reach: wp.float64,
    with_forces: wp.int32,
    forces: wp.array(dtype=Any),
    energy: wp.array(dtype=wp.float64),
    replica: wp.array(dtype=wp.int32),
    first: wp.array(dtype=wp.int32),
    stride: wp.int32,
    slot: wp.int32,
):
    """One thread per row of the candidate list (pairs: (capacity, 2) cylinder indices, of which the
    first count[0] are pairs; launched over the capacity, so that a captured graph stays valid when the
    list is rebuilt in place).

    A pair contributes only while its midpoints are closer than ``cutoff`` and its closest approach d is
    below ``reach`` (nm), so the energy does not depend on when the candidate list was built. Its energy
    U is switched off continuously (:func:`range_switch`) in the distance q that ends it: S(q) U with
    q = d below a reach under the cutoff, q = m = |mid|, the midpoints' distance, at the cutoff otherwise
    (the model before the range, ``volume_range`` ≥ ``volume_cutoff``). Its forces are S F − U S'(q) ∇q,
    with ∇q = ((1 − s) r̂, s r̂, −(1 − t) r̂, −t r̂) for x1, x2, y1, y2 where q = d (the envelope theorem at
    the closest points x(s), y(t), r = x(s) − y(t)), and ½ (m̂, m̂, −m̂, −m̂) where q = m,
    mid = ½ (x1 + x2 − y1 − y2).
    """
    t = wp.tid()
    if t >= count[0]:
        return
    ci = pairs[t, 0]
    cj = pairs[t, 1]
    x1, x2, y1, y2 = pair_positions(x, cyl_bead0, cyl_bead1, ci, cj)
    mid = wp.float64(0.5) * (x1 + x2 - y1 - y2)
    m2 = wp.dot(mid, mid)
    if m2 >= cutoff * cutoff:
        return
    # the distance q that ends the pair, and its gradient (a1 n̂, a2 n̂, −b1 n̂, −b2 n̂) for x1, x2, y1, y2
    n = mid  # q = m at the cutoff: ½ each
    q2 = m2
    end = cutoff
    a1 = wp.float64(0.5)
    a2 = wp.float64(0.5)
    b1 = wp.float64(0.5)
    b2 = wp.float64(0.5)
    if reach < cutoff:  # q = d: the closest points x(s_c), y(t_c), n = r = x(s_c) − y(t_c)
        s_c, t_c, n = closest_separation(x2 - x1, y2 - y1, x1 - y1)
        q2 = wp.dot(n, n)
        if q2 >= reach * reach:
            return
        end = reach
        a1 = wp.float64(1.0) - s_c
        a2 = s_c
        b1 = wp.float64(1.0) - t_c
        b2 = t_c
    q = wp.sqrt(q2)
    switch, d_switch = range_switch(q, end)
    pair_energy, f1, f2, g1, g2 = exclusion_pair(x1, x2, y1, y2, k, delta)
    if switch < wp.float64(1.0):  # within the switch (so q > 0): S U, and its forces
        pull = pair_energy * d_switch / q * n  # U S'(q) n̂
        f1 = switch * f1 - a1 * pull
        f2 = switch * f2 - a2 * pull
        g1 = switch * g1 + b1 * pull
        g2 = switch * g2 + b2 * pull
        pair_energy = switch * pair_energy
    wp.atomic_add(energy, replica_bin(replica, cyl_bead0[ci], first, stride, slot, ci), pair_energy)
    if with_forces != 0:
        xi = x[cyl_bead0[ci]]  # its vector type is the run's precision
        wp.atomic_add(forces, cyl_bead0[ci], type(xi)(f1))
        wp.atomic_add(forces, cyl_bead1[ci], type(xi)(f2))
        wp.atomic_add(forces, cyl_bead0[cj], type(xi)(g1))
        wp.atomic_add(forces, cyl_bead1[cj], type(xi)(g2))


overload_precisions(exclusion_forces, lambda s, v: {"x": wp.array(dtype=v), "forces": wp.array(dtype=v)})
