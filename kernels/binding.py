"""Linker (α-actinin) and motor (NMII minifilament) chemistry on device: binding sites, the binding
candidates of a window, binding, unbinding, walking, and the force-dependent rates.

Binding sites sit on a lattice of filament monomer indices, m ≡ offset (mod spacing), spacing =
40 / sites per cylinder (MEDYAN: 4 sites, spacing 10 monomers = 27 nm), offset = spacing / 2; an
attachment at site m sits at monomer coordinate u = m + ½, i.e. at fraction (u − first)/monomers of
the cylinder holding m. A site holds at most one linker or motor end.

A pair is two sites on different filaments whose distance lies in the species' range (α-actinin
30–40 nm, NMII 175–225 nm); it belongs to the compartment holding its midpoint. Per window (after
each minimization) the host lists every existing site, sorts the sites into cells at least as wide as
the range, counts each site's partners after it in that cell order (:func:`count_partners`), and enters
each site in the compartments its pairs' midpoints can lie in (its *near sites*, sorted by compartment,
then cell order, each entry weighted by its site's partners where the site is free: the *free weights*,
summed in a Fenwick tree). No pair is stored. The binding channel of compartment c then has

    a = k · L_c · B_c      (B_c = Σ partners of c's free near sites ≥ the free pairs of c; L_c: free molecules)

and a firing draws one of the B_c candidates uniformly (:func:`pick_pair`); a candidate that is not a
pair of c, or a pair whose second site is taken, is a null event. This is exact thinning: each *free*
pair of c binds at k · L_c, as if it were its own channel. Within the window the engine keeps the free
weights as sites are taken and freed (:func:`site_free_weight`). New sites made by polymerization join
at the next window.

A bound linker or motor belongs to the compartment of its midpoint (re-assigned each window); its
unbinding rate (and a motor's walking rate per end) is fixed between minimizations by
:func:`update_rates` from the relaxed spring tension F = max(0, k (l − l0)):

    α-actinin (slip bond)      k_off exp(min(F / F_un, ln 1e6))
    NMII (parallel cluster)    N_b = min(N, ρ N + γ F);  k_unbind = β k_off / N_b · exp(−F / (N_b F0))
                               k_walk = k0 · max(0, F_s − F/N) / (F_s + F / (N ξ))   per end

(LITERATURE.md 1.4; the slip factor is capped at 1e6 so every rate stays finite; walking stops at and
past stall). A motor end walks one site toward its filament's barbed end (null if that site is taken
or is new this window); by default its rest length stays the one set at binding, so walking loads the
spring until the force–velocity law stalls it (``walking_rest_length = "reset"`` instead sets it to the
new distance after each step, the paper's wording, under which a step never loads the motor); past
the barbed end it unbinds.
A linker or motor whose site is removed (depolymerization, destruction) unbinds, and every unbound
molecule returns to its compartment.
"""

from typing import Any

import warp as wp

from . import filament_chemistry as fc

wp.set_module_options({"enable_backward": False})

FREE = wp.constant(-1)
LOST = wp.constant(-2)
LOG_SLIP_CAP = wp.constant(wp.float64(13.815510557964274))  # ln 1e6

# counters[...]
LINKERS = wp.constant(0)
MOTORS = wp.constant(1)
REMOVED_LINKERS = wp.constant(2)
REMOVED_MOTORS = wp.constant(3)
COUNTERS = 4


@wp.struct
class BindingPool:
    """Sites and binding candidates of the current window and the bound linker and motor rows."""

    spacing: wp.int32
    offset: wp.int32
    n_cyl: wp.int32  # cylinders listed when the sites were built
    n_sites: wp.int32  # sites listed (the site lists below may be longer: kept buffers)
    site_start: wp.array(dtype=wp.int32)  # (n_cyl + 1,) CSR of sites per cylinder
    site_first: wp.array(dtype=wp.int32)  # (n_cyl,) monomer index of each cylinder's first site
    site_cyl: wp.array(dtype=wp.int32)
    site_m: wp.array(dtype=wp.int32)
    occupant: wp.array(dtype=wp.int32)  # FREE, LOST, 2i (linker i) or 2i + 1 (motor i)
    site_x: wp.array(dtype=wp.vec3f)  # (sites,) positions at the start of the window (nm)
    site_fil: wp.array(dtype=wp.int32)  # (sites,) filament of each site
    # per species (l_: linkers, m_: motors): each compartment's near sites (kernels: pick_pair). Each list
    # is a run of a kept buffer that may hold both species' (warpmedyan/binding.py), from the offset named
    # after it: the species' entry e is l_near[l_entry0 + e], compartment c's start l_near_start[l_start0 + c]
    l_near: wp.array(dtype=wp.int32)  # (entries,) site indices, sorted by compartment, then cell order
    l_near_start: wp.array(dtype=wp.int32)  # (compartments + 1,) CSR starts into the species' entries
    m_near: wp.array(dtype=wp.int32)
    m_near_start: wp.array(dtype=wp.int32)
    # the candidates whose first site is free, kept as sites are taken and freed (kernels: site_free_weight)
    l_partners: wp.array(dtype=wp.int32)  # (sites,) partners after each site in cell order (count_partners)
    l_site_entries: wp.array(dtype=wp.int32)  # (sites × l_slots,) the site's entries among the species' (−1: none)
    l_fen: wp.array(dtype=wp.int64)  # (entries + 1,) Fenwick tree of the entries' free weights
    l_slots: wp.int32  # entries per site at most (0: the species does not bind)
    l_entry0: wp.int32  # offsets of the species' runs: in l_near and l_site_entries,
    l_start0: wp.int32  # in l_near_start,
    l_partner0: wp.int32  # in l_partners,
    l_fen0: wp.int32  # in l_fen,
    l_entries: wp.int32  # and its entries (its Fenwick tree has l_entries + 1 nodes)
    m_partners: wp.array(dtype=wp.int32)
    m_site_entries: wp.array(dtype=wp.int32)
    m_fen: wp.array(dtype=wp.int64)
    m_slots: wp.int32
    m_entry0: wp.int32
    m_start0: wp.int32
    m_partner0: wp.int32
    m_fen0: wp.int32
    m_entries: wp.int32
    touched: wp.array(dtype=wp.int32)  # (compartments + 1,) count, then the compartments whose pair weights changed
    touched_mark: wp.array(dtype=wp.int32)  # (compartments,) 1 for a compartment in ``touched``
    l_d2_min: wp.float64  # binding range, squared (nm²)
    l_d2_max: wp.float64
    m_d2_min: wp.float64
    m_d2_max: wp.float64
    # linkers
    l_cyl: wp.array(dtype=wp.int32)  # (2 × capacity,) flattened end_cyl
    l_frac: wp.array(dtype=wp.float64)
    l_u: wp.array(dtype=wp.float64)
    l_k: wp.array(dtype=wp.float64)
    l_rest: wp.array(dtype=wp.float64)
    l_alive: wp.array(dtype=wp.int32)
    l_comp: wp.array(dtype=wp.int32)
    l_next: wp.array(dtype=wp.int32)
    l_rate: wp.array(dtype=wp.float64)
    l_head: wp.array(dtype=wp.int32)  # (compartments,)
    # motors
    m_cyl: wp.array(dtype=wp.int32)
    m_frac: wp.array(dtype=wp.float64)
    m_u: wp.array(dtype=wp.float64)
    m_k: wp.array(dtype=wp.float64)
    m_rest: wp.array(dtype=wp.float64)
    m_alive: wp.array(dtype=wp.int32)
    m_comp: wp.array(dtype=wp.int32)
    m_next: wp.array(dtype=wp.int32)
    m_rate: wp.array(dtype=wp.float64)
    m_heads: wp.array(dtype=wp.int32)
    m_bound: wp.array(dtype=wp.float64)
    m_walk: wp.array(dtype=wp.float64)  # (2 × capacity,)
    m_head: wp.array(dtype=wp.int32)
    counters: wp.array(dtype=wp.int32)
    linker_capacity: wp.int32
    motor_capacity: wp.int32
    linker_slot0: wp.int32  # slot of the free linker species in compartment 0 (−1: none)
    motor_slot0: wp.int32
    # constants
    linker_k: wp.float64  # pN/nm
    linker_off: wp.float64  # 1/s
    linker_force: wp.float64  # F_un, pN
    motor_k_head: wp.float64  # pN/nm per bound head
    motor_off: wp.float64  # k_off per head, 1/s
    duty: wp.float64  # ρ
    beta: wp.float64
    gamma: wp.float64  # 1/pN
    xi: wp.float64
    stall: wp.float64  # F_s per head, pN
    motor_force: wp.float64  # F0, pN
    walk0: wp.float64  # k0, 1/s
    heads_min: wp.int32
    heads_max: wp.int32
    reset_rest: wp.int32  # 1: a walking step resets the rest length to the new distance; 0: keeps it


