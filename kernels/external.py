"""Constant external forces on beads (users' mechanical experiments).

A constant force F on a bead at x is the potential U = −F·(x − x_ref), x_ref the bead's position when
the force was applied, so U is the (negative) work done by the force; the minimizer needs U to judge
its line search.
"""

from typing import Any

import warp as wp

from .precision import overload_precisions
from .reduction import replica_bin

wp.set_module_options({"enable_backward": False})


@wp.kernel
def external_forces(
    count: wp.array(dtype=wp.int32),
    x: wp.array(dtype=Any),
    bead: wp.array(dtype=wp.int32),
    force: wp.array(dtype=Any),
    reference: wp.array(dtype=Any),
    with_forces: wp.int32,
    forces: wp.array(dtype=Any),
    energy: wp.array(dtype=wp.float64),
    replica: wp.array(dtype=wp.int32),
    first: wp.array(dtype=wp.int32),
    stride: wp.int32,
    slot: wp.int32,
):
    """One thread per loaded bead; bead, force, reference: (loads,) index, pN and nm."""
    i = wp.tid()
    if i >= count[0]:  # launched over the capacity: rows past the count are idle
        return
    b = bead[i]
    f = force[i]
    wp.atomic_add(energy, replica_bin(replica, b, first, stride, slot, i), -wp.float64(wp.dot(f, x[b] - reference[i])))
    if with_forces != 0:
        wp.atomic_add(forces, b, f)


overload_precisions(
    external_forces,
    lambda s, v: {"x": wp.array(dtype=v), "force": wp.array(dtype=v), "reference": wp.array(dtype=v),
                  "forces": wp.array(dtype=v)},
)
