"""Vector operations of the minimizers (L-BFGS and Polak–Ribière conjugate gradient), fused so that
one iteration needs few launches and small host reads, for one network or a batch of replicas.

Every bead carries the index of its replica (``replica``, all 0 for one network), and every per-replica
quantity lives in that replica's row: the scalars of the line search (step cap and factor, β, the
L-BFGS coefficients) in small (replicas, k) arrays the host writes, and the reductions in float64
buffers of ``stride`` entries per replica, each quantity spread over BINS entries (kernels/reduction.py).
``fold_blocks`` folds the bins into a (replicas, k) summary, the one array the host reads per trial.
"""

from typing import Any

import warp as wp

from .precision import overload_precisions
from .reduction import BINS, replica_bin

wp.set_module_options({"enable_backward": False})


@wp.kernel
def fold_blocks(bins_buffer: wp.array(dtype=wp.float64), bins: wp.int32, stride: wp.int32, max_block: wp.int32,
                first_out: wp.int32, out_stride: wp.int32, out: wp.array(dtype=wp.float64)):
    """Thread (r, b): out[r·out_stride + first_out + b] = the sum (the max for b = ``max_block``) of the
    ``bins`` entries of block b of replica r, which start at r·stride + b·bins."""
    r, b = wp.tid()
    start = r * stride + b * bins
    v = bins_buffer[start]
    for k in range(1, bins):
        if b == max_block:
            v = wp.max(v, bins_buffer[start + k])
        else:
            v = v + bins_buffer[start + k]
    out[r * out_stride + first_out + b] = v


@wp.kernel
def finish_forces(
    forces: wp.array(dtype=Any),
    free: wp.array(dtype=Any),
    forces_old: wp.array(dtype=Any),
    direction: wp.array(dtype=Any),
    replica: wp.array(dtype=wp.int32),
    first: wp.array(dtype=wp.int32),
    stride: wp.int32,
    offset: wp.int32,
    stats: wp.array(dtype=wp.float64),
):
    """Zero the forces on pinned beads (free = 0) and reduce, over each replica's beads, into four blocks
    of BINS entries from ``offset``: max |f|, Σ f·f, Σ f·f_old, Σ f·p (pN, pN²)."""
    i = wp.tid()
    f = forces[i] * free[i]
    forces[i] = f
    fd = wp.vec3d(f)  # products in float64: wall forces near 1e19 pN would overflow float32 squares
    ff = wp.dot(fd, fd)
    b = replica_bin(replica, i, first, stride, offset, i)
    wp.atomic_max(stats, b, wp.sqrt(ff))
    wp.atomic_add(stats, b + BINS, ff)
    wp.atomic_add(stats, b + 2 * BINS, wp.dot(fd, wp.vec3d(forces_old[i])))
    wp.atomic_add(stats, b + 3 * BINS, wp.dot(fd, wp.vec3d(direction[i])))


@wp.kernel
def update_direction(forces: wp.array(dtype=Any), beta: wp.array(dtype=wp.float64), replica: wp.array(dtype=wp.int32),
                     first: wp.array(dtype=wp.int32), direction: wp.array(dtype=Any), pstats: wp.array(dtype=wp.float64)):
    """p ← f + β_r p (β per replica); max |p| (pN) into the replica's BINS entries of ``pstats``."""
    i = wp.tid()
    f = forces[i]
    p = f + type(f[0])(beta[replica[i]]) * direction[i]
    direction[i] = p
    wp.atomic_max(pstats, replica_bin(replica, i, first, BINS, 0, i), wp.length(wp.vec3d(p)))


@wp.kernel
def trial_positions(x: wp.array(dtype=Any), direction: wp.array(dtype=Any), replica: wp.array(dtype=wp.int32),
                    step: wp.array2d(dtype=wp.float64), max_displacement: wp.float64, summary: wp.array(dtype=wp.float64),
                    width: wp.int32, max_p: wp.int32, lam_out: wp.int32, x_trial: wp.array(dtype=Any)):
    """x_trial = x + λ_r p with λ_r = factor_r · min(cap_r, max_displacement / max|p|_r) (nm/pN), where
    step[r] = (cap_r, factor_r) and max |p|_r is entry ``max_p`` of the replica's row (``width`` entries)
    of ``summary``; λ_r is recorded in its entry ``lam_out`` (every bead of the replica writes the same
    value)."""
    i = wp.tid()
    r = replica[i]
    row = r * width
    lam = step[r, 1] * wp.min(step[r, 0], max_displacement / wp.max(summary[row + max_p], wp.float64(1.0e-300)))
    summary[row + lam_out] = lam
    xi = x[i]
    x_trial[i] = xi + type(xi[0])(lam) * direction[i]


