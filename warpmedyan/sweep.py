"""Parameter sweeps: a grid of scene values × replicas, run locally or on a Dask cluster, gathered
into one results table. The sweep file is documented in ``docs/sweep.md``.

A sweep file names a scene, a base seed, a replica count and ``[parameters]``: dotted scene keys,
each with a list of values. The grid is the Cartesian product of those lists (the first key varies
slowest); each grid point × replica is one run with its own scene variant and seed, and writes
``OUT/runs/<run_id>.vtkhdf``. Everything is validated when the file is read: every value and every
grid point is applied to the scene and the result re-validated, so a bad value fails before any run
starts, with a :class:`SweepError` naming the key.

Execution goes by *batch*, the replicas of one grid point (:func:`run_batch`): in this process, one
batch after the other, or one Dask task per batch (on the CPU device, per run). A run whose trajectory
is finished is not run again and one with a checkpoint is resumed, so a killed sweep continues where
it stopped when the same command is given again.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import itertools
import json
import math
import os
import re
import tomllib
import uuid
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import mps as mps_service
from .scene import Scene, SceneError

__all__ = ["BatchFailed", "Run", "Sweep", "SweepError", "run_batch", "run_one", "run_sweep"]

SWEEP_KEYS = ("parameters", "replicas", "scene", "seed", "time")
FIXED_COLUMNS = ("run_id", "point", "replica")
RUN_COLUMNS = ("seed", "status", "action", "wall_s", "sim_time_s", "trajectory", "error")
DEVICE_SYNTAX = re.compile(r"cpu|auto|cuda(:(0|[1-9][0-9]*))?")


class SweepError(SceneError):
    """A sweep that cannot be run as given. The message names the key and says how to fix it."""


class BatchFailed(RuntimeError):
    """A batch in which at least one run failed; ``rows`` holds every run's row (failed ones too)."""

    def __init__(self, message: str, rows: list[dict]):
        super().__init__(message, rows)  # both in args, so the exception pickles back from a Dask worker
        self.rows = rows

    def __str__(self) -> str:
        return self.args[0]


@dataclass(frozen=True)
class Run:
    """One run of a sweep: grid point ``point`` with its parameter ``values`` (dotted key → value),
    replica ``replica``, its ``seed``, and its validated scene variant as JSON text (``Scene.source``,
    which the trajectory records)."""

    run_id: str
    point: int
    replica: int
    values: dict[str, Any]
    seed: int
    scene: str

    @property
    def trajectory(self) -> str:
        """The trajectory's path relative to the sweep's output folder."""
        return f"runs/{self.run_id}.vtkhdf"


