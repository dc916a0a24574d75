"""Candidate cylinder pairs from a ``wp.HashGrid`` on cylinder midpoints (volume exclusion).

Pairs (i < j) of one replica whose midpoints lie within ``radius`` (cutoff + skin, nm) and whose
closest approach is below ``reach`` (range + skin, nm) are appended to a pair list with an atomic
counter; cylinders of one filament within ``skip`` positions of each other are left out (neighbours
along a chain are handled by stretching and bending). The counter may exceed the capacity: the
caller then grows the list and rebuilds, so no pair is ever dropped silently. The list is then sorted
into (i, j) order, so that its order, and with it the order in which forces and energies are summed
on the CPU, depends neither on the threads' timing nor on the other replicas of a batch.

Within a minimization the list is pruned into an active list (:func:`prune_pairs`): the pairs within the
cutoff and range plus a small margin at the last prune, refilled inside the captured graph once a bead
may have moved half that margin less a step (:func:`prune_due`). Its order is the list's on the CPU; on a
GPU it follows the threads' atomics, as the force sums already do.
"""

from typing import Any

import warp as wp

from .precision import overload_precisions
from .volume_exclusion import closest_approach2, in_reach, pair_positions

wp.set_module_options({"enable_backward": False})


@wp.kernel
def cylinder_midpoints(
    x: wp.array(dtype=Any),
    cyl_bead0: wp.array(dtype=wp.int32),
    cyl_bead1: wp.array(dtype=wp.int32),
    replica: wp.array(dtype=wp.int32),
    pitch: wp.vec3d,
    lattice: wp.vec3i,
    cyl_filament: wp.array(dtype=wp.int32),
    cyl_position: wp.array(dtype=wp.int32),
    midpoints: wp.array(dtype=wp.vec3f),
    grid_points: wp.array(dtype=wp.vec3f),
    rows: wp.array2d(dtype=wp.int32),
):
    """midpoints[c] = ½ (x[bead0] + x[bead1]) in float32 (the hash grid's type), nm, and the point the
    grid sorts: shifted to replica r's place in a lattice of lattice[0] × lattice[1] × ... replicas
    ``pitch`` nm apart, so that the replicas of a batch sit side by side for the grid. rows[c] records
    what the list depends on besides positions (:func:`row_changed`)."""
    c = wp.tid()
    b0 = cyl_bead0[c]
    rows[c, 0] = b0
    rows[c, 1] = cyl_bead1[c]
    rows[c, 2] = cyl_filament[c]
    rows[c, 3] = cyl_position[c]
    rows[c, 4] = replica[b0]
    mid = wp.vec3d(x[b0]) * wp.float64(0.5) + wp.vec3d(x[cyl_bead1[c]]) * wp.float64(0.5)
    midpoints[c] = wp.vec3f(mid)
    r = replica[b0]
    site = wp.vec3d(wp.float64(r % lattice[0]), wp.float64((r / lattice[0]) % lattice[1]),
                    wp.float64(r / (lattice[0] * lattice[1])))
    grid_points[c] = wp.vec3f(mid + wp.cw_mul(site, pitch))


