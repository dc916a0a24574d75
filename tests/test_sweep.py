"""Sweeps (warpmedyan/sweep.py, docs/sweep.md): the grid, run_ids and seeds; every validation error
exits 2 from the CLI naming its key and creating nothing; the same table locally and on an embedded
Dask cluster; a killed worker's batch retried; failures reported, never dropped; a finished sweep
re-runs nothing and an unfinished run is resumed.

The scene is tiny (a 500 nm box, 3 filaments, 0.05 s simulated) so that the file runs in seconds.
The task wrappers below are top-level functions: Dask workers import this module by name to run them.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from warpmedyan import sweep as sweep_module
from warpmedyan.cli import main
from warpmedyan.sweep import Sweep, run_batch, run_sweep

pytest.importorskip("dask.distributed")

ROOT = Path(__file__).resolve().parents[1]

SCENE = """
[boundary]
shape = "box"
size = [500.0, 500.0, 500.0]
shift = 50.0

[compartments]
size = [250.0, 250.0, 250.0]

[random_filaments]
count = 3
monomers = 40

[chemistry]
window = 0.01

[chemistry.actin]
concentration = 2.0
treadmilling_factor = 1.0

[run]
time = 1.0
snapshot_interval = 0.05
"""

SWEEP = """
scene = "scene.toml"
replicas = 2
seed = 7
time = 0.05

