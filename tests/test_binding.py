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
from warpmedyan.binding import empty_binding_pool, site_grid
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
    path = [str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")]  # the repository first
    proc = subprocess.run([sys.executable, "-c", BOUNDS_CHECKED_RUN], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "PYTHONPATH": os.pathsep.join(p for p in path if p)})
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


@wp.kernel
def every_candidate(bp: kb.BindingPool, fs: kfc.FilamentPool, motor: int, c: int, out: wp.array2d(dtype=wp.int32)):
    """Candidate t of compartment c, for every t < B_c."""
    t = wp.tid()
    si, sj = kb.candidate(bp, fs, motor, c, wp.int64(t))
    out[t, 0] = si
    out[t, 1] = sj


def random_filaments(rng, count, centre, spread):
    """``count`` straight filaments of 30–120 monomers, centred uniformly in a cube of half-width
    ``spread`` around ``centre``, in random directions."""
    filaments = []
    for _ in range(count):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        beads, m = straight([0.0, 0.0, 0.0], int(rng.integers(30, 120)))
        rotated = beads[:, :1] * d  # straight() runs along +x from its start
        filaments.append((centre + rng.uniform(-spread, spread, 3) + rotated - rotated.mean(axis=0), m))
    return filaments


def lattice_pairs(sim):
    """Brute force over the site lattice: sites at monomers m ≡ 5 (mod 10) of every cylinder, at
    u = m + ½ along it. Returns (positions (sites, 3) nm, filament per site, distances, compartment of
    each pair's midpoint (sites, sites)), after checking that the device listed these sites."""
    st, bc, grid = sim.state, sim.binding, sim.grid
    x = st.bead_positions()
    b0, b1, first, count, fil = (st.cylinders.host(k) for k in ("bead0", "bead1", "first", "monomers", "filament"))
    sites = [(c, m) for c in range(st.cylinders.count) for m in range(first[c], first[c] + count[c]) if m % 10 == 5]
    frac = np.array([(m + 0.5 - first[c]) / count[c] for c, m in sites])
    cyl = np.array([c for c, _ in sites])
    pos = (1 - frac[:, None]) * x[b0[cyl]] + frac[:, None] * x[b1[cyl]]
    listed_sites = list(zip(bc.sites["site_cyl"].numpy().tolist(), bc.sites["site_m"].numpy().tolist()))
    assert listed_sites[: len(sites)] == sites and int(bc.sites["site_start"].numpy()[-1]) == len(sites)
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    scaled = 0.5 * (pos[:, None] + pos[None]) / grid.size
    face = (np.abs(scaled - np.round(scaled)) * grid.size).min(axis=-1)  # nm from the nearest compartment face
    cell = np.clip(np.floor(scaled).astype(int), 0, np.array(grid.shape) - 1)
    comp = grid.home()[(cell[..., 0] * grid.shape[1] + cell[..., 1]) * grid.shape[2] + cell[..., 2]]
    return pos, fil[cyl], dist, (comp, face)


def pairs_in_range(species, fil, dist, midpoints):
    """(i, j) with i < j of every pair in the species' range on different filaments; none within 1e-3 nm
    of a bound, or with its midpoint within 1e-3 nm of a compartment face, where the rounding of the
    site positions could decide."""
    r_min, r_max = species.range
    assert not ((np.abs(dist - r_min) < 1e-3) | (np.abs(dist - r_max) < 1e-3)).any()
    i, j = np.nonzero(np.triu((dist >= r_min) & (dist <= r_max) & (fil[:, None] != fil[None]), 1))
    assert (midpoints[1][i, j] > 1e-3).all()
    return i, j


def cell_ranks(sim, species):
    """Each site's rank in cell order, derived here: the sites sorted by the cell of the species' site grid
    (warpmedyan/binding.py site_grid: cells of width w, at least the range) that holds their float32
    position, ⌊x / w⌋ per axis clamped to the grid, cells in (z, y, x) order, then by site index."""
    width, dims = site_grid(sim.scene.boundary.extent, species.range[1])
    x = sim.binding.sites["site_x"].numpy().astype(np.float64)
    cell = np.clip(np.floor(x / width).astype(int), 0, np.array(dims) - 1)
    linear = (cell[:, 2] * dims[1] + cell[:, 1]) * dims[0] + cell[:, 0]
    rank = np.empty(len(x), dtype=np.int64)
    rank[np.lexsort((np.arange(len(x)), linear))] = np.arange(len(x))
    return rank


