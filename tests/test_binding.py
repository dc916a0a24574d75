"""Linker and motor chemistry: binding range and partners, rest lengths, the binding propensity against
a two-state closed form, unbinding when a site disappears, walking toward the barbed end, the rate
laws at zero and large force, and array bounds when motors outnumber linkers."""

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import warp as wp

from conftest import scene_dict
from test_filament_chemistry import NONE, straight

from warpmedyan import Scene, Simulation
from warpmedyan.binding import empty_binding_pool
from warpmedyan.kernels import binding as kb
from warpmedyan.kernels import filament_chemistry as kfc


def pair_scene(pairs, separation, monomers=10, actin=None, linkers=None, motors=None, box=1000.0):
    """``pairs`` pairs of parallel filaments along x, ``separation`` nm apart within a pair and 100 nm
    between pairs, in a box that is one compartment."""
    filaments = []
    for p in range(pairs):
        y, z = 100.0 + 100.0 * (p % 8), 100.0 + 100.0 * (p // 8)
        filaments.append(straight([200.0, y, z], monomers))
        filaments.append(straight([200.0, y + separation, z], monomers))
    chem = {"actin": actin or dict(NONE, concentration=0.0)}
    if linkers is not None:
        chem["alpha_actinin"] = linkers
    if motors is not None:
        chem["myosin"] = motors
    data = scene_dict(filaments, box=box, compartments={"size": [box] * 3}, chemistry=chem)
    return Scene.from_dict(data)


def attachment_points(sim, group):
    """(n, 2, 3) attachment positions of a linker or motor group, from cylinders and fractions."""
    st = sim.state
    x = st.bead_positions()
    b0, b1 = st.cylinders.host("bead0"), st.cylinders.host("bead1")
    cyl, frac = group.host("end_cyl"), group.host("end_frac")
    return (1 - frac[..., None]) * x[b0[cyl]] + frac[..., None] * x[b1[cyl]]


def test_linkers_bind_in_range_between_different_filaments(device):
    # 3 pairs of filaments of 60 monomers (6 sites each) 35 nm apart: sites of a pair at the same x are
    # 35 nm apart (in range), sites one lattice step apart are sqrt(35² + 27²) = 44 nm (out of range),
    # so every bound linker joins two filaments of one pair at the same lattice site.
    scene = pair_scene(3, 35.0, monomers=60, linkers={"concentration": 2.0, "binding": 5.0, "unbinding": 0.01})
    sim = Simulation(scene, device=device, seed=3)
    for _ in range(20):
        sim.advance_chemistry(0.1)
    lk = sim.state.linkers
    assert lk.count > 6
    fil = sim.state.cylinders.host("filament")[lk.host("end_cyl")]
    assert (fil[:, 0] != fil[:, 1]).all() and (fil[:, 0] // 2 == fil[:, 1] // 2).all()
    ends = attachment_points(sim, lk)
    distance = np.linalg.norm(ends[:, 0] - ends[:, 1], axis=1)
    assert distance == pytest.approx(35.0, abs=1e-9)
    assert lk.host("rest_length") == pytest.approx(distance, abs=1e-9)  # rest length = distance at binding
    m = lk.host("end_monomer")
    assert (m[:, 0] == m[:, 1]).all() and ((m - 0.5 - 5) % 10 == 0).all()  # on the site lattice
    # at most one linker per site, and molecules are conserved
    keys = {(int(f), float(u)) for row_f, row_u in zip(fil, m) for f, u in zip(row_f, row_u)}
    assert len(keys) == 2 * lk.count
    assert lk.count + sim.copy_numbers("alpha_actinin").sum() == round(2.0 * 6.02214076e-7 * 1e9)


@pytest.mark.parametrize("engine", ["nrm", "tau"])
def test_binding_occupancy_is_the_two_state_closed_form(engine):
    # 20 isolated pairs of single sites (filaments of 10 monomers, 35 nm apart). A pair is unbound ->
    # bound at a = k_on/(N V) · L (L = all copies while it is unbound) and bound -> unbound at k_off, so
    # it is bound with probability a / (a + k_off); with 1 µM in 1 µm³, a = k_on · 1 µM = 0.7 /s and
    # k_off = 0.3 /s give 0.7. Samples 0.5 s apart over 400 s (relaxation time 1 s): about 20 x 200
    # independent pair states, standard error 0.007. With tau-leaping, a leap here would fire a few
    # events, so every window runs with the exact NRM and the same bound holds.
    scene = pair_scene(20, 35.0, linkers={"concentration": 1.0, "binding": 0.7, "unbinding": 0.3})
    sim = Simulation(scene, device="cpu", seed=5, engine=engine)
    copies = sim.copy_numbers("alpha_actinin").sum()
    a = 0.7 * copies / (6.02214076e-7 * 1e9)
    for _ in range(10):
        sim.advance_chemistry(0.5)
    bound = []
    for _ in range(800):
        sim.advance_chemistry(0.5)
        bound.append(sim.state.linkers.count)
        assert sim.state.linkers.count + sim.copy_numbers("alpha_actinin").sum() == copies
    p = a / (a + 0.3)
    assert np.mean(bound) / 20 == pytest.approx(p, abs=4 * 0.007)
    if engine == "tau":
        assert sim.engine.exact_windows == 810 and sim.engine.leaps().sum() == 0


def test_a_vanishing_site_unbinds_its_linker():
    # bind linkers to pairs of 10-monomer filaments, then shrink them from the pointed end with no
    # G-actin: the site at monomer 5 goes, every linker unbinds and returns to solution
    linkers = {"concentration": 1.0, "binding": 50.0, "unbinding": 1e-6}
    scene = pair_scene(10, 35.0, linkers=linkers)
    sim = Simulation(scene, device="cpu", seed=8)
    sim.advance_chemistry(0.5)
    assert sim.state.linkers.count >= 8
    shrink = pair_scene(10, 35.0, linkers=linkers, actin=dict(NONE, pointed_off=5.0, concentration=0.0))
    sim2 = Simulation(shrink, device="cpu", seed=8)
    copies = sim2.copy_numbers("alpha_actinin").sum()
    bound_max = 0
    for _ in range(40):
        sim2.advance_chemistry(0.1)
        bound_max = max(bound_max, sim2.state.linkers.count)
        assert sim2.state.linkers.count + sim2.copy_numbers("alpha_actinin").sum() == copies
    assert bound_max >= 5  # they did bind before the sites went
    assert (sim2.filament_lengths() <= 5).all() and sim2.state.linkers.count == 0


@pytest.mark.parametrize("rest", ["reset", "keep"])
def test_motors_walk_toward_the_barbed_end_and_off_it(device, rest):
    # motors between pairs of 80-monomer filaments 200 nm apart (NMII range), no unbinding: each end
    # steps +10 monomers (one site) toward the barbed end; the rest length follows the new distance
    # ("reset") or stays the distance at binding ("keep"); at the barbed end the motor walks off and
    # returns to solution
    motors = {"concentration": 0.05, "binding": 50.0, "unbinding": 1e-9, "walking_rest_length": rest}
    scene = pair_scene(4, 200.0, monomers=80, motors=motors)
    sim = Simulation(scene, device=device, seed=4)
    copies = sim.copy_numbers("myosin").sum()
    sim.advance_chemistry(0.05)
    mo = sim.state.motors
    assert mo.count > 0
    start = mo.host("end_monomer").min(axis=1)
    walked = False
    for _ in range(60):
        before = {tuple(r) for r in mo.host("end_monomer")}
        sim.advance_chemistry(0.5)
        after = mo.host("end_monomer")
        assert (mo.count + sim.copy_numbers("myosin").sum()) == copies
        if mo.count:
            walked |= bool(len({tuple(r) for r in after} - before))
            ends = attachment_points(sim, mo)
            distance = np.linalg.norm(ends[:, 0] - ends[:, 1], axis=1)
            if rest == "reset":
                assert mo.host("rest_length") == pytest.approx(distance, abs=1e-9)
            else:  # still a binding distance, in the NMII range
                assert ((mo.host("rest_length") >= 175 - 1e-9) & (mo.host("rest_length") <= 225 + 1e-9)).all()
            assert ((after - 0.5 - 5) % 10 == 0).all()
    assert walked
    # with unbinding at 1e-9 /s, every binding that is no longer bound walked off the barbed end
    kinds = np.array(sim.network.kind)
    fired = sim.engine.events()[0]
    assert fired[kinds == "motor_unbinding"].sum() == 0
    assert fired[kinds == "motor_binding"].sum() - mo.count > 10
    heads = mo.host("heads")
    assert ((heads >= 15) & (heads <= 30)).all()
    assert start.min() >= 5.5


def test_rate_laws_at_zero_and_large_force():
    bp = empty_binding_pool("cpu")
    bp.linker_off, bp.linker_force = 0.3, 17.2
    bp.motor_off, bp.duty, bp.beta, bp.gamma, bp.xi = 1.7, 0.1, 0.2, 0.05, 0.1
    bp.stall, bp.motor_force = 12.62, 12.62
    rho, k_on, step, spacing = 0.1, 0.2, 6.0, 27.0
    bp.walk0 = (1 - rho) / rho * k_on * step / spacing
    heads = np.array([20.0, 20.0, 20.0, 20.0, 15.0])
    force = np.array([0.0, 10.0, 20.0 * 12.62, 1.0e6, 5.0])
    out = wp.zeros((5, 4), dtype=wp.float64, device="cpu")
    wp.launch(kb.rate_laws, 5, [bp, wp.array(heads, dtype=wp.float64, device="cpu"),
                                wp.array(force, dtype=wp.float64, device="cpu")], [out], device="cpu")
    r = out.numpy()
    # zero force: the bare rates (linker k_off; N_b = ρN; β k_off/(ρN); k0)
    assert r[0, 0] == pytest.approx(0.3, rel=1e-14)
    assert r[0, 1] == pytest.approx(2.0, rel=1e-14)
    assert r[0, 2] == pytest.approx(0.2 * 1.7 / 2.0, rel=1e-14)
    assert r[0, 3] == pytest.approx(bp.walk0, rel=1e-14)
    # 10 pN: slip k_off e^(10/17.2); N_b = 2 + 0.5 = 2.5; catch β k_off/N_b e^(-10/(N_b F0)); Hill walking
    nb = 2.5
    assert r[1, 0] == pytest.approx(0.3 * math.exp(10 / 17.2), rel=1e-14)
    assert r[1, 2] == pytest.approx(0.2 * 1.7 / nb * math.exp(-10 / (nb * 12.62)), rel=1e-14)
    assert r[1, 3] == pytest.approx(bp.walk0 * (12.62 - 0.5) / (12.62 + 0.5 / 0.1), rel=1e-14)
    # at stall (F/N = F_s) walking stops; far past it, it stays zero, the slip factor is capped at 1e6
    # and the bound heads saturate at N
    assert r[2, 3] == 0.0 and r[3, 3] == 0.0
    assert r[3, 0] == pytest.approx(0.3 * 1e6, rel=1e-12)
    assert r[3, 1] == 20.0 and np.isfinite(r).all() and (r >= 0).all()


def test_protocol_with_linkers_and_motors_conserves_and_relaxes():
    data = {"boundary": {"shape": "box", "size": [1000.0] * 3}, "compartments": {"size": [500.0] * 3},
            "random_filaments": {"count": 30, "monomers": 100},
            "chemistry": {"actin": {"concentration": 5.0}, "formin": {"concentration": 0.1},
                          "alpha_actinin": {"concentration": 1.0}, "myosin": {"concentration": 0.1}}}
    sim = Simulation(Scene.from_dict(data), device="cpu", seed=1)
    totals = {name: sim.copy_numbers(name).sum() for name in ("alpha_actinin", "myosin")}
    for _ in range(15):
        result = sim.step()
        assert result.converged
        assert sim.state.linkers.count + sim.copy_numbers("alpha_actinin").sum() == totals["alpha_actinin"]
        assert sim.state.motors.count + sim.copy_numbers("myosin").sum() == totals["myosin"]
    assert sim.state.motors.count > 0
    assert np.isfinite(sim.state.bead_positions()).all()
    bound = sim.state.motors.host("bound_heads")
    heads = sim.state.motors.host("heads")
    assert ((bound >= 0.1 * heads - 1e-12) & (bound <= heads)).all()


BOUNDS_CHECKED_RUN = """
import warp as wp
import warpmedyan.kernels.binding as kb
import warpmedyan.kernels.filament_chemistry as kfc
import warpmedyan.kernels.reactions as kr
import warpmedyan.kernels.tau_leaping as kt
for module in (kb, kfc, kr, kt):  # Warp's debug build checks every array index
    wp.set_module_options({"mode": "debug"}, module=module)
from warpmedyan import Scene, Simulation
for engine in ("nrm", "tau"):
    scene = Scene.from_dict({"boundary": {"shape": "box", "size": [1000.0] * 3},
                             "random_filaments": {"count": 100, "monomers": 160},
                             "chemistry": {"engine": engine, "tau_exact_below": 0.0, "actin": {"concentration": 0.2},
                                           "alpha_actinin": {"concentration": 0.05}, "myosin": {"concentration": 0.4}}})
    sim = Simulation(scene, device="cpu", seed=1)
    for _ in range(3):
        sim.advance_chemistry(0.01)
    assert getattr(sim.engine, "exact_windows", 0) == 0  # tau leapt every window (tau_exact_below = 0)
    print(engine, sim.state.motors.count, sim.state.linkers.capacity)
"""


def test_motor_rows_beyond_the_linker_capacity_stay_in_bounds():
    # Many more NMII than α-actinin: motor rows and motor pair indices run past the linker arrays'
    # lengths. Binding and unbinding once read the linker arrays at motor indices (out of bounds: a
    # crash on the paper's disk); under Warp's bounds-checked build any such read aborts the process.
    proc = subprocess.run([sys.executable, "-c", BOUNDS_CHECKED_RUN], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    assert proc.returncode == 0, proc.stderr[-2000:]
    for line, engine in zip(proc.stdout.split("\n"), ("nrm", "tau")):
        name, motors, linker_capacity = line.split()
        assert name == engine and int(motors) > int(linker_capacity)  # the case that used to read out of bounds


@wp.kernel
def draw_pairs(bp: kb.BindingPool, fs: kfc.FilamentPool, motor: int, c: int, seed: int,
               out: wp.array2d(dtype=wp.int32)):
    """pick_pair's draws for compartment c, one per thread, from independent streams."""
    t = wp.tid()
    rng = wp.rand_init(seed, t)
    si, sj, rng = kb.pick_pair(bp, fs, motor, c, rng)
    out[t, 0] = si
    out[t, 1] = sj


def test_binding_draws_every_pair_of_a_compartment_uniformly(device):
    # Random straight filaments in a 600 nm box of 3 × 3 × 3 compartments. Brute force over the site
    # lattice (sites at monomers m ≡ 5 (mod 10) of every cylinder, at u = m + ½ along it) gives the
    # pairs: sites on different filaments whose distance is in the species' range, in the compartment
    # of their midpoint. The device lists no pair; it must still draw each pair of a compartment c with
    # probability 1 / B_c, B_c being its channel weight: B_c = Σ partners j > i of c's near sites i.
    rng = np.random.default_rng(7)
    filaments = []
    for _ in range(24):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        monomers = int(rng.integers(30, 120))
        beads, m = straight([0.0, 0.0, 0.0], monomers)
        rotated = beads[:, :1] * d  # straight() runs along +x from its start
        filaments.append((rng.uniform(120, 480, 3) + rotated - rotated.mean(axis=0), m))
    data = scene_dict(filaments, box=600.0, shift=0.0, compartments={"size": [200.0] * 3},
                      chemistry={"actin": dict(NONE, concentration=0.0), "alpha_actinin": {"concentration": 1.0},
                                 "myosin": {"concentration": 0.1}})
    sim = Simulation(Scene.from_dict(data), device=device, seed=1)
    st, bc = sim.state, sim.binding
    sim.begin_chemistry(sim.time)  # lists sites at the start positions, advances nothing
    x = st.bead_positions()
    b0, b1, first, count, fil = (st.cylinders.host(k) for k in ("bead0", "bead1", "first", "monomers", "filament"))
    sites = [(c, m) for c in range(st.cylinders.count) for m in range(first[c], first[c] + count[c]) if m % 10 == 5]
    frac = np.array([(m + 0.5 - first[c]) / count[c] for c, m in sites])
    cyl = np.array([c for c, _ in sites])
    pos = (1 - frac[:, None]) * x[b0[cyl]] + frac[:, None] * x[b1[cyl]]
    listed_sites = list(zip(bc.sites["site_cyl"].numpy().tolist(), bc.sites["site_m"].numpy().tolist()))
    assert listed_sites[: len(sites)] == sites and int(bc.sites["site_start"].numpy()[-1]) == len(sites)
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    cell = np.clip(np.floor(0.5 * (pos[:, None] + pos[None]) / 200.0).astype(int), 0, 2)
    comp = (cell[..., 0] * 3 + cell[..., 1]) * 3 + cell[..., 2]
    weights = sim.filament_chemistry.pool.weights.numpy().reshape(-1, 27)
    for motor, (prefix, species) in enumerate((("l_", sim.scene.chemistry.linkers), ("m_", sim.scene.chemistry.motors))):
        r_min, r_max = species.range
        near_bound = (np.abs(dist - r_min) < 1e-3) | (np.abs(dist - r_max) < 1e-3)  # float32 positions on device
        assert not near_bound.any()
        in_range = np.triu((dist >= r_min) & (dist <= r_max) & (fil[cyl][:, None] != fil[cyl][None]), 1)
        partners = in_range.sum(axis=1)
        starts, near = bc.near[prefix + "near_start"].numpy(), bc.near[prefix + "near"].numpy()
        i, j = np.nonzero(in_range)
        for c in range(27):
            members = near[starts[c]: starts[c + 1]]
            assert (np.diff(members) > 0).all()  # by site, each once
            mine = comp[i, j] == c
            assert set(i[mine]) | set(j[mine]) <= set(members.tolist())  # both sites of every pair of c
            lo = np.array(np.unravel_index(c, (3, 3, 3))) * 200.0  # and only sites within reach of c's box
            gap = np.maximum(lo - pos[members], pos[members] - (lo + 200.0)).max(axis=1)
            assert (gap <= 0.5 * r_max + 1.0 + 1e-3).all()
            assert weights[6 + motor, c] == partners[members].sum()  # B_c (LINKER_PAIRS = 6, MOTOR_PAIRS = 7)
        # the draws in the compartment with the most pairs
        c = int(np.bincount(comp[i, j], minlength=27).argmax())
        want = sorted(zip(i[comp[i, j] == c].tolist(), j[comp[i, j] == c].tolist()))
        n_pairs, b_c, draws = len(want), weights[6 + motor, c], 200 * len(want)
        assert n_pairs >= (5 if motor == 0 else 100) and b_c >= n_pairs and (motor == 0 or b_c > n_pairs)  # motors: nulls too
        out = wp.zeros((draws, 2), dtype=wp.int32, device=device)
        wp.launch(draw_pairs, draws, [bc.pool, sim.filament_chemistry.pool, motor, c, 11], [out], device=device)
        got = out.numpy()
        drawn = got[got[:, 0] >= 0]
        index = {pair: k for k, pair in enumerate(want)}
        assert all((a, b) in index for a, b in drawn.tolist())  # only pairs of c
        p = n_pairs / b_c  # the fraction of draws that bind: Binomial(draws, p), 5 standard deviations
        assert abs(len(drawn) - draws * p) <= 5 * np.sqrt(draws * p * (1 - p))
        hits = np.bincount([index[(a, b)] for a, b in drawn.tolist()], minlength=n_pairs)
        chi2 = ((hits - len(drawn) / n_pairs) ** 2 / (len(drawn) / n_pairs)).sum()  # uniform: chi² with n − 1 dof
        assert abs(chi2 - (n_pairs - 1)) < 5 * np.sqrt(2 * (n_pairs - 1))
