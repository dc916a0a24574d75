"""Diffusion channels per compartment (``[chemistry] diffusion_channels = "compartment"``, the exact NRM's
default; ReactionNetwork.add_diffusion(per="compartment")): one channel per species and compartment whose
firing draws the neighbour. Against the closed form of a chain and the transition matrix of a sphere's grid
(unequal jump rates, so the draw's probabilities matter), with stated bounds and fixed seeds; the
per-direction network's process is the same, so both are held to the same law; conservation and a batch
against separate runs with the filaments' reactions; and the refusals where it does not apply."""

import dataclasses
import json

import h5py
import numpy as np
import pytest
from test_diffusion_split import D, H, actomyosin, assert_conserved_and_batched, chain_transition, resumed_and_whole

from warpmedyan import Scene, Simulation, cli
from warpmedyan.batch import Batch, replica_paths
from warpmedyan.chemistry import CompartmentGrid, NRMEngine, ReactionNetwork
from warpmedyan.diffusion_split import transition_matrix
from warpmedyan.scene import SceneError
from warpmedyan.tau_leaping import TauLeapEngine

def spread(grid: CompartmentGrid, per: str, start: int, copies: int, t: float, device: str, replicas: int):
    """Mean copies per compartment over ``replicas`` runs of pure diffusion from ``copies`` in ``start``."""
    net = ReactionNetwork(["G"], grid.count)
    net.add_diffusion("G", D, grid, per=per)
    counts = np.zeros(grid.count, dtype=int)
    counts[start] = copies
    eng = NRMEngine(net, counts, device, seed=17, replicas=replicas)
    eng.advance(0.5 * t)
    eng.advance(0.5 * t)  # two windows: a jump across the window's edge stays exact
    got = eng.copy_numbers()
    assert np.all(got.sum(axis=1) == copies)
    return net, got.mean(axis=0)


@pytest.mark.parametrize("per", ["compartment", "direction"])
def test_a_chain_spreads_as_the_closed_form(device, per):
    # 5 cubes in a row, 200 copies in the second (whose jumps go left or right with probability 1/2 each):
    # independent walkers, so each replica's count in compartment c is Binomial(200, p_c), p = exp(G t)[1];
    # the mean over 400 replicas within 5 standard errors
    scene = Scene.from_dict({"boundary": {"shape": "box", "size": [5 * H, H, H]}, "compartments": {"size": [H] * 3}})
    grid = CompartmentGrid(scene.boundary, scene.compartment_size)
    net, mean = spread(grid, per, 1, 200, 0.004, device, 400)
    assert net.channels == (5 if per == "compartment" else 8)
    p = chain_transition(5, 0.004)[1]
    assert np.all(np.abs(mean - 200 * p) <= 5 * np.sqrt(200 * p * (1 - p) / 400))


def test_a_spheres_grid_spreads_as_its_transition_matrix(device):
    # a sphere cut into 4 × 4 × 4 compartments: the partial ones have unequal jump rates to their
    # neighbours, so the drawn direction must follow k_ij / Σ_j k_ij. 300 copies in a corner-side
    # compartment, 300 replicas, t = 3 ms (about half a relaxation time); reference exp(G t) from the
    # split's eigendecomposition (tests/test_diffusion_split.py checks it against closed forms)
    scene = Scene.from_dict({"boundary": {"shape": "sphere", "radius": 500.0, "shift": 10.0},
                             "compartments": {"size": [250.0, 250.0, 250.0]}})
    grid = CompartmentGrid(scene.boundary, scene.compartment_size)
    live = np.flatnonzero(grid.fraction > 0)
    partial = live[np.argmin(grid.fraction[live])]  # the most cut one: the most unequal rates
    net, mean = spread(grid, "compartment", partial, 300, 0.003, device, 300)
    assert net.channels == len(live)
    p = np.zeros(grid.count)
    p[live] = transition_matrix(grid, D, 0.003)[np.searchsorted(live, partial)]
    assert np.all(np.abs(mean - 300 * p) <= 5 * np.sqrt(300 * p * (1 - p) / 300) + 1e-12)


def test_with_reactions_actin_is_conserved_and_a_batch_is_its_separate_runs():
    scene = actomyosin(0.0)
    scene = dataclasses.replace(scene, chemistry=dataclasses.replace(scene.chemistry, diffusion_channels="compartment"))
    assert sum(kind == "diffusion" for kind in Simulation(scene, device="cpu", seed=1).network.kind) == 4 * 8
    assert_conserved_and_batched(scene)