@wp.kernel
def candidate_pairs(
    grid: wp.uint64,
    grid_points: wp.array(dtype=wp.vec3f),
    midpoints: wp.array(dtype=wp.vec3f),
    x: wp.array(dtype=Any),
    cyl_bead0: wp.array(dtype=wp.int32),
    cyl_bead1: wp.array(dtype=wp.int32),
    replica: wp.array(dtype=wp.int32),
    cyl_filament: wp.array(dtype=wp.int32),
    cyl_position: wp.array(dtype=wp.int32),
    radius: wp.float32,
    reach: wp.float64,
    skip: wp.int32,
    capacity: wp.int32,
    pairs: wp.array2d(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
):
    """One thread per cylinder; writes pairs[k] = (i, j) of one replica for k < capacity and counts them
    all. The distance test uses the unshifted midpoints, so a replica's pairs are those of its own run.
    The closest approach of the two segments (float64, bead positions ``x``) is tested only where
    ``reach`` < ``radius``: it never exceeds the midpoints' distance."""
    i = wp.tid()
    p = midpoints[i]
    r = replica[cyl_bead0[i]]
    xi = wp.vec3d(x[cyl_bead0[i]])
    ui = wp.vec3d(x[cyl_bead1[i]]) - xi
    test_reach = reach < wp.float64(radius)
    query = wp.hash_grid_query(grid, grid_points[i], radius)
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j <= i:
            continue
        if replica[cyl_bead0[j]] != r:
            continue
        if cyl_filament[j] == cyl_filament[i] and wp.abs(cyl_position[j] - cyl_position[i]) <= skip:
            continue
        if wp.length_sq(midpoints[j] - p) >= radius * radius:
            continue
        if test_reach:
            xj = wp.vec3d(x[cyl_bead0[j]])
            if closest_approach2(ui, wp.vec3d(x[cyl_bead1[j]]) - xj, xi - xj) >= reach * reach:
                continue
        k = wp.atomic_add(count, 0, 1)
        if k < capacity:
            pairs[k, 0] = i
            pairs[k, 1] = j


@wp.kernel
def pair_keys(pairs: wp.array2d(dtype=wp.int32), cylinders: wp.int64, keys: wp.array(dtype=wp.int64),
              order: wp.array(dtype=wp.int32)):
    """keys[k] = i · cylinders + j and order[k] = k for pair k = (i, j): sorting by key puts the list in
    (i, j) order, whatever order the threads appended it in."""
    k = wp.tid()
    keys[k] = wp.int64(pairs[k, 0]) * cylinders + wp.int64(pairs[k, 1])
    order[k] = k


@wp.kernel
def gather_pairs(pairs: wp.array2d(dtype=wp.int32), order: wp.array(dtype=wp.int32), out: wp.array2d(dtype=wp.int32)):
    """out[k] = pairs[order[k]]."""
    k = wp.tid()
    src = order[k]
    out[k, 0] = pairs[src, 0]
    out[k, 1] = pairs[src, 1]


UNLISTED = 1.0e300
"""What :func:`moves_since_build` reports for a list whose cylinders changed: a move past any skin."""


@wp.func
def row_changed(rows: wp.array2d(dtype=wp.int32), c: int, b0: int, b1: int, filament: int, position: int,
                replica: int) -> bool:
    """Whether cylinder c's beads, filament, position along it or replica differ from those recorded
    at the list's build (the pairs it holds and the same-filament skip depend on them)."""
    return (rows[c, 0] != b0 or rows[c, 1] != b1 or rows[c, 2] != filament or rows[c, 3] != position
            or rows[c, 4] != replica)


@wp.kernel
def moves_since_build(
    x: wp.array(dtype=Any),
    reference: wp.array(dtype=Any),
    cyl_bead0: wp.array(dtype=wp.int32),
    cyl_bead1: wp.array(dtype=wp.int32),
    cyl_filament: wp.array(dtype=wp.int32),
    cyl_position: wp.array(dtype=wp.int32),
    replica: wp.array(dtype=wp.int32),
    rows: wp.array2d(dtype=wp.int32),
    moved: wp.array(dtype=wp.float64),
):
    """One thread per cylinder (as many as at the build): moved[0] = max(moved[0], |x_b − reference_b|)
    over both beads b of every cylinder (nm), ``reference`` being the positions at the build; UNLISTED
    if some cylinder's row changed since (:func:`row_changed`), so that the list is rebuilt."""
    c = wp.tid()
    b0 = cyl_bead0[c]
    b1 = cyl_bead1[c]
    if row_changed(rows, c, b0, b1, cyl_filament[c], cyl_position[c], replica[b0]):
        wp.atomic_max(moved, 0, wp.float64(UNLISTED))
        return
    move = wp.max(wp.length(wp.vec3d(x[b0]) - wp.vec3d(reference[b0])),
                  wp.length(wp.vec3d(x[b1]) - wp.vec3d(reference[b1])))
    wp.atomic_max(moved, 0, move)


@wp.func
def prune_due(moved: wp.array(dtype=wp.float64), limit: wp.float64, due: wp.array(dtype=wp.int32),
              active_count: wp.array(dtype=wp.int32)):
    """due[0] = 1 where a bead may have moved more than ``limit`` nm since the active list was pruned
    (``moved``, kernels/minimizer.py accept_trial); the list is then emptied and the moves counted
    afresh, for :func:`prune_pairs` and :func:`set_reference` to refill it. Called by one thread
    (kernels/minimizer.py lbfgs_next, before each trial)."""
    due[0] = int(0)
    if moved[0] > limit:
        due[0] = int(1)
        active_count[0] = int(0)
        moved[0] = wp.float64(0.0)


@wp.kernel
def prune_pairs(
    x: wp.array(dtype=Any),
    cyl_bead0: wp.array(dtype=wp.int32),
    cyl_bead1: wp.array(dtype=wp.int32),
    pairs: wp.array2d(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    cutoff: wp.float64,
    reach: wp.float64,
    active: wp.array2d(dtype=wp.int32),
    active_count: wp.array(dtype=wp.int32),
):
    """One thread per row of the candidate list (launched over its capacity): the pairs whose midpoints are
    within ``cutoff`` and whose closest approach is below ``reach`` (nm: the energy's, plus the prune
    margin) are appended to ``active``. One CPU thread appends them in the list's order."""
    t = wp.tid()
    if t >= count[0]:
        return
    ci = pairs[t, 0]
    cj = pairs[t, 1]
    x1, x2, y1, y2 = pair_positions(x, cyl_bead0, cyl_bead1, ci, cj)
    if not in_reach(x1, x2, y1, y2, cutoff, reach):
        return
    slot = wp.atomic_add(active_count, 0, 1)
    active[slot, 0] = ci
    active[slot, 1] = cj


@wp.kernel
def set_reference(count: wp.array(dtype=wp.int32), x: wp.array(dtype=Any), reference: wp.array(dtype=Any)):
    """reference_i = x_i for the beads (launched over the capacity): the positions the active list was
    pruned at."""
    i = wp.tid()
    if i >= count[0]:
        return
    reference[i] = x[i]


overload_precisions(cylinder_midpoints, lambda s, v: {"x": wp.array(dtype=v)})
overload_precisions(prune_pairs, lambda s, v: {"x": wp.array(dtype=v)})
overload_precisions(set_reference, lambda s, v: {"x": wp.array(dtype=v), "reference": wp.array(dtype=v)})
overload_precisions(moves_since_build, lambda s, v: {"x": wp.array(dtype=v), "reference": wp.array(dtype=v)})
overload_precisions(candidate_pairs, lambda s, v: {"x": wp.array(dtype=v)})
