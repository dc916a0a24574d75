"""The user-facing simulation object: a scene on a device, in a precision, from a seed."""

from __future__ import annotations

import contextlib
import gc
import math
import secrets
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp

from .binding import BindingChemistry
from .chemistry import CompartmentGrid, NRMEngine
from .device import nrm_loop_on_host, precision_types, resolve_device
from .diffusion_split import DiffusionPropagator
from .filament_chemistry import FilamentChemistry
from .mechanics import ForceField
from .minimizer import MinimizeResult
from .network import build_network, copies, diffusion_constants, initial_counts, total_copies
from .scene import Scene
from .scene_chemistry import diffusion_layout, per_compartment_applies
from .state import build_state
from .tau_leaping import TauLeapEngine

__all__ = ["Simulation", "Interrupted", "RunResult", "frozen_heap", "run_windows"]


class Interrupted(RuntimeError):
    """A run stopped by SIGINT or SIGTERM after writing a snapshot and a checkpoint."""

    def __init__(self, signum: int):
        super().__init__(f"stopped by signal {signal.Signals(signum).name}; resume with --resume")
        self.signum = signum


@dataclass
class RunResult:
    """What a run did: windows stepped, snapshots written, minimizations that did not converge (in this run;
    the trajectory's own count, ``Simulation.unconverged_minimizations``, goes on from its checkpoint's)."""

    windows: int
    snapshots: int
    unconverged_minimizations: int