@dataclass(frozen=True)
class Sweep:
    """A validated sweep. Build with :meth:`from_toml`.

    parameters: dotted scene key → list of values (the grid axes, in file order); replicas: runs per
    grid point; seed: the base seed; time: the simulated end time (s) of every run, or None for the
    scene's ``run.time``; runs: every run, grid point by grid point.
    """

    path: Path
    scene_path: Path
    parameters: dict[str, list]
    replicas: int
    seed: int
    time: float | None
    runs: tuple[Run, ...]

    @classmethod
    def from_toml(cls, path: str | Path) -> Sweep:
        """Read a sweep file, apply every value and grid point to its scene and validate each."""
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except OSError as err:
            raise SweepError(f"cannot read sweep file '{path}': {err.strerror}") from None
        except UnicodeDecodeError:
            raise SweepError(f"sweep file '{path}' is not UTF-8 text; save it as UTF-8 TOML") from None
        except tomllib.TOMLDecodeError as err:
            raise SweepError(f"'{path}' is not valid TOML: {err}") from None
        unknown = sorted(set(data) - set(SWEEP_KEYS))
        if unknown:
            raise SweepError(f"unknown key '{unknown[0]}' in sweep '{path}'; remove it or use one of: "
                             f"{', '.join(SWEEP_KEYS)} (see docs/sweep.md)")
        scene_name = data.get("scene")
        if not isinstance(scene_name, str):
            raise SweepError(f"'scene' in sweep '{path}' must be the scene file's path, relative to the sweep file "
                             f"(got {scene_name!r})")
        scene_path = (path.parent / scene_name).resolve()
        if not scene_path.is_file():
            raise SweepError(f"'scene' = {scene_name!r} in sweep '{path}': there is no such file ({scene_path}); "
                             "give the scene's path relative to the sweep file's folder")
        replicas = _integer(data, "replicas", 1, minimum=1)
        seed = _integer(data, "seed", None, minimum=0)  # required: every run's seed derives from it
        end = data.get("time")
        if end is not None and (isinstance(end, bool) or not isinstance(end, (int, float))
                                or not math.isfinite(end) or end <= 0):
            raise SweepError(f"'time' must be a positive number of simulated seconds (got {end!r})")
        parameters = _flatten(data.get("parameters", {}), "")
        if end is not None and "run.time" in parameters:
            raise SweepError("'time' and the parameter 'run.time' are both given; keep one of them")

        try:
            base = Scene.from_toml(scene_path)
        except SceneError as err:
            raise SweepError(f"the sweep's scene '{scene_name}' is invalid: {err}") from None
        if base.chemistry is None:
            raise SweepError(f"the scene '{scene_name}' has no [chemistry] table, so there is nothing to run")
        text = scene_path.read_text(encoding="utf-8")
        base_data = tomllib.loads(text)
        if end is not None:
            base_data.setdefault("run", {})["time"] = float(end)
            _validate(base_data, f"'time' = {end!r}")
        for key, values in parameters.items():  # each value alone first, so an error names its key
            for value in values:
                _validate(_variant(base_data, {key: value}, scene_name), f"[parameters] '{key}' = {value!r}")

        keys = list(parameters)
        points = list(itertools.product(*(range(len(v)) for v in parameters.values())))
        runs = []
        for p, indices in enumerate(points):
            values = {key: parameters[key][i] for key, i in zip(keys, indices)}
            label = ", ".join(f"'{k}' = {v!r}" for k, v in values.items())
            source = _validate(_variant(base_data, values, scene_name), f"grid point p{p:03d} ({label})")
            for r in range(replicas):
                runs.append(Run(_run_id(p, r), p, r, values, _seed(seed, indices, r), source))
        return cls(path, scene_path, parameters, replicas, seed, None if end is None else float(end), tuple(runs))

    def batches(self, per_run: bool = False) -> list[list[Run]]:
        """The runs grouped by grid point, one batch (and one Dask task) per point; with ``per_run``, each
        run a batch of its own."""
        if per_run:
            return [[run] for run in self.runs]
        return [list(group) for _, group in itertools.groupby(self.runs, key=lambda run: run.point)]


def _run_id(point: int, replica: int) -> str:
    """``p<point>_r<replica>`` with at least 3 and 2 digits: fixed widths, so an id never depends on
    how many points or replicas the sweep has (p1000 and r100 only appear once a sweep grows that far,
    and every existing id stays the same)."""
    return f"p{point:03d}_r{replica:02d}"


def _integer(data: dict, key: str, default: int | None, minimum: int) -> int:
    value = data.get(key, default)
    if value is None:
        raise SweepError(f"the sweep has no '{key}'; add {key} = N (an integer >= {minimum}; see docs/sweep.md)")
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise SweepError(f"'{key}' must be an integer >= {minimum} (got {value!r})")
    return value


def _flatten(table: Any, prefix: str) -> dict[str, list]:
    """``[parameters]`` as dotted key → list of values. Quoted dotted keys ("a.b" = [...]) and TOML's
    nested tables (a.b = [...], or [parameters.a] b = [...]) give the same keys."""
    if not isinstance(table, dict):
        raise SweepError(f"'parameters{prefix}' must be a table of dotted scene keys, each with a list of values")
    flat = {}
    for key, values in table.items():
        name = f"{prefix}.{key}" if prefix else key
        if isinstance(values, dict):
            flat.update(_flatten(values, name))
            continue
        if not isinstance(values, list) or not values:
            raise SweepError(f"[parameters] '{name}' must be a non-empty list of values, e.g. [1.0, 2.0] "
                             f"(got {values!r})")
        try:
            texts = [json.dumps(v, sort_keys=True, default=str, allow_nan=False) for v in values]
        except ValueError:  # nan or inf: no scene key takes one, and the JSON table could not hold it
            raise SweepError(f"[parameters] '{name}' has a value that is not a finite number ({values!r}); "
                             "give finite values") from None
        if len(set(texts)) != len(texts):
            raise SweepError(f"[parameters] '{name}' lists a value twice ({values!r}); list each value once "
                             "(use replicas for repeats)")
        flat[name] = values
    return flat


