"""The force field a scene needs, and the conjugate-gradient minimizer that relaxes it.

Energies (pN·nm), per term:

- ``stretching``  ½ K (108/l0) (l − l0)² per cylinder                       (kernels/filament.py)
- ``bending``     K (108/l0') (1 − cos θ) per consecutive pair              (kernels/filament.py)
- ``volume_exclusion``  k ∬ dl_i dl_j / (r² + δ²)² per cylinder pair        (kernels/volume_exclusion.py)
- ``linkers``, ``motors``  ½ k (|P − Q| − r0)²                              (kernels/springs.py)
- ``boundary``    ε exp(−(d − a0)/λ) per bead and wall                      (kernels/boundary.py)
- ``external``    −F·(x − x_ref) per loaded bead                            (kernels/external.py)

Only the terms present in the scene are built and launched. Two minimizers relax the network until
the largest force on a free bead is below ``force_tolerance`` pN (``[minimizer] method``):

- ``lbfgs`` (default): limited-memory BFGS with the ``history`` latest pairs (s, y), the pairs on the
  device and the two-loop recursion on the host from their inner products (one fused reduction per
  iteration). Its search starts at the unit quasi-Newton step with Armijo factor 1e-4. On growth-phase
  states of the paper's disk it needs 4× fewer force evaluations than CG (docs/mechanics.md).
- ``cg``: Polak–Ribière conjugate gradient. Its search starts from twice the previous accepted step
  (at most ``max_step``) with the scene's ``armijo`` factor. After an accepted step it tries one
  secant step on dE/dλ, which makes the search nearly exact on quadratic valleys, as conjugate
  gradients need.

Both searches backtrack, and both cap λ so that no bead moves more than ``max_displacement`` nm. One
small float64 buffer holds every reduction, and it is the only host read per line-search trial.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from .kernels import boundary as kb
from .kernels import external as ke
from .kernels import filament as kf
from .kernels import minimizer as km
from .kernels import springs as ks
from .kernels import volume_exclusion as kv
from .kernels.precision import for_precision
from .kernels.reduction import REDUCTION_BINS as BINS
from .neighbors import CandidatePairs
from .scene import MAX_MONOMERS_PER_CYLINDER, MINIMIZER_METHODS, MONOMER_LENGTH_NM, MinimizerSettings, Scene
from .state import State

__all__ = ["ConvergenceWarning", "ForceField", "MinimizeResult", "MinimizationError", "TERMS"]

TERMS = ("stretching", "bending", "volume_exclusion", "linkers", "motors", "boundary", "external")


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


class ForceField:
    """The energy terms present in a scene, evaluated over a :class:`State`.

    Stats buffer layout (float64, each block BINS entries wide, kernels/reduction.py): [0] max |p|
    folded on the device, [1] the step λ of the last trial, the max |p| bins, one energy block per
    term, and the blocks max |f|, Σ f·f, Σ f·f_old, Σ f·p.
    """

    def __init__(self, scene: Scene, state: State):
        self.scene = scene
        self.state = state
        mech = scene.mechanics
        self.pairs = None
        self._load = None
        self.refresh_terms()
        first_energy = 2 + BINS
        self.slot = {t: first_energy + i * BINS for i, t in enumerate(TERMS)}
        self.stat = first_energy + len(TERMS) * BINS  # blocks of max|f|, Σf·f, Σf·f_old, Σf·p
        self.stats = wp.zeros(self.stat + 4 * BINS, dtype=wp.float64, device=state.device)
        self.neighbor_rebuilds = 0
        s = state.scalar
        self.kernels = {name: for_precision(kernel, s) for name, kernel in (
            ("filament", kf.filament_forces), ("exclusion", kv.exclusion_forces), ("springs", ks.spring_forces),
            ("boundary", kb.boundary_forces), ("external", ke.external_forces), ("finish", km.finish_forces),
            ("direction", km.update_direction), ("trial", km.trial_positions),
            ("lbfgs_history", km.lbfgs_history), ("lbfgs_direction", km.lbfgs_direction))}
        self._filament_constants = [s(mech.stretching_k), s(mech.bending_k), s(MONOMER_LENGTH_NM),
                                    s(MONOMER_LENGTH_NM * MAX_MONOMERS_PER_CYLINDER)]
        b = scene.boundary
        self._boundary = [int(b.shape_code), wp.vec3d(*b.extent), wp.float64(b.radius), wp.float64(b.repulsion),
                          wp.float64(b.screening_length), wp.float64(b.shift)]

    def refresh_terms(self) -> None:
        """Decide which terms are present from the state's current contents (call after chemistry has
        added or removed filaments, linkers or motors)."""
        st, mech = self.state, self.scene.mechanics
        cyl = st.cylinders.count
        present = {
            "stretching": cyl > 0,
            "bending": cyl > st.filaments.count,  # some filament has two cylinders
            "volume_exclusion": mech.volume_k > 0.0 and cyl > 1,
            "linkers": st.linkers.count > 0,
            "motors": st.motors.count > 0,
            "boundary": st.beads.count > 0,
            "external": st.loads.count > 0,
        }
        self.terms = tuple(t for t in TERMS if present[t])
        if "volume_exclusion" in self.terms and self.pairs is None:
            self.pairs = CandidatePairs(st.device, mech.volume_cutoff)
        if self.pairs is not None:  # cylinders may have been added, removed or renumbered
            self.pairs.moved_since_build = math.inf

    # ----------------------------------------------------------------------------------------------
    def refresh_neighbors(self, x: wp.array) -> None:
        """Rebuild the volume-exclusion candidate list at positions ``x``."""
        if self.pairs is not None:
            self.pairs.build(x, self.state.cylinders)
            self.neighbor_rebuilds += 1

    def launch(self, x: wp.array, forces: wp.array, with_forces: bool, terms: tuple[str, ...] | None = None) -> None:
        """Accumulate the energy of every present term (or of those of ``terms`` present) into the stats
        buffer and, if asked, its forces into ``forces`` (which must be zeroed by the caller)."""
        st, dev, wf = self.state, self.state.device, int(with_forces)
        cyl = st.cylinders
        e = self.stats
        active = self.terms if terms is None else tuple(t for t in self.terms if t in terms)
        if "stretching" in active:
            wp.launch(self.kernels["filament"], cyl.count,
                      [x, cyl.bead0, cyl.bead1, cyl.monomers, cyl.next, *self._filament_constants, wf],
                      [forces, e, self.slot["stretching"], self.slot["bending"]], device=dev)
        if "volume_exclusion" in active and self.pairs.count:
            mech = self.scene.mechanics
            wp.launch(self.kernels["exclusion"], self.pairs.count,
                      [x, cyl.bead0, cyl.bead1, self.pairs.pairs, wp.float64(mech.volume_k),
                       wp.float64(mech.volume_regularization), wp.float64(mech.volume_cutoff), wf],
                      [forces, e, self.slot["volume_exclusion"]], device=dev)
        for term, group in (("linkers", st.linkers), ("motors", st.motors)):
            if term in active:
                wp.launch(self.kernels["springs"], group.count,
                          [x, cyl.bead0, cyl.bead1, group.end_cyl, group.end_frac, group.stiffness,
                           group.rest_length, wf], [forces, e, self.slot[term]], device=dev)
        if "boundary" in active:
            wp.launch(self.kernels["boundary"], st.beads.count, [x, *self._boundary, wf], [forces, e, self.slot["boundary"]],
                      device=dev)
        if "external" in active:
            ld = st.loads
            wp.launch(self.kernels["external"], ld.count, [x, ld.bead, ld.force, ld.reference, wf],
                      [forces, e, self.slot["external"]], device=dev)

    def energies(self, stats: np.ndarray) -> dict[str, float]:
        """Energy per present term plus "total" (pN·nm) from a host copy of the stats buffer."""
        out = {t: float(stats[self.slot[t]: self.slot[t] + BINS].sum()) for t in self.terms}
        out["total"] = float(sum(out.values()))
        return out

    def evaluate(self, with_forces: bool = True) -> tuple[dict[str, float], np.ndarray | None]:
        """Energy per term and the (beads, 3) forces at the state's current positions (pinned beads
        included, unmasked)."""
        st = self.state
        self.refresh_neighbors(st.beads.x)
        forces = wp.zeros(st.beads.capacity, dtype=st.vec3, device=st.device)
        self.stats.zero_()
        self.launch(st.beads.x, forces, with_forces)
        energy = self.energies(self.stats.numpy())
        return energy, (forces.numpy()[: st.beads.count].astype(np.float64) if with_forces else None)

    def load_forces(self) -> wp.array:
        """Per-bead force (device array, pN) of every present term but the filament backbone (stretching,
        bending): the load that boundaries, neighbours, springs and external forces put on each bead. The
        array is reused by the next call."""
        st = self.state
        if self.pairs is not None and self.pairs.stale_after(0.0):  # the minimizer's list is usually still good
            self.refresh_neighbors(st.beads.x)
        if self._load is None or self._load.shape[0] != st.beads.capacity:  # kept between windows
            self._load = wp.zeros(st.beads.capacity, dtype=st.vec3, device=st.device)
        else:
            self._load.zero_()
        self.stats.zero_()
        self.launch(st.beads.x, self._load, True, tuple(t for t in TERMS if t not in ("stretching", "bending")))
        return self._load

    # ----------------------------------------------------------------------------------------------
    def minimize(self, settings: MinimizerSettings, trace: bool = False) -> MinimizeResult:
        """Relax the state's bead positions in place with ``settings.method`` (see the module
        docstring). Whatever happens, the state keeps the last accepted positions."""
        if settings.method not in MINIMIZER_METHODS or settings.history < 1:
            raise ValueError(f"minimizer method must be one of {MINIMIZER_METHODS} with history >= 1 "
                             f"(got {settings.method!r}, history {settings.history})")
        search = _LineSearch(self, settings)
        if search.converged:
            return search.result(trace)
        try:
            if settings.method == "lbfgs":
                self._lbfgs(search)
            else:
                self._conjugate_gradient(search)
        finally:
            search.keep_positions()
        return search.result(trace)

    def _conjugate_gradient(self, search: _LineSearch) -> None:
        """Polak–Ribière conjugate gradient: p ← f + β p, β = max(0, (f·f − f·f_old) / f_old·f_old),
        restarted along the force when p stops being a descent direction or a search fails."""
        settings = search.settings
        search.steepest_direction()
        fp, steepest = search.ff, True
        while search.more():
            if not search.line_search(fp, settings.armijo, quasi_newton=False):
                if steepest:
                    search.reason = "line search found no lower energy along the force"
                    return
                search.steepest_direction()
                fp, steepest = search.ff, True
                search.step_cap = settings.max_step
                continue
            search.secant_refinement(fp)
            ff_old = search.ff
            reduced = search.accept()
            if search.converged:
                return
            ff_new, f_dot_old, f_dot_p = reduced[3], reduced[4], reduced[5]
            beta = max(0.0, (ff_new - f_dot_old) / ff_old) if ff_old > 0.0 else 0.0
            fp = ff_new + beta * f_dot_p
            if fp <= 0.0:
                beta, fp = 0.0, ff_new
            steepest = beta == 0.0
            search.direction(beta)

    def _lbfgs(self, search: _LineSearch) -> None:
        """Limited-memory BFGS (Nocedal & Wright, Algorithm 7.4) with the ``history`` most recent pairs
        s = Δx, y = Δ(−f). The pairs live on the device; the two-loop recursion runs on the host from
        their inner products (``lbfgs_coefficients``), which one fused launch per iteration reduces,
        and one launch forms p = −H∇E. The search starts at the unit quasi-Newton step (capped so that
        no bead moves more than ``max_displacement``); a pair with s·y ≤ 0 is not stored; a failed
        search drops the history and retries along the force."""
        settings, st = search.settings, self.state
        m, bins = settings.history, HISTORY_BINS
        s_hist = wp.zeros((m, st.beads.capacity), dtype=st.vec3, device=st.device)
        y_hist = wp.zeros_like(s_hist)
        dots = wp.zeros(5 * m * bins, dtype=wp.float64, device=st.device)
        coefficients = wp.zeros(2 * m + 1, dtype=wp.float64, device=st.device)
        # written on the host each iteration: on the CPU the device buffer itself, else a pinned staging copy
        on_cpu = wp.get_device(st.device).is_cpu
        staging = coefficients if on_cpu else wp.zeros(2 * m + 1, dtype=wp.float64, device="cpu", pinned=True)
        staged = staging.numpy()
        sy, yy = np.zeros((m, m)), np.zeros((m, m))
        s_f, y_f = np.zeros(m), np.zeros(m)  # s_j·f, y_j·f at the current positions
        order: list[int] = []  # slots of the stored pairs, oldest first
        used = 0  # slots written so far
        while search.more():
            c, fp = lbfgs_coefficients(order, sy, yy, s_f, y_f, search.ff, m)
            if fp <= 0.0:  # not a descent direction: start again from the force
                order.clear()
                c, fp = lbfgs_coefficients(order, sy, yy, s_f, y_f, search.ff, m)
            staged[:] = c  # no allocation in the loop (the previous copy ended with the last host read)
            if not on_cpu:
                wp.copy(coefficients, staging)
            search.stats[: 2 + BINS].zero_()
            wp.launch(self.kernels["lbfgs_direction"], st.beads.count,
                      [search.f, s_hist, y_hist, coefficients, used], [search.p, search.stats, 2], device=st.device)
            wp.launch(km.fold_max, 1, [search.stats, 2, 0], device=st.device)
            quasi_newton = bool(order)
            # a step that does not lower the energy (one below the positions' resolution) counts as failed
            found = search.line_search(fp, LBFGS_ARMIJO, quasi_newton)
            if not found or search.trial["total"] >= search.energy["total"]:
                if not quasi_newton:
                    search.reason = "line search found no lower energy along the force"
                    return
                order.clear()
                search.step_cap = settings.max_step
                continue
            slot = next(j for j in range(m) if j not in order) if len(order) < m else order.pop(0)
            used = max(used, slot + 1)  # slots fill from 0: the ones past this were never written
            dots.zero_()
            wp.launch(self.kernels["lbfgs_history"], st.beads.count,
                      [search.x_trial, search.x, search.f_trial, search.f, slot, used, s_hist, y_hist],
                      [dots, bins], device=st.device)
            h = np.zeros((m, 5))  # per slot: s_j·f, y_j·f, s·y_j, y·y_j, s_j·y
            h[:used] = dots.numpy()[: 5 * used * bins].reshape(used, 5, bins).sum(axis=2)
            if h[slot, 2] > 0.0:  # curvature condition s·y > 0 keeps H positive definite
                sy[slot, :], sy[:, slot] = h[:, 2], h[:, 4]
                yy[slot, :] = yy[:, slot] = h[:, 3]
                order.append(slot)
            s_f, y_f = h[:, 0], h[:, 1]
            search.accept()
            if search.converged:
                return


HISTORY_BINS = 32
"""Bins per L-BFGS inner product (kernels/minimizer.py lbfgs_history): 5 · history blocks are read per
iteration, so fewer bins than the energies' keep that read small."""

