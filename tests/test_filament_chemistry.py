"""Filament-end chemistry against closed forms, with fixed seeds and stated statistical bounds.

Notation: N V is the number of copies per µM in the compartment volume V (N = 6.022e-7 per nm³); with
G-actin clamped at n copies, the effective concentration is c = n / (N V).
"""

import math

import numpy as np
import pytest

from warpmedyan import Scene, Simulation
from warpmedyan.chemistry import COPIES_PER_UM_NM3
from warpmedyan.filament_chemistry import FilamentChemistry
from warpmedyan.state import split_monomers

from conftest import scene_dict

PAPER = {"barbed_on": 11.6, "barbed_off": 1.4, "pointed_on": 1.3, "pointed_off": 0.8}
NONE = {"barbed_on": 0.0, "barbed_off": 0.0, "pointed_on": 0.0, "pointed_off": 0.0, "destruction": 0.0}


def straight(start, monomers):
    """A filament along +x from ``start`` with full cylinders from the pointed end."""
    m = split_monomers(monomers)
    offsets = np.concatenate([[0.0], np.cumsum(m)]) * 2.7
    return np.asarray(start, float) + offsets[:, None] * np.array([1.0, 0.0, 0.0]), m


def chemistry_sim(count, monomers, actin, box=1000.0, formin=None, device="cpu", seed=1, **sections):
    """``count`` parallel filaments in a box that is one compartment; no mechanics is run unless a
    test steps the simulation."""
    side = int(math.ceil(math.sqrt(max(count, 1))))
    filaments = [straight([50.0, 50.0 + 900.0 * (i % side) / side, 50.0 + 900.0 * (i // side) / side], monomers)
                 for i in range(count)]
    chem = {"actin": actin}
    if formin is not None:
        chem["formin"] = formin
    data = scene_dict(filaments, box=box, compartments={"size": [box] * 3}, chemistry=chem, **sections)
    return Simulation(Scene.from_dict(data), device=device, seed=seed)


def clamped_concentration(sim, c):
    """The concentration actually held by a clamped species: round(c N V) / (N V)."""
    nv = COPIES_PER_UM_NM3 * sim.grid.volume.sum()
    return round(c * nv) / nv


def check_topology(sim):
    """Every live filament is a consistent chain: links, monomer indices, full interior cylinders,
    straight beads 2.7 nm per monomer apart (no mechanics was run), every bead used once."""
    st = sim.state
    cyl = {k: st.cylinders.host(k) for k in ("bead0", "bead1", "monomers", "filament", "next", "prev", "first")}
    fil = {k: st.filaments.host(k) for k in ("pointed", "barbed", "minus", "plus", "alive")}
    x = st.bead_positions()
    assert (fil["alive"] == 1).all() and (cyl["filament"] >= 0).all()  # compacted
    seen = 0
    for f in range(st.filaments.count):
        c, prev, first, total = fil["pointed"][f], -1, fil["minus"][f], 0
        while c >= 0:
            assert cyl["filament"][c] == f and cyl["prev"][c] == prev and cyl["first"][c] == first
            n = cyl["monomers"][c]
            assert 1 <= n <= 40
            if prev >= 0 and cyl["next"][c] >= 0:
                assert n == 40
            length = np.linalg.norm(x[cyl["bead1"][c]] - x[cyl["bead0"][c]])
            assert length == pytest.approx(2.7 * n, abs=1e-6)
            if prev >= 0:
                assert cyl["bead0"][c] == cyl["bead1"][prev]
            prev, first, total, c = c, first + n, total + n, cyl["next"][c]
            seen += 1
        assert prev == fil["barbed"][f] and total == fil["plus"][f] - fil["minus"][f]
    assert seen == st.cylinders.count
    assert st.beads.count == st.cylinders.count + st.filaments.count


def actin_total(sim):
    return int(sim.copy_numbers("actin").sum() + sim.filament_lengths().sum())


@pytest.mark.parametrize("end,concentration", [("barbed", 1.0), ("barbed", 1.4 / 11.6), ("pointed", 2.0),
                                               ("pointed", 0.8 / 1.3)])
def test_single_end_grows_at_kon_c_minus_koff(device, end, concentration):
    # One end active, G-actin clamped: each filament's length is a birth–death walk with rates k_on c
    # and k_off, so over T the mean growth rate is k_on c - k_off with variance (k_on c + k_off)/T per
    # filament (Skellam). 1.4/11.6 and 0.8/1.3 are the critical concentrations: zero mean growth.
    rates = dict(NONE, **{f"{end}_on": PAPER[f"{end}_on"], f"{end}_off": PAPER[f"{end}_off"]})
    sim = chemistry_sim(50, 200, dict(rates, concentration=concentration, clamped=True), device=device, seed=3)
    c = clamped_concentration(sim, concentration)
    before = sim.state.filaments.host("plus" if end == "barbed" else "minus").copy()
    other = sim.state.filaments.host("minus" if end == "barbed" else "plus").copy()
    T, F = 20.0, 50
    for _ in range(20):
        sim.advance_chemistry(T / 20)
    after = sim.state.filaments.host("plus" if end == "barbed" else "minus")
    growth = (after - before) if end == "barbed" else (before - after)
    k_on, k_off = PAPER[f"{end}_on"], PAPER[f"{end}_off"]
    expected = k_on * c - k_off
    se = math.sqrt((k_on * c + k_off) / (T * F))
    assert growth.mean() / T == pytest.approx(expected, abs=4 * se)
    assert np.array_equal(sim.state.filaments.host("minus" if end == "barbed" else "plus"), other)
    assert sim.copy_numbers("actin")[0] == round(concentration * COPIES_PER_UM_NM3 * 1e9)  # clamped
    check_topology(sim)


def test_treadmilling_steady_state_in_a_closed_box():
    # Closed box, one compartment, F filaments far from the 2-monomer floor. G-actin is a linear
    # birth–death process: births F (k_off^B + k_off^P), deaths per copy F (k_on^B + k_on^P)/(N V), so
    # its stationary law is Poisson with mean c_ss N V, c_ss = (k_off^B + k_off^P)/(k_on^B + k_on^P)
    # = 2.2/12.9 = 0.1705 µM, and the mean barbed-end elongation rate is k_on^B c_ss - k_off^B
    # = (k_on^B k_off^P - k_on^P k_off^B)/(k_on^B + k_on^P) = 0.578 /s, equal to the pointed-end loss.
    F, T = 200, 200.0
    sim = chemistry_sim(F, 300, dict(PAPER, concentration=1.0, destruction=0.0), seed=7)
    total = actin_total(sim)
    nv = COPIES_PER_UM_NM3 * 1e9
    for _ in range(10):  # 5 s of burn-in: the relaxation time N V / (F Σk_on) is 0.23 s
        sim.advance_chemistry(0.5)
    plus0, minus0 = sim.state.filaments.host("plus").copy(), sim.state.filaments.host("minus").copy()
    g = []
    for _ in range(int(T / 0.1)):
        sim.advance_chemistry(0.1)
        g.append(sim.copy_numbers("actin")[0])
    assert actin_total(sim) == total
    g = np.array(g, dtype=float)
    c_ss = (1.4 + 0.8) / (11.6 + 1.3)
    rate = (11.6 * 0.8 - 1.3 * 1.4) / (11.6 + 1.3)
    # about T / (2 x 0.23 s) = 430 independent samples of Poisson(102.7): se of the mean 0.49 copies
    assert g.mean() == pytest.approx(c_ss * nv, abs=4 * math.sqrt(c_ss * nv / 430))
    assert g.var() / g.mean() == pytest.approx(1.0, abs=0.25)
    # elongation: Skellam noise sqrt((k_on c + k_off)/(T F)) = 0.0092 plus the shared G noise
    # 11.6/(N V) x 0.49 = 0.0095, combined 0.013
    barbed = (sim.state.filaments.host("plus") - plus0).mean() / T
    pointed = (sim.state.filaments.host("minus") - minus0).mean() / T
    assert barbed == pytest.approx(rate, abs=4 * 0.013)
    assert pointed == pytest.approx(rate, abs=4 * 0.013)
    check_topology(sim)


def test_cylinders_are_created_and_removed_at_both_ends():
    # Growth at both ends from 35 monomers adds cylinders at both ends; shrinking with no G-actin
    # removes them again, down to the 2-monomer floor (destruction off).
    grow = dict(NONE, barbed_on=11.6, pointed_on=11.6, concentration=3.0, clamped=True)
    sim = chemistry_sim(9, 35, grow, seed=2)
    for _ in range(10):
        sim.advance_chemistry(0.5)
        check_topology(sim)
    n_cyl = sim.state.cylinders.host("monomers")
    assert sim.state.cylinders.count > 2 * 9 and n_cyl.max() == 40
    shrink = dict(NONE, barbed_off=20.0, pointed_off=20.0, concentration=0.0)
    sim = chemistry_sim(9, 130, shrink, seed=4)
    total = actin_total(sim)
    for _ in range(10):
        sim.advance_chemistry(0.5)
        check_topology(sim)
        assert actin_total(sim) == total
    assert (sim.filament_lengths() == 2).all() and sim.state.cylinders.count == 9


def test_destruction_of_two_monomer_filaments_is_binomial(device):
    # 400 filaments of 2 monomers, destruction at 1 /s, nothing else: survivors after 0.5 s are
    # Binomial(400, e^-0.5); every destroyed filament returns exactly 2 G-actin.
    sim = chemistry_sim(400, 2, dict(NONE, destruction=1.0, concentration=0.0), device=device, seed=5)
    sim.advance_chemistry(0.25)
    sim.advance_chemistry(0.25)
    survivors = sim.state.filaments.count
    p = math.exp(-0.5)
    assert survivors == pytest.approx(400 * p, abs=4 * math.sqrt(400 * p * (1 - p)))
    assert sim.copy_numbers("actin").sum() == 2 * (400 - survivors)
    check_topology(sim)


def test_formin_nucleation_is_binomial(device):
    # G clamped at n copies, no dissociation: each of F0 formins nucleates independently at
    # k' n with k' = k_nu V_ref / V, so after T the nucleated count is Binomial(F0, 1 - exp(-k' n T)).
    sim = chemistry_sim(0, 2, dict(NONE, concentration=1.0, clamped=True),
                        formin={"concentration": 1.0, "nucleation": 0.005, "dissociation": 0.0}, device=device,
                        seed=9)
    f0 = int(sim.copy_numbers("formin")[0])
    n = int(sim.copy_numbers("actin")[0])
    k = 0.005 * (500.0 * 500.0 * 400.0) / 1e9
    sim.advance_chemistry(1.0)
    sim.advance_chemistry(1.0)
    p = 1 - math.exp(-k * n * 2.0)
    made = sim.state.filaments.count
    assert made == pytest.approx(f0 * p, abs=4 * math.sqrt(f0 * p * (1 - p)))
    assert made + sim.copy_numbers("formin")[0] == f0
    fil = sim.state.filaments
    assert (fil.host("formin") == 1).all() and (sim.filament_lengths() == 2).all()
    x = sim.state.bead_positions()
    assert sim.scene.boundary.wall_distance(x).min() >= sim.scene.boundary.shift
    check_topology(sim)


def test_formin_cycle_stationary_fraction():
    # A formin is free -> bound at k' n (nucleation, G clamped), bound -> free at k_fd (dissociation)
    # or at k_d (its 2-monomer filament is destroyed, releasing the formin). Formins are independent,
    # so the free count is Binomial(F0, p) with p = (k_fd + k_d)/(k_fd + k_d + k' n).
    sim = chemistry_sim(0, 2, dict(NONE, concentration=1.0, clamped=True, destruction=1.0),
                        formin={"concentration": 0.5, "nucleation": 0.005, "dissociation": 0.5}, seed=13)
    f0 = int(sim.copy_numbers("formin")[0])
    n = int(sim.copy_numbers("actin")[0])
    k = 0.005 * 0.1 * n
    p = 1.5 / (1.5 + k)
    for _ in range(10):  # relaxation rate 1.8 /s
        sim.advance_chemistry(0.5)
    free = []
    for _ in range(40):
        sim.advance_chemistry(1.0)
        free.append(sim.copy_numbers("formin")[0])
        bound = int(sim.state.filaments.host("formin").sum())
        assert free[-1] + bound == f0
    # 40 samples 1 s apart are nearly independent (correlation e^-1.8): se sqrt(F0 p (1-p) / 40 x 1.4)
    se = math.sqrt(f0 * p * (1 - p) * 1.4 / 40)
    assert np.mean(free) == pytest.approx(f0 * p, abs=4 * se)
    check_topology(sim)


def test_ratchet_factor_from_the_load_on_the_end():
    # A 1 pN force along -x on each barbed bead opposes growth: factor exp(-1/1.5) = 0.513; the pointed
    # ends carry no load (the wall is 140 nm beyond a0, where its force is cut off) and keep the bare rate.
    # With these factors held, the mean barbed growth rate is k_on c e^(-F/F0) - k_off (Skellam bound).
    # (filaments 180 nm apart: beyond the volume-exclusion cutoff, so the wall and the force are the only loads)
    F, T = 25, 40.0
    actin = dict(NONE, barbed_on=11.6, barbed_off=1.4, concentration=1.0, clamped=True)
    data = scene_dict([], box=1000.0, compartments={"size": [1000.0] * 3}, chemistry={"actin": actin})
    data["filaments"] = [{"beads": b.tolist(), "monomers": list(m), "pinned": [0],
                          "forces": [{"bead": len(b) - 1, "force": [-1.0, 0.0, 0.0]}]}
                         for b, m in (straight([150.0, 50.0 + 180.0 * (i % 5), 50.0 + 180.0 * (i // 5)], 100)
                                      for i in range(F))]
    sim = Simulation(Scene.from_dict(data), device="cpu", seed=17)
    sim.filament_chemistry.update_ratchet(sim.forcefield.load_forces(), 1.5)
    factors = sim.state.filaments.host("ratchet")
    assert factors[:, 1] == pytest.approx(math.exp(-1.0 / 1.5), rel=1e-12)
    assert factors[:, 0] == pytest.approx(1.0, abs=1e-9)
    before = sim.state.filaments.host("plus").copy()
    for _ in range(10):
        sim.advance_chemistry(T / 10)
    c = clamped_concentration(sim, 1.0)
    k_on_loaded = 11.6 * c * math.exp(-1.0 / 1.5)
    rate = (sim.state.filaments.host("plus") - before).mean() / T
    assert rate == pytest.approx(k_on_loaded - 1.4, abs=4 * math.sqrt((k_on_loaded + 1.4) / (T * F)))


def test_protocol_steps_conserve_actin_and_relax():
    # chemistry windows, minimizations and ratchet updates together on a random network with formin
    data = {"boundary": {"shape": "box", "size": [1500.0] * 3}, "compartments": {"size": [500.0] * 3},
            "random_filaments": {"count": 20, "monomers": 60},
            "chemistry": {"actin": {"concentration": 10.0, "treadmilling_factor": 2.0},
                          "formin": {"concentration": 0.1, "nucleation": 0.05}}}
    sim = Simulation(Scene.from_dict(data), device="cpu", seed=21)
    total = actin_total(sim)
    for _ in range(20):
        result = sim.step()
        assert result.converged
        assert actin_total(sim) == total
    assert sim.time == pytest.approx(0.2)
    x = sim.state.bead_positions()
    assert np.isfinite(x).all()
    ratchet = sim.state.filaments.host("ratchet")
    assert ((ratchet > 0) & (ratchet <= 1)).all()


def test_timed_events_add_and_remove_copies_at_their_time():
    # +0.5 µM formin at 0.25 s and -10 µM (more than present: clipped at zero) at 0.75 s, in 1 µm³
    data = scene_dict([], box=1000.0, compartments={"size": [500.0] * 3},
                      chemistry={"actin": dict(NONE, concentration=0.0),
                                 "formin": {"concentration": 0.2, "nucleation": 0.0, "dissociation": 0.0},
                                 "events": [{"time": 0.75, "species": "formin", "amount": -10.0},
                                            {"time": 0.25, "species": "formin", "amount": 0.5}]})
    sim = Simulation(Scene.from_dict(data), device="cpu", seed=1)
    nv = COPIES_PER_UM_NM3 * 1e9
    start = sim.copy_numbers("formin").sum()
    assert start == round(0.2 * nv)
    sim.advance_chemistry(0.2)
    assert sim.copy_numbers("formin").sum() == start
    sim.advance_chemistry(0.1)  # the window [0.2, 0.3] holds the event
    assert sim.copy_numbers("formin").sum() == start + round(0.5 * nv)
    sim.advance_chemistry(0.5)
    assert sim.copy_numbers("formin").sum() == 0


@pytest.mark.parametrize("engine", ["nrm", "tau"])
@pytest.mark.filterwarnings("ignore::warpmedyan.minimizer.ConvergenceWarning")  # 50 monomers per window into a wall
def test_extremes_zero_copies_fast_rates_and_ends_at_the_wall(engine):
    # (1) nothing at all to react: the clock advances and nothing changes
    sim = Simulation(Scene.from_dict(scene_dict([], box=1000.0, chemistry={"actin": dict(NONE, concentration=0.0)})),
                     device="cpu", seed=1, engine=engine)
    sim.advance_chemistry(0.5)
    assert sim.copy_numbers("actin").sum() == 0 and sim.time == pytest.approx(0.5)
    # (2) depolymerization at 1e3 /s at both ends over a short window: filaments stop at 2 monomers
    # and every monomer is back in solution
    sim = chemistry_sim(20, 300, dict(NONE, barbed_off=1e3, pointed_off=1e3, concentration=0.0), seed=2)
    total = actin_total(sim)
    sim.advance_chemistry(0.2)
    assert (sim.filament_lengths() == 2).all() and actin_total(sim) == total
    check_topology(sim)
    # (3) 8 filaments spanning the box, every end 2 nm from the barrier, polymerizing fast
    # (1e3 µM⁻¹s⁻¹ at clamped 5 µM) through full protocol steps: the walls load the ends (ratchet < 1)
    # until the filaments buckle; nothing becomes NaN, leaves the box or goes negative. The inner beads
    # are 1 nm off the axis: a perfectly straight rod compressed along its axis feels no sideways force
    # (an unstable equilibrium that a minimizer does not leave), and 50 nm apart the filaments do not
    # repel each other (volume_range 27 nm)
    rng = np.random.default_rng(4)
    filaments = []
    for i in range(8):
        beads, m = straight([12.0, 300.0 + 50 * i, 500.0], 361)
        beads[1:-1, 1:] += rng.normal(scale=1.0, size=(len(beads) - 2, 2))
        filaments.append((beads, m))
    data = scene_dict(filaments, box=1000.0, compartments={"size": [500.0] * 3},
                      chemistry={"engine": engine, "tau_exact_below": 0.0,  # tau: leaps, never exact windows
                                 "actin": dict(NONE, barbed_on=1e3, pointed_on=1e3, concentration=5.0, clamped=True)})
    sim = Simulation(Scene.from_dict(data), device="cpu", seed=3)
    for _ in range(3):
        sim.step()
    x = sim.state.bead_positions()
    ratchet = sim.state.filaments.host("ratchet")
    assert np.isfinite(x).all() and np.isfinite(ratchet).all()
    assert ((ratchet > 0) & (ratchet <= 1)).all() and ratchet.min() < 0.9
    assert sim.scene.boundary.wall_distance(x).min() > 0
    assert sim.copy_numbers("actin").min() >= 0


def with_one_spare_row(self):
    """FilamentChemistry.before_launch with room for one new row only, so that launches stall."""
    for group in (self.state.beads, self.state.cylinders, self.state.filaments):
        group.reserve(group.count + 1)
    self.pool = self._struct()


def test_a_window_split_by_lack_of_rows_is_bit_identical(monkeypatch):
    # growth and nucleation with arrays that have no spare rows: launches stop before each event that
    # needs a row, the host grows the arrays and continues; the stream is per window, so the result
    # must equal the run with room to spare, bit for bit
    def run(tight):
        if tight:
            monkeypatch.setattr(FilamentChemistry, "before_launch", with_one_spare_row)
        stalls = []
        original = FilamentChemistry.after_launch

        def after_launch(self, counters=None):
            stalled = original(self, counters)
            stalls.append(stalled)
            return stalled
        monkeypatch.setattr(FilamentChemistry, "after_launch", after_launch)
        sim = chemistry_sim(4, 38, dict(NONE, barbed_on=11.6, concentration=5.0, clamped=True),
                            formin={"concentration": 0.5, "nucleation": 0.5}, seed=12)
        for _ in range(5):
            sim.advance_chemistry(0.2)
        monkeypatch.undo()
        return sim, sum(stalls)

    loose, loose_stalls = run(False)
    tight, tight_stalls = run(True)
    assert tight_stalls > loose_stalls + 3
    assert np.array_equal(loose.state.bead_positions(), tight.state.bead_positions())
    assert np.array_equal(loose.state.filaments.host("plus"), tight.state.filaments.host("plus"))
    assert np.array_equal(loose.engine.events(), tight.engine.events())


def test_step_after_advance_chemistry_goes_to_the_next_window():
    sim = chemistry_sim(2, 40, dict(PAPER, concentration=1.0))
    sim.advance_chemistry(0.015)
    sim.step()
    assert sim.time == pytest.approx(0.02) and sim.windows_done == 2
    with pytest.raises(ValueError, match="backwards"):
        sim.advance_chemistry(-0.01)


def removal_scene_state(device):
    """A bound network (linkers and motors) with loads on random beads, in which some filaments free
    of linker and motor ends are destroyed and others lose their barbed-end cylinder, marked as the
    kernels mark them (cylinder filament −1, filament alive 0, the links cut)."""
    from test_binding import bound_network

    # a seed and length at which at least 3 filaments hold no linker or motor end (NMII binds most of them)
    sim = bound_network(device, compartment=500.0, filaments=40, seed=2, windows=1)
    st, rng = sim.state, np.random.default_rng(11)
    cyl = {k: st.cylinders.host(k) for k in st.cylinders.specs}
    fil = {k: st.filaments.host(k) for k in st.filaments.specs}
    held = set(np.concatenate([g.host("end_cyl").ravel() for g in (st.linkers, st.motors)]))
    free = [f for f in range(st.filaments.count) if not held & set(np.flatnonzero(cyl["filament"] == f))]
    shorten = [f for f in range(st.filaments.count) if f not in free[:3] and fil["barbed"][f] not in held
               and fil["barbed"][f] != fil["pointed"][f]]
    assert len(free) >= 3 and len(shorten) >= 3
    beads = np.concatenate([rng.choice(st.beads.count, 8, replace=False), cyl["bead0"][fil["pointed"][free[:3]]]])
    st.loads.append(bead=beads, force=rng.normal(size=(len(beads), 3)), reference=st.bead_positions()[beads])
    for f in free[:3]:  # destroyed
        cyl["filament"][cyl["filament"] == f] = -1
        fil["alive"][f] = 0
    for f in shorten[:3]:  # the barbed-end cylinder depolymerized away
        c = fil["barbed"][f]
        cyl["filament"][c], fil["barbed"][f] = -1, cyl["prev"][c]
        cyl["next"][cyl["prev"][c]] = -1
    for k in ("filament", "next"):
        st.cylinders.arrays[k][: st.cylinders.count].assign(cyl[k])
    for k in ("alive", "barbed"):
        st.filaments.arrays[k][: st.filaments.count].assign(fil[k])
    sim.filament_chemistry._removed = 6
    return sim


def test_removed_rows_are_compacted_on_the_device_as_a_host_filter_would(device):
    # the device compaction against numpy: kept rows in order, every index renumbered to the kept rows
    # (cylinder beads and filament, chain links, filament ends, loads' beads, linker and motor cylinders)
    sim = removal_scene_state(device)
    st = sim.state
    before = {name: {k: getattr(st, name).host(k) for k in getattr(st, name).specs}
              for name in ("beads", "cylinders", "filaments", "loads", "linkers", "motors")}
    cyl, fil = before["cylinders"], before["filaments"]
    keep_c, keep_f = cyl["filament"] >= 0, fil["alive"] != 0
    keep_b = np.zeros(st.beads.count, bool)
    keep_b[cyl["bead0"][keep_c]] = keep_b[cyl["bead1"][keep_c]] = True
    keep_l = keep_b[before["loads"]["bead"]]
    new_c, new_f, new_b = (np.cumsum(k) - 1 for k in (keep_c, keep_f, keep_b))
    relink = lambda a: np.where(a >= 0, new_c[np.maximum(a, 0)], -1)  # noqa: E731
    expected = {
        "beads": {k: v[keep_b] for k, v in before["beads"].items()},
        "cylinders": {**{k: v[keep_c] for k, v in cyl.items()}, "bead0": new_b[cyl["bead0"][keep_c]],
                      "bead1": new_b[cyl["bead1"][keep_c]], "filament": new_f[cyl["filament"][keep_c]],
                      "next": relink(cyl["next"][keep_c]), "prev": relink(cyl["prev"][keep_c])},
        "filaments": {**{k: v[keep_f] for k, v in fil.items()}, "pointed": new_c[fil["pointed"][keep_f]],
                      "barbed": new_c[fil["barbed"][keep_f]], "end_next": np.full((keep_f.sum(), 2), -1)},
        "loads": {**{k: v[keep_l] for k, v in before["loads"].items()},
                  "bead": new_b[before["loads"]["bead"][keep_l]]},
        "linkers": {**before["linkers"], "end_cyl": new_c[before["linkers"]["end_cyl"]]},
        "motors": {**before["motors"], "end_cyl": new_c[before["motors"]["end_cyl"]]},
    }
    assert 0 < keep_l.sum() < len(keep_l) and (~keep_c).sum() > 3
    assert sim.filament_chemistry.compact()
    for name, columns in expected.items():
        assert getattr(st, name).count == len(next(iter(columns.values()))), name
        for k, rows in columns.items():
            np.testing.assert_array_equal(getattr(st, name).host(k), rows, err_msg=f"{name}.{k}")
    counters = sim.filament_chemistry.counters.numpy()
    assert tuple(counters[:3]) == (st.beads.count, st.cylinders.count, st.filaments.count) and counters[4] == 0
    sim.step()  # the compacted network runs on


def test_a_linker_on_a_removed_cylinder_is_refused():
    sim = removal_scene_state("cpu")
    st = sim.state
    cyl = st.cylinders.host("filament")
    ends = st.linkers.host("end_cyl")
    ends[0, 0] = int(np.flatnonzero(cyl < 0)[0])
    st.linkers.end_cyl[: st.linkers.count].assign(ends)
    columns = {"beads": "x", "cylinders": "bead0", "filaments": "pointed", "loads": "bead"}
    before = {name: (getattr(st, name).count, getattr(st, name).host(k)) for name, k in columns.items()}
    with pytest.raises(RuntimeError, match="bound to a removed cylinder"):
        sim.filament_chemistry.compact()
    for name, (count, column) in before.items():  # refused before anything was changed
        assert getattr(st, name).count == count
        np.testing.assert_array_equal(getattr(st, name).host(columns[name]), column)