@wp.func
def floor_div(a: int, b: int):
    q = a / b
    if (a % b != 0) and ((a < 0) != (b < 0)):
        q = q - 1
    return q


@wp.func
def site_of(bp: BindingPool, c: int, m: int):
    """Index of the listed site at monomer m on cylinder c, or −1."""
    if c < 0 or c >= bp.n_cyl:
        return -1
    d = m - bp.site_first[c]
    if d < 0 or d % bp.spacing != 0:
        return -1
    k = d / bp.spacing
    if k >= bp.site_start[c + 1] - bp.site_start[c]:
        return -1
    return bp.site_start[c] + k


@wp.func
def attachment(fs: fc.FilamentPool, x: wp.array(dtype=Any), c: int, u: wp.float64):
    """Position (nm) of monomer coordinate u on cylinder c, and its fraction along the cylinder."""
    s = (u - wp.float64(fs.cyl_first[c])) / wp.float64(fs.cyl_monomers[c])
    p0 = fc.to3d(x[fs.cyl_bead0[c]])
    p1 = fc.to3d(x[fs.cyl_bead1[c]])
    return p0 + s * (p1 - p0), s


@wp.func
def add_weight(fs: fc.FilamentPool, kind: int, c: int, w: wp.float64):
    i = kind * fs.compartments + c
    fs.weights[i] = wp.float64(wp.max(wp.float64(0.0), fs.weights[i] + w))


@wp.func
def walk_rate(bp: BindingPool, heads: wp.float64, force: wp.float64):
    """k_walk per end (1/s) at spring tension F (pN) for N heads: zero at and past stall."""
    per_head = force / heads
    return bp.walk0 * wp.max(wp.float64(0.0), bp.stall - per_head) / (bp.stall + per_head / bp.xi)


@wp.func
def motor_rates(bp: BindingPool, heads: wp.float64, force: wp.float64):
    """(bound heads N_b, unbinding rate, walking rate per end) of a motor at tension F."""
    nb = wp.min(heads, bp.duty * heads + bp.gamma * force)
    unbind = bp.beta * bp.motor_off / nb * wp.exp(-force / (nb * bp.motor_force))
    return nb, unbind, walk_rate(bp, heads, force)


@wp.func
def linker_rate(bp: BindingPool, force: wp.float64):
    return bp.linker_off * wp.exp(wp.min(force / bp.linker_force, LOG_SLIP_CAP))


@wp.func
def within(p: wp.vec3f, q: wp.vec3f, d2_min: wp.float64, d2_max: wp.float64):
    """d2_min ≤ |q − p|² ≤ d2_max for float32 site positions p, q (nm): the one range test of the
    listing and the choice, and the same on every device. The float32 difference rounds the same
    everywhere; the square of a float32 is exact in float64, so the sum of squares does not depend on
    whether the compiler fuses multiply-adds (a GPU does; the CPU may, compiled for the host's own
    instruction set)."""
    d = q - p
    dx = wp.float64(d[0])
    dy = wp.float64(d[1])
    dz = wp.float64(d[2])
    d2 = dx * dx + dy * dy + dz * dz
    return d2 >= d2_min and d2 <= d2_max


@wp.func
def in_range(bp: BindingPool, motor: int, i: int, j: int):
    """Whether sites i and j lie on different filaments within the binding range of linkers (motor =
    0) or motors."""
    if bp.site_fil[j] == bp.site_fil[i]:
        return False
    if motor != 0:
        return within(bp.site_x[i], bp.site_x[j], bp.m_d2_min, bp.m_d2_max)
    return within(bp.site_x[i], bp.site_x[j], bp.l_d2_min, bp.l_d2_max)


@wp.func
def midpoint(bp: BindingPool, i: int, j: int):
    """The midpoint of sites i and j (nm), in float64: the same on every device."""
    return (wp.vec3d(bp.site_x[i]) + wp.vec3d(bp.site_x[j])) * wp.float64(0.5)


@wp.func
def near_slice(bp: BindingPool, motor: int, c: int):
    """(first entry, end entry) of compartment c's near sites."""
    if motor != 0:
        return bp.m_near_start[bp.m_start0 + c], bp.m_near_start[bp.m_start0 + c + 1]
    return bp.l_near_start[bp.l_start0 + c], bp.l_near_start[bp.l_start0 + c + 1]


@wp.func
def near_site(bp: BindingPool, motor: int, e: int):
    if motor != 0:
        return bp.m_near[bp.m_entry0 + e]
    return bp.l_near[bp.l_entry0 + e]


@wp.func
def fen_add(fen: wp.array(dtype=wp.int64), first: int, n: int, e: int, delta: wp.int64):
    """Add ``delta`` to entry e's weight in the Fenwick tree of n entries at fen[first ..] (n + 1 nodes:
    node j ≥ 1 holds the weights of entries j − lowbit(j) .. j − 1, lowbit(j) = j & −j)."""
    j = e + 1
    while j <= n:
        fen[first + j] = fen[first + j] + delta
        j = j + (j & (-j))


@wp.func
def fen_prefix(fen: wp.array(dtype=wp.int64), first: int, e: int):
    """The weights of entries 0 .. e − 1 in the Fenwick tree at fen[first ..]."""
    total = wp.int64(0)
    j = e
    while j > 0:
        total = total + fen[first + j]
        j = j - (j & (-j))
    return total


@wp.func
def fen_search(fen: wp.array(dtype=wp.int64), first: int, n: int, target: wp.int64):
    """(e, target − the weights of entries before e) for the entry e whose weight spans ``target``: the last
    e with prefix(e) ≤ target, by descent of the Fenwick tree of n entries at fen[first ..] (0 ≤ target <
    all the weights, which are ≥ 0)."""
    step = int(1)
    while step * 2 <= n:
        step = step * 2
    pos = int(0)
    rest = target
    while step > 0:
        if pos + step <= n:
            if fen[first + pos + step] <= rest:
                pos = pos + step
                rest = rest - fen[first + pos]
        step = step / 2
    return pos, rest


@wp.func
def free_before(bp: BindingPool, motor: int, e: int):
    """The free weights of the species' near entries 0 .. e − 1 (its Fenwick tree's prefix)."""
    if motor != 0:
        return fen_prefix(bp.m_fen, bp.m_fen0, e)
    return fen_prefix(bp.l_fen, bp.l_fen0, e)


@wp.func
def free_search(bp: BindingPool, motor: int, target: wp.int64):
    """:func:`fen_search` in the species' Fenwick tree."""
    if motor != 0:
        return fen_search(bp.m_fen, bp.m_fen0, bp.m_entries, target)
    return fen_search(bp.l_fen, bp.l_fen0, bp.l_entries, target)


