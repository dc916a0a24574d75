"""Batched replicas: N independent runs of one scene that minimize together, in one set of launches.

Each replica is a full :class:`~warpmedyan.simulation.Simulation` with its own seed, state, chemistry
and trajectory, so a replica of a batch is the run that ``warpmedyan run --seed SEED_r`` makes alone
(tests/test_batch.py checks this). Per window:

1. chemistry, replica by replica (each its own NRM or tau-leaping launches);
2. the mechanical state of every replica is gathered into one state: rows of replica r follow those of
   replicas < r, with its bead, cylinder and filament indices offset, and ``replica[bead] = r``;
3. one minimization of that state, in which every reduction, line search, L-BFGS history and
   convergence test is per replica (warpmedyan/minimizer.py), so the launches cover all replicas;
4. the relaxed positions go back to each replica, and the loads on their beads are evaluated for all
   replicas at once; from its slice of them each replica updates its force-dependent rates.

That is how a GPU runs a batch, where a launch costs about the same whatever its rows. On the CPU a
kernel costs per row, and one minimization of all replicas iterates over all of them until the
slowest has converged; so there, by default, each replica steps its own window (``Simulation.step``),
one after another: the same results, sooner (docs/batch.md, "On the CPU").

Replica seeds come from the base seed with numpy's SeedSequence: replica r's seed is
``SeedSequence(seed, spawn_key=(r,))`` as 31 bits (:func:`replica_seed`), recorded in its trajectory.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import warp as wp

from .copies import CopyTable
from .host_launch import HostLaunch, host_threads, run_host_launches
from .mechanics import ENTITIES, ForceField
from .minimizer import MinimizeResult, minimize
from .near_sites import BatchListing
from .scene import Scene
from .simulation import RunResult, Simulation, run_windows
from .state import EntityArrays, State

__all__ = ["Batch", "check_resumable", "replica_seed", "replica_paths"]

_MECHANICS_COLUMNS = {
    "beads": ("x", "free"),
    "cylinders": ("bead0", "bead1", "monomers", "filament", "position", "next", "prev"),
    "filaments": ("pointed", "barbed", "alive"),  # the chains of the filament preconditioner
    "linkers": ("end_cyl", "end_frac", "stiffness", "rest_length"),
    "motors": ("end_cyl", "end_frac", "stiffness", "rest_length"),
    "loads": ("bead", "force", "reference"),
}
"""The columns the force field reads, the only ones a batch gathers."""

_INDEX_COLUMNS = {("cylinders", "bead0"): "beads", ("cylinders", "bead1"): "beads", ("loads", "bead"): "beads",
                  ("cylinders", "filament"): "filaments", ("cylinders", "next"): "cylinders",
                  ("cylinders", "prev"): "cylinders", ("filaments", "pointed"): "cylinders",
                  ("filaments", "barbed"): "cylinders",
                  ("linkers", "end_cyl"): "cylinders", ("motors", "end_cyl"): "cylinders"}
"""Columns that hold row indices, and the entity whose rows they index."""


def replica_seed(seed: int, replica: int, indices: tuple[int, ...] = ()) -> int:
    """The seed of replica ``replica`` (at the sweep grid point whose values have ``indices`` in their
    lists): ``SeedSequence(seed, spawn_key=(*indices, replica))`` as a 31-bit integer (the chemistry
    engines use 31 bits of a seed). It depends on nothing else, so adding replicas (or sweep values)
    keeps every existing seed."""
    return int(np.random.SeedSequence(seed, spawn_key=(*indices, replica)).generate_state(1)[0] >> 1)


def replica_paths(out: str | Path, replicas: int) -> list[Path]:
    """Trajectory paths of a batch written to ``out``: STEM_r00.vtkhdf, STEM_r01.vtkhdf, ..."""
    out = Path(out)
    stem = out.with_suffix("") if out.suffix == ".vtkhdf" else out
    width = max(2, len(str(replicas - 1)))
    return [stem.with_name(f"{stem.name}_r{r:0{width}d}.vtkhdf") for r in range(replicas)]


class Batch:
    """``replicas`` runs of ``scene`` on one device, seeds from :func:`replica_seed` of ``seed``
    (drawn if None), or the simulations given in ``sims`` (e.g. resumed; same scene, device and
    precision, at the same time). ``first``: the base seed's index of the first replica, for a batch
    that is one part of a larger ensemble (``run --processes``): its replicas are first, first + 1, …

    ``together``: whether the replicas minimize together, in one set of launches, or each steps alone
    (module docstring); None: together on a GPU, alone on the CPU.

    ``timings`` accumulates the wall seconds of each phase of :meth:`step` (chemistry, gather,
    minimization, rates); the first three end with a host read, so they include their device work.
    Replicas that step alone add their own timers (their minimization includes their rates).
    """

    def __init__(self, scene: Scene | None = None, replicas: int = 1, device: str = "auto", precision: str = "float64",
                 seed: int | None = None, engine: str | None = None, tau_epsilon: float | None = None,
                 sims: list[Simulation] | None = None, nrm_host: bool | None = None, together: bool | None = None,
                 first: int = 0):
        if sims is None:
            if replicas < 1:
                raise ValueError(f"replicas must be at least 1 (got {replicas})")
            if seed is None:
                seed = int(np.random.SeedSequence().generate_state(1)[0] >> 1)
            self.seed = int(seed)
            sims = [Simulation(scene, device=device, precision=precision, seed=replica_seed(self.seed, r),
                               engine=engine, tau_epsilon=tau_epsilon, nrm_host=nrm_host)
                    for r in range(first, first + replicas)]
        else:
            self.seed = None  # the simulations' own seeds are in their trajectories
        if len({id(s) for s in sims}) != len(sims):
            raise ValueError("a simulation appears twice in the batch")
        self.sims = sims
        lead = sims[0]
        if any(s.device != lead.device or s.precision != lead.precision or s.scene.source != lead.scene.source
               or s.windows_done != lead.windows_done for s in sims):
            raise ValueError("the simulations of a batch need one scene, device and precision, at one time")
        if lead.chemistry is None:
            raise ValueError("the scene has no [chemistry] table, so there is nothing to run")
        self.scene, self.device = lead.scene, lead.device
        self.together = not wp.get_device(self.device).is_cpu if together is None else bool(together)
        self.timings = {"chemistry": 0.0, "gather": 0.0, "minimization": 0.0, "rates": 0.0}
        self._streams: list[wp.Stream] = []
        self._pool: ThreadPoolExecutor | None = None
        self._host_threads = host_threads()  # checked here, before any output (WARPMEDYAN_HOST_THREADS)
        self._listing = BatchListing(self.device)
        self._detached: wp.array | None = None  # their detached springs, read at once (:meth:`_refresh_attachments`)
        self._words: dict[str, wp.array] = {}  # the replicas' words read at once, by use (:meth:`_read_words`)
        self.branched: tuple[str, float] | None = None  # (source trajectory, checkpoint time s) of branch()
        self.first = first  # the index of sims[0] among the base seed's replicas

    @property
    def replicas(self) -> int:
        return len(self.sims)

    def set_scene(self, scene: Scene) -> None:
        """Minimize every replica under ``scene``'s mechanics, boundary and minimizer settings from now on (a
        variant of the batch's scene, e.g. a benchmark's other preconditioner shift): the batch's (which
        serve its replicas together) and each replica's and its force field's (which serve it alone;
        ``ForceField.set_scene``)."""
        self.scene = scene
        if "forcefield" in self.__dict__:  # built already
            self.forcefield.set_scene(scene)
        for sim in self.sims:
            sim.scene = scene
            sim.forcefield.set_scene(scene)

    # the gathered state of a minimization of all replicas, its force field and copy table: made when
    # first used, since replicas that step alone never use them
    @functools.cached_property
    def state(self) -> State:
        return _empty_state(self.sims[0].state)

    @functools.cached_property
    def forcefield(self) -> ForceField:
        return ForceField(self.scene, self.state, replicas=self.replicas)

    @functools.cached_property
    def _copies(self) -> CopyTable:
        return CopyTable(self.device)

    # ----------------------------------------------------------------------------------------------
    def step(self) -> list[MinimizeResult | None]:
        """One window of every replica; their minimization results (None for a replica without beads)."""
        if not self.together:
            return self._step_alone()
        start = time.perf_counter()
        self.chemistry()
        self.timings["chemistry"] += time.perf_counter() - start
        return self.mechanics()

    def _step_alone(self) -> list[MinimizeResult | None]:
        """Each replica's own window (``Simulation.step``), one after another."""
        before = [dict(sim.timings) for sim in self.sims]
        results = [sim.step() for sim in self.sims]
        for key in ("chemistry", "minimization"):
            self.timings[key] += sum(sim.timings[key] - b[key] for sim, b in zip(self.sims, before))
        return results

    def mechanics(self) -> list[MinimizeResult | None]:
        """The second part of a window: gather, one minimization of every replica, scatter, and each
        replica's force-dependent rates; the minimization results (None for a replica without beads)."""
        t1 = time.perf_counter()
        offsets = self._gather()
        t2 = time.perf_counter()
        results = minimize(self.forcefield, self.scene.minimizer,
                           terms=[sim.forcefield.terms for sim in self.sims])
        for sim, (start, count) in zip(self.sims, offsets["beads"]):
            self._copies.copy(sim.state.beads.x, self.state.beads.x, count, src_row=start)
        self._copies.launch()
        t3 = time.perf_counter()
        load = self.forcefield.load_forces()  # every replica's, in one evaluation with the batch's fresh pair list
        out: list[MinimizeResult | None] = []
        for sim, result, (start, count) in zip(self.sims, results, offsets["beads"]):
            if count == 0:
                out.append(None)
                continue
            out.append(sim.count_minimization(result))
            sim.update_rates(load[start:start + count])
        t4 = time.perf_counter()
        for key, seconds in zip(("gather", "minimization", "rates"), (t2 - t1, t3 - t2, t4 - t3)):
            self.timings[key] += seconds
        return out

    def chemistry(self, overlap: bool = True) -> None:
        """The first part of a window: one chemistry window of every replica. The engines' advances,
        the long part, are launched for all replicas before any is read back, and so are the
        continuations of those that stalled for lack of rows; on a GPU each replica launches on a
        stream of its own, so that the replicas' one-thread NRM kernels run side by side. Event loops
        that run on the host CPU (the default on a GPU, and every loop on the CPU device) are staged
        for all replicas and then run on a pool of threads, one replica per core at a time
        (warpmedyan/host_launch.py). ``overlap=False`` advances them one after another instead (for
        comparison)."""
        ends = [sim.next_window_end() for sim in self.sims]
        self._begin_chemistry(ends)
        stops = [sim.engine_stops(t_end) if t_end > sim.time else [] for sim, t_end in zip(self.sims, ends)]
        for k in range(max(map(len, stops), default=0)):  # one round per stop of a diffusion split, else one
            targets = {r: at[k] for r, at in enumerate(stops) if k < len(at)}
            self._advance_engines(targets, overlap)
            for r, t in targets.items():
                self.sims[r].transport_at(t)
        self._finish_bindings(self._refresh_attachments())
        for sim, t_end in zip(self.sims, ends):
            sim.close_chemistry(t_end)

    def _refresh_attachments(self) -> list[np.ndarray | None]:
        """Every replica's attachment refresh (``BindingChemistry.refresh_attachments``), its detached
        springs counted into one array for all, zeroed once and read once (instead of a fill and a read, and
        a wait for the device, per replica); None for a replica without binding."""
        if self._detached is None:
            self._detached = wp.zeros(2 * self.replicas, dtype=wp.int32, device=self.device)
        self._detached.zero_()
        for r, sim in enumerate(self.sims):
            if sim.binding is not None:
                sim.binding.refresh_attachments(sim.filament_chemistry.pool, self._detached, 2 * r)
        counts = self._detached.numpy().reshape(self.replicas, 2)
        return [counts[r].copy() if sim.binding is not None else None for r, sim in enumerate(self.sims)]

    def _finish_bindings(self, detached: list[np.ndarray | None]) -> None:
        """Every replica's ``BindingChemistry.finish_window`` with its ``detached`` counts, the unbound rows of
        all replicas dropped together: the prefix sums of their ``alive`` columns, one read of every kept
        count (one copy launch), one launch gathering every replica's kept rows and one copying them back
        and setting their device counters (instead of a read, two launches and a write per replica and
        group)."""
        drops, closing = [], []  # (binding, name, group, index) of each group with rows; (binding, dropped)
        for sim, lost in zip(self.sims, detached):
            if sim.binding is None:
                continue
            dropping = sim.binding.dropping(lost)
            drops += [(sim.binding, name, group, sim.binding.keep_index(name, group))
                      for name, group in dropping if group.count]
            closing.append((sim.binding, bool(dropping)))
        if drops:
            kept = self._read_words("kept", [(index, group.count, 1) for _, _, group, index in drops])[0].tolist()
            for binding, name, group, index in drops:
                binding.gather_kept(name, group, index, self._copies)
            self._copies.launch()
            for (binding, name, group, _), n in zip(drops, kept):
                binding.copy_back_kept(name, group, n, self._copies)
        for binding, dropped in closing:
            binding.close_window(dropped, self._copies)
        self._copies.launch()

    def _begin_chemistry(self, ends: list[float]) -> None:
        """Every replica's :meth:`Simulation.begin_chemistry` to ``ends``, with the near sites of the
        replicas that have at least two listed in one listing (warpmedyan/near_sites.py), which gives each
        the lists it would list alone."""
        totals = [sim.count_sites(t_end) for sim, t_end in zip(self.sims, ends)]
        for sim, n_sites in zip(self.sims, self._read_counts(totals)):
            if sim.binding is not None:
                sim.binding.fill_sites(sim.filament_chemistry.pool, n_sites)
        listed = [sim for sim in self.sims if sim.binding is not None and sim.binding.n_sites >= 2]
        together = len(listed) >= 2
        for sim in self.sims:  # the others list their own (none, with fewer than two sites)
            if sim.binding is not None and not (together and sim.binding.n_sites >= 2):
                sim.binding.list_near(sim.filament_chemistry.pool)
        if together:
            self._listing.list([sim.binding for sim in listed], listed[0].filament_chemistry.pool)
        for sim, t_end in zip(self.sims, ends):
            sim.begin_engine(t_end)

    def _read_counts(self, totals: list[wp.array | None]) -> list[int]:
        """The replicas' one-element counts on the device (None: 0) read to the host at once: copied into one
        array in one launch, one read (instead of a read, and a wait for the device, per replica)."""
        values = iter(self._read_words("site counts", [(total, 0, 1) for total in totals if total is not None])[0])
        return [int(next(values)) if total is not None else 0 for total in totals]

    def _advance_engines(self, ends: dict[int, float], overlap: bool) -> None:
        """Advance the engine of each replica r in ``ends`` to ends[r] (s), overlapped as :meth:`chemistry`
        describes."""
        running = list(ends)
        if not overlap:
            for r in running:
                self.sims[r].engine.advance_to(ends[r])
            running = []
        deferred: list[HostLaunch] = []
        for r in running:
            self._on_stream(r, lambda t, r=r: self.sims[r].engine.launch_advance(t, deferred), ends[r])
        run_host_launches(deferred, self._threads(len(deferred)))
        while running:
            counters = self._read_engine_counters(running)
            stalled = [r for r in running if self.sims[r].engine.stalled(counters[r])]
            for r in set(running) - set(stalled):
                self.sims[r].engine.arrive(ends[r])
            deferred = []
            for r in stalled:
                self._on_stream(r, lambda t, r=r: self.sims[r].engine.relaunch(t, deferred), ends[r])
            run_host_launches(deferred, self._threads(len(deferred)))
            running = stalled

    def _read_engine_counters(self, running: list[int]) -> dict[int, list[np.ndarray]]:
        """The live-row counters that each running replica's engine reads after a launch
        (``engine.counter_arrays``), copied into one array after every replica's stream (one launch) and
        read with one read, instead of a read, and a wait for the device, per array; per replica the host
        copies in the engine's order."""
        arrays = {r: self.sims[r].engine.counter_arrays() for r in running}
        flat = [a for group in arrays.values() for a in group]
        values, firsts = self._read_words("engine counters", [(a, 0, a.size) for a in flat], after=running)
        runs = iter(values[first:first + a.size] for a, first in zip(flat, firsts))
        return {r: [next(runs) for _ in group] for r, group in arrays.items()}

    def _read_words(self, use: str, runs: list[tuple[wp.array, int, int]],
                    after: Iterable[int] = ()) -> tuple[np.ndarray, list[int]]:
        """The int32 words of ``runs`` ((array, first word, words) each, on the batch's device) copied one
        after another into the batch's kept array for ``use`` (one launch; on a GPU after the streams of the
        replicas in ``after``) and read to the host at once, instead of a read, and a wait for the device,
        per run: (the words on the host, each run's first word there; no read where the runs hold no words)."""
        total = sum(words for _, _, words in runs)
        if total == 0:
            return np.zeros(0, dtype=np.int32), [0] * len(runs)
        kept = self._words.get(use)
        if kept is None or kept.size < total:
            kept = self._words[use] = wp.zeros(max(total, 2 * self.replicas), dtype=wp.int32, device=self.device)
        device = wp.get_device(self.device)
        if device.is_cuda:  # every named replica's launches, on its own stream, before the copies
            for r in after:
                device.stream.wait_stream(self._stream(r))
        firsts, first = [], 0
        for array, src_word, words in runs:
            self._copies.copy_words(kept, array, words, dst_word=first, src_word=src_word)
            firsts.append(first)
            first += words
        self._copies.launch()
        return kept.numpy()[:total], firsts

    def _threads(self, launches: int) -> ThreadPoolExecutor | None:
        """The pool that runs staged host launches (None where one core, or one launch, is all)."""
        if launches < 2 or self._host_threads < 2:
            return None
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=min(self._host_threads, self.replicas),
                                            thread_name_prefix="warpmedyan-host")
        return self._pool

    def _on_stream(self, r: int, launch: Callable[[float], None], t_end: float) -> None:
        """``launch(t_end)`` for replica r, on its own stream on a GPU (after the work queued so far)."""
        device = wp.get_device(self.device)
        if device.is_cpu:
            launch(t_end)
            return
        stream = self._stream(r)
        stream.wait_stream(device.stream)
        with wp.ScopedStream(stream):
            launch(t_end)

    def _stream(self, r: int) -> wp.Stream:
        while len(self._streams) <= r:
            self._streams.append(wp.Stream(self.device))
        return self._streams[r]

    def _gather(self) -> dict[str, list[tuple[int, int]]]:
        """Copy every replica's mechanical rows into the batch state on the device, in one launch (index
        columns offset, ``replica`` set; no host read); returns, per entity, each replica's (first row, rows)."""
        offsets: dict[str, list[tuple[int, int]]] = {name: [] for name in _MECHANICS_COLUMNS}
        for name in _MECHANICS_COLUMNS:
            start = 0
            for sim in self.sims:
                count = getattr(sim.state, name).count
                offsets[name].append((start, count))
                start += count
            group = getattr(self.state, name)
            group.count = 0  # nothing to keep: reserve() then only reallocates
            group.reserve(start)
            group.count = start
        for r, sim in enumerate(self.sims):  # one launch for every column of every replica
            for name, columns in _MECHANICS_COLUMNS.items():
                src, dst = getattr(sim.state, name), getattr(self.state, name)
                first, count = offsets[name][r]
                for column in columns:
                    shift = _INDEX_COLUMNS.get((name, column))
                    self._copies.copy(dst.arrays[column], src.arrays[column], count, dst_row=first,
                                      shift=offsets[shift][r][0] if shift is not None else 0)
        self._copies.launch()
        self.forcefield.set_replicas({name: [row for row, _ in offsets[name]] for name in ENTITIES})
        self.forcefield.refresh_terms()
        return offsets

    # ----------------------------------------------------------------------------------------------
    def run(self, until: float | None = None, out: str | Path | None = None, writers: list | None = None,
            progress: Callable[[Simulation], None] | None = None, stop: dict | None = None) -> RunResult:
        """Step every replica to ``until`` s (default: the scene's run.time), replica r writing to
        ``replica_paths(out)[r]`` (or to ``writers[r]``, e.g. after a resume). Snapshots, checkpoints,
        signals (and ``stop``) and wall time as :meth:`Simulation.run`; each trajectory records the batch's
        wall time."""
        if writers is None:
            writers = [None] * self.replicas
            if out is not None:
                writers = self.create_writers(replica_paths(out, self.replicas))
        return run_windows(self.sims, writers, self.step, until, progress, stop)

    def create_writers(self, paths: list[str | Path]) -> list:
        """New trajectories for the replicas. A batch spawned from a base seed records it and each
        replica's index (``/warpmedyan@batch_seed``, ``@replica``), a branched one its source as well
        (:meth:`branch`). If one cannot be created, none is left behind."""
        from .trajectory import TrajectoryWriter

        writers = []
        try:
            for r, (path, sim) in enumerate(zip(paths, self.sims), start=self.first):
                writer = TrajectoryWriter.create(path, sim)
                writers.append(writer)
                if self.seed is not None:
                    writer.data.attrs.update({"batch_seed": str(self.seed), "replica": r})
                if self.branched is not None:
                    writer.data.attrs.update({"branched_from": self.branched[0], "branched_at": self.branched[1]})
        except Exception:
            for writer, path in zip(writers, paths):
                writer.close()
                Path(path).unlink(missing_ok=True)
            raise
        return writers

    @classmethod
    def branch(cls, path: str | Path, replicas: int, seed: int | None = None, device: str | None = None,
               nrm_host: bool | None = None, together: bool | None = None, first: int = 0) -> Batch:
        """``replicas`` new runs from the last checkpoint of trajectory ``path``, which is only read:
        replica r has the seed :func:`replica_seed` (``seed``, r) (``seed`` drawn if None) and starts
        from the checkpointed state and time (Simulation.from_trajectory), so the replicas share that
        state and part from their first window on. For an ensemble after a shared growth phase. Their
        trajectories (:meth:`create_writers`) record the base seed, each replica's index and the source
        (``/warpmedyan@branched_from``, ``@branched_at`` in s). ``together`` and ``first`` as for the
        constructor."""
        if replicas < 1:
            raise ValueError(f"replicas must be at least 1 (got {replicas})")
        _, at = check_resumable([path])
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1)[0] >> 1)
        sims = [Simulation.from_trajectory(path, device=device, nrm_host=nrm_host, seed=replica_seed(seed, r))
                for r in range(first, first + replicas)]
        batch = cls(sims=sims, together=together, first=first)
        batch.seed = int(seed)
        batch.branched = (str(Path(path).resolve()), at)
        return batch

    @classmethod
    def resume(cls, paths: list[str | Path], device: str | None = None,
               nrm_host: bool | None = None) -> tuple[Batch, list]:
        """A batch continued from the checkpoints of the trajectories ``paths`` (each as
        :meth:`Simulation.resume`), and their writers. The files are checked read-only first (distinct,
        one scene, precision and checkpoint time), so a refused batch leaves them as they were."""
        check_resumable(paths)
        sims, writers = [], []
        try:
            for path in paths:
                sim, writer = Simulation.resume(path, device=device, nrm_host=nrm_host)
                sims.append(sim)
                writers.append(writer)
            return cls(sims=sims), writers
        except Exception:
            for writer in writers:
                writer.close()
            raise


