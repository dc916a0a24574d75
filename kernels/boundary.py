"""Exponential boundary repulsion on beads, summed over the walls of a sphere, cylinder or box.

Per wall, with d the distance from the bead to the wall (positive inside) and n the inward normal:

    U(d) = ε exp(−(d − a0)/λ)                       d ≥ 0
    U(d) = ε exp(a0/λ) (1 − d/λ)                    d < 0   (linear continuation: C¹, finite force)

so a bead at or beyond a wall has a large but finite energy and force F = −U'(d) n. Summing the walls
keeps the energy smooth at a cylinder's rims and a box's edges. A wall farther than a0 + 50 λ is
skipped (its contribution is below 2e-22 ε). Evaluated in float64 (exp(a0/λ) is
about 1e16 for the paper's a0 = 100 nm, λ = 2.7 nm) and cast back to the run's precision.

Geometry: shape 0 box [0, L]; 1 sphere of radius R centred at (R, R, R); 2 cylinder of radius R about
the z axis through (R, R), 0 ≤ z ≤ H.
"""

from typing import Any

import warp as wp

from .precision import overload_precisions
from .reduction import replica_bin

wp.set_module_options({"enable_backward": False})


@wp.func
def wall(d: wp.float64, eps: wp.float64, lam: wp.float64, a0: wp.float64):
    """Energy U(d) and the magnitude −U'(d) of the inward force for one wall (zero, rather than
    below ε·e⁻⁵⁰ ≈ 2e-22 ε, beyond d = a0 + 50 λ, which spares interior beads the exponentials)."""
    if d - a0 > wp.float64(50.0) * lam:
        return wp.float64(0.0), wp.float64(0.0)
    if d >= wp.float64(0.0):
        u = eps * wp.exp(-(d - a0) / lam)
        return u, u / lam
    u0 = eps * wp.exp(a0 / lam)
    return u0 * (wp.float64(1.0) - d / lam), u0 / lam


@wp.func
def wall_stiffness(d: wp.float64, eps: wp.float64, lam: wp.float64, a0: wp.float64):
    """(−U'(d), U''(d)) of one wall (pN, pN/nm): U/λ and U/λ² inside, u0/λ and 0 on the linear
    continuation beyond it, both 0 past a0 + 50 λ (as :func:`wall`)."""
    u, f = wall(d, eps, lam, a0)
    if d >= wp.float64(0.0):
        return f, f / lam
    return f, wp.float64(0.0)


@wp.func
def curved_offset(p: wp.vec3d, shape: wp.int32, radius: wp.float64):
    """The geometry every wall sum walks: (r, first), r the bead's offset from the sphere's centre (R, R, R)
    or from the cylinder's axis through (R, R) (in the xy plane), zero in a box; ``first`` the first axis
    whose two plane walls (at 0 and the extent) bound the shape: 3 for the sphere (none), 2 for the
    cylinder (its bottom and top), 0 for the box."""
    if shape == 1:
        return p - wp.vec3d(radius, radius, radius), 3
    if shape == 2:
        return wp.vec3d(p[0] - radius, p[1] - radius, wp.float64(0.0)), 2
    return wp.vec3d(0.0, 0.0, 0.0), 0


@wp.func
def curved_wall_hessian(r: wp.vec3d, first: int, radius: wp.float64, eps: wp.float64, lam: wp.float64,
                        a0: wp.float64):
    """The Hessian of a curved wall of radius R on a bead at offset r (:func:`curved_offset`):
    U''(d) r̂r̂ᵀ + f (Π − r̂r̂ᵀ)/ρ with ρ = |r|, d = R − ρ, f = −U'(d) ≥ 0 and Π the identity on the axes
    below ``first``, the wall's radial plane; the second term is U'(d) ∇²d, the wall's curvature. Zero at the
    centre or on the axis."""
    dist = wp.length(r)
    if dist <= wp.float64(0.0):
        return wp.mat33d()
    f, k = wall_stiffness(radius - dist, eps, lam, a0)
    n = r / dist
    nn = wp.outer(n, n)
    plane = wp.mat33d()
    for axis in range(first):
        plane[axis, axis] = wp.float64(1.0)
    return k * nn + (f / dist) * (plane - nn)


