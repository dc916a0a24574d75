"""The filament preconditioner of the device L-BFGS (``[minimizer] preconditioner = "contacts"``, the default,
or ``"filament"``).

Unpreconditioned L-BFGS scales its steps by γ = s·y / y·y, set by the stiffest modes: the stretching
of short cylinders (K·108/l0 reaches thousands of pN/nm) and the bending of the short cylinders at
growing ends. Along the soft modes, filaments that slide or turn as a whole under motors and linkers, it
then creeps at a fraction of a nm per iteration, which took 300–700 iterations per window on the
paper's scenes. With the initial inverse Hessian H0 = P⁻¹ instead, P the Hessian (made positive
semidefinite) of each filament's stretching and bending and of the spring ends on it, plus μ I
(kernels/preconditioner.py), the stiff modes of every filament are solved for exactly and the soft ones
see stiffness μ. With ``"contacts"`` P also holds each volume-exclusion contact as a spring along the
pair's separation, of the pair energy's curvature there: in a contracted network, where filaments press
on one another, a P without them sends beads into their neighbours at λ = 1 and the searches backtrack.

P is built at the start of a minimization and again every ``preconditioner_refresh`` iterations (and
after a failed search), only for the replicas that need it, inside the captured graph; a solve with it
is one thread per filament walking its chain.
"""

from __future__ import annotations

import math

import warp as wp

from .kernels import minimizer as km
from .kernels import preconditioner as kp
from .kernels.precision import for_precision
from .kernels.reduction import HISTORY_BINS
from .launches import block_lanes
from .scene import MAX_MONOMERS_PER_CYLINDER, MONOMER_LENGTH_NM, MinimizerSettings

__all__ = ["CONTACT_FLOOR", "FilamentPreconditioner", "contact_range"]

CONTACT_FLOOR = 1.0e-3
"""Contacts whose stiffness cannot exceed this fraction of the shift μ are left out of P."""


def contact_range(volume_k: float, shift: float) -> float:
    """Closest approach (nm) beyond which no contact block reaches CONTACT_FLOOR · μ, so that a pair
    farther apart costs P nothing (with volume exclusion reaching to the 135 nm cutoff nearly every pair
    is one). The stiffest pair at closest approach d is two parallel full cylinders side by side, and
    its curvature is at most that of k L ∫ dz / (d² + z²)² = k L π / (2 d³) over the whole line:
    κ ≤ 6π k L / d⁵ (L = 108 nm; crossing axes give 6π k / (d⁴ sin θ), less wherever the crossing's
    overlap d / sin θ is shorter than L). Hence d_c = (6π k L / (CONTACT_FLOOR μ))^(1/5): 28 nm for the
    default k = 8.57 pN·nm³ and μ = 1 pN/nm."""
    length = MONOMER_LENGTH_NM * MAX_MONOMERS_PER_CYLINDER
    return (6.0 * math.pi * volume_k * length / (CONTACT_FLOOR * shift)) ** 0.2