@wp.func
def free_add(bp: BindingPool, motor: int, e: int, w: wp.int64):
    """:func:`fen_add` in the species' Fenwick tree."""
    if motor != 0:
        fen_add(bp.m_fen, bp.m_fen0, bp.m_entries, e, w)
    else:
        fen_add(bp.l_fen, bp.l_fen0, bp.l_entries, e, w)


@wp.func
def uniform_below(n: wp.int64, rng: wp.uint32):
    """(t, rng) with t uniform on 0..n − 1 (n ≥ 1): 64 random bits, rejected above the largest multiple
    of n below 2⁶⁴ so that no t is favoured."""
    span = wp.uint64(n)
    excess = (wp.uint64(0) - span) % span  # 2⁶⁴ mod n
    r = wp.uint64(0)
    while True:
        r = (wp.uint64(wp.randu(rng)) << wp.uint64(32)) | wp.uint64(wp.randu(rng))
        if excess == wp.uint64(0) or r < wp.uint64(0) - excess:
            break
    return wp.int64(r % span), rng


@wp.func
def candidates(bp: BindingPool, motor: int, c: int):
    """B_c, the binding candidates of compartment c: the partners of its near sites that are free, summed
    (their free weights, kept as sites are taken and freed: :func:`site_free_weight`)."""
    start, end = near_slice(bp, motor, c)
    return free_before(bp, motor, end) - free_before(bp, motor, start)


@wp.func
def candidate_entry(bp: BindingPool, motor: int, c: int, t: wp.int64):
    """(e, k) of candidate t of compartment c (:func:`candidate`): the entry e of its first site among
    c's near sites, by descent of the free weights' Fenwick tree, and the index k of its partner among i's."""
    start, end = near_slice(bp, motor, c)
    return free_search(bp, motor, free_before(bp, motor, start) + t)


@wp.func
def candidate_partner(bp: BindingPool, fs: fc.FilamentPool, motor: int, c: int, e: int, k: wp.int64):
    """The pair (first site, second site) of candidate (e, k) of compartment c (:func:`candidate`): the
    k-th partner in range of near site e among c's near sites after it, or −1, −1. A scan of the
    compartment's near sites: the costly part of a draw."""
    start, end = near_slice(bp, motor, c)
    i = near_site(bp, motor, e)
    for f in range(e + 1, end):
        j = near_site(bp, motor, f)
        if in_range(bp, motor, i, j):
            if k == wp.int64(0):
                if fc.compartment_of(fs, midpoint(bp, i, j)) != c:
                    return -1, -1
                return i, j
            k = k - wp.int64(1)
    return -1, -1


@wp.func
def candidate(bp: BindingPool, fs: fc.FilamentPool, motor: int, c: int, t: wp.int64):
    """Candidate t (0 ≤ t < B_c) of compartment c: (first site, second site) of a pair of c, or −1, −1.

    The candidates are (i, k) for every free near site i of c (a site within half the range's maximum,
    plus 1 nm, of c along every axis) and k < n_i, its partners in range anywhere that follow it in cell
    order (:func:`count_partners`), in the order of the near sites: i by the free weights' Fenwick tree,
    then k. Candidate (i, k) is the k-th partner of i among c's near sites after i, which are in cell
    order too; where there is none, or the pair's midpoint is not in c, it is no pair. Both sites of a
    pair of c are near sites of c, so each pair of c whose first site is free is exactly one candidate
    (one whose first site is taken cannot bind)."""
    e, k = candidate_entry(bp, motor, c, t)
    return candidate_partner(bp, fs, motor, c, e, k)


@wp.func
def pick_pair(bp: BindingPool, fs: fc.FilamentPool, motor: int, c: int, rng: wp.uint32):
    """A pair of compartment c by thinning: one of its B_c candidates uniformly (:func:`candidate`),
    as (first site, second site, rng), or sites −1 for a null event. Each pair of c whose first site is
    free is drawn with probability 1 / B_c, which makes the binding rate of each pair with both sites
    free k · L_c exactly (:func:`bind` refuses a taken second site).

    The candidates are only those whose first site is free (:func:`candidates`): where most sites are
    taken, a count over all of them made nearly every draw a null event, one that :func:`bind` refused
    for its first site. A first site found taken all the same is a null event, before its partner is
    looked for."""
    start, end = near_slice(bp, motor, c)
    before = free_before(bp, motor, start)
    total = free_before(bp, motor, end) - before  # B_c (:func:`candidates`)
    if total <= wp.int64(0):
        return -1, -1, rng
    t, rng = uniform_below(total, rng)
    e, k = free_search(bp, motor, before + t)  # :func:`candidate_entry`, its start's prefix known
    if bp.occupant[near_site(bp, motor, e)] != FREE:
        return -1, -1, rng
    i, j = candidate_partner(bp, fs, motor, c, e, k)
    return i, j, rng


@wp.func
def bind(bp: BindingPool, fs: fc.FilamentPool, x: wp.array(dtype=Any), motor: int, c: int, rng: wp.uint32):
    """Bind one molecule of compartment c to a pair of c drawn by :func:`pick_pair`; returns (bound?,
    rng). A null draw, or a pair with a site taken (or lost to depolymerization), binds nothing."""
    si, sj, rng = pick_pair(bp, fs, motor, c, rng)
    if si < 0:
        return False, rng
    if bp.occupant[si] != FREE or bp.occupant[sj] != FREE:
        return False, rng  # a null event: one of the sites is taken or gone
    ci = bp.site_cyl[si]
    cj = bp.site_cyl[sj]
    ui = wp.float64(bp.site_m[si]) + wp.float64(0.5)
    uj = wp.float64(bp.site_m[sj]) + wp.float64(0.5)
    pi, fi = attachment(fs, x, ci, ui)
    pj, fj = attachment(fs, x, cj, uj)
    rest = wp.length(pi - pj)
    if motor == 0:
        i = bp.counters[LINKERS]
        bp.counters[LINKERS] = i + 1
        bp.l_cyl[2 * i] = ci
        bp.l_cyl[2 * i + 1] = cj
        bp.l_u[2 * i] = ui
        bp.l_u[2 * i + 1] = uj
        bp.l_frac[2 * i] = fi
        bp.l_frac[2 * i + 1] = fj
        bp.l_rest[i] = rest
        bp.l_k[i] = bp.linker_k
        bp.l_alive[i] = 1
        bp.l_comp[i] = c
        bp.l_next[i] = bp.l_head[c]
        bp.l_head[c] = i
        bp.l_rate[i] = bp.linker_off
        add_weight(fs, fc.LINKER_UNBIND, c, bp.linker_off)
        bp.occupant[si] = 2 * i
        bp.occupant[sj] = 2 * i
        site_free_weight(bp, fs, si, -1)
        site_free_weight(bp, fs, sj, -1)
    else:
        i = bp.counters[MOTORS]
        bp.counters[MOTORS] = i + 1
        heads = bp.heads_min + wp.min(int(wp.randf(rng) * float(bp.heads_max - bp.heads_min + 1)),
                                      bp.heads_max - bp.heads_min)
        nb, unbind, walk = motor_rates(bp, wp.float64(heads), wp.float64(0.0))
        bp.m_cyl[2 * i] = ci
        bp.m_cyl[2 * i + 1] = cj
        bp.m_u[2 * i] = ui
        bp.m_u[2 * i + 1] = uj
        bp.m_frac[2 * i] = fi
        bp.m_frac[2 * i + 1] = fj
        bp.m_rest[i] = rest
        bp.m_heads[i] = heads
        bp.m_bound[i] = nb
        bp.m_k[i] = bp.motor_k_head * nb
        bp.m_alive[i] = 1
        bp.m_comp[i] = c
        bp.m_next[i] = bp.m_head[c]
        bp.m_head[c] = i
        bp.m_rate[i] = unbind
        bp.m_walk[2 * i] = walk
        bp.m_walk[2 * i + 1] = walk
        add_weight(fs, fc.MOTOR_UNBIND, c, unbind)
        add_weight(fs, fc.MOTOR_WALK, c, walk + walk)
        bp.occupant[si] = 2 * i + 1
        bp.occupant[sj] = 2 * i + 1
        site_free_weight(bp, fs, si, -1)
        site_free_weight(bp, fs, sj, -1)
    return True, rng


