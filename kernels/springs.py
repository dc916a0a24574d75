"""Harmonic linker and motor springs between points at fractional positions along two cylinders.

An end at fraction s on cylinder (x0 → x1) sits at P = (1 − s) x0 + s x1. With the other end at Q,

    U = ½ k (|P − Q| − r0)²,   F_P = −k (|P − Q| − r0) (P − Q)/|P − Q|,   F_Q = −F_P,

and the lever rule gives (1 − s) F_P to x0 and s F_P to x1. k is per spring (pN/nm): the linker
stiffness, or for a motor the stiffness per bound head times its bound heads (parallel cluster model).
"""

from typing import Any

import warp as wp

from .precision import overload_precisions
from .reduction import replica_bin

wp.set_module_options({"enable_backward": False})


@wp.func
def spring(p: Any, q: Any, k: Any, r0: Any):
    """U = ½ k (|p − q| − r0)²; returns (U, F_p) with F_q = −F_p."""
    d = p - q
    length = wp.length(d)
    stretch = length - r0
    f = type(k)(0.0) * d
    if length > type(k)(0.0):
        f = -(k * stretch / length) * d
    return type(k)(0.5) * k * stretch * stretch, f


@wp.kernel
def spring_forces(
    count: wp.array(dtype=wp.int32),
    x: wp.array(dtype=Any),
    cyl_bead0: wp.array(dtype=wp.int32),
    cyl_bead1: wp.array(dtype=wp.int32),
    end_cyl: wp.array2d(dtype=wp.int32),
    end_frac: wp.array2d(dtype=wp.float64),
    stiffness: wp.array(dtype=wp.float64),
    rest_length: wp.array(dtype=wp.float64),
    with_forces: wp.int32,
    forces: wp.array(dtype=Any),
    energy: wp.array(dtype=wp.float64),
    replica: wp.array(dtype=wp.int32),
    first: wp.array(dtype=wp.int32),
    stride: wp.int32,
    slot: wp.int32,
):
    """One thread per spring. end_cyl, end_frac: (springs, 2) cylinder index and fraction of each end;
    the spring parameters are float64 (chemistry writes them) and used in the positions' precision."""
    i = wp.tid()
    if i >= count[0]:  # launched over the capacity: rows past the count are idle
        return
    c0 = end_cyl[i, 0]
    c1 = end_cyl[i, 1]
    zero = x[cyl_bead0[c0]][0] * type(x[cyl_bead0[c0]][0])(0.0)
    s0 = type(zero)(end_frac[i, 0])
    s1 = type(zero)(end_frac[i, 1])
    one = type(zero)(1.0)
    a0 = cyl_bead0[c0]
    a1 = cyl_bead1[c0]
    b0 = cyl_bead0[c1]
    b1 = cyl_bead1[c1]
    p = (one - s0) * x[a0] + s0 * x[a1]
    q = (one - s1) * x[b0] + s1 * x[b1]
    u, f = spring(p, q, type(zero)(stiffness[i]), type(zero)(rest_length[i]))
    wp.atomic_add(energy, replica_bin(replica, a0, first, stride, slot, i), wp.float64(u))
    if with_forces != 0:
        wp.atomic_add(forces, a0, (one - s0) * f)
        wp.atomic_add(forces, a1, s0 * f)
        wp.atomic_add(forces, b0, -(one - s1) * f)
        wp.atomic_add(forces, b1, -s1 * f)


overload_precisions(
    spring_forces,
    lambda s, v: {
        "x": wp.array(dtype=v),
        "forces": wp.array(dtype=v),
    },
)
