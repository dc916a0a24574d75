"""The filament preconditioner of L-BFGS: P = the Hessian, made positive semidefinite, of every filament's
stretching and bending, of the spring ends on it, of the boundary's walls on its beads and (``"contacts"``)
of its volume-exclusion contacts, plus μ I, factored per filament (warpmedyan/preconditioner.py).

A filament's beads b_0 … b_n form a chain (pointed → barbed). Its stretching and bending couple beads at
most two apart, and a spring end on a cylinder couples the cylinder's two beads, so the filament's block
of P is block pentadiagonal in 3 × 3 blocks: per bead ``diag`` (A_kk), ``lower1`` (A_k,k−1) and ``lower2``
(A_k,k−2). The coupling between a spring's two ends is left out (whether they lie on two filaments or
on one), and so is the coupling between the two cylinders of a contact: P is the block-Jacobi part of that
Hessian over filaments.

Blocks (positive semidefinite; pN/nm):

- a spring ½ k (|d| − r0)² along d: its exact Hessian with the negative part clipped,
  B = k d̂d̂ᵀ + k max(0, 1 − r0/|d|)(I − d̂d̂ᵀ). Stretching is the spring of a cylinder (k = K·108/l0,
  r0 = l0), and a spring end at P = (1 − a) x0 + a x1 gives its beads (1 − a)² B, a² B and the coupling
  a(1 − a) B;
- bending k (1 − cos θ) = ½ k |t2 − t1|² (exact for unit tangents t1, t2 of the cylinders x0 → x1 and
  x1 → x2): its Gauss–Newton part, with Jacobian blocks J0 = Π1, J1 = −Π1 − Π2, J2 = Π2 and
  Π_i = (I − t_i t_iᵀ)/l_i: A_ij += k J_i J_j;
- the walls' repulsion on a bead (kernels/boundary.py boundary_hessian): its exact Hessian, U''(d) n nᵀ per
  wall plus, on a curved wall, f (Π − r̂r̂ᵀ)/ρ, both positive semidefinite, on the bead's diagonal block;
- a volume-exclusion contact (``preconditioner = "contacts"``): a pair of cylinders within the cutoff
  and reach acts like a spring between its closest points p = x0 + s (x1 − x0) and q = y0 + t (y1 − y0)
  along their separation n = (p − q)/|p − q| (n ∝ u × v where the axes cross), of stiffness κ = ∂²U/∂τ²,
  U the pair's energy with the second cylinder moved rigidly by τ n: B = max(κ, 0) n nᵀ, spread evenly
  over the stretch where the two are closest, as two halves at its Gauss points, each on its cylinders'
  beads like a spring end (:func:`add_contact_block`). κ is a central difference of the analytic ∂U/∂τ
  (kernels/volume_exclusion.py exclusion_pair) at τ = ±h, h = 10⁻³ √(|p − q|² + δ²).

The factorization is block LDLᵀ along the chain, one thread per filament:

    D_k = A_kk − L_k,k−2 D_k−2 L_k,k−2ᵀ − L_k,k−1 D_k−1 L_k,k−1ᵀ,
    L_k,k−2 = A_k,k−2 D_k−2⁻¹,   L_k,k−1 = (A_k,k−1 − A_k,k−2 L_k−1,k−2ᵀ) D_k−1⁻¹,

stored in place (``diag`` ← D_k⁻¹, ``lower1`` ← L_k,k−1, ``lower2`` ← L_k,k−2). A pinned bead's row and
column are the identity's. The kernels that build P work only on the replicas whose ``refresh`` flag is
set; the solve, on those whose direction is renewed.
"""

from typing import Any

import warp as wp

from .boundary import boundary_hessian
from .precision import overload_precisions
from .reduction import HISTORY_BINS
from .volume_exclusion import closest_separation, exclusion_pair, pair_positions

wp.set_module_options({"enable_backward": False})


