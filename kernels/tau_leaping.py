"""Tau-leaping (Cao, Gillespie & Petzold 2005, 2006) over the same reaction network as the NRM.

One leap of length τ, per replica r:

1. ``leap_rates`` (one thread per channel): propensities a_j; a channel is *critical* when a reactant
   slot holds fewer than ``critical`` copies (it could exhaust it). Non-critical channels add their
   drift μ_s = Σ ν_sj a_j and spread σ²_s = Σ ν_sj² a_j to every slot s they change.
2. ``leap_size`` (one thread per replica): the Cao 2006 bound over non-clamped slots,

       τ' = min_s min( max(ε x_s / g_s, 1) / |μ_s|,  max(ε x_s / g_s, 1)² / σ²_s )

   over the slots that are reactants of some channel (g_s = 1 for a slot read only by first-order channels, 2 for second order, 2 + 1/(x_s − 1) for
   two copies of one species), halved after each rejected leap; τ'' ~ Exp(Σ_critical a_j). If τ''
   comes first, the leap ends at τ'' and exactly one critical channel, drawn ∝ a_j, fires once;
   otherwise no critical channel fires. τ never passes the end of the window.
3. ``leap_fire`` (one thread per channel): k_j ~ Poisson(a_j τ) for non-critical channels; mass-action
   channels add ν k_j to a per-slot change buffer.
4. ``leap_commit`` (one thread per replica): if any slot would go negative the leap is rejected (the
   bound halves, nothing changes); otherwise the changes are applied and the channels with filament
   actions fire their k_j events one at a time, each chosen by the current weights (so an end never
   loses monomers it lacks; firings left without a reactant or a weight are dropped and counted).

Before a window, ``events_per_leap`` (one thread per replica, after ``leap_rates``) estimates the events
the first leap would fire; warpmedyan/tau_leaping.py runs the window with the exact NRM where that is
too few to pay for a leap.

Poisson draws: inversion (exact) below a mean of 10, ``wp.poisson`` from 10 to 1e4, and above 1e4 a
normal approximation round(λ + √λ z), whose error in probability is O(λ^-1/2) ≤ 1%.
"""

from typing import Any

import warp as wp

from . import binding as bd
from . import filament_chemistry as fc
from . import reactions as kr

wp.set_module_options({"enable_backward": False})

DIRECT_POISSON_MEAN = wp.constant(wp.float64(10.0))
NORMAL_POISSON_MEAN = wp.constant(wp.float64(1.0e4))


@wp.func
def poisson_sample(rng: wp.uint32, lam: wp.float64):
    """A Poisson(λ) count and the advanced rng state (see the module docstring for the three regimes)."""
    if lam <= wp.float64(0.0):
        return int(0), rng
    if lam < DIRECT_POISSON_MEAN:
        u = wp.float64(wp.randf(rng))
        p = wp.exp(-lam)
        s = p
        k = int(0)
        while u >= s and k < 200:
            k += 1
            p = p * lam / wp.float64(k)
            s = s + p
        return k, rng
    if lam <= NORMAL_POISSON_MEAN:
        return int(wp.poisson(rng, wp.float32(lam))), rng
    z = wp.float64(wp.randn(rng))
    return int(wp.max(wp.float64(0.0), wp.round(lam + wp.sqrt(lam) * z))), rng


@wp.func
def add_slot(a: wp.array(dtype=wp.float64), base: int, s: int, v: wp.float64):
    if s >= 0:
        wp.atomic_add(a, base + s, v)


@wp.func
def add_count(a: wp.array(dtype=wp.int32), base: int, s: int, v: int):
    if s >= 0:
        wp.atomic_add(a, base + s, v)


@wp.func
def is_critical(net: kr.Network, counts: wp.array(dtype=wp.int32), j: int, cbase: int, critical: int):
    crit = bool(False)
    for i in range(3):
        s = net.r0[j]
        if i == 1:
            s = net.r1[j]
        if i == 2:
            s = -1
            if net.action[j] == fc.NUCLEATE:
                s = net.aux[j]
        if s >= 0:
            if net.clamped[s] == 0 and counts[cbase + s] < critical:
                crit = True
    return crit


