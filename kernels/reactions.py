"""Exact stochastic chemistry: the Next Reaction Method (Gibson & Bruck 2000), one thread per replica.

A reaction network is a list of channels over "slots" (one slot = one species in one compartment).
Channel j has up to two reactant slots r0, r1 and two product slots p0, p1 (−1 = none) and a rate
constant c_j, with mass-action propensity

    a_j = c_j                         (no reactant)
    a_j = c_j x_r0                    (one reactant)
    a_j = c_j x_r0 x_r1               (two different reactants)
    a_j = c_j x_r0 (x_r0 − 1) / 2     (r0 = r1: two copies of one species)

Each replica keeps its propensities, its putative firing times τ_j and an indexed binary min-heap of
the channels by τ. Firing channel j at time t updates the copy numbers, then every channel k that
depends on j (a CSR dependency graph that includes j itself) gets its new propensity and

    τ_j = t + E / a_j                      (E ~ Exp(1), a fresh draw for the fired channel)
    τ_k = t + (a_k,old / a_k,new)(τ_k − t) (Gibson–Bruck reuse of the unused waiting time)

with τ = NEVER for a zero propensity and a fresh draw when a propensity becomes non-zero (exact,
because exponential waiting times are memoryless). A window advances every replica exactly to
time + dt: events past the end stay scheduled for the next window.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

NEVER = wp.constant(wp.float64(1.0e300))
"""Putative time of a channel with zero propensity (s)."""


@wp.func
def propensity(j: int, base: int, counts: wp.array(dtype=wp.int32), r0: wp.array(dtype=wp.int32),
               r1: wp.array(dtype=wp.int32), rate: wp.array(dtype=wp.float64)):
    """Mass-action propensity a_j (1/s) of channel j in the replica whose slots start at ``base``."""
    a = rate[j]
    s0 = r0[j]
    s1 = r1[j]
    if s0 >= 0:
        x0 = wp.float64(counts[base + s0])
        if s1 == s0:
            a = a * x0 * (x0 - wp.float64(1.0)) * wp.float64(0.5)
        else:
            a = a * x0
            if s1 >= 0:
                a = a * wp.float64(counts[base + s1])
    return wp.max(a, wp.float64(0.0))


@wp.func
def heap_swap(heap: wp.array(dtype=wp.int32), where: wp.array(dtype=wp.int32), base: int, i: int, k: int):
    a = heap[base + i]
    b = heap[base + k]
    heap[base + i] = b
    heap[base + k] = a
    where[base + b] = i
    where[base + a] = k


@wp.func
def heap_update(heap: wp.array(dtype=wp.int32), where: wp.array(dtype=wp.int32), tau: wp.array(dtype=wp.float64),
                base: int, n: int, j: int):
    """Restore the min-heap order of replica ``base`` after channel j's τ changed (sift up, then down)."""
    i = where[base + j]
    while i > 0:
        parent = (i - 1) // 2
        if tau[base + heap[base + i]] < tau[base + heap[base + parent]]:
            heap_swap(heap, where, base, i, parent)
            i = parent
        else:
            break
    while True:
        left = 2 * i + 1
        if left >= n:
            break
        child = left
        right = left + 1
        if right < n:
            if tau[base + heap[base + right]] < tau[base + heap[base + left]]:
                child = right
        if tau[base + heap[base + child]] < tau[base + heap[base + i]]:
            heap_swap(heap, where, base, i, child)
            i = child
        else:
            break


@wp.func
def waiting_time(rng: wp.uint32, a: wp.float64):
    """An Exp(a) waiting time (s), NEVER for a = 0; returns (time, advanced rng state)."""
    u = wp.float64(wp.randf(rng))
    if a <= wp.float64(0.0):
        return NEVER, rng
    # randf is in [0, 1): 1 − u is in (0, 1], so the logarithm is finite
    return -wp.log(wp.float64(1.0) - u) / a, rng


