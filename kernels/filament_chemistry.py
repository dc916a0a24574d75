"""Filament chemistry on device: the ends of each compartment, their reaction weights, and the topology
edits that polymerization, depolymerization, destruction and nucleation make.

A filament-end reaction is one channel per compartment c and kind K, with propensity

    a = c_K · x · W[K, c]        W[K, c] = Σ over filaments f with the relevant end in c of w_K(f)

where x is the copy number of the reactant (G-actin for polymerization, none otherwise) and the weights
w_K(f) are

    BARBED_POLY, POINTED_POLY      the Brownian-ratchet factor exp(−F_load/F0) of that end (≤ 1)
    BARBED_DEPOLY, POINTED_DEPOLY  1 if the filament holds more than 2 monomers, else 0
    FORMIN_BOUND                   1 if the barbed end carries a formin
    DIMER                          1 if the filament holds exactly 2 monomers (it can be destroyed)

This is exactly the sum of one channel per end, so the NRM stays exact, while a change of G-actin in c
touches one channel instead of every end in c. When the channel fires, the end is chosen with
probability w_K(f)/W[K, c] by walking the compartment's list of ends. An end belongs to the compartment
holding its bead at the start of a chemistry window (re-assigned after every minimization, as MEDYAN
does after each mechanical step); a nucleated filament belongs to the compartment it was made in.

Edits (one monomer is 2.7 nm; a cylinder holds at most 40):
- polymerization moves the end bead 2.7 nm outward along the end cylinder, or, when the end cylinder is
  full, appends a new 1-monomer cylinder and bead;
- depolymerization moves the end bead 2.7 nm inward, or removes an end cylinder left empty;
- destruction marks a 2-monomer filament and its cylinders dead;
- nucleation appends a 2-monomer filament with a formin-bound barbed end, centred at a uniform point of
  the compartment at least a0 + 5.4 nm inside the wall, with an isotropic orientation.
Removed rows stay until the arrays are compacted after the window (``counters[REMOVED]`` > 0; the
kernels at the end of this module);
appended rows take the next free row (``counters`` hold the live counts) and the NRM kernel checks
capacity before each event that may append (``room``), stopping the window early if it is short.
"""

from typing import Any

import warp as wp

from .boundary import wall_distance

wp.set_module_options({"enable_backward": False})

BARBED_POLY = wp.constant(0)
POINTED_POLY = wp.constant(1)
BARBED_DEPOLY = wp.constant(2)
POINTED_DEPOLY = wp.constant(3)
FORMIN_BOUND = wp.constant(4)
DIMER = wp.constant(5)
# the weights of linker and motor channels share the layout (kernels/binding.py)
LINKER_PAIRS = wp.constant(6)
MOTOR_PAIRS = wp.constant(7)
LINKER_UNBIND = wp.constant(8)
MOTOR_UNBIND = wp.constant(9)
MOTOR_WALK = wp.constant(10)
FILAMENT_KINDS = 6
KINDS = 11
"""Weight kinds per compartment (the constants above); the first FILAMENT_KINDS belong to filaments."""

# actions of a channel: 0 plain mass action; 1..6 pick a filament by weight kind (action − 1)
POLYMERIZE_BARBED = wp.constant(1)
POLYMERIZE_POINTED = wp.constant(2)
DEPOLYMERIZE_BARBED = wp.constant(3)
DEPOLYMERIZE_POINTED = wp.constant(4)
RELEASE_FORMIN = wp.constant(5)
DESTROY = wp.constant(6)
NUCLEATE = wp.constant(7)
# 8..12: linker and motor actions (kernels/binding.py), which apply their own copy-number changes
BIND_LINKER = wp.constant(8)
UNBIND_LINKER = wp.constant(9)
BIND_MOTOR = wp.constant(10)
UNBIND_MOTOR = wp.constant(11)
WALK_MOTOR = wp.constant(12)

