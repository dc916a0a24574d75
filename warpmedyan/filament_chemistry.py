"""Host side of the filament-end chemistry: the device pool the NRM kernel edits, its capacity, the
per-window assignment of ends to compartments, compaction of removed rows, and ratchet factors.

Per window: :meth:`FilamentChemistry.prepare` (ends → compartments, weights from scratch), the engine's
launches (each preceded by :meth:`before_launch`, which keeps spare rows, and followed by
:meth:`after_launch`, which reads the live counts back), then :meth:`compact` if anything was removed.
The kernels and the weight formulas are in kernels/filament_chemistry.py.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import warp as wp

from .copies import CopyTable, Scratch
from .kernels import filament_chemistry as kfc
from .launches import PatchedLaunches
from .scene import MAX_MONOMERS_PER_CYLINDER, MONOMER_LENGTH_NM, Boundary
from .state import State, array_layout

if TYPE_CHECKING:  # the grid's module builds engines that use this one
    from .chemistry import CompartmentGrid

__all__ = ["FilamentChemistry", "empty_pool"]

SPARE_ROWS = 64
"""Rows kept free before each launch (beyond 1/8 of the live count); a launch that still runs out stops
early and is continued after the arrays grow."""


class FilamentChemistry:
    """The filament pool of one state on its device."""

    def __init__(self, state: State, grid: CompartmentGrid, boundary: Boundary):
        self.state, self.grid, self.boundary = state, grid, boundary
        dev = state.device
        fil = state.filaments
        next_ident = int(fil.host("ident").max()) + 1 if fil.count else 0
        self.counters = wp.array([state.beads.count, state.cylinders.count, fil.count, 0, 0, next_ident],
                                 dtype=wp.int32, device=dev)
        self._removed = 0
        self._scratch = Scratch(dev)
        self._launches = PatchedLaunches(dev)
        self._copies = CopyTable(dev)
        self.end_head = wp.full(2 * grid.count, -1, dtype=wp.int32, device=dev)
        self.weights = wp.zeros(kfc.KINDS * grid.count, dtype=wp.float64, device=dev)
        self.home = wp.array(grid.home(), dtype=wp.int32, device=dev)
        points, self.can_nucleate = grid.interior_points(boundary, boundary.shift + 2.0 * MONOMER_LENGTH_NM)
        self.nucleation_point = wp.array(points, dtype=wp.vec3d, device=dev)
        self._pool_layout = None
        self.pool = self._struct()

    def rebuild_pool(self) -> None:
        """Point the device pool at the state's current arrays (after they were replaced or grown)."""
        self._pool_layout = None
        self.pool = self._struct()

    def _struct(self) -> kfc.FilamentPool:
        """The device pool over the state's current arrays. Filling a Warp struct costs several µs a
        field (about 0.3 ms for this one, on the host, per call), so the pool is built anew only where
        an array was reallocated (:func:`array_layout`); otherwise the same instance, unchanged, is
        returned (a recorded launch may hold it: nothing changes it in place)."""
        st, g, b = self.state, self.grid, self.boundary
        layout = array_layout(st.cylinders, st.filaments, st.beads.capacity)
        if layout == self._pool_layout:
            return self.pool
        self._pool_layout = layout
        fs = kfc.FilamentPool()
        for name in ("bead0", "bead1", "monomers", "filament", "position", "next", "prev", "first"):
            setattr(fs, "cyl_" + name, getattr(st.cylinders, name))
        for name in ("pointed", "barbed", "minus", "plus", "formin", "alive", "ident", "birth"):
            setattr(fs, "fil_" + name, getattr(st.filaments, name))
        fs.end_comp = st.filaments.end_comp.flatten()
        fs.end_next = st.filaments.end_next.flatten()
        fs.ratchet = st.filaments.ratchet.flatten()
        fs.end_head, fs.weights, fs.counters = self.end_head, self.weights, self.counters
        fs.bead_capacity = st.beads.capacity
        fs.cylinder_capacity = st.cylinders.capacity
        fs.filament_capacity = st.filaments.capacity
        fs.compartments = g.count
        fs.grid_size = wp.vec3d(*g.size)
        fs.grid_shape = wp.vec3i(*g.shape)
        fs.home, fs.nucleation_point = self.home, self.nucleation_point
        fs.shape = b.shape_code
        fs.extent = wp.vec3d(*b.extent)
        fs.radius = float(b.radius)
        fs.shift = float(b.shift)
        fs.max_monomers = MAX_MONOMERS_PER_CYLINDER
        fs.monomer_length = MONOMER_LENGTH_NM
        return fs

    # ----------------------------------------------------------------------------------------------
    def prepare(self) -> None:
        """Assign every end to the compartment holding its bead and recompute every weight: one thread
        on the CPU; on a GPU a thread per filament, a sort, then one per compartment and end (the same lists
        and sums, tested)."""
        st = self.state
        if wp.get_device(st.device).is_cpu:
            self._launches(kfc.prepare_ends, 1, [self.pool, st.beads.x])
        else:
            self._launches(kfc.assign_ends, st.filaments.capacity, [self.pool, st.beads.x])
            self.link_ends()

    def link_ends(self) -> None:
        """The compartments' end lists and weights on a GPU: the live filaments' ends sorted by (compartment,
        end, filament), then a thread per compartment and end walks its own (kernels/filament_chemistry.py
        ``link_ends``). On an H100, at the ring scene's steady state, a thread per compartment and end over
        every filament took 0.22 ms of device time per replica-window, the sorted walk 0.04."""
        # the host's filament count, which the last launch's read, the compaction or a restore left equal to
        # the device counter (end_keys also puts rows past the counter after every bucket)
        n, buckets = self.state.filaments.count, 2 * self.grid.count
        keys = self._scratch.array("end_keys", 4 * n, wp.int64)
        ends = self._scratch.array("end_order", 4 * n, wp.int32)
        if n:
            self._launches(kfc.end_keys, 2 * n, [self.pool, n], [keys, ends])
            wp.utils.radix_sort_pairs(keys, ends, 2 * n, end_bit=max(1, ((buckets + 1) * n).bit_length()))
        self._launches(kfc.link_ends, buckets, [self.pool, keys, ends, n])

    def before_launch(self) -> None:
        """Keep SPARE_ROWS + 1/8 of the live rows free in every filament array (growing on the host)."""
        st = self.state
        for group in (st.beads, st.cylinders, st.filaments):
            group.reserve(group.count + SPARE_ROWS + group.count // 8)
        self.pool = self._struct()

    def after_launch(self, counters: np.ndarray | None = None) -> bool:
        """Read the live counts back into the state (or take ``counters``, a host copy of ``self.counters``
        that a batch read for all its replicas at once); returns whether the launch stopped for lack of rows."""
        counters = self.counters.numpy() if counters is None else counters.copy()
        self._removed = int(counters[kfc.REMOVED])  # read here once; compact() needs it after the window
        st = self.state
        st.beads.count, st.cylinders.count, st.filaments.count = (int(v) for v in counters[:3])
        if counters[kfc.STALLED]:
            counters[kfc.STALLED] = 0
            self.counters.assign(counters)
            return True
        return False

    def compact(self) -> bool:
        """Drop destroyed filaments, removed cylinders and their orphaned beads (and those beads' loads),
        renumbering every reference (cylinders, filament ends, loads, linkers, motors); returns whether
        anything changed. On the device: a keep mask per entity and its exclusive prefix sum (the new
        row of each kept row), one host read of the kept counts, then one launch gathers every kept row
        into scratch columns with its indices renumbered through the prefix sums, and one copies them
        back (warpmedyan/copies.py)."""
        if self._removed == 0:
            return False
        st, scratch = self.state, self._scratch
        entities = {"fil": st.filaments, "cyl": st.cylinders, "bead": st.beads, "load": st.loads}
        rows = {k: group.count for k, group in entities.items()}
        if rows["cyl"] == 0 and (st.linkers.count or st.motors.count):
            raise RuntimeError("a linker or motor is bound to a removed cylinder")
        keep = {k: scratch.array(f"keep_{k}", n + 1, wp.int32) for k, n in rows.items()}
        index = {k: scratch.array(f"index_{k}", n + 1, wp.int32) for k, n in rows.items()}
        totals = scratch.array("totals", 5, wp.int32)
        self._launches(kfc.removal_masks, max(rows["fil"], rows["bead"], 1),
                       [st.filaments.alive, rows["fil"], rows["bead"]], [keep["fil"], keep["bead"], totals])
        if rows["cyl"]:
            self._launches(kfc.kept_cylinders, rows["cyl"], [st.cylinders.filament, st.cylinders.bead0,
                                                            st.cylinders.bead1], [keep["cyl"], keep["bead"]])
        if rows["load"]:
            self._launches(kfc.kept_loads, rows["load"], [st.loads.bead, keep["bead"]], [keep["load"]])
        for group in (st.linkers, st.motors):
            if group.count:
                self._launches(kfc.lost_ends, 2 * group.count, [group.end_cyl.flatten(), keep["cyl"]], [totals])
        for k, n in rows.items():
            wp.utils.array_scan(keep[k], index[k], inclusive=False)
        self._launches(kfc.kept_totals, 1, [index["fil"], rows["fil"], index["cyl"], rows["cyl"], index["bead"],
                                            rows["bead"], index["load"], rows["load"]], [totals])
        counted = totals.numpy()
        kept = dict(zip(entities, (int(v) for v in counted[:4])))
        if counted[kfc.LOST_ENDS]:
            raise RuntimeError("a linker or motor is bound to a removed cylinder")
        renumber = {("cyl", "bead0"): "bead", ("cyl", "bead1"): "bead", ("cyl", "filament"): "fil",
                    ("cyl", "next"): "cyl", ("cyl", "prev"): "cyl", ("fil", "pointed"): "cyl",
                    ("fil", "barbed"): "cyl", ("load", "bead"): "bead"}
        table, moved = self._copies, []
        for k, group in entities.items():
            for column, spec in group.specs.items():
                if column == "end_next":  # filled below: the compartment lists are rebuilt at prepare
                    continue
                out = scratch.rows(f"{k}_{column}", rows[k], *spec)
                remap = renumber.get((k, column))
                table.copy(out, group.arrays[column], rows[k], keep=keep[k], index=index[k],
                           remap=index[remap] if remap else None)
                moved.append((group.arrays[column], out, kept[k]))
        for group in (st.linkers, st.motors):  # every row stays; the cylinders they hold are renumbered
            table.copy(group.end_cyl, group.end_cyl, group.count, remap=index["cyl"])
        table.launch()
        for column, out, n in moved:
            table.copy(column, out, n)
        table.fill(st.filaments.end_next, kept["fil"], -1)
        for row, value in ((kfc.BEADS, kept["bead"]), (kfc.CYLINDERS, kept["cyl"]), (kfc.FILAMENTS, kept["fil"]),
                           (kfc.REMOVED, 0)):
            table.fill(self.counters, 1, value, dst_row=row)
        table.launch()
        for k, group in entities.items():
            group.count = kept[k]
        self._removed = 0
        self.pool = self._struct()
        return True

    def update_ratchet(self, load: wp.array, ratchet_force: float) -> None:
        """Brownian-ratchet factors exp(−F/F0) of every end from ``load``, the per-bead force of every
        term but the filament backbone (pN), at relaxed positions."""
        st = self.state
        if st.filaments.count:
            self._launches(kfc.ratchet_factors, st.filaments.count,
                           [self.pool, st.beads.x, load, wp.float64(ratchet_force)])


def empty_pool(device: str) -> kfc.FilamentPool:
    """A pool with no rows, for networks without filament reactions."""
    fs = kfc.FilamentPool()
    one_i = lambda: wp.zeros(1, dtype=wp.int32, device=device)  # noqa: E731
    for name in ("bead0", "bead1", "monomers", "filament", "position", "next", "prev", "first"):
        setattr(fs, "cyl_" + name, one_i())
    for name in ("pointed", "barbed", "minus", "plus", "formin", "alive", "ident"):
        setattr(fs, "fil_" + name, one_i())
    fs.fil_birth = wp.zeros(1, dtype=wp.float64, device=device)
    fs.end_comp, fs.end_next, fs.end_head, fs.home = one_i(), one_i(), one_i(), one_i()
    fs.ratchet = wp.zeros(1, dtype=wp.float64, device=device)
    fs.weights = wp.zeros(1, dtype=wp.float64, device=device)
    fs.counters = wp.zeros(kfc.COUNTERS, dtype=wp.int32, device=device)
    fs.nucleation_point = wp.zeros(1, dtype=wp.vec3d, device=device)
    fs.compartments = 1
    fs.grid_size = wp.vec3d(1.0, 1.0, 1.0)
    fs.grid_shape = wp.vec3i(1, 1, 1)
    fs.extent = wp.vec3d(1.0, 1.0, 1.0)
    fs.max_monomers = MAX_MONOMERS_PER_CYLINDER
    fs.monomer_length = MONOMER_LENGTH_NM
    return fs