class Simulation:
    """A network built from ``scene`` on ``device`` ("cpu", "cuda", "cuda:N", "auto").

    precision: "float64" (default) or "float32" for positions, forces and constants (energies are
    always accumulated in float64). seed: an integer; None draws one, recorded in ``self.seed``.
    engine ("nrm" or "tau"), tau_epsilon, tau_exact_below and diffusion_channels ("direction" or
    "compartment") override the scene's chemistry settings (a resume restores the values recorded in the
    trajectory, whatever the device); a scene that gives no diffusion_channels gets the engine's
    (scene_chemistry.diffusion_layout), recorded in ``self.diffusion_channels``. nrm_host: whether
    the NRM's event loop runs on the host CPU (warpmedyan/chemistry.py, NRMEngine); None: on the host
    when the device is a GPU (and Warp has its CPU compiler), where it is several times faster
    (docs/performance.md).
    """

    def __init__(self, scene: Scene, device: str = "auto", precision: str = "float64", seed: int | None = None,
                 engine: str | None = None, tau_epsilon: float | None = None, nrm_host: bool | None = None,
                 tau_exact_below: float | None = None, diffusion_channels: str | None = None):
        precision_types(precision)  # validates
        self.scene = scene
        self.device = resolve_device(device)
        self.precision = precision
        self.seed = int(seed) if seed is not None else secrets.randbits(63)
        self.rng = np.random.default_rng(self.seed)
        self.state = build_state(scene, self.device, precision, self.rng)
        self.forcefield = ForceField(scene, self.state)
        self.unconverged_minimizations = 0
        self.time = 0.0
        self.windows_done = 0
        self.timings = {"chemistry": 0.0, "minimization": 0.0}  # wall seconds spent in step()
        self.chemistry = scene.chemistry
        if self.chemistry is not None:
            self.grid = CompartmentGrid(scene.boundary, scene.compartment_size)
            self.filament_chemistry = FilamentChemistry(self.state, self.grid, scene.boundary)
            self.engine_name = engine or self.chemistry.engine
            if self.engine_name not in ("nrm", "tau"):
                raise ValueError(f"engine must be 'nrm' or 'tau' (got {self.engine_name!r})")
            self.diffusion_channels = diffusion_channels or diffusion_layout(self.chemistry, self.engine_name)
            step = self.chemistry.diffusion_step
            if self.diffusion_channels == "compartment" and not per_compartment_applies(self.engine_name, step):
                raise ValueError(f"diffusion channels per compartment are the exact NRM's, without a diffusion split "
                                 f"(engine {self.engine_name!r}, diffusion_step {step} s): set the scene's "
                                 "'chemistry.diffusion_channels' to \"direction\" or leave it out")
            self.network = build_network(scene, self.grid, self.filament_chemistry.can_nucleate,
                                         self.diffusion_channels)
            counts = initial_counts(scene, self.grid, self.network, self.rng)
            self.binding = None
            if self.chemistry.linkers or self.chemistry.motors:
                slot0 = {name: self.network.slot(name, 0) for name in ("alpha_actinin", "myosin")
                         if name in self.network.species}
                self.binding = BindingChemistry(scene, self.state, self.grid, slot0)
            self._prepare_chemistry()
            if self.engine_name == "tau":
                epsilon = tau_epsilon if tau_epsilon is not None else self.chemistry.tau_epsilon
                exact_below = tau_exact_below if tau_exact_below is not None else self.chemistry.tau_exact_below
                self.engine = TauLeapEngine(self.network, counts, self.device, self.seed,
                                            filaments=self.filament_chemistry, binding=self.binding, epsilon=epsilon,
                                            exact_below=exact_below)
            else:
                host = nrm_loop_on_host(nrm_host, wp.get_device(self.device).is_cuda, wp.is_cpu_available())
                self.engine = NRMEngine(self.network, counts, self.device, self.seed,
                                        filaments=self.filament_chemistry, binding=self.binding, host=host)
            self.transport = None  # the transport of a diffusion split, if the scene splits it
            if self.chemistry.diffusion_step > 0:
                self.transport = DiffusionPropagator(self.network, self.grid, diffusion_constants(scene),
                                                     self.chemistry.diffusion_step, self.seed)
            self._pending_events = list(self.chemistry.events)

    # ----------------------------------------------------------------------------------------------
    def advance_chemistry(self, dt: float) -> None:
        """Chemistry only, for dt seconds: ends are assigned to compartments, timed events due inside
        the window are applied at their time (the window is split there), and removed rows compacted."""
        if self.chemistry is None:
            raise ValueError("the scene has no [chemistry] table")
        self._advance_chemistry_to(self.time + dt)

    def _advance_chemistry_to(self, t_end: float) -> None:
        self.begin_chemistry(t_end)
        if t_end > self.time:
            self._engine_to(t_end)
        self.end_chemistry(t_end)

    def engine_stops(self, t: float) -> list[float]:
        """Where the engine's advance from its clock to t (s) stops: at t, and before it at every grid time
        of a diffusion split, where :meth:`transport_at` moves the free molecules."""
        return self.transport.stops(self.engine.clock, t) if self.transport is not None else [t]

    def transport_at(self, t: float) -> None:
        """A diffusion split's transport (warpmedyan/diffusion_split.py) if t (s) is one of its grid times."""
        k = self.transport.index(t) if self.transport is not None else None
        if k is not None:
            self.engine.set_copy_numbers(self.transport.apply(self.engine.copy_numbers()[0], k))

    def _engine_to(self, t: float) -> None:
        for stop in self.engine_stops(t):
            self.engine.advance_to(stop)
            self.transport_at(stop)

    def begin_chemistry(self, t_end: float) -> None:
        """The start of a chemistry advance to ``t_end``: compartments and weights, then every timed event
        due by ``t_end`` at its time. What remains is the engine's advance from ``self.time`` to
        ``t_end`` (which a batch overlaps between replicas), then :meth:`end_chemistry`."""
        self._check_forward(t_end)
        self._prepare_chemistry()
        self._start_engine(t_end)

    def count_sites(self, t_end: float) -> wp.array | None:
        """A batch's first part of :meth:`begin_chemistry`: ends to compartments, and the binding sites
        counted; their number on the device (a one-element array; None without binding), which the batch
        reads for all its replicas at once before each lists its sites (``BindingChemistry.fill_sites``) and
        it lists their near sites together (warpmedyan/near_sites.py)."""
        self._check_forward(t_end)
        self.filament_chemistry.prepare()
        return self.binding.count_sites(self.filament_chemistry.pool) if self.binding is not None else None

    def begin_engine(self, t_end: float) -> None:
        """A batch's last part of :meth:`begin_chemistry`, after the near sites: the bound molecules to
        compartments, weights, then every timed event due by ``t_end`` at its time."""
        if self.binding is not None:
            self.binding.prepare_rows(self.filament_chemistry.pool)
        self._start_engine(t_end)

    def _check_forward(self, t_end: float) -> None:
        if t_end < self.time:
            raise ValueError(f"cannot advance the chemistry backwards, from t = {self.time} s to {t_end} s")

    def _start_engine(self, t_end: float) -> None:
        """The engine's refresh, then every timed event due by ``t_end`` at its time."""
        self.engine.refresh()
        while self._pending_events and self._pending_events[0].time <= t_end:
            event = self._pending_events.pop(0)
            if event.time > self.time:
                self._engine_to(event.time)
                self.time = event.time
            self._apply_event(event)

    def end_chemistry(self, t_end: float) -> None:
        """After the engine reached ``t_end``: unbound molecules and removed rows compacted."""
        if self.binding is not None:
            self.binding.finish_window(self.filament_chemistry.pool)
        self.close_chemistry(t_end)

    def close_chemistry(self, t_end: float) -> None:
        """The end of :meth:`end_chemistry` after the binding's window end (which a batch does for all its
        replicas at once): the clock at ``t_end``, removed filament rows compacted, the terms refreshed."""
        self.time = t_end
        self.filament_chemistry.compact()
        self.forcefield.refresh_terms()

    def _prepare_chemistry(self) -> None:
        """Ends and bound molecules to compartments, sites and pairs, weights: the start of a window."""
        self.filament_chemistry.prepare()
        if self.binding is not None:
            self.binding.prepare(self.filament_chemistry.pool)

    def _apply_event(self, event) -> None:
        """Add (or remove, never below zero) event.amount µM of a species, spread by inside volume."""
        counts = self.engine.copy_numbers()[0].astype(np.int64)
        i = self.network.species.index(event.species)
        block = slice(i * self.grid.count, (i + 1) * self.grid.count)
        if event.amount >= 0:
            counts[block] += copies(event.amount, self.grid, self.rng)
        else:  # remove copies chosen uniformly among those present
            present = counts[block]
            n = min(total_copies(-event.amount, self.grid), int(present.sum()))
            counts[block] = present - self.rng.multivariate_hypergeometric(present, n)
        self.engine.set_copy_numbers(counts)

    def step(self) -> MinimizeResult | None:
        """One protocol window: chemistry up to the next multiple of the scene's window (so the clock
        stays on the grid windows × window), then minimization, then the force-dependent rates from
        the relaxed forces. Returns the minimization result (None without beads). ``timings`` accumulates
        the wall time of the chemistry and of the minimization with the rate update (each phase ends
        with a host read, so the times include the device work)."""
        self.step_chemistry()
        if self.state.beads.count == 0:
            return None
        start = time.perf_counter()
        result = self.minimize()
        self.update_rates()
        self.timings["minimization"] += time.perf_counter() - start
        return result

    def step_chemistry(self) -> None:
        """The chemistry of one window (the first part of :meth:`step`), timed into ``timings``."""
        start = time.perf_counter()
        self._advance_chemistry_to(self.next_window_end())
        self.timings["chemistry"] += time.perf_counter() - start

    def next_window_end(self) -> float:
        """Count one more window and return the time it ends: the next point of the grid windows ×
        window (after advance_chemistry() moved the clock off it, the window is shorter)."""
        if self.chemistry is None:
            raise ValueError("the scene has no [chemistry] table; use minimize() for mechanics alone")
        self.windows_done = max(self.windows_done, int(math.floor(self.time / self.chemistry.window + 1e-9))) + 1
        return self.windows_done * self.chemistry.window

    def update_rates(self, load: wp.array | None = None) -> None:
        """The force-dependent rates (ratchet factors, unbinding, walking) from the relaxed forces: ``load``,
        the (beads,) force of every term but the filament backbone on each bead (pN; a batch evaluates it
        for all its replicas at once), or, if None, this network's own (ForceField.load_forces)."""
        if load is None:
            load = self.forcefield.load_forces()
        self.filament_chemistry.update_ratchet(load, self.chemistry.actin.ratchet_force)
        if self.binding is not None:
            self.binding.update_rates(self.filament_chemistry.pool)

    # ----------------------------------------------------------------------------------------------
    def run(self, until: float | None = None, out: str | Path | None = None, writer=None,
            progress: Callable[[Simulation], None] | None = None, stop: dict | None = None) -> RunResult:
        """Step windows until ``until`` seconds (default: the scene's ``run.time``), writing a snapshot
        and a checkpoint every ``run.snapshot_interval`` to ``out`` (or an open ``writer``, e.g. after a
        resume). The initial state is the first snapshot. SIGINT and SIGTERM finish the current window,
        write a snapshot and a checkpoint, and raise :class:`Interrupted`; so does ``stop["signum"]`` set
        by the caller's own signal handler, before or during the run (:func:`run_windows`). However the
        call ends, its wall seconds are added to the trajectory's ``/warpmedyan@wall_s``."""
        from .trajectory import TrajectoryWriter

        if self.chemistry is None:
            raise ValueError("the scene has no [chemistry] table, so there is nothing to run; use minimize()")
        if writer is None and out is not None:
            writer = TrajectoryWriter.create(out, self)
        return run_windows([self], [writer], lambda: [self.step()], until, progress, stop)

    @classmethod
    def resume(cls, path: str | Path, device: str | None = None,
               nrm_host: bool | None = None) -> tuple[Simulation, object]:
        """A simulation continued from the checkpoint of trajectory ``path`` (same scene, seed, device
        and precision as recorded unless ``device`` is given; ``nrm_host`` as for the constructor), and the
        writer to append to it."""
        from .trajectory import TrajectoryWriter

        writer = TrajectoryWriter.open(path)
        try:
            sim = cls.from_checkpoint(writer.data, writer.checkpoint_group, device=device, nrm_host=nrm_host)
            writer.finish(False)  # until this continuation reaches its own end
        except Exception:
            writer.close()
            raise
        return sim, writer

    @classmethod
    def from_trajectory(cls, path: str | Path, device: str | None = None, nrm_host: bool | None = None,
                        seed: int | None = None) -> Simulation:
        """:meth:`from_checkpoint` of the last checkpoint of trajectory ``path``, which is only read."""
        from .batch import _checkpoint_group
        from .trajectory import Trajectory

        with Trajectory(path) as source:
            return cls.from_checkpoint(source.meta, _checkpoint_group(source.meta), device=device,
                                       nrm_host=nrm_host, seed=seed)

    @classmethod
    def from_checkpoint(cls, meta, checkpoint, device: str | None = None, nrm_host: bool | None = None,
                        seed: int | None = None) -> Simulation:
        """A simulation in the state of ``checkpoint`` (an h5py group) of the trajectory whose
        ``/warpmedyan`` group is ``meta``: its scene, engine and precision, on its device unless ``device``
        is given. With ``seed`` it is a new run from that state (:meth:`Batch.branch`): every pending
        waiting time of the chemistry is drawn anew from ``seed`` (NRMEngine.redraw), the chemistry and the
        diffusion split draw from it from the next window on, and the host generator is reseeded from it;
        a branch lays its diffusion channels out as its scene does today (scene_chemistry.diffusion_layout),
        whatever the recorded run's layout. Without, the recorded run goes on exactly, in its layout."""
        from .checkpoint import restore

        scene = Scene.from_text(str(meta.attrs["scene"]))
        engine = str(meta.attrs["engine"])
        epsilon = float(meta.attrs.get("tau_epsilon", math.nan))
        exact_below = float(meta.attrs.get("tau_exact_below", math.nan))  # the device's default when recorded
        layout = str(meta.attrs.get("diffusion_channels", ""))  # "" where no chemistry
        if "diffusion_channels" not in meta.attrs and scene.chemistry is not None:  # written before it was recorded,
            layout = scene.chemistry.diffusion_channels or "direction"  # when per direction was every scene's default
        sim = cls(scene, device=device or str(meta.attrs["device"]), precision=str(meta.attrs["precision"]),
                  seed=int(meta.attrs["seed"]) if seed is None else int(seed),
                  engine=engine if engine in ("nrm", "tau") else None,
                  tau_epsilon=epsilon if math.isfinite(epsilon) else None, nrm_host=nrm_host,
                  tau_exact_below=exact_below if math.isfinite(exact_below) else None,
                  diffusion_channels=layout if layout and seed is None else None)
        relaid = sim.chemistry is not None and sim.diffusion_channels != layout
        restore(sim, checkpoint, build_network(scene, sim.grid, sim.filament_chemistry.can_nucleate, layout)
                if relaid else None)
        if seed is not None:
            sim.rng = np.random.default_rng(sim.seed)
            if sim.chemistry is not None:
                sim.engine.redraw()
        return sim

    def copy_numbers(self, species: str) -> np.ndarray:
        """(compartments,) copies of a diffusing species."""
        i = self.network.species.index(species)
        return self.engine.copy_numbers()[0][i * self.grid.count: (i + 1) * self.grid.count]

    def filament_lengths(self) -> np.ndarray:
        """Monomers per live filament."""
        fil = self.state.filaments
        alive = fil.host("alive") != 0
        return (fil.host("plus") - fil.host("minus"))[alive]

    def energy(self) -> dict[str, float]:
        """Energy per present term and "total", pN·nm, at the current positions."""
        return self.forcefield.evaluate(with_forces=False)[0]

    def forces(self) -> np.ndarray:
        """Total force on every bead, (beads, 3) pN (pinned beads included)."""
        return self.forcefield.evaluate(with_forces=True)[1]

    def bead_positions(self) -> np.ndarray:
        """Bead coordinates, (beads, 3) nm."""
        return self.state.bead_positions()

    def set_bead_positions(self, x: np.ndarray) -> None:
        """Overwrite every bead's coordinates, (beads, 3) nm (the candidate list is checked before its next use)."""
        self.state.set_bead_positions(x)
        if self.forcefield.pairs is not None:
            self.forcefield.pairs.mark_changed()

    def minimize(self, trace: bool = False) -> MinimizeResult:
        """Relax the network with the scene's minimizer settings; a non-converged result is counted in
        ``unconverged_minimizations`` and warned about."""
        return self.count_minimization(self.forcefield.minimize(self.scene.minimizer, trace=trace))

    def count_minimization(self, result: MinimizeResult) -> MinimizeResult:
        if not result.converged:
            self.unconverged_minimizations += 1
        return result