def binding_scene(boundary, compartment, filaments):
    data = scene_dict(filaments, shift=0.0, compartments={"size": [compartment] * 3},
                      chemistry={"actin": dict(NONE, concentration=0.0), "alpha_actinin": {"concentration": 1.0},
                                 "myosin": {"concentration": 0.1}})
    data["boundary"] = boundary
    return Scene.from_dict(data)


BINDING_SCENES = {  # a box of 3 × 3 × 3 compartments; a ball in 6 × 6 × 6, its corners mapped to live ones
    "box": lambda rng: binding_scene({"shape": "box", "size": [600.0] * 3, "shift": 0.0}, 200.0,
                                     random_filaments(rng, 24, 300.0, 180.0)),
    "sphere": lambda rng: binding_scene({"shape": "sphere", "radius": 300.0, "shift": 0.0}, 100.0,
                                        random_filaments(rng, 24, 300.0, 65.0)),
}


@wp.kernel
def compartment_candidates(bp: kb.BindingPool, motor: int, out: wp.array(dtype=wp.int64)):
    """B_c of every compartment c, from the free weights' Fenwick tree."""
    c = wp.tid()
    out[c] = kb.candidates(bp, motor, c)


@pytest.mark.parametrize("taken", [False, True])
@pytest.mark.parametrize("shape", sorted(BINDING_SCENES))
def test_every_pair_of_a_compartment_is_exactly_one_of_its_candidates(device, shape, taken):
    # No pair is listed. Each compartment c has B_c candidates, its channel weight: B_c = Σ partners
    # after i in cell order (cell_ranks) over c's near sites i that are free. Enumerating every candidate
    # t < B_c of every compartment must give each pair of c (brute force: in range, on different
    # filaments, midpoint in c) whose first site in cell order is free exactly once and nothing else; the
    # rest are null. With ``taken``, 40% of the sites, drawn at random, hold a molecule before the sites
    # are listed again. In the ball, cells outside it belong to the nearest live compartment, so a site's
    # cells can name one compartment twice.
    sim = Simulation(BINDING_SCENES[shape](np.random.default_rng(7)), device=device, seed=1)
    sim.begin_chemistry(sim.time)  # lists sites and candidates at the start positions, advances nothing
    pos, fil, dist, midpoints = lattice_pairs(sim)
    comp, count = midpoints[0], sim.grid.count
    assert shape == "box" or (sim.grid.home() != np.arange(count)).any()
    bc = sim.binding
    free = np.ones(len(pos), dtype=bool)
    if taken:
        free = np.random.default_rng(3).uniform(size=len(pos)) >= 0.4
        occupant = bc.sites["occupant"].numpy()
        occupant[~free] = 0  # linker 0's code: taken
        bc.sites["occupant"].assign(occupant)
        assert bc.n_sites == len(pos)
        bc.list_near(sim.filament_chemistry.pool)
        bc._point_at_lists()
    weights = sim.filament_chemistry.pool.weights.numpy().reshape(-1, count)
    chem = sim.scene.chemistry
    for motor, (prefix, species) in enumerate((("l_", chem.linkers), ("m_", chem.motors))):
        i, j = pairs_in_range(species, fil, dist, midpoints)
        assert len(i) > (10 if motor == 0 else 300)
        rank = cell_ranks(sim, species)
        first = np.where(rank[i] < rank[j], i, j)
        partners = np.bincount(first, minlength=len(pos))  # at the pair's first site
        starts, near = bc.near[prefix + "near_start"].numpy(), bc.near[prefix + "near"].numpy()
        b = wp.zeros(count, dtype=wp.int64, device=device)
        wp.launch(compartment_candidates, count, [bc.pool, motor], [b], device=device)
        b = b.numpy()
        if not taken:  # the channels' weights, set when the window was prepared
            np.testing.assert_array_equal(weights[kfc.MOTOR_PAIRS if motor else kfc.LINKER_PAIRS], b)
        nulls = 0
        for c in range(count):
            members = near[starts[c]: starts[c + 1]]
            assert (np.diff(rank[members]) > 0).all()  # in cell order, each once
            assert b[c] == (partners[members] * free[members]).sum()
            mine = (comp[i, j] == c) & free[first]
            want = sorted(zip(i[mine].tolist(), j[mine].tolist()))
            if b[c] == 0:
                assert not want
                continue
            out = wp.zeros((int(b[c]), 2), dtype=wp.int32, device=device)
            wp.launch(every_candidate, int(b[c]), [bc.pool, sim.filament_chemistry.pool, motor, c], [out],
                      device=device)
            got = np.sort(out.numpy(), axis=1)  # a pair as (lower, higher) site index, like want
            assert sorted(map(tuple, got[got[:, 0] >= 0].tolist())) == want, f"compartment {c}"
            nulls += int((got[:, 0] < 0).sum())
        assert nulls > 0  # near sites reach past their compartment, so some candidates are not pairs


