"""Batched replicas: a batch of N replicas gives, replica by replica, the runs that N separate
simulations with the same seeds give (same device and precision), and its trajectories are ordinary
ones (readable, resumable one by one or as a batch)."""

import warnings

import h5py
import numpy as np
import pytest

from warpmedyan import Scene, Simulation
from warpmedyan.batch import Batch, replica_paths, replica_seed
from warpmedyan.minimizer import ConvergenceWarning
from warpmedyan.trajectory import Trajectory


def actomyosin_scene(method: str = "lbfgs", diffusion_step: float = 0.0, **run) -> Scene:
    """A 1 µm box with filaments that polymerize, linkers and motors that bind and walk, volume
    exclusion and the boundary: every term and every kind of chemistry event in a few windows
    (with a diffusion split of ``diffusion_step`` s where > 0)."""
    data = {"minimizer": {"method": method}, "boundary": {"shape": "box", "size": [1000.0] * 3},
            "compartments": {"size": [500.0] * 3}, "random_filaments": {"count": 10, "monomers": 60},
            "chemistry": {"actin": {"concentration": 5.0}, "formin": {"concentration": 0.05, "nucleation": 0.5},
                          "alpha_actinin": {"concentration": 1.0}, "myosin": {"concentration": 0.2},
                          "diffusion_step": diffusion_step},
            "run": {"time": 0.25, "snapshot_interval": 0.05, **run}}
    return Scene.from_dict(data)


def observables(sim: Simulation) -> dict:
    st = sim.state
    return {"positions": sim.bead_positions(), "lengths": sim.filament_lengths(),
            "actin": sim.copy_numbers("actin"), "linkers": st.linkers.count, "motors": st.motors.count,
            "events": sim.engine.events().copy(), "time": sim.time}


def assert_same(a: dict, b: dict, what: str) -> None:
    for key in ("lengths", "actin", "linkers", "motors", "events", "time"):
        assert np.array_equal(a[key], b[key]), f"{what}: {key} differ"
    np.testing.assert_array_equal(a["positions"], b["positions"], err_msg=what)


@pytest.mark.parametrize("method, together, split", [("lbfgs", True, 0.0), ("cg", True, 0.0), ("lbfgs", None, 0.0),
                                                     ("lbfgs", True, 0.005)])
def test_a_batch_equals_separate_runs_with_the_same_seeds(device, method, together, split):
    """Minimizing together (a GPU's default) and, by default on the CPU, each replica alone; with a
    diffusion split too, whose transports a batch draws on its threads."""
    scene = actomyosin_scene(method, split)
    batch = Batch(scene, replicas=3, device=device, seed=11, together=together)
    assert batch.together == (together or device != "cpu")
    alone = [Simulation(scene, device=device, seed=replica_seed(11, r)) for r in range(3)]
    assert [s.seed for s in batch.sims] == [s.seed for s in alone]
    assert len({s.seed for s in alone}) == 3
    if device != "cpu":
        # float atomics sum in a different order in every launch on a GPU, so two runs with one seed
        # part ways once a rounding difference decides a line-search test: compare the first window
        results = batch.step()
        for r, sim in enumerate(alone):
            result = sim.step()
            before = result.energy_before["total"]
            np.testing.assert_allclose(results[r].energy_before["total"], before, rtol=1e-9)
            assert results[r].converged and result.converged
            # two paths to the 1 pN tolerance end within a few pN·nm of each other (1.29 against 1.63
            # pN·nm from 29 on an H200): the same valley, not the same point
            assert abs(results[r].energy["total"] - result.energy["total"]) <= 0.05 * abs(before) + 1.0
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        for window in range(5):
            results = batch.step()
            for r, sim in enumerate(alone):
                result = sim.step()
                # on the CPU a replica's sums are grouped and ordered as alone: the same numbers, bit for bit
                assert results[r].iterations == result.iterations, f"window {window}, replica {r}"
                assert results[r].converged == result.converged
                assert results[r].energy == result.energy
                assert_same(observables(batch.sims[r]), observables(sim), f"window {window}, replica {r}")
    # the replicas differ from each other: the batch did not run one replica three times
    finals = [observables(s) for s in alone]
    assert not np.array_equal(finals[0]["events"], finals[1]["events"])
    assert sum(int(f["motors"]) + int(f["linkers"]) for f in finals) > 0, "no linker or motor bound: a weak test"


