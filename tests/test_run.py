"""The protocol loop end to end: examples, trajectories readable by h5py, VTK and pyvista, actin
conservation in every snapshot, reproducibility from the seed, resume equal to an uninterrupted run,
SIGKILL and SIGTERM in a subprocess, and the run/info commands."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from warpmedyan import Scene, Simulation
from warpmedyan.cli import main
from warpmedyan.trajectory import Trajectory

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def small_scene(**run) -> Scene:
    data = {"boundary": {"shape": "box", "size": [1000.0] * 3}, "compartments": {"size": [500.0] * 3},
            "random_filaments": {"count": 12, "monomers": 60},
            "chemistry": {"actin": {"concentration": 3.0}, "formin": {"concentration": 0.05, "nucleation": 0.05},
                          "alpha_actinin": {"concentration": 0.5}, "myosin": {"concentration": 0.05}},
            "run": {"time": 0.3, "snapshot_interval": 0.1, **run}}
    return Scene.from_dict(data)


def actin_per_snapshot(path) -> np.ndarray:
    with Trajectory(path) as traj:
        species = json.loads(traj.meta.attrs["species"])
        g = traj.series("copy_numbers")[:, species.index("actin")].sum(axis=1)
        f = [int((traj.frame("filament_plus", k) - traj.frame("filament_minus", k)).sum()) for k in range(traj.steps)]
    return g + np.array(f)


def vtk_steps(path):
    """(points, lines) per step through VTK's own VTKHDF reader."""
    import vtk

    reader = vtk.vtkHDFReader()
    reader.SetFileName(str(path))
    reader.Update()
    out = []
    for k in range(reader.GetNumberOfSteps()):
        reader.SetStep(k)
        reader.Update()
        data = reader.GetOutput()
        out.append((data.GetNumberOfPoints(), data.GetLines().GetNumberOfCells()))
    return out


FIRING = {  # reaction kinds that fire within the short test runs (the others need longer: formin
    # dissociation at 0.01 /s, destruction of 2-monomer filaments, NMII and α-actinin added at 50 or 301 s)
    # actomyosin_1um runs 25 windows: its motor ends walk at about 0.4 /s each, a few steps in 10 windows
    "actin_treadmilling": ["diffusion", "barbed_polymerization", "barbed_depolymerization", "pointed_depolymerization"],
    "actomyosin_1um": ["diffusion", "barbed_polymerization", "pointed_polymerization", "motor_binding", "motor_walking"],
    "ring_disk": ["diffusion", "barbed_polymerization", "nucleation"],
    "cortex_sphere": ["diffusion", "barbed_polymerization"],
}


def test_a_snapshot_records_the_firings_per_kind_and_its_appends(tmp_path):
    """The events row of a snapshot is the engine's firings summed per channel kind (in the order of
    /warpmedyan@channel_kinds), and each dataset the writer appends to grows by exactly its rows."""
    from warpmedyan.trajectory import TrajectoryWriter

    sim = Simulation(Scene.from_toml(EXAMPLES / "actomyosin_1um.toml"), device="cpu", seed=3)
    path = tmp_path / "events.vtkhdf"
    writer = TrajectoryWriter.create(path, sim)
    for _ in range(3):
        sim.step()
        writer.write(sim)
    writer.close()
    fired, kind = sim.engine.events()[0], np.array(sim.network.kind)
    with Trajectory(path) as traj:
        kinds = json.loads(traj.meta.attrs["channel_kinds"])
        last = traj.series("events")[-1]
        assert traj.steps == 3 and len(traj.series("time")) == 3
    assert last.tolist() == [int(fired[kind == k].sum()) for k in kinds] and last.sum() == fired.sum() > 0
    with h5py.File(path, "r") as f:
        assert f["VTKHDF/Steps/PointOffsets"][:].tolist() == np.cumsum([0, *f["VTKHDF/NumberOfPoints"][:2]]).tolist()
        assert f["VTKHDF/Points"].shape[0] == f["VTKHDF/NumberOfPoints"][:].sum()


@pytest.mark.parametrize("name,windows", [("actin_treadmilling", 20), ("actomyosin_1um", 25), ("ring_disk", 2),
                                          ("cortex_sphere", 1)])