def _variant(base: dict, values: dict[str, Any], scene_name: str) -> dict:
    """A copy of the scene's TOML dict with each dotted key set to its value. Every table on a key's
    path must exist in the scene (a sweep varies values; it does not add parts such as formin); the
    last part may be new, a default made explicit, and the scene's validation decides whether it is a key."""
    data = copy.deepcopy(base)
    for key, value in values.items():
        parts = key.split(".")
        table = data
        for depth, part in enumerate(parts[:-1]):
            where = ".".join(parts[: depth + 1])
            if part not in table:
                raise SweepError(f"[parameters] '{key}': the scene '{scene_name}' has no table [{where}]; add it to "
                                 "the scene (its keys then take their defaults) or fix the key (see docs/scene.md)")
            if not isinstance(table[part], dict):
                raise SweepError(f"[parameters] '{key}': '{where}' in the scene is not a table; give its value "
                                 f"whole as '{where}' = [...] (see docs/sweep.md)")
            table = table[part]
        table[parts[-1]] = copy.deepcopy(value)
    return data


def _validate(data: dict, what: str) -> str:
    """The scene variant's source text (JSON) if it validates; otherwise a SweepError naming ``what``."""
    try:
        return Scene.from_dict(data).source
    except SceneError as err:
        raise SweepError(f"{what} makes the scene invalid: {err}") from None


def _seed(seed: int, indices: tuple[int, ...], replica: int) -> int:
    """The seed of replica ``replica`` at the grid point whose values have ``indices`` in their lists:
    ``SeedSequence(seed, spawn_key=(*indices, replica))`` (warpmedyan.batch.replica_seed), so a sweep's
    replicas of one point are those of ``warpmedyan run --replicas`` spawned from that key, and more
    replicas or values appended to any list keep every existing combination's seed."""
    from .batch import replica_seed

    return replica_seed(seed, replica, indices)


# --------------------------------------------------------------------------------------------------
# Runs and batches: top-level functions, imported by name on Dask workers.

def _stage(path: Path) -> str:
    """'finished', 'unfinished' (has a checkpoint to resume from) or 'new' (absent or unusable)."""
    from .trajectory import Trajectory

    if not path.is_file():
        return "new"
    try:
        traj = Trajectory(path)
    except (OSError, KeyError):  # killed while it was being created
        return "new"
    with traj:
        if bool(traj.meta.attrs.get("finished", False)):
            return "finished"
        return "unfinished" if "checkpoint" in traj.meta or "checkpoint_new" in traj.meta else "new"


def run_one(run: Run, out: str | Path, device: str = "auto") -> dict:
    """Run (or resume, or only read) one run into ``out/runs/<run_id>.vtkhdf`` and return its row:
    status "ok", action ("ran", "resumed" or "existing"), the wall seconds of the simulation as the
    trajectory records them (``/warpmedyan@wall_s``: every piece of the run, not the time to read it;
    NaN, null in the table, for a file written before that attribute), the simulated end time and the
    metrics of ``warpmedyan.analysis.summarize``. Errors propagate."""
    from .analysis import summarize
    from .simulation import Simulation
    from .trajectory import Trajectory

    path = Path(out) / run.trajectory
    action = {"finished": "existing", "unfinished": "resumed", "new": "ran"}[_stage(path)]
    if action == "resumed":
        try:
            sim, writer = Simulation.resume(path, device=device)
        except (OSError, KeyError, ValueError):  # a checkpoint that cannot be read: the seed gives the same run
            action = "ran"
        else:
            sim.run(writer=writer)
    if action == "ran":
        Simulation(Scene.from_text(run.scene), device=device, seed=run.seed).run(out=path)
    with Trajectory(path) as traj:
        sim_time = float(traj.times[-1])
        wall = float(traj.meta.attrs.get("wall_s", math.nan))
    return _row(run, "ok", action, wall, sim_time) | dict(summarize(path))