@wp.kernel
def leap_rates(net: kr.Network, sc: kr.Schedule, weights: wp.array(dtype=wp.float64), critical: int,
               t_end: wp.float64, flag: wp.array(dtype=wp.int32), mu: wp.array(dtype=wp.float64),
               sigma2: wp.array(dtype=wp.float64)):
    """Thread (r, j): a_j into prop, criticality into flag, drift and spread into mu, sigma2."""
    r, j = wp.tid()
    if sc.time[r] >= t_end:
        return
    cbase = r * net.slots
    i = r * net.channels + j
    a = kr.propensity(net, sc.counts, weights, j, cbase)
    sc.prop[i] = a
    crit = is_critical(net, sc.counts, j, cbase, critical)
    flag[i] = int(crit)
    if crit or a <= wp.float64(0.0):
        return
    add_slot(mu, cbase, net.r0[j], -a)
    add_slot(mu, cbase, net.r1[j], -a)
    add_slot(mu, cbase, net.p0[j], a)
    add_slot(mu, cbase, net.p1[j], a)
    add_slot(sigma2, cbase, net.r0[j], a)
    add_slot(sigma2, cbase, net.r1[j], a)
    add_slot(sigma2, cbase, net.p0[j], a)
    add_slot(sigma2, cbase, net.p1[j], a)
    if net.action[j] == fc.NUCLEATE:
        add_slot(mu, cbase, net.aux[j], -a)
        add_slot(sigma2, cbase, net.aux[j], a)


@wp.func
def noncritical_bound(net: kr.Network, sc: kr.Schedule, order: wp.array(dtype=wp.int32), epsilon: wp.float64,
                      mu: wp.array(dtype=wp.float64), sigma2: wp.array(dtype=wp.float64), cbase: int):
    """τ' of Cao et al. 2006 (module docstring, step 2) for the replica whose slots start at cbase;
    order[s] is 1, 2 or 3 (second order in two copies of s) for g_s, and 0 for a slot no channel reads
    (Cao et al. bound only the reactant species)."""
    bound = wp.float64(kr.NEVER)
    for s in range(net.slots):
        m = wp.abs(mu[cbase + s])
        v = sigma2[cbase + s]
        if order[s] > 0 and net.clamped[s] == 0 and (m > wp.float64(0.0) or v > wp.float64(0.0)):
            x = wp.float64(sc.counts[cbase + s])
            g = wp.float64(1.0)
            if order[s] == 2:
                g = wp.float64(2.0)
            elif order[s] == 3:
                g = wp.float64(2.0) + wp.float64(1.0) / wp.max(x - wp.float64(1.0), wp.float64(1.0))
            allowed = wp.max(epsilon * x / g, wp.float64(1.0))
            if m > wp.float64(0.0):
                bound = wp.min(bound, allowed / m)
            if v > wp.float64(0.0):
                bound = wp.min(bound, allowed * allowed / v)
    return bound


