"""The minimizers that relax a :class:`~warpmedyan.mechanics.ForceField`, for one network or for every
replica of a batch in one set of launches.

Both relax each replica until the largest force on one of its free beads is below ``force_tolerance``
pN (``[minimizer] method``):

- ``lbfgs`` (default): limited-memory BFGS with the ``history`` latest pairs (s, y), entirely on the
  device (:class:`DeviceLbfgs`): the pairs, their inner products, the two-loop recursion and every
  decision of the line search, so that a minimization is one captured graph, relaunched after each
  neighbour-list rebuild. Its search starts at the unit quasi-Newton step with Armijo factor 1e-4. On
  growth-phase states of the paper's disk it needs 4× fewer force evaluations than CG (docs/mechanics.md).
  Its recursion starts from H0 = P⁻¹, the filament preconditioner (warpmedyan/preconditioner.py), unless
  ``preconditioner = "none"`` (H0 = γ I).
- ``cg``: Polak–Ribière conjugate gradient, driven from the host (:class:`LineSearch`). Its search
  starts from twice the previous accepted step (at most ``max_step``) with the scene's ``armijo``
  factor. After an accepted step it tries one secant step on dE/dλ, which makes the search nearly
  exact on quadratic valleys, as conjugate gradients need.

Both searches backtrack, and both cap λ so that no bead moves more than ``max_displacement`` nm.

Replicas are independent: each has its own λ, search, history, iteration count and convergence test,
decided exactly as it would be for that network alone. For conjugate gradients the batch iterates in
lockstep: a replica that has converged (or given up) keeps its positions (its trial step is λ = 0)
while the others go on, and a replica whose search has succeeded waits, at its accepted trial, for
those still backtracking; the folded ``summary`` of the force field, (replicas, WIDTH) float64, is the
only host read per line-search trial. L-BFGS replicas do not wait for each other.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from .kernels import minimizer as km
from .kernels.reduction import HISTORY_BINS, REDUCTION_BINS as BINS
from .launches import block_lanes
from .mechanics import COUNTED, TERMS, ForceField
from .preconditioner import FilamentPreconditioner
from .scene import MINIMIZER_METHODS, MinimizerSettings

__all__ = ["ConvergenceWarning", "DeviceLbfgs", "MinimizeResult", "MinimizationError", "lbfgs_replicas", "minimize"]


class MinimizationError(RuntimeError):
    """The energy or a force became NaN or infinite."""


class ConvergenceWarning(RuntimeWarning):
    """A minimization stopped before the largest force fell below the tolerance."""


@dataclass
class MinimizeResult:
    """Outcome of one minimization: converged, iterations, final max force (pN), energies (pN·nm), and
    ``evaluations``, the energy-and-force evaluations the replica's searches made (the start's included)."""

    converged: bool
    iterations: int
    max_force: float
    energy_before: dict[str, float]
    energy: dict[str, float]
    reason: str = ""
    neighbor_rebuilds: int = 0
    evaluations: int = 0
    energy_trace: list[float] = field(default_factory=list)


PRUNE_SLACK = 1.0e-3
"""nm kept below the active list's bound on bead moves (DeviceLbfgs.prune_limit), for the float32 rounding
of the trial positions (about 3e-5 nm at 1 µm)."""

LBFGS_ARMIJO = 1.0e-4
"""Sufficient-decrease factor of the L-BFGS search (Nocedal & Wright's usual c1); the scene's ``armijo``
is the conjugate-gradient search's."""


def minimize(field: ForceField, settings: MinimizerSettings, trace: bool = False,
             terms: list[tuple[str, ...]] | None = None, capture: bool | None = None) -> list[MinimizeResult]:
    """Relax the state's bead positions in place with ``settings.method``, every replica of the field
    at once; one result per replica. ``terms[r]`` names the terms replica r's own energies report
    (default: the field's); ``capture`` is L-BFGS's (:meth:`DeviceLbfgs.run`). Whatever happens, the state keeps
    each replica's last accepted positions (trials only ever write the search's own buffers)."""
    if settings.method not in MINIMIZER_METHODS or settings.history < 1:
        raise ValueError(f"minimizer method must be one of {MINIMIZER_METHODS} with history >= 1 "
                         f"(got {settings.method!r}, history {settings.history})")
    search = LineSearch(field, settings, trace)
    if search.active().any():
        if settings.method == "lbfgs":
            DeviceLbfgs(search).run(capture)
        else:
            _conjugate_gradient(search)
    return search.results(terms)


def _conjugate_gradient(search: LineSearch) -> None:
    """Polak–Ribière conjugate gradient, per replica: p ← f + β p, β = max(0, (f·f − f·f_old) / f_old·f_old),
    restarted along the force when p stops being a descent direction or a search fails."""
    settings, n = search.settings, search.replicas
    beta = np.zeros(n)
    search.direction(beta)
    fp, steepest = search.ff.copy(), np.ones(n, dtype=bool)
    while search.more():
        active = search.active()
        found = search.line_search(fp, settings.armijo, np.zeros(n, dtype=bool), active)
        failed = active & ~found
        search.give_up(failed & steepest, "line search found no lower energy along the force")
        restart = failed & ~steepest  # along the force again, with a fresh step cap
        search.step_cap[restart] = settings.max_step
        if found.any():
            search.secant_refinement(fp, found)
            ff_old = search.ff.copy()
            reduced = search.accept(found)
            ff_new, f_dot_old, f_dot_p = reduced[:, ForceField.FF], reduced[:, ForceField.FF_OLD], reduced[:, ForceField.FP]
            with np.errstate(divide="ignore", invalid="ignore"):
                b = np.where(ff_old > 0.0, np.maximum(0.0, (ff_new - f_dot_old) / ff_old), 0.0)
            fp_new = ff_new + b * f_dot_p
            b = np.where(fp_new <= 0.0, 0.0, b)
            fp_new = np.where(fp_new <= 0.0, ff_new, fp_new)
            beta = np.where(found, b, beta)
            fp = np.where(found, fp_new, fp)
            steepest = np.where(found, b == 0.0, steepest)
        beta = np.where(restart, 0.0, beta)
        fp = np.where(restart, search.ff, fp)
        steepest = steepest | restart
        active = search.active()
        if active.any():  # a stopped replica's direction stays f: a stale β > 1 would grow p without end
            search.direction(np.where(active, beta, 0.0))


class DeviceLbfgs:
    """L-BFGS whose every decision is taken on the device, so that a minimization needs no host read
    between neighbour-list rebuilds.

    Each replica's search is a state machine (kernels/minimizer.py ``LbfgsReplicas``) that one thread
    per replica advances once per *trial*: the trial point x + λp is evaluated for every replica, then
    ``lbfgs_judge`` accepts it (Armijo factor LBFGS_ARMIJO and a strictly lower energy) or backtracks;
    an accepted trial stores its pair (``lbfgs_history``, ``lbfgs_store``: a pair with s·y ≤ 0 is not
    stored), moves the replica, and the two-loop recursion (``lbfgs_two_loop``) gives the next direction
    p = −H∇E from the pairs' inner products (with the preconditioner: ``lbfgs_first_loop``, its solve and
    ``lbfgs_second_loop``, after its rebuild where one is due). A search that finds no lower energy drops
    the history and searches again without one: along P⁻¹f with the preconditioner, then, if that fails
    too, along the force; along the force it stops the replica. The search starts at the unit
    quasi-Newton step (also along P⁻¹f; along the force: twice the last accepted λ, at most
    ``max_step``), capped so that no bead moves more than ``max_displacement``.

    Replicas search independently: one that accepts a trial starts its next search at the next trial,
    whatever the others do, so each replica's sequence of trials is the one it would have alone. The
    trials loop on the device (``wp.capture_while``) while some replica searches and the neighbour list
    is still complete (moves since its build ≤ skin/2 − max_displacement); the host then rebuilds the
    list and goes on. Inside the graph (and on the CPU) the trials' volume exclusion runs over the list's
    active list, pruned again on the device once its beads may have moved max(prune_skin, 2
    max_displacement)/2 − max_displacement since its last prune (warpmedyan/neighbors.py); trials launched
    from the host on a GPU, which could not read the condition without waiting, use the full list.
    """

    def __init__(self, search: LineSearch):
        self.search = search
        field, settings = search.field, search.settings
        st, n, m, dev = field.state, search.replicas, settings.history, search.device
        # every array the trials use is one of the field's buffers, so that a graph captured for one
        # minimization can be launched again for the next (``run``)
        buffer = field.buffer
        self.s_hist = buffer("lbfgs.s", (m, st.beads.capacity), st.vec3)
        self.y_hist = buffer("lbfgs.y", (m, st.beads.capacity), st.vec3)
        self.dots = buffer("lbfgs.dots", (n * 5 * m * HISTORY_BINS,), wp.float64)
        self.folded = buffer("lbfgs.folded", (n * 5 * m,), wp.float64)
        self.accepted = buffer("lbfgs.accepted", (search.summary.size,), wp.float64)  # rows at the accepted points
        self.failure = buffer("lbfgs.failure", (search.summary.size,), wp.float64)
        self.trace = buffer("lbfgs.trace", (n, settings.max_iterations + 1 if search.tracing else 1), wp.float64)
        self.moved = buffer("lbfgs.moved", (1,), wp.float64)
        self.go = buffer("lbfgs.go", (1,), wp.int32)
        self.unpruned = (buffer("lbfgs.unpruned_moved", (1,), wp.float64), buffer("lbfgs.unpruned_due", (1,), wp.int32),
                         buffer("lbfgs.unpruned_count", (1,), wp.int32))  # lbfgs_next's where no trial prunes
        self.terms = buffer("lbfgs.terms", (len(field.terms),), wp.int32)
        for array in (self.s_hist, self.y_hist):
            array.zero_()
        pairs = field.pairs
        # the list is complete while moved + max_displacement ≤ skin / 2; right after a rebuild one trial always runs
        self.move_limit = max(0.5 * pairs.skin - settings.max_displacement, 0.0) if pairs is not None else math.inf
        # the active list holds every pair in reach of a trial while its beads moved ≤ margin/2 − max_displacement
        # since its prune (the margin is at least twice the step, so that a prune at every trial would do), less
        # PRUNE_SLACK for the rounding of the positions
        self.prune_margin = max(pairs.prune_skin, 2.0 * settings.max_displacement) if pairs is not None else 0.0
        self.prune_limit = 0.5 * self.prune_margin - settings.max_displacement - PRUNE_SLACK
        self.settings_key = dataclasses.astuple(settings)  # the settings' values, for the graph's layout key
        self.terms.assign(np.array([TERMS.index(t) for t in field.terms], dtype=np.int32))
        self.replicas = lbfgs_replicas(n, m, dev, buffer)
        # every replica's start in one upload and one launch (kernels/minimizer.py lbfgs_start)
        start = search.upload_buffer("lbfgs.start", (n, 3 + ForceField.WIDTH))
        search.upload(start, np.column_stack([(~search.converged).astype(np.float64), search.energy_total, search.ff,
                                              search.summary]))
        field.launches(km.lbfgs_start, n, [self.replicas, start.device_array, ForceField.WIDTH, settings.max_step,
                                           pairs.moved_since_build if pairs is not None else 0.0],
                       [self.accepted, self.failure, self.trace, self.moved, self.go])
        field.pstats.zero_()
        self.preconditioner = None
        if settings.preconditioner in ("contacts", "filament") and st.filaments.count:
            self.preconditioner = FilamentPreconditioner(field, settings)

    def run(self, capture: bool | None) -> None:
        """Minimize every replica; leaves the outcome in the search (iterations, convergence, reasons,
        summary rows and traces). ``capture`` (default: on the CPU, and on CUDA where graphs have
        conditional nodes) runs the trials as one graph between neighbour-list rebuilds, captured again
        only where a rebuild outgrew the list's arrays; without it the host launches each trial. Raises
        MinimizationError where an energy or force became NaN or infinite."""
        search, field = self.search, self.search.field
        device = wp.get_device(search.device)
        if capture is None:
            capture = device.is_cpu or wp.is_conditional_graph_supported()
        graph, captured_for = field.graph or (None, None)  # the last minimization's graph, if still valid
        while True:
            if field.pairs is not None:  # pruned afresh by the first trial, from this list and these positions
                field.pairs.forget_active(search.x)
            layout = self._launch_layout() if capture else None
            if capture and (graph is None or layout != captured_for):
                graph, captured_for = self._capture(device), layout
                capture = graph is not None
                field.graph = (graph, captured_for) if capture else None
            if capture:
                wp.capture_launch(graph)
            else:
                self._trials()
            status = self.replicas.status.numpy()
            if not (status == km.LBFGS_SEARCHING).any() or (status == km.LBFGS_NOT_FINITE).any():
                break
            field.refresh_neighbors(search.x)  # the searches stopped for a stale list
            self.moved.zero_()
        self._report(status)

    def _launch_layout(self) -> tuple:
        """Everything a captured graph of the trials depends on but the contents of its arrays: the
        address and shape of every array it uses (the state's, the field's, the candidate list's and the
        minimizer's kept buffers: a reallocation changes them), the terms present, whether the list has
        pairs, the settings' values (a frozen settings object can still be changed in place), the trace,
        the active list's prune margin and the list's move limit (both from its skins, which a caller may
        set on a live list). The kernels run over capacities and read the row counts on
        the device, so while this stays the same the graph stays valid, from one minimization to the next."""
        search, field = self.search, self.search.field
        st, pairs = field.state, field.pairs
        arrays = [field.replica, field.counts, field.stats, field.pstats, field.summary, *field.first.values(),
                  *field.buffers.values()]
        for name in COUNTED:
            arrays.extend(getattr(st, name).arrays.values())
        if pairs is not None:
            arrays.extend((pairs.pairs, pairs.counter, pairs.reference, pairs.active, pairs.active_counter,
                           pairs.active_reference, pairs.active_moved, pairs.active_due))
        return (tuple((a.ptr, a.shape) for a in arrays), field.terms, self.settings_key, search.tracing,
                None if pairs is None else pairs.count > 0, self.prune_margin, self.move_limit)

    def _capture(self, device) -> wp.Graph | None:
        """The trials as one graph, or None (with a warning) where the capture fails: nothing captured
        has run, so the host can launch the trials instead."""
        self.search.field.graph_captures += 1
        try:
            with self.search.field.launches.direct(), wp.ScopedCapture(device=device) as capture:
                self._trials()
        except Exception as error:  # whatever failed, nothing captured has run
            warnings.warn(f"L-BFGS graph capture failed on {device} ({error}); launching each trial from the "
                          "host instead", RuntimeWarning, stacklevel=5)
            return None
        return capture.graph

    def _trials(self) -> None:
        """Start the searches of the replicas whose direction is due, then trials while ``go``."""
        self._direction()
        wp.capture_while(self.go, self._trial)

    def _trial(self) -> None:
        """Evaluate x + λp of every replica, judge it and, where accepted, store the pair and move; then
        the directions that are due."""
        search, field, settings = self.search, self.search.field, self.search.settings
        st, r, launch = field.state, self.replicas, field.launches
        n, m, replicas, width = search.n, settings.history, search.replicas, ForceField.WIDTH
        launch(field.kernels["step"], n, [search.beads, search.x, search.p, field.replica, r.lam],
               [search.x_trial, search.f_trial])
        field.stats.zero_()
        pruned = self._prunes()
        if pruned:
            field.prune_pairs(search.x, self.prune_margin)
        field.launch(search.x_trial, search.f_trial, True, pruned=pruned)
        launch(field.kernels["finish"], n, [search.beads, search.f_trial, st.beads.free, search.f, search.p,
                                            field.replica, field.first["beads"], field.stride, field.stat],
               [field.stats])
        field.fold()
        launch(km.lbfgs_judge, replicas, [r, field.summary, width, self.terms, ForceField.FF, LBFGS_ARMIJO,
                                          settings.backtrack, settings.min_step, settings.max_step,
                                          int(self.preconditioner is not None)], [self.failure])
        self.dots.zero_()
        launch(field.kernels["lbfgs_history"], n,
               [search.beads, search.x_trial, search.x, search.f_trial, search.f, field.replica, field.first["beads"],
                r.slot, self.s_hist, self.y_hist], [self.dots])
        lanes = block_lanes(search.device)
        launch(km.fold_history_blocks, (replicas, 5 * m, lanes), [self.dots, 5 * m * HISTORY_BINS, -1, 0, 5 * m],
               [self.folded], block_dim=lanes)
        refresh_every = settings.preconditioner_refresh if self.preconditioner is not None else 0
        launch(km.lbfgs_store, replicas, [r, self.folded, field.summary, width, ForceField.MAX_F, ForceField.FF,
                                          settings.force_tolerance, settings.max_iterations, refresh_every,
                                          settings.max_step], [self.accepted, self.trace])
        moves = [search.beads, r.accepted, field.replica, search.x_trial, search.f_trial]
        if field.pairs is None:
            launch(field.kernels["take"], n, moves, [search.x, search.f])
        else:  # the move, and how far the beads have come since the list's build and its last prune
            pairs = field.pairs
            launch(field.kernels["accept"], n, moves, [search.x, search.f, pairs.reference, pairs.active_reference,
                                                       self.moved, pairs.active_moved])
        self._direction()

    def _direction(self) -> None:
        """The due directions p (and max|p|), then the next trial's λ and whether to go on. With the
        filament preconditioner: its rebuild where due, the first loop, the solve and the second loop."""
        search, field = self.search, self.search.field
        r, launch, replicas, pre = self.replicas, field.launches, search.replicas, self.preconditioner
        if pre is None:
            launch(km.lbfgs_two_loop, replicas, [r])
        else:
            self._rebuild_where_due(pre)
            launch(km.lbfgs_first_loop, replicas, [r])
            pre.solve(search.f, self.y_hist, r.coefficients, r.renew)
            launch(km.lbfgs_second_loop, replicas, [r, pre.products])
        base = search.f if pre is None else pre.solved
        launch(field.kernels["lbfgs_direction"], search.n,
               [search.beads, search.f, base, self.s_hist, self.y_hist, field.replica, field.first["beads"],
                r.coefficients, r.base_weight, r.renew], [search.p, field.pstats])
        lanes = block_lanes(search.device)
        launch(km.lbfgs_fold_direction, (replicas, lanes), [r, field.pstats], block_dim=lanes)
        pairs = field.pairs
        if self._prunes():
            moved, limit, due, count = pairs.active_moved, self.prune_limit, pairs.active_due, pairs.active_counter
        else:  # no trial prunes: an infinite limit on buffers of no use
            (moved, due, count), limit = self.unpruned, math.inf
        launch(km.lbfgs_next, (1, lanes),
               [r, replicas, wp.float64(search.settings.max_displacement), wp.float64(self.move_limit), self.moved,
                wp.float64(limit), moved], [self.go, due, count], block_dim=lanes)

    def _branches(self) -> bool:
        """Whether the trials take conditional branches (``wp.capture_if``): inside a captured graph, and on
        the CPU, which reads a branch's condition without waiting. Trials launched from the host on a GPU
        would wait for the device at every read, so there they do without: the full pair list instead of
        the active one, and the rebuild's launches at every iteration."""
        device = wp.get_device(self.search.device)
        return device.is_cpu or bool(device.is_capturing)

    def _prunes(self) -> bool:
        """Whether the trials evaluate the active list, pruned in a conditional branch: where there is a
        candidate list and the trials branch (:meth:`_branches`). ``lbfgs_next`` flags the prunes for them."""
        return self.search.field.pairs is not None and self._branches()

    def _rebuild_where_due(self, pre: FilamentPreconditioner) -> None:
        """Rebuild P for the replicas flagged in ``refresh`` (at the start, every ``preconditioner_refresh``
        iterations and after a failed search). Its launches skip the other replicas' rows, but on the CPU
        they still cost their threads: a tenth of a contracted actomyosin_1um window's minimization when
        launched at every iteration. They therefore sit in a conditional branch, taken only where some
        replica is due, wherever the trials branch (:meth:`_branches`)."""
        search, r = self.search, self.replicas
        if not self._branches():
            pre.rebuild(search.x, r.refresh)
            return
        wp.capture_if(r.refresh_any, lambda: pre.rebuild(search.x, r.refresh))

    def _report(self, status: np.ndarray) -> None:
        """Copy the outcome into the search (one read of each per-replica array), or raise for a replica
        whose trial became NaN or infinite."""
        search, field = self.search, self.search.field
        accepted = self.accepted.numpy().reshape(search.replicas, ForceField.WIDTH)
        if field.pairs is not None:
            field.pairs.moved_since_build = float(self.moved.numpy()[0])
        for r in np.flatnonzero(status == km.LBFGS_NOT_FINITE):
            raise _not_finite(field, self.failure.numpy().reshape(search.replicas, ForceField.WIDTH)[r], int(r))
        search.iterations = self.replicas.iterations.numpy().astype(np.int64)
        search.evaluations = 1 + self.replicas.evaluations.numpy().astype(np.int64)
        search.summary, search.max_f = accepted, accepted[:, ForceField.MAX_F].copy()
        search.converged = status == km.LBFGS_CONVERGED
        for r in np.flatnonzero(status == km.LBFGS_CONVERGED):
            search.reasons[r] = "converged"
        for r in np.flatnonzero(status == km.LBFGS_NO_DESCENT):
            search.reasons[r] = "line search found no lower energy along the force"
        if search.tracing:
            trace = self.trace.numpy()
            search.traces = [list(trace[r, : search.iterations[r] + 1]) for r in range(search.replicas)]


def lbfgs_replicas(replicas: int, memory: int, device, buffer=None) -> km.LbfgsReplicas:
    """An ``LbfgsReplicas`` (kernels/minimizer.py) for ``replicas`` searches of ``memory`` pairs: zeroed,
    or where ``buffer(name, shape, dtype)`` is given (a force field's kept buffers) made of its arrays as
    they are (``lbfgs_start`` sets them)."""
    r = km.LbfgsReplicas()
    for name, var in km.LbfgsReplicas.vars.items():
        if name in ("sy", "yy"):
            shape = (replicas, memory, memory)
        elif name in ("order", "s_f", "y_f"):
            shape = (replicas, memory)
        elif name == "coefficients":
            shape = (replicas, 2 * memory + 1)
        elif name == "refresh_any":
            shape = (1,)
        else:
            shape = (replicas,)
        dtype = var.type.dtype
        if buffer is None:
            array = wp.zeros(shape, dtype=dtype, device=device)
        else:
            array = buffer(f"lbfgs.replicas.{name}", shape, dtype)
        setattr(r, name, array)
    return r


def _not_finite(field: ForceField, row: np.ndarray, replica: int) -> MinimizationError:
    """The error for a NaN or infinite energy or force in ``row`` (a summary row) of ``replica``."""
    bad = [t for t in field.terms if not math.isfinite(row[TERMS.index(t)])] or ["forces"]
    where = f" of replica {replica}" if field.replicas > 1 else ""
    return MinimizationError(
        f"the {', '.join(bad)}{where} became NaN or infinite during minimization; look for coincident "
        "beads, zero-length cylinders or constants far outside their usual range"
    )


class _Upload:
    """A small device array the host rewrites every iteration, without allocating: on the CPU the
    device array itself, else a pinned host copy that is copied over asynchronously (``copied``: the
    event after which the host may write the copy again)."""

    def __init__(self, shape: tuple[int, ...], dtype, device: str):
        self.device_array = wp.zeros(shape, dtype=dtype, device=device)
        self.on_cpu = wp.get_device(device).is_cpu
        self.staging = self.device_array if self.on_cpu else wp.zeros(shape, dtype=dtype, device="cpu", pinned=True)
        self.host = self.staging.numpy()
        self.copied = None


class LineSearch:
    """The buffers and the backtracking (Armijo) line search that both minimizers share, per replica.

    Holds the positions x and forces f of the last accepted point, the trial point's, and the search
    direction p, all on the device; and on the host, per replica, the energies, the step cap, the
    iteration count and whether it has converged or stopped. Each trial evaluates energies and forces
    and reads the field's folded summary once.
    """

    def __init__(self, field: ForceField, settings: MinimizerSettings, tracing: bool = False):
        self.field, self.settings, self.tracing = field, settings, tracing
        st = field.state
        self.replicas = field.replicas
        # kernels over beads run over the capacity and read the count on the device (ForceField.count)
        self.n, self.beads, self.device, self.scalar = st.beads.capacity, field.count["beads"], st.device, st.scalar
        field.sync_counts()
        self.x = st.beads.x
        self.x_trial, self.f, self.f_trial, self.p = (field.buffer(name, self.x.shape, self.x.dtype)
                                                      for name in ("x_trial", "f", "f_trial", "p"))
        for array in (self.x_trial, self.f, self.f_trial, self.p):
            array.zero_()
        self.x_alt = self.f_alt = None  # the secant refinement's point, allocated on first use
        self.pstats = field.pstats
        self._step = self.upload_buffer("step", (self.replicas, 2))
        self._take = self.upload_buffer("take", (self.replicas,), wp.int32)
        self._beta = self.upload_buffer("beta", (self.replicas,))
        field.prepare_neighbors(self.x, settings.max_displacement, check=True)  # whatever moved the beads since
        self.rebuilds_at_start = field.neighbor_rebuilds  # rebuilds during the iterations are reported
        reduced = self.evaluate_at(self.x, self.f)
        self.before = reduced
        self.summary, self.energy_total = reduced, field.totals(reduced)
        self.max_f, self.ff = reduced[:, ForceField.MAX_F].copy(), reduced[:, ForceField.FF].copy()
        self.traces = [[e] for e in self.energy_total]
        self.iterations = np.zeros(self.replicas, dtype=np.int64)
        self.evaluations = np.ones(self.replicas, dtype=np.int64)  # the start's
        self.step_cap = np.full(self.replicas, settings.max_step)  # a search starts at min(step_cap, max_disp/max|p|)
        self.converged = self.max_f < settings.force_tolerance
        self.stopped = self.converged.copy()
        self.reasons = ["converged" if c else "" for c in self.converged]

    def upload_buffer(self, name: str, shape: tuple[int, ...], dtype=wp.float64) -> _Upload:
        """The field's upload buffer ``name``, kept between minimizations (pinned memory is costly to
        allocate and free)."""
        uploads = self.field.uploads
        if name not in uploads or uploads[name].device_array.shape != shape:
            uploads[name] = _Upload(shape, dtype, self.device)
        return uploads[name]

    def upload(self, buffer: _Upload, values: np.ndarray) -> None:
        """Write ``values`` into a device buffer without allocating (after its previous copy has left
        the pinned staging memory)."""
        if buffer.on_cpu:
            buffer.host[...] = values
            return
        if buffer.copied is not None:
            wp.synchronize_event(buffer.copied)
        buffer.host[...] = values
        wp.copy(buffer.device_array, buffer.staging)
        buffer.copied = wp.get_stream(self.device).record_event()

    def evaluate_at(self, positions: wp.array, out: wp.array) -> np.ndarray:
        """Energies and forces at ``positions`` into ``out``; returns the folded summary (replicas, WIDTH)
        (kernels/minimizer.py). Raises MinimizationError on a NaN or infinity."""
        field = self.field
        field.stats.zero_()
        out.zero_()
        field.launch(positions, out, True)
        field.launches(field.kernels["finish"], self.n, [self.beads, out, field.state.beads.free, self.f, self.p,
                                                         field.replica, field.first["beads"], field.stride, field.stat],
                       [field.stats])
        field.fold()
        reduced = field.read_summary()
        total = field.totals(reduced)
        bad_replicas = np.flatnonzero(~(np.isfinite(total) & np.isfinite(reduced[:, ForceField.FF])))
        if len(bad_replicas):
            raise _not_finite(field, reduced[bad_replicas[0]], int(bad_replicas[0]))
        return reduced

    def active(self) -> np.ndarray:
        """(replicas,) bool: still iterating (neither converged nor stopped, below max_iterations)."""
        return ~self.stopped & (self.iterations < self.settings.max_iterations)

    def more(self) -> bool:
        """Whether any replica iterates again; if so, refreshes the neighbour list when beads may have
        moved too far."""
        if not self.active().any():
            return False
        pairs = self.field.pairs
        if pairs is not None and pairs.stale_after(self.settings.max_displacement):
            self.field.refresh_neighbors(self.x)
        return True

    def give_up(self, which: np.ndarray, reason: str) -> None:
        for r in np.flatnonzero(which):
            self.stopped[r], self.reasons[r] = True, reason

    def fold_direction(self) -> None:
        """max |p| per replica from ``pstats`` into the summary's MAX_P column."""
        lanes = block_lanes(self.device)
        self.field.launches(km.fold_blocks, (self.replicas, 1, lanes),
                            [self.pstats, BINS, 0, ForceField.MAX_P, ForceField.WIDTH], [self.field.summary],
                            block_dim=lanes)

    def direction(self, beta: np.ndarray) -> None:
        """p ← f + β_r p per replica, with max |p| folded into the summary on the device."""
        self.upload(self._beta, beta)
        self.pstats.zero_()
        self.field.launches(self.field.kernels["direction"], self.n,
                            [self.beads, self.f, self._beta.device_array, self.field.replica,
                             self.field.first["beads"]], [self.p, self.pstats])
        self.fold_direction()

    def trial_step(self, cap: np.ndarray, factor: np.ndarray, out: wp.array) -> None:
        """out = x + λ_r p with λ_r = factor_r · min(cap_r, max_displacement / max|p|_r), λ_r recorded in
        the summary (factor 0 leaves a replica where it is)."""
        self.upload(self._step, np.stack([cap, factor], axis=1))
        self.field.launches(self.field.kernels["trial"], self.n,
                            [self.beads, self.x, self.p, self.field.replica, self._step.device_array,
                             wp.float64(self.settings.max_displacement), self.field.summary, ForceField.WIDTH,
                             ForceField.MAX_P, ForceField.LAMBDA], [out])

    def line_search(self, fp: np.ndarray, armijo: float, quasi_newton: np.ndarray, searching: np.ndarray) -> np.ndarray:
        """Per searching replica, backtrack from λ = min(cap, max_displacement / max|p|) until
        E(x + λp) ≤ E − armijo·λ·f·p; the cap is 1 (the quasi-Newton step) or twice the last accepted λ.
        Returns (replicas,) bool: found (False where λ fell below ``min_step``). The trial point of every
        replica that found one is left in x_trial, f_trial and ``reduced``."""
        settings = self.settings
        cap = np.where(quasi_newton, 1.0, self.step_cap)
        factor = np.where(searching, 1.0, 0.0)
        pending, found = searching.copy(), np.zeros(self.replicas, dtype=bool)
        self.reduced = np.zeros((self.replicas, ForceField.WIDTH))
        self.trial_total = np.full(self.replicas, math.inf)
        while pending.any():
            self.evaluations += pending
            self.trial_step(cap, factor, self.x_trial)
            reduced = self.evaluate_at(self.x_trial, self.f_trial)
            total = self.field.totals(reduced)
            self.reduced[pending], self.trial_total[pending] = reduced[pending], total[pending]
            lam = reduced[:, ForceField.LAMBDA]
            ok = pending & (total <= self.energy_total - armijo * lam * fp)
            found |= ok
            pending &= ~ok
            factor = np.where(pending, factor * settings.backtrack, factor)
            pending &= ~(lam * settings.backtrack < settings.min_step)
        return found

    def secant_refinement(self, fp: np.ndarray, which: np.ndarray) -> None:
        """One secant step on dE/dλ = −f·p (exact for a quadratic energy) after an accepted trial, kept only
        where it lowers the energy further: it keeps conjugate gradients conjugate."""
        settings = self.settings
        lam = self.reduced[:, ForceField.LAMBDA]
        g0, g1 = -fp, -self.reduced[:, ForceField.FP]
        with np.errstate(divide="ignore", invalid="ignore"):
            lam_star = np.minimum.reduce([lam * g0 / (g0 - g1), 4.0 * lam, np.full(self.replicas, settings.max_step),
                                          settings.max_displacement / np.maximum(self.reduced[:, ForceField.MAX_P], 1e-300)])
        want = which & (g1 > g0)
        want &= ~(np.abs(lam_star - lam) <= 0.2 * lam)
        if not want.any():
            return
        if self.x_alt is None:
            self.x_alt, self.f_alt = wp.zeros_like(self.x), wp.zeros_like(self.x)
        self.evaluations += want
        self.trial_step(np.where(want, lam_star, 0.0), np.where(want, 1.0, 0.0), self.x_alt)
        reduced_alt = self.evaluate_at(self.x_alt, self.f_alt)
        alt_total = self.field.totals(reduced_alt)
        better = want & (alt_total < self.trial_total)
        if better.any():
            self._take_where(better, self.x_alt, self.f_alt, self.x_trial, self.f_trial)
            self.reduced[better], self.trial_total[better] = reduced_alt[better], alt_total[better]

    def _take_where(self, which: np.ndarray, x_src, f_src, x_dst, f_dst) -> None:
        self.upload(self._take, which.astype(np.int32))
        self.field.launches(self.field.kernels["take"], self.n,
                            [self.beads, self._take.device_array, self.field.replica, x_src, f_src], [x_dst, f_dst])

    def accept(self, which: np.ndarray) -> np.ndarray:
        """Move the replicas of ``which`` to their trial points; returns the trial reductions."""
        lam, reduced = self.reduced[:, ForceField.LAMBDA], self.reduced
        self.iterations[which] += 1
        self.step_cap = np.where(which, np.minimum(self.settings.max_step, 2.0 * lam), self.step_cap)
        if self.field.pairs is not None:
            self.field.pairs.moved_since_build += float(np.max(np.where(which, lam * reduced[:, ForceField.MAX_P], 0.0)))
        self._take_where(which, self.x_trial, self.f_trial, self.x, self.f)
        self.summary = np.where(which[:, None], reduced, self.summary)
        self.energy_total = np.where(which, self.trial_total, self.energy_total)
        for r in np.flatnonzero(which):
            self.traces[r].append(self.energy_total[r])
        self.max_f = np.where(which, reduced[:, ForceField.MAX_F], self.max_f)
        self.ff = np.where(which, reduced[:, ForceField.FF], self.ff)
        done = which & (self.max_f < self.settings.force_tolerance)
        self.converged |= done
        self.stopped |= done
        for r in np.flatnonzero(done):
            self.reasons[r] = "converged"
        return reduced

    def results(self, terms: list[tuple[str, ...]] | None) -> list[MinimizeResult]:
        field, out = self.field, []
        for r in range(self.replicas):
            own = field.terms if terms is None else terms[r]
            if not self.converged[r]:
                self.reasons[r] = self.reasons[r] or f"reached max_iterations = {self.settings.max_iterations}"
                where = f" (replica {r})" if self.replicas > 1 else ""
                warnings.warn(
                    f"minimization did not converge{where}: {self.reasons[r]}; max force {self.max_f[r]:.4g} pN > "
                    f"tolerance {self.settings.force_tolerance:g} pN", ConvergenceWarning, stacklevel=4,
                )
            out.append(MinimizeResult(bool(self.converged[r]), int(self.iterations[r]), float(self.max_f[r]),
                                      field.energies(self.before, r, own), field.energies(self.summary, r, own),
                                      self.reasons[r], field.neighbor_rebuilds - self.rebuilds_at_start,
                                      int(self.evaluations[r]),
                                      self.traces[r] if self.tracing else []))
        return out