# counters[...]: live rows and flags
BEADS = wp.constant(0)
CYLINDERS = wp.constant(1)
FILAMENTS = wp.constant(2)
STALLED = wp.constant(3)
REMOVED = wp.constant(4)
NEXT_IDENT = wp.constant(5)
COUNTERS = 6


@wp.struct
class FilamentPool:
    """Topology arrays of one network (one replica) and the per-compartment end bookkeeping."""

    cyl_bead0: wp.array(dtype=wp.int32)
    cyl_bead1: wp.array(dtype=wp.int32)
    cyl_monomers: wp.array(dtype=wp.int32)
    cyl_filament: wp.array(dtype=wp.int32)
    cyl_position: wp.array(dtype=wp.int32)
    cyl_next: wp.array(dtype=wp.int32)
    cyl_prev: wp.array(dtype=wp.int32)
    cyl_first: wp.array(dtype=wp.int32)
    fil_pointed: wp.array(dtype=wp.int32)
    fil_barbed: wp.array(dtype=wp.int32)
    fil_minus: wp.array(dtype=wp.int32)
    fil_plus: wp.array(dtype=wp.int32)
    fil_formin: wp.array(dtype=wp.int32)
    fil_alive: wp.array(dtype=wp.int32)
    fil_ident: wp.array(dtype=wp.int32)
    fil_birth: wp.array(dtype=wp.float64)
    end_comp: wp.array(dtype=wp.int32)  # (2 × filaments): compartment of end e of f at 2f + e (0 pointed)
    end_next: wp.array(dtype=wp.int32)  # (2 × filaments): next filament in the same compartment list
    end_head: wp.array(dtype=wp.int32)  # (2 × compartments): first filament of the list of end e in c
    ratchet: wp.array(dtype=wp.float64)  # (2 × filaments): polymerization factor of each end
    weights: wp.array(dtype=wp.float64)  # (KINDS × compartments): W[K, c] at K·compartments + c
    counters: wp.array(dtype=wp.int32)  # (COUNTERS,)
    bead_capacity: wp.int32
    cylinder_capacity: wp.int32
    filament_capacity: wp.int32
    compartments: wp.int32
    grid_size: wp.vec3d  # compartment edge lengths (nm)
    grid_shape: wp.vec3i
    home: wp.array(dtype=wp.int32)  # compartment → itself, or the nearest one with volume inside
    nucleation_point: wp.array(dtype=wp.vec3d)  # a valid nucleation centre per compartment (fallback)
    shape: wp.int32
    extent: wp.vec3d
    radius: wp.float64
    shift: wp.float64
    max_monomers: wp.int32
    monomer_length: wp.float64


@wp.func
def to3d(v: Any):
    return wp.vec3d(wp.float64(v[0]), wp.float64(v[1]), wp.float64(v[2]))


@wp.func
def store(x: wp.array(dtype=Any), i: int, p: wp.vec3d):
    """x[i] = p in the precision of x."""
    s = x[i]
    x[i] = type(s)(type(s[0])(p[0]), type(s[0])(p[1]), type(s[0])(p[2]))


@wp.func
def kind_end(kind: int):
    """0 for the pointed-end kinds, 1 for the barbed-end ones."""
    if kind == POINTED_POLY or kind == POINTED_DEPOLY:
        return 0
    return 1


@wp.func
def contribution(fs: FilamentPool, f: int, kind: int):
    """w_K(f), see the module docstring."""
    if fs.fil_alive[f] == 0:
        return wp.float64(0.0)
    n = fs.fil_plus[f] - fs.fil_minus[f]
    if kind == BARBED_POLY:
        return fs.ratchet[2 * f + 1]
    if kind == POINTED_POLY:
        return fs.ratchet[2 * f]
    if kind == BARBED_DEPOLY or kind == POINTED_DEPOLY:
        if n > 2:
            return wp.float64(1.0)
        return wp.float64(0.0)
    if kind == FORMIN_BOUND:
        return wp.float64(fs.fil_formin[f])
    if n == 2:
        return wp.float64(1.0)
    return wp.float64(0.0)