@wp.kernel
def nrm_start(counts: wp.array(dtype=wp.int32), r0: wp.array(dtype=wp.int32), r1: wp.array(dtype=wp.int32),
              rate: wp.array(dtype=wp.float64), slots: int, channels: int, time: wp.array(dtype=wp.float64),
              seed: int, stride: int, stream: wp.array(dtype=wp.int32), prop: wp.array(dtype=wp.float64),
              tau: wp.array(dtype=wp.float64), heap: wp.array(dtype=wp.int32), where: wp.array(dtype=wp.int32)):
    """Per replica: every propensity, a fresh τ per channel, and the heap built by insertion.

    The replica's random stream is rand_init(seed, stream[r]); stream[r] then moves on by ``stride``
    (the replica count), so no two launches or replicas share a stream.
    """
    r = wp.tid()
    cbase = r * slots
    base = r * channels
    rng = wp.rand_init(seed, stream[r])
    stream[r] = stream[r] + stride
    t = time[r]
    for j in range(channels):
        a = propensity(j, cbase, counts, r0, r1, rate)
        prop[base + j] = a
        w, rng = waiting_time(rng, a)
        if w < NEVER:
            tau[base + j] = t + w
        else:
            tau[base + j] = NEVER
        heap[base + j] = j
        where[base + j] = j
        heap_update(heap, where, tau, base, j + 1, j)


@wp.kernel
def nrm_advance(counts: wp.array(dtype=wp.int32), r0: wp.array(dtype=wp.int32), r1: wp.array(dtype=wp.int32),
                p0: wp.array(dtype=wp.int32), p1: wp.array(dtype=wp.int32), rate: wp.array(dtype=wp.float64),
                dep_start: wp.array(dtype=wp.int32), dep: wp.array(dtype=wp.int32), slots: int, channels: int,
                dt: wp.float64, seed: int, stride: int, stream: wp.array(dtype=wp.int32),
                time: wp.array(dtype=wp.float64),
                prop: wp.array(dtype=wp.float64), tau: wp.array(dtype=wp.float64), heap: wp.array(dtype=wp.int32),
                where: wp.array(dtype=wp.int32), fired: wp.array(dtype=wp.int64)):
    """Fire events of replica r in time order until time[r] + dt, then set time[r] = time[r] + dt.

    counts: (replicas × slots) copy numbers; fired: (replicas × channels) cumulative event counts.
    """
    r = wp.tid()
    cbase = r * slots
    base = r * channels
    rng = wp.rand_init(seed, stream[r])
    stream[r] = stream[r] + stride
    t_end = time[r] + dt
    while True:
        j = heap[base]
        t = tau[base + j]
        if t > t_end:
            break
        if r0[j] >= 0:
            counts[cbase + r0[j]] = counts[cbase + r0[j]] - 1
        if r1[j] >= 0:
            counts[cbase + r1[j]] = counts[cbase + r1[j]] - 1
        if p0[j] >= 0:
            counts[cbase + p0[j]] = counts[cbase + p0[j]] + 1
        if p1[j] >= 0:
            counts[cbase + p1[j]] = counts[cbase + p1[j]] + 1
        fired[base + j] = fired[base + j] + wp.int64(1)
        for d in range(dep_start[j], dep_start[j + 1]):
            k = dep[d]
            a_old = prop[base + k]
            a_new = propensity(k, cbase, counts, r0, r1, rate)
            prop[base + k] = a_new
            if k == j or a_old <= wp.float64(0.0):
                w, rng = waiting_time(rng, a_new)
                if w < NEVER:
                    tau[base + k] = t + w
                else:
                    tau[base + k] = NEVER
            elif a_new <= wp.float64(0.0):
                tau[base + k] = NEVER
            else:
                tau[base + k] = t + (a_old / a_new) * (tau[base + k] - t)
            heap_update(heap, where, tau, base, channels, k)
    time[r] = t_end


@wp.kernel
def advance_clock(dt: wp.float64, time: wp.array(dtype=wp.float64)):
    """time[r] += dt for a network without channels."""
    r = wp.tid()
    time[r] = time[r] + dt