[parameters]
"chemistry.actin.treadmilling_factor" = [1.0, 3.0]
"chemistry.actin.concentration" = [2.0, 4.0]
"""

METRICS = ("mean_filament_length_nm", "g_actin_uM", "filament_count", "energy_total_pN_nm")


def write_sweep(folder: Path, text: str = SWEEP) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "scene.toml").write_text(SCENE, encoding="utf-8")
    (folder / "sweep.toml").write_text(text, encoding="utf-8")
    return folder / "sweep.toml"


def by_id(rows: list[dict]) -> dict[str, dict]:
    return {row["run_id"]: row for row in rows}


# Task wrappers run on Dask workers (and so defined at the top level of an importable module).

def kill_after_first_run(runs, out, device, on_row=None, marker=None):
    """The first attempt of any batch finishes its first run, then kills its worker process."""
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return run_batch(runs, out, device, on_row)
    os.close(fd)
    run_batch(runs[:1], out, device)
    os.kill(os.getpid(), signal.SIGKILL)


def always_fail(runs, out, device, on_row=None, log=None):
    """Records each attempt in ``log``, then fails every run of the batch."""
    with open(log, "a", encoding="utf-8") as f:
        f.write(runs[0].run_id + "\n")
    raise RuntimeError(f"no GPU left for {runs[0].run_id}")


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    """The 2 × 2 × 2 sweep run in this process: (folder with sweep.toml, out, rows)."""
    folder = tmp_path_factory.mktemp("sweep")
    path = write_sweep(folder)
    out = folder / "out"
    rows = run_sweep(path, out, device="cpu")
    return folder, out, rows


@pytest.fixture(scope="module")
def cluster():
    """A Dask cluster of 2 worker processes for the --scheduler path."""
    from dask.distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        yield c


# --------------------------------------------------------------------------------------------------
def test_grid_run_ids_and_seeds(tmp_path):
    sweep = Sweep.from_toml(write_sweep(tmp_path))
    ids = [run.run_id for run in sweep.runs]
    assert ids == [f"p{p:03d}_r{r:02d}" for p in range(4) for r in range(2)]
    assert [run.values for run in sweep.runs[::2]] == [
        {"chemistry.actin.treadmilling_factor": tf, "chemistry.actin.concentration": c}
        for tf in (1.0, 3.0) for c in (2.0, 4.0)]  # the first key varies slowest
    expected = [int(np.random.SeedSequence(7, spawn_key=(i, j, r)).generate_state(1)[0] >> 1)
                for i in range(2) for j in range(2) for r in range(2)]
    assert [run.seed for run in sweep.runs] == expected
    assert len(set(expected)) == 8
    nested = np.random.SeedSequence(7).spawn(2)[1].spawn(2)[0].spawn(2)[1]  # axis by axis, then the replicas
    assert sweep.runs[5].seed == int(nested.generate_state(1)[0] >> 1)
    # the variant carries the values and the sweep's time
    scene = json.loads(sweep.runs[-1].scene)
    assert scene["chemistry"]["actin"] == {"concentration": 4.0, "treadmilling_factor": 3.0}
    assert scene["run"]["time"] == 0.05
    # more replicas and a value appended to any list keep every existing combination's seed
    bigger = Sweep.from_toml(write_sweep(tmp_path / "b", SWEEP.replace("replicas = 2", "replicas = 3")
                                         .replace("[2.0, 4.0]", "[2.0, 4.0, 8.0]")))
    assert len(bigger.runs) == 18

    def seeds(s):
        return {(*run.values.values(), run.replica): run.seed for run in s.runs}

    assert seeds(sweep).items() <= seeds(bigger).items()
    # TOML's nested keys name the same parameters as quoted dotted keys
    nested = Sweep.from_toml(write_sweep(tmp_path / "n", SWEEP.replace(
        '[parameters]\n"chemistry.actin.treadmilling_factor"', "[parameters.chemistry.actin]\ntreadmilling_factor")
        .replace('"chemistry.actin.concentration"', "concentration")))
    assert nested.runs == sweep.runs


BAD = {  # sweep text → a piece of the one-line error (the key)
    "unknown_key": (SWEEP.replace("replicas = 2", "replica = 2"), "'replica'"),
    "no_seed": (SWEEP.replace("seed = 7\n", ""), "'seed'"),
    "zero_replicas": (SWEEP.replace("replicas = 2", "replicas = 0"), "'replicas'"),
    "negative_time": (SWEEP.replace("time = 0.05", "time = -1.0"), "'time'"),
    "missing_scene": (SWEEP.replace('"scene.toml"', '"nowhere.toml"'), "'scene' = 'nowhere.toml'"),
    "table_not_in_scene": (SWEEP + '"chemistry.formin.concentration" = [0.1]\n', "chemistry.formin"),
    "misspelt_key": (SWEEP + '"chemistry.actin.concentraton" = [1.0]\n', "chemistry.actin.concentraton"),
    "invalid_value": (SWEEP.replace("[2.0, 4.0]", "[2.0, -4.0]"), "chemistry.actin.concentration"),
    "empty_list": (SWEEP.replace("[2.0, 4.0]", "[]"), "chemistry.actin.concentration"),
    "repeated_value": (SWEEP.replace("[2.0, 4.0]", "[2.0, 2.0]"), "chemistry.actin.concentration"),
    "not_a_table": (SWEEP + '"boundary.size.x" = [400.0]\n', "boundary.size"),
    "snapshot_shorter_than_window": (SWEEP + '"run.snapshot_interval" = [0.001]\n', "snapshot_interval"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_sweeps_exit_2_naming_the_key_and_create_nothing(tmp_path, capsys, name):
    text, expected = BAD[name]
    path = write_sweep(tmp_path, text)
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("warpmedyan: error:") and expected in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_a_bad_sweep_from_the_shell_has_no_traceback(tmp_path):
    path = write_sweep(tmp_path, BAD["invalid_value"][0])
    done = subprocess.run([sys.executable, "-m", "warpmedyan.cli", "sweep", str(path), "--out", str(tmp_path / "out"),
                           "--local-cluster", "2"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "'chemistry.actin.concentration' = -4.0" in done.stderr
    assert not (tmp_path / "out").exists()


def test_output_of_another_sweep_is_refused(local_sweep, capsys):
    folder, out, _ = local_sweep
    other = write_sweep(folder / "other", SWEEP.replace("seed = 7", "seed = 8"))
    assert main(["sweep", str(other), "--out", str(out)]) == 2
    assert "p000_r00" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------------
def test_the_local_sweep_writes_one_row_per_run(local_sweep):
    _, out, rows = local_sweep
    assert [row["status"] for row in rows] == ["ok"] * 8
    assert all(row["action"] == "ran" and row["sim_time_s"] == pytest.approx(0.05) for row in rows)
    table = json.loads((out / "results.json").read_text())
    assert [row["run_id"] for row in table] == [row["run_id"] for row in rows]
    header = (out / "results.csv").read_text().splitlines()[0].split(",")
    assert header[:11] == ["run_id", "point", "replica", "chemistry.actin.treadmilling_factor",
                           "chemistry.actin.concentration", "seed", "status", "action", "wall_s", "sim_time_s",
                           "trajectory"]
    assert set(METRICS) <= set(header)
    for row in rows:
        with h5py.File(out / row["trajectory"], "r") as f:
            assert f["warpmedyan"].attrs["seed"] == str(row["seed"]) and f["warpmedyan"].attrs["finished"]
    # more G-actin at t = 0 leaves more G-actin at the end
    assert by_id(rows)["p001_r00"]["g_actin_uM"] > by_id(rows)["p000_r00"]["g_actin_uM"]


def test_an_embedded_dask_cluster_gives_the_same_table(local_sweep, tmp_path):
    folder, _, local_rows = local_sweep
    rows = run_sweep(folder / "sweep.toml", tmp_path / "out", local_cluster=2, device="cpu")
    local = by_id(local_rows)
    assert [row["run_id"] for row in rows] == list(local)
    for row in rows:
        expect = local[row["run_id"]]
        assert row["status"] == "ok" and row["seed"] == expect["seed"]
        assert {k: row[k] for k in METRICS} == {k: expect[k] for k in METRICS}, row["run_id"]


def test_a_killed_worker_batch_is_retried(cluster, tmp_path):
    path = write_sweep(tmp_path, SWEEP.replace("[2.0, 4.0]", "[2.0]"))
    marker = tmp_path / "killed"
    rows = run_sweep(path, tmp_path / "out", scheduler=cluster.scheduler_address, device="cpu",
                     task=functools.partial(kill_after_first_run, marker=str(marker)))
    assert marker.exists()
    assert [row["status"] for row in rows] == ["ok"] * 4
    # the killed attempt had finished its batch's first run, which the retry only read
    assert sorted(row["action"] for row in rows) == ["existing", "ran", "ran", "ran"]


def test_failed_batches_are_retried_then_reported(cluster, tmp_path):
    path = write_sweep(tmp_path, SWEEP.replace("[2.0, 4.0]", "[2.0]"))
    log = tmp_path / "attempts"
    rows = run_sweep(path, tmp_path / "out", scheduler=cluster.scheduler_address, retries=1, device="cpu",
                     task=functools.partial(always_fail, log=str(log)))
    assert sorted(log.read_text().split()) == ["p000_r00"] * 2 + ["p001_r00"] * 2  # one retry each
    assert [row["status"] for row in rows] == ["failed"] * 4
    assert all(row["error"] == f"RuntimeError: no GPU left for p{row['point']:03d}_r00" for row in rows)
    assert [row["status"] for row in json.loads((tmp_path / "out" / "results.json").read_text())] == ["failed"] * 4


def test_a_failing_run_exits_1_and_is_listed(tmp_path, capsys, monkeypatch):
    path = write_sweep(tmp_path, SWEEP.replace("[2.0, 4.0]", "[2.0]").replace("replicas = 2", "replicas = 1"))
    real = sweep_module.run_one

    def fail_on_factor_3(run, out, device="auto"):
        if run.values["chemistry.actin.treadmilling_factor"] == 3.0:
            raise RuntimeError("out of memory")
        return real(run, out, device)

    monkeypatch.setattr(sweep_module, "run_one", fail_on_factor_3)
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--device", "cpu", "--retries", "1"]) == 1
    err = capsys.readouterr().err
    assert "1 of 2 runs failed" in err and "p001_r00: RuntimeError: out of memory" in err
    table = by_id(json.loads((out / "results.json").read_text()))
    assert table["p000_r00"]["status"] == "ok" and table["p001_r00"]["status"] == "failed"
    assert table["p001_r00"]["error"] == "RuntimeError: out of memory"
    assert "RuntimeError: out of memory" in (out / "results.csv").read_text()


# --------------------------------------------------------------------------------------------------
def test_a_finished_sweep_reruns_nothing(local_sweep, capsys):
    folder, out, first = local_sweep
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()}
    assert main(["sweep", str(folder / "sweep.toml"), "--out", str(out), "--device", "cpu"]) == 0
    assert capsys.readouterr().err.count("ok (existing)") == 8
    assert {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()} == stamps
    again = json.loads((out / "results.json").read_text())
    for row, before in zip(again, first):
        assert row["action"] == "existing" and row["wall_s"] == before["wall_s"]
        assert {k: row[k] for k in METRICS} == {k: before[k] for k in METRICS}


def test_an_unfinished_run_is_resumed(local_sweep, tmp_path):
    folder, out, first = local_sweep
    sweep = Sweep.from_toml(folder / "sweep.toml")
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    run = sweep.runs[3]
    from warpmedyan import Scene, Simulation

    path = copy / run.trajectory
    Simulation(Scene.from_text(run.scene), device="cpu", seed=run.seed).run(until=0.02, out=path)
    with h5py.File(path, "r+") as f:  # as a run killed after its checkpoint at 0.02 s leaves it
        f["warpmedyan"].attrs["finished"] = False
    rows = by_id(run_sweep(sweep, copy, device="cpu"))
    assert rows[run.run_id]["action"] == "resumed"
    assert [r["action"] for r in rows.values()].count("existing") == 7
    expect = by_id(first)[run.run_id]
    assert {k: rows[run.run_id][k] for k in METRICS} == {k: expect[k] for k in METRICS}