@wp.func
def boundary_hessian(p: wp.vec3d, shape: wp.int32, extent: wp.vec3d, radius: wp.float64, eps: wp.float64,
                     lam: wp.float64, a0: wp.float64):
    """∂²U/∂p² of the total wall energy on a bead at p (pN/nm), positive semidefinite: U''(d) e eᵀ along the
    normal e of each plane wall, and the curved wall's :func:`curved_wall_hessian`."""
    r, first = curved_offset(p, shape, radius)
    hess = wp.mat33d()
    if shape != 0:
        hess = curved_wall_hessian(r, first, radius, eps, lam, a0)
    for axis in range(first, 3):
        f_lo, k_lo = wall_stiffness(p[axis], eps, lam, a0)
        f_hi, k_hi = wall_stiffness(extent[axis] - p[axis], eps, lam, a0)
        hess[axis, axis] = hess[axis, axis] + k_lo + k_hi
    return hess


@wp.func
def wall_distance(p: wp.vec3d, shape: wp.int32, extent: wp.vec3d, radius: wp.float64):
    """Distance (nm) from p to the nearest wall, positive inside (the geometry of :func:`curved_offset`)."""
    r, first = curved_offset(p, shape, radius)
    d = wp.float64(1.0e300)
    if shape != 0:
        d = radius - wp.length(r)
    for axis in range(first, 3):
        d = wp.min(d, wp.min(p[axis], extent[axis] - p[axis]))
    return d


@wp.func
def boundary_energy_force(p: wp.vec3d, shape: wp.int32, extent: wp.vec3d, radius: wp.float64, eps: wp.float64,
                          lam: wp.float64, a0: wp.float64):
    """Total wall energy (pN·nm) and force (pN) on a bead at p (nm): the curved wall of
    :func:`curved_offset`, then its axis-aligned plane walls."""
    energy = wp.float64(0.0)
    force = wp.vec3d(0.0, 0.0, 0.0)
    r, first = curved_offset(p, shape, radius)
    if shape != 0:
        dist = wp.length(r)
        u, f = wall(radius - dist, eps, lam, a0)
        energy += u
        if dist > wp.float64(0.0):
            force -= (f / dist) * r
    for axis in range(first, 3):
        u_lo, f_lo = wall(p[axis], eps, lam, a0)
        u_hi, f_hi = wall(extent[axis] - p[axis], eps, lam, a0)
        energy += u_lo + u_hi
        force[axis] = force[axis] + f_lo - f_hi
    return energy, force


@wp.kernel
def boundary_forces(
    count: wp.array(dtype=wp.int32),
    x: wp.array(dtype=Any),
    shape: wp.int32,
    extent: wp.vec3d,
    radius: wp.float64,
    eps: wp.float64,
    lam: wp.float64,
    a0: wp.float64,
    with_forces: wp.int32,
    forces: wp.array(dtype=Any),
    energy: wp.array(dtype=wp.float64),
    replica: wp.array(dtype=wp.int32),
    first: wp.array(dtype=wp.int32),
    stride: wp.int32,
    slot: wp.int32,
):
    """One thread per bead. x, forces: (beads,) vec3; energy: float64 bins at ``slot`` of each bead's replica."""
    i = wp.tid()
    if i >= count[0]:  # launched over the capacity: rows past the count are idle
        return
    xi = x[i]
    u, f = boundary_energy_force(wp.vec3d(xi), shape, extent, radius, eps, lam, a0)
    wp.atomic_add(energy, replica_bin(replica, i, first, stride, slot, i), u)
    if with_forces != 0:
        wp.atomic_add(forces, i, type(xi)(f))


overload_precisions(boundary_forces, lambda s, v: {"x": wp.array(dtype=v), "forces": wp.array(dtype=v)})