@pytest.mark.parametrize("shape", ["box", "sphere"])
def test_a_batch_listing_gives_each_replica_the_near_lists_of_its_own(device, shape, monkeypatch):
    # three replicas of different filaments (so different site counts) listed as one common list
    # (warpmedyan/near_sites.py) get, each, the near lists, partner counts, compartment starts and
    # Fenwick trees that their own listing gives, bit for bit; so do replicas too many for the int32
    # cell keys, listed one by one
    from warpmedyan import near_sites

    sims = [Simulation(BINDING_SCENES[shape](np.random.default_rng(seed)), device=device, seed=1)
            for seed in (7, 8, 9)]
    alone = []
    for sim in sims:
        sim.filament_chemistry.prepare()
        sim.binding.prepare_sites(sim.filament_chemistry.pool)
        sim.binding.list_near(sim.filament_chemistry.pool)
        alone.append({name: view.numpy().copy() for name, view in sim.binding.near.items()})
    counts = [sim.binding.n_sites for sim in sims]
    assert len(set(counts)) == 3 and min(counts) > 100
    for cells in (near_sites.CELL_KEYS, sims[0].binding.total_cells):  # one replica's cells at most: one by one
        monkeypatch.setattr(near_sites, "CELL_KEYS", cells)
        for sim in sims:
            sim.filament_chemistry.prepare()
            sim.binding.prepare_sites(sim.filament_chemistry.pool)
            for name in near_sites.RUNS:  # spoil the lists, so that only the batch's listing can mend them
                sim.binding.scratch.buffer(name).fill_(-7)
            for prefix in ("l_", "m_"):
                sim.binding._no_near(prefix)
        near_sites.BatchListing(device).list([sim.binding for sim in sims], sims[0].filament_chemistry.pool)
        for sim, want in zip(sims, alone):
            got = sim.binding.near
            assert got.keys() == want.keys()
            for name in want:
                np.testing.assert_array_equal(got[name].numpy(), want[name], err_msg=name)
    assert all((w["m_fen"] > 0).any() and (w["l_partners"] > 0).any() for w in alone)


@pytest.mark.parametrize("motor", [0, 1])
def test_partner_counts_are_the_brute_force_pairs_after_each_site_in_cell_order(device, motor):
    # 3,000 sites on 40 filaments, strewn over the box and up to 300 nm beyond it (those count in the
    # nearest cell): each site's count is the number of sites on other filaments in range whose rank
    # (cell_ranks, derived here) is higher, by brute force over all pairs, and the ranks are those
    # derived here
    sim = Simulation(BINDING_SCENES["box"](np.random.default_rng(7)), device=device, seed=1)
    species = (sim.scene.chemistry.linkers, sim.scene.chemistry.motors)[motor]
    rng = np.random.default_rng(3 + motor)
    n, extent = 3000, sim.scene.boundary.extent
    x = rng.uniform(-300.0, extent + 300.0, (n, 3)).astype(np.float32)
    if motor == 0:  # linkers' range is short: crowd a corner of the box so that many pairs are in range
        x = (x / 8.0).astype(np.float32)
    fil = rng.integers(0, 40, n).astype(np.int32)
    bc = sim.binding
    bc.sites["site_x"] = wp.array(x, dtype=wp.vec3f, device=device)
    bc.sites["site_fil"] = wp.array(fil, dtype=wp.int32, device=device)
    # both species at once, rows s · n + i (species s = motor here)
    partners, rank = bc.listing.count_partners([n], bc.sites["site_x"], bc.sites["site_fil"])
    assert bc.species == ["l_", "m_"]
    partners, rank = partners.numpy()[motor * n:(motor + 1) * n], rank.numpy()[motor * n:(motor + 1) * n]
    want_rank = cell_ranks(sim, species)
    assert (rank == want_rank).all()
    d = x[:, None, :] - x[None, :, :]  # float32 differences, squared and summed in float64 as the kernels do
    d2 = (d.astype(np.float64) ** 2).sum(axis=-1)
    r_min, r_max = species.range
    pair = (d2 >= r_min ** 2) & (d2 <= r_max ** 2) & (fil[:, None] != fil[None])
    want = (pair & (want_rank[None, :] > want_rank[:, None])).sum(axis=1)
    assert want.sum() > 1000 and (x < 0).any()
    assert (partners == want).all()