def test_examples_run_and_write_readable_trajectories(tmp_path, name, windows):
    scene = Scene.from_toml(EXAMPLES / f"{name}.toml")
    sim = Simulation(scene, device="cpu", seed=1)
    out = tmp_path / f"{name}.vtkhdf"
    sim.run(until=windows * scene.chemistry.window, out=out)
    with h5py.File(out, "r") as f:
        assert f["warpmedyan"].attrs["finished"]
        steps = int(f["VTKHDF/Steps"].attrs["NSteps"])
        assert steps == 2  # the initial state and the end (the snapshot interval is longer than the run)
    totals = actin_per_snapshot(out)
    assert (totals == totals[0]).all()  # G + F actin conserved in every snapshot
    with Trajectory(out) as traj:
        kinds = json.loads(traj.meta.attrs["channel_kinds"])
        fired = dict(zip(kinds, traj.series("events")[-1]))
    assert all(fired[kind] > 0 for kind in FIRING[name]), fired
    with Trajectory(out) as traj:
        lines = [len(traj.frame("filament_id", k)) + len(traj.frame("linker_ends", k)) + len(traj.frame("motor_ends", k))
                 for k in range(traj.steps)]
        points = [int(traj.frame("cylinder_monomers", k).size + len(traj.frame("filament_id", k))
                      + 2 * len(traj.frame("linker_ends", k)) + 2 * len(traj.frame("motor_ends", k)))
                  for k in range(traj.steps)]
    assert vtk_steps(out) == list(zip(points, lines))
    import pyvista as pv

    mesh = pv.read(out)  # the first step through pyvista's reader
    assert mesh.n_cells == lines[0] and mesh.n_points == points[0]


def test_the_vtk_geometry_is_the_state(tmp_path):
    sim = Simulation(small_scene(), device="cpu", seed=2)
    out = tmp_path / "t.vtkhdf"
    sim.run(out=out)
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    reader = vtk.vtkHDFReader()
    reader.SetFileName(str(out))
    reader.SetStep(3)
    reader.Update()
    data = reader.GetOutput()
    points = vtk_to_numpy(data.GetPoints().GetData())
    kinds = vtk_to_numpy(data.GetCellData().GetArray("kind"))
    st = sim.state
    n_fil = st.filaments.count
    assert (kinds[:n_fil] == 0).all() and (kinds[n_fil:n_fil + st.linkers.count] == 1).all()
    assert (kinds[n_fil + st.linkers.count:] == 2).all() and st.motors.count > 0
    # every bead appears as a point (each filament's polyline runs over its beads)
    x = st.bead_positions()
    assert len(points) == st.cylinders.count + n_fil + 2 * (st.linkers.count + st.motors.count)
    assert np.allclose(np.sort(points[: st.cylinders.count + n_fil], axis=0), np.sort(x, axis=0))


def test_same_seed_same_trajectory_different_seed_different(tmp_path):
    def final(seed, name):
        sim = Simulation(small_scene(), device="cpu", seed=seed)
        sim.run(out=tmp_path / name)
        with Trajectory(tmp_path / name) as traj:
            return traj.frame("filament_plus", -1), traj.series("copy_numbers")[-1], sim.state.bead_positions()
    a, b, c = final(5, "a.vtkhdf"), final(5, "b.vtkhdf"), final(6, "c.vtkhdf")
    assert all(np.array_equal(u, v) for u, v in zip(a, b))
    assert not np.array_equal(a[1], c[1])


def test_resume_equals_the_uninterrupted_run(tmp_path):
    whole = Simulation(small_scene(time=0.4), device="cpu", seed=9)
    whole.run(out=tmp_path / "whole.vtkhdf")
    part = Simulation(small_scene(time=0.4), device="cpu", seed=9)
    part.run(until=0.2, out=tmp_path / "part.vtkhdf")
    resumed, writer = Simulation.resume(tmp_path / "part.vtkhdf")
    assert resumed.time == pytest.approx(0.2) and resumed.windows_done == 20
    resumed.run(until=0.4, writer=writer)
    assert np.array_equal(resumed.state.bead_positions(), whole.state.bead_positions())
    with Trajectory(tmp_path / "whole.vtkhdf") as a, Trajectory(tmp_path / "part.vtkhdf") as b:
        assert a.steps == b.steps == 5
        for name in ("copy_numbers", "events", "energy", "time"):
            assert np.array_equal(a.series(name), b.series(name), equal_nan=True)
        for name in ("filament_plus", "linker_ends", "motor_heads"):
            assert np.array_equal(a.frame(name, -1), b.frame(name, -1))