@wp.func
def add_contributions(fs: FilamentPool, f: int, sign: wp.float64):
    for kind in range(FILAMENT_KINDS):
        i = kind * fs.compartments + fs.end_comp[2 * f + kind_end(kind)]
        fs.weights[i] = fs.weights[i] + sign * contribution(fs, f, kind)


@wp.func
def select_filament(fs: FilamentPool, kind: int, c: int, u: wp.float64):
    """A filament with its kind-K end in c, chosen with probability w_K(f) / W[K, c] (u uniform in [0, 1))."""
    e = kind_end(kind)
    target = u * fs.weights[kind * fs.compartments + c]
    acc = wp.float64(0.0)
    chosen = int(-1)
    f = fs.end_head[2 * c + e]
    while f >= 0:
        w = contribution(fs, f, kind)
        if w > wp.float64(0.0):
            acc = acc + w
            chosen = f
            if acc > target:
                break
        f = fs.end_next[2 * f + e]
    return chosen


@wp.func
def compartment_of(fs: FilamentPool, p: wp.vec3d):
    n = fs.grid_shape
    ix = wp.clamp(int(wp.floor(p[0] / fs.grid_size[0])), 0, n[0] - 1)
    iy = wp.clamp(int(wp.floor(p[1] / fs.grid_size[1])), 0, n[1] - 1)
    iz = wp.clamp(int(wp.floor(p[2] / fs.grid_size[2])), 0, n[2] - 1)
    return fs.home[(ix * n[1] + iy) * n[2] + iz]


@wp.func
def room(fs: FilamentPool, action: int):
    """Whether the arrays can take the rows an event of this action may append."""
    if action == POLYMERIZE_BARBED or action == POLYMERIZE_POINTED:
        return fs.counters[BEADS] + 1 <= fs.bead_capacity and fs.counters[CYLINDERS] + 1 <= fs.cylinder_capacity
    if action == NUCLEATE:
        return (fs.counters[BEADS] + 2 <= fs.bead_capacity and fs.counters[CYLINDERS] + 1 <= fs.cylinder_capacity
                and fs.counters[FILAMENTS] + 1 <= fs.filament_capacity)
    return True


@wp.func
def end_cylinder(fs: FilamentPool, x: wp.array(dtype=Any), f: int, end: int):
    """The barbed (end = 1) or pointed (0) end cylinder of filament f: (cylinder, bead0, bead1, their
    positions, unit axis toward the barbed end)."""
    c = fs.fil_pointed[f]
    if end == 1:
        c = fs.fil_barbed[f]
    b0 = fs.cyl_bead0[c]
    b1 = fs.cyl_bead1[c]
    p0 = to3d(x[b0])
    p1 = to3d(x[b1])
    return c, b0, b1, p0, p1, wp.normalize(p1 - p0)