@wp.func
def touch_pairs(bp: BindingPool, c: int):
    """Record that compartment c's pair weights changed (once), for the engine to reschedule its channels."""
    if bp.touched_mark[c] == 0:
        bp.touched_mark[c] = 1
        n = bp.touched[0]
        bp.touched[1 + n] = c
        bp.touched[0] = n + 1


@wp.func
def clear_touched(bp: BindingPool):
    """Forget the compartments :func:`touch_pairs` recorded."""
    for k in range(bp.touched[0]):
        bp.touched_mark[bp.touched[1 + k]] = 0
    bp.touched[0] = 0


@wp.func
def entry_compartment(bp: BindingPool, fs: fc.FilamentPool, motor: int, e: int):
    """The compartment c whose near entries of the species (:func:`near_slice`) hold entry e, by bisection."""
    lo = int(0)
    hi = fs.compartments - 1
    while lo < hi:  # the last c whose entries start at or before e
        mid = (lo + hi + 1) / 2
        first, end = near_slice(bp, motor, mid)
        if first <= e:
            lo = mid
        else:
            hi = mid - 1
    return lo


@wp.func
def species_free_weight(bp: BindingPool, fs: fc.FilamentPool, motor: int, s: int, sign: int):
    """Add (sign = 1) or remove (sign = −1) site s's partners as the free weight of each of its entries among
    the species' near sites, in the Fenwick tree and in the pair weight of the entry's compartment."""
    slots = bp.l_slots
    kind = fc.LINKER_PAIRS
    w = wp.int64(0)
    if motor != 0:
        slots = bp.m_slots
        kind = fc.MOTOR_PAIRS
        if slots > 0:
            w = wp.int64(sign * bp.m_partners[bp.m_partner0 + s])
    elif slots > 0:
        w = wp.int64(sign * bp.l_partners[bp.l_partner0 + s])
    if w == wp.int64(0):
        return
    for q in range(slots):
        e = int(-1)
        if motor != 0:
            e = bp.m_site_entries[bp.m_entry0 + s * slots + q]
        else:
            e = bp.l_site_entries[bp.l_entry0 + s * slots + q]
        if e >= 0:
            free_add(bp, motor, e, w)
            c = entry_compartment(bp, fs, motor, e)
            add_weight(fs, kind, c, wp.float64(w))
            touch_pairs(bp, c)


@wp.func
def site_free_weight(bp: BindingPool, fs: fc.FilamentPool, s: int, sign: int):
    """Site s became free (sign = 1) or was taken or lost while free (sign = −1): its free weights, for the
    linkers and the motors both (a site holds one molecule of either)."""
    species_free_weight(bp, fs, 0, s, sign)
    species_free_weight(bp, fs, 1, s, sign)


@wp.func
def release_site(bp: BindingPool, fs: fc.FilamentPool, c: int, u: wp.float64, code: int):
    s = site_of(bp, c, int(wp.floor(u)))
    if s >= 0:
        if bp.occupant[s] == code:
            bp.occupant[s] = FREE
            site_free_weight(bp, fs, s, 1)


@wp.func
def unbind(bp: BindingPool, fs: fc.FilamentPool, motor: int, i: int):
    """Unbind linker (motor = 0) or motor i: its sites are freed and its weights removed; returns the
    slot its molecule returns to (the caller adds the copy)."""
    if motor == 0:
        c = bp.l_comp[i]
        bp.l_alive[i] = 0
        add_weight(fs, fc.LINKER_UNBIND, c, -bp.l_rate[i])
        release_site(bp, fs, bp.l_cyl[2 * i], bp.l_u[2 * i], 2 * i)
        release_site(bp, fs, bp.l_cyl[2 * i + 1], bp.l_u[2 * i + 1], 2 * i)
        bp.counters[REMOVED_LINKERS] = bp.counters[REMOVED_LINKERS] + 1
        if bp.linker_slot0 < 0:  # no α-actinin species: nothing returns to a pool
            return -1
        return bp.linker_slot0 + c
    c = bp.m_comp[i]
    bp.m_alive[i] = 0
    add_weight(fs, fc.MOTOR_UNBIND, c, -bp.m_rate[i])
    add_weight(fs, fc.MOTOR_WALK, c, -(bp.m_walk[2 * i] + bp.m_walk[2 * i + 1]))
    release_site(bp, fs, bp.m_cyl[2 * i], bp.m_u[2 * i], 2 * i + 1)
    release_site(bp, fs, bp.m_cyl[2 * i + 1], bp.m_u[2 * i + 1], 2 * i + 1)
    bp.counters[REMOVED_MOTORS] = bp.counters[REMOVED_MOTORS] + 1
    if bp.motor_slot0 < 0:
        return -1
    return bp.motor_slot0 + c


@wp.func
def select_bound(bp: BindingPool, motor: int, c: int, u: wp.float64, total: wp.float64):
    """A bound linker or motor of compartment c chosen with probability rate / total; −1 if none."""
    target = u * total
    acc = wp.float64(0.0)
    chosen = int(-1)
    i = int(-1)
    if motor != 0:
        i = bp.m_head[c]
    else:
        i = bp.l_head[c]
    while i >= 0:
        w = wp.float64(0.0)
        nxt = int(-1)
        if motor != 0:  # i is a motor row: the linker arrays may be shorter
            w = bp.m_rate[i] * wp.float64(bp.m_alive[i])
            nxt = bp.m_next[i]
        else:
            w = bp.l_rate[i] * wp.float64(bp.l_alive[i])
            nxt = bp.l_next[i]
        if w > wp.float64(0.0):
            acc = acc + w
            chosen = i
            if acc > target:
                break
        i = nxt
    return chosen


@wp.func
def select_walker(bp: BindingPool, c: int, u: wp.float64, total: wp.float64):
    """A (motor, end) of compartment c chosen with probability k_walk / total, as 2i + end; −1 if none."""
    target = u * total
    acc = wp.float64(0.0)
    chosen = int(-1)
    i = bp.m_head[c]
    while i >= 0:
        if bp.m_alive[i] != 0:
            for e in range(2):
                w = bp.m_walk[2 * i + e]
                if w > wp.float64(0.0) and acc <= target:
                    acc = acc + w
                    chosen = 2 * i + e
        if acc > target:
            i = -1
        else:
            i = bp.m_next[i]
    return chosen


@wp.func
def room(bp: BindingPool, action: int):
    """Whether a binding event of this action has a free row."""
    if action == fc.BIND_LINKER:
        return bp.counters[LINKERS] + 1 <= bp.linker_capacity
    if action == fc.BIND_MOTOR:
        return bp.counters[MOTORS] + 1 <= bp.motor_capacity
    return True