@wp.func
def spring_block(d: wp.vec3d, k: wp.float64, r0: wp.float64):
    """The Hessian of ½ k (|d| − r0)² with its negative part clipped (pN/nm):
    k d̂d̂ᵀ + k max(0, 1 − r0/|d|)(I − d̂d̂ᵀ)."""
    length = wp.length(d)
    if length <= wp.float64(0.0):
        return wp.mat33d()
    t = d / length
    tt = wp.outer(t, t)
    tension = wp.max(wp.float64(0.0), wp.float64(1.0) - r0 / length)
    return k * tt + (k * tension) * (wp.identity(3, dtype=wp.float64) - tt)


@wp.func
def tangent_projector(d: wp.vec3d):
    """Π = (I − t tᵀ)/|d|, t = d/|d| (1/nm): the derivative of the unit tangent t with respect to d."""
    length = wp.length(d)
    if length <= wp.float64(0.0):
        return wp.mat33d()
    t = d / length
    return (wp.identity(3, dtype=wp.float64) - wp.outer(t, t)) / length


@wp.func
def add_end_block(c: int, a: wp.float64, b: wp.mat33d, cyl_bead0: wp.array(dtype=wp.int32),
                  cyl_bead1: wp.array(dtype=wp.int32), diag: wp.array(dtype=wp.mat33d),
                  lower1: wp.array(dtype=wp.mat33d)):
    """Spread block b of a point at fraction a along cylinder c on its two beads: (1 − a)² b, a² b and
    the coupling a (1 − a) b."""
    one = wp.float64(1.0)
    wp.atomic_add(diag, cyl_bead0[c], (one - a) * (one - a) * b)
    wp.atomic_add(diag, cyl_bead1[c], a * a * b)
    wp.atomic_add(lower1, cyl_bead1[c], a * (one - a) * b)


@wp.func
def add_contact_block(ci: int, cj: int, x1: wp.vec3d, u: wp.vec3d, y1: wp.vec3d, v: wp.vec3d, s: wp.float64,
                      t: wp.float64, d: wp.float64, b: wp.mat33d, cyl_bead0: wp.array(dtype=wp.int32),
                      cyl_bead1: wp.array(dtype=wp.int32), diag: wp.array(dtype=wp.mat33d),
                      lower1: wp.array(dtype=wp.mat33d)):
    """Block b of the pair of cylinders x1 + s u (ci) and y1 + t v (cj), closest at (s, t), d nm apart, spread
    evenly over the stretch [c − w, c + w] of ci's parameter s where they are about that close: w is the
    smaller of half the overlap [lo, hi] (in s) of cj's projection on ci's axis and d / (|u| sin θ), the
    stretch of s over which the separation of crossing axes grows from d to about √2 d; c is s moved into
    [lo + w, hi − w]. The stretch is taken on ci and mapped onto cj point by point (a heuristic, not
    symmetric in the pair).
    Two Gauss points c ± w/√3 with b/2 each (each with its nearest point on cj) hold the even spread's
    (1 − a)², a², a(1 − a) exactly. Parallel cylinders thus get the curvature along the whole overlap, where
    the closest points are arbitrary (s = 0), and crossing ones, w → 0, the block at the closest points.
    Without an overlap (end to end) the block sits at the closest points."""
    zero, one, half = wp.float64(0.0), wp.float64(1.0), wp.float64(0.5)
    a = wp.dot(u, u)
    e = wp.dot(v, v)
    s1 = wp.dot(y1 - x1, u) / a
    s2 = wp.dot(y1 + v - x1, u) / a
    lo = wp.max(zero, wp.min(s1, s2))
    hi = wp.min(one, wp.max(s1, s2))
    if hi <= lo:
        add_end_block(ci, s, b, cyl_bead0, cyl_bead1, diag, lower1)
        add_end_block(cj, t, b, cyl_bead0, cyl_bead1, diag, lower1)
        return
    w = half * (hi - lo)
    across = wp.length(wp.cross(u, v)) / wp.sqrt(e)  # |u| sin θ
    if across * w > d:
        w = d / across
    c = wp.clamp(s, lo + w, hi - w)
    g = w / wp.sqrt(wp.float64(3.0))
    for k in range(2):
        sk = c - g + wp.float64(2 * k) * g
        tk = wp.clamp(wp.dot(x1 + sk * u - y1, v) / e, zero, one)
        add_end_block(ci, sk, half * b, cyl_bead0, cyl_bead1, diag, lower1)
        add_end_block(cj, tk, half * b, cyl_bead0, cyl_bead1, diag, lower1)


