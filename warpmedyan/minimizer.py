"""The minimizers that relax a :class:`~warpmedyan.mechanics.ForceField`, for one network or for every
replica of a batch in one set of launches.

Both relax each replica until the largest force on one of its free beads is below ``force_tolerance``
pN (``[minimizer] method``):

- ``lbfgs`` (default): limited-memory BFGS with the ``history`` latest pairs (s, y), the pairs on the
  device and the two-loop recursion on the host from their inner products (one fused reduction per
  iteration). Its search starts at the unit quasi-Newton step with Armijo factor 1e-4. On growth-phase
  states of the paper's disk it needs 4× fewer force evaluations than CG (docs/mechanics.md).
- ``cg``: Polak–Ribière conjugate gradient. Its search starts from twice the previous accepted step
  (at most ``max_step``) with the scene's ``armijo`` factor. After an accepted step it tries one
  secant step on dE/dλ, which makes the search nearly exact on quadratic valleys, as conjugate
  gradients need.

Both searches backtrack, and both cap λ so that no bead moves more than ``max_displacement`` nm.

Replicas are independent: each has its own λ, search, history, iteration count and convergence test,
and the host runs each replica's decisions exactly as it would for that network alone. The batch
iterates in lockstep: a replica that has converged (or given up) keeps its positions (its trial step
is λ = 0) while the others go on, and a replica whose search has succeeded waits, at its accepted
trial, for those still backtracking. The folded ``summary`` of the force field, (replicas, WIDTH)
float64, is the only host read per line-search trial.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from .kernels import minimizer as km
from .kernels.reduction import REDUCTION_BINS as BINS
from .mechanics import TERMS, ForceField
from .scene import MINIMIZER_METHODS, MinimizerSettings

__all__ = ["ConvergenceWarning", "MinimizeResult", "MinimizationError", "minimize", "lbfgs_coefficients"]


class MinimizationError(RuntimeError):
    """The energy or a force became NaN or infinite."""


class ConvergenceWarning(RuntimeWarning):
    """A minimization stopped before the largest force fell below the tolerance."""


@dataclass
class MinimizeResult:
    """Outcome of one minimization: converged, iterations, final max force (pN), energies (pN·nm)."""

    converged: bool
    iterations: int
    max_force: float
    energy_before: dict[str, float]
    energy: dict[str, float]
    reason: str = ""
    neighbor_rebuilds: int = 0
    energy_trace: list[float] = field(default_factory=list)


HISTORY_BINS = 32
"""Bins per L-BFGS inner product (kernels/minimizer.py lbfgs_history); fewer than the energies' BINS,
because 5 · history of them are folded per replica and iteration."""

LBFGS_ARMIJO = 1.0e-4
"""Sufficient-decrease factor of the L-BFGS search (Nocedal & Wright's usual c1); the scene's ``armijo``
is the conjugate-gradient search's."""


def minimize(field: ForceField, settings: MinimizerSettings, trace: bool = False,
             terms: list[tuple[str, ...]] | None = None) -> list[MinimizeResult]:
    """Relax the state's bead positions in place with ``settings.method``, every replica of the field
    at once; one result per replica. ``terms[r]`` names the terms replica r's own energies report
    (default: the field's). Whatever happens, the state keeps each replica's last accepted positions
    (trials only ever write the search's own buffers)."""
    if settings.method not in MINIMIZER_METHODS or settings.history < 1:
        raise ValueError(f"minimizer method must be one of {MINIMIZER_METHODS} with history >= 1 "
                         f"(got {settings.method!r}, history {settings.history})")
    field.launches.clear()  # the arrays of the last minimization are gone or resized
    search = LineSearch(field, settings)
    if search.active().any():
        if settings.method == "lbfgs":
            _lbfgs(search)
        else:
            _conjugate_gradient(search)
    return search.results(trace, terms)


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


def _lbfgs(search: LineSearch) -> None:
    """Limited-memory BFGS (Nocedal & Wright, Algorithm 7.4) with the ``history`` most recent pairs
    s = Δx, y = Δ(−f) per replica. The pairs live on the device; the two-loop recursion runs on the host
    from their inner products (``lbfgs_coefficients``), which one fused launch per iteration reduces,
    and one launch forms p = −H∇E. The search starts at the unit quasi-Newton step (capped so that no
    bead moves more than ``max_displacement``); a pair with s·y ≤ 0 is not stored; a failed search
    drops the history and retries along the force."""
    settings, field = search.settings, search.field
    st, n, m, bins = field.state, search.replicas, settings.history, HISTORY_BINS
    s_hist = wp.zeros((m, st.beads.capacity), dtype=st.vec3, device=st.device)
    y_hist = wp.zeros_like(s_hist)
    dots = wp.zeros(n * 5 * m * bins, dtype=wp.float64, device=st.device)
    folded = wp.zeros(n * 5 * m, dtype=wp.float64, device=st.device)
    coefficients = search.upload_buffer("coefficients", (n, 2 * m + 1))
    slots = search.upload_buffer("slots", (n,), wp.int32)
    sy, yy = np.zeros((n, m, m)), np.zeros((n, m, m))
    s_f, y_f = np.zeros((n, m)), np.zeros((n, m))  # s_j·f, y_j·f at the current positions
    order: list[list[int]] = [[] for _ in range(n)]  # per replica, slots of the stored pairs, oldest first
    used = 0  # slots written so far by any replica (unwritten slots hold zeros and get zero coefficients)
    while search.more():
        active = search.active()
        c, fp = lbfgs_coefficients(order, sy, yy, s_f, y_f, search.ff, m)
        uphill = np.flatnonzero(active & (fp <= 0.0))
        if len(uphill):  # not a descent direction: start again from the force
            for r in uphill:
                order[r].clear()
            c, fp = lbfgs_coefficients(order, sy, yy, s_f, y_f, search.ff, m)
        search.upload(coefficients, c)
        search.pstats.zero_()
        field.launches(field.kernels["lbfgs_direction"], st.beads.count,
                       [search.f, s_hist, y_hist, field.replica, field.first["beads"], coefficients.device_array,
                        used], [search.p, search.pstats])
        search.fold_direction()
        quasi_newton = np.array([bool(o) for o in order])
        found = search.line_search(fp, LBFGS_ARMIJO, quasi_newton, active)
        # a step that does not lower the energy (one below the positions' resolution) counts as failed
        ok = found & (search.trial_total < search.energy_total)
        failed = active & ~ok
        search.give_up(failed & ~quasi_newton, "line search found no lower energy along the force")
        for r in np.flatnonzero(failed & quasi_newton):
            order[r].clear()
            search.step_cap[r] = settings.max_step
        if not ok.any():
            continue
        slot = np.full(n, -1, dtype=np.int32)
        for r in np.flatnonzero(ok):
            slot[r] = next(j for j in range(m) if j not in order[r]) if len(order[r]) < m else order[r].pop(0)
        used = max(used, int(slot.max()) + 1)
        search.upload(slots, slot)
        dots.zero_()
        field.launches(field.kernels["lbfgs_history"], st.beads.count,
                       [search.x_trial, search.x, search.f_trial, search.f, field.replica, field.first["beads"],
                        slots.device_array, used, bins, s_hist, y_hist], [dots])
        field.launches(km.fold_blocks, (n, 5 * used), [dots, bins, 5 * used * bins, -1, 0, 5 * used], [folded])
        h_all = folded.numpy()[: n * 5 * used].reshape(n, used, 5)  # per slot: s_j·f, y_j·f, s·y_j, y·y_j, s_j·y
        for r in np.flatnonzero(ok):
            h = np.zeros((m, 5))
            h[:used] = h_all[r]
            k = slot[r]
            if h[k, 2] > 0.0:  # curvature condition s·y > 0 keeps H positive definite
                sy[r, k, :], sy[r, :, k] = h[:, 2], h[:, 4]
                yy[r, k, :] = yy[r, :, k] = h[:, 3]
                order[r].append(int(k))
            s_f[r], y_f[r] = h[:, 0], h[:, 1]
        search.accept(ok)


def lbfgs_coefficients(order: list[list[int]], sy: np.ndarray, yy: np.ndarray, s_f: np.ndarray, y_f: np.ndarray,
                       ff: np.ndarray, memory: int) -> tuple[np.ndarray, np.ndarray]:
    """The L-BFGS direction p = −H∇E = γ f + Σ_j (a_j s_j + b_j y_j) of every replica, from inner
    products only.

    The two-loop recursion (Nocedal & Wright, Algorithm 7.4) with q = ∇E = −f, written for vectors
    kept as combinations of f, s_j and y_j, per replica r: ``sy[r, i, j]`` = s_i·y_j, ``yy[r, i, j]`` =
    y_i·y_j, ``s_f[r, j]`` = s_j·f, ``y_f[r, j]`` = y_j·f, ``ff[r]`` = f·f, ``order[r]`` the stored slots
    oldest first, γ = s·y / y·y of the newest pair. Replicas are vectorized along the first axis, each
    summed in its own order, so a replica's numbers do not depend on the others. Returns
    ((replicas, 2·memory + 1) coefficients [γ, a_0, b_0, a_1, b_1, ...], (replicas,) f·p); with no
    pairs, p = f.
    """
    n = len(order)
    count = np.array([len(o) for o in order])
    slot = np.zeros((n, memory), dtype=int)  # slot at each position of the order, padded with slot 0
    for r, o in enumerate(order):
        slot[r, : len(o)] = o
    rows = np.arange(n)[:, None, None]
    SY = sy[rows, slot[:, :, None], slot[:, None, :]]  # by position: SY[r, k, l] = s_{order k}·y_{order l}
    YY = yy[rows, slot[:, :, None], slot[:, None, :]]
    SF = np.take_along_axis(s_f, slot, axis=1)
    YF = np.take_along_axis(y_f, slot, axis=1)
    live = np.arange(memory)[None, :] < count[:, None]  # (replicas, positions)
    used = int(count.max(initial=0))  # positions beyond every replica's count take no part
    alpha = np.zeros((n, memory))
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in reversed(range(used)):  # newest first: q ← q − α_k y_k, α_k = ρ_k s_k·q
            acc = np.where(live[:, k + 1:], alpha[:, k + 1:] * SY[:, k, k + 1:], 0.0).sum(axis=1)
            alpha[:, k] = np.where(live[:, k], (-SF[:, k] - acc) / SY[:, k, k], 0.0)
        newest = np.maximum(count - 1, 0)
        gamma = np.where(count > 0, SY[np.arange(n), newest, newest] / YY[np.arange(n), newest, newest], 1.0)
        s_coef = np.zeros((n, memory))
        for k in range(used):  # oldest first: r ← r + (α_k − β_k) s_k, β_k = ρ_k y_k·r, from r = γ q
            y_q = -YF[:, k] - np.where(live, alpha * YY[:, k, :], 0.0).sum(axis=1)
            acc = np.where(live[:, :k], s_coef[:, :k] * SY[:, :k, k], 0.0).sum(axis=1)
            y_r = gamma * y_q + acc
            s_coef[:, k] = np.where(live[:, k], alpha[:, k] - y_r / SY[:, k, k], 0.0)
    c = np.zeros((n, 2 * memory + 1))
    c[:, 0] = gamma  # p = −r = γ f + γ Σ α_j y_j − Σ (α_j − β_j) s_j
    a = np.where(live, -s_coef, 0.0)
    b = np.where(live, gamma[:, None] * alpha, 0.0)
    r, k = np.nonzero(live)
    c[r, 1 + 2 * slot[r, k]] = a[r, k]
    c[r, 2 + 2 * slot[r, k]] = b[r, k]
    fp = (a * SF + b * YF).sum(axis=1)
    return c, gamma * ff + fp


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

    def __init__(self, field: ForceField, settings: MinimizerSettings):
        self.field, self.settings = field, settings
        st = field.state
        self.replicas = field.replicas
        self.n, self.device, self.scalar = st.beads.count, st.device, st.scalar
        self.x = st.beads.x
        self.x_trial, self.x_alt = wp.zeros_like(self.x), wp.zeros_like(self.x)
        self.f, self.f_trial, self.f_alt = (wp.zeros_like(self.x) for _ in range(3))
        self.p = wp.zeros_like(self.x)
        self.pstats = field.pstats
        self._step = self.upload_buffer("step", (self.replicas, 2))
        self._take = self.upload_buffer("take", (self.replicas,), wp.int32)
        self._beta = self.upload_buffer("beta", (self.replicas,))
        field.refresh_neighbors(self.x)
        self.rebuilds_at_start = field.neighbor_rebuilds  # rebuilds during the iterations are reported
        reduced = self.evaluate_at(self.x, self.f)
        self.before = reduced
        self.summary, self.energy_total = reduced, field.totals(reduced)
        self.max_f, self.ff = reduced[:, ForceField.MAX_F].copy(), reduced[:, ForceField.FF].copy()
        self.traces = [[e] for e in self.energy_total]
        self.iterations = np.zeros(self.replicas, dtype=np.int64)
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
        field.launches(field.kernels["finish"], self.n, [out, field.state.beads.free, self.f, self.p, field.replica,
                                                         field.first["beads"], field.stride, field.stat],
                       [field.stats])
        field.fold()
        reduced = field.read_summary()
        total = field.totals(reduced)
        bad_replicas = np.flatnonzero(~(np.isfinite(total) & np.isfinite(reduced[:, ForceField.FF])))
        if len(bad_replicas):
            r = int(bad_replicas[0])
            bad = [t for t in field.terms if not math.isfinite(reduced[r, TERMS.index(t)])] or ["forces"]
            where = f" of replica {r}" if self.replicas > 1 else ""
            raise MinimizationError(
                f"the {', '.join(bad)}{where} became NaN or infinite during minimization; look for coincident "
                "beads, zero-length cylinders or constants far outside their usual range"
            )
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
        self.field.launches(km.fold_blocks, (self.replicas, 1),
                            [self.pstats, BINS, BINS, 0, ForceField.MAX_P, ForceField.WIDTH], [self.field.summary])

    def direction(self, beta: np.ndarray) -> None:
        """p ← f + β_r p per replica, with max |p| folded into the summary on the device."""
        self.upload(self._beta, beta)
        self.pstats.zero_()
        self.field.launches(self.field.kernels["direction"], self.n,
                            [self.f, self._beta.device_array, self.field.replica, self.field.first["beads"]],
                            [self.p, self.pstats])
        self.fold_direction()

    def trial_step(self, cap: np.ndarray, factor: np.ndarray, out: wp.array) -> None:
        """out = x + λ_r p with λ_r = factor_r · min(cap_r, max_displacement / max|p|_r), λ_r recorded in
        the summary (factor 0 leaves a replica where it is)."""
        self.upload(self._step, np.stack([cap, factor], axis=1))
        self.field.launches(self.field.kernels["trial"], self.n,
                            [self.x, self.p, self.field.replica, self._step.device_array,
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
                            [self._take.device_array, self.field.replica, x_src, f_src], [x_dst, f_dst])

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

    def results(self, trace: bool, terms: list[tuple[str, ...]] | None) -> list[MinimizeResult]:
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
                                      self.traces[r] if trace else []))
        return out