@wp.func
def walk(bp: BindingPool, fs: fc.FilamentPool, x: wp.array(dtype=Any), end: int):
    """Move motor end ``end`` (2i + e) one site toward its filament's barbed end. Returns 1 if it
    walked, 0 for a null event, −1 if it walked off the barbed end (the caller unbinds it)."""
    i = end / 2
    c = bp.m_cyl[end]
    u = bp.m_u[end]
    m = int(wp.floor(u))
    target = m + bp.spacing
    f = fs.cyl_filament[c]
    if target >= fs.fil_plus[f]:
        return -1
    nc = c
    if target >= fs.cyl_first[c] + fs.cyl_monomers[c]:
        nc = fs.cyl_next[c]
    s_new = site_of(bp, nc, target)
    if s_new < 0:
        return 0
    if bp.occupant[s_new] != FREE:
        return 0
    release_site(bp, fs, c, u, 2 * i + 1)
    bp.occupant[s_new] = 2 * i + 1
    site_free_weight(bp, fs, s_new, -1)
    nu = wp.float64(target) + wp.float64(0.5)
    bp.m_cyl[end] = nc
    bp.m_u[end] = nu
    other = end + 1 - 2 * (end % 2)
    p, s = attachment(fs, x, nc, nu)
    q, s_other = attachment(fs, x, bp.m_cyl[other], bp.m_u[other])
    bp.m_frac[end] = s
    if bp.reset_rest != 0:
        bp.m_rest[i] = wp.length(p - q)
    return 1


@wp.func
def lose_site(bp: BindingPool, fs: fc.FilamentPool, c: int, m: int):
    """Monomer m of cylinder c is gone: its site (if listed) is lost and its occupant unbound.
    Returns the slot the occupant's molecule returns to, or −1."""
    s = site_of(bp, c, m)
    if s < 0:
        return -1
    code = bp.occupant[s]
    bp.occupant[s] = LOST
    if code == FREE:
        site_free_weight(bp, fs, s, -1)
    if code < 0:
        return -1
    return unbind(bp, fs, code % 2, code / 2)


@wp.kernel
def count_sites(bp: BindingPool, fs: fc.FilamentPool, n_cyl: int, counts: wp.array(dtype=wp.int32)):
    """Sites on each live cylinder (and its first site's monomer index)."""
    c = wp.tid()
    counts[c] = 0
    if fs.cyl_filament[c] < 0:
        return
    lo = fs.cyl_first[c]
    hi = lo + fs.cyl_monomers[c]  # monomers lo <= m < hi
    first = bp.offset + bp.spacing * (floor_div(lo - bp.offset - 1, bp.spacing) + 1)
    bp.site_first[c] = first
    if first < hi:
        counts[c] = (hi - 1 - first) / bp.spacing + 1


@wp.kernel
def fill_sites(bp: BindingPool, fs: fc.FilamentPool, x: wp.array(dtype=Any)):
    """Site rows of cylinder c: cylinder, monomer, position (float32), filament."""
    c = wp.tid()
    for k in range(bp.site_start[c + 1] - bp.site_start[c]):
        s = bp.site_start[c] + k
        m = bp.site_first[c] + k * bp.spacing
        bp.site_cyl[s] = c
        bp.site_m[s] = m
        bp.occupant[s] = FREE
        bp.site_fil[s] = fs.cyl_filament[c]
        p, frac = attachment(fs, x, c, wp.float64(m) + wp.float64(0.5))
        bp.site_x[s] = wp.vec3f(p)


@wp.kernel
def mark_occupied(bp: BindingPool, motor: int, alive: wp.array(dtype=wp.int32), comp: wp.array(dtype=wp.int32),
                  cyl: wp.array(dtype=wp.int32), u: wp.array(dtype=wp.float64)):
    """Sites held by bound chemistry linkers (motor = 0) or motors (comp −1: permanent, holding none)."""
    i = wp.tid()
    if alive[i] == 0 or comp[i] < 0:
        return
    for e in range(2):
        s = site_of(bp, cyl[2 * i + e], int(wp.floor(u[2 * i + e])))
        if s >= 0:
            bp.occupant[s] = 2 * i + motor


@wp.func
def site_cell(p: wp.vec3f, width: wp.float64, dims: wp.vec3i):
    """The cell (ix, iy, iz) of a site at p (nm): ⌊p / width⌋ on each axis, clamped to the grid's
    ``dims``. Two sites less than ``width`` apart along an axis lie in one cell or in adjacent cells along
    it (the clamp keeps that)."""
    c = wp.vec3i(0, 0, 0)
    for a in range(3):
        c[a] = wp.clamp(int(wp.floor(wp.float64(p[a]) / width)), 0, dims[a] - 1)
    return c


@wp.func
def cell_index(c: wp.vec3i, dims: wp.vec3i):
    """The linear index (iz · dims_y + iy) · dims_x + ix of cell c = (ix, iy, iz): (z, y, x) order."""
    return (c[2] * dims[1] + c[1]) * dims[0] + c[0]


@wp.struct
class SiteSpecies:
    """The binding species whose near sites are listed together, in one set of launches: species s = 0 ..
    S − 1 are the linkers, then the motors, those that bind (warpmedyan/binding.py). Row s of each array
    is species s's; the ``first_`` arrays have S + 1 rows, a cumulative sum. A listing over the n sites
    has S · n rows, row s · n + i for site i as a site of species s."""

    width: wp.array(dtype=wp.float64)  # (S,) the cell width of the species' site grid (nm)
    dims: wp.array(dtype=wp.vec3i)  # (S,) its cells per axis
    first_cell: wp.array(dtype=wp.int32)  # (S + 1,) its first cell among the cells of every species
    d2_min: wp.array(dtype=wp.float64)  # (S,) the square of its range's minimum (nm²)
    d2_max: wp.array(dtype=wp.float64)  # (S,) and maximum
    reach: wp.array(dtype=wp.float64)  # (S,) half its range's maximum, plus a margin (nm)
    slots: wp.array(dtype=wp.int32)  # (S,) the compartments a site can be a near site of, at most
    first_slot: wp.array(dtype=wp.int32)  # (S + 1,) the slots of the species before: its entries start at n · first_slot


@wp.func
def replica_of(offsets: wp.array(dtype=wp.int32), replicas: int, scale: int, x: int):
    """The last replica r < ``replicas`` with scale · offsets[r] ≤ x, by bisection: the replica whose run
    of a common list (starting at scale · offsets[r]) holds x; one of an empty run never is."""
    lo = int(0)
    hi = replicas - 1
    while lo < hi:
        mid = (lo + hi + 1) / 2
        if scale * offsets[mid] <= x:
            lo = mid
        else:
            hi = mid - 1
    return lo


@wp.func
def listed_row(site0: wp.array(dtype=wp.int32), replicas: int, species: int, t: int):
    """(r, s, i, n) of row t of a listing of ``replicas`` replicas' sites (``site0``: replicas + 1 offsets,
    replica r's sites are the common sites site0[r] .. site0[r + 1] − 1, n of them): replica r's rows are
    ``species`` · site0[r] onwards, row s · n + i of them site i as a site of species s. One replica (a
    simulation's own listing) has site0 = (0, n) and rows s · n + i."""
    r = replica_of(site0, replicas, species, t)
    n = site0[r + 1] - site0[r]
    local = t - species * site0[r]
    s = local / n
    return r, s, local - s * n, n


@wp.func
def entry0(sp: SiteSpecies, site0: wp.array(dtype=wp.int32), r: int):
    """The first common entry (or slot) of replica r: first_slot[S] · site0[r], S the species listed."""
    return sp.first_slot[sp.slots.shape[0]] * site0[r]


@wp.func
def entry_replica(sp: SiteSpecies, site0: wp.array(dtype=wp.int32), replicas: int, e: int):
    """The replica r of common entry (or slot) e: entry0(r) ≤ e < entry0(r + 1)."""
    return replica_of(site0, replicas, sp.first_slot[sp.slots.shape[0]], e)