def test_a_batch_drops_every_replicas_unbound_rows_at_once(monkeypatch):
    """The window's end of a batch drops the unbound linkers and motors of all replicas together (one read
    of their kept counts, one gather launch, one copy-back launch) and leaves each replica the rows its own
    window end leaves, bit for bit: three replicas stepped together against three alone, over windows in
    which rows were dropped; the batch never drops one replica's rows alone."""
    from warpmedyan.binding import BindingChemistry
    scene = actomyosin_scene()  # unbindings are rare in its first windows: seed 47 has one (a motor's)
    batch = Batch(scene, replicas=3, device="cpu", seed=47, together=True)
    alone = [Simulation(scene, device="cpu", seed=replica_seed(47, r)) for r in range(3)]
    in_batch = [sim.binding for sim in batch.sims]
    dropped_alone = []
    drop = BindingChemistry._drop_unbound
    monkeypatch.setattr(BindingChemistry, "_drop_unbound", lambda self, name, group: (
        dropped_alone.append(any(self is b for b in in_batch)), drop(self, name, group))[1])
    kept_counts = []
    copy_back = BindingChemistry.copy_back_kept
    monkeypatch.setattr(BindingChemistry, "copy_back_kept", lambda self, name, group, kept, copies: (
        kept_counts.append((group.count, kept)), copy_back(self, name, group, kept, copies))[1])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        for window in range(5):
            batch.step()
            for r, sim in enumerate(alone):
                sim.step()
                assert_same(observables(batch.sims[r]), observables(sim), f"window {window}, replica {r}")
                for name in ("linkers", "motors"):
                    for column in getattr(sim.state, name).specs:
                        assert np.array_equal(getattr(batch.sims[r].state, name).host(column),
                                              getattr(sim.state, name).host(column)), f"{name}.{column}"
    assert not any(dropped_alone) and len(dropped_alone) > 0  # the replicas alone dropped rows; the batch not
    assert any(before > kept for before, kept in kept_counts), "no row was dropped: a weak test"


def test_replicas_do_not_interact_through_volume_exclusion(device):
    """Replicas overlap in space; the pair list must not join two of them. One replica's filaments
    copied into a second replica: the batch energy of each equals the energy alone."""
    scene = actomyosin_scene()
    batch = Batch(scene, replicas=2, device=device, seed=3)
    twin = batch.sims[1]
    twin.set_bead_positions(batch.sims[0].bead_positions() + 0.5)  # same layout, overlapping beads
    batch._gather()
    from warpmedyan.minimizer import minimize

    results = minimize(batch.forcefield, scene.minimizer)
    for r, sim in enumerate(batch.sims):
        alone = Simulation(scene, device=device, seed=sim.seed)
        alone.set_bead_positions(sim.bead_positions() if r == 0 else batch.sims[0].bead_positions() + 0.5)
        np.testing.assert_allclose(results[r].energy_before["total"], alone.energy()["total"], rtol=1e-9)
        assert results[r].energy_before["volume_exclusion"] == pytest.approx(alone.energy()["volume_exclusion"],
                                                                              rel=1e-9, abs=1e-12)


def test_batch_trajectories_are_ordinary_and_resume(tmp_path):
    scene = actomyosin_scene(time=0.2, snapshot_interval=0.1)
    out = tmp_path / "ensemble.vtkhdf"
    Batch(scene, replicas=2, device="cpu", seed=5).run(until=0.1, out=out)
    paths = replica_paths(out, 2)
    assert [p.name for p in paths] == ["ensemble_r00.vtkhdf", "ensemble_r01.vtkhdf"]
    batch, writers = Batch.resume(paths)
    batch.run(writers=writers)
    for r, path in enumerate(paths):
        with Trajectory(path) as traj:
            assert traj.steps == 3 and traj.times[-1] == pytest.approx(0.2)
            assert int(traj.meta.attrs["seed"]) == replica_seed(5, r)
            assert float(traj.meta.attrs["wall_s"]) > 0
        alone = Simulation(scene, device="cpu", seed=replica_seed(5, r))
        alone.run(until=0.2, out=tmp_path / f"alone_{r}.vtkhdf")
        with Trajectory(path) as a, Trajectory(tmp_path / f"alone_{r}.vtkhdf") as b:
            np.testing.assert_array_equal(a.series("copy_numbers"), b.series("copy_numbers"))
            np.testing.assert_array_equal(a.cells(2)[0], b.cells(2)[0])