@wp.kernel
def leap_size(net: kr.Network, sc: kr.Schedule, order: wp.array(dtype=wp.int32), epsilon: wp.float64,
              t_end: wp.float64, flag: wp.array(dtype=wp.int32), mu: wp.array(dtype=wp.float64),
              sigma2: wp.array(dtype=wp.float64), scale: wp.array(dtype=wp.float64),
              leap: wp.array(dtype=wp.float64), chosen: wp.array(dtype=wp.int32)):
    """Thread r: the leap length and the critical channel that fires (−1 for none)."""
    r = wp.tid()
    t = sc.time[r]
    if t >= t_end:
        return
    cbase = r * net.slots
    base = r * net.channels
    rng = sc.rng[r]
    bound = noncritical_bound(net, sc, order, epsilon, mu, sigma2, cbase)
    tau = wp.min(bound * scale[r], t_end - t)
    a_crit = wp.float64(0.0)
    for j in range(net.channels):
        if flag[base + j] != 0:
            a_crit = a_crit + sc.prop[base + j]
    pick = int(-1)
    if a_crit > wp.float64(0.0):
        w, rng = kr.waiting_time(rng, a_crit)
        if w <= tau:
            tau = w
            target = wp.float64(wp.randf(rng)) * a_crit
            acc = wp.float64(0.0)
            for j in range(net.channels):
                if flag[base + j] != 0 and sc.prop[base + j] > wp.float64(0.0):
                    acc = acc + sc.prop[base + j]
                    pick = j
                    if acc > target:
                        break
    leap[r] = tau
    chosen[r] = pick
    sc.rng[r] = rng


@wp.kernel
def events_per_leap(net: kr.Network, sc: kr.Schedule, order: wp.array(dtype=wp.int32), epsilon: wp.float64,
                    t_end: wp.float64, flag: wp.array(dtype=wp.int32), mu: wp.array(dtype=wp.float64),
                    sigma2: wp.array(dtype=wp.float64), gain: wp.array(dtype=wp.float64)):
    """Thread r, after leap_rates: the expected number of firings in the next leap,

        a0 · E[min(τ', T_c)] = a0 (1 − exp(−a_c τ')) / a_c     (a0 τ' where a_c = 0),

    with a0 = Σ_j a_j, a_c the critical channels' part of it, T_c ~ Exp(a_c) the next critical firing
    and τ' the non-critical bound (capped at the window's end). Cao, Gillespie & Petzold (2006) leave
    leaping for exact steps where a leap would fire only a few events."""
    r = wp.tid()
    t = sc.time[r]
    gain[r] = wp.float64(0.0)
    if t >= t_end:
        return
    base = r * net.channels
    a0 = wp.float64(0.0)
    a_crit = wp.float64(0.0)
    for j in range(net.channels):
        a0 = a0 + sc.prop[base + j]
        if flag[base + j] != 0:
            a_crit = a_crit + sc.prop[base + j]
    tau = wp.min(noncritical_bound(net, sc, order, epsilon, mu, sigma2, r * net.slots), t_end - t)
    if a_crit * tau > wp.float64(1.0e-12):
        gain[r] = a0 * (wp.float64(1.0) - wp.exp(-a_crit * tau)) / a_crit
    else:
        gain[r] = a0 * tau


@wp.kernel
def leap_fire(net: kr.Network, sc: kr.Schedule, t_end: wp.float64, flag: wp.array(dtype=wp.int32),
              leap: wp.array(dtype=wp.float64), chosen: wp.array(dtype=wp.int32), rng: wp.array(dtype=wp.uint32),
              fires: wp.array(dtype=wp.int32), delta: wp.array(dtype=wp.int32)):
    """Thread (r, j): k_j firings; mass-action channels add their stoichiometry × k_j to delta."""
    r, j = wp.tid()
    i = r * net.channels + j
    fires[i] = 0
    if sc.time[r] >= t_end:
        return
    k = int(0)
    if flag[i] != 0:
        if chosen[r] == j:
            k = 1
    else:
        state = rng[i]
        k, state = poisson_sample(state, sc.prop[i] * leap[r])
        rng[i] = state
    fires[i] = k
    if k > 0 and net.action[j] == 0:
        cbase = r * net.slots
        add_count(delta, cbase, net.r0[j], -k)
        add_count(delta, cbase, net.r1[j], -k)
        add_count(delta, cbase, net.p0[j], k)
        add_count(delta, cbase, net.p1[j], k)


