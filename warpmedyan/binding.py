"""Host side of the linker and motor chemistry: the device pool, the sites and near sites of each
window, capacity, compaction of unbound rows, and the force-dependent rates (kernels/binding.py has
the model).

Per window: :meth:`BindingChemistry.prepare` lists the sites, their partner counts and each
compartment's near sites (after the filament pool was prepared), the engine's launches run (each
preceded by :meth:`before_launch` and followed by :meth:`after_launch`), then :meth:`finish_window`
refreshes attachment fractions and drops unbound rows. After each minimization :meth:`update_rates`
sets the rates from the relaxed tensions.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import warp as wp

from .copies import CopyTable, Scratch
from .kernels import binding as kb
from .launches import PatchedLaunches
from .near_sites import RUNS, NearListing
from .scene import MAX_MONOMERS_PER_CYLINDER, Scene
from .state import State, array_layout

if TYPE_CHECKING:  # the grid's module builds engines that use this one
    from .chemistry import CompartmentGrid

__all__ = ["BindingChemistry", "empty_binding_pool"]

SPARE_ROWS = 64
"""Linker and motor rows kept free before each launch (beyond 1/8 of the live count)."""

NEAR_MARGIN = 1.0
"""nm added to half the binding range where sites are entered in the compartments of their pairs'
midpoints: far above the float32 rounding of site positions and midpoints."""

GRID_SLACK = 0.01
"""nm added to the range in the width of the cells where partners are looked for, far above the rounding
of the cell test; the range test itself decides (kernels/binding.py ``within``)."""

MAX_SITE_CELLS = 1 << 20
"""Cells of a species' site grid at most (its start and end arrays take 8 bytes a cell): a boundary
larger than that many cells of the binding range gets wider cells."""


def site_grid(extent, reach: float) -> tuple[float, wp.vec3i]:
    """(width, dims) of the cells that span the boundary's box [0, extent] (nm) for partners within ``reach``
    nm: cells at least ``reach`` + GRID_SLACK wide, so that a site's partners lie in its cell and the 26
    around it, and at most MAX_SITE_CELLS of them."""
    width = reach + GRID_SLACK
    while True:
        dims = [max(1, int(np.ceil(e / width))) for e in extent]
        if int(np.prod(dims)) <= MAX_SITE_CELLS:
            return width, wp.vec3i(*dims)
        width *= 1.25


class BindingChemistry:
    """Sites, near sites and bound rows of one state; ``species_slot0`` maps "alpha_actinin" and "myosin" to
    the slot of their compartment 0."""

    def __init__(self, scene: Scene, state: State, grid: CompartmentGrid, species_slot0: dict[str, int]):
        self.scene, self.state, self.grid = scene, state, grid
        chem = scene.chemistry
        self.linkers, self.motors = chem.linkers, chem.motors
        dev = state.device
        self.spacing = MAX_MONOMERS_PER_CYLINDER // chem.binding_sites
        self.counters = wp.array([state.linkers.count, state.motors.count, 0, 0], dtype=wp.int32, device=dev)
        self.heads = (wp.full(grid.count, -1, dtype=wp.int32, device=dev),
                      wp.full(grid.count, -1, dtype=wp.int32, device=dev))
        self.species_slot0 = species_slot0
        self.species = [prefix for prefix, spec in (("l_", self.linkers), ("m_", self.motors)) if spec]
        self.site_species = self._site_species()
        empty = lambda: wp.zeros(1, dtype=wp.int32, device=dev)  # noqa: E731
        self.sites = {"site_start": empty(), "site_first": empty(), "site_cyl": empty(), "site_m": empty(),
                      "occupant": empty(), "site_x": wp.zeros(1, dtype=wp.vec3f, device=dev), "site_fil": empty()}
        self.n_cyl = self.n_sites = 0
        self.scratch = Scratch(state.device)
        self.lists: dict[str, wp.array | int] = dict(self.sites)  # the pool's list fields (:meth:`_window_fields`)
        self.slots = {"l_slots": 0, "m_slots": 0}  # entries per site of each species listed this window
        self._no_near("l_")
        self._no_near("m_")
        self.touched = wp.zeros(grid.count + 1, dtype=wp.int32, device=dev)
        self.touched_mark = wp.zeros(grid.count, dtype=wp.int32, device=dev)
        self._launches = PatchedLaunches(state.device)
        self._copies = CopyTable(state.device)
        self.listing = NearListing(self.site_species, self.first_slot, self.total_cells, grid.count, self.scratch,
                                   self._launches)
        self._unbound = (0, 0)
        self._pool_layout = None
        self.pool = self._struct()

    # ----------------------------------------------------------------------------------------------
    def rebuild_pool(self) -> None:
        """Point the device pool at the state's current arrays (after they were replaced or grown)."""
        self._pool_layout = None
        self.pool = self._struct()

    def _struct(self) -> kb.BindingPool:
        """The device pool over the state's linker and motor arrays. Filling a Warp struct costs several
        µs a field (about 0.5 ms for this one, on the host, per call), so the pool is built anew only
        where a row array was reallocated (:func:`array_layout`); otherwise the same instance is
        returned, which only :meth:`_point_at_lists` changes, at the start of a window."""
        st, mech = self.state, self.scene.mechanics
        layout = array_layout(st.linkers, st.motors)
        if layout == self._pool_layout:
            return self.pool
        self._pool_layout = layout
        bp = kb.BindingPool()
        bp.spacing, bp.offset = self.spacing, self.spacing // 2
        for name, value in self._window_fields():  # a pool made anew mid-window too
            setattr(bp, name, value)
        for prefix, group in (("l_", st.linkers), ("m_", st.motors)):
            setattr(bp, prefix + "cyl", group.end_cyl.flatten())
            setattr(bp, prefix + "frac", group.end_frac.flatten())
            setattr(bp, prefix + "u", group.end_monomer.flatten())
            setattr(bp, prefix + "k", group.stiffness)
            setattr(bp, prefix + "rest", group.rest_length)
            setattr(bp, prefix + "alive", group.alive)
            setattr(bp, prefix + "comp", group.comp)
            setattr(bp, prefix + "next", group.list_next)
            setattr(bp, prefix + "rate", group.unbinding)
        bp.m_heads, bp.m_bound, bp.m_walk = st.motors.heads, st.motors.bound_heads, st.motors.walking.flatten()
        bp.l_head, bp.m_head = self.heads
        for prefix, spec in (("l_", self.linkers), ("m_", self.motors)):
            r_min, r_max = spec.range if spec else (0.0, 0.0)
            setattr(bp, prefix + "d2_min", r_min * r_min)
            setattr(bp, prefix + "d2_max", r_max * r_max)
        bp.counters, bp.touched, bp.touched_mark = self.counters, self.touched, self.touched_mark
        bp.linker_capacity, bp.motor_capacity = st.linkers.capacity, st.motors.capacity
        bp.linker_slot0 = self.species_slot0.get("alpha_actinin", -1)
        bp.motor_slot0 = self.species_slot0.get("myosin", -1)
        lk, mo = self.linkers, self.motors
        bp.linker_k = mech.linker_k
        bp.linker_off = lk.unbinding if lk else 0.0
        bp.linker_force = lk.unbinding_force if lk else 1.0
        bp.motor_k_head = mech.motor_k_per_head
        bp.duty = mech.motor_duty_ratio
        if mo:
            bp.motor_off, bp.beta, bp.gamma, bp.xi = mo.unbinding, mo.beta, mo.gamma, mo.xi
            bp.stall, bp.motor_force = mo.stall_force, mo.unbinding_force
            rho = mech.motor_duty_ratio
            bp.walk0 = (1.0 - rho) / rho * mo.binding * mo.step / (self.spacing * 2.7)
            bp.heads_min, bp.heads_max = mo.heads
            bp.reset_rest = int(mo.walking_rest_length == "reset")
        else:
            bp.motor_off, bp.beta, bp.gamma, bp.xi, bp.stall, bp.motor_force, bp.walk0 = 1, 1, 0, 1, 1, 1, 0
            bp.heads_min, bp.heads_max = 1, 1
        return bp

    def _point_at_lists(self) -> None:
        """Point the pool at this window's cylinders, site and near-site lists (:attr:`lists`); its bound
        rows and constants stay. A launch made with the pool packs it then, but a recorded one
        (warpmedyan/host_launch.py) packs it when it runs: this runs only in :meth:`prepare`, before the
        window's engine launches are recorded and after the last window's have run.

        The pool holds the lists' kept buffers (Scratch), not views of this window's length, with the
        counts and offsets that bound them: a buffer stays the same array until it grows, so from window to
        window only integers change in the pool, and the host mirror of the engine's launches
        (warpmedyan/host_launch.py) keeps its records of them."""
        pool = self.pool
        for name, value in self._window_fields():
            current = getattr(pool, name)  # setting a field costs µs; an unchanged list is the same buffer
            if current is not value and (isinstance(value, wp.array) or current != value):
                setattr(pool, name, value)

    def _window_fields(self) -> tuple:
        """(field, value) of every field of the pool that a window's preparation sets: the counts, the
        entries per site and the lists (:attr:`lists`)."""
        return (("n_cyl", self.n_cyl), ("n_sites", self.n_sites), *self.slots.items(), *self.lists.items())

    def prepare(self, filament_pool) -> None:
        """List the sites at the current positions and each compartment's near sites (the binding
        candidates), mark the occupied sites, and rebuild the compartment lists and weights of the
        bound molecules: :meth:`prepare_sites`, :meth:`list_near`, :meth:`prepare_rows` (a batch lists
        the near sites of all its replicas at once between the first and the last, warpmedyan/near_sites.py)."""
        self.prepare_sites(filament_pool)
        self.list_near(filament_pool)
        self.prepare_rows(filament_pool)

    def prepare_sites(self, filament_pool) -> None:
        """List the sites at the current positions (one host read: their count) and mark the occupied ones:
        :meth:`count_sites`, then :meth:`fill_sites` (a batch reads every replica's count at once)."""
        self.fill_sites(filament_pool, int(self.count_sites(filament_pool).numpy()[0]))

    def count_sites(self, filament_pool) -> wp.array:
        """Count each cylinder's sites and their starts (``sites["site_start"]``); the number of sites stays on
        the device: the returned one-element array."""
        st = self.state
        n_cyl = st.cylinders.count
        counts = self.scratch.array("site_counts", n_cyl, wp.int32)
        self.sites["site_first"] = self.scratch.array("site_first", n_cyl, wp.int32)
        self.lists["site_first"] = self.scratch.buffer("site_first")
        self.n_cyl = n_cyl
        self.pool = self._struct()
        self._point_at_lists()
        if n_cyl:
            self._launches(kb.count_sites, n_cyl, [self.pool, filament_pool, n_cyl], [counts])
        self.sites["site_start"] = self.scratch.starts("site_start", counts, n_cyl)
        return self.sites["site_start"][n_cyl:]

    def fill_sites(self, filament_pool, n_sites: int) -> None:
        """List the ``n_sites`` sites counted by :meth:`count_sites` (cylinder, monomer, position, filament) and
        mark the occupied ones."""
        st, n_cyl = self.state, self.n_cyl
        self.n_sites = n_sites
        for name, dtype in (("site_cyl", wp.int32), ("site_m", wp.int32), ("occupant", wp.int32),
                            ("site_x", wp.vec3f), ("site_fil", wp.int32)):
            self.sites[name] = self.scratch.array(name, n_sites, dtype)
        self.lists.update({name: self.scratch.buffer(name) for name in self.sites})
        self._point_at_lists()
        if n_cyl:
            self._launches(kb.fill_sites, n_cyl, [self.pool, filament_pool, st.beads.x])
        pool = self.pool  # its flattened attachment columns, made once per row layout (:meth:`_struct`)
        for motor, group, prefix in ((0, st.linkers, "l_"), (1, st.motors, "m_")):
            if group.count:
                ends = (getattr(pool, prefix + "cyl"), getattr(pool, prefix + "u"))
                self._launches(kb.mark_occupied, group.count, [pool, motor, group.alive, group.comp, *ends])

    def list_near(self, filament_pool) -> None:
        """Each binding species' near sites of each compartment (warpmedyan/near_sites.py), this replica's
        alone; none where there are fewer than two sites."""
        if self.n_sites < 2:
            for prefix in ("l_", "m_"):
                self._no_near(prefix)
            return
        self.listing.run([self.n_sites], self.sites["site_x"], self.sites["site_fil"], self.sites["occupant"],
                         filament_pool)
        self.take_runs()

    def take_runs(self) -> None:
        """Point the near lists of each species at its runs of this replica's lists (warpmedyan/near_sites.py
        :data:`~warpmedyan.near_sites.RUNS`, laid out as a listing of this replica alone leaves them):
        species s's entries are n · first_slot[s] onwards; a species that does not bind has none."""
        comps, n = self.grid.count, self.n_sites
        for prefix in {"l_", "m_"} - set(self.species):
            self._no_near(prefix)
        for s, prefix in enumerate(self.species):
            lo, hi = n * self.first_slot[s], n * self.first_slot[s + 1]
            self._set_runs(prefix, "", entry0=lo, start0=s * (comps + 1), partner0=s * n, fen0=lo + s, entries=hi - lo)
            self.slots[prefix + "slots"] = self.first_slot[s + 1] - self.first_slot[s]

    def prepare_rows(self, filament_pool) -> None:
        """Rebuild the compartment lists and weights of the bound molecules (after the near sites)."""
        st = self.state
        self._point_at_lists()
        rows = (st.linkers.count, st.motors.count)
        if wp.get_device(st.device).is_cpu:  # one thread; on a GPU a thread per row, then per compartment (same result)
            self._launches(kb.prepare_bound, 1, [self.pool, filament_pool, st.beads.x, *rows])
        else:
            self.link_bound(filament_pool, st.beads.x, rows)

    def link_bound(self, filament_pool, x: wp.array, rows: tuple[int, int]) -> None:
        """The compartments of the bound rows (``rows`` linkers and motors, at positions ``x``) and the
        compartments' lists and weights of them, on a GPU: the compartments and both groups' sort keys in
        one launch (kernels/binding.py ``assign_bound``: the linkers by (compartment, row), then the motors),
        one radix sort, then a thread per compartment walks its own rows (``link_bound``). On an H100, at
        the ring scene's steady state, a thread per compartment over every row took 0.76 ms of device time
        per replica-window, the sorted walk 0.08."""
        comps, total = self.grid.count, sum(rows)
        keys = self.scratch.array("bound_keys", 2 * total, wp.int64)  # the radix sort needs twice the length
        order = self.scratch.array("bound_rows", 2 * total, wp.int32)
        if total:
            self._launches(kb.assign_bound, max(rows), [self.pool, filament_pool, x, *rows, comps], [keys, order])
            wp.utils.radix_sort_pairs(keys, order, total, end_bit=max(1, ((2 * comps + 2) * total).bit_length()))
        self._launches(kb.link_bound, comps, [self.pool, filament_pool, keys, order, *rows])

    def _site_species(self) -> kb.SiteSpecies:
        """The device description of the binding species (``self.species``, linkers before motors) whose
        near sites a listing (warpmedyan/near_sites.py) lists together: each one's site grid
        (:func:`site_grid`), range, reach and compartments per site at most."""
        rows = {"width": [], "dims": [], "first_cell": [0], "d2_min": [], "d2_max": [], "reach": [], "slots": [],
                "first_slot": [0]}
        for prefix in self.species:
            r_min, r_max = (self.linkers if prefix == "l_" else self.motors).range
            width, dims = site_grid(self.scene.boundary.extent, r_max)
            reach = 0.5 * r_max + NEAR_MARGIN
            slots = int(np.prod([min(n, int(np.ceil(2.0 * reach / h)) + 1)  # compartments per site at most
                                 for n, h in zip(self.grid.shape, self.grid.size)]))
            rows["width"].append(width)
            rows["dims"].append(dims)
            rows["first_cell"].append(rows["first_cell"][-1] + dims[0] * dims[1] * dims[2])
            rows["d2_min"].append(r_min * r_min)
            rows["d2_max"].append(r_max * r_max)
            rows["reach"].append(reach)
            rows["slots"].append(slots)
            rows["first_slot"].append(rows["first_slot"][-1] + slots)
        self.total_cells, self.first_slot = rows["first_cell"][-1], rows["first_slot"]
        types = {"width": wp.float64, "dims": wp.vec3i, "first_cell": wp.int32, "d2_min": wp.float64,
                 "d2_max": wp.float64, "reach": wp.float64, "slots": wp.int32, "first_slot": wp.int32}
        sp = kb.SiteSpecies()
        for name, dtype in types.items():
            values = rows[name] or [0]  # a species-less pool still gets valid (unread) arrays
            setattr(sp, name, wp.array(values, dtype=dtype, device=self.state.device))
        return sp

    def _no_near(self, prefix: str) -> None:
        """No near sites of species ``prefix`` this window (it does not bind, or there are too few sites):
        one empty entry, every compartment's start 0, a Fenwick tree of one zero weight."""
        comps, scratch = self.grid.count, self.scratch
        scratch.array(prefix + "near_start", comps + 1, wp.int32).zero_()
        scratch.array(prefix + "fen", 2, wp.int64).zero_()
        for name in ("near", "partners", "site_entries"):
            scratch.array(prefix + name, 1, wp.int32)
        self._set_runs(prefix, prefix, entry0=0, start0=0, partner0=0, fen0=0, entries=1)
        self.slots[prefix + "slots"] = 0

    def _set_runs(self, prefix: str, source: str, entry0: int, start0: int, partner0: int, fen0: int,
                  entries: int) -> None:
        """Species ``prefix``'s near lists this window: runs of the kept buffers named ``source`` + near,
        near_start, partners, site_entries and fen, from the offsets given (:class:`kernels.binding.BindingPool`),
        ``entries`` entries."""
        for name in RUNS:
            self.lists[prefix + name] = self.scratch.buffer(source + name)
        self.lists.update({prefix + "entry0": entry0, prefix + "start0": start0, prefix + "partner0": partner0,
                           prefix + "fen0": fen0, prefix + "entries": entries})

    @property
    def near(self) -> dict[str, wp.array]:
        """Each species' near lists of this window as views of their runs (prefix + near, near_start,
        partners, site_entries, fen), to read them; the pool holds the buffers and offsets (:attr:`lists`)."""
        out, comps = {}, self.grid.count
        lists = self.lists
        for prefix in ("l_", "m_"):
            e0, s0, p0, f0, entries = (lists[prefix + key]
                                       for key in ("entry0", "start0", "partner0", "fen0", "entries"))
            partners = self.n_sites if self.slots[prefix + "slots"] else 1  # an unlisted species has one zero row
            out.update({prefix + "near": lists[prefix + "near"][e0:e0 + entries],
                        prefix + "near_start": lists[prefix + "near_start"][s0:s0 + comps + 1],
                        prefix + "partners": lists[prefix + "partners"][p0:p0 + partners],
                        prefix + "site_entries": lists[prefix + "site_entries"][e0:e0 + entries],
                        prefix + "fen": lists[prefix + "fen"][f0:f0 + entries + 1]})
        return out

    # ----------------------------------------------------------------------------------------------
    def before_launch(self) -> None:
        """Keep spare linker and motor rows (growing on the host) and refresh the pool."""
        for group in (self.state.linkers, self.state.motors):
            group.reserve(group.count + SPARE_ROWS + group.count // 8)
        self.pool = self._struct()

    def after_launch(self, counters: np.ndarray | None = None) -> None:
        """Read the live row counts (and the unbindings so far) back into the state (or take ``counters``, a
        host copy of ``self.counters`` that a batch read for all its replicas at once)."""
        counters = self.counters.numpy() if counters is None else counters
        self.state.linkers.count, self.state.motors.count = int(counters[0]), int(counters[1])
        self._unbound = (int(counters[kb.REMOVED_LINKERS]), int(counters[kb.REMOVED_MOTORS]))

    def refresh_attachments(self, filament_pool, removed: wp.array | None = None, first: int = 0) -> wp.array:
        """Attachment fractions on the (grown or shrunk) cylinders; the permanent springs that lost their
        monomer detach, counted in removed[first] (linkers) and removed[first + 1] (motors), zeroed before
        by the caller (a batch, for all its replicas at once), or in a zeroed array of this replica's own
        (``removed`` None). Returns the array counted into."""
        st = self.state
        if removed is None:
            removed, first = self.scratch.array("detached", 2, wp.int32), 0
            removed.zero_()
        pool = self.pool  # made for the rows' current arrays by the last before_launch
        for slot, group, prefix in ((0, st.linkers, "l_"), (1, st.motors, "m_")):
            if group.count:
                self._launches(kb.refresh_attachments, group.count,
                               [filament_pool, *(getattr(pool, prefix + c) for c in ("cyl", "u", "frac")), group.alive,
                                removed, first + slot])
        return removed

    def finish_window(self, filament_pool) -> None:
        """Attachment fractions on the (grown or shrunk) cylinders (:meth:`refresh_attachments`), then drop
        unbound rows (only where the window unbound something or a permanent spring lost its monomer); a
        batch does the same for all its replicas at once (``Batch._finish_bindings``)."""
        detached = self.refresh_attachments(filament_pool).numpy()
        dropping = self.dropping(detached)
        for name, group in dropping:
            self._drop_unbound(name, group)
        self.close_window(bool(dropping))

    def dropping(self, detached: np.ndarray) -> list[tuple[str, object]]:
        """(name, group) of linkers and motors whose unbound rows must be dropped at the window's end: those
        the window unbound or that lost a permanent spring's monomer (``detached``, as :meth:`finish_window`)."""
        return [(name, getattr(self.state, name)) for name, unbound, lost in
                zip(("linkers", "motors"), self._unbound, detached) if unbound or lost]

    def close_window(self, dropped: bool, copies: CopyTable | None = None) -> None:
        """The end of :meth:`finish_window` once the rows are dropped: where ``dropped``, the device counters
        set to the live rows (and the unbindings to zero) by fill jobs, launched here or, given ``copies``,
        left there (a batch writes every replica's in its launch); the pool made for the rows' arrays."""
        st, own = self.state, copies is None
        copies = self._copies if own else copies
        if dropped:
            copies.fill(self.counters, 1, st.linkers.count, dst_row=0)
            copies.fill(self.counters, 1, st.motors.count, dst_row=1)
            copies.fill(self.counters, 2, 0, dst_row=2)
            self._unbound = (0, 0)
        if own:
            copies.launch()
        self.pool = self._struct()

    def _drop_unbound(self, name: str, group) -> None:
        """Keep the rows of ``group`` (linkers or motors) whose ``alive`` (0 or 1) is 1, in order, on the
        device: :meth:`keep_index`, one host read of the new count, then :meth:`gather_kept` and
        :meth:`copy_back_kept`, one launch each (a batch reads every replica's count at once, and gathers
        and copies back every replica's rows in one launch each)."""
        n = group.count
        if n == 0:
            return
        index = self.keep_index(name, group)
        kept = int(index[n:].numpy()[0])
        self.gather_kept(name, group, index, self._copies)
        self._copies.launch()
        self.copy_back_kept(name, group, kept, self._copies)
        self._copies.launch()

    def keep_index(self, name: str, group) -> wp.array:
        """index = the exclusive prefix sum of the ``alive`` column of ``group``'s count (> 0) of rows, n + 1
        long (index[n]: the rows kept), on the device."""
        return self.scratch.starts(name + "_keep", group.alive, group.count)

    def gather_kept(self, name: str, group, index: wp.array, copies: CopyTable) -> None:
        """Jobs in ``copies`` gathering the kept rows of every column of ``group`` (to row index[r]) into
        scratch columns (warpmedyan/copies.py); ``alive`` itself is written only by :meth:`copy_back_kept`."""
        n = group.count
        for column, spec in group.specs.items():
            copies.copy(self.scratch.rows(f"{name}_{column}", n, *spec), group.arrays[column], n,
                        keep=group.alive, index=index)

    def copy_back_kept(self, name: str, group, kept: int, copies: CopyTable) -> None:
        """Jobs in ``copies`` copying the ``kept`` gathered rows back into ``group``'s columns (after the
        gather's launch), whose count becomes ``kept``."""
        for column, spec in group.specs.items():
            copies.copy(group.arrays[column], self.scratch.rows(f"{name}_{column}", group.count, *spec), kept)
        group.count = kept

    def update_rates(self, filament_pool) -> None:
        """Force-dependent unbinding and walking rates (and motor bound heads) at relaxed positions."""
        st = self.state
        for motor, group in ((0, st.linkers), (1, st.motors)):
            if group.count:
                self._launches(kb.update_rates, group.count, [self.pool, filament_pool, st.beads.x, motor])


def empty_binding_pool(device: str) -> kb.BindingPool:
    """A pool with no rows, for networks without linkers or motors."""
    bp = kb.BindingPool()
    one_i = lambda: wp.zeros(2, dtype=wp.int32, device=device)  # noqa: E731
    one_f = lambda: wp.zeros(2, dtype=wp.float64, device=device)  # noqa: E731
    for name in ("site_start", "site_first", "site_cyl", "site_m", "occupant", "site_fil", "l_near",
                 "l_near_start", "m_near", "m_near_start", "l_partners", "m_partners", "l_site_entries",
                 "m_site_entries", "l_cyl", "l_alive", "l_comp", "l_next", "l_head",
                 "m_cyl", "m_alive", "m_comp",
                 "m_next", "m_heads", "m_head"):
        setattr(bp, name, one_i())
    for name in ("l_frac", "l_u", "l_k", "l_rest", "l_rate", "m_frac", "m_u", "m_k", "m_rest", "m_rate", "m_bound",
                 "m_walk"):
        setattr(bp, name, one_f())
    bp.site_x = wp.zeros(2, dtype=wp.vec3f, device=device)
    bp.l_fen = wp.zeros(2, dtype=wp.int64, device=device)
    bp.m_fen = wp.zeros(2, dtype=wp.int64, device=device)
    bp.counters = wp.zeros(kb.COUNTERS, dtype=wp.int32, device=device)
    bp.touched = wp.zeros(2, dtype=wp.int32, device=device)
    bp.touched_mark = wp.zeros(1, dtype=wp.int32, device=device)
    bp.spacing, bp.offset = 10, 5
    bp.l_entries = bp.m_entries = 1  # a Fenwick tree of one zero weight, as an unlisted species has
    bp.linker_slot0 = bp.motor_slot0 = -1
    bp.linker_force = bp.xi = bp.stall = bp.motor_force = bp.beta = 1.0
    bp.heads_min = bp.heads_max = 1
    return bp

