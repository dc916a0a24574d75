"""The force field a scene needs: its energy terms, evaluated over a :class:`State` for one network
or for a batch of replicas at once.

Energies (pN·nm), per term:

- ``stretching``  ½ K (108/l0) (l − l0)² per cylinder                       (kernels/filament.py)
- ``bending``     K (108/l0') (1 − cos θ) per consecutive pair              (kernels/filament.py)
- ``volume_exclusion``  k ∬ dl_i dl_j / (r² + δ²)² per cylinder pair in range (kernels/volume_exclusion.py)
- ``linkers``, ``motors``  ½ k (|P − Q| − r0)²                              (kernels/springs.py)
- ``boundary``    ε exp(−(d − a0)/λ) per bead and wall                      (kernels/boundary.py)
- ``external``    −F·(x − x_ref) per loaded bead                            (kernels/external.py)

Only the terms present in the state are launched. The minimizers that relax the field are in
warpmedyan/minimizer.py.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .copies import CopyTable
from .kernels import boundary as kb
from .kernels import external as ke
from .kernels import filament as kf
from .kernels import minimizer as km
from .kernels import neighbors as kn
from .kernels import springs as ks
from .kernels import volume_exclusion as kv
from .kernels.precision import for_precision
from .kernels.reduction import REDUCTION_BINS as BINS
from .launches import PatchedLaunches, block_lanes
from .neighbors import CandidatePairs
from .scene import MAX_MONOMERS_PER_CYLINDER, MONOMER_LENGTH_NM, MinimizerSettings, Scene
from .state import State

__all__ = ["ForceField", "TERMS"]

TERMS = ("stretching", "bending", "volume_exclusion", "linkers", "motors", "boundary", "external")

ENTITIES = ("beads", "cylinders", "linkers", "motors", "loads")
"""The entities whose rows the energy and force kernels bin by their row within the replica."""

COUNTED = ("beads", "cylinders", "filaments", "linkers", "motors", "loads")
"""The entities whose row counts the kernels read on the device (``ForceField.count``): they are launched
over their entity's capacity, so that a captured minimization stays valid while the counts change."""