def run_batch(runs: list[Run], out: str | Path, device: str = "auto",
              on_row: Callable[[dict], None] | None = None) -> list[dict]:
    """Run one batch on ``device`` and return a row per run: the runs that have not started run
    together as one :class:`~warpmedyan.batch.Batch` (replicas in one set of launches), then every run
    is resumed or read one by one (:func:`run_one`). ``on_row`` is called with each row as it is made.
    A run that fails does not stop the others; if any failed, :class:`BatchFailed` is raised at the end
    with every row, so that Dask retries the batch (its finished runs are then only read)."""
    from .simulation import Interrupted

    fresh = [run for run in runs if _stage(Path(out) / run.trajectory) == "new"]
    together: dict[str, str | None] = {}  # run_id → the batch's error, or None when it ran
    if len(fresh) > 1:
        try:
            _run_together(fresh, out, device)
            together = dict.fromkeys((run.run_id for run in fresh), None)
        except Interrupted:
            raise
        except Exception as err:  # each run is then tried alone below, and reports its own error
            together = dict.fromkeys((run.run_id for run in fresh), _describe(err))
    rows = []
    for run in runs:
        try:
            row = run_one(run, out, device)
            if run.run_id in together and together[run.run_id] is None:
                row["action"] = "ran"
        except Interrupted:
            raise
        except Exception as err:  # recorded in the table, and the batch retried
            row = _row(run, "failed", None, None, None, error=_describe(err))
        rows.append(row)
        if on_row is not None:
            on_row(row)
    failed = [row["run_id"] for row in rows if row["status"] != "ok"]
    if failed:
        raise BatchFailed(f"{len(failed)} of {len(rows)} runs failed: {', '.join(failed)}", rows)
    return rows


def _run_together(runs: list[Run], out: str | Path, device: str) -> None:
    """Run the replicas of one grid point (one scene, new trajectories) as one batch."""
    from .batch import Batch
    from .simulation import Simulation

    scene = Scene.from_text(runs[0].scene)
    batch = Batch(sims=[Simulation(scene, device=device, seed=run.seed) for run in runs])
    paths = [Path(out) / run.trajectory for run in runs]
    for path in paths:
        path.parent.mkdir(parents=True, exist_ok=True)
    batch.run(writers=batch.create_writers(paths))


def _row(run: Run, status: str, action: str | None, wall: float | None, sim_time: float | None,
         error: str | None = None) -> dict:
    return {"run_id": run.run_id, "point": run.point, "replica": run.replica, **run.values, "seed": run.seed,
            "status": status, "action": action, "wall_s": wall, "sim_time_s": sim_time,
            "trajectory": run.trajectory, "error": error}


def _describe(err: BaseException) -> str:
    return f"{type(err).__name__}: {err}"


def _failed_rows(batch: list[Run], err: BaseException) -> list[dict]:
    """The rows of a batch whose last attempt raised ``err``."""
    if isinstance(err, BatchFailed):
        return err.rows
    return [_row(run, "failed", None, None, None, error=_describe(err)) for run in batch]


# --------------------------------------------------------------------------------------------------
# The sweep: check the outputs, run the batches here or on Dask, gather the table.