@wp.kernel
def reset_blocks(count: wp.array(dtype=wp.int32), refresh: wp.array(dtype=wp.int32),
                 replica: wp.array(dtype=wp.int32), shift: wp.float64, diag: wp.array(dtype=wp.mat33d),
                 lower1: wp.array(dtype=wp.mat33d), lower2: wp.array(dtype=wp.mat33d)):
    """One thread per bead of a refreshed replica: diag = μ I (``shift``, pN/nm), no couplings."""
    i = wp.tid()
    if i >= count[0]:  # launched over the capacity: rows past the count are idle
        return
    if refresh[replica[i]] == 0:
        return
    diag[i] = shift * wp.identity(3, dtype=wp.float64)
    lower1[i] = wp.mat33d()
    lower2[i] = wp.mat33d()


@wp.kernel
def filament_blocks(count: wp.array(dtype=wp.int32), x: wp.array(dtype=Any), cyl_bead0: wp.array(dtype=wp.int32),
                    cyl_bead1: wp.array(dtype=wp.int32), cyl_monomers: wp.array(dtype=wp.int32),
                    cyl_next: wp.array(dtype=wp.int32), k_stretch: wp.float64, k_bend: wp.float64,
                    monomer_length: wp.float64, full_length: wp.float64, refresh: wp.array(dtype=wp.int32),
                    replica: wp.array(dtype=wp.int32), diag: wp.array(dtype=wp.mat33d),
                    lower1: wp.array(dtype=wp.mat33d), lower2: wp.array(dtype=wp.mat33d)):
    """One thread per cylinder: its stretching block, and the bending blocks with the next cylinder (the
    constants of kernels/filament.py filament_forces)."""
    c = wp.tid()
    if c >= count[0]:  # launched over the capacity: rows past the count are idle
        return
    i0 = cyl_bead0[c]
    if refresh[replica[i0]] == 0:
        return
    i1 = cyl_bead1[c]
    x0 = wp.vec3d(x[i0])
    x1 = wp.vec3d(x[i1])
    l0 = monomer_length * wp.float64(cyl_monomers[c])
    b = spring_block(x1 - x0, k_stretch * full_length / l0, l0)
    wp.atomic_add(diag, i0, b)
    wp.atomic_add(diag, i1, b)
    wp.atomic_sub(lower1, i1, b)
    n = cyl_next[c]
    if n >= 0:
        i2 = cyl_bead1[n]
        kb = k_bend * full_length / (monomer_length * wp.float64(cyl_monomers[n]))
        j0 = tangent_projector(x1 - x0)
        j2 = tangent_projector(wp.vec3d(x[i2]) - x1)
        j1 = -j0 - j2
        wp.atomic_add(diag, i0, kb * j0 * j0)
        wp.atomic_add(diag, i1, kb * j1 * j1)
        wp.atomic_add(diag, i2, kb * j2 * j2)
        wp.atomic_add(lower1, i1, kb * j1 * j0)
        wp.atomic_add(lower1, i2, kb * j2 * j1)
        wp.atomic_add(lower2, i2, kb * j2 * j0)


