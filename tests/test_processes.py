"""``warpmedyan run --processes P`` (warpmedyan/parallel.py): the replicas of one run as P batches in
processes of their own give the trajectories of one batch of all, bit for bit (CPU device); a request a
process refuses creates nothing; SIGTERM to the parent stops every process at a checkpoint that resumes."""

import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from warpmedyan.batch import replica_paths, replica_seed
from warpmedyan.cli import main
from warpmedyan.host_launch import host_cores
from warpmedyan.parallel import auto_processes, groups
from warpmedyan.trajectory import Trajectory

from test_batch import SCENE_TOML

ROOT = Path(__file__).resolve().parents[1]


def test_groups_are_contiguous_and_even():
    assert groups(5, 2) == [(0, 3), (3, 2)]
    assert groups(15, 3) == [(0, 5), (5, 5), (10, 5)]
    assert groups(4, 4) == [(0, 1), (1, 1), (2, 1), (3, 1)]
    for replicas in range(1, 12):
        for processes in range(1, replicas + 1):
            parts = groups(replicas, processes)
            assert [first for first, _ in parts] == list(np.cumsum([0] + [n for _, n in parts])[:-1])
            assert sum(n for _, n in parts) == replicas and max(n for _, n in parts) - min(n for _, n in parts) <= 1


def test_auto_processes_follow_the_measured_layouts():
    # a GPU: about 5 replicas a process (3 of 5 for the paper's 15), at most one per two cores; the CPU: a
    # process per core; never more processes than replicas
    assert auto_processes(15, "cuda:0", 16) == 3
    assert auto_processes(16, "cuda:0", 16) == 4
    assert auto_processes(15, "cuda:0", 4) == 2
    assert auto_processes(64, "cuda:1", 16) == 8
    assert auto_processes(4, "cuda:0", 16) == 1
    assert auto_processes(15, "cpu", 16) == 15
    assert auto_processes(15, "cpu", 2) == 2
    assert auto_processes(1, "cpu", 16) == auto_processes(1, "cuda:0", 1) == 1


def same_trajectory(a: Path, b: Path) -> None:
    with Trajectory(a) as ta, Trajectory(b) as tb:
        assert ta.steps == tb.steps and np.array_equal(ta.times, tb.times)
        np.testing.assert_array_equal(ta.series("copy_numbers"), tb.series("copy_numbers"))
        for name in ("filament_plus", "filament_minus", "cylinder_monomers"):
            np.testing.assert_array_equal(ta.frame(name, -1), tb.frame(name, -1))
        np.testing.assert_array_equal(ta.cells(ta.steps - 1)[0], tb.cells(tb.steps - 1)[0])
        for key in ("seed", "batch_seed", "replica"):
            assert ta.meta.attrs[key] == tb.meta.attrs[key], key


def test_replicas_in_processes_are_the_runs_of_one_batch_and_resume_in_processes(tmp_path, capsys):
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE_TOML)
    split, whole = tmp_path / "split.vtkhdf", tmp_path / "whole.vtkhdf"
    assert main(["run", str(scene), "--replicas", "3", "--processes", "2", "--seed", "9", "--time", "0.1",
                 "--out", str(split), "--device", "cpu"]) == 0
    err = capsys.readouterr().err
    assert "3 replicas" in err and "in 2 processes" in err and "spawned from base seed 9" in err
    paths = replica_paths(split, 3)
    # on to the scene's 0.2 s, in as many processes as auto gives this machine (its shares are at one time)
    assert main(["run", "--resume", *map(str, paths), "--processes", "auto"]) == 0
    capsys.readouterr()
    assert main(["run", str(scene), "--replicas", "3", "--seed", "9", "--out", str(whole), "--device", "cpu"]) == 0
    # without --processes the replicas run as one batch, with a hint where auto would split them
    hint = auto_processes(3, "cpu", host_cores())
    assert ("hint: --processes auto" in capsys.readouterr().err) == (hint > 1)
    for r, (a, b) in enumerate(zip(paths, replica_paths(whole, 3))):
        with Trajectory(a) as traj:
            assert traj.meta.attrs["finished"] and traj.times[-1] == pytest.approx(0.2)
            assert int(traj.meta.attrs["replica"]) == r and int(traj.meta.attrs["seed"]) == replica_seed(9, r)
        same_trajectory(a, b)


def test_a_branch_in_processes_is_the_branch_in_one_batch(tmp_path, capsys):
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE_TOML)
    source = tmp_path / "grown.vtkhdf"
    assert main(["run", str(scene), "--seed", "3", "--time", "0.1", "--out", str(source), "--device", "cpu"]) == 0
    split, whole = tmp_path / "split.vtkhdf", tmp_path / "whole.vtkhdf"
    assert main(["run", "--branch", str(source), "--replicas", "3", "--processes", "3", "--seed", "8",
                 "--out", str(split)]) == 0
    assert "branched from" in capsys.readouterr().err
    assert main(["run", "--branch", str(source), "--replicas", "3", "--seed", "8", "--out", str(whole)]) == 0
    for r, (a, b) in enumerate(zip(replica_paths(split, 3), replica_paths(whole, 3))):
        with Trajectory(a) as traj:
            assert traj.times[0] == pytest.approx(0.1) and traj.times[-1] == pytest.approx(0.2)
            assert traj.meta.attrs["branched_from"] == str(source.resolve())
        same_trajectory(a, b)