def run_sweep(sweep: Sweep | str | Path, out: str | Path, scheduler: str | None = None,
              local_cluster: int | None = None, retries: int = 2, device: str = "auto",
              progress: Callable[[dict], None] | None = None, started: Callable[[str], None] | None = None,
              task: Callable | None = None, mps: bool = False) -> list[dict]:
    """Run every run of ``sweep`` that is not finished in ``out`` and write ``out/results.csv`` and
    ``out/results.json`` (rewritten as each batch ends, unfinished runs "pending"). Returns the rows in
    run order; a failed run has status "failed" and its error, it is never dropped.

    Without ``scheduler`` or ``local_cluster`` the batches run in this process, one after the other.
    ``scheduler="tcp://host:port"`` submits one Dask task per batch to that cluster (per run with
    ``device="cpu"``, where a batch's replicas would step one after another anyway); ``local_cluster=N``
    starts an embedded LocalCluster of N single-threaded worker processes. A batch with a failed run
    is retried up to ``retries`` times (locally, and by Dask); on the embedded cluster a worker that
    dies also counts against ``retries`` (Dask's allowed-failures). Every check of the request comes
    before anything is created; then ``started`` is called with where the runs go ("in this process
    on cpu", ...), and ``progress`` with each row as it arrives. ``task`` is the function run per batch
    (default :func:`run_batch`); on Dask it must be a top-level function that workers can import.

    ``mps`` (with ``local_cluster``, on a GPU) makes the embedded cluster's workers the clients of an MPS
    daemon of the sweep's own (warpmedyan/mps.py), so that their kernels share the card at once, and gives
    each run a task of its own, as ``run --processes auto --mps`` gives each replica a process. A daemon that
    cannot start refuses the sweep before anything is created.
    """
    sweep = sweep if isinstance(sweep, Sweep) else Sweep.from_toml(sweep)
    out = Path(out).resolve()
    if scheduler is not None and local_cluster is not None:
        raise SweepError("give either --scheduler or --local-cluster, not both")
    if local_cluster is not None and local_cluster < 1:
        raise SweepError(f"--local-cluster must be a number of workers >= 1 (got {local_cluster})")
    if retries < 0:
        raise SweepError(f"--retries must be >= 0 (got {retries})")
    if not isinstance(device, str) or DEVICE_SYNTAX.fullmatch(device) is None:
        # only the syntax here: whether the device exists is for the machine that runs a batch to say
        raise SweepError(f"--device must be cpu, cuda, cuda:N or auto (got {device!r})")
    if mps:
        _check_mps(local_cluster, device)
    if out.exists() and not out.is_dir():
        raise SweepError(f"the output '{out}' exists and is not a folder; choose another")
    _check_existing(sweep, out)
    task = task or run_batch
    rows = {run.run_id: _row(run, "pending", None, None, None) for run in sweep.runs}

    def gathered(batch_rows: list[dict]) -> None:
        for row in batch_rows:
            rows[row["run_id"]] = row
        _write_results(out, list(rows.values()), list(sweep.parameters))

    if scheduler is None and local_cluster is None:
        from .device import resolve_device

        device = resolve_device(device)
        (out / "runs").mkdir(parents=True, exist_ok=True)
        if started is not None:
            started(f"in this process on {device}")
        for batch in sweep.batches():
            gathered(_local_batch(task, batch, out, device, retries, progress))
    else:
        with _dask_client(scheduler, local_cluster, retries, mps) as (client, mps_variables):
            (out / "runs").mkdir(parents=True, exist_ok=True)
            if started is not None:
                started(f"on the Dask cluster at {scheduler}" if scheduler else
                        f"on an embedded Dask cluster of {local_cluster} workers{' under MPS' if mps else ''}")
            # on the CPU a batch's replicas step alone, one after another (docs/batch.md), so a task per
            # run lets the workers run them at once; under MPS the workers' kernels share the card at once
            batches = sweep.batches(per_run=device == "cpu" or mps)
            for batch_rows in _dask_batches(client, task, batches, out, device, retries):
                for row in batch_rows:
                    if progress is not None:
                        progress(row)
                gathered(batch_rows)
            if mps_variables and any(row["action"] in ("ran", "resumed") for row in rows.values()):
                _check_connected(mps_variables)  # runs that were finished already used no GPU
    return list(rows.values())


def _check_existing(sweep: Sweep, out: Path) -> None:
    """Refuse a trajectory in ``out/runs`` that another sweep wrote (another scene or seed for its run_id)."""
    from .trajectory import Trajectory

    for run in sweep.runs:
        path = out / run.trajectory
        if not path.is_file():
            continue
        try:
            traj = Trajectory(path)
        except (OSError, KeyError):
            continue  # unusable: the run starts afresh
        with traj:
            same = str(traj.meta.attrs["seed"]) == str(run.seed) and str(traj.meta.attrs["scene"]) == run.scene
        if not same:
            raise SweepError(f"'{path}' was written for another scene or seed than run {run.run_id} of this sweep; "
                             "choose another --out, or remove it to run it again (more replicas, or values appended "
                             "to the first parameter's list, keep the existing run_ids; see docs/sweep.md)")


def _local_batch(task: Callable, batch: list[Run], out: Path, device: str, retries: int,
                 progress: Callable[[dict], None] | None) -> list[dict]:
    """One batch in this process, with up to ``retries`` further attempts."""
    from .simulation import Interrupted

    failure: BaseException | None = None
    for _ in range(retries + 1):
        try:
            return task(batch, str(out), device, on_row=progress)
        except Interrupted:
            raise
        except Exception as err:
            failure = err
    return _failed_rows(batch, failure)


def _check_mps(local_cluster: int | None, device: str) -> None:
    """Refuse ``mps`` where there is no embedded cluster on a GPU to share."""
    from .device import resolve_device

    if local_cluster is None:
        raise SweepError("--mps starts an MPS daemon for the workers of --local-cluster N on this machine; "
                         "give --local-cluster N (a --scheduler's workers need MPS started on their machines)")
    refusal = (mps_service.device_refusal(device, resolve_device(device))
               or mps_service.clients_refusal(local_cluster, "workers", "--local-cluster"))
    if refusal:
        raise SweepError(refusal)


def _check_connected(variables: dict[str, str]) -> None:
    """Warn where no worker connected to the MPS daemon of ``variables`` (the workers' CUDA contexts stay
    open until the cluster closes, so a worker that connected still has its server)."""
    if not mps_service.connected(variables):
        warnings.warn(mps_service.unconnected("worker"), RuntimeWarning, stacklevel=3)