LBFGS_ARMIJO = 1.0e-4
"""Sufficient-decrease factor of the L-BFGS search (Nocedal & Wright's usual c1); the scene's ``armijo``
is the conjugate-gradient search's."""


def lbfgs_coefficients(order: list[int], sy: np.ndarray, yy: np.ndarray, s_f: np.ndarray, y_f: np.ndarray,
                       ff: float, memory: int) -> tuple[np.ndarray, float]:
    """The L-BFGS direction p = −H∇E = γ f + Σ_j (a_j s_j + b_j y_j) from inner products only.

    The two-loop recursion (Nocedal & Wright, Algorithm 7.4) with q = ∇E = −f, written for vectors
    kept as combinations of f, s_j and y_j: ``sy[i, j]`` = s_i·y_j, ``yy[i, j]`` = y_i·y_j, ``s_f[j]`` =
    s_j·f, ``y_f[j]`` = y_j·f, ``ff`` = f·f, ``order`` the stored slots oldest first, γ = s·y / y·y of
    the newest pair. Returns ([γ, a_0, b_0, a_1, b_1, ...] (2·memory + 1,), f·p); with no pairs, p = f.
    """
    c = np.zeros(2 * memory + 1)
    if not order:
        c[0] = 1.0
        return c, ff
    alpha: dict[int, float] = {}
    for i in reversed(order):  # q ← q − α_i y_i, α_i = ρ_i s_i·q
        alpha[i] = (-s_f[i] - sum(a * sy[i, j] for j, a in alpha.items())) / sy[i, i]
    newest = order[-1]
    gamma = sy[newest, newest] / yy[newest, newest]
    s_coef: dict[int, float] = {}
    for i in order:  # r ← r + (α_i − β_i) s_i, β_i = ρ_i y_i·r, from r = γ q
        y_q = -y_f[i] - sum(alpha[j] * yy[i, j] for j in order)
        y_r = gamma * y_q + sum(cj * sy[j, i] for j, cj in s_coef.items())
        s_coef[i] = alpha[i] - y_r / sy[i, i]
    c[0] = gamma  # p = −r = γ f + γ Σ α_j y_j − Σ (α_j − β_j) s_j
    for j in order:
        c[1 + 2 * j] = -s_coef[j]
        c[2 + 2 * j] = gamma * alpha[j]
    fp = gamma * ff + sum(c[1 + 2 * j] * s_f[j] + c[2 + 2 * j] * y_f[j] for j in order)
    return c, fp