class ForceField:
    """The energy terms present in a state, evaluated for ``replicas`` networks held in one state.

    Every bead belongs to the replica ``replica[bead]`` (all 0 for one network; a batch sets them with
    :meth:`set_replicas`). Reductions are per replica: ``stats`` holds, per replica, one block of BINS
    entries per term's energy and the blocks max |f|, Σ f·f, Σ f·f_old, Σ f·p; ``pstats`` the max |p|
    block of the search direction. :meth:`fold` reduces them into ``summary``, (replicas, WIDTH) float64
    with the columns ENERGY (one per term, in TERMS order), MAX_F, FF, FF_OLD, FP, MAX_P and LAMBDA.
    """

    MAX_F, FF, FF_OLD, FP, MAX_P, LAMBDA = range(len(TERMS), len(TERMS) + 6)
    WIDTH = len(TERMS) + 6

    def __init__(self, scene: Scene, state: State, replicas: int = 1):
        self.scene = scene
        self.state = state
        self.replicas = int(replicas)
        self.pairs = None
        self._load = None
        self.launches = PatchedLaunches(state.device)  # the minimizer's launches, replayed
        self.replica = wp.zeros(state.beads.capacity, dtype=wp.int32, device=state.device)
        self._first = wp.zeros((len(ENTITIES), self.replicas), dtype=wp.int32, device=state.device)
        self.first = {name: self._first[k] for k, name in enumerate(ENTITIES)}  # views: one upload for all
        self._fills = CopyTable(state.device)
        self.refresh_terms()
        self.slot = {t: i * BINS for i, t in enumerate(TERMS)}
        self.stat = len(TERMS) * BINS  # blocks of max|f|, Σf·f, Σf·f_old, Σf·p
        self.stride = self.stat + 4 * BINS
        dev = state.device
        self.stats = wp.zeros(self.replicas * self.stride, dtype=wp.float64, device=dev)
        self.pstats = wp.zeros(self.replicas * BINS, dtype=wp.float64, device=dev)
        self.summary = wp.zeros(self.replicas * self.WIDTH, dtype=wp.float64, device=dev)
        self.neighbor_rebuilds = 0
        self.uploads: dict = {}  # small host-written arrays of the minimizers (warpmedyan/minimizer.py)
        self.buffers: dict[str, wp.array] = {}  # the minimizers' work arrays, kept between minimizations
        self.graph = None  # the last captured L-BFGS graph and what it was captured for (warpmedyan/minimizer.py)
        self.graph_captures = 0
        self.counts = wp.zeros(len(COUNTED), dtype=wp.int32, device=state.device)
        self.count = {name: self.counts[k: k + 1] for k, name in enumerate(COUNTED)}
        self._synced_counts = None
        s = state.scalar
        self.kernels = {name: for_precision(kernel, s) for name, kernel in (
            ("filament", kf.filament_forces), ("exclusion", kv.exclusion_forces), ("springs", ks.spring_forces),
            ("boundary", kb.boundary_forces), ("external", ke.external_forces), ("finish", km.finish_forces),
            ("direction", km.update_direction), ("trial", km.trial_positions), ("step", km.step_positions),
            ("take", km.take_where), ("lbfgs_history", km.lbfgs_history), ("lbfgs_direction", km.lbfgs_direction),
            ("accept", km.accept_trial), ("prune", kn.prune_pairs), ("set_reference", kn.set_reference))}
        self._set_constants()

    def _set_constants(self) -> None:
        """The filament and boundary constants of the scene, as the kernels take them."""
        s, mech, b = self.state.scalar, self.scene.mechanics, self.scene.boundary
        self._filament_constants = [s(mech.stretching_k), s(mech.bending_k), s(MONOMER_LENGTH_NM),
                                    s(MONOMER_LENGTH_NM * MAX_MONOMERS_PER_CYLINDER)]
        # the boundary's as boundary_forces takes them (and the preconditioner's boundary_blocks)
        self.boundary_constants = [int(b.shape_code), wp.vec3d(*b.extent), wp.float64(b.radius),
                                   wp.float64(b.repulsion), wp.float64(b.screening_length), wp.float64(b.shift)]

    def set_scene(self, scene: Scene) -> None:
        """Evaluate ``scene``'s mechanics and boundary from now on (a variant of the scene the state was
        made for, e.g. a benchmark's other volume_range): its constants; the L-BFGS graph captured again
        (its launches hold the old values); the candidate list, if any, rebuilt for the new cutoff and
        range when next used (and laid out again for a batch)."""
        self.scene = scene
        self._set_constants()
        self.graph = None
        mech = scene.mechanics
        if self.pairs is not None and (self.pairs.cutoff, self.pairs.reach) != (mech.volume_cutoff, mech.volume_range):
            self.pairs.cutoff, self.pairs.reach = float(mech.volume_cutoff), float(mech.volume_range)
            if self.replicas > 1:
                self.pairs.lay_out(self.replicas, scene.boundary.extent)
        self.refresh_terms()

    def set_replicas(self, first: dict[str, list[int]]) -> None:
        """Per entity of ENTITIES, the first row of each replica ((replicas,) ints: the rows of a
        replica are consecutive, the beads' up to the bead count); sets ``replica`` of every bead."""
        st = self.state
        starts = list(first["beads"]) + [st.beads.count]
        if len(starts) != self.replicas + 1 or any(b < a for a, b in zip(starts, starts[1:])):
            raise ValueError(f"set_replicas needs {self.replicas} increasing first bead rows, got {first['beads']}")
        if self.replica.shape[0] < st.beads.capacity:
            self.replica = wp.zeros(st.beads.capacity, dtype=wp.int32, device=st.device)
        for r in range(self.replicas):
            self._fills.fill(self.replica, starts[r + 1] - starts[r], r, dst_row=starts[r])
        self._fills.launch()
        self._first.assign(np.asarray([first[name] for name in ENTITIES], dtype=np.int32))

    def sync_counts(self) -> None:
        """Copy the state's row counts to ``counts`` on the device where they changed (:meth:`launch`
        does, outside a graph capture; a minimization does before it captures)."""
        counts = tuple(getattr(self.state, name).count for name in COUNTED)
        if counts != self._synced_counts:
            self.counts.assign(np.array(counts, dtype=np.int32))
            self._synced_counts = counts

    def buffer(self, name: str, shape: tuple[int, ...], dtype) -> wp.array:
        """The work array ``name`` of a minimizer, kept between minimizations while its shape and type
        stay the same (so that a captured graph that uses it stays valid); its contents are the last
        user's, zeros when new."""
        shape = tuple(int(k) for k in shape)
        array = self.buffers.get(name)
        if array is None or array.shape != shape or array.dtype != dtype:
            array = self.buffers[name] = wp.zeros(shape, dtype=dtype, device=self.state.device)
        return array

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
            self.pairs = CandidatePairs(st.device, mech.volume_cutoff, mech.volume_range)
            if self.replicas > 1:
                self.pairs.lay_out(self.replicas, self.scene.boundary.extent)
        if self.pairs is not None:  # cylinders may have been added, removed or renumbered
            self.pairs.mark_changed()

    def _cover_beads(self) -> None:
        """Keep one network's replica index (all 0) as long as the bead arrays, which chemistry grows."""
        st = self.state
        if self.replicas == 1 and self.replica.shape[0] < st.beads.capacity:
            self.replica = wp.zeros(st.beads.capacity, dtype=wp.int32, device=st.device)

    # ----------------------------------------------------------------------------------------------
    def refresh_neighbors(self, x: wp.array) -> None:
        """Rebuild the volume-exclusion candidate list at positions ``x``."""
        self._cover_beads()
        if self.pairs is not None:
            self.pairs.build(x, self.state.cylinders, self.replica)
            self.neighbor_rebuilds += 1

    def prepare_neighbors(self, x: wp.array, displacement: float, check: bool = False) -> None:
        """Make the candidate list complete at positions ``x`` and for further moves of up to
        ``displacement`` nm: checked (:meth:`CandidatePairs.verify`) where chemistry may have changed the
        cylinders, or always with ``check`` (positions may have been written since it was last used), and
        rebuilt only if it could miss a pair."""
        self._cover_beads()
        if self.pairs is None:
            return
        if check:
            self.pairs.mark_changed()
        self.pairs.verify(x, self.state.cylinders, self.replica)
        if self.pairs.stale_after(displacement):
            self.refresh_neighbors(x)

    def launch(self, x: wp.array, forces: wp.array, with_forces: bool, terms: tuple[str, ...] | None = None,
               pruned: bool = False) -> None:
        """Accumulate the energy of every present term (or of those of ``terms`` present) into the stats
        buffer and, if asked, its forces into ``forces`` (which must be zeroed by the caller). The kernels
        run over the capacities and read the row counts from ``counts``, synced here unless a graph is
        being captured (:meth:`sync_counts`). ``pruned``: volume exclusion over the candidate list's
        active list (:meth:`prune_pairs`, which must hold every pair within reach of ``x``)."""
        st, wf = self.state, int(with_forces)
        self._cover_beads()
        if not self.launches.capturing:  # inside a capture the counts were synced before it began
            self.sync_counts()
        cyl = st.cylinders
        out = lambda entity: [self.stats, self.replica, self.first[entity], self.stride]  # noqa: E731
        present = self.terms if terms is None else tuple(t for t in self.terms if t in terms)
        if "stretching" in present:
            self.launches(self.kernels["filament"], cyl.capacity,
                          [self.count["cylinders"], x, cyl.bead0, cyl.bead1, cyl.monomers, cyl.next,
                           *self._filament_constants, wf],
                          [forces, *out("cylinders"), self.slot["stretching"], self.slot["bending"]])
        if "volume_exclusion" in present and self.pairs.count:
            mech = self.scene.mechanics
            rows, count = ((self.pairs.active, self.pairs.active_counter) if pruned
                           else (self.pairs.pairs, self.pairs.counter))
            self.launches(self.kernels["exclusion"], self.pairs.capacity,
                          [x, cyl.bead0, cyl.bead1, rows, count, wp.float64(mech.volume_k),
                           wp.float64(mech.volume_regularization), wp.float64(mech.volume_cutoff),
                           wp.float64(mech.volume_range), wf],
                          [forces, *out("cylinders"), self.slot["volume_exclusion"]])
        for term, group in (("linkers", st.linkers), ("motors", st.motors)):
            if term in present:
                self.launches(self.kernels["springs"], group.capacity,
                              [self.count[term], x, cyl.bead0, cyl.bead1, group.end_cyl, group.end_frac,
                               group.stiffness, group.rest_length, wf], [forces, *out(term), self.slot[term]])
        if "boundary" in present:
            self.launches(self.kernels["boundary"], st.beads.capacity,
                          [self.count["beads"], x, *self.boundary_constants, wf],
                          [forces, *out("beads"), self.slot["boundary"]])
        if "external" in present:
            ld = st.loads
            self.launches(self.kernels["external"], ld.capacity,
                          [self.count["loads"], x, ld.bead, ld.force, ld.reference, wf],
                          [forces, *out("loads"), self.slot["external"]])

    def prune_pairs(self, x: wp.array, margin: float) -> None:
        """Refill the candidate list's active list (warpmedyan/neighbors.py) with its pairs within the
        cutoff and range plus ``margin`` nm at positions ``x``, in a conditional branch taken where
        ``active_due`` is set (by kernels/minimizer.py lbfgs_next, where a bead may have moved too far since
        the last prune): inside a captured graph, or on the CPU, which reads the condition without waiting
        for anything."""
        pairs, cyl, mech = self.pairs, self.state.cylinders, self.scene.mechanics

        def refill():
            self.launches(self.kernels["prune"], pairs.capacity,
                          [x, cyl.bead0, cyl.bead1, pairs.pairs, pairs.counter,
                           wp.float64(mech.volume_cutoff + margin), wp.float64(mech.volume_range + margin)],
                          [pairs.active, pairs.active_counter])
            self.launches(self.kernels["set_reference"], self.state.beads.capacity, [self.count["beads"], x],
                          [pairs.active_reference])
        wp.capture_if(pairs.active_due, refill)

    def fold(self) -> None:
        """Fold the bins of ``stats`` into ``summary``: per replica the term energies and max |f|, Σ f·f,
        Σ f·f_old, Σ f·p (max |p| and λ are left as they are)."""
        lanes = block_lanes(self.state.device)
        self.launches(km.fold_blocks, (self.replicas, len(TERMS) + 4, lanes),
                      [self.stats, self.stride, len(TERMS), 0, self.WIDTH], [self.summary], block_dim=lanes)

    def read_summary(self) -> np.ndarray:
        """A host copy of ``summary``, (replicas, WIDTH)."""
        return self.summary.numpy().reshape(self.replicas, self.WIDTH).copy()  # on the CPU numpy() is a view

    def totals(self, summary: np.ndarray) -> np.ndarray:
        """(replicas,) total energy (pN·nm): the present terms summed in TERMS order."""
        total = np.zeros(self.replicas)
        for t in self.terms:
            total = total + summary[:, TERMS.index(t)]
        return total

    def energies(self, summary: np.ndarray, replica: int = 0, terms: tuple[str, ...] | None = None) -> dict[str, float]:
        """Energy per present term (or per term of ``terms``) plus "total" (pN·nm) of one replica."""
        out = {t: float(summary[replica, TERMS.index(t)]) for t in (self.terms if terms is None else terms)}
        out["total"] = float(sum(out.values()))
        return out

    def evaluate(self, with_forces: bool = True) -> tuple[dict[str, float], np.ndarray | None]:
        """Energy per term and the (beads, 3) forces at the state's current positions (pinned beads
        included, unmasked); for a batch, the energies are replica 0's."""
        st = self.state
        self.refresh_neighbors(st.beads.x)
        forces = wp.zeros(st.beads.capacity, dtype=st.vec3, device=st.device)
        self.stats.zero_()
        self.launch(st.beads.x, forces, with_forces)
        self.fold()
        energy = self.energies(self.read_summary())
        return energy, (forces.numpy()[: st.beads.count].astype(np.float64) if with_forces else None)

    def load_forces(self) -> wp.array:
        """Per-bead force (device array, pN) of every present term but the filament backbone (stretching,
        bending): the load that boundaries, neighbours, springs and external forces put on each bead. The
        array is reused by the next call."""
        st = self.state
        self.prepare_neighbors(st.beads.x, 0.0)  # the minimizer's list is usually still good
        if self._load is None or self._load.shape[0] != st.beads.capacity:  # kept between windows
            self._load = wp.zeros(st.beads.capacity, dtype=st.vec3, device=st.device)
        else:
            self._load.zero_()
        self.stats.zero_()
        self.launch(st.beads.x, self._load, True, tuple(t for t in TERMS if t not in ("stretching", "bending")))
        return self._load

    def minimize(self, settings: MinimizerSettings, trace: bool = False):
        """Relax the bead positions in place (warpmedyan/minimizer.py); the result of one network."""
        from .minimizer import minimize

        return minimize(self, settings, trace)[0]