@wp.func
def replica_keys(sp: SiteSpecies, site0: wp.array(dtype=wp.int32), r: int, comps: int):
    """The first near-entry key of replica r: (compartments + 1) · S · site0[r] (``near_entries``)."""
    return wp.int64(comps + 1) * wp.int64(sp.slots.shape[0]) * wp.int64(site0[r])


@wp.kernel
def cell_keys(points: wp.array(dtype=wp.vec3f), sp: SiteSpecies, site0: wp.array(dtype=wp.int32), replicas: int,
              rows: int, keys: wp.array(dtype=wp.int32), order: wp.array(dtype=wp.int32),
              cell_start: wp.array(dtype=wp.int32), cell_end: wp.array(dtype=wp.int32)):
    """Row t < ``rows`` (:func:`listed_row`: replica r, species s, site i): site i's cell (:func:`site_cell`) in
    species s's grid as keys[t], its :func:`cell_index` after the cells of the species before and of the
    replicas before (r · total cells), so that replicas and species sort apart, and order[t] = t, for the
    sort into cell order. Thread t below the cells of all replicas also zeroes cell_start[t] and
    cell_end[t], so that a cell ``cell_ranges`` does not reach is empty (launched over both counts)."""
    t = wp.tid()
    if t < cell_start.shape[0]:
        cell_start[t] = 0
        cell_end[t] = 0
    if t >= rows:
        return
    species = sp.slots.shape[0]
    r, s, i, n = listed_row(site0, replicas, species, t)
    dims = sp.dims[s]
    cell = cell_index(site_cell(points[site0[r] + i], sp.width[s], dims), dims)
    keys[t] = r * sp.first_cell[species] + sp.first_cell[s] + cell
    order[t] = t


@wp.kernel
def cell_ranges(keys: wp.array(dtype=wp.int32), rows: int, site0: wp.array(dtype=wp.int32), replicas: int,
                sp: SiteSpecies, order: wp.array(dtype=wp.int32), points: wp.array(dtype=wp.vec3f),
                site_fil: wp.array(dtype=wp.int32), cell_start: wp.array(dtype=wp.int32),
                cell_end: wp.array(dtype=wp.int32), sorted_x: wp.array(dtype=wp.vec3f),
                sorted_fil: wp.array(dtype=wp.int32), rank: wp.array(dtype=wp.int32)):
    """Entry k of the ``rows`` rows sorted by cell (then row): cell_start and cell_end of its cell where it
    is the first or the last of it (both zeroed by ``cell_keys``, so that an empty cell is empty), its
    site's position and filament in cell order, and rank[row] = its place in its replica's species' cell
    order, k − (S · site0[r] + s · n) (replica r's species s's rows are those entries, its cells after the
    others')."""
    k = wp.tid()
    t = order[k]
    r, s, i, n = listed_row(site0, replicas, sp.slots.shape[0], t)
    rank[t] = k - (sp.slots.shape[0] * site0[r] + s * n)
    key = keys[k]
    if k == 0:
        cell_start[key] = k
    elif keys[k - 1] != key:
        cell_start[key] = k
    if k == rows - 1:
        cell_end[key] = k + 1
    elif keys[k + 1] != key:
        cell_end[key] = k + 1
    sorted_x[k] = points[site0[r] + i]
    sorted_fil[k] = site_fil[site0[r] + i]


@wp.kernel
def count_partners(keys: wp.array(dtype=wp.int32), cell_start: wp.array(dtype=wp.int32),
                   cell_end: wp.array(dtype=wp.int32), order: wp.array(dtype=wp.int32),
                   sorted_x: wp.array(dtype=wp.vec3f), sorted_fil: wp.array(dtype=wp.int32), sp: SiteSpecies,
                   site0: wp.array(dtype=wp.int32), replicas: int, partners: wp.array(dtype=wp.int32)):
    """partners[row] = the partners of the row's site i (as a site of species s, in replica r) that follow
    it in that species' cell order: the sites j of its replica on other filaments in range of i (the test
    of :func:`within`) with rank[j's row] > rank[i's row] (``cell_ranges``). Thread k takes the k-th row in
    cell order, in the cell of its sorted key. A cell is wider than the range, so i's partners lie in its
    own cell and the 26 around it; those that follow it are the sites after it in its own cell and every
    site of the 13 cells after its own in (z, y, x) order, whose indices are the larger. Each pair is met
    once, by the thread of its first site."""
    k = wp.tid()
    r, s, i, n = listed_row(site0, replicas, sp.slots.shape[0], order[k])
    dims = sp.dims[s]
    base = r * sp.first_cell[sp.slots.shape[0]] + sp.first_cell[s]
    d2_min = sp.d2_min[s]
    d2_max = sp.d2_max[s]
    p = sorted_x[k]
    f = sorted_fil[k]
    key = keys[k] - base
    c = wp.vec3i(key % dims[0], (key / dims[0]) % dims[1], key / (dims[0] * dims[1]))
    count = int(0)
    for dz in range(-1, 2):
        for dy in range(-1, 2):
            for dx in range(-1, 2):
                after = dz > 0 or (dz == 0 and (dy > 0 or (dy == 0 and dx >= 0)))
                nx = c[0] + dx
                ny = c[1] + dy
                nz = c[2] + dz
                inside = nx >= 0 and nx < dims[0] and ny >= 0 and ny < dims[1] and nz >= 0 and nz < dims[2]
                if after and inside:
                    cell = base + cell_index(wp.vec3i(nx, ny, nz), dims)
                    first = cell_start[cell]
                    if dx == 0 and dy == 0 and dz == 0:
                        first = k + 1
                    for m in range(first, cell_end[cell]):
                        if sorted_fil[m] != f:
                            if within(p, sorted_x[m], d2_min, d2_max):
                                count += 1
    partners[order[k]] = count


@wp.kernel
def near_entries(fs: fc.FilamentPool, points: wp.array(dtype=wp.vec3f), sp: SiteSpecies,
                 site0: wp.array(dtype=wp.int32), replicas: int, rank: wp.array(dtype=wp.int32),
                 keys: wp.array(dtype=wp.int64), slots_of: wp.array(dtype=wp.int32)):
    """Row t (:func:`listed_row`: replica r, species s, site i of its n): the compartments site i is a near
    site of for species s, those holding a point within the species' ``reach`` of it along every axis
    (half the range's maximum, plus a margin), where the midpoint of any of its pairs lies, each once.
    Its slots are u = entry0(r) + n · first_slot[s] + i · slots[s] + q; slot q gets the key K_r + b_s +
    c · n + rank[t], with b_s = s · (compartments + 1) · n (so the species sort apart) and K_r the
    replica's first key (:func:`replica_keys`, so the replicas sort apart); unused slots get the key K_r +
    b_s + compartments · n, past every compartment of the species. Every slot gets slots_of[u] = u, which
    the sort carries along (``entry_sites``). A site without partners after it is entered too: it may be
    the second site of a pair. ``fs`` gives the compartments (every replica's grid is the same)."""
    t = wp.tid()
    r, s, i, n = listed_row(site0, replicas, sp.slots.shape[0], t)
    slots = sp.slots[s]
    first = entry0(sp, site0, r) + n * sp.first_slot[s] + i * slots
    comps = wp.int64(fs.compartments)
    block = replica_keys(sp, site0, r, fs.compartments) + wp.int64(s) * (comps + wp.int64(1)) * wp.int64(n)
    for q in range(slots):
        keys[first + q] = block + comps * wp.int64(n)
        slots_of[first + q] = first + q
    p = wp.vec3d(points[site0[r] + i])
    reach = sp.reach[s]
    g = fs.grid_shape
    lo = wp.vec3i(0, 0, 0)
    hi = wp.vec3i(0, 0, 0)
    for a in range(3):
        lo[a] = wp.clamp(int(wp.floor((p[a] - reach) / fs.grid_size[a])), 0, g[a] - 1)
        hi[a] = wp.clamp(int(wp.floor((p[a] + reach) / fs.grid_size[a])), 0, g[a] - 1)
    used = int(0)
    for ix in range(lo[0], hi[0] + 1):
        for iy in range(lo[1], hi[1] + 1):
            for iz in range(lo[2], hi[2] + 1):
                key = block + wp.int64(fs.home[(ix * g[1] + iy) * g[2] + iz]) * wp.int64(n) + wp.int64(rank[t])
                seen = int(0)
                for q in range(used):
                    if keys[first + q] == key:
                        seen = 1
                if seen == 0 and used < slots:
                    keys[first + used] = key
                    used += 1