def test_a_resumed_run_reports_its_own_unconverged_minimizations(tmp_path):
    """The run's count is this run's; the trajectory's goes on from its checkpoint's."""
    part = Simulation(small_scene(time=0.4), device="cpu", seed=9)
    part.unconverged_minimizations = 7  # as if the first windows had left seven unconverged
    assert part.run(until=0.2, out=tmp_path / "part.vtkhdf").unconverged_minimizations == 0
    resumed, writer = Simulation.resume(tmp_path / "part.vtkhdf")
    assert resumed.unconverged_minimizations == 7
    object.__setattr__(resumed.scene.minimizer, "max_iterations", 1)  # some minimizations stop short
    with pytest.warns(RuntimeWarning, match="did not converge"):
        result = resumed.run(until=0.3, writer=writer)
    assert result.windows == 10 and result.unconverged_minimizations >= 1
    assert resumed.unconverged_minimizations == 7 + result.unconverged_minimizations


def test_the_windows_run_with_the_heap_frozen_and_thaw_however_the_run_ends(tmp_path):
    """The garbage collector skips the objects made before the windows (warpmedyan.simulation.frozen_heap)
    while they run, and sees them again after the run, whether it finished or was stopped by a signal; a
    heap its caller froze stays frozen."""
    import gc

    from warpmedyan.simulation import Interrupted

    assert gc.get_freeze_count() == 0
    frozen = []
    sim = Simulation(small_scene(time=0.05), device="cpu", seed=2)
    sim.run(out=tmp_path / "done.vtkhdf", progress=lambda s: frozen.append(gc.get_freeze_count()))
    assert len(frozen) == 5 and min(frozen) > 1000  # the scene's state, Warp's modules, ...
    assert gc.get_freeze_count() == 0
    stopped = Simulation(small_scene(), device="cpu", seed=2)
    with pytest.raises(Interrupted):
        stopped.run(out=tmp_path / "stopped.vtkhdf", stop={"signum": signal.SIGTERM})
    assert gc.get_freeze_count() == 0
    gc.freeze()  # a caller's own freeze is left as it was
    try:
        held = gc.get_freeze_count()
        Simulation(small_scene(time=0.02), device="cpu", seed=2).run(out=tmp_path / "caller.vtkhdf")
        assert gc.get_freeze_count() > held // 2  # not thawed (reference counting frees a few)
    finally:
        gc.unfreeze()


def _cli(*args, **kwargs):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "warpmedyan.cli", *map(str, args)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs)


def _wait_for_snapshots(path, n, proc, timeout=120.0):
    start = time.time()
    while time.time() - start < timeout:
        if proc.poll() is not None:
            raise AssertionError(f"the run ended early: {proc.communicate()}")
        try:
            with h5py.File(path, "r", locking=False) as f:
                if int(f["VTKHDF/Steps"].attrs["NSteps"]) >= n:
                    return
        except (OSError, KeyError):
            pass  # not created, or its first snapshot not written yet: poll again
        time.sleep(0.2)
    raise AssertionError("no snapshots appeared")


def _scene_file(tmp_path, **run) -> Path:
    path = tmp_path / "scene.toml"
    path.write_text(
        '[boundary]\nshape = "box"\nsize = [1000.0, 1000.0, 1000.0]\n[compartments]\nsize = [500.0, 500.0, 500.0]\n'
        "[random_filaments]\ncount = 12\nmonomers = 60\n[chemistry.actin]\nconcentration = 3.0\n"
        f"[run]\ntime = {run.get('time', 30.0)}\nsnapshot_interval = {run.get('interval', 0.05)}\n")
    return path


