"""Vector operations of the Polak–Ribière conjugate-gradient minimizer, fused so that one iteration
needs few launches and one small host read.

All reductions go into one float64 ``stats`` buffer whose layout the caller owns (offsets passed in),
each quantity spread over BINS entries (kernels/reduction.py): the host copies that buffer once per
line-search trial and folds the bins.
"""

from typing import Any

import warp as wp

from .precision import overload_precisions
from .reduction import BINS, bin_of

wp.set_module_options({"enable_backward": False})


@wp.kernel
def finish_forces(
    forces: wp.array(dtype=Any),
    free: wp.array(dtype=Any),
    forces_old: wp.array(dtype=Any),
    direction: wp.array(dtype=Any),
    stats: wp.array(dtype=wp.float64),
    offset: wp.int32,
):
    """Zero the forces on pinned beads (free = 0) and reduce, over beads, into four blocks of BINS
    entries from ``offset``: max |f|, Σ f·f, Σ f·f_old, Σ f·p (pN, pN²)."""
    i = wp.tid()
    f = forces[i] * free[i]
    forces[i] = f
    fd = wp.vec3d(f)  # products in float64: wall forces near 1e19 pN would overflow float32 squares
    ff = wp.dot(fd, fd)
    b = offset + bin_of(i)
    wp.atomic_max(stats, b, wp.sqrt(ff))
    wp.atomic_add(stats, b + BINS, ff)
    wp.atomic_add(stats, b + 2 * BINS, wp.dot(fd, wp.vec3d(forces_old[i])))
    wp.atomic_add(stats, b + 3 * BINS, wp.dot(fd, wp.vec3d(direction[i])))


@wp.kernel
def update_direction(forces: wp.array(dtype=Any), beta: Any, direction: wp.array(dtype=Any),
                     stats: wp.array(dtype=wp.float64), offset: wp.int32):
    """p ← f + β p; max |p| (pN) into the BINS entries from ``offset``."""
    i = wp.tid()
    p = forces[i] + beta * direction[i]
    direction[i] = p
    wp.atomic_max(stats, offset + bin_of(i), wp.length(wp.vec3d(p)))


@wp.kernel
def fold_max(stats: wp.array(dtype=wp.float64), offset: wp.int32, out: wp.int32):
    """stats[out] = max of the BINS entries from ``offset`` (one thread)."""
    m = stats[offset]
    for k in range(1, BINS):
        m = wp.max(m, stats[offset + k])
    stats[out] = m


@wp.kernel
def trial_positions(x: wp.array(dtype=Any), direction: wp.array(dtype=Any), step_cap: wp.float64,
                    max_displacement: wp.float64, factor: wp.float64, x_trial: wp.array(dtype=Any),
                    stats: wp.array(dtype=wp.float64)):
    """x_trial = x + λ p with λ = factor · min(step_cap, max_displacement / max|p|) (nm/pN), where
    max |p| is stats[0]; thread 0 records λ in stats[1]."""
    i = wp.tid()
    lam = factor * wp.min(step_cap, max_displacement / wp.max(stats[0], wp.float64(1.0e-300)))
    if i == 0:
        stats[1] = lam
    xi = x[i]
    x_trial[i] = xi + type(xi[0])(lam) * direction[i]


overload_precisions(
    finish_forces,
    lambda s, v: {"forces": wp.array(dtype=v), "free": wp.array(dtype=s), "forces_old": wp.array(dtype=v),
                  "direction": wp.array(dtype=v)},
)
overload_precisions(update_direction, lambda s, v: {"forces": wp.array(dtype=v), "beta": s,
                                                    "direction": wp.array(dtype=v)})
overload_precisions(trial_positions, lambda s, v: {"x": wp.array(dtype=v), "direction": wp.array(dtype=v),
                                                   "x_trial": wp.array(dtype=v)})