@wp.kernel
def spring_blocks(count: wp.array(dtype=wp.int32), x: wp.array(dtype=Any), cyl_bead0: wp.array(dtype=wp.int32),
                  cyl_bead1: wp.array(dtype=wp.int32), end_cyl: wp.array2d(dtype=wp.int32),
                  end_frac: wp.array2d(dtype=wp.float64), stiffness: wp.array(dtype=wp.float64),
                  rest_length: wp.array(dtype=wp.float64), refresh: wp.array(dtype=wp.int32),
                  replica: wp.array(dtype=wp.int32), diag: wp.array(dtype=wp.mat33d),
                  lower1: wp.array(dtype=wp.mat33d)):
    """One thread per linker or motor: the Gauss–Newton block of its spring on each end's cylinder."""
    i = wp.tid()
    if i >= count[0]:  # launched over the capacity: rows past the count are idle
        return
    c0 = end_cyl[i, 0]
    c1 = end_cyl[i, 1]
    if refresh[replica[cyl_bead0[c0]]] == 0:
        return
    one = wp.float64(1.0)
    s0 = end_frac[i, 0]
    s1 = end_frac[i, 1]
    p = (one - s0) * wp.vec3d(x[cyl_bead0[c0]]) + s0 * wp.vec3d(x[cyl_bead1[c0]])
    q = (one - s1) * wp.vec3d(x[cyl_bead0[c1]]) + s1 * wp.vec3d(x[cyl_bead1[c1]])
    b = spring_block(p - q, stiffness[i], rest_length[i])
    add_end_block(c0, s0, b, cyl_bead0, cyl_bead1, diag, lower1)
    add_end_block(c1, s1, b, cyl_bead0, cyl_bead1, diag, lower1)


@wp.kernel
def boundary_blocks(count: wp.array(dtype=wp.int32), x: wp.array(dtype=Any), shape: wp.int32, extent: wp.vec3d,
                    radius: wp.float64, eps: wp.float64, lam: wp.float64, a0: wp.float64,
                    refresh: wp.array(dtype=wp.int32), replica: wp.array(dtype=wp.int32),
                    diag: wp.array(dtype=wp.mat33d)):
    """One thread per bead: the wall energy's Hessian on its diagonal block (kernels/boundary.py
    boundary_hessian, the constants of boundary_forces)."""
    i = wp.tid()
    if i >= count[0]:  # launched over the capacity: rows past the count are idle
        return
    if refresh[replica[i]] == 0:
        return
    diag[i] = diag[i] + boundary_hessian(wp.vec3d(x[i]), shape, extent, radius, eps, lam, a0)


@wp.kernel
def exclusion_blocks(x: wp.array(dtype=Any), cyl_bead0: wp.array(dtype=wp.int32),
                     cyl_bead1: wp.array(dtype=wp.int32), pairs: wp.array2d(dtype=wp.int32),
                     count: wp.array(dtype=wp.int32), k: wp.float64, delta: wp.float64, cutoff: wp.float64,
                     reach: wp.float64, refresh: wp.array(dtype=wp.int32), replica: wp.array(dtype=wp.int32),
                     diag: wp.array(dtype=wp.mat33d), lower1: wp.array(dtype=wp.mat33d)):
    """One thread per row of the candidate list (as kernels/volume_exclusion.py exclusion_forces, with
    its cutoff; ``reach``: the smaller of its reach and the contact range, warpmedyan/preconditioner.py
    contact_range): the contact block max(κ, 0) n nᵀ of the pair, spread along the stretch of the two
    cylinders where they are closest (:func:`add_contact_block`)."""
    i = wp.tid()
    if i >= count[0]:
        return
    ci = pairs[i, 0]
    cj = pairs[i, 1]
    if refresh[replica[cyl_bead0[ci]]] == 0:
        return
    x1, x2, y1, y2 = pair_positions(x, cyl_bead0, cyl_bead1, ci, cj)
    mid = wp.float64(0.5) * (x1 + x2 - y1 - y2)
    if wp.dot(mid, mid) >= cutoff * cutoff:
        return
    u = x2 - x1
    v = y2 - y1
    s, t, r = closest_separation(u, v, x1 - y1)
    d = wp.length(r)
    if d >= reach:
        return
    n = wp.normalize(wp.cross(u, v))  # where the axes cross; zero for coincident parallel axes
    if d > wp.float64(1.0e-6) * (wp.length(u) + wp.length(v)):
        n = r / d
    h = wp.float64(1.0e-3) * wp.sqrt(d * d + delta * delta)
    ep, fp1, fp2, gp1, gp2 = exclusion_pair(x1, x2, y1 + h * n, y2 + h * n, k, delta)
    em, fm1, fm2, gm1, gm2 = exclusion_pair(x1, x2, y1 - h * n, y2 - h * n, k, delta)
    kappa = wp.dot((gm1 + gm2) - (gp1 + gp2), n) / (wp.float64(2.0) * h)  # ∂U/∂τ = −(F_y1 + F_y2)·n
    if kappa <= wp.float64(0.0):
        return
    add_contact_block(ci, cj, x1, u, y1, v, s, t, d, kappa * wp.outer(n, n), cyl_bead0, cyl_bead1, diag, lower1)