def test_replica_seeds_are_spawned_from_the_base_seed():
    seeds = [replica_seed(7, r) for r in range(4)]
    assert len(set(seeds)) == 4 and all(0 <= s < 2**31 for s in seeds)
    expected = int(np.random.SeedSequence(7).spawn(2)[1].generate_state(1)[0] >> 1)
    assert seeds[1] == expected
    assert replica_seed(7, 1) == seeds[1]  # depends only on (seed, replica)


def test_a_batch_reads_each_replicas_detached_springs_from_its_own_slots(monkeypatch):
    # the batch zeroes one array for all replicas' detachments and each replica's refresh counts into its
    # own two slots (linkers, motors): what each replica then gets is its own pair, whatever the others'
    batch = Batch(Scene.from_text(SCENE_TOML), replicas=3, device="cpu", seed=4, together=True)
    for r, sim in enumerate(batch.sims):
        def refresh(pool, removed, first, r=r):
            assert removed.numpy()[first:first + 2].tolist() == [0, 0]  # zeroed for this window
            removed.numpy()[first:first + 2] = (r + 1, 10 * (r + 1))  # the CPU array's own memory
        monkeypatch.setattr(sim.binding, "refresh_attachments", refresh)
    for _ in range(2):
        assert [c.tolist() for c in batch._refresh_attachments()] == [[1, 10], [2, 20], [3, 30]]


SCENE_TOML = """
[boundary]
shape = "box"
size = [1000.0, 1000.0, 1000.0]

[compartments]
size = [500.0, 500.0, 500.0]

[random_filaments]
count = 6
monomers = 60

[chemistry.actin]
concentration = 5.0

[chemistry.myosin]
concentration = 0.2

[run]
time = 0.2
snapshot_interval = 0.1
"""


def test_run_command_with_replicas_writes_one_trajectory_each_and_resumes_them(tmp_path, capsys):
    from warpmedyan.cli import main

    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE_TOML)
    out = tmp_path / "ens.vtkhdf"
    assert main(["run", str(scene), "--replicas", "0", "--out", str(out)]) == 2
    assert "--replicas must be at least 1" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == [scene]
    assert main(["run", str(scene), "--replicas", "2", "--seed", "9", "--time", "0.1", "--out", str(out),
                 "--device", "cpu"]) == 0
    paths = [tmp_path / "ens_r00.vtkhdf", tmp_path / "ens_r01.vtkhdf"]
    assert main(["run", str(scene), "--replicas", "2", "--out", str(out)]) == 2  # would overwrite
    assert main(["run", "--resume", *map(str, paths)]) == 0
    for r, path in enumerate(paths):
        with Trajectory(path) as traj:
            assert traj.steps == 3 and traj.times[-1] == pytest.approx(0.2)
            assert int(traj.meta.attrs["seed"]) == replica_seed(9, r)
            assert int(traj.meta.attrs["batch_seed"]) == 9 and int(traj.meta.attrs["replica"]) == r
    # refused resumes leave the files as they were: a path named twice, files at different times,
    # a --time already passed
    def state(path):
        with h5py.File(path, "r") as f:
            return bool(f["warpmedyan"].attrs["finished"]), int(f["VTKHDF/Steps"].attrs["NSteps"])

    before = [state(p) for p in paths]
    other = tmp_path / "other.vtkhdf"
    assert main(["run", str(scene), "--seed", "1", "--time", "0.1", "--out", str(other), "--device", "cpu"]) == 0
    capsys.readouterr()
    assert main(["run", "--resume", str(paths[0]), str(paths[0])]) == 2
    assert "named twice" in capsys.readouterr().err
    assert main(["run", "--resume", str(paths[0]), str(other)]) == 2
    assert "at one time" in capsys.readouterr().err
    assert main(["run", "--resume", *map(str, paths), "--time", "0.1"]) == 2
    assert "past --time" in capsys.readouterr().err
    assert [state(p) for p in paths] == before
    # replica 1 alone, from its recorded seed, is the same trajectory
    assert main(["run", str(scene), "--seed", str(replica_seed(9, 1)), "--out", str(tmp_path / "alone.vtkhdf"),
                 "--device", "cpu"]) == 0
    with Trajectory(paths[1]) as a, Trajectory(tmp_path / "alone.vtkhdf") as b:
        np.testing.assert_array_equal(a.series("copy_numbers"), b.series("copy_numbers"))
        np.testing.assert_array_equal(a.cells(2)[0], b.cells(2)[0])


