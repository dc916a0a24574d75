"""Vector operations of the minimizers (L-BFGS and Polak–Ribière conjugate gradient), fused so that
one iteration needs few launches and small host reads.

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


@wp.kernel
def lbfgs_history(x_new: wp.array(dtype=Any), x_old: wp.array(dtype=Any), f_new: wp.array(dtype=Any),
                  f_old: wp.array(dtype=Any), slot: wp.int32, memory: wp.int32, s: wp.array2d(dtype=Any),
                  y: wp.array2d(dtype=Any), dots: wp.array(dtype=wp.float64), bins: wp.int32):
    """Store the accepted step's pair in ``slot``: s = x_new − x_old (nm), y = g_new − g_old = f_old − f_new
    (pN), and reduce, for every slot j < ``memory``, five products into blocks of ``bins`` entries at
    5j·bins + {0..4}·bins: s_j·f_new, y_j·f_new, s·y_j, y·y_j, s_j·y (float64)."""
    i = wp.tid()
    si = x_new[i] - x_old[i]
    yi = f_old[i] - f_new[i]
    s[slot, i] = si
    y[slot, i] = yi
    sd = wp.vec3d(si)
    yd = wp.vec3d(yi)
    fd = wp.vec3d(f_new[i])
    b = i % bins
    for j in range(memory):
        sj = wp.vec3d(s[j, i])
        yj = wp.vec3d(y[j, i])
        base = 5 * j * bins + b
        wp.atomic_add(dots, base, wp.dot(sj, fd))
        wp.atomic_add(dots, base + bins, wp.dot(yj, fd))
        wp.atomic_add(dots, base + 2 * bins, wp.dot(sd, yj))
        wp.atomic_add(dots, base + 3 * bins, wp.dot(yd, yj))
        wp.atomic_add(dots, base + 4 * bins, wp.dot(sj, yd))


@wp.kernel
def lbfgs_direction(forces: wp.array(dtype=Any), s: wp.array2d(dtype=Any), y: wp.array2d(dtype=Any),
                    coefficients: wp.array(dtype=wp.float64), memory: wp.int32, direction: wp.array(dtype=Any),
                    stats: wp.array(dtype=wp.float64), offset: wp.int32):
    """p = c_f f + Σ_j (a_j s_j + b_j y_j) with coefficients = [c_f, a_0, b_0, a_1, b_1, ...] from the
    two-loop recursion (done on the host from the history's inner products); max |p| into the BINS
    entries from ``offset``."""
    i = wp.tid()
    f = forces[i]
    p = type(f[0])(coefficients[0]) * f
    for j in range(memory):
        p += type(f[0])(coefficients[1 + 2 * j]) * s[j, i] + type(f[0])(coefficients[2 + 2 * j]) * y[j, i]
    direction[i] = p
    wp.atomic_max(stats, offset + bin_of(i), wp.length(wp.vec3d(p)))


overload_precisions(
    lbfgs_history,
    lambda s, v: {"x_new": wp.array(dtype=v), "x_old": wp.array(dtype=v), "f_new": wp.array(dtype=v),
                  "f_old": wp.array(dtype=v), "s": wp.array2d(dtype=v), "y": wp.array2d(dtype=v)},
)
overload_precisions(
    lbfgs_direction,
    lambda s, v: {"forces": wp.array(dtype=v), "s": wp.array2d(dtype=v), "y": wp.array2d(dtype=v),
                  "direction": wp.array(dtype=v)},
)
overload_precisions(
    finish_forces,
    lambda s, v: {"forces": wp.array(dtype=v), "free": wp.array(dtype=s), "forces_old": wp.array(dtype=v),
                  "direction": wp.array(dtype=v)},
)
overload_precisions(update_direction, lambda s, v: {"forces": wp.array(dtype=v), "beta": s,
                                                    "direction": wp.array(dtype=v)})
overload_precisions(trial_positions, lambda s, v: {"x": wp.array(dtype=v), "direction": wp.array(dtype=v),
                                                   "x_trial": wp.array(dtype=v)})
