"""Vector operations of the minimizers (L-BFGS and Polak–Ribière conjugate gradient), fused so that
one iteration needs few launches, for one network or a batch of replicas.

Every bead carries the index of its replica (``replica``, all 0 for one network), and every per-replica
quantity lives in that replica's row. The reductions go into float64 buffers of ``stride`` entries per
replica, each quantity spread over BINS entries (kernels/reduction.py), and ``fold_blocks`` folds the
bins into a (replicas, k) summary, one block of threads per quantity and replica. Conjugate gradients
read that summary on the host once per trial and write the line search's scalars (step cap and factor,
β) into small (replicas, k) arrays. L-BFGS keeps its whole state on the device (``LbfgsReplicas``) and
decides with one thread per replica (``lbfgs_next``: one block of threads for all).

The kernels over beads take ``count`` first, a one-element device array holding the live rows
(``ForceField.count``), and are launched over the capacity, as are the force kernels over their entities
and those of kernels/preconditioner.py: a captured graph then stays valid while the counts change.
"""

from typing import Any

import warp as wp

from .neighbors import prune_due
from .precision import overload_precisions
from .reduction import BINS, HISTORY_BINS, replica_bin

wp.set_module_options({"enable_backward": False})


@wp.func
def fold_tile(t: Any, b: wp.int32, max_block: wp.int32):
    """The sum of tile ``t``'s entries, or their max where b = ``max_block``, read by every thread of the
    block: a cooperative reduction (wp.tile_sum: a fixed tree on a GPU, in order on the CPU's one thread).
    b is the block's, so all of its threads take the same branch."""
    if b == max_block:
        return wp.tile_max(t)[0]
    return wp.tile_sum(t)[0]


@wp.kernel
def fold_blocks(bins_buffer: wp.array(dtype=wp.float64), stride: wp.int32, max_block: wp.int32,
                first_out: wp.int32, out_stride: wp.int32, out: wp.array(dtype=wp.float64)):
    """Block (r, b), launched over (replicas, blocks, ``block_lanes``): out[r·out_stride + first_out + b] = the
    sum (the max for b = ``max_block``) of the BINS entries of block b of replica r, which start at
    r·stride + b·BINS. The block's threads load and reduce the entries together: a thread folding them
    one after another waited for each load in turn (23 µs per launch on an H200)."""
    r, b, lane = wp.tid()
    v = fold_tile(wp.tile_load(bins_buffer, shape=BINS, offset=r * stride + b * BINS), b, max_block)
    if lane == 0:
        out[r * out_stride + first_out + b] = v


@wp.kernel
def fold_history_blocks(bins_buffer: wp.array(dtype=wp.float64), stride: wp.int32, max_block: wp.int32,
                        first_out: wp.int32, out_stride: wp.int32, out: wp.array(dtype=wp.float64)):
    """``fold_blocks`` for blocks of HISTORY_BINS entries (the L-BFGS and preconditioner inner products)."""
    r, b, lane = wp.tid()
    v = fold_tile(wp.tile_load(bins_buffer, shape=HISTORY_BINS, offset=r * stride + b * HISTORY_BINS), b, max_block)
    if lane == 0:
        out[r * out_stride + first_out + b] = v