def test_a_request_that_a_process_refuses_creates_nothing(tmp_path, capsys):
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE_TOML)
    out = tmp_path / "ens.vtkhdf"
    for extra, message in ((["--processes", "0"], "--processes must be between 1 and the 2"),
                           (["--processes", "3"], "--processes must be between 1 and the 2"),
                           (["--processes", "2", "--device", "cuda:7"], "'cuda:7' is not available"),
                           (["--processes", "auto", "--device", "cuda:7"], "'cuda:7' is not available")):
        assert main(["run", str(scene), "--replicas", "2", "--out", str(out), *extra]) == 2, extra
        assert message in capsys.readouterr().err
        assert sorted(tmp_path.iterdir()) == [scene]
    with pytest.raises(SystemExit) as exit_:  # argparse's usage error: status 2, no traceback
        main(["run", str(scene), "--replicas", "2", "--out", str(out), "--processes", "some"])
    assert exit_.value.code == 2 and "must be a whole number or 'auto'" in capsys.readouterr().err
    assert main(["run", str(scene), "--processes", "2", "--out", str(out)]) == 2  # one run is one replica
    assert "--processes must be between 1 and the 1" in capsys.readouterr().err


def test_an_output_one_process_cannot_create_leaves_no_output_of_the_others(tmp_path, capsys):
    # the files are created only once every process has built its batch, and deleted again by all where one
    # process cannot create its own: here replica 1's path is a folder, which --force does not replace
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE_TOML)
    out = tmp_path / "ens.vtkhdf"
    blocked = replica_paths(out, 2)[1]
    blocked.mkdir()
    assert main(["run", str(scene), "--replicas", "2", "--processes", "2", "--out", str(out), "--force",
                 "--device", "cpu"]) == 2
    assert "cannot create the output" in capsys.readouterr().err
    assert sorted(tmp_path.iterdir()) == sorted([scene, blocked]) and not any(blocked.iterdir())


def test_a_refusal_through_python_m_exits_2_with_one_line(tmp_path):
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE_TOML)
    proc = subprocess.run([sys.executable, "-m", "warpmedyan.cli", "run", str(scene), "--replicas", "2",
                           "--processes", "2", "--device", "cuda:7", "--out", str(tmp_path / "ens.vtkhdf")],
                          cwd=ROOT, capture_output=True, text=True, timeout=240)
    lines = [line for line in proc.stderr.splitlines() if line.strip() and not line.startswith("Warp CUDA warning")]
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert len(lines) == 1 and lines[0].startswith("warpmedyan: error: ") and "cuda:7" in lines[0], proc.stderr
    assert sorted(tmp_path.iterdir()) == [scene]


def test_sigterm_stops_every_process_at_a_checkpoint_that_resumes(tmp_path):
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE_TOML.replace("time = 0.2", "time = 3.0").replace("snapshot_interval = 0.1",
                                                                            "snapshot_interval = 0.02"))
    out = tmp_path / "ens.vtkhdf"
    paths = replica_paths(out, 2)
    proc = subprocess.Popen([sys.executable, "-m", "warpmedyan.cli", "run", str(scene), "--replicas", "2",
                             "--processes", "2", "--seed", "5", "--out", str(out), "--device", "cpu"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        if all(_steps(p) >= 3 for p in paths):
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=240)
    if proc.returncode == 0:
        pytest.skip("the run finished before the signal arrived")
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "stopped by signal SIGTERM" in err and "Traceback" not in err, err
    for path in paths:
        with Trajectory(path) as traj:
            assert not traj.meta.attrs["finished"] and "checkpoint" in traj.meta
            assert traj.steps >= 3
    stopped_at = [_steps(p) for p in paths]  # the processes may have stopped at different windows
    assert main(["run", "--resume", *map(str, paths), "--processes", "2",
                 "--time", f"{0.02 * max(stopped_at) + 0.04:g}"]) == 0
    for path, steps in zip(paths, stopped_at):
        with Trajectory(path) as traj:
            assert traj.meta.attrs["finished"] and traj.steps > steps


def _steps(path: Path) -> int:
    """Snapshots written to ``path`` so far (0 while it does not exist or is being created)."""
    try:
        with h5py.File(path, "r", locking=False) as f:
            return int(f["VTKHDF/Steps"].attrs["NSteps"])
    except (OSError, KeyError):
        return 0