@wp.kernel
def take_where(take: wp.array(dtype=wp.int32), replica: wp.array(dtype=wp.int32), x_src: wp.array(dtype=Any),
               f_src: wp.array(dtype=Any), x_dst: wp.array(dtype=Any), f_dst: wp.array(dtype=Any)):
    """x_dst, f_dst ← x_src, f_src on the beads of the replicas with take[r] = 1 (accepting a trial)."""
    i = wp.tid()
    if take[replica[i]] != 0:
        x_dst[i] = x_src[i]
        f_dst[i] = f_src[i]


@wp.kernel
def lbfgs_history(x_new: wp.array(dtype=Any), x_old: wp.array(dtype=Any), f_new: wp.array(dtype=Any),
                  f_old: wp.array(dtype=Any), replica: wp.array(dtype=wp.int32), first: wp.array(dtype=wp.int32),
                  slot: wp.array(dtype=wp.int32),
                  memory: wp.int32, bins: wp.int32, s: wp.array2d(dtype=Any), y: wp.array2d(dtype=Any),
                  dots: wp.array(dtype=wp.float64)):
    """For the replicas r with slot[r] ≥ 0, store the accepted step's pair in that slot: s = x_new − x_old
    (nm), y = g_new − g_old = f_old − f_new (pN), and reduce, for every slot j < ``memory``, five products
    into blocks of ``bins`` entries at (5·memory·r + 5j + {0..4})·bins: s_j·f_new, y_j·f_new, s·y_j,
    y·y_j, s_j·y (float64)."""
    i = wp.tid()
    r = replica[i]
    k = slot[r]
    if k < 0:
        return
    si = x_new[i] - x_old[i]
    yi = f_old[i] - f_new[i]
    s[k, i] = si
    y[k, i] = yi
    sd = wp.vec3d(si)
    yd = wp.vec3d(yi)
    fd = wp.vec3d(f_new[i])
    b = (i - first[r]) % bins  # the bead's row within its replica
    for j in range(memory):
        sj = wp.vec3d(s[j, i])
        yj = wp.vec3d(y[j, i])
        base = (5 * memory * r + 5 * j) * bins + b
        wp.atomic_add(dots, base, wp.dot(sj, fd))
        wp.atomic_add(dots, base + bins, wp.dot(yj, fd))
        wp.atomic_add(dots, base + 2 * bins, wp.dot(sd, yj))
        wp.atomic_add(dots, base + 3 * bins, wp.dot(yd, yj))
        wp.atomic_add(dots, base + 4 * bins, wp.dot(sj, yd))


@wp.kernel
def lbfgs_direction(forces: wp.array(dtype=Any), s: wp.array2d(dtype=Any), y: wp.array2d(dtype=Any),
                    replica: wp.array(dtype=wp.int32), first: wp.array(dtype=wp.int32),
                    coefficients: wp.array2d(dtype=wp.float64), memory: wp.int32,
                    direction: wp.array(dtype=Any), pstats: wp.array(dtype=wp.float64)):
    """p = c_f f + Σ_j (a_j s_j + b_j y_j) with coefficients[r] = [c_f, a_0, b_0, a_1, b_1, ...] of the
    bead's replica, from the two-loop recursion (done on the host from the history's inner products);
    max |p| into the replica's BINS entries of ``pstats``."""
    i = wp.tid()
    r = replica[i]
    f = forces[i]
    p = type(f[0])(coefficients[r, 0]) * f
    for j in range(memory):
        p += type(f[0])(coefficients[r, 1 + 2 * j]) * s[j, i] + type(f[0])(coefficients[r, 2 + 2 * j]) * y[j, i]
    direction[i] = p
    wp.atomic_max(pstats, replica_bin(replica, i, first, BINS, 0, i), wp.length(wp.vec3d(p)))


@wp.kernel
def offset_indices(values: wp.array(dtype=wp.int32), offset: wp.int32):
    """values[i] += offset where values[i] ≥ 0 (−1, "none", stays): a replica's row indices renumbered
    when its rows are gathered into a batch's state (warpmedyan/batch.py)."""
    i = wp.tid()
    v = values[i]
    if v >= 0:
        values[i] = v + offset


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
overload_precisions(update_direction, lambda s, v: {"forces": wp.array(dtype=v), "direction": wp.array(dtype=v)})
overload_precisions(trial_positions, lambda s, v: {"x": wp.array(dtype=v), "direction": wp.array(dtype=v),
                                                   "x_trial": wp.array(dtype=v)})
overload_precisions(take_where, lambda s, v: {"x_src": wp.array(dtype=v), "f_src": wp.array(dtype=v),
                                              "x_dst": wp.array(dtype=v), "f_dst": wp.array(dtype=v)})