def test_sigkill_keeps_every_finished_snapshot(tmp_path):
    scene = _scene_file(tmp_path)
    out = tmp_path / "killed.vtkhdf"
    proc = _cli("run", scene, "--out", out, "--device", "cpu", "--seed", "3")
    _wait_for_snapshots(out, 3, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    with Trajectory(out) as traj:
        assert traj.steps >= 3 and not traj.meta.attrs["finished"]
        assert float(traj.meta.attrs["wall_s"]) > 0  # recorded with each checkpoint, up to the last
        for k in range(traj.steps):
            traj.frame("filament_plus", k)
            traj.frame("cylinder_monomers", k)
    steps = vtk_steps(out)
    assert len(steps) >= 3 and all(p > 0 for p, _ in steps)


def test_sigterm_then_resume_equals_the_uninterrupted_run(tmp_path):
    # 120 snapshots (about a second of wall time), so that the signal, sent within 0.2 s of the third,
    # lands while the run's handlers are installed; one that lands once the run is over (the process then
    # dies by the default handler, its trajectory finished) cannot test the resume
    scene = _scene_file(tmp_path, time=6.0, interval=0.05)
    out = tmp_path / "stopped.vtkhdf"
    proc = _cli("run", scene, "--out", out, "--device", "cpu", "--seed", "4")
    _wait_for_snapshots(out, 3, proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    if proc.returncode in (0, -signal.SIGTERM):
        with Trajectory(out) as traj:
            if traj.meta.attrs["finished"]:
                pytest.skip("the run finished before the signal arrived")
    assert proc.returncode == 128 + signal.SIGTERM, err
    with Trajectory(out) as traj:
        assert not traj.meta.attrs["finished"] and "checkpoint" in traj.meta
    resumed = _cli("run", "--resume", out)
    _, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err
    whole_out = tmp_path / "whole.vtkhdf"
    assert main(["run", str(scene), "--out", str(whole_out), "--device", "cpu", "--seed", "4"]) == 0
    with Trajectory(out) as a, Trajectory(whole_out) as b:
        assert a.meta.attrs["finished"] and a.times[-1] == pytest.approx(b.times[-1])
        for name in ("filament_plus", "filament_minus", "cylinder_monomers"):
            assert np.array_equal(a.frame(name, -1), b.frame(name, -1))
        assert np.array_equal(a.series("copy_numbers")[-1], b.series("copy_numbers")[-1])


def test_a_signal_recorded_by_the_caller_before_the_run_stops_it_at_a_checkpoint(tmp_path):
    # run --processes records SIGINT/SIGTERM in its own handler until Simulation.run's take over, in the
    # same dict: one recorded before the run starts stops it after its first window, with the first
    # snapshot and a checkpoint written, as a signal during the run does
    from warpmedyan.simulation import Interrupted

    out = tmp_path / "stopped.vtkhdf"
    sim = Simulation(small_scene(), device="cpu", seed=2)
    with pytest.raises(Interrupted):
        sim.run(out=out, stop={"signum": signal.SIGTERM})
    assert sim.windows_done == 1
    with Trajectory(out) as traj:
        assert traj.steps == 2 and not traj.meta.attrs["finished"] and "checkpoint" in traj.meta
    resumed, writer = Simulation.resume(out)
    assert resumed.windows_done == 1
    writer.close()


def test_run_command_refuses_to_overwrite_and_reports_bad_input(tmp_path, capsys):
    scene = _scene_file(tmp_path, time=0.02, interval=0.01)
    out = tmp_path / "o.vtkhdf"
    assert main(["run", str(scene), "--out", str(out), "--device", "cpu", "--seed", "1"]) == 0
    done = [line for line in capsys.readouterr().err.splitlines() if "run: done" in line]
    speed = re.search(r"s wall \(([0-9.e+-]+) s per simulated s\)", done[0])  # 0.02 s run, no GPU memory on a CPU
    assert len(done) == 1 and speed and float(speed.group(1)) > 0, done
    stamp = out.stat().st_mtime_ns
    assert main(["run", str(scene), "--out", str(out), "--device", "cpu"]) == 2
    assert "--force" in capsys.readouterr().err and out.stat().st_mtime_ns == stamp
    assert main(["run", str(scene), "--out", str(out), "--device", "cpu", "--force", "--seed", "2"]) == 0
    mech = tmp_path / "mech.toml"
    mech.write_text('[boundary]\nshape = "box"\nsize = [1000.0, 1000.0, 1000.0]\n')
    assert main(["run", str(mech), "--out", str(tmp_path / "m.vtkhdf")]) == 2
    assert not (tmp_path / "m.vtkhdf").exists()
    assert main(["run", "--resume", str(tmp_path / "missing.vtkhdf")]) == 2
    assert main(["info", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["finished"] and summary["snapshots"] == 3 and summary["seed"] == 2


BAD_SCENES = sorted((ROOT / "tests" / "data" / "bad_scenes").glob("*.toml"))


def test_run_rejects_every_bad_scene_and_creates_nothing(tmp_path, capsys):
    assert len(BAD_SCENES) >= 20
    for path in BAD_SCENES:
        out = tmp_path / f"{path.stem}.vtkhdf"
        assert main(["run", str(path), "--out", str(out), "--device", "cpu"]) == 2, path.name
        expected = path.read_text().splitlines()[0].removeprefix("# expect:").strip()
        err = capsys.readouterr().err
        assert expected in err and len(err.strip().splitlines()) == 1, (path.name, err)
        assert not out.exists()


def test_quickstart_script_runs(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    done = subprocess.run([sys.executable, str(EXAMPLES / "quickstart.py")], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "snapshots at t =" in done.stdout and (tmp_path / "quickstart.vtkhdf").exists()


def test_the_readme_scene_is_valid():
    text = (ROOT / "README.md").read_text()
    block = text.split("```toml\n", 1)[1].split("```", 1)[0]
    scene = Scene.from_text(block)
    assert scene.chemistry is not None and scene.run.time == 5.0


def test_resume_after_a_kill_between_snapshot_and_checkpoint_and_chained_resumes(tmp_path):
    from warpmedyan.trajectory import TrajectoryWriter

    whole = Simulation(small_scene(time=0.4), device="cpu", seed=9)
    whole.run(out=tmp_path / "whole.vtkhdf")
    # a run to 0.2 s, then one more snapshot written without its checkpoint (a kill in between)
    part = Simulation(small_scene(time=0.4), device="cpu", seed=9)
    part.run(until=0.2, out=tmp_path / "part.vtkhdf")
    extra = Simulation(small_scene(time=0.4), device="cpu", seed=9)
    extra.run(until=0.3, out=tmp_path / "scratch.vtkhdf")
    writer = TrajectoryWriter(h5py.File(tmp_path / "part.vtkhdf", "r+"))
    writer.write(extra)
    writer.close()
    # chained resumes off the snapshot grid: 0.2 -> 0.25 -> 0.4
    for until in (0.25, 0.4):
        sim, writer = Simulation.resume(tmp_path / "part.vtkhdf")
        sim.run(until=until, writer=writer)
    assert np.array_equal(sim.state.bead_positions(), whole.state.bead_positions())
    with Trajectory(tmp_path / "part.vtkhdf") as traj:
        assert np.allclose(traj.times, [0.0, 0.1, 0.2, 0.25, 0.3, 0.4]) and traj.meta.attrs["finished"]
    assert len(vtk_steps(tmp_path / "part.vtkhdf")) == 6


def test_resume_keeps_the_tau_epsilon_and_refuses_other_changes(tmp_path, capsys):
    # tau_exact_below 50 is a GPU's default: a resume on the CPU keeps it rather than taking the CPU's
    sim = Simulation(small_scene(), device="cpu", seed=3, engine="tau", tau_epsilon=0.01, tau_exact_below=50.0)
    sim.run(until=0.1, out=tmp_path / "t.vtkhdf")
    resumed, writer = Simulation.resume(tmp_path / "t.vtkhdf")
    assert resumed.engine_name == "tau" and resumed.engine.epsilon == 0.01 and resumed.engine.exact_below == 50.0
    writer.close()
    path = str(tmp_path / "t.vtkhdf")
    for extra in (["--seed", "2"], ["--chemistry", "nrm"], ["--time", "inf"], ["--time", "0.05"], ["--force"]):
        assert main(["run", "--resume", path, *extra]) == 2, extra
    assert main(["run", "--resume", str(tmp_path / "junk.vtkhdf")]) == 2
    (tmp_path / "junk.txt").write_text("not hdf5")
    assert main(["run", "--resume", str(tmp_path / "junk.txt")]) == 2
    assert "Traceback" not in capsys.readouterr().err


def test_the_nrm_loop_can_move_between_host_and_device_at_a_resume(tmp_path, capsys):
    """--nrm-loop: half a run with the event loop on the host, resumed with it on the device, equals the
    whole run on the device bit for bit (on the CPU both run the same kernels on the same numbers)."""
    scene = _scene_file(tmp_path, time=0.2, interval=0.05)
    whole, part = tmp_path / "whole.vtkhdf", tmp_path / "part.vtkhdf"
    assert main(["run", str(scene), "--out", str(whole), "--device", "cpu", "--seed", "6", "--nrm-loop", "device"]) == 0
    assert "event loop on the host" not in capsys.readouterr().err
    assert main(["run", str(scene), "--out", str(part), "--device", "cpu", "--seed", "6", "--nrm-loop", "host",
                 "--time", "0.1"]) == 0
    assert "(float64, nrm, event loop on the host CPU)" in capsys.readouterr().err
    assert main(["run", "--resume", str(part), "--nrm-loop", "device"]) == 0
    with Trajectory(whole) as a, Trajectory(part) as b:
        assert a.steps == b.steps == 5
        for name in ("copy_numbers", "events", "energy", "time"):
            assert np.array_equal(a.series(name), b.series(name), equal_nan=True)
        for name in ("filament_plus", "linker_ends", "motor_heads"):
            assert np.array_equal(a.frame(name, -1), b.frame(name, -1))