def test_binding_draws_the_candidates_of_a_compartment_uniformly(device):
    # pick_pair draws a candidate t < B_c from 64 random bits (with rejection, so no t is favoured) and
    # maps it to a pair (previous test). 200 draws per pair of the compartment with the most pairs:
    # only its pairs come out, at the rate P_c / B_c (binomial, 5 standard deviations), each of them
    # (an unreachable pair would have 0 of about 85 expected hits), uniformly (χ², 5 standard deviations).
    sim = Simulation(BINDING_SCENES["box"](np.random.default_rng(7)), device=device, seed=1)
    sim.begin_chemistry(sim.time)
    pos, fil, dist, midpoints = lattice_pairs(sim)
    comp = midpoints[0]
    weights = sim.filament_chemistry.pool.weights.numpy().reshape(-1, sim.grid.count)
    for motor, species in enumerate((sim.scene.chemistry.linkers, sim.scene.chemistry.motors)):
        i, j = pairs_in_range(species, fil, dist, midpoints)
        c = int(np.bincount(comp[i, j], minlength=sim.grid.count).argmax())
        want = sorted(zip(i[comp[i, j] == c].tolist(), j[comp[i, j] == c].tolist()))
        n_pairs, draws = len(want), 200 * len(want)
        b_c = weights[kfc.MOTOR_PAIRS if motor else kfc.LINKER_PAIRS, c]
        assert n_pairs >= (5 if motor == 0 else 100) and b_c >= n_pairs and (motor == 0 or b_c > n_pairs)
        out = wp.zeros((draws, 2), dtype=wp.int32, device=device)
        wp.launch(draw_pairs, draws, [sim.binding.pool, sim.filament_chemistry.pool, motor, c, 11], [out],
                  device=device)
        got = out.numpy()
        drawn = np.sort(got[got[:, 0] >= 0], axis=1)  # a pair as (lower, higher) site index, like want
        index = {pair: k for k, pair in enumerate(want)}
        assert all((a, b) in index for a, b in drawn.tolist())  # only pairs of c
        p = n_pairs / b_c
        assert abs(len(drawn) - draws * p) <= 5 * np.sqrt(draws * p * (1 - p))
        hits = np.bincount([index[(a, b)] for a, b in drawn.tolist()], minlength=n_pairs)
        assert (hits > 0).all()
        chi2 = ((hits - len(drawn) / n_pairs) ** 2 / (len(drawn) / n_pairs)).sum()  # uniform: chi² with n − 1 dof
        assert abs(chi2 - (n_pairs - 1)) < 5 * np.sqrt(2 * (n_pairs - 1))


def bound_network(device, compartment: float, filaments: int, seed: int, windows: int,
                  actin: dict | None = None, linkers: dict | None = None, motors: bool = True) -> Simulation:
    """A 1 µm box of random filaments with α-actinin and NMII (none with ``motors`` False), stepped
    ``windows`` windows so that linkers and motors are bound (``actin``, ``linkers``: those settings,
    default 3 µM and 4 µM)."""
    chemistry = {"actin": actin or {"concentration": 3.0}, "alpha_actinin": linkers or {"concentration": 4.0}}
    if motors:
        chemistry["myosin"] = {"concentration": 0.2}
    scene = Scene.from_dict({"boundary": {"shape": "box", "size": [1000.0] * 3},
                             "compartments": {"size": [compartment] * 3},
                             "random_filaments": {"count": filaments, "monomers": 120}, "chemistry": chemistry})
    sim = Simulation(scene, device=device, seed=seed)
    for _ in range(windows):
        sim.step()
    return sim


def fenwick_prefixes(fen: np.ndarray) -> np.ndarray:
    """The sums of entries 0 .. e − 1 of a Fenwick tree (fen[0] unused), for e = 0 .. entries: the textbook
    query (add fen[j], drop j's lowest set bit), written here for every e at once."""
    j = np.arange(len(fen))
    out = np.zeros(len(fen), dtype=np.int64)
    while (j > 0).any():
        out += np.where(j > 0, fen[j], 0)
        j = np.where(j > 0, j - (j & -j), 0)
    return out