@contextlib.contextmanager
def frozen_heap():
    """Python's cyclic garbage collector ignores the objects that exist when the block starts
    (``gc.freeze``) and sees them again when it ends (``gc.unfreeze``), however it ends; where some are
    frozen already (by the caller, or by a run in another thread) the block leaves the heap as it is.

    A run's objects are nearly all made before its windows (Warp's modules and kernels, the state, the
    recorded launches: about 220,000 tracked by the collector in actomyosin_1um), and every
    collection of the oldest generation walked them all again: 0.57–0.77 ms per window of actomyosin_1um
    on one CPU thread, 4–6% of a window, against 0.01–0.02 frozen (docs/performance.md, ``gc-s29:cpu``).
    Objects made inside the block are collected as before; garbage cycles among the frozen ones wait
    for its end."""
    if gc.get_freeze_count():
        yield
        return
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def run_windows(sims: list[Simulation], writers: list, step: Callable[[], list], until: float | None,
                progress: Callable[[Simulation], None] | None = None, stop: dict | None = None) -> RunResult:
    """The window loop of :meth:`Simulation.run` for simulations that step together (one, or the
    replicas of a :class:`~warpmedyan.batch.Batch`): ``step()`` advances all of them by one window and
    returns their minimization results; ``writers[i]`` (or None) records ``sims[i]``. ``progress`` is
    called with the first simulation after each window. ``stop`` (default: a new one) is where the
    run's SIGINT and SIGTERM handlers record the signal (``stop["signum"]``); a caller whose own handler
    records into the same dict until these take over loses no signal. Returns the windows and
    snapshots of the first and the unconverged minimizations of all, this run's only. The windows run
    with the heap frozen (:func:`frozen_heap`)."""
    from .checkpoint import capture

    lead = sims[0]
    until = lead.scene.run.time if until is None else float(until)
    window = lead.chemistry.window
    total = int(round(until / window))
    per_snapshot = max(1, int(round(lead.scene.run.snapshot_interval / window)))
    written = 0

    recorded = time.perf_counter()  # the wall time up to here is in the trajectories

    def record_wall_time():  # with each checkpoint, and when the run ends, whichever way
        nonlocal recorded
        now = time.perf_counter()
        for writer in writers:
            if writer is not None:
                writer.add_wall_time(now - recorded)
        recorded = now

    def snapshot(results):
        nonlocal written
        for sim, writer, result in zip(sims, writers, results):
            if writer is not None:
                writer.write(sim, result)
                writer.checkpoint(*capture(sim))
        written += any(w is not None for w in writers)
        record_wall_time()  # a run killed outright (or a copy of its file) keeps the time up to here

    stop = {"signum": None} if stop is None else stop
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            previous[signum] = signal.signal(signum, lambda s, _f: stop.__setitem__("signum", s))
    start = lead.windows_done
    unconverged_before = sum(s.unconverged_minimizations for s in sims)  # a resume's or a branch's are the past's
    try:
        if any(w is not None and w.steps == 0 for w in writers):
            snapshot([None] * len(sims))
        with frozen_heap():
            while lead.windows_done < total:
                results = step()
                due = lead.windows_done % per_snapshot == 0 or lead.windows_done == total
                if due or stop["signum"] is not None:
                    snapshot(results)
                if progress is not None:
                    progress(lead)
                if stop["signum"] is not None and lead.windows_done < total:
                    raise Interrupted(stop["signum"])
        record_wall_time()
        for writer in writers:
            if writer is not None:
                writer.finish(True)
    except BaseException:  # Interrupted (SIGINT, SIGTERM) or an error: the time counts all the same
        with contextlib.suppress(Exception):  # but the run's own exception is the one to report
            record_wall_time()
        raise
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        for writer in writers:
            if writer is not None:
                writer.close()
    return RunResult(lead.windows_done - start, written,
                     sum(s.unconverged_minimizations for s in sims) - unconverged_before)