@wp.func
def chain_head(f: int, count: wp.array(dtype=wp.int32), alive: wp.array(dtype=wp.int32),
               pointed: wp.array(dtype=wp.int32), cyl_bead0: wp.array(dtype=wp.int32)):
    """The first bead (pointed end) of filament f's chain, or −1 for a row past the count (the kernels
    run over the capacity) or a destroyed filament."""
    if f >= count[0]:
        return int(-1)
    if alive[f] == 0:
        return int(-1)
    return cyl_bead0[pointed[f]]


@wp.func
def chain_next(bead: int, cyl: int, cyl_bead1: wp.array(dtype=wp.int32), cyl_link: wp.array(dtype=wp.int32)):
    """The bead after ``bead`` along a chain walked through cylinder ``cyl`` (−1 past the end), and the
    cylinder after it (``cyl_link``: next toward the barbed end, or prev toward the pointed end)."""
    if cyl < 0:
        return int(-1), int(-1)
    return cyl_bead1[cyl], cyl_link[cyl]


@wp.kernel
def factor_filaments(count: wp.array(dtype=wp.int32), pointed: wp.array(dtype=wp.int32),
                     alive: wp.array(dtype=wp.int32), cyl_bead0: wp.array(dtype=wp.int32),
                     cyl_bead1: wp.array(dtype=wp.int32), cyl_next: wp.array(dtype=wp.int32),
                     free: wp.array(dtype=Any), refresh: wp.array(dtype=wp.int32), replica: wp.array(dtype=wp.int32),
                     diag: wp.array(dtype=wp.mat33d), lower1: wp.array(dtype=wp.mat33d),
                     lower2: wp.array(dtype=wp.mat33d)):
    """One thread per filament: block LDLᵀ of its chain in place (module docstring)."""
    f = wp.tid()
    k = chain_head(f, count, alive, pointed, cyl_bead0)
    if k < 0:
        return
    if refresh[replica[k]] == 0:
        return
    c = pointed[f]
    p1 = int(-1)
    p2 = int(-1)
    zero = wp.mat33d()
    while k >= 0:
        if free[k] == type(free[k])(0.0):
            diag[k] = wp.identity(3, dtype=wp.float64)
            lower1[k] = zero
            lower2[k] = zero
        else:
            dk = diag[k]
            a2 = zero
            if p2 >= 0:
                if free[p2] != type(free[p2])(0.0):
                    a2 = lower2[k]
            a1 = zero
            if p1 >= 0:
                if free[p1] != type(free[p1])(0.0):
                    a1 = lower1[k] - a2 * wp.transpose(lower1[p1])
            l2 = zero
            if p2 >= 0:
                l2 = a2 * diag[p2]
            l1 = zero
            if p1 >= 0:
                l1 = a1 * diag[p1]
            dk = dk - l2 * wp.transpose(a2) - l1 * wp.transpose(a1)
            diag[k] = wp.inverse(dk)
            lower1[k] = l1
            lower2[k] = l2
        p2 = p1
        p1 = k
        k, c = chain_next(k, c, cyl_bead1, cyl_next)