class _LineSearch:
    """The buffers and the backtracking (Armijo) line search that both minimizers share.

    Holds the positions x and forces f of the last accepted point, the trial point's, and the search
    direction p, all on the device. Each trial evaluates energies and forces and reads the force
    field's stats buffer once: (max |p|, λ, max |f|, Σ f·f, Σ f·f_old, Σ f·p) and the energies.
    """

    def __init__(self, field: ForceField, settings: MinimizerSettings):
        self.field, self.settings = field, settings
        st = field.state
        self.n, self.device, self.scalar = st.beads.count, st.device, st.scalar
        self.x = st.beads.x
        self.x_trial, self.x_alt = wp.zeros_like(self.x), wp.zeros_like(self.x)
        self.f, self.f_trial, self.f_alt = (wp.zeros_like(self.x) for _ in range(3))
        self.p = wp.zeros_like(self.x)
        self.stats = field.stats
        self.rest = self.stats[2 + BINS:]  # energies and force reductions; max |p| and λ stay for the trials
        field.refresh_neighbors(self.x)
        self.rebuilds_at_start = field.neighbor_rebuilds  # rebuilds during the iterations are reported
        reduced, self.energy = self.evaluate_at(self.x, self.f)
        self.before = dict(self.energy)
        self.max_f, self.ff = reduced[2], reduced[3]
        self.trace = [self.energy["total"]]
        self.iterations = 0
        self.step_cap = settings.max_step  # a search starts at min(step_cap, max_displacement / max|p|)
        self.converged = self.max_f < settings.force_tolerance
        self.reason = "converged" if self.converged else ""

    def evaluate_at(self, positions: wp.array, out: wp.array) -> tuple[tuple, dict[str, float]]:
        """Energies and forces at ``positions`` into ``out``: ((max |p|, λ, max |f|, Σ f·f, Σ f·f_old,
        Σ f·p), energy per term); raises MinimizationError on a NaN or infinity."""
        field = self.field
        self.rest.zero_()
        out.zero_()
        field.launch(positions, out, True)
        wp.launch(field.kernels["finish"], self.n, [out, field.state.beads.free, self.f, self.p],
                  [self.stats, field.stat], device=self.device)
        host = self.stats.numpy()
        energy = field.energies(host)
        blocks = host[field.stat: field.stat + 4 * BINS].reshape(4, BINS)
        reduced = (host[0], host[1], blocks[0].max(), blocks[1].sum(), blocks[2].sum(), blocks[3].sum())
        if not (math.isfinite(energy["total"]) and math.isfinite(reduced[3])):
            bad = [t for t in field.terms if not math.isfinite(energy[t])] or ["forces"]
            raise MinimizationError(
                f"the {', '.join(bad)} became NaN or infinite during minimization; look for coincident "
                "beads, zero-length cylinders or constants far outside their usual range"
            )
        return reduced, energy

    def more(self) -> bool:
        """Whether to iterate again; if so, refreshes the neighbour list when beads may have moved too far."""
        if self.converged or self.iterations >= self.settings.max_iterations:
            return False
        pairs = self.field.pairs
        if pairs is not None and pairs.stale_after(self.settings.max_displacement):
            self.field.refresh_neighbors(self.x)
        return True

    def direction(self, beta: float) -> None:
        """p ← f + β p, with max |p| folded into stats[0] on the device."""
        self.stats[: 2 + BINS].zero_()
        wp.launch(self.field.kernels["direction"], self.n, [self.f, self.scalar(beta)], [self.p, self.stats, 2],
                  device=self.device)
        wp.launch(km.fold_max, 1, [self.stats, 2, 0], device=self.device)

    def steepest_direction(self) -> None:
        self.direction(0.0)

    def trial_step(self, cap: float, factor: float, out: wp.array) -> None:
        """out = x + λ p with λ = factor · min(cap, max_displacement / max|p|), λ kept in stats[1]."""
        wp.launch(self.field.kernels["trial"], self.n,
                  [self.x, self.p, wp.float64(cap), wp.float64(self.settings.max_displacement), wp.float64(factor)],
                  [out, self.stats], device=self.device)

    def line_search(self, fp: float, armijo: float, quasi_newton: bool) -> bool:
        """Backtrack from λ = min(cap, max_displacement / max|p|) until E(x + λp) ≤ E − armijo·λ·f·p; the cap
        is 1 (the quasi-Newton step) or twice the last accepted λ. False if λ falls below ``min_step``."""
        settings = self.settings
        cap = 1.0 if quasi_newton else self.step_cap
        factor = 1.0
        while True:
            self.trial_step(cap, factor, self.x_trial)
            self.reduced, self.trial = self.evaluate_at(self.x_trial, self.f_trial)
            lam = self.reduced[1]
            if self.trial["total"] <= self.energy["total"] - armijo * lam * fp:
                return True
            factor *= settings.backtrack
            if lam * settings.backtrack < settings.min_step:
                return False

    def secant_refinement(self, fp: float) -> None:
        """One secant step on dE/dλ = −f·p (exact for a quadratic energy) after an accepted trial, kept only
        where it lowers the energy further: it keeps conjugate gradients conjugate."""
        settings = self.settings
        lam = self.reduced[1]
        g0, g1 = -fp, -self.reduced[5]
        if g1 <= g0:
            return
        lam_star = min(lam * g0 / (g0 - g1), 4.0 * lam, settings.max_step,
                       settings.max_displacement / max(self.reduced[0], 1e-300))
        if abs(lam_star - lam) <= 0.2 * lam:
            return
        self.trial_step(lam_star, 1.0, self.x_alt)
        reduced_alt, alt = self.evaluate_at(self.x_alt, self.f_alt)
        if alt["total"] < self.trial["total"]:
            self.x_trial, self.x_alt = self.x_alt, self.x_trial
            self.f_trial, self.f_alt = self.f_alt, self.f_trial
            self.reduced, self.trial = reduced_alt, alt

    def accept(self) -> tuple:
        """Move to the trial point; returns its reductions."""
        lam, reduced = self.reduced[1], self.reduced
        self.iterations += 1
        self.step_cap = min(self.settings.max_step, 2.0 * lam)  # adapts λ to the network's stiffness
        if self.field.pairs is not None:
            self.field.pairs.moved_since_build += lam * reduced[0]
        self.x, self.x_trial = self.x_trial, self.x
        self.f, self.f_trial = self.f_trial, self.f
        self.energy = self.trial
        self.trace.append(self.energy["total"])
        self.max_f, self.ff = reduced[2], reduced[3]
        if self.max_f < self.settings.force_tolerance:
            self.converged, self.reason = True, "converged"
        return reduced

    def keep_positions(self) -> None:
        """Leave the last accepted positions in the state."""
        st = self.field.state
        if self.x is not st.beads.x:
            wp.copy(st.beads.x, self.x)

    def result(self, trace: bool) -> MinimizeResult:
        if not self.converged:
            self.reason = self.reason or f"reached max_iterations = {self.settings.max_iterations}"
            warnings.warn(
                f"minimization did not converge: {self.reason}; max force {self.max_f:.4g} pN > tolerance "
                f"{self.settings.force_tolerance:g} pN", ConvergenceWarning, stacklevel=4,
            )
        return MinimizeResult(self.converged, self.iterations, float(self.max_f), self.before, self.energy,
                              self.reason, self.field.neighbor_rebuilds - self.rebuilds_at_start,
                              self.trace if trace else [])