@wp.func
def reactants_available(net: kr.Network, counts: wp.array(dtype=wp.int32), j: int, cbase: int):
    ok = bool(True)
    s0 = net.r0[j]
    s1 = net.r1[j]
    if s0 >= 0:
        if net.clamped[s0] == 0 and counts[cbase + s0] < 1:
            ok = False
    if s1 >= 0:
        need = 1
        if net.action[j] == fc.NUCLEATE:
            need = 2  # the second G-actin (aux) is the same slot
        if net.clamped[s1] == 0 and counts[cbase + s1] < need:
            ok = False
    return ok


@wp.kernel
def leap_commit(net: kr.Network, sc: kr.Schedule, fs: fc.FilamentPool, bp: bd.BindingPool, x: wp.array(dtype=Any),
                free: wp.array(dtype=Any), t_end: wp.float64, actions: wp.array(dtype=wp.int32), n_actions: int,
                fires: wp.array(dtype=wp.int32), leap: wp.array(dtype=wp.float64), delta: wp.array(dtype=wp.int32),
                mu: wp.array(dtype=wp.float64), sigma2: wp.array(dtype=wp.float64),
                scale: wp.array(dtype=wp.float64), leaps: wp.array(dtype=wp.int64),
                dropped: wp.array(dtype=wp.int64)):
    """Thread r: accept (apply changes, then the filament events one by one) or reject the leap."""
    r = wp.tid()
    t = sc.time[r]
    if t >= t_end:
        return
    cbase = r * net.slots
    base = r * net.channels
    tbase = r * kr.TOUCH
    accept = bool(True)
    for s in range(net.slots):
        if net.clamped[s] == 0 and sc.counts[cbase + s] + delta[cbase + s] < 0:
            accept = False
    if accept:
        for s in range(net.slots):
            if net.clamped[s] == 0:
                sc.counts[cbase + s] = sc.counts[cbase + s] + delta[cbase + s]
        for j in range(net.channels):
            if net.action[j] == 0:
                sc.fired[base + j] = sc.fired[base + j] + wp.int64(fires[base + j])
        rng = sc.rng[r]
        for a in range(n_actions):
            j = actions[a]
            for _ in range(fires[base + j]):
                act = net.action[j]
                if not (reactants_available(net, sc.counts, j, cbase) and fc.room(fs, act) and bd.room(bp, act)):
                    dropped[r] = dropped[r] + wp.int64(1)
                    continue
                rng, n_slots, n_comps, outcome = kr.apply_action(net, sc, fs, bp, x, free, j, t, rng, cbase, tbase)
                bd.clear_touched(bp)  # the next leap's propensities are computed afresh from the weights
                if outcome > 0:
                    sc.fired[base + j] = sc.fired[base + j] + wp.int64(1)
                elif outcome < 0:  # the weight ran out within this leap
                    dropped[r] = dropped[r] + wp.int64(1)
        sc.rng[r] = rng
        sc.time[r] = t + leap[r]
        scale[r] = wp.float64(1.0)
        leaps[r] = leaps[r] + wp.int64(1)
    else:
        scale[r] = scale[r] * wp.float64(0.5)
    for s in range(net.slots):
        delta[cbase + s] = 0
        mu[cbase + s] = wp.float64(0.0)
        sigma2[cbase + s] = wp.float64(0.0)


@wp.kernel
def reseed_channels(seed: int, channels: int, rng: wp.array(dtype=wp.uint32)):
    """rng[i] = rand_init(seed, i) for every (replica, channel) thread; seed is per window."""
    i = wp.tid()
    rng[i] = wp.rand_init(seed, i)


for _vec3, _scalar in ((wp.vec3f, wp.float32), (wp.vec3d, wp.float64)):
    wp.overload(leap_commit, {"x": wp.array(dtype=_vec3), "free": wp.array(dtype=_scalar)})


@wp.kernel
def sample_poisson(seed: int, lam: wp.float64, out: wp.array(dtype=wp.int32)):
    """out[i] ~ Poisson(λ) through :func:`poisson_sample` (used to test the sampler)."""
    i = wp.tid()
    rng = wp.rand_init(seed, i)
    k, rng = poisson_sample(rng, lam)
    out[i] = k
