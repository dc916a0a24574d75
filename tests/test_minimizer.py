"""Conjugate-gradient minimizer: monotone energy, convergence on a large random network, Euler buckling
of a clamped chain at the load derived from its discrete energy, and honest failure reports."""

import math
import warnings

import numpy as np
import pytest

from conftest import make_sim
from warpmedyan import Scene, Simulation
from warpmedyan.mechanics import MinimizationError


def random_network_scene(count, box=2000.0, monomers=100):
    return Scene.from_dict({
        "boundary": {"shape": "box", "size": [box] * 3, "shift": 100.0},
        "random_filaments": {"count": count, "monomers": monomers},
    })


def test_energy_never_increases(device):
    sim = Simulation(random_network_scene(60, box=800.0), device=device, seed=5)
    # perturb the beads so every term has something to relax
    rng = np.random.default_rng(0)
    sim.set_bead_positions(sim.bead_positions() + rng.normal(scale=1.5, size=sim.bead_positions().shape))
    result = sim.minimize(trace=True)
    assert result.converged
    trace = np.array(result.energy_trace)
    assert len(trace) == result.iterations + 1
    assert np.all(np.diff(trace) <= 1e-12 * np.abs(trace[:-1]))
    assert result.energy["total"] < result.energy_before["total"]


def test_converges_on_500_filament_network(device):
    sim = Simulation(random_network_scene(500), device=device, seed=2)
    assert sim.state.cylinders.count == 1500
    # jiggle every bead by ~1 nm so that stretching, bending and exclusion all start far from balance
    x = sim.bead_positions()
    sim.set_bead_positions(x + np.random.default_rng(3).normal(scale=1.0, size=x.shape))
    result = sim.minimize()
    assert result.energy_before["stretching"] > 1e3 * sim.scene.minimizer.force_tolerance
    assert result.converged and result.max_force < sim.scene.minimizer.force_tolerance
    assert math.isfinite(result.energy["total"])
    assert result.energy["volume_exclusion"] <= result.energy_before["volume_exclusion"]


# --- Euler buckling of a discrete clamped–free chain -------------------------------------------------
# A filament of N cylinders of 10 monomers (l0 = 27 nm) has bending K_b = 672 pN nm x 108/27 = 2688 pN nm per
# joint and stretching K_s = 100 x 108/27 = 400 pN/nm. Beads 0 and 1 are pinned (the first cylinder is
# clamped); a force F presses the last bead toward the clamp. With phi_k the angle of free link k (k = 1..M,
# M = N - 1) and phi_0 = 0, the small-angle energy is
#     U = K_b/2 sum_k (phi_k - phi_{k-1})^2  -  F l/2 sum_k phi_k^2,      l = l0 - F/K_s (compressed links),
# so the straight chain is stable while K_b A - F l I is positive definite, A the M x M matrix of the first
# sum (tridiagonal 2, -1; last diagonal entry 1). The critical load is F_c = K_b lambda_min(A) / l.
N_CYL = 7
L0 = 27.0
K_BEND = 672.0 * 108.0 / L0
K_STRETCH = 100.0 * 108.0 / L0


def critical_load(m=N_CYL - 1, compressed=True):
    A = 2.0 * np.eye(m) - np.eye(m, k=1) - np.eye(m, k=-1)
    A[-1, -1] = 1.0
    lam = np.linalg.eigvalsh(A).min()
    f = K_BEND * lam / L0
    for _ in range(20 if compressed else 0):  # fixed point for the compressed link length
        f = K_BEND * lam / (L0 - f / K_STRETCH)
    return f


def buckling_sim(load, device):
    start = np.array([1000.0, 1000.0, 1000.0])
    beads = start + np.arange(N_CYL + 1)[:, None] * np.array([L0, 0.0, 0.0])
    beads[2:, 1] += 0.05 * np.arange(N_CYL - 1) ** 2  # a slight bend (1.25 nm at the tip)
    data = {
        "boundary": {"shape": "box", "size": [2000.0] * 3, "shift": 10.0},
        "mechanics": {"volume_k": 0.0},
        "minimizer": {"force_tolerance": 1e-4, "max_iterations": 20000},
        "filaments": [{"beads": beads.tolist(), "monomers": 10, "pinned": [0, 1],
                       "forces": [{"bead": N_CYL, "force": [-load, 0.0, 0.0]}]}],
    }
    return Simulation(Scene.from_dict(data), device=device, seed=0)


def tip_deflection(sim):
    x = sim.bead_positions()
    return float(np.linalg.norm(x[-1, 1:] - x[0, 1:]))


def test_critical_load_derivation():
    # many links: Euler's clamped-free load pi^2 kappa / (4 L^2), kappa = K_b l0, L = M l0
    m = 400
    continuum = math.pi**2 * K_BEND * L0 / (4.0 * (m * L0) ** 2)
    assert critical_load(m, compressed=False) == pytest.approx(continuum, rel=5e-3)


@pytest.mark.parametrize("ratio", [0.9, 1.1])
def test_clamped_chain_buckles_above_the_critical_load(device, ratio):
    fc = critical_load()
    sim = buckling_sim(ratio * fc, device)
    result = sim.minimize()
    assert result.converged, result.reason
    if ratio < 1:
        # returned straight: from 1.25 nm to the residual left by the 1e-4 pN force tolerance (the
        # softest mode at 0.9 F_c has a stiffness of a few 1e-3 pN/nm, so a few 1e-2 nm)
        assert tip_deflection(sim) < 0.05
    else:
        assert tip_deflection(sim) > 0.1 * N_CYL * L0  # buckled


def test_non_convergence_is_reported():
    sim = Simulation(random_network_scene(30, box=800.0), device="cpu", seed=1)
    sim.set_bead_positions(sim.bead_positions() + np.random.default_rng(1).normal(scale=3.0, size=(
        sim.state.beads.count, 3)))
    object.__setattr__(sim.scene.minimizer, "max_iterations", 2)
    with pytest.warns(RuntimeWarning, match="did not converge"):
        result = sim.minimize()
    assert not result.converged and result.iterations == 2
    assert "max_iterations" in result.reason
    assert sim.unconverged_minimizations == 1


def test_nan_stops_with_a_clear_error():
    beads = np.array([[1000.0, 1000.0, 1000.0], [1027.0, 1000.0, 1000.0]])
    sim = make_sim([(beads, 10)])
    x = sim.bead_positions()
    x[1] = np.nan
    sim.set_bead_positions(x)
    with pytest.raises(MinimizationError, match="NaN or infinite"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sim.minimize()