def test_branched_replicas_start_from_the_checkpoint_and_part(tmp_path):
    """Batch.branch: every replica starts from the source's checkpointed state and time, the replicas
    part from their first window on (their own seeds), branching again with the same base seed gives the
    same runs bit for bit, the source is only read, and each branched trajectory records its source and
    resumes like any other."""
    scene = actomyosin_scene(time=0.2, snapshot_interval=0.1)
    source = tmp_path / "source.vtkhdf"
    Simulation(scene, device="cpu", seed=2).run(until=0.1, out=source)
    before = source.read_bytes()
    with Trajectory(source) as traj:  # the run that the source's own resume would continue
        recorded = Simulation.from_checkpoint(traj.meta, traj.meta["checkpoint"], device="cpu")
    batch = Batch.branch(source, 3, seed=4, device="cpu")
    assert [s.seed for s in batch.sims] == [replica_seed(4, r) for r in range(3)]
    for sim in batch.sims:
        assert sim.time == pytest.approx(0.1) and sim.windows_done == recorded.windows_done
        np.testing.assert_array_equal(sim.bead_positions(), recorded.bead_positions())
        np.testing.assert_array_equal(sim.engine.copy_numbers(), recorded.engine.copy_numbers())
    out = tmp_path / "branch.vtkhdf"
    batch.run(until=0.2, out=out)
    again = Batch.branch(source, 3, seed=4, device="cpu")
    again.run(until=0.2, out=tmp_path / "again.vtkhdf")
    assert source.read_bytes() == before
    finals = []
    for r, (path, twin) in enumerate(zip(replica_paths(out, 3), replica_paths(tmp_path / "again.vtkhdf", 3))):
        with Trajectory(path) as a, Trajectory(twin) as b:
            assert a.times[0] == pytest.approx(0.1) and a.times[-1] == pytest.approx(0.2)
            assert a.meta.attrs["branched_from"] == str(source.resolve())
            assert float(a.meta.attrs["branched_at"]) == pytest.approx(0.1) and int(a.meta.attrs["replica"]) == r
            np.testing.assert_array_equal(a.series("copy_numbers"), b.series("copy_numbers"))
            finals.append(a.series("events")[-1])
    assert not np.array_equal(finals[0], finals[1]), "two branched replicas ran the same chemistry"
    sim, writer = Simulation.resume(replica_paths(out, 3)[0])
    sim.run(until=0.3, writer=writer)
    assert sim.time == pytest.approx(0.3)


def test_branched_replicas_draw_their_own_waiting_times(tmp_path):
    """A branch's pending waiting times are drawn anew (NRMEngine.redraw), not kept from the recorded run,
    whose future every branch would then share until each channel fired. Over 20 branched replicas each
    pending channel's waiting time scaled by the propensity it was drawn with, w = (τ − t)·a, is Exp(1)
    and independent across replicas: pooled (about 1000 values), w's largest distance to the Exp(1) CDF
    stays under the 0.1% Kolmogorov–Smirnov bound 1.95/√n; per channel pending in every replica, the 20
    replicas' sample variances average 1 (that of Exp(1)) within 5 standard errors, sqrt(Var s²/channels)
    with Var s² = (μ₄ − (n−3)/(n−1))/n and μ₄ = 9, where shared times would give 0. (The propensities
    differ between replicas here: a branch draws before its first window's weights are prepared, and that
    window rescales the draws, exactly.)"""
    source = tmp_path / "source.vtkhdf"
    Simulation(actomyosin_scene(time=0.2, snapshot_interval=0.1), device="cpu", seed=2).run(until=0.1, out=source)
    n = 20
    batch = Batch.branch(source, n, seed=4, device="cpu")
    scaled = []
    for sim in batch.sims:
        sc, t = sim.engine.schedule, sim.time
        prop, tau = sc.prop.numpy()[: sim.network.channels], sc.tau.numpy()[: sim.network.channels]
        scaled.append(np.where(prop > 0, (tau - t) * prop, np.nan))
    scaled = np.array(scaled)
    pending = ~np.isnan(scaled).any(axis=0)  # channels with a positive propensity in every replica
    assert pending.sum() >= 20
    w = np.sort(scaled[~np.isnan(scaled)])
    cdf = 1.0 - np.exp(-w)
    ks = max(np.max(np.arange(1, len(w) + 1) / len(w) - cdf), np.max(cdf - np.arange(len(w)) / len(w)))
    assert ks < 1.95 / np.sqrt(len(w))
    variances = scaled[:, pending].var(axis=0, ddof=1)
    standard_error = np.sqrt((9.0 - (n - 3) / (n - 1)) / n / pending.sum())
    assert abs(variances.mean() - 1.0) < 5 * standard_error