@wp.func
def polymerize(fs: FilamentPool, x: wp.array(dtype=Any), free: wp.array(dtype=Any), f: int, end: int):
    """Add one monomer at the barbed (end = 1) or pointed (end = 0) end of filament f."""
    add_contributions(fs, f, wp.float64(-1.0))
    delta = fs.monomer_length
    c, b0, b1, p0, p1, d = end_cylinder(fs, x, f, end)
    if fs.cyl_monomers[c] < fs.max_monomers:
        fs.cyl_monomers[c] = fs.cyl_monomers[c] + 1
        if end == 1:
            store(x, b1, p1 + d * delta)
        else:
            fs.cyl_first[c] = fs.cyl_first[c] - 1
            store(x, b0, p0 - d * delta)
    else:
        nb = fs.counters[BEADS]
        nc = fs.counters[CYLINDERS]
        fs.counters[BEADS] = nb + 1
        fs.counters[CYLINDERS] = nc + 1
        free[nb] = type(free[0])(1.0)
        fs.cyl_monomers[nc] = 1
        fs.cyl_filament[nc] = f
        if end == 1:
            store(x, nb, p1 + d * delta)
            fs.cyl_bead0[nc] = b1
            fs.cyl_bead1[nc] = nb
            fs.cyl_position[nc] = fs.cyl_position[c] + 1
            fs.cyl_next[nc] = -1
            fs.cyl_prev[nc] = c
            fs.cyl_first[nc] = fs.fil_plus[f]
            fs.cyl_next[c] = nc
            fs.fil_barbed[f] = nc
        else:
            store(x, nb, p0 - d * delta)
            fs.cyl_bead0[nc] = nb
            fs.cyl_bead1[nc] = b0
            fs.cyl_position[nc] = fs.cyl_position[c] - 1
            fs.cyl_next[nc] = c
            fs.cyl_prev[nc] = -1
            fs.cyl_first[nc] = fs.fil_minus[f] - 1
            fs.cyl_prev[c] = nc
            fs.fil_pointed[f] = nc
    if end == 1:
        fs.fil_plus[f] = fs.fil_plus[f] + 1
    else:
        fs.fil_minus[f] = fs.fil_minus[f] - 1
    add_contributions(fs, f, wp.float64(1.0))


@wp.func
def depolymerize(fs: FilamentPool, x: wp.array(dtype=Any), f: int, end: int):
    """Remove one monomer at the barbed (1) or pointed (0) end of a filament of more than 2 monomers."""
    add_contributions(fs, f, wp.float64(-1.0))
    delta = fs.monomer_length
    c, b0, b1, p0, p1, d = end_cylinder(fs, x, f, end)
    fs.cyl_monomers[c] = fs.cyl_monomers[c] - 1
    if end == 0:
        fs.cyl_first[c] = fs.cyl_first[c] + 1
    if fs.cyl_monomers[c] == 0:
        fs.cyl_filament[c] = -1
        fs.counters[REMOVED] = fs.counters[REMOVED] + 1
        if end == 1:
            prev = fs.cyl_prev[c]
            fs.fil_barbed[f] = prev
            fs.cyl_next[prev] = -1
        else:
            nxt = fs.cyl_next[c]
            fs.fil_pointed[f] = nxt
            fs.cyl_prev[nxt] = -1
    elif end == 1:
        store(x, b1, p1 - d * delta)
    else:
        store(x, b0, p0 + d * delta)
    if end == 1:
        fs.fil_plus[f] = fs.fil_plus[f] - 1
    else:
        fs.fil_minus[f] = fs.fil_minus[f] + 1
    add_contributions(fs, f, wp.float64(1.0))


@wp.func
def release_formin(fs: FilamentPool, f: int):
    add_contributions(fs, f, wp.float64(-1.0))
    fs.fil_formin[f] = 0
    add_contributions(fs, f, wp.float64(1.0))


@wp.func
def destroy(fs: FilamentPool, f: int):
    """Mark filament f and its cylinders dead; returns whether its barbed end carried a formin."""
    add_contributions(fs, f, wp.float64(-1.0))
    had_formin = fs.fil_formin[f]
    c = fs.fil_pointed[f]
    while c >= 0:
        fs.cyl_filament[c] = -1
        c = fs.cyl_next[c]
    fs.fil_alive[f] = 0
    fs.fil_formin[f] = 0
    fs.counters[REMOVED] = fs.counters[REMOVED] + 1
    return had_formin


@wp.func
def push_end(fs: FilamentPool, f: int, e: int, c: int):
    fs.end_comp[2 * f + e] = c
    fs.end_next[2 * f + e] = fs.end_head[2 * c + e]
    fs.end_head[2 * c + e] = f


