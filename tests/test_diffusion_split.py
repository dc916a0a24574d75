"""Diffusion split from the reactions (warpmedyan/diffusion_split.py, ``[chemistry] diffusion_step``): the
transition matrices against closed forms, the multinomial transport against its law with stated
bounds, pure diffusion through a Simulation against the closed form, conservation of actin with
reactions, a batch against separate runs, and the scene keys."""

import dataclasses
import json
import math

import numpy as np
import pytest

from warpmedyan import Scene, Simulation
from warpmedyan.batch import Batch, replica_seed
from warpmedyan.chemistry import CompartmentGrid
from warpmedyan.diffusion_split import DiffusionPropagator, transition_matrix
from warpmedyan.scene import SceneError

H = 500.0  # nm, compartment edge
D = 2.0e7  # nm²/s, G-actin's 20 µm²/s
K = D / H**2  # 1/s, the jump rate across one face


def chain_scene(n: int, **chemistry) -> Scene:
    """A row of n cubic compartments (reflecting ends), G-actin only, no filaments."""
    return Scene.from_dict({"boundary": {"shape": "box", "size": [n * H, H, H]}, "compartments": {"size": [H] * 3},
                            "chemistry": {"actin": {"concentration": 1.0, "diffusion": D / 1e6}, **chemistry}})


def chain_transition(n: int, t: float) -> np.ndarray:
    """exp(G t) for the path of n compartments, jump rate K each way: the generator's eigenvectors are
    the discrete cosines φ_m(i) = c_m cos(π m (i + ½)/n), eigenvalues −2K(1 − cos(π m/n))."""
    i = np.arange(n)
    T = np.full((n, n), 1.0 / n)
    for m in range(1, n):
        phi = math.sqrt(2.0 / n) * np.cos(math.pi * m * (i + 0.5) / n)
        T += np.outer(phi, phi) * math.exp(-2.0 * K * (1.0 - math.cos(math.pi * m / n)) * t)
    return T


def test_transition_matrix_of_a_chain_is_the_closed_form():
    scene = chain_scene(5)
    grid = CompartmentGrid(scene.boundary, scene.compartment_size)
    for t in (1e-4, 0.003, 0.05):
        np.testing.assert_allclose(transition_matrix(grid, D, t), chain_transition(5, t), atol=1e-12)


def test_transition_matrix_with_unequal_volumes_is_the_two_state_law():
    # a 750 nm box in 500 nm compartments: the second is half inside, so k_12 = K and k_21 = 2K, and
    # T_11 = (k_21 + k_12 e^{−(k_12 + k_21) t}) / (k_12 + k_21); the stationary split is 2 : 1, as the volumes
    scene = Scene.from_dict({"boundary": {"shape": "box", "size": [1.5 * H, H, H]}, "compartments": {"size": [H] * 3}})
    grid = CompartmentGrid(scene.boundary, scene.compartment_size)
    assert np.allclose(grid.fraction, [1.0, 0.5])
    k12, k21 = K, 2.0 * K
    for t in (1e-3, 0.01, 1.0):
        decay = math.exp(-(k12 + k21) * t)
        expected = np.array([[k21 + k12 * decay, k12 * (1 - decay)], [k21 * (1 - decay), k12 + k21 * decay]])
        np.testing.assert_allclose(transition_matrix(grid, D, t), expected / (k12 + k21), atol=1e-12)


def test_transport_draws_the_multinomial_law():
    # 3000 molecules in the first of 4 compartments, moved 400 times (400 grid indices): per compartment j
    # the mean of the draws is within 4 standard errors of 3000 T_0j, their variance within 20% of
    # 3000 T_0j (1 − T_0j) (the relative error of a variance from 400 draws is about 7%), and every draw
    # keeps the 3000
    scene = chain_scene(4, diffusion_step=0.005, window=0.005)
    sim = Simulation(scene, device="cpu", seed=3)
    step = scene.chemistry.diffusion_step
    p = chain_transition(4, step)[0]
    counts = np.zeros(sim.network.slots, dtype=np.int64)
    counts[0] = 3000
    draws = np.array([sim.transport.apply(counts, k)[:4] for k in range(1, 401)])
    assert np.all(draws.sum(axis=1) == 3000)
    mean, var = 3000 * p, 3000 * p * (1 - p)
    assert np.all(np.abs(draws.mean(axis=0) - mean) <= 4 * np.sqrt(var / 400))
    np.testing.assert_allclose(draws.var(axis=0, ddof=1), var, rtol=0.2)
    np.testing.assert_array_equal(sim.transport.apply(counts, 7), sim.transport.apply(counts, 7))
    other = DiffusionPropagator(sim.network, sim.grid, {"actin": D}, step, seed=4)
    assert any(not np.array_equal(other.apply(counts, k), sim.transport.apply(counts, k)) for k in range(1, 4))