class FilamentPreconditioner:
    """P and its factors for every bead of a force field's state (three (beads,) mat33d arrays, 216 bytes
    a bead), the solved vector ``solved`` (beads, vec3 of the run's precision) and the per-replica
    products of a solve, ``products`` (replicas · (m + 1) float64, replica-major: y_j·P⁻¹q, then f·P⁻¹q).
    All are the force field's kept buffers (``ForceField.buffer``)."""

    def __init__(self, field, settings: MinimizerSettings):
        st = field.state
        self.field, self.settings = field, settings
        cap = st.beads.capacity
        self.diag, self.lower1, self.lower2 = (field.buffer(f"preconditioner.{name}", (cap,), wp.mat33d)
                                               for name in ("diag", "lower1", "lower2"))
        self.solved = field.buffer("preconditioner.solved", (cap,), st.vec3)
        width = settings.history + 1
        self.dots = field.buffer("preconditioner.dots", (field.replicas * width * HISTORY_BINS,), wp.float64)
        self.products = field.buffer("preconditioner.products", (field.replicas * width,), wp.float64)
        s = st.scalar
        self.kernels = {name: for_precision(kernel, s) for name, kernel in (
            ("filament", kp.filament_blocks), ("springs", kp.spring_blocks), ("boundary", kp.boundary_blocks),
            ("contacts", kp.exclusion_blocks),
            ("factor", kp.factor_filaments), ("solve", kp.precondition))}
        mech = field.scene.mechanics
        self._filament_constants = [wp.float64(mech.stretching_k), wp.float64(mech.bending_k),
                                    wp.float64(MONOMER_LENGTH_NM),
                                    wp.float64(MONOMER_LENGTH_NM * MAX_MONOMERS_PER_CYLINDER)]
        reach = min(mech.volume_range, contact_range(mech.volume_k, settings.preconditioner_shift))
        self._contact_constants = [wp.float64(mech.volume_k), wp.float64(mech.volume_regularization),
                                   wp.float64(mech.volume_cutoff), wp.float64(reach)]

    def rebuild(self, x: wp.array, refresh: wp.array) -> None:
        """Assemble and factor P at positions ``x`` for the replicas r with refresh[r] = 1."""
        self.assemble(x, refresh)
        self.factor(refresh)

    def assemble(self, x: wp.array, refresh: wp.array) -> None:
        """The blocks of P at positions ``x`` (``diag``, ``lower1``, ``lower2``: A_kk, A_k,k−1, A_k,k−2 at
        bead k) for the replicas r with refresh[r] = 1."""
        field, st = self.field, self.field.state
        launch, cyl = field.launches, st.cylinders
        blocks = [self.diag, self.lower1, self.lower2]
        launch(kp.reset_blocks, st.beads.capacity,
               [field.count["beads"], refresh, field.replica, wp.float64(self.settings.preconditioner_shift)], blocks)
        launch(self.kernels["filament"], cyl.capacity,
               [field.count["cylinders"], x, cyl.bead0, cyl.bead1, cyl.monomers, cyl.next, *self._filament_constants,
                refresh, field.replica], blocks)
        for term, group in (("linkers", st.linkers), ("motors", st.motors)):
            if term in field.terms:
                launch(self.kernels["springs"], group.capacity,
                       [field.count[term], x, cyl.bead0, cyl.bead1, group.end_cyl, group.end_frac, group.stiffness,
                        group.rest_length, refresh, field.replica], blocks[:2])
        if "boundary" in field.terms:
            launch(self.kernels["boundary"], st.beads.capacity,
                   [field.count["beads"], x, *field.boundary_constants, refresh, field.replica], blocks[:1])
        pairs = field.pairs
        if self.settings.preconditioner == "contacts" and "volume_exclusion" in field.terms and pairs.count:
            launch(self.kernels["contacts"], pairs.capacity,
                   [x, cyl.bead0, cyl.bead1, pairs.pairs, pairs.counter, *self._contact_constants, refresh,
                    field.replica], blocks[:2])

    def factor(self, refresh: wp.array) -> None:
        """Factor the assembled blocks in place (block LDLᵀ per filament) for the replicas to refresh."""
        field, st = self.field, self.field.state
        launch, cyl, fil = field.launches, st.cylinders, st.filaments
        blocks = [self.diag, self.lower1, self.lower2]
        launch(self.kernels["factor"], fil.capacity,
               [field.count["filaments"], fil.pointed, fil.alive, cyl.bead0, cyl.bead1, cyl.next, st.beads.free,
                refresh, field.replica], blocks)

    def solve(self, forces: wp.array, y: wp.array, coefficients: wp.array, renew: wp.array) -> None:
        """``solved`` = P⁻¹q, q = −f − Σ_j α_j y_j, on the replicas with renew[r] = 1, and ``products``."""
        field, st = self.field, self.field.state
        launch, cyl, fil = field.launches, st.cylinders, st.filaments
        width = self.settings.history + 1
        self.dots.zero_()
        launch(self.kernels["solve"], fil.capacity,
               [field.count["filaments"], forces, y, coefficients, renew, fil.pointed, fil.barbed, fil.alive,
                cyl.bead0, cyl.bead1, cyl.next, cyl.prev, field.replica, field.first["beads"], self.diag, self.lower1,
                self.lower2], [self.solved, self.dots])
        lanes = block_lanes(st.device)
        launch(km.fold_history_blocks, (field.replicas, width, lanes), [self.dots, width * HISTORY_BINS, -1, 0, width],
               [self.products], block_dim=lanes)