@wp.kernel
def finish_forces(
    count: wp.array(dtype=wp.int32),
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
    if i >= count[0]:  # launched over the capacity: rows past the count are idle
        return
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
def update_direction(count: wp.array(dtype=wp.int32), forces: wp.array(dtype=Any), beta: wp.array(dtype=wp.float64),
                     replica: wp.array(dtype=wp.int32), first: wp.array(dtype=wp.int32),
                     direction: wp.array(dtype=Any), pstats: wp.array(dtype=wp.float64)):
    """p ← f + β_r p (β per replica); max |p| (pN) into the replica's BINS entries of ``pstats``."""
    i = wp.tid()
    if i >= count[0]:  # launched over the capacity: rows past the count are idle
        return
    f = forces[i]
    p = f + type(f[0])(beta[replica[i]]) * direction[i]
    direction[i] = p
    wp.atomic_max(pstats, replica_bin(replica, i, first, BINS, 0, i), wp.length(wp.vec3d(p)))


@wp.kernel
def trial_positions(count: wp.array(dtype=wp.int32), x: wp.array(dtype=Any), direction: wp.array(dtype=Any),
                    replica: wp.array(dtype=wp.int32), step: wp.array2d(dtype=wp.float64),
                    max_displacement: wp.float64, summary: wp.array(dtype=wp.float64), width: wp.int32,
                    max_p: wp.int32, lam_out: wp.int32, x_trial: wp.array(dtype=Any)):
    """x_trial = x + λ_r p with λ_r = factor_r · min(cap_r, max_displacement / max|p|_r) (nm/pN), where
    step[r] = (cap_r, factor_r) and max |p|_r is entry ``max_p`` of the replica's row (``width`` entries)
    of ``summary``; λ_r is recorded in its entry ``lam_out`` (every bead of the replica writes the same
    value)."""
    i = wp.tid()
    if i >= count[0]:  # launched over the capacity: rows past the count are idle
        return
    r = replica[i]
    row = r * width
    lam = step[r, 1] * wp.min(step[r, 0], max_displacement / wp.max(summary[row + max_p], wp.float64(1.0e-300)))
    summary[row + lam_out] = lam
    xi = x[i]
    x_trial[i] = xi + type(xi[0])(lam) * direction[i]


@wp.kernel
def take_where(count: wp.array(dtype=wp.int32), take: wp.array(dtype=wp.int32), replica: wp.array(dtype=wp.int32),
               x_src: wp.array(dtype=Any), f_src: wp.array(dtype=Any), x_dst: wp.array(dtype=Any),
               f_dst: wp.array(dtype=Any)):
    """x_dst, f_dst ← x_src, f_src on the beads of the replicas with take[r] = 1 (accepting a trial)."""
    i = wp.tid()
    if i >= count[0]:  # launched over the capacity: rows past the count are idle
        return
    if take[replica[i]] != 0:
        x_dst[i] = x_src[i]
        f_dst[i] = f_src[i]


@wp.kernel
def lbfgs_history(count: wp.array(dtype=wp.int32), x_new: wp.array(dtype=Any), x_old: wp.array(dtype=Any),
                  f_new: wp.array(dtype=Any), f_old: wp.array(dtype=Any), replica: wp.array(dtype=wp.int32),
                  first: wp.array(dtype=wp.int32), slot: wp.array(dtype=wp.int32),
                  s: wp.array2d(dtype=Any), y: wp.array2d(dtype=Any), dots: wp.array(dtype=wp.float64)):
    """For the replicas r with slot[r] ≥ 0, store the accepted step's pair in that slot: s = x_new − x_old
    (nm), y = g_new − g_old = f_old − f_new (pN), and reduce, for every slot j of the m = s.shape[0], five
    products into blocks of HISTORY_BINS entries at (5·m·r + 5j + {0..4})·HISTORY_BINS: s_j·f_new, y_j·f_new,
    s·y_j, y·y_j, s_j·y (float64), for ``fold_history_blocks``."""
    i = wp.tid()
    if i >= count[0]:  # launched over the capacity: rows past the count are idle
        return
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
    b = (i - first[r]) % HISTORY_BINS  # the bead's row within its replica
    memory = s.shape[0]
    for j in range(memory):
        sj = wp.vec3d(s[j, i])
        yj = wp.vec3d(y[j, i])
        base = (5 * memory * r + 5 * j) * HISTORY_BINS + b
        wp.atomic_add(dots, base, wp.dot(sj, fd))
        wp.atomic_add(dots, base + HISTORY_BINS, wp.dot(yj, fd))
        wp.atomic_add(dots, base + 2 * HISTORY_BINS, wp.dot(sd, yj))
        wp.atomic_add(dots, base + 3 * HISTORY_BINS, wp.dot(yd, yj))
        wp.atomic_add(dots, base + 4 * HISTORY_BINS, wp.dot(sj, yd))


@wp.kernel
def lbfgs_direction(count: wp.array(dtype=wp.int32), forces: wp.array(dtype=Any), base: wp.array(dtype=Any),
                    s: wp.array2d(dtype=Any), y: wp.array2d(dtype=Any), replica: wp.array(dtype=wp.int32),
                    first: wp.array(dtype=wp.int32), coefficients: wp.array2d(dtype=wp.float64),
                    base_weight: wp.array(dtype=wp.float64), renew: wp.array(dtype=wp.int32),
                    direction: wp.array(dtype=Any), pstats: wp.array(dtype=wp.float64)):
    """On the beads of the replicas with renew[r] = 1: p = c_f f + w base + Σ_j (a_j s_j + b_j y_j) with
    coefficients[r] = [c_f, a_0, b_0, a_1, b_1, ...] and w = base_weight[r] (``lbfgs_two_loop``, or
    ``lbfgs_second_loop`` with base = P⁻¹q); max |p| into the replica's BINS entries of ``pstats``. The
    other replicas keep their direction."""
    i = wp.tid()
    if i >= count[0]:  # launched over the capacity: rows past the count are idle
        return
    r = replica[i]
    if renew[r] == 0:
        return
    f = forces[i]
    p = type(f[0])(coefficients[r, 0]) * f
    if base_weight[r] != 0.0:  # a NaN in an unused base must not reach p
        p += type(f[0])(base_weight[r]) * base[i]
    for j in range(s.shape[0]):
        p += type(f[0])(coefficients[r, 1 + 2 * j]) * s[j, i] + type(f[0])(coefficients[r, 2 + 2 * j]) * y[j, i]
    direction[i] = p
    wp.atomic_max(pstats, replica_bin(replica, i, first, BINS, 0, i), wp.length(wp.vec3d(p)))


@wp.kernel
def step_positions(count: wp.array(dtype=wp.int32), x: wp.array(dtype=Any), direction: wp.array(dtype=Any),
                   replica: wp.array(dtype=wp.int32), lam: wp.array(dtype=wp.float64), x_trial: wp.array(dtype=Any),
                   f_trial: wp.array(dtype=Any)):
    """x_trial = x + λ_r p (λ in nm/pN, 0 for a replica that has stopped), and f_trial = 0 on every row
    (launched over its rows) for the trial's forces to accumulate into."""
    i = wp.tid()
    f_trial[i] = type(f_trial[i])()
    if i >= count[0]:  # launched over the capacity: rows past the count are idle
        return
    xi = x[i]
    x_trial[i] = xi + type(xi[0])(lam[replica[i]]) * direction[i]


# --------------------------------------------------------------------------------------------------
# L-BFGS on the device (warpmedyan/minimizer.py DeviceLbfgs): each replica's search is a small state
# machine, advanced by one thread per replica once per trial, so that the minimization is one captured graph.

LBFGS_SEARCHING = wp.constant(0)
LBFGS_CONVERGED = wp.constant(1)
LBFGS_NO_DESCENT = wp.constant(2)
LBFGS_MAX_ITERATIONS = wp.constant(3)
LBFGS_NOT_FINITE = wp.constant(4)


@wp.struct
class LbfgsReplicas:
    """Per replica r: the search's state. ``order[r, :count[r]]`` are the slots of the stored (s, y)
    pairs, oldest first; ``sy[r, i, j]`` = s_i·y_j, ``yy[r, i, j]`` = y_i·y_j, ``s_f[r, j]`` = s_j·f and
    ``y_f[r, j]`` = y_j·f at the accepted point; energies in pN·nm, λ and caps in nm/pN, forces in pN."""

    status: wp.array(dtype=wp.int32)  # LBFGS_SEARCHING, ..._CONVERGED, ..._NO_DESCENT, ...
    iterations: wp.array(dtype=wp.int32)
    evaluations: wp.array(dtype=wp.int32)  # trials judged while searching
    count: wp.array(dtype=wp.int32)
    order: wp.array2d(dtype=wp.int32)
    accepted: wp.array(dtype=wp.int32)  # 1: this trial was accepted
    slot: wp.array(dtype=wp.int32)  # the slot of the accepted trial's pair, else −1
    renew: wp.array(dtype=wp.int32)  # 1: form a new direction after this trial
    refresh: wp.array(dtype=wp.int32)  # 1: rebuild the preconditioner before the next direction
    refresh_any: wp.array(dtype=wp.int32)  # (1,): 1 while some replica's refresh is set, the rebuild's condition
    plain: wp.array(dtype=wp.int32)  # 1: search along f itself (a preconditioned search along P⁻¹f failed)
    base_weight: wp.array(dtype=wp.float64)  # weight of the preconditioned vector P⁻¹q in the direction
    lam: wp.array(dtype=wp.float64)  # the step of the trial
    factor: wp.array(dtype=wp.float64)  # backtracking factor of the search
    cap: wp.array(dtype=wp.float64)  # the search's largest λ
    step_cap: wp.array(dtype=wp.float64)  # 2 × the last accepted λ, at most max_step
    energy: wp.array(dtype=wp.float64)  # total at the accepted point
    trial_energy: wp.array(dtype=wp.float64)
    fp: wp.array(dtype=wp.float64)  # f·p at the accepted point
    ff: wp.array(dtype=wp.float64)  # f·f at the accepted point
    max_p: wp.array(dtype=wp.float64)
    sy: wp.array3d(dtype=wp.float64)
    yy: wp.array3d(dtype=wp.float64)
    s_f: wp.array2d(dtype=wp.float64)
    y_f: wp.array2d(dtype=wp.float64)
    coefficients: wp.array2d(dtype=wp.float64)  # of p, as lbfgs_direction reads them


@wp.kernel
def lbfgs_start(st: LbfgsReplicas, start: wp.array2d(dtype=wp.float64), width: wp.int32, max_step: wp.float64,
                moved_since_build: wp.float64, accepted: wp.array(dtype=wp.float64),
                failure: wp.array(dtype=wp.float64), trace: wp.array2d(dtype=wp.float64),
                moved: wp.array(dtype=wp.float64), go: wp.array(dtype=wp.int32)):
    """Thread r: replica r's search at the start of a minimization, from start[r] = (1 if it searches,
    0 if it has converged; its total energy, pN·nm; f·f, pN²; then its summary row, ``width`` columns).
    Every field of ``st`` is zeroed but status (SEARCHING or CONVERGED), renew and refresh (1 if it
    searches), energy, ff and step_cap (``max_step``, nm/pN); accepted[r] (a summary row) is the start's,
    failure[r] is zeroed and trace[r] = (energy, 0, …). Thread 0 sets refresh_any[0] (1 if some replica
    searches), moved[0] = ``moved_since_build`` (nm, the neighbour list's) and go[0] = 0. One launch
    instead of two dozen zeroings and uploads."""
    r = wp.tid()
    searching = int(start[r, 0])
    st.status[r] = LBFGS_CONVERGED
    if searching == 1:
        st.status[r] = LBFGS_SEARCHING
    st.renew[r] = searching
    st.refresh[r] = searching
    st.energy[r] = start[r, 1]
    st.ff[r] = start[r, 2]
    st.step_cap[r] = max_step
    st.iterations[r] = 0
    st.evaluations[r] = 0
    st.count[r] = 0
    st.accepted[r] = 0
    st.slot[r] = 0
    st.plain[r] = 0
    st.base_weight[r] = wp.float64(0.0)
    st.lam[r] = wp.float64(0.0)
    st.factor[r] = wp.float64(0.0)
    st.cap[r] = wp.float64(0.0)
    st.trial_energy[r] = wp.float64(0.0)
    st.fp[r] = wp.float64(0.0)
    st.max_p[r] = wp.float64(0.0)
    memory = st.order.shape[1]
    for i in range(memory):
        st.order[r, i] = 0
        st.s_f[r, i] = wp.float64(0.0)
        st.y_f[r, i] = wp.float64(0.0)
        for j in range(memory):
            st.sy[r, i, j] = wp.float64(0.0)
            st.yy[r, i, j] = wp.float64(0.0)
    for i in range(st.coefficients.shape[1]):
        st.coefficients[r, i] = wp.float64(0.0)
    for k in range(width):
        accepted[r * width + k] = start[r, 3 + k]
        failure[r * width + k] = wp.float64(0.0)
    for k in range(trace.shape[1]):
        trace[r, k] = wp.float64(0.0)
    trace[r, 0] = start[r, 1]
    if r == 0:
        any_searching = int(0)
        for k in range(start.shape[0]):
            if int(start[k, 0]) == 1:
                any_searching = 1
        st.refresh_any[0] = any_searching
        moved[0] = moved_since_build
        go[0] = 0


@wp.kernel
def lbfgs_judge(st: LbfgsReplicas, summary: wp.array(dtype=wp.float64), width: wp.int32,
                terms: wp.array(dtype=wp.int32), ff_column: wp.int32, armijo: wp.float64, backtrack: wp.float64,
                min_step: wp.float64, max_step: wp.float64, preconditioned: wp.int32,
                failure: wp.array(dtype=wp.float64)):
    """Thread r: judge replica r's trial from its row of ``summary`` (the present terms' columns
    ``terms`` summed in order). Accept it if E_trial ≤ E − armijo·λ·f·p and E_trial < E, and choose the
    slot of the new pair (a free one, else the oldest's); else backtrack, λ ← backtrack·λ. A search ends
    without a lower energy when λ would fall below ``min_step`` or the trial ties: with a history,
    drop it (and, if ``preconditioned``, rebuild P) and search again without one, along f or P⁻¹f;
    after a failed search along P⁻¹f, search along f itself (``plain``); after one along f, stop
    (LBFGS_NO_DESCENT). A non-finite energy or
    f·f stops the replica (LBFGS_NOT_FINITE) and keeps its row in ``failure``."""
    r = wp.tid()
    st.accepted[r] = 0
    st.slot[r] = -1
    if st.status[r] != LBFGS_SEARCHING:
        return
    st.evaluations[r] = st.evaluations[r] + 1
    total = wp.float64(0.0)
    for k in range(terms.shape[0]):
        total += summary[r * width + terms[k]]
    if not (wp.isfinite(total) and wp.isfinite(summary[r * width + ff_column])):
        st.status[r] = LBFGS_NOT_FINITE
        for c in range(width):
            failure[r * width + c] = summary[r * width + c]
        return
    st.trial_energy[r] = total
    lam = st.lam[r]
    sufficient = total <= st.energy[r] - armijo * lam * st.fp[r]
    if sufficient and total < st.energy[r]:
        memory = st.order.shape[1]
        n = st.count[r]
        slot = int(-1)
        if n < memory:
            for j in range(memory):  # the lowest slot not in the order
                if slot < 0:
                    free = int(1)
                    for k in range(n):
                        if st.order[r, k] == j:
                            free = 0
                    if free == 1:
                        slot = j
        else:
            slot = st.order[r, 0]
            for k in range(memory - 1):
                st.order[r, k] = st.order[r, k + 1]
            st.count[r] = n - 1
        st.accepted[r] = 1
        st.slot[r] = slot
        return
    failed = sufficient
    if not sufficient:
        st.factor[r] = st.factor[r] * backtrack
        failed = lam * backtrack < min_step
    if failed:
        if st.count[r] > 0:
            st.count[r] = 0
            st.step_cap[r] = max_step
            st.renew[r] = 1
            st.refresh[r] = 1
            st.refresh_any[0] = 1
        elif preconditioned != 0 and st.plain[r] == 0:
            st.plain[r] = 1
            st.step_cap[r] = max_step
            st.renew[r] = 1
        else:
            st.status[r] = LBFGS_NO_DESCENT


@wp.kernel
def lbfgs_store(st: LbfgsReplicas, folded: wp.array(dtype=wp.float64), summary: wp.array(dtype=wp.float64),
                width: wp.int32, max_f_column: wp.int32, ff_column: wp.int32, force_tolerance: wp.float64,
                max_iterations: wp.int32, refresh_every: wp.int32, max_step: wp.float64,
                accepted: wp.array(dtype=wp.float64), trace: wp.array2d(dtype=wp.float64)):
    """Thread r, after an accepted trial: keep the new pair if s·y > 0 (its row and column
    of sy and yy from ``folded``, lbfgs_history's five products per slot), take s_j·f and y_j·f at the
    new point, move the energy, count the iteration, record the energy in ``trace`` (if it has a column
    for it) and the summary row in ``accepted``, and test convergence (max |f| < force_tolerance pN) and
    max_iterations. Every ``refresh_every`` iterations (0: never) it flags the preconditioner for a
    rebuild."""
    r = wp.tid()
    if st.accepted[r] == 0:
        return
    k = st.slot[r]
    memory = st.order.shape[1]
    base = 5 * memory * r
    if folded[base + 5 * k + 2] > 0.0:  # the curvature condition s·y > 0 keeps H positive definite
        for j in range(memory):
            st.sy[r, k, j] = folded[base + 5 * j + 2]
            st.sy[r, j, k] = folded[base + 5 * j + 4]
            st.yy[r, k, j] = folded[base + 5 * j + 3]
            st.yy[r, j, k] = folded[base + 5 * j + 3]
        st.order[r, st.count[r]] = k
        st.count[r] = st.count[r] + 1
    for j in range(memory):
        st.s_f[r, j] = folded[base + 5 * j]
        st.y_f[r, j] = folded[base + 5 * j + 1]
    lam = st.lam[r]
    st.plain[r] = 0
    st.energy[r] = st.trial_energy[r]
    st.step_cap[r] = wp.min(max_step, wp.float64(2.0) * lam)
    for c in range(width):
        accepted[r * width + c] = summary[r * width + c]
    st.ff[r] = summary[r * width + ff_column]
    it = st.iterations[r] + 1
    st.iterations[r] = it
    if it < trace.shape[1]:
        trace[r, it] = st.energy[r]
    if summary[r * width + max_f_column] < force_tolerance:
        st.status[r] = LBFGS_CONVERGED
    elif it >= max_iterations:
        st.status[r] = LBFGS_MAX_ITERATIONS
    else:
        st.renew[r] = 1
        if refresh_every > 0 and it % refresh_every == 0:
            st.refresh[r] = 1
            st.refresh_any[0] = 1


@wp.func
def first_loop(st: LbfgsReplicas, r: int):
    """Zero replica r's coefficients and put α_k = ρ_k s_k·q (q = ∇E − Σ_l>k α_l y_l, newest pair first)
    in coefficients[r, 2 + 2 o_k], from the inner products alone; returns the pair count."""
    n = st.count[r]
    for c in range(st.coefficients.shape[1]):
        st.coefficients[r, c] = wp.float64(0.0)
    for kk in range(n):
        k = n - 1 - kk
        ok = st.order[r, k]
        acc = wp.float64(0.0)
        for l in range(k + 1, n):
            ol = st.order[r, l]
            acc += st.coefficients[r, 2 + 2 * ol] * st.sy[r, ok, ol]
        st.coefficients[r, 2 + 2 * ok] = (-st.s_f[r, ok] - acc) / st.sy[r, ok, ok]
    return n


@wp.func
def beta_step(st: LbfgsReplicas, r: int, k: int, y_dot_r0: wp.float64):
    """Step k (oldest pair first) of the second loop of replica r, r = r0 + Σ_l<k (α_l − β_l) s_l:
    β_k = ρ_k y_k·r = ρ_k (y_k·r0 + Σ_l<k (α_l − β_l) s_l·y_k), from y_k·r0 (``y_dot_r0``) and the inner
    products; puts α_k − β_k into coefficients[r, 1 + 2 o_k] (α_k is in coefficients[r, 2 + 2 o_k])."""
    ok = st.order[r, k]
    acc = wp.float64(0.0)
    for l in range(k):
        ol = st.order[r, l]
        acc += st.coefficients[r, 1 + 2 * ol] * st.sy[r, ol, ok]
    st.coefficients[r, 1 + 2 * ok] = st.coefficients[r, 2 + 2 * ok] - (y_dot_r0 + acc) / st.sy[r, ok, ok]


@wp.func
def start_search(st: LbfgsReplicas, r: int, force_weight: wp.float64, base_weight: wp.float64,
                 fp: wp.float64):
    """Start replica r's search along its new quasi-Newton direction: the weights of f and of the base
    vector in p (the rest of its coefficients set), f·p, and λ from factor 1 and cap 1."""
    st.coefficients[r, 0] = force_weight
    st.base_weight[r] = base_weight
    st.fp[r] = fp
    st.cap[r] = wp.float64(1.0)
    st.factor[r] = wp.float64(1.0)


@wp.func
def along_force(st: LbfgsReplicas, r: int):
    """Drop replica r's history and search along the force from ``step_cap``: p = f, f·p = f·f."""
    st.count[r] = 0
    for c in range(st.coefficients.shape[1]):
        st.coefficients[r, c] = wp.float64(0.0)
    st.coefficients[r, 0] = wp.float64(1.0)
    st.base_weight[r] = wp.float64(0.0)
    st.fp[r] = st.ff[r]
    st.cap[r] = st.step_cap[r]
    st.factor[r] = wp.float64(1.0)


@wp.kernel
def lbfgs_two_loop(st: LbfgsReplicas):
    """Thread r, if renew[r]: the coefficients of p = −H∇E = γ f + Σ_j (a_j s_j + b_j y_j) and f·p, from
    inner products only: the two-loop recursion (Nocedal & Wright, Algorithm 7.4) with q = ∇E = −f over
    the stored pairs k (newest first, then oldest first), γ = s·y / y·y of the newest pair:

        α_k = ρ_k s_k·q,  q ← q − α_k y_k;   r = γ q;   β_k = ρ_k y_k·r,  r ← r + (α_k − β_k) s_k;   p = −r,

    so a_k = −(α_k − β_k), b_k = γ α_k. Without pairs p = f. A p that is not a descent direction
    (f·p ≤ 0) drops the history. Starts the search: factor 1 and cap 1 (the quasi-Newton step) or, along
    the force, ``step_cap``."""
    r = wp.tid()
    if st.renew[r] == 0 or st.status[r] != LBFGS_SEARCHING:
        return
    n = first_loop(st, r)
    if n == 0:
        along_force(st, r)
        return
    newest = st.order[r, n - 1]
    gamma = st.sy[r, newest, newest] / st.yy[r, newest, newest]
    # α_k is in b's place; (α_k − β_k) goes into a's; position k of the order is slot o_k
    for k in range(n):
        ok = st.order[r, k]
        alpha_yy = wp.float64(0.0)
        for l in range(n):
            ol = st.order[r, l]
            alpha_yy += st.coefficients[r, 2 + 2 * ol] * st.yy[r, ok, ol]
        y_q = -st.y_f[r, ok] - alpha_yy
        beta_step(st, r, k, gamma * y_q)
    fp = wp.float64(0.0)
    for k in range(n):
        ok = st.order[r, k]
        a = -st.coefficients[r, 1 + 2 * ok]
        b = gamma * st.coefficients[r, 2 + 2 * ok]
        st.coefficients[r, 1 + 2 * ok] = a
        st.coefficients[r, 2 + 2 * ok] = b
        fp += a * st.s_f[r, ok] + b * st.y_f[r, ok]
    fp += gamma * st.ff[r]
    if fp <= 0.0:  # not a descent direction: start again from the force
        along_force(st, r)
        return
    start_search(st, r, gamma, wp.float64(0.0), fp)


@wp.kernel
def lbfgs_first_loop(st: LbfgsReplicas):
    """Thread r, if renew[r], with the filament preconditioner: the first loop's α_k (``first_loop``),
    which kernels/preconditioner.py precondition turns into P⁻¹q; clears ``refresh`` and, thread 0,
    ``refresh_any`` (the rebuild of the preconditioner, launched before, has run)."""
    r = wp.tid()
    st.refresh[r] = 0
    if r == 0:
        st.refresh_any[0] = 0
    if st.renew[r] == 0 or st.status[r] != LBFGS_SEARCHING:
        return
    first_loop(st, r)


@wp.kernel
def lbfgs_second_loop(st: LbfgsReplicas, products: wp.array(dtype=wp.float64)):
    """Thread r, if renew[r]: the second loop of the recursion with H0 = P⁻¹, from z = P⁻¹q and
    ``products`` ((replicas, m + 1): y_j·z, then f·z):

        β_k = ρ_k y_k·(z + Σ_l<k (α_l − β_l) s_l),   p = −z − Σ_k (α_k − β_k) s_k,

    so the direction has base weight −1 on z, a_k = −(α_k − β_k) and b_k = 0, and
    f·p = −f·z + Σ_k a_k s_k·f. With P positive definite that is a descent direction; where rounding
    makes f·p ≤ 0, or where a search along P⁻¹f has failed (``plain``), the replica searches along the
    force instead. Starts the search at factor 1, cap 1."""
    r = wp.tid()
    if st.renew[r] == 0 or st.status[r] != LBFGS_SEARCHING:
        return
    if st.plain[r] == 1:
        along_force(st, r)
        return
    n = st.count[r]
    memory = st.order.shape[1]
    row = (memory + 1) * r
    for k in range(n):
        beta_step(st, r, k, products[row + st.order[r, k]])
    fp = -products[row + memory]
    for k in range(n):
        ok = st.order[r, k]
        a = -st.coefficients[r, 1 + 2 * ok]
        st.coefficients[r, 1 + 2 * ok] = a
        st.coefficients[r, 2 + 2 * ok] = wp.float64(0.0)
        fp += a * st.s_f[r, ok]
    if not (fp > 0.0):
        along_force(st, r)
        return
    start_search(st, r, wp.float64(0.0), wp.float64(-1.0), fp)


@wp.kernel
def lbfgs_fold_direction(st: LbfgsReplicas, pstats: wp.array(dtype=wp.float64)):
    """Block r, launched over (replicas, ``block_lanes``), if renew[r]: max_p[r] = max |p| from the replica's
    BINS entries of ``pstats`` (which are zeroed for the next direction); the direction is renewed."""
    r, lane = wp.tid()
    if st.renew[r] == 0:
        return
    largest = wp.tile_max(wp.tile_load(pstats, shape=BINS, offset=r * BINS))[0]  # read by every thread
    wp.tile_store(pstats, wp.tile_zeros(shape=BINS, dtype=wp.float64), offset=r * BINS)
    if lane == 0:
        st.max_p[r] = largest
        st.renew[r] = 0


@wp.kernel
def lbfgs_next(st: LbfgsReplicas, replicas: wp.int32, max_displacement: wp.float64, move_limit: wp.float64,
               moved: wp.array(dtype=wp.float64), prune_limit: wp.float64, active_moved: wp.array(dtype=wp.float64),
               go: wp.array(dtype=wp.int32), prune: wp.array(dtype=wp.int32), active_count: wp.array(dtype=wp.int32)):
    """One block, launched over (1, ``block_lanes``), its threads taking every lanes-th replica: the next
    trial's λ_r = factor_r · min(cap_r, max_displacement / max|p|_r) for every searching replica (0 for the
    others); go[0] = 1 while some replica searches, none has become NaN or infinite, and moved[0] ≤
    move_limit, moved[0] being the largest move of a bead since the neighbour list was built (nm,
    ``accept_trial``). Then whether the next trial prunes the active list (kernels/neighbors.py
    ``prune_due``, with ``prune_limit``). One thread looping over 64 replicas took 15 µs (H200)."""
    _, lane = wp.tid()
    lanes = wp.block_dim()
    searching = int(0)
    failed = int(0)
    for r in range(lane, replicas, lanes):
        lam = wp.float64(0.0)
        if st.status[r] == LBFGS_SEARCHING:
            lam = st.factor[r] * wp.min(st.cap[r], max_displacement / wp.max(st.max_p[r], wp.float64(1.0e-300)))
            searching = 1
        if st.status[r] == LBFGS_NOT_FINITE:
            failed = 1
        st.lam[r] = lam
    any_searching = wp.tile_max(wp.tile(searching))[0]  # read by every thread, outside the branch below
    any_failed = wp.tile_max(wp.tile(failed))[0]
    if lane == 0:
        go[0] = int(0)
        if any_searching == 1 and any_failed == 0 and moved[0] <= move_limit:
            go[0] = 1
        prune_due(active_moved, prune_limit, prune, active_count)


@wp.kernel
def accept_trial(count: wp.array(dtype=wp.int32), take: wp.array(dtype=wp.int32), replica: wp.array(dtype=wp.int32),
                 x_trial: wp.array(dtype=Any), f_trial: wp.array(dtype=Any), x: wp.array(dtype=Any),
                 f: wp.array(dtype=Any), reference: wp.array(dtype=Any), active_reference: wp.array(dtype=Any),
                 moved: wp.array(dtype=wp.float64), active_moved: wp.array(dtype=wp.float64)):
    """x, f ← x_trial, f_trial on the beads of the replicas with take[r] = 1 (as ``take_where``); then at
    every bead moved[0] = max(moved[0], |x_i − reference_i|) (nm), reference being the positions at the
    neighbour list's build, and active_moved[0] likewise from the positions at the last prune of its
    active list (warpmedyan/neighbors.py): each running maximum bounds every bead's present distance from
    there."""
    i = wp.tid()
    if i >= count[0]:  # launched over the capacity: rows past the count are idle
        return
    if take[replica[i]] != 0:
        x[i] = x_trial[i]
        f[i] = f_trial[i]
    xi = wp.vec3d(x[i])
    wp.atomic_max(moved, 0, wp.length(xi - wp.vec3d(reference[i])))
    wp.atomic_max(active_moved, 0, wp.length(xi - wp.vec3d(active_reference[i])))


overload_precisions(
    lbfgs_history,
    lambda s, v: {"x_new": wp.array(dtype=v), "x_old": wp.array(dtype=v), "f_new": wp.array(dtype=v),
                  "f_old": wp.array(dtype=v), "s": wp.array2d(dtype=v), "y": wp.array2d(dtype=v)},
)
overload_precisions(
    lbfgs_direction,
    lambda s, v: {"forces": wp.array(dtype=v), "base": wp.array(dtype=v), "s": wp.array2d(dtype=v),
                  "y": wp.array2d(dtype=v), "direction": wp.array(dtype=v)},
)
overload_precisions(
    finish_forces,
    lambda s, v: {"forces": wp.array(dtype=v), "free": wp.array(dtype=s), "forces_old": wp.array(dtype=v),
                  "direction": wp.array(dtype=v)},
)
overload_precisions(update_direction, lambda s, v: {"forces": wp.array(dtype=v), "direction": wp.array(dtype=v)})
overload_precisions(step_positions, lambda s, v: {"x": wp.array(dtype=v), "direction": wp.array(dtype=v),
                                                  "x_trial": wp.array(dtype=v), "f_trial": wp.array(dtype=v)})
overload_precisions(trial_positions, lambda s, v: {"x": wp.array(dtype=v), "direction": wp.array(dtype=v),
                                                   "x_trial": wp.array(dtype=v)})
overload_precisions(take_where, lambda s, v: {"x_src": wp.array(dtype=v), "f_src": wp.array(dtype=v),
                                              "x_dst": wp.array(dtype=v), "f_dst": wp.array(dtype=v)})
overload_precisions(accept_trial, lambda s, v: {"x_trial": wp.array(dtype=v), "f_trial": wp.array(dtype=v),
                                                "x": wp.array(dtype=v), "f": wp.array(dtype=v),
                                                "reference": wp.array(dtype=v), "active_reference": wp.array(dtype=v)})
