"""Stretching, bending, linker and motor springs, boundary and external forces: closed forms, zero net
force, finite differences, float32 against float64, and the NumPy reference on random networks."""

import math

import numpy as np
import pytest

import reference as ref
from conftest import TOLERANCE, finite_difference_forces, make_sim, relative_error

C = 1000.0  # a point near the box centre, far from every wall


def line(n, spacing, direction=(1.0, 0.0, 0.0), start=(C, C, C)):
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    return np.asarray(start) + spacing * np.arange(n)[:, None] * d


def test_stretching_closed_form(device):
    # one cylinder of 10 monomers (l0 = 27 nm) stretched to 30 nm: K_eff = 100 * 108 / 27 = 400 pN/nm
    sim = make_sim([(line(2, 30.0), 10)], device=device)
    e = sim.energy()
    assert e["stretching"] == pytest.approx(0.5 * 400.0 * 3.0**2, rel=1e-12)
    f = sim.forces()
    assert f[1] == pytest.approx([-400.0 * 3.0, 0, 0], rel=1e-12)
    assert f.sum(axis=0) == pytest.approx(np.zeros(3), abs=1e-9)


@pytest.mark.parametrize("theta", [0.1, 1.0, 2.5])
def test_bending_closed_form(device, theta):
    # two cylinders at their rest lengths (40 and 20 monomers) meeting at angle theta:
    # U = K (108 / l0_barbed) (1 - cos theta) with l0_barbed = 54 nm, so U = 672 * 2 * (1 - cos theta)
    p0 = np.array([C, C, C])
    p1 = p0 + [108.0, 0, 0]
    p2 = p1 + 54.0 * np.array([math.cos(theta), math.sin(theta), 0.0])
    sim = make_sim([(np.array([p0, p1, p2]), [40, 20])], device=device)
    e = sim.energy()
    assert e["bending"] == pytest.approx(672.0 * 2.0 * (1 - math.cos(theta)), rel=1e-12)
    assert e["stretching"] == pytest.approx(0.0, abs=1e-12)
    f = sim.forces()
    assert f.sum(axis=0) == pytest.approx(np.zeros(3), abs=1e-8)
    # the torque on the free end: |F2| = U'(theta) / l2 = 1344 sin(theta) / 54
    assert np.linalg.norm(f[2]) == pytest.approx(1344.0 * math.sin(theta) / 54.0, rel=1e-10)


def two_filaments_with_springs():
    a = line(3, 108.0)
    b = line(3, 108.0, start=(C, C + 50.0, C + 20.0))
    link = {"filaments": [0, 1], "positions": [0.25, 0.6], "rest_length": 40.0}
    motor = {"filaments": [0, 1], "positions": [0.8, 0.1], "heads": 20, "rest_length": 150.0}
    return [(a, 40), (b, 40)], {"linkers": [link], "motors": [motor], "mechanics": {"volume_k": 0.0}}


def test_linker_and_motor_closed_form(device):
    fils, extra = two_filaments_with_springs()
    sim = make_sim(fils, device=device, **extra)
    e = sim.energy()
    # linker: P at 0.25 of filament 0 (216 nm long) = x 54 nm; Q at 0.6 of filament 1 = x 129.6 nm
    P = np.array([C + 54.0, C, C])
    Q = np.array([C + 129.6, C + 50.0, C + 20.0])
    assert e["linkers"] == pytest.approx(0.5 * 8.0 * (np.linalg.norm(P - Q) - 40.0) ** 2, rel=1e-12)
    # motor: k = 2.5 pN/nm per head x bound heads (duty ratio 0.1 x 20 heads = 2)
    P = np.array([C + 172.8, C, C])
    Q = np.array([C + 21.6, C + 50.0, C + 20.0])
    assert e["motors"] == pytest.approx(0.5 * 2.5 * 2.0 * (np.linalg.norm(P - Q) - 150.0) ** 2, rel=1e-12)
    assert sim.forces().sum(axis=0) == pytest.approx(np.zeros(3), abs=1e-8)


