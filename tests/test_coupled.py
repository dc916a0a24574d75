"""Physics of the coupled loop (chemistry windows, minimization, force-dependent rates) against a
derived answer: a filament growing against a wall stalls where the ratchet-reduced on-rate balances
the off-rate."""

import math

import numpy as np

from warpmedyan import Scene, Simulation
from warpmedyan.chemistry import COPIES_PER_UM_NM3


def test_a_filament_stalls_against_the_wall_where_the_ratchet_balances_depolymerization():
    # A cantilever along +x (beads 0 and 1 pinned) whose barbed end starts 20 nm beyond the barrier's
    # a0 = 100 nm from the wall at x = 1000 nm, with G-actin clamped at c and only barbed-end chemistry.
    # After n more monomers the end is d_n = d_0 - 2.7 n from the wall, the wall pushes back with
    # F(n) = (ε/λ) exp(-(d_n - a0)/λ), and the end length is a birth–death chain with birth
    # k_on c exp(-F(n)/F0) and death k_off. Its stationary law is
    #     p(n+1)/p(n) = (k_on c / k_off) exp(-F(n)/F0),
    # which stalls near F = F0 ln(k_on c / k_off) = 3.2 pN, about 6.6 nm beyond a0. The compression of
    # the stiff 1-to-40-monomer end cylinder under a few pN is below 0.05 nm and is neglected.
    eps, lam, a0, f0 = 100.0, 2.7, 100.0, 1.5
    x_end, d0 = 880.0, 120.0
    beads = [[x_end - 60 * 2.7, 500.0, 500.0], [x_end - 20 * 2.7, 500.0, 500.0], [x_end, 500.0, 500.0]]
    window = 0.02
    data = {"boundary": {"shape": "box", "size": [1000.0] * 3, "repulsion": eps, "screening_length": lam,
                         "shift": a0},
            "compartments": {"size": [1000.0] * 3},
            "filaments": [{"beads": beads, "monomers": [40, 20], "pinned": [0, 1]}],
            "chemistry": {"window": window,
                          "actin": {"concentration": 1.0, "clamped": True, "barbed_on": 11.6, "barbed_off": 1.4,
                                    "pointed_on": 0.0, "pointed_off": 0.0, "destruction": 0.0,
                                    "ratchet_force": f0}}}
    sim = Simulation(Scene.from_dict(data), device="cpu", seed=7)
    nv = COPIES_PER_UM_NM3 * 1e9
    k_on_c = 11.6 * round(nv) / nv
    n = np.arange(-30, 30)
    force = eps / lam * np.exp(-(d0 - 2.7 * n - a0) / lam)
    log_p = np.concatenate([[0.0], np.cumsum(np.log(k_on_c / 1.4) - force[:-1] / f0)])
    p = np.exp(log_p - log_p.max())
    p /= p.sum()
    expected = float((n * p).sum())
    sd = math.sqrt(float(((n - expected) ** 2 * p).sum()))
    plus0 = int(sim.state.filaments.host("plus")[0])
    for _ in range(int(5.0 / window)):  # burn-in: the first few monomers take under a second
        sim.step()
    samples = []
    for _ in range(int(60.0 / window)):
        sim.step()
        samples.append(int(sim.state.filaments.host("plus")[0]) - plus0)
    # the chain relaxes in about 1/k_off = 0.7 s, so 60 s hold about 85 independent samples
    assert abs(np.mean(samples) - expected) < 4 * sd / math.sqrt(85) + 0.1
    assert 3.0 < expected < 6.0  # it stalled short of the wall, a few monomers in
    x = sim.state.bead_positions()
    assert 1000.0 - x[:, 0].max() > a0 - 10.0


def radius_of_gyration(sim) -> float:
    x = sim.state.bead_positions()
    return float(np.sqrt(((x - x.mean(axis=0)) ** 2).sum(axis=1).mean()))


def test_motors_contract_a_crosslinked_network_and_nothing_else_does():
    # 30 random filaments of 270 nm in a 1 µm box, no polymerization, α-actinin binding, with and
    # without NMII. Walking loads the motor springs (rest lengths kept from binding), the minimizer
    # pulls the filaments together, and the radius of gyration of the beads falls; without motors
    # nothing drives the relaxed network and it stays put.
    def run(myosin):
        still = {"concentration": 0.0, "barbed_on": 0.0, "barbed_off": 0.0, "pointed_on": 0.0, "pointed_off": 0.0,
                 "destruction": 0.0}
        data = {"boundary": {"shape": "box", "size": [1000.0] * 3}, "compartments": {"size": [1000.0] * 3},
                "random_filaments": {"count": 30, "monomers": 100},
                "chemistry": {"window": 0.05, "actin": still, "alpha_actinin": {"concentration": 1.0, "binding": 5.0},
                              "myosin": {"concentration": myosin, "binding": 5.0}}}
        sim = Simulation(Scene.from_dict(data), device="cpu", seed=3)
        sim.minimize()
        before = radius_of_gyration(sim)
        for _ in range(25):
            sim.step()
        return before, radius_of_gyration(sim), sim.state.motors.count

    rg0, rg1, motors = run(0.2)
    assert motors > 50 and rg1 < 0.95 * rg0
    rg0, rg1, motors = run(0.0)
    assert motors == 0 and abs(rg1 / rg0 - 1) < 0.005