@wp.func
def nucleate(fs: FilamentPool, x: wp.array(dtype=Any), free: wp.array(dtype=Any), c: int, t: wp.float64,
             rng: wp.uint32):
    """Append a 2-monomer formin-bound filament in compartment c at time t; returns the rng state."""
    delta = fs.monomer_length
    n = fs.grid_shape
    corner = wp.vec3d(wp.float64(c // (n[1] * n[2])) * fs.grid_size[0],
                      wp.float64((c // n[2]) % n[1]) * fs.grid_size[1],
                      wp.float64(c % n[2]) * fs.grid_size[2])
    p = fs.nucleation_point[c]
    for _attempt in range(1000):
        q = corner + wp.cw_mul(wp.vec3d(wp.float64(wp.randf(rng)), wp.float64(wp.randf(rng)),
                                        wp.float64(wp.randf(rng))), fs.grid_size)
        if wall_distance(q, fs.shape, fs.extent, fs.radius) >= fs.shift + wp.float64(2.0) * delta:
            p = q
            break
    d = wp.vec3d(0.0, 0.0, 0.0)
    while wp.length(d) < wp.float64(1.0e-6):
        d = wp.vec3d(wp.float64(wp.randn(rng)), wp.float64(wp.randn(rng)), wp.float64(wp.randn(rng)))
    d = wp.normalize(d)
    nf = fs.counters[FILAMENTS]
    nb = fs.counters[BEADS]
    nc = fs.counters[CYLINDERS]
    fs.counters[FILAMENTS] = nf + 1
    fs.counters[BEADS] = nb + 2
    fs.counters[CYLINDERS] = nc + 1
    store(x, nb, p - d * delta)
    store(x, nb + 1, p + d * delta)
    free[nb] = type(free[0])(1.0)
    free[nb + 1] = type(free[0])(1.0)
    fs.cyl_bead0[nc] = nb
    fs.cyl_bead1[nc] = nb + 1
    fs.cyl_monomers[nc] = 2
    fs.cyl_filament[nc] = nf
    fs.cyl_position[nc] = 0
    fs.cyl_next[nc] = -1
    fs.cyl_prev[nc] = -1
    fs.cyl_first[nc] = 0
    fs.fil_pointed[nf] = nc
    fs.fil_barbed[nf] = nc
    fs.fil_minus[nf] = 0
    fs.fil_plus[nf] = 2
    fs.fil_formin[nf] = 1
    fs.fil_alive[nf] = 1
    fs.fil_ident[nf] = fs.counters[NEXT_IDENT]
    fs.counters[NEXT_IDENT] = fs.counters[NEXT_IDENT] + 1
    fs.fil_birth[nf] = t
    fs.ratchet[2 * nf] = wp.float64(1.0)
    fs.ratchet[2 * nf + 1] = wp.float64(1.0)
    push_end(fs, nf, 0, c)
    push_end(fs, nf, 1, c)
    add_contributions(fs, nf, wp.float64(1.0))
    return rng


@wp.kernel
def prepare_ends(fs: FilamentPool, x: wp.array(dtype=Any)):
    """One thread: assign every live end to the compartment holding its bead, rebuild the lists (in
    filament order) and recompute every weight W[K, c] from scratch."""
    for i in range(2 * fs.compartments):
        fs.end_head[i] = -1
    for i in range(FILAMENT_KINDS * fs.compartments):
        fs.weights[i] = wp.float64(0.0)
    n = fs.counters[FILAMENTS]
    for k in range(n):
        f = n - 1 - k  # pushed in reverse so that each list runs in filament order
        if fs.fil_alive[f] != 0:
            push_end(fs, f, 0, compartment_of(fs, to3d(x[fs.cyl_bead0[fs.fil_pointed[f]]])))
            push_end(fs, f, 1, compartment_of(fs, to3d(x[fs.cyl_bead1[fs.fil_barbed[f]]])))
            add_contributions(fs, f, wp.float64(1.0))


@wp.kernel
def assign_ends(fs: FilamentPool, x: wp.array(dtype=Any)):
    """One thread per filament row (launched over the capacity): the compartment of each live end's
    bead, the first half of ``prepare_ends`` split for a GPU (``link_ends`` is the second)."""
    f = wp.tid()
    if f >= fs.counters[FILAMENTS]:
        return
    if fs.fil_alive[f] != 0:
        fs.end_comp[2 * f] = compartment_of(fs, to3d(x[fs.cyl_bead0[fs.fil_pointed[f]]]))
        fs.end_comp[2 * f + 1] = compartment_of(fs, to3d(x[fs.cyl_bead1[fs.fil_barbed[f]]]))


@wp.func
def lower_bound(keys: wp.array(dtype=wp.int64), n: int, bound: wp.int64):
    """The first of the n sorted ``keys`` that is ≥ ``bound`` (n if none), by bisection."""
    lo = int(0)
    hi = n
    while lo < hi:
        mid = (lo + hi) / 2
        if keys[mid] < bound:
            lo = mid + 1
        else:
            hi = mid
    return lo


@wp.kernel
def end_keys(fs: FilamentPool, n: int, keys: wp.array(dtype=wp.int64), ends: wp.array(dtype=wp.int32)):
    """One thread per end t = 2f + e of the n filament rows: the sort key (2c + e)·n + f of a live
    filament's end e in compartment c (bucket 2c + e), 2·compartments·n + f (after every bucket) for a
    removed filament's, and ends[t] = t; sorted, each bucket's ends are in filament order."""
    t = wp.tid()
    f = t / 2
    bucket = 2 * fs.compartments
    if f < fs.counters[FILAMENTS] and fs.fil_alive[f] != 0:
        bucket = 2 * fs.end_comp[t] + t - 2 * f
    keys[t] = wp.int64(bucket) * wp.int64(n) + wp.int64(f)
    ends[t] = t


@wp.kernel
def link_ends(fs: FilamentPool, keys: wp.array(dtype=wp.int64), ends: wp.array(dtype=wp.int32), n: int):
    """One thread per (compartment c, end e), bucket b = 2c + e of the sorted ``end_keys`` of the n
    filament rows: the list of the e ends in c and the weights W[K, c] of the kinds at that end, walking
    the bucket from its last filament, as ``prepare_ends`` does, so that lists and sums are the same,
    bit for bit. The bucket is found by bisection: each thread walks only its own ends."""
    t = wp.tid()
    c = t / 2
    e = t - 2 * c
    for kind in range(FILAMENT_KINDS):
        if kind_end(kind) == e:
            fs.weights[kind * fs.compartments + c] = wp.float64(0.0)
    first = lower_bound(keys, 2 * n, wp.int64(t) * wp.int64(n))
    last = lower_bound(keys, 2 * n, wp.int64(t + 1) * wp.int64(n))
    head = int(-1)
    for k in range(last - first):
        end = ends[last - 1 - k]
        f = end / 2
        fs.end_next[end] = head
        head = f
        for kind in range(FILAMENT_KINDS):
            if kind_end(kind) == e:
                i = kind * fs.compartments + c
                fs.weights[i] = fs.weights[i] + contribution(fs, f, kind)
    fs.end_head[t] = head


@wp.kernel
def ratchet_factors(fs: FilamentPool, x: wp.array(dtype=Any), load: wp.array(dtype=Any), f0: wp.float64):
    """Per filament: exp(−F/F0) at each end, F = max(0, −f_load · n) the load against growth along the
    outward end direction n (load: the force on each bead from everything but its own backbone)."""
    f = wp.tid()
    if fs.fil_alive[f] == 0:
        return
    c = fs.fil_barbed[f]
    n = wp.normalize(to3d(x[fs.cyl_bead1[c]]) - to3d(x[fs.cyl_bead0[c]]))
    force = wp.max(wp.float64(0.0), -wp.dot(to3d(load[fs.cyl_bead1[c]]), n))
    fs.ratchet[2 * f + 1] = wp.exp(-force / f0)
    c = fs.fil_pointed[f]
    n = wp.normalize(to3d(x[fs.cyl_bead0[c]]) - to3d(x[fs.cyl_bead1[c]]))
    force = wp.max(wp.float64(0.0), -wp.dot(to3d(load[fs.cyl_bead0[c]]), n))
    fs.ratchet[2 * f] = wp.exp(-force / f0)


# ---- compaction of removed rows (warpmedyan/filament_chemistry.py compact) ----------------------------
# keep[i] = 1 for a row that stays, 0 for one that goes; the exclusive prefix sum of keep over n + 1
# entries gives each kept row its new index, and the kept count at [n].
LOST_ENDS = wp.constant(4)  # totals[LOST_ENDS]: linker and motor ends on removed cylinders


@wp.kernel
def removal_masks(alive: wp.array(dtype=wp.int32), n_fil: int, n_bead: int, keep_fil: wp.array(dtype=wp.int32),
                  keep_bead: wp.array(dtype=wp.int32), totals: wp.array(dtype=wp.int32)):
    """keep_fil[f] = 1 for a filament still alive, else 0; every bead 0 (kept_cylinders marks the kept
    ones); totals[LOST_ENDS] = 0. Over max(n_fil, n_bead, 1) threads."""
    i = wp.tid()
    if i < n_fil:
        keep_fil[i] = wp.where(alive[i] != 0, 1, 0)
    if i < n_bead:
        keep_bead[i] = 0
    if i == 0:
        totals[LOST_ENDS] = 0


@wp.kernel
def kept_cylinders(filament: wp.array(dtype=wp.int32), bead0: wp.array(dtype=wp.int32),
                   bead1: wp.array(dtype=wp.int32), keep_cyl: wp.array(dtype=wp.int32),
                   keep_bead: wp.array(dtype=wp.int32)):
    """A cylinder stays while it belongs to a filament (filament ≥ 0), and its two beads with it."""
    i = wp.tid()
    keep_cyl[i] = 0
    if filament[i] >= 0:
        keep_cyl[i] = 1
        keep_bead[bead0[i]] = 1
        keep_bead[bead1[i]] = 1


@wp.kernel
def kept_loads(bead: wp.array(dtype=wp.int32), keep_bead: wp.array(dtype=wp.int32),
               keep_load: wp.array(dtype=wp.int32)):
    """A load stays with its bead."""
    i = wp.tid()
    keep_load[i] = keep_bead[bead[i]]


@wp.kernel
def lost_ends(end_cyl: wp.array(dtype=wp.int32), keep_cyl: wp.array(dtype=wp.int32),
              totals: wp.array(dtype=wp.int32)):
    """Count the linker or motor ends bound to a cylinder that goes (there should be none)."""
    e = wp.tid()
    c = end_cyl[e]
    if c >= 0:
        if keep_cyl[c] == 0:
            wp.atomic_add(totals, LOST_ENDS, 1)


@wp.kernel
def kept_totals(index_fil: wp.array(dtype=wp.int32), n_fil: int, index_cyl: wp.array(dtype=wp.int32), n_cyl: int,
                index_bead: wp.array(dtype=wp.int32), n_bead: int, index_load: wp.array(dtype=wp.int32),
                n_load: int, totals: wp.array(dtype=wp.int32)):
    """The kept counts of filaments, cylinders, beads and loads into totals[0..3] (one thread)."""
    totals[0] = index_fil[n_fil]
    totals[1] = index_cyl[n_cyl]
    totals[2] = index_bead[n_bead]
    totals[3] = index_load[n_load]


for _vec3 in (wp.vec3f, wp.vec3d):
    wp.overload(prepare_ends, {"x": wp.array(dtype=_vec3)})
    wp.overload(assign_ends, {"x": wp.array(dtype=_vec3)})
    wp.overload(ratchet_factors, {"x": wp.array(dtype=_vec3), "load": wp.array(dtype=_vec3)})