def test_stops_fall_on_the_grid():
    scene = chain_scene(2, diffusion_step=0.004, window=0.01)
    transport = Simulation(scene, device="cpu", seed=1).transport
    assert transport.stops(0.0, 0.01) == pytest.approx([0.004, 0.008, 0.01])
    assert transport.stops(0.01, 0.02) == pytest.approx([0.012, 0.016, 0.02])
    assert transport.stops(0.008, 0.012) == pytest.approx([0.012])
    assert transport.index(0.012) == 3 and transport.index(0.01) is None


def test_pure_diffusion_through_a_simulation_is_the_closed_form(device):
    # G-actin alone (no filaments, so no reaction fires), all 2000 copies put in the first of 4
    # compartments, then 4 windows of 10 ms split every 2.5 ms: the split is exact for free molecules,
    # so the copies are multinomial(2000, exp(G · 0.04 s)[0]); each compartment within 4 σ
    scene = chain_scene(4, diffusion_step=0.0025)
    sim = Simulation(scene, device=device, seed=5)
    assert all(kind != "diffusion" for kind in sim.network.kind)
    counts = np.zeros(sim.network.slots, dtype=np.int64)
    counts[0] = 2000
    sim.engine.set_copy_numbers(counts)
    for _ in range(4):
        sim.advance_chemistry(0.01)
    p = chain_transition(4, 0.04)[0]
    got = sim.copy_numbers("actin")
    assert got.sum() == 2000
    assert np.all(np.abs(got - 2000 * p) <= 4 * np.sqrt(2000 * p * (1 - p)))
    assert got[0] < 0.5 * 2000  # it spread: without transport all 2000 would still be there


def actomyosin(step: float) -> Scene:
    return Scene.from_dict({"boundary": {"shape": "box", "size": [1000.0] * 3}, "compartments": {"size": [500.0] * 3},
                            "random_filaments": {"count": 8, "monomers": 60},
                            "chemistry": {"diffusion_step": step, "actin": {"concentration": 5.0},
                                          "formin": {"concentration": 0.05, "nucleation": 0.5},
                                          "alpha_actinin": {"concentration": 1.0}, "myosin": {"concentration": 0.2}}})


def total_actin(sim: Simulation) -> int:
    """Free G-actin plus the monomers of every live filament."""
    cyl = sim.state.cylinders
    return int(sim.copy_numbers("actin").sum() + cyl.host("monomers")[cyl.host("filament") >= 0].sum())


@pytest.mark.parametrize("engine", ["nrm", "tau"])
def test_split_conserves_actin_and_batches_like_separate_runs(engine):
    scene = actomyosin(0.005)
    assert_conserved_and_batched(dataclasses.replace(scene, chemistry=dataclasses.replace(
        scene.chemistry, engine=engine, tau_exact_below=0.0)))  # tau: always leap


def assert_conserved_and_batched(scene: Scene) -> None:
    """Three windows of two replicas of ``scene``: each conserves its actin, and a batch stepped together
    (the batch's rounds of stops, as on a GPU) gives each replica's copy numbers and positions, bit for bit."""
    batch = Batch(scene, replicas=2, device="cpu", seed=21, together=True)
    alone = [Simulation(scene, device="cpu", seed=replica_seed(21, r)) for r in range(2)]
    before = [total_actin(s) for s in alone]
    for _ in range(3):
        batch.step()
        for s in alone:
            s.step()
    for r, sim in enumerate(alone):
        assert total_actin(sim) == before[r]
        assert sim.engine.events().sum() > 0
        np.testing.assert_array_equal(batch.sims[r].engine.copy_numbers(), sim.engine.copy_numbers())
        np.testing.assert_array_equal(batch.sims[r].bead_positions(), sim.bead_positions())


@pytest.mark.parametrize("chemistry, fragment", [
    ({"diffusion_step": -0.001}, "'chemistry.diffusion_step' must be >= 0"),
    ({"diffusion_step": 0.02, "window": 0.01}, "must not exceed 'chemistry.window'"),
    ({"diffusion_step": "fast"}, "'chemistry.diffusion_step' must be a number"),
])
def test_bad_diffusion_steps_are_rejected(chemistry, fragment):
    with pytest.raises(SceneError, match=fragment.replace("(", r"\(").replace(".", r"\.")):
        chain_scene(2, **chemistry)


