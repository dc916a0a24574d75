"""Filament backbone: cylinder stretching and bending between consecutive cylinders.

Cylinders run from bead0 (pointed-end side) to bead1 (barbed-end side); ``cyl_next[c]`` is the
neighbouring cylinder toward the barbed end (−1 at the barbed end). Both constants are given for a full
108 nm cylinder and scaled by 108 nm / l0 of the cylinder (MEDYAN's convention, LITERATURE 1.3), where
l0 = 2.7 nm × monomers; bending uses l0 of the barbed-end-side cylinder of the pair.
"""

from typing import Any

import warp as wp

from .precision import overload_precisions
from .reduction import replica_bin
from .springs import spring

wp.set_module_options({"enable_backward": False})

@wp.func
def bending(x0: Any, x1: Any, x2: Any, k: Any):
    """U = k (1 − cos θ), θ the angle between a = x1 − x0 and b = x2 − x1.

    Returns (U, F0, F2) with F_i = −∂U/∂x_i (pN); F1 = −F0 − F2.
    """
    a = x1 - x0
    b = x2 - x1
    la = wp.length(a)
    lb = wp.length(b)
    inv = type(k)(1.0) / (la * lb)
    cos_t = wp.dot(a, b) * inv
    dcos_da = b * inv - a * (cos_t / (la * la))
    dcos_db = a * inv - b * (cos_t / (lb * lb))
    energy = k * (type(k)(1.0) - cos_t)
    return energy, -k * dcos_da, k * dcos_db


@wp.kernel
def filament_forces(
    count: wp.array(dtype=wp.int32),
    x: wp.array(dtype=Any),
    cyl_bead0: wp.array(dtype=wp.int32),
    cyl_bead1: wp.array(dtype=wp.int32),
    cyl_monomers: wp.array(dtype=wp.int32),
    cyl_next: wp.array(dtype=wp.int32),
    k_stretch: Any,
    k_bend: Any,
    monomer_length: Any,
    full_length: Any,
    with_forces: wp.int32,
    forces: wp.array(dtype=Any),
    energy: wp.array(dtype=wp.float64),
    replica: wp.array(dtype=wp.int32),
    first: wp.array(dtype=wp.int32),
    stride: wp.int32,
    stretch_slot: wp.int32,
    bend_slot: wp.int32,
):
    """One thread per cylinder: its stretching, and its bending with the next cylinder if any.

    monomer_length (2.7 nm) and full_length (108 nm) set l0 = monomer_length × monomers and the
    scale full_length / l0 of both constants.

    x, forces: (beads,) vec3 nm / pN; energy: float64 bins (pN·nm); each term's bins start at its slot (kernels/reduction.py).
    """
    c = wp.tid()
    if c >= count[0]:  # launched over the capacity: rows past the count are idle
        return
    i0 = cyl_bead0[c]
    i1 = cyl_bead1[c]
    l0 = monomer_length * type(k_stretch)(cyl_monomers[c])
    e_s, f1 = spring(x[i1], x[i0], k_stretch * full_length / l0, l0)  # F on bead1; bead0 gets −F
    wp.atomic_add(energy, replica_bin(replica, i0, first, stride, stretch_slot, c), wp.float64(e_s))
    if with_forces != 0:
        wp.atomic_add(forces, i0, -f1)
        wp.atomic_add(forces, i1, f1)
    n = cyl_next[c]
    if n >= 0:
        i2 = cyl_bead1[n]
        l0n = monomer_length * type(k_stretch)(cyl_monomers[n])
        e_b, g0, g2 = bending(x[i0], x[i1], x[i2], k_bend * full_length / l0n)
        wp.atomic_add(energy, replica_bin(replica, i0, first, stride, bend_slot, c), wp.float64(e_b))
        if with_forces != 0:
            wp.atomic_add(forces, i0, g0)
            wp.atomic_add(forces, i1, -g0 - g2)
            wp.atomic_add(forces, i2, g2)


overload_precisions(
    filament_forces,
    lambda s, v: {"x": wp.array(dtype=v), "k_stretch": s, "k_bend": s, "monomer_length": s, "full_length": s,
                  "forces": wp.array(dtype=v)},
)
