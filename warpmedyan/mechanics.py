"""The force field a scene needs, and the conjugate-gradient minimizer that relaxes it.

Energies (pN·nm), per term:

- ``stretching``  ½ K (108/l0) (l − l0)² per cylinder                       (kernels/filament.py)
- ``bending``     K (108/l0') (1 − cos θ) per consecutive pair              (kernels/filament.py)
- ``volume_exclusion``  k ∬ dl_i dl_j / (r² + δ²)² per cylinder pair        (kernels/volume_exclusion.py)
- ``linkers``, ``motors``  ½ k (|P − Q| − r0)²                              (kernels/springs.py)
- ``boundary``    ε exp(−(d − a0)/λ) per bead and wall                      (kernels/boundary.py)
- ``external``    −F·(x − x_ref) per loaded bead                            (kernels/external.py)

Only the terms present in the scene are built and launched. The minimizer is Polak–Ribière conjugate
gradient with a backtracking (Armijo) line search whose step λ is capped so that no bead moves more
than ``max_displacement`` nm and that starts from twice the previous accepted step (at most
``max_step``); it converges when the largest force on a free bead is below
``force_tolerance`` pN. One small float64 buffer holds every reduction and is the only host read per
line-search trial. After an accepted Armijo step, one secant step on dE/dλ is tried, which makes the
search nearly exact on quadratic valleys, as conjugate gradients need.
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
from .scene import MAX_MONOMERS_PER_CYLINDER, MONOMER_LENGTH_NM, MinimizerSettings, Scene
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
            ("direction", km.update_direction), ("trial", km.trial_positions))}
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
        """Relax the state's bead positions in place; see the module docstring for the method."""
        st = self.state
        n, dev, s = st.beads.count, st.device, st.scalar
        x = st.beads.x
        x_trial = wp.zeros_like(x)
        x_alt = wp.zeros_like(x)
        f = wp.zeros_like(x)
        f_trial = wp.zeros_like(x)
        f_alt = wp.zeros_like(x)
        p = wp.zeros_like(x)
        free = st.beads.free
        stats, off = self.stats, self.stat
        rest = stats[2 + BINS:]  # energies and force reductions; max |p| and λ stay for the trial steps

        def folded(host):
            """(max |p|, λ, max |f|, Σ f·f, Σ f·f_old, Σ f·p) from a host copy of the stats."""
            blocks = host[off: off + 4 * BINS].reshape(4, BINS)
            return host[0], host[1], blocks[0].max(), blocks[1].sum(), blocks[2].sum(), blocks[3].sum()

        def new_direction(beta):
            stats[: 2 + BINS].zero_()
            wp.launch(self.kernels["direction"], n, [f, s(beta)], [p, stats, 2], device=dev)
            wp.launch(km.fold_max, 1, [stats, 2, 0], device=dev)

        def trial_step(cap, factor, out):
            """out = x + λ p with λ = factor · min(cap, max_displacement / max|p|), λ kept in stats[1]."""
            wp.launch(self.kernels["trial"], n,
                      [x, p, wp.float64(cap), wp.float64(settings.max_displacement), wp.float64(factor)],
                      [out, stats], device=dev)

        def evaluate_at(positions, out):
            rest.zero_()
            out.zero_()
            self.launch(positions, out, True)
            wp.launch(self.kernels["finish"], n, [out, free, f, p], [stats, off], device=dev)
            host = stats.numpy()
            energy = self.energies(host)
            reduced = folded(host)
            if not (math.isfinite(energy["total"]) and math.isfinite(reduced[3])):
                bad = [t for t in self.terms if not math.isfinite(energy[t])] or ["forces"]
                raise MinimizationError(
                    f"the {', '.join(bad)} became NaN or infinite during minimization; look for coincident "
                    "beads, zero-length cylinders or constants far outside their usual range"
                )
            return reduced, energy

        self.refresh_neighbors(x)
        reduced, energy = evaluate_at(x, f)
        before = dict(energy)
        _, _, max_f, ff, _, _ = reduced
        E, fp = energy["total"], ff
        energy_trace = [E] if trace else []
        rebuilds_at_start = self.neighbor_rebuilds
        new_direction(0.0)
        steepest = True
        iterations = 0
        step_cap = settings.max_step  # the line search starts at min(step_cap, max_displacement / max|p|)
        converged = max_f < settings.force_tolerance
        reason = "converged" if converged else ""
        try:  # whatever happens, the state keeps the last accepted positions
            while not converged and iterations < settings.max_iterations:
                if self.pairs is not None and self.pairs.stale_after(settings.max_displacement):
                    self.refresh_neighbors(x)
                factor, accepted = 1.0, False
                while True:
                    trial_step(step_cap, factor, x_trial)
                    reduced, trial = evaluate_at(x_trial, f_trial)
                    lam = reduced[1]
                    if trial["total"] <= E - settings.armijo * lam * fp:
                        accepted = True
                        break
                    factor *= settings.backtrack
                    if lam * settings.backtrack < settings.min_step:
                        break
                if not accepted:
                    if steepest:
                        reason = "line search found no lower energy along the force"
                        break
                    new_direction(0.0)
                    fp, steepest, step_cap = ff, True, settings.max_step
                    continue
                # one secant step on the directional derivative dE/dλ = −f·p (exact for a quadratic energy)
                # keeps conjugate gradients conjugate; taken only where it lowers the energy further
                g0, g1 = -fp, -reduced[5]
                if g1 > g0:
                    lam_star = min(lam * g0 / (g0 - g1), 4.0 * lam, settings.max_step,
                                   settings.max_displacement / max(reduced[0], 1e-300))
                    if abs(lam_star - lam) > 0.2 * lam:
                        trial_step(lam_star, 1.0, x_alt)
                        reduced_alt, alt = evaluate_at(x_alt, f_alt)
                        if alt["total"] < trial["total"]:
                            x_trial, x_alt = x_alt, x_trial
                            f_trial, f_alt = f_alt, f_trial
                            reduced, trial, lam = reduced_alt, alt, reduced_alt[1]
                iterations += 1
                # start the next search at twice this step: adapts λ to the network's stiffness
                step_cap = min(settings.max_step, 2.0 * lam)
                if self.pairs is not None:
                    self.pairs.moved_since_build += lam * reduced[0]
                x, x_trial = x_trial, x
                f, f_trial = f_trial, f
                E, energy = trial["total"], trial
                if trace:
                    energy_trace.append(E)
                _, _, max_f, ff_new, f_dot_old, f_dot_p = reduced
                if max_f < settings.force_tolerance:
                    converged, reason = True, "converged"
                    break
                beta = max(0.0, (ff_new - f_dot_old) / ff) if ff > 0.0 else 0.0
                fp = ff_new + beta * f_dot_p
                if fp <= 0.0:
                    beta, fp = 0.0, ff_new
                ff, steepest = ff_new, beta == 0.0
                new_direction(beta)
        finally:
            if x is not st.beads.x:
                wp.copy(st.beads.x, x)
        if not converged:
            reason = reason or f"reached max_iterations = {settings.max_iterations}"
            warnings.warn(
                f"minimization did not converge: {reason}; max force {max_f:.4g} pN > tolerance "
                f"{settings.force_tolerance:g} pN", ConvergenceWarning, stacklevel=3,
            )
        return MinimizeResult(converged, iterations, float(max_f), before, energy, reason,
                              self.neighbor_rebuilds - rebuilds_at_start, energy_trace)