def test_a_split_on_too_many_compartments_is_rejected():
    data = {"boundary": {"shape": "box", "size": [20000.0] * 3}, "compartments": {"size": [H] * 3},
            "chemistry": {"diffusion_step": 0.001, "actin": {"concentration": 1.0}}}
    with pytest.raises(SceneError, match="compartments.size"):
        Scene.from_dict(data)


def test_resume_with_a_split_equals_the_uninterrupted_run(tmp_path):
    # a step of 4 ms that does not divide the 10 ms window: the transports fall inside windows and the
    # checkpoint at 0.1 s lies between two of them; the resumed run must draw what the whole one drew
    data = {"boundary": {"shape": "box", "size": [1000.0] * 3}, "compartments": {"size": [500.0] * 3},
            "random_filaments": {"count": 6, "monomers": 60},
            "chemistry": {"diffusion_step": 0.004, "actin": {"concentration": 3.0},
                          "alpha_actinin": {"concentration": 0.5}, "myosin": {"concentration": 0.05}},
            "run": {"time": 0.2, "snapshot_interval": 0.05}}
    resumed, whole = resumed_and_whole(data, tmp_path)
    assert resumed.transport is not None
    np.testing.assert_array_equal(resumed.engine.copy_numbers(), whole.engine.copy_numbers())
    np.testing.assert_array_equal(resumed.state.bead_positions(), whole.state.bead_positions())


def resumed_and_whole(data: dict, tmp_path) -> tuple[Simulation, Simulation]:
    """The scene ``data`` (its run to 0.2 s) run whole, and run to 0.1 s, then resumed from that trajectory
    to 0.2 s: (resumed, whole), seed 9 on the CPU."""
    whole = Simulation(Scene.from_dict(data), device="cpu", seed=9)
    whole.run(out=tmp_path / "whole.vtkhdf")
    part = Simulation(Scene.from_dict(data), device="cpu", seed=9)
    part.run(until=0.1, out=tmp_path / "part.vtkhdf")
    resumed, writer = Simulation.resume(tmp_path / "part.vtkhdf")
    resumed.run(until=0.2, writer=writer)
    return resumed, whole


def test_the_cli_rejects_a_bad_step_and_check_reports_a_good_one(tmp_path):
    from test_cli import run_cli

    bad = tmp_path / "bad.toml"
    bad.write_text('[boundary]\nshape = "box"\nsize = [1000.0, 1000.0, 1000.0]\n'
                   "[chemistry]\nwindow = 0.01\ndiffusion_step = 0.05\n[chemistry.actin]\nconcentration = 1.0\n")
    result = run_cli("run", bad, "--out", tmp_path / "bad.vtkhdf", "--device", "cpu")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "chemistry.diffusion_step" in result.stderr and not (tmp_path / "bad.vtkhdf").exists()
    good = tmp_path / "good.toml"
    good.write_text(bad.read_text().replace("diffusion_step = 0.05", "diffusion_step = 0.004"))
    result = run_cli("check", good, "--json")
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["chemistry"]["diffusion_step_s"] == 0.004


def test_a_clamped_species_is_not_moved():
    # clamped G-actin is a buffered reservoir: its copy numbers never change, transport included
    scene = Scene.from_dict({"boundary": {"shape": "box", "size": [3 * H, H, H]}, "compartments": {"size": [H] * 3},
                             "chemistry": {"diffusion_step": 0.005,
                                           "actin": {"concentration": 1.0, "clamped": True},
                                           "alpha_actinin": {"concentration": 0.5}}})
    sim = Simulation(scene, device="cpu", seed=2)  # no filaments: nothing binds, the α-actinin only moves
    assert [sim.network.species[slots[0] // sim.grid.count] for slots, *_ in sim.transport.blocks] == ["alpha_actinin"]
    before = sim.copy_numbers("actin").copy()
    linkers = sim.copy_numbers("alpha_actinin").copy()
    for _ in range(5):
        sim.advance_chemistry(0.01)
    np.testing.assert_array_equal(sim.copy_numbers("actin"), before)
    moved = sim.copy_numbers("alpha_actinin")
    assert moved.sum() == linkers.sum() and not np.array_equal(moved, linkers)