@pytest.mark.parametrize("chemistry, fragment", [
    ({"diffusion_channels": "face"}, "'chemistry.diffusion_channels' must be one of"),
    ({"diffusion_channels": "compartment", "engine": "tau"}, "needs 'chemistry.engine' = \"nrm\""),
    ({"diffusion_channels": "compartment", "diffusion_step": 0.005}, "'chemistry.diffusion_step' = 0 (no split)"),
])
def test_where_it_does_not_apply_the_scene_is_refused(chemistry, fragment):
    with pytest.raises(SceneError, match=fragment.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")):
        Scene.from_dict({"boundary": {"shape": "box", "size": [1000.0, 500.0, 500.0]},
                         "compartments": {"size": [500.0] * 3}, "chemistry": chemistry})


def test_tau_leaping_refuses_a_network_with_fans_and_check_reports_the_layout(tmp_path, capsys):
    net = ReactionNetwork(["G"], 2)
    scene = Scene.from_dict({"boundary": {"shape": "box", "size": [1000.0, 500.0, 500.0]},
                             "compartments": {"size": [500.0] * 3}})
    scene_with_chemistry = Scene.from_dict({"boundary": {"shape": "box", "size": [1000.0, 500.0, 500.0]},
                                            "compartments": {"size": [500.0] * 3}, "chemistry": {}})
    net.add_diffusion("G", D, CompartmentGrid(scene.boundary, scene.compartment_size), per="compartment")
    with pytest.raises(ValueError, match="per direction"):
        TauLeapEngine(net, np.array([10, 0]), "cpu", seed=1)
    with pytest.raises(ValueError, match="exact NRM's"):
        Simulation(scene_with_chemistry, device="cpu", seed=1, engine="tau", diffusion_channels="compartment")
    text = '[boundary]\nshape = "box"\nsize = [1000.0, 500.0, 500.0]\n[compartments]\nsize = [500.0, 500.0, 500.0]\n'
    given, left_out = tmp_path / "given.toml", tmp_path / "left_out.toml"
    given.write_text(text + '[chemistry]\ndiffusion_channels = "compartment"\n')
    left_out.write_text(text + "[chemistry]\n")
    out = tmp_path / "run.vtkhdf"
    assert cli.main(["run", str(given), "--chemistry", "tau", "--time", "0.02", "--out", str(out)]) == 2
    assert "'chemistry.diffusion_channels'" in capsys.readouterr().err
    assert not out.exists()
    # left out, the layout is the engine's: per compartment for the NRM, per direction where tau-leaping runs
    assert cli.main(["run", str(left_out), "--chemistry", "tau", "--time", "0.02", "--out", str(out)]) == 0
    with h5py.File(out, "r") as f:
        assert f["warpmedyan"].attrs["diffusion_channels"] == "direction"
    for path, engine, layout in ((given, "nrm", "compartment"), (left_out, "nrm", "compartment"),
                                 (left_out, "tau", "direction")):
        if engine == "tau":
            path.write_text(text + '[chemistry]\nengine = "tau"\n')
        capsys.readouterr()
        assert cli.main(["check", str(path), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["chemistry"]["diffusion_channels"] == layout


def test_the_example_scene_runs_with_channels_per_compartment():
    # the per-compartment layout of examples/actomyosin_1um.toml: 3 species × 8 compartments, against
    # 3 × 24 directed faces' channels
    base = Scene.from_toml("examples/actomyosin_1um.toml")
    per = {c: Simulation(dataclasses.replace(base, chemistry=dataclasses.replace(base.chemistry, diffusion_channels=c)),
                         device="cpu", seed=1).network for c in ("direction", "compartment")}
    assert sum(k == "diffusion" for k in per["direction"].kind) == 3 * 24
    assert sum(k == "diffusion" for k in per["compartment"].kind) == 3 * 8
    assert per["compartment"].channels == per["direction"].channels - 2 * 3 * 8


def test_resume_with_channels_per_compartment_equals_the_uninterrupted_run(tmp_path):
    # the checkpoint holds the schedule of the per-compartment channels; the resumed run rebuilds the same
    # network from the scene it recorded and must fire what the whole run fired
    data = {"boundary": {"shape": "box", "size": [1000.0] * 3}, "compartments": {"size": [500.0] * 3},
            "random_filaments": {"count": 6, "monomers": 60},
            "chemistry": {"diffusion_channels": "compartment", "actin": {"concentration": 3.0},
                          "alpha_actinin": {"concentration": 0.5}, "myosin": {"concentration": 0.05}},
            "run": {"time": 0.2, "snapshot_interval": 0.05}}
    resumed, whole = resumed_and_whole(data, tmp_path)
    assert resumed.network.has_fans
    np.testing.assert_array_equal(resumed.engine.events(), whole.engine.events())
    np.testing.assert_array_equal(resumed.engine.copy_numbers(), whole.engine.copy_numbers())
    np.testing.assert_array_equal(resumed.state.bead_positions(), whole.state.bead_positions())


def test_a_trajectory_resumes_with_the_layout_it_was_written_with(tmp_path):
    # a trajectory records the layout it ran (the scene's text does not, for a scene that leaves the key out
    # or was edited in Python): an edited scene's run resumes per direction although its text now resolves
    # to per compartment. A file from before the layout was recorded resumes per direction, every scene's
    # layout then; one whose checkpoint holds a per-compartment schedule (104 channels) under that network
    # (152) is refused, not read in part
    base = Scene.from_toml("examples/actomyosin_1um.toml")
    assert base.chemistry.diffusion_channels is None and Simulation(base, device="cpu", seed=2).network.has_fans
    for layout in ("direction", "compartment"):
        edited = dataclasses.replace(base, chemistry=dataclasses.replace(base.chemistry, diffusion_channels=layout),
                                     run=dataclasses.replace(base.run, time=0.02))
        Simulation(edited, device="cpu", seed=2).run(out=tmp_path / f"{layout}.vtkhdf")
        assert Simulation.from_trajectory(tmp_path / f"{layout}.vtkhdf").diffusion_channels == layout
        with h5py.File(tmp_path / f"{layout}.vtkhdf", "r+") as f:
            del f["warpmedyan"].attrs["diffusion_channels"]
    assert Simulation.from_trajectory(tmp_path / "direction.vtkhdf").diffusion_channels == "direction"
    with pytest.raises(ValueError, match="another network"):
        Simulation.from_trajectory(tmp_path / "compartment.vtkhdf")
    with pytest.raises(ValueError, match="another network"):  # a branch, which relays the channels out, as well
        Batch.branch(tmp_path / "compartment.vtkhdf", 1, seed=3, device="cpu")


def test_a_branch_takes_its_scenes_layout_and_keeps_the_events_per_kind(tmp_path):
    # a branch draws its schedule anew, so it takes the layout its scene gives today (per compartment here)
    # from a trajectory that ran per direction: the same copy numbers, the events refiled channel by channel
    # (checkpoint.refiled_events) with the same totals per kind, and its own trajectory records the layout
    base = Scene.from_toml("examples/actomyosin_1um.toml")
    direction = dataclasses.replace(base, chemistry=dataclasses.replace(base.chemistry, diffusion_channels="direction"),
                                    run=dataclasses.replace(base.run, time=0.02))
    Simulation(direction, device="cpu", seed=2).run(out=tmp_path / "source.vtkhdf")
    recorded = Simulation.from_trajectory(tmp_path / "source.vtkhdf")

    def per_kind(sim):
        totals = {}
        for kind, n in zip(sim.network.kind, sim.engine.events()[0]):
            totals[kind] = totals.get(kind, 0) + int(n)
        return totals

    assert recorded.diffusion_channels == "direction" and per_kind(recorded)["diffusion"] > 1000
    batch = Batch.branch(tmp_path / "source.vtkhdf", 2, seed=5, device="cpu")
    for sim in batch.sims:
        assert sim.diffusion_channels == "compartment" and sim.network.channels == recorded.network.channels - 48
        np.testing.assert_array_equal(sim.engine.copy_numbers(), recorded.engine.copy_numbers())
        assert per_kind(sim) == per_kind(recorded)
    batch.run(until=0.04, out=tmp_path / "branch.vtkhdf")
    for path in replica_paths(tmp_path / "branch.vtkhdf", 2):
        assert Simulation.from_trajectory(path).diffusion_channels == "compartment"