@wp.kernel
def compartment_starts(keys: wp.array(dtype=wp.int64), entries: int, site0: wp.array(dtype=wp.int32),
                       comps: int, sp: SiteSpecies, start: wp.array(dtype=wp.int32)):
    """Row r · S · (comps + 1) + s · (comps + 1) + c, for c = 0..comps: the first of the ``entries`` sorted
    entries with key ≥ K_r + b_s + c · n (``near_entries``), counted from the first entry of replica r's
    species s, entry0(r) + n · first_slot[s]."""
    t = wp.tid()
    per = sp.slots.shape[0] * (comps + 1)
    r = t / per
    s = (t - r * per) / (comps + 1)
    c = t - r * per - s * (comps + 1)
    n = site0[r + 1] - site0[r]
    bound = replica_keys(sp, site0, r, comps) + (wp.int64(s) * wp.int64(comps + 1) + wp.int64(c)) * wp.int64(n)
    start[t] = fc.lower_bound(keys, entries, bound) - (entry0(sp, site0, r) + n * sp.first_slot[s])


@wp.func
def entry_species(sp: SiteSpecies, n: int, e: int):
    """The species s of a replica's entry (or unsorted slot) e, counted from its first, for its n sites:
    n · first_slot[s] ≤ e < n · first_slot[s + 1]."""
    s = int(0)
    while s + 1 < sp.slots.shape[0] and e >= n * sp.first_slot[s + 1]:
        s += 1
    return s


@wp.kernel
def entry_partners(sites: wp.array(dtype=wp.int32), partners: wp.array(dtype=wp.int32),
                   occupant: wp.array(dtype=wp.int32), sp: SiteSpecies, site0: wp.array(dtype=wp.int32),
                   replicas: int, out: wp.array(dtype=wp.int64)):
    """out[e] = common entry e's free weight: the partners of its site (of its replica r) as a site of the
    entry's species where the site is free, else 0 (0 for an unused entry), for the cumulative sum."""
    e = wp.tid()
    r = entry_replica(sp, site0, replicas, e)
    n = site0[r + 1] - site0[r]
    s = entry_species(sp, n, e - entry0(sp, site0, r))
    out[e] = wp.int64(0)
    i = sites[e]
    if i >= 0:
        if occupant[site0[r] + i] == FREE:
            out[e] = wp.int64(partners[sp.slots.shape[0] * site0[r] + s * n + i])


@wp.kernel
def fenwick_build(cum: wp.array(dtype=wp.int64), sp: SiteSpecies, site0: wp.array(dtype=wp.int32), replicas: int,
                  fen: wp.array(dtype=wp.int64)):
    """Each replica's species' Fenwick tree of its entries' free weights from their cumulative sum ``cum``
    (common entries + 1): replica r's trees are fen[entry0(r) + S · r ..], species s's tree n · first_slot[s]
    + s on from there (its entries + 1 long), node j = cum[j] − cum[j − lowbit(j)] of the species' own entries."""
    e = wp.tid()
    r = entry_replica(sp, site0, replicas, e)
    n = site0[r + 1] - site0[r]
    e0 = entry0(sp, site0, r)
    s = entry_species(sp, n, e - e0)
    first = n * sp.first_slot[s]
    j = e - e0 - first + 1
    tree = e0 + sp.slots.shape[0] * r + first + s
    if j == 1:
        fen[tree] = wp.int64(0)
    fen[tree + j] = cum[e + 1] - cum[e + 1 - (j & (-j))]


@wp.kernel
def entry_sites(keys: wp.array(dtype=wp.int64), slots_of: wp.array(dtype=wp.int32), sp: SiteSpecies,
                site0: wp.array(dtype=wp.int32), replicas: int, comps: int,
                sites: wp.array(dtype=wp.int32), site_entries: wp.array(dtype=wp.int32)):
    """Sorted entry e, from slot u = slots_of[e] = entry0(r) + n · first_slot[s] + i · slots[s] + q
    (``near_entries``): its site i (of its replica r), and site_entries[u] = e's place among replica r's
    species s's entries; −1 for both where the slot is unused (its key past every compartment). Replica r's
    entries sort into entry0(r) .. entry0(r + 1) − 1: its keys lie between K_r and K_{r + 1}."""
    e = wp.tid()
    u = slots_of[e]
    r = entry_replica(sp, site0, replicas, u)
    n = site0[r + 1] - site0[r]
    e0 = entry0(sp, site0, r)
    local = u - e0
    s = entry_species(sp, n, local)
    first = n * sp.first_slot[s]
    past = replica_keys(sp, site0, r, comps) + (wp.int64(s) * wp.int64(comps + 1) + wp.int64(comps)) * wp.int64(n)
    sites[e] = -1
    site_entries[u] = -1
    if keys[e] < past:
        sites[e] = (local - first) / sp.slots[s]
        site_entries[u] = e - e0 - first


@wp.func
def midpoint_compartment(fs: fc.FilamentPool, x: wp.array(dtype=Any), cyl: wp.array(dtype=wp.int32),
                         u: wp.array(dtype=wp.float64), i: int):
    """Compartment holding the midpoint of the two attachments of row i."""
    p, s = attachment(fs, x, cyl[2 * i], u[2 * i])
    q, t = attachment(fs, x, cyl[2 * i + 1], u[2 * i + 1])
    return fc.compartment_of(fs, (p + q) * wp.float64(0.5))


@wp.kernel
def prepare_bound(bp: BindingPool, fs: fc.FilamentPool, x: wp.array(dtype=Any), n_linkers: int, n_motors: int):
    """One thread: assign bound chemistry linkers and motors to the compartment of their midpoint,
    rebuild the lists and the unbinding and walking weights; the pair weights are the candidates B_c."""
    for c in range(fs.compartments):
        bp.l_head[c] = -1
        bp.m_head[c] = -1
        for kind in range(fc.LINKER_PAIRS, fc.KINDS):
            fs.weights[kind * fs.compartments + c] = wp.float64(0.0)
        fs.weights[fc.LINKER_PAIRS * fs.compartments + c] = wp.float64(candidates(bp, 0, c))
        fs.weights[fc.MOTOR_PAIRS * fs.compartments + c] = wp.float64(candidates(bp, 1, c))
    for k in range(n_linkers):
        i = n_linkers - 1 - k
        if bp.l_alive[i] != 0 and bp.l_comp[i] >= 0:
            c = midpoint_compartment(fs, x, bp.l_cyl, bp.l_u, i)
            bp.l_comp[i] = c
            bp.l_next[i] = bp.l_head[c]
            bp.l_head[c] = i
            add_weight(fs, fc.LINKER_UNBIND, c, bp.l_rate[i])
    for k in range(n_motors):
        i = n_motors - 1 - k
        if bp.m_alive[i] != 0 and bp.m_comp[i] >= 0:
            c = midpoint_compartment(fs, x, bp.m_cyl, bp.m_u, i)
            bp.m_comp[i] = c
            bp.m_next[i] = bp.m_head[c]
            bp.m_head[c] = i
            add_weight(fs, fc.MOTOR_UNBIND, c, bp.m_rate[i])
            add_weight(fs, fc.MOTOR_WALK, c, bp.m_walk[2 * i] + bp.m_walk[2 * i + 1])