def check_free_weights(sim) -> None:
    """Each near entry's weight in the Fenwick tree (read back by the textbook query) is its site's partners
    where the site is free now and 0 where it is taken or lost; each compartment's pair weight is the sum
    over its entries; each binding channel's propensity is its rate × the free molecules of its compartment ×
    that weight (so every channel whose weight changed was rescheduled)."""
    bc, fs, net, count = sim.binding, sim.filament_chemistry.pool, sim.network, sim.grid.count
    occupant, weights = bc.sites["occupant"].numpy(), fs.weights.numpy()
    for prefix, kind in (("l_", kfc.LINKER_PAIRS), ("m_", kfc.MOTOR_PAIRS)):
        near, starts = bc.near[prefix + "near"].numpy(), bc.near[prefix + "near_start"].numpy()
        partners = bc.near[prefix + "partners"].numpy()
        site = np.maximum(near, 0)
        want = np.where((near >= 0) & (occupant[site] == int(kb.FREE)), partners[site], 0)
        np.testing.assert_array_equal(np.diff(fenwick_prefixes(bc.near[prefix + "fen"].numpy())), want)
        sums = np.array([want[starts[c]:starts[c + 1]].sum() for c in range(count)])
        np.testing.assert_array_equal(weights[kind * count:(kind + 1) * count], sums)
    counts, prop = sim.engine.copy_numbers()[0], sim.engine.schedule.prop.numpy()
    binding = [k for k, kind in enumerate(net.kind) if kind in ("linker_binding", "motor_binding")]
    assert len(binding) == len(bc.species) * count
    for k in binding:
        assert prop[k] == pytest.approx(net.rate[k] * counts[net.r0[k]] * weights[net.weight[k]], rel=1e-12)


@pytest.mark.parametrize("case", ["bound", "shrinking", "crowding", "small compartments", "linkers only"])
def test_the_free_weights_follow_the_sites_taken_and_freed_within_a_window(device, case):
    # The candidates of a compartment are the partners of its free near sites (previous tests), so the
    # engine keeps them as it binds, unbinds, walks and depolymerizes within a window: check_free_weights
    # after each engine advance (mid-window, before the lists are made again), in a network with linkers
    # and motors bound. "shrinking": without G-actin and with both ends losing 300 monomers/s, sites free
    # or taken are lost in every window. "crowding": α-actinin binds 200 times faster, from none bound, so
    # that the engine runs out of linker rows within the first window, stops, and goes on with the rows
    # grown and the pool made anew. "small compartments": 100 nm, a thousand of them, so that one motor's
    # sites lie near up to 2 × 64 compartments; checked after each eighth of a window, since later firings
    # would reschedule a channel that one missed. "linkers only": no motors, a single species listed.
    actin = {"concentration": 0.0, "barbed_off": 300.0, "pointed_off": 300.0} if case == "shrinking" else None
    linkers = {"concentration": 4.0, "binding": 140.0} if case == "crowding" else None
    sim = bound_network(device, compartment=100.0 if case == "small compartments" else 250.0, filaments=100,
                        seed=4, windows=0 if case == "crowding" else 3, actin=actin, linkers=linkers,
                        motors=case != "linkers only")
    assert sim.binding.species == (["l_"] if case == "linkers only" else ["l_", "m_"])
    parts = 8 if case == "small compartments" else 1
    changed = lost = grown = 0
    for _ in range(2 if case == "small compartments" else 4):
        t_start, t_end = sim.time, sim.next_window_end()
        sim.begin_chemistry(t_end)
        before, capacity = sim.binding.sites["occupant"].numpy().copy(), sim.state.linkers.capacity
        for t in np.linspace(t_start, t_end, parts + 1)[1:]:
            sim.engine.advance_to(t)
            check_free_weights(sim)
        grown += sim.state.linkers.capacity > capacity
        occupant = sim.binding.sites["occupant"].numpy()
        changed += int((occupant != before).sum())
        lost += int(((before == int(kb.FREE)) & (occupant == int(kb.LOST))).sum())
        sim.end_chemistry(t_end)
        sim.minimize()
        sim.update_rates()
    assert changed > 20 and (lost > 20 or case != "shrinking") and (grown or case != "crowding"), (changed, lost, grown)