@wp.kernel
def precondition(count: wp.array(dtype=wp.int32), forces: wp.array(dtype=Any), y: wp.array2d(dtype=Any),
                 coefficients: wp.array2d(dtype=wp.float64), renew: wp.array(dtype=wp.int32),
                 pointed: wp.array(dtype=wp.int32), barbed: wp.array(dtype=wp.int32), alive: wp.array(dtype=wp.int32),
                 cyl_bead0: wp.array(dtype=wp.int32), cyl_bead1: wp.array(dtype=wp.int32),
                 cyl_next: wp.array(dtype=wp.int32), cyl_prev: wp.array(dtype=wp.int32),
                 replica: wp.array(dtype=wp.int32), first: wp.array(dtype=wp.int32), diag: wp.array(dtype=wp.mat33d),
                 lower1: wp.array(dtype=wp.mat33d), lower2: wp.array(dtype=wp.mat33d),
                 solved: wp.array(dtype=Any), dots: wp.array(dtype=wp.float64)):
    """One thread per filament of a replica whose direction is renewed: solved = P⁻¹ q on its beads, with
    q = −f − Σ_j α_j y_j (α_j = coefficients[r, 2 + 2j], the first loop's), by forward and back
    substitution along the chain; then the products y_j·P⁻¹q (j < m) and f·P⁻¹q into blocks of HISTORY_BINS
    entries at ((m + 1) r + j)·HISTORY_BINS, the bin that of the filament's first bead within its replica
    (kernels/minimizer.py ``fold_history_blocks`` folds them)."""
    f = wp.tid()
    k = chain_head(f, count, alive, pointed, cyl_bead0)
    if k < 0:
        return
    r = replica[k]
    if renew[r] == 0:
        return
    c = pointed[f]
    memory = y.shape[0]
    head = k
    y1 = wp.vec3d(0.0, 0.0, 0.0)
    y2 = wp.vec3d(0.0, 0.0, 0.0)
    while k >= 0:  # forward: y_k = q_k − L_k,k−1 y_k−1 − L_k,k−2 y_k−2, then z_k = D_k⁻¹ y_k
        q = -wp.vec3d(forces[k])
        for j in range(memory):
            q = q - coefficients[r, 2 + 2 * j] * wp.vec3d(y[j, k])
        yk = q - lower1[k] * y1 - lower2[k] * y2
        solved[k] = type(forces[k])(diag[k] * yk)
        y2 = y1
        y1 = yk
        k, c = chain_next(k, c, cyl_bead1, cyl_next)
    c = barbed[f]
    k = cyl_bead1[c]
    n1 = int(-1)
    n2 = int(-1)
    x1 = wp.vec3d(0.0, 0.0, 0.0)
    x2 = wp.vec3d(0.0, 0.0, 0.0)
    fz = wp.float64(0.0)
    base = (memory + 1) * r * HISTORY_BINS + (head - first[r]) % HISTORY_BINS
    while k >= 0:  # back: x_k = z_k − L_k+1,kᵀ x_k+1 − L_k+2,kᵀ x_k+2
        xk = wp.vec3d(solved[k])
        if n1 >= 0:
            xk = xk - wp.transpose(lower1[n1]) * x1
        if n2 >= 0:
            xk = xk - wp.transpose(lower2[n2]) * x2
        solved[k] = type(forces[k])(xk)
        for j in range(memory):
            wp.atomic_add(dots, base + j * HISTORY_BINS, wp.dot(wp.vec3d(y[j, k]), xk))
        fz += wp.dot(wp.vec3d(forces[k]), xk)
        n2 = n1
        n1 = k
        x2 = x1
        x1 = xk
        k, c = chain_next(k, c, cyl_bead0, cyl_prev)
    wp.atomic_add(dots, base + memory * HISTORY_BINS, fz)


overload_precisions(filament_blocks, lambda s, v: {"x": wp.array(dtype=v)})
overload_precisions(spring_blocks, lambda s, v: {"x": wp.array(dtype=v)})
overload_precisions(boundary_blocks, lambda s, v: {"x": wp.array(dtype=v)})
overload_precisions(exclusion_blocks, lambda s, v: {"x": wp.array(dtype=v)})
overload_precisions(factor_filaments, lambda s, v: {"free": wp.array(dtype=s)})
overload_precisions(precondition, lambda s, v: {"forces": wp.array(dtype=v), "y": wp.array2d(dtype=v),
                                                 "solved": wp.array(dtype=v)})
