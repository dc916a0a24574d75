"""Numerical stability at the extremes: stiff constants, one-monomer cylinders, coincident and crossing
cylinders, beads on the wall, a packed compartment. Nothing may become NaN or infinite."""

import warnings

import numpy as np
import pytest

from conftest import make_sim
from warpmedyan import Scene, Simulation

C = 1000.0


def assert_finite(sim, result):
    assert all(np.isfinite(v) for v in result.energy.values()), result.energy
    assert np.all(np.isfinite(sim.bead_positions()))
    assert np.all(np.isfinite(sim.forces()))


def relax(sim):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return sim.minimize()


def test_stiffness_times_1000(device):
    beads = C + np.array([[0, 0, 0], [108, 3, 0], [216, -2, 4], [324, 5, 1]], float)
    sim = make_sim([(beads, 40)], device=device, mechanics={"stretching_k": 1e5, "bending_k": 6.72e5})
    result = relax(sim)
    assert result.converged
    assert_finite(sim, result)
    # a stiff chain relaxes to straight: all bond angles near zero
    x = sim.bead_positions()
    d = np.diff(x, axis=0)
    cos = np.einsum("ij,ij->i", d[:-1], d[1:]) / np.linalg.norm(d[:-1], axis=1) / np.linalg.norm(d[1:], axis=1)
    assert np.all(cos > 1 - 1e-6)


def test_one_monomer_cylinders(device):
    rng = np.random.default_rng(0)
    beads = C + np.arange(11)[:, None] * np.array([2.7, 0, 0]) + rng.normal(scale=0.3, size=(11, 3))
    sim = make_sim([(beads, 1)], device=device)
    result = relax(sim)
    assert result.converged
    assert_finite(sim, result)
    # stretching K_eff = 100 * 108 / 2.7 = 4000 pN/nm holds every cylinder at 2.7 nm
    assert np.linalg.norm(np.diff(sim.bead_positions(), axis=0), axis=1) == pytest.approx(2.7, abs=1e-3)


@pytest.mark.parametrize("layout", ["coincident", "crossing"])
def test_coincident_and_crossing_cylinders(device, layout):
    a = C + np.array([[0, 0, 0], [108, 0, 0]], float)
    # crossing: 0.5 nm apart (exactly coplanar and symmetric, the net force vanishes: a saddle)
    b = a.copy() if layout == "coincident" else C + np.array([[54, -54, 0.5], [54, 54, 0.5]], float)
    sim = make_sim([(a, 40), (b, 40)], device=device)
    before = sim.energy()["volume_exclusion"]
    assert np.isfinite(before) and before > 0
    result = relax(sim)
    assert_finite(sim, result)
    assert result.energy["volume_exclusion"] < before


def test_beads_exactly_on_the_boundary(device):
    beads = np.array([[0.0, C, C], [108.0, C, C], [216.0, C, C]])
    sim = make_sim([(beads, 40)], device=device, shift=100.0)
    e = sim.energy()
    assert np.isfinite(e["boundary"]) and e["boundary"] > 1e17
    result = relax(sim)
    assert_finite(sim, result)
    assert sim.bead_positions()[0, 0] > 0.0  # pushed back inside


def test_a_thousand_cylinders_in_one_compartment(device):
    # 250 straight filaments of four 27 nm cylinders at random inside one 500 nm compartment
    scene = Scene.from_dict({
        "boundary": {"shape": "box", "size": [500.0] * 3, "shift": 20.0},
        "filaments": [{"beads": (np.array([[0, 0, 0], [27, 0, 0], [54, 0, 0], [81, 0, 0], [108, 0, 0]]) + p).tolist(),
                       "monomers": 10} for p in np.random.default_rng(5).uniform(30, 360, size=(250, 3))],
        "minimizer": {"max_iterations": 100},
    })
    sim = Simulation(scene, device=device, seed=4)
    assert sim.state.cylinders.count == 1000
    result = relax(sim)
    assert_finite(sim, result)
    assert result.energy["total"] < result.energy_before["total"]