def test_run_command_branches_a_trajectory_and_refuses_what_it_cannot(tmp_path, capsys):
    from warpmedyan.cli import main

    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE_TOML)
    source = tmp_path / "grown.vtkhdf"
    assert main(["run", str(scene), "--seed", "3", "--time", "0.1", "--out", str(source), "--device", "cpu"]) == 0
    files = sorted(tmp_path.iterdir())
    capsys.readouterr()
    for extra, message in (([str(scene)], "one of a scene"), (["--precision", "float32"], "cannot change a branched"),
                           (["--time", "0.1"], "not before --time"), (["--out", str(source)], "being branched"),
                           (["--out", str(tmp_path / "nowhere" / "x.vtkhdf")], "does not exist")):
        assert main(["run", "--branch", str(source), *extra]) == 2, extra
        assert message in capsys.readouterr().err
    assert main(["run", "--branch", str(tmp_path / "missing.vtkhdf")]) == 2
    assert sorted(tmp_path.iterdir()) == files  # nothing created, the source as it was
    assert main(["run", "--branch", str(source), "--replicas", "2", "--seed", "8", "--time", "0.2",
                 "--out", str(tmp_path / "b.vtkhdf")]) == 0
    assert "branched from" in capsys.readouterr().err
    for r, path in enumerate(replica_paths(tmp_path / "b.vtkhdf", 2)):
        with Trajectory(path) as traj:
            assert traj.times[0] == pytest.approx(0.1) and traj.times[-1] == pytest.approx(0.2)
            assert int(traj.meta.attrs["seed"]) == replica_seed(8, r) and int(traj.meta.attrs["batch_seed"]) == 8


def test_replicas_without_beads_wait_while_the_others_minimize():
    """No filaments at the start, only nucleation: for a while some replicas have beads and some have
    none (their result is None, as for a run alone), and every replica still equals its run alone."""
    scene = Scene.from_dict({
        "boundary": {"shape": "box", "size": [600.0] * 3}, "compartments": {"size": [300.0] * 3},
        "chemistry": {"actin": {"concentration": 2.0}, "formin": {"concentration": 0.02, "nucleation": 0.05}},
        "run": {"time": 0.3, "snapshot_interval": 0.1}})
    batch = Batch(scene, replicas=4, device="cpu", seed=1, together=True)
    alone = [Simulation(scene, device="cpu", seed=replica_seed(1, r)) for r in range(4)]
    mixed = False
    for window in range(8):
        results = batch.step()
        singles = [sim.step() for sim in alone]
        assert [r is None for r in results] == [s is None for s in singles]
        mixed |= len({r is None for r in results}) == 2
        for r, sim in enumerate(alone):
            assert_same(observables(batch.sims[r]), observables(sim), f"window {window}, replica {r}")
    assert mixed, "every replica had beads (or none had) in every window: the case is not exercised"


def test_a_scene_set_on_a_batch_reaches_every_minimization():
    # Batch.set_scene (the benchmarks' variant settings): the batch's own force field, built by a first
    # window together, and every replica's take the new minimizer settings; the minimizations after it
    # equal those of a batch made with them (CPU, bit for bit)
    import dataclasses

    base = actomyosin_scene()
    shifted = dataclasses.replace(base, minimizer=dataclasses.replace(base.minimizer, preconditioner_shift=10.0))
    late = Batch(base, replicas=2, device="cpu", seed=4, together=True)
    early = Batch(shifted, replicas=2, device="cpu", seed=4, together=True)
    late.step()
    early.step()
    late.set_scene(shifted)
    assert late.forcefield.scene is shifted and all(s.forcefield.scene is shifted for s in late.sims)
    for a, b in zip(late.sims, early.sims):  # the same start (one window's chemistry made the same networks)
        a.set_bead_positions(b.bead_positions())
    results = [batch.mechanics() for batch in (late, early)]
    assert [r.iterations for r in results[0]] == [r.iterations for r in results[1]]
    for a, b in zip(late.sims, early.sims):
        np.testing.assert_array_equal(a.bead_positions(), b.bead_positions())