@contextlib.contextmanager
def _dask_client(scheduler: str | None, local_cluster: int | None, retries: int, mps: bool = False):
    """(client, MPS variables): a Dask client of the cluster at ``scheduler``, or of an embedded LocalCluster
    of ``local_cluster`` worker processes with one thread each. Its workers get this process's
    WARP_CACHE_PATH, so they load the kernels already compiled, with ``mps`` the variables of an MPS daemon
    started for them (:func:`warpmedyan.mps.daemon`, quit when the cluster has closed; else the variables are
    {}), and its scheduler counts a worker's death against ``retries``."""
    try:
        import dask
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise SweepError("running a sweep on Dask needs dask[distributed]; install warpmedyan[sweep]") from None
    variables: dict[str, str] = {}
    with contextlib.ExitStack() as stack:
        if local_cluster is not None:
            stack.enter_context(dask.config.set({"distributed.scheduler.allowed-failures": retries}))
            env = {"WARP_CACHE_PATH": os.environ["WARP_CACHE_PATH"]} if "WARP_CACHE_PATH" in os.environ else {}
            if mps:
                try:
                    variables = stack.enter_context(mps_service.daemon())
                except mps_service.MpsError as err:
                    raise SweepError(mps_service.start_refusal(err, "workers")) from None
                env.update(variables)
            cluster = stack.enter_context(LocalCluster(n_workers=local_cluster, threads_per_worker=1, processes=True,
                                                       dashboard_address=None, env=env))
            client = stack.enter_context(Client(cluster))
        else:
            try:
                client = stack.enter_context(Client(scheduler, timeout="10s"))
            except (OSError, ValueError) as err:
                raise SweepError(f"cannot reach the Dask scheduler at '{scheduler}' ({err}); start one with "
                                 "'dask scheduler' and workers with 'dask worker ADDRESS --nthreads 1' "
                                 "(see docs/sweep.md)") from None
        yield client, variables


def _dask_batches(client, task: Callable, batches: list[list[Run]], out: Path, device: str,
                  retries: int) -> Iterator[list[dict]]:
    """Submit one task per batch and yield each batch's rows as it completes (failed ones included)."""
    from dask.distributed import as_completed

    from .simulation import Interrupted

    futures = {client.submit(task, batch, str(out), device, retries=retries,
                             key=f"warpmedyan-sweep-{batch[0].run_id}-{uuid.uuid4().hex[:8]}"): batch
               for batch in batches}
    for future in as_completed(futures):
        batch = futures[future]
        try:
            yield future.result()
        except Interrupted:  # a signal to this process (warpmedyan/mps.py), not a failed batch
            raise
        except Exception as err:  # BatchFailed, KilledWorker, or anything else the task raised
            yield _failed_rows(batch, err)
        finally:
            future.release()


# --------------------------------------------------------------------------------------------------
# The results table.

def _write_results(out: Path, rows: list[dict], parameters: list[str]) -> None:
    """Write ``rows`` to ``out/results.csv`` and ``out/results.json`` (each replaced atomically).

    Columns: run_id, point, replica, the parameters, seed, status, action, wall_s, sim_time_s,
    trajectory, error, then the metrics in the order they first appear. In CSV a missing value is
    empty and a list is its JSON text; in JSON a non-finite number is null, inside lists too (the
    files are strict JSON: no NaN or Infinity).
    """
    columns = [*FIXED_COLUMNS, *parameters, *RUN_COLUMNS]
    for row in rows:
        columns += [key for key in row if key not in columns]
    clean = [{key: _json_value(row.get(key)) for key in columns} for row in rows]
    _replace(out / "results.json", json.dumps(clean, indent=1, allow_nan=False) + "\n")
    tmp = out / "results.csv.tmp"
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        for row in clean:
            writer.writerow({key: _csv_value(value) for key, value in row.items()})
    os.replace(tmp, out / "results.csv")


def _json_value(value: Any) -> Any:
    """``value`` as plain JSON data: a non-finite number becomes None, at any depth of lists and tables."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.ndarray):
        return _json_value(value.tolist())
    if isinstance(value, (list, tuple)):
        return [_json_value(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _json_value(v) for k, v in value.items()}
    return value


def _csv_value(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, (list, dict)):
        return json.dumps(value, allow_nan=False)
    return value


def _replace(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