def test_lever_rule_splits_the_force(device):
    # a linker at 0.25 along cylinder 0: bead 0 takes 3/4 of the spring force and bead 1 takes 1/4
    a = line(2, 108.0)
    b = line(2, 108.0, start=(C, C + 60.0, C))
    link = {"filaments": [0, 1], "positions": [0.25, 0.25], "rest_length": 30.0}
    sim = make_sim([(a, 40), (b, 40)], device=device, linkers=[link], mechanics={"volume_k": 0.0})
    f = sim.forces()
    spring = 8.0 * (60.0 - 30.0)
    assert f[0] == pytest.approx([0, 0.75 * spring, 0], abs=1e-9)
    assert f[1] == pytest.approx([0, 0.25 * spring, 0], abs=1e-9)
    assert f[2] == pytest.approx([0, -0.75 * spring, 0], abs=1e-9)


@pytest.mark.parametrize("shape", ["box", "sphere", "cylinder"])
def test_boundary_closed_form(device, shape):
    # a bead 20 nm from one wall (and far from the rest): U = 100 exp(-(20 - 10)/2.7), F = U/2.7 inward
    boundary = {"box": {"shape": "box", "size": [2000.0] * 3},
                "sphere": {"shape": "sphere", "radius": 1000.0},
                "cylinder": {"shape": "cylinder", "radius": 1000.0, "height": 2000.0}}[shape]
    boundary["shift"] = 10.0
    beads = np.array([[1980.0, C, C], [1880.0, C, C]])
    from warpmedyan import Scene, Simulation

    scene = Scene.from_dict({"boundary": boundary, "filaments": [{"beads": beads.tolist(), "monomers": 37}]})
    sim = Simulation(scene, device=device, seed=0)
    u = 100.0 * math.exp(-(20.0 - 10.0) / 2.7)
    assert sim.energy()["boundary"] == pytest.approx(u, rel=1e-9)
    f = sim.forces()
    stretch = 100.0 * 108 / (37 * 2.7) * (100.0 - 37 * 2.7)
    assert f[0, 0] == pytest.approx(-u / 2.7 - stretch, rel=1e-9)


def test_boundary_is_finite_at_and_beyond_the_wall(device):
    beads = np.array([[0.0, C, C], [100.0, C, C]])
    sim = make_sim([(beads, 37)], device=device, shift=100.0)
    e0 = sim.energy()["boundary"]
    assert math.isfinite(e0) and e0 > 1e17
    with_outside = beads.copy()
    with_outside[0, 0] = -50.0
    sim.set_bead_positions(with_outside)
    e1 = sim.energy()["boundary"]
    f = sim.forces()
    assert math.isfinite(e1) and e1 > e0 and np.all(np.isfinite(f)) and f[0, 0] > 0


def test_external_force_and_pinning_energy(device):
    from warpmedyan import Scene, Simulation

    data = {"boundary": {"shape": "box", "size": [2000.0] * 3, "shift": 10.0},
            "filaments": [{"beads": line(2, 27.0).tolist(), "monomers": 10, "pinned": [0],
                           "forces": [{"bead": 1, "force": [5.0, 0.0, 0.0]}]}],
            "minimizer": {"force_tolerance": 1e-3}}
    sim = Simulation(Scene.from_dict(data), device=device, seed=0)
    assert sim.energy()["external"] == pytest.approx(0.0, abs=1e-12)
    assert sim.forces()[1] == pytest.approx([5.0, 0, 0], abs=1e-9)
    result = sim.minimize()
    # the pinned bead stays put; the spring stretches by F / K_eff, K_eff = 100 * 108 / 27 = 400 pN/nm, to
    # within the residual force over K_eff: 1e-3 pN / 400 pN/nm
    x = sim.bead_positions()
    assert x[0] == pytest.approx(line(1, 0)[0], abs=1e-12)
    assert x[1, 0] - x[0, 0] == pytest.approx(27.0 + 5.0 / 400.0, abs=1e-3 / 400.0)
    assert result.converged