def check_resumable(paths: list[str | Path]) -> tuple[str, float]:
    """Raise ValueError unless ``paths`` are distinct trajectories with checkpoints of one scene and
    precision at one time (read-only); returns (that scene's text, that time in s)."""
    import h5py

    resolved = [Path(p).resolve() for p in paths]
    if len(set(resolved)) != len(resolved):
        raise ValueError("a trajectory is named twice")
    seen = set()
    for path in paths:
        with h5py.File(path, "r") as f:
            meta = f["warpmedyan"]
            group = _checkpoint_group(meta)
            if group is None:
                raise ValueError(f"'{path}' has no checkpoint to resume from")
            seen.add((str(meta.attrs["scene"]), str(meta.attrs["precision"]), float(group.attrs["time"])))
    if len(seen) > 1:
        raise ValueError("the trajectories of a batch need one scene and precision, checkpointed at one time; "
                         f"these have {len(seen)} different combinations")
    scene, _, at = next(iter(seen))
    return scene, at


def _checkpoint_group(meta):
    """The checkpoint of a trajectory's ``/warpmedyan`` group, or the new one of a run killed while
    swapping them (TrajectoryWriter.open completes the swap); None if it has neither."""
    return meta.get("checkpoint") or meta.get("checkpoint_new")


def _empty_state(like: State) -> State:
    """A state with the mechanics columns of ``like``'s entities and no rows."""
    groups = {name: EntityArrays({c: getattr(like, name).specs[c] for c in cols}, 8, like.device)
              for name, cols in _MECHANICS_COLUMNS.items()}
    return State(like.device, like.precision, **groups)
