"""Candidate cylinder pairs from a ``wp.HashGrid`` on cylinder midpoints (volume exclusion).

Pairs (i < j) whose midpoints lie within ``radius`` (cutoff + skin, nm) are appended to a pair list with
an atomic counter; cylinders of one filament within ``skip`` positions of each other are left out
(neighbours along a chain are handled by stretching and bending). The counter may exceed the capacity:
the caller then grows the list and rebuilds, so no pair is ever dropped silently.
"""

from typing import Any

import warp as wp

from .precision import overload_precisions

wp.set_module_options({"enable_backward": False})


@wp.kernel
def cylinder_midpoints(
    x: wp.array(dtype=Any),
    cyl_bead0: wp.array(dtype=wp.int32),
    cyl_bead1: wp.array(dtype=wp.int32),
    midpoints: wp.array(dtype=wp.vec3f),
):
    """midpoints[c] = ½ (x[bead0] + x[bead1]) in float32 (the hash grid's type), nm."""
    c = wp.tid()
    midpoints[c] = wp.vec3f(wp.vec3d(x[cyl_bead0[c]]) * wp.float64(0.5) + wp.vec3d(x[cyl_bead1[c]]) * wp.float64(0.5))


@wp.kernel
def candidate_pairs(
    grid: wp.uint64,
    midpoints: wp.array(dtype=wp.vec3f),
    cyl_filament: wp.array(dtype=wp.int32),
    cyl_position: wp.array(dtype=wp.int32),
    radius: wp.float32,
    skip: wp.int32,
    capacity: wp.int32,
    pairs: wp.array2d(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
):
    """One thread per cylinder; writes pairs[k] = (i, j) for k < capacity and counts them all."""
    i = wp.tid()
    p = midpoints[i]
    query = wp.hash_grid_query(grid, p, radius)
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j <= i:
            continue
        if cyl_filament[j] == cyl_filament[i] and wp.abs(cyl_position[j] - cyl_position[i]) <= skip:
            continue
        if wp.length_sq(midpoints[j] - p) >= radius * radius:
            continue
        k = wp.atomic_add(count, 0, 1)
        if k < capacity:
            pairs[k, 0] = i
            pairs[k, 1] = j


overload_precisions(cylinder_midpoints, lambda s, v: {"x": wp.array(dtype=v)})