def random_network(rng, n_fil=6, n_cyl=3, low=150.0, high=450.0):
    fils = []
    for _ in range(n_fil):
        start = rng.uniform(low, high, size=3)
        d = rng.normal(size=3)
        beads = start + np.arange(n_cyl + 1)[:, None] * 30.0 * d / np.linalg.norm(d)
        beads += rng.normal(scale=2.0, size=beads.shape)
        fils.append((beads, list(rng.integers(8, 14, size=n_cyl))))
    return fils


def network_sim(seed, device, precision="float64", volume=False, box=600.0):
    """Six filaments of three 22–35 nm cylinders with a linker and a motor; in a 600 nm box some beads
    feel the walls, in a larger box none does."""
    rng = np.random.default_rng(seed)
    fils = random_network(rng, low=0.5 * box - 150.0, high=0.5 * box + 150.0)
    link = {"filaments": [0, 1], "positions": [0.3, 0.7], "rest_length": 35.0}
    motor = {"filaments": [2, 3], "positions": [0.5, 0.2], "heads": 17, "rest_length": 180.0}
    mech = {} if volume else {"volume_k": 0.0}
    return make_sim(fils, device=device, precision=precision, box=box, shift=100.0, linkers=[link],
                    motors=[motor], mechanics=mech)


@pytest.mark.parametrize("seed", [1, 2])
def test_finite_differences(device, seed):
    sim = network_sim(seed, device, volume=True)
    fd = finite_difference_forces(sim)
    assert relative_error(sim.forces(), fd) < 1e-6


def test_net_force_vanishes_without_external_terms(device):
    sim = network_sim(3, device, volume=True, box=3000.0)  # beads >= 1000 nm from the walls
    f = sim.forces()
    assert np.abs(f.sum(axis=0)).max() < 1e-8 * np.abs(f).max()


@pytest.mark.parametrize("seed", [4, 5])
def test_against_numpy_reference(device, seed):
    sim = network_sim(seed, device)
    st = sim.state
    x = sim.bead_positions()
    b0, b1 = st.cylinders.host("bead0"), st.cylinders.host("bead1")
    mono, nxt = st.cylinders.host("monomers"), st.cylinders.host("next")
    es, fs = ref.stretching(x, b0, b1, mono, 100.0)
    eb, fb = ref.bending(x, b0, b1, nxt, mono, 672.0)
    el, fl = ref.springs(x, b0, b1, st.linkers.host("end_cyl"), st.linkers.host("end_frac"),
                         st.linkers.host("stiffness"), st.linkers.host("rest_length"))
    em, fm = ref.springs(x, b0, b1, st.motors.host("end_cyl"), st.motors.host("end_frac"),
                         st.motors.host("stiffness"), st.motors.host("rest_length"))
    ew, fw = ref.boundary(x, "box", np.full(3, 600.0), 0.0, 100.0, 2.7, 100.0)
    e = sim.energy()
    for term, value in [("stretching", es), ("bending", eb), ("linkers", el), ("motors", em), ("boundary", ew)]:
        assert e[term] == pytest.approx(value, rel=1e-10), term
    assert relative_error(sim.forces(), fs + fb + fl + fm + fw) < 1e-10


def test_float32_against_float64(device):
    f64 = network_sim(6, device, "float64", volume=True)
    f32 = network_sim(6, device, "float32", volume=True)
    e64, e32 = f64.energy(), f32.energy()
    for term in e64:
        assert e32[term] == pytest.approx(e64[term], rel=TOLERANCE["float32"], abs=1e-6), term
    assert relative_error(f32.forces(), f64.forces()) < TOLERANCE["float32"]