@pytest.mark.parametrize("damaged", [False, True])
def test_the_gpu_split_of_the_window_preparation_equals_the_serial_kernels(device, damaged):
    # prepare_ends and prepare_bound are one serial thread each (the CPU's path); a GPU runs them as a
    # thread per filament (per bound row), a sort by compartment, then one thread per compartment (and
    # end). Launched on one device over the same state they must give the same lists, compartments and
    # weights, bit for bit: each compartment's thread walks its rows in the serial kernel's order
    from warpmedyan.kernels import filament_chemistry as kfc

    sim = bound_network(device, compartment=250.0, filaments=100, seed=4, windows=8)
    st, fil, bind = sim.state, sim.filament_chemistry, sim.binding
    assert st.linkers.count > 20 and st.motors.count > 3
    fil.prepare()
    bind.prepare(fil.pool)
    if damaged:  # rows the lists skip: unbound rows, rows outside the chemistry (comp < 0), removed filaments
        rng = np.random.default_rng(1)
        for group in (st.linkers, st.motors):
            alive, comp = group.alive.numpy(), group.comp.numpy()
            chosen = rng.choice(group.count, max(2, group.count // 5), replace=False)
            alive[chosen[: len(chosen) // 2]] = 0
            comp[chosen[len(chosen) // 2:]] = -1
            group.alive.assign(alive)
            group.comp.assign(comp)
        alive = st.filaments.alive.numpy()
        alive[[0, st.filaments.count - 1, *rng.choice(st.filaments.count, 10, replace=False)]] = 0
        st.filaments.alive.assign(alive)
    fs, bp = fil.pool, bind.pool
    fields = {"fs": (fs, ("end_head", "end_next", "end_comp", "weights")),
              "bp": (bp, ("l_head", "l_next", "l_comp", "m_head", "m_next", "m_comp"))}
    rows = (st.linkers.count, st.motors.count)

    def spoil():  # every output that is not an input as well
        for pool, names in fields.values():
            for name in names:
                if name not in ("l_comp", "m_comp", "end_comp"):
                    getattr(pool, name).fill_(-7)

    spoil()
    wp.launch(kfc.prepare_ends, 1, [fs, st.beads.x], device=device)
    wp.launch(kb.prepare_bound, 1, [bp, fs, st.beads.x, *rows], device=device)
    serial = {(k, name): getattr(pool, name).numpy().copy() for k, (pool, names) in fields.items() for name in names}
    spoil()
    wp.launch(kfc.assign_ends, st.filaments.capacity, [fs, st.beads.x], device=device)
    fil.link_ends()
    bind.link_bound(fs, st.beads.x, rows)
    live = {"end_next": 2 * st.filaments.count, "l_next": st.linkers.count, "m_next": st.motors.count}
    for (k, name), expected in serial.items():
        got = getattr(fields[k][0], name).numpy()
        n = live.get(name, len(expected))  # rows past the live ones hold stale links in both
        np.testing.assert_array_equal(got[:n], expected[:n], err_msg=name)
    assert (serial[("fs", "weights")] > 0).any() and (serial[("bp", "l_head")] >= 0).sum() > 1


@pytest.mark.parametrize("pattern", ["random", "none", "all", "last"])
def test_unbound_rows_are_dropped_on_the_device_as_a_host_filter_would(device, pattern):
    # the device compaction (a prefix sum of alive, then a gather of every column) against numpy's
    # boolean filter of the same rows: same rows, same order, every column. Every column but alive is
    # first given values that differ from row to row, so that a row gathered into the wrong place shows.
    # On CUDA this caught gathers that read ``alive`` after its own column had been compacted; the
    # CPU's threads run in order, and there the later, correct write hid the wrong one
    sim = bound_network(device, compartment=500.0, filaments=60, seed=9, windows=3)
    for name in ("linkers", "motors"):
        group = getattr(sim.state, name)
        n = group.count
        assert n >= 3
        alive = {"random": np.random.default_rng(1).random(n) < 0.6, "none": np.ones(n, bool),
                 "all": np.zeros(n, bool), "last": np.arange(n) < n - 1}[pattern]
        for k, (dtype, shape) in group.specs.items():
            if k != "alive":
                values = np.arange(n * int(np.prod(shape, dtype=int))).reshape(n, *shape) + 3
                column = getattr(group, k)
                column[:n].assign(values.astype(column.numpy().dtype))
        group.alive[:n].assign(alive.astype(np.int32))
        expected = {k: group.host(k)[alive] for k in group.specs}
        sim.binding._drop_unbound(name, group)
        assert group.count == alive.sum()
        for k, rows in expected.items():
            np.testing.assert_array_equal(group.host(k), rows, err_msg=f"{name}.{k}")