@wp.kernel
def assign_bound(bp: BindingPool, fs: fc.FilamentPool, x: wp.array(dtype=Any), n_linkers: int, n_motors: int,
                 compartments: int, keys: wp.array(dtype=wp.int64), rows: wp.array(dtype=wp.int32)):
    """One thread per row up to max(n_linkers, n_motors): the compartment c of each bound chemistry linker's
    and motor's midpoint, the first half of ``prepare_bound`` split for a GPU (``link_bound`` is the
    second), and the rows' sort keys, both groups in one list of N = n_linkers + n_motors: linker i at
    i with key c·N + i, motor i at n_linkers + i with key (compartments + 1 + c)·N + n_linkers + i, where
    c = compartments for a row that is not a bound chemistry row (after every compartment of its group);
    rows[·] = i. Sorted, the linkers come first, each compartment's rows in row order, then the motors."""
    i = wp.tid()
    total = wp.int64(n_linkers + n_motors)
    if i < n_linkers:
        c = compartments
        if bp.l_alive[i] != 0 and bp.l_comp[i] >= 0:
            bp.l_comp[i] = midpoint_compartment(fs, x, bp.l_cyl, bp.l_u, i)
            if bp.l_comp[i] >= 0:
                c = bp.l_comp[i]
        keys[i] = wp.int64(c) * total + wp.int64(i)
        rows[i] = i
    if i < n_motors:
        c = compartments
        if bp.m_alive[i] != 0 and bp.m_comp[i] >= 0:
            bp.m_comp[i] = midpoint_compartment(fs, x, bp.m_cyl, bp.m_u, i)
            if bp.m_comp[i] >= 0:
                c = bp.m_comp[i]
        keys[n_linkers + i] = wp.int64(compartments + 1 + c) * total + wp.int64(n_linkers + i)
        rows[n_linkers + i] = i


@wp.kernel
def link_bound(bp: BindingPool, fs: fc.FilamentPool, keys: wp.array(dtype=wp.int64), rows: wp.array(dtype=wp.int32),
               n_linkers: int, n_motors: int):
    """One thread per compartment c: its lists of bound linkers and motors and their weights, walking its
    rows of ``assign_bound``'s sorted keys from the last, in the order ``prepare_bound`` does, so that
    lists and sums are the same, bit for bit. The rows are found by bisection: each thread walks only its own."""
    c = wp.tid()
    for kind in range(fc.LINKER_PAIRS, fc.KINDS):
        fs.weights[kind * fs.compartments + c] = wp.float64(0.0)
    fs.weights[fc.LINKER_PAIRS * fs.compartments + c] = wp.float64(candidates(bp, 0, c))
    fs.weights[fc.MOTOR_PAIRS * fs.compartments + c] = wp.float64(candidates(bp, 1, c))
    n = n_linkers + n_motors
    total = wp.int64(n)
    first = fc.lower_bound(keys, n, wp.int64(c) * total)
    last = fc.lower_bound(keys, n, wp.int64(c + 1) * total)
    head = int(-1)
    for k in range(last - first):
        i = rows[last - 1 - k]
        bp.l_next[i] = head
        head = i
        add_weight(fs, fc.LINKER_UNBIND, c, bp.l_rate[i])
    bp.l_head[c] = head
    motors = fs.compartments + 1  # the motors' buckets follow the linkers' (assign_bound)
    first = fc.lower_bound(keys, n, wp.int64(motors + c) * total)
    last = fc.lower_bound(keys, n, wp.int64(motors + c + 1) * total)
    head = int(-1)
    for k in range(last - first):
        i = rows[last - 1 - k]
        bp.m_next[i] = head
        head = i
        add_weight(fs, fc.MOTOR_UNBIND, c, bp.m_rate[i])
        add_weight(fs, fc.MOTOR_WALK, c, bp.m_walk[2 * i] + bp.m_walk[2 * i + 1])
    bp.m_head[c] = head


@wp.kernel
def refresh_attachments(fs: fc.FilamentPool, cyl: wp.array(dtype=wp.int32), u: wp.array(dtype=wp.float64),
                        frac: wp.array(dtype=wp.float64), alive: wp.array(dtype=wp.int32),
                        removed: wp.array(dtype=wp.int32), slot: int):
    """After chemistry: each attachment's fraction along its (possibly grown or shrunk) cylinder; a
    permanent spring whose monomer is gone detaches (chemistry springs were unbound when their site
    went). removed[slot] counts the detached ones."""
    i = wp.tid()
    if alive[i] == 0:
        return
    for e in range(2):
        c = cyl[2 * i + e]
        lo = wp.float64(fs.cyl_first[c])
        n = wp.float64(fs.cyl_monomers[c])
        if fs.cyl_filament[c] < 0 or u[2 * i + e] < lo or u[2 * i + e] > lo + n:
            alive[i] = 0
            wp.atomic_add(removed, slot, 1)
            return
        frac[2 * i + e] = (u[2 * i + e] - lo) / n


@wp.kernel
def update_rates(bp: BindingPool, fs: fc.FilamentPool, x: wp.array(dtype=Any), motor: int):
    """From the relaxed positions: tension F = max(0, k (l − l0)), then the slip-bond unbinding rate of
    a linker, or a motor's bound heads, stiffness, catch-bond unbinding and walking rates."""
    i = wp.tid()
    if motor == 0:
        if bp.l_alive[i] == 0 or bp.l_comp[i] < 0:
            return
        p, s = attachment(fs, x, bp.l_cyl[2 * i], bp.l_u[2 * i])
        q, t = attachment(fs, x, bp.l_cyl[2 * i + 1], bp.l_u[2 * i + 1])
        force = wp.max(wp.float64(0.0), bp.l_k[i] * (wp.length(p - q) - bp.l_rest[i]))
        bp.l_rate[i] = linker_rate(bp, force)
        return
    if bp.m_alive[i] == 0 or bp.m_comp[i] < 0:
        return
    p, s = attachment(fs, x, bp.m_cyl[2 * i], bp.m_u[2 * i])
    q, t = attachment(fs, x, bp.m_cyl[2 * i + 1], bp.m_u[2 * i + 1])
    force = wp.max(wp.float64(0.0), bp.m_k[i] * (wp.length(p - q) - bp.m_rest[i]))
    nb, unbind_rate, walk_rate_end = motor_rates(bp, wp.float64(bp.m_heads[i]), force)
    bp.m_bound[i] = nb
    bp.m_k[i] = bp.motor_k_head * nb
    bp.m_rate[i] = unbind_rate
    bp.m_walk[2 * i] = walk_rate_end
    bp.m_walk[2 * i + 1] = walk_rate_end


@wp.kernel
def rate_laws(bp: BindingPool, heads: wp.array(dtype=wp.float64), force: wp.array(dtype=wp.float64),
              out: wp.array2d(dtype=wp.float64)):
    """Rate laws at given (heads, F), for tests: linker unbinding, motor N_b, unbinding, walking."""
    i = wp.tid()
    nb, unbind_rate, walk_rate_end = motor_rates(bp, heads[i], force[i])
    out[i, 0] = linker_rate(bp, force[i])
    out[i, 1] = nb
    out[i, 2] = unbind_rate
    out[i, 3] = walk_rate_end


for _vec3 in (wp.vec3f, wp.vec3d):
    for _kernel in (fill_sites, prepare_bound, assign_bound, update_rates):
        wp.overload(_kernel, {"x": wp.array(dtype=_vec3)})
