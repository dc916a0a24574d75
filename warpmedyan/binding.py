"""Host side of the linker and motor chemistry: the device pool, the sites and pairs of each window,
capacity, compaction of unbound rows, and the force-dependent rates (kernels/binding.py has the model).

Per window: :meth:`BindingChemistry.prepare` lists the sites and the pairs in range (after the
filament pool was prepared), the engine's launches run (each preceded by :meth:`before_launch` and
followed by :meth:`after_launch`), then :meth:`finish_window` refreshes attachment fractions and drops
unbound rows. After each minimization :meth:`update_rates` sets the rates from the relaxed tensions.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import warp as wp

from .kernels import binding as kb
from .scene import MAX_MONOMERS_PER_CYLINDER, Scene
from .state import State

if TYPE_CHECKING:  # the grid's module builds engines that use this one
    from .chemistry import CompartmentGrid

__all__ = ["BindingChemistry", "empty_binding_pool"]

SPARE_ROWS = 64
"""Linker and motor rows kept free before each launch (beyond 1/8 of the live count)."""

MAX_HASH_CELLS = 256
"""Hash-grid cells per axis at most; below that the grid spans the boundary with cells of the binding
range, so that no two cells of the domain share a hash bucket."""


class BindingChemistry:
    """Sites, pairs and bound rows of one state; ``species_slot0`` maps "alpha_actinin" and "myosin" to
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
        self.hash = {}
        for prefix, spec in (("l", self.linkers), ("m", self.motors)):
            if spec:
                dims = [min(MAX_HASH_CELLS, max(1, int(np.ceil(e / spec.range[1])) + 1)) for e in scene.boundary.extent]
                self.hash[prefix] = wp.HashGrid(*dims, device=dev)
        empty = lambda: wp.zeros(1, dtype=wp.int32, device=dev)  # noqa: E731
        self.sites = {"site_start": empty(), "site_first": empty(), "site_cyl": empty(), "site_m": empty(),
                      "occupant": empty()}
        starts = lambda: wp.zeros(grid.count + 1, dtype=wp.int32, device=dev)  # noqa: E731
        self.pairs = {"lpair": empty(), "lpair_start": starts(), "mpair": empty(), "mpair_start": starts()}
        self.n_cyl = 0
        self._buffers: dict[str, wp.array] = {}
        self._pair_capacity: dict[str, int] = {}  # pairs the listing buffers hold, per species
        self._unbound = (0, 0)
        self.pool = self._struct()

    # ----------------------------------------------------------------------------------------------
    def rebuild_pool(self) -> None:
        """Point the device pool at the state's current arrays (after they were replaced or grown)."""
        self.pool = self._struct()

    def _struct(self) -> kb.BindingPool:
        st, mech = self.state, self.scene.mechanics
        bp = kb.BindingPool()
        bp.spacing, bp.offset, bp.n_cyl = self.spacing, self.spacing // 2, self.n_cyl
        for name, arr in {**self.sites, **self.pairs}.items():
            setattr(bp, name, arr)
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
        bp.counters = self.counters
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
        """Point the pool at this window's site and pair lists; its bound rows and constants stay (a
        launch packs the pool when it is made, so earlier launches are not affected)."""
        for name, arr in {**self.sites, **self.pairs}.items():
            setattr(self.pool, name, arr)

    def _scratch(self, name: str, n: int, dtype) -> wp.array:
        """A device buffer of ``n`` elements (at least one) kept between windows, grown with a quarter
        to spare: the per-window site and pair lists reuse their memory instead of allocating it afresh."""
        buf = self._buffers.get(name)
        if buf is None or buf.shape[0] < max(n, 1):
            buf = wp.zeros(max(n + n // 4, 16), dtype=dtype, device=self.state.device)
            self._buffers[name] = buf
        return buf[: max(n, 1)]

    def _prefix_sum(self, name: str, counts: wp.array, n: int) -> tuple[wp.array, int]:
        """(starts of length n + 1 with starts[0] = 0 and starts[i + 1] = Σ_{k ≤ i} counts[k], total)."""
        start = self._scratch(name, n + 1, wp.int32)
        start[:1].zero_()
        if n:
            wp.utils.array_scan(counts[:n], start[1:], inclusive=True)
        return start, int(start[n:].numpy()[0])

    def prepare(self, filament_pool) -> None:
        """List the sites and the pairs in range at the current positions, mark the occupied sites,
        and rebuild the compartment lists and weights of the bound molecules."""
        st, dev = self.state, self.state.device
        n_cyl = st.cylinders.count
        counts = self._scratch("site_counts", n_cyl, wp.int32)
        self.sites["site_first"] = self._scratch("site_first", n_cyl, wp.int32)
        self.n_cyl = n_cyl
        self.pool = self._struct()
        if n_cyl:
            wp.launch(kb.count_sites, n_cyl, [self.pool, filament_pool, n_cyl], [counts], device=dev)
        self.sites["site_start"], n_sites = self._prefix_sum("site_start", counts, n_cyl)
        for name in ("site_cyl", "site_m", "occupant"):
            self.sites[name] = self._scratch(name, n_sites, wp.int32)
        points = self._scratch("points", n_sites, wp.vec3f)
        site_fil = self._scratch("site_fil", n_sites, wp.int32)
        self._point_at_lists()
        if n_cyl:
            wp.launch(kb.fill_sites, n_cyl, [self.pool, filament_pool, st.beads.x], [points, site_fil], device=dev)
        for motor, group in ((0, st.linkers), (1, st.motors)):
            if group.count:
                wp.launch(kb.mark_occupied, group.count, [self.pool, motor, group.alive, group.comp,
                                                          group.end_cyl.flatten(), group.end_monomer.flatten()],
                          device=dev)
        for prefix, spec in (("l", self.linkers), ("m", self.motors)):
            self._pairs(prefix, spec.range if spec else None, points, site_fil, n_sites, filament_pool)
        self._point_at_lists()
        wp.launch(kb.prepare_bound, 1, [self.pool, filament_pool, st.beads.x, st.linkers.count, st.motors.count],
                  device=dev)

    def _pairs(self, prefix: str, distance: tuple[float, float] | None, points, site_fil, n_sites: int,
               filament_pool) -> None:
        """Pairs of sites in ``distance`` sorted by compartment (then by first site), with their CSR
        starts: one listing pass into buffers sized from the last window's count (a second pass only
        when the pairs outgrew them), one host read of the count, a radix sort by key."""
        dev = self.state.device
        start = self._scratch(prefix + "pair_start", self.grid.count + 1, wp.int32)
        key = prefix + "pair"
        if distance is None or n_sites < 2:
            start.zero_()
            self.pairs[key], self.pairs[key + "_start"] = self._scratch(key, 2, wp.int32), start
            return
        r_min, r_max = (wp.float32(r) for r in distance)
        grid = self.hash[prefix]
        grid.build(points[:n_sites], float(distance[1]))
        counter = self._scratch(key + "_counter", 1, wp.int32)
        capacity = self._pair_capacity.get(prefix, 4 * n_sites)
        while True:
            pairs = self._scratch(key + "_unsorted", 2 * capacity, wp.int32)
            keys = self._scratch(key + "_keys", 2 * capacity, wp.int64)  # radix sort needs twice the length
            order = self._scratch(key + "_order", 2 * capacity, wp.int32)
            counter.zero_()
            wp.launch(kb.list_pairs, n_sites, [grid.id, points[:n_sites], site_fil, r_min, r_max, filament_pool,
                                               capacity, counter, pairs, keys, order], device=dev)
            n = int(counter.numpy()[0])
            if n <= capacity:
                break
            capacity = n + n // 4
        self._pair_capacity[prefix] = max(capacity, n + n // 4)
        sorted_pairs = self._scratch(key, 2 * n, wp.int32)
        if n:
            # int64 keys sorted over the bits they use cost what int32 keys cost, without a size limit
            wp.utils.radix_sort_pairs(keys, order, n, end_bit=max(1, (self.grid.count * n_sites).bit_length()))
            wp.launch(kb.gather_pairs, n, [order, pairs], [sorted_pairs], device=dev)
        wp.launch(kb.pair_starts, self.grid.count + 1, [keys, n, wp.int64(n_sites)], [start], device=dev)
        self.pairs[key], self.pairs[key + "_start"] = sorted_pairs, start

    # ----------------------------------------------------------------------------------------------
    def before_launch(self) -> None:
        """Keep spare linker and motor rows (growing on the host) and refresh the pool."""
        for group in (self.state.linkers, self.state.motors):
            group.reserve(group.count + SPARE_ROWS + group.count // 8)
        self.pool = self._struct()

    def after_launch(self) -> None:
        """Read the live row counts (and the unbindings so far) back into the state."""
        counters = self.counters.numpy()
        self.state.linkers.count, self.state.motors.count = int(counters[0]), int(counters[1])
        self._unbound = (int(counters[kb.REMOVED_LINKERS]), int(counters[kb.REMOVED_MOTORS]))

    def finish_window(self, filament_pool) -> None:
        """Attachment fractions on the (grown or shrunk) cylinders, then drop unbound rows (only where
        the window unbound something or a permanent spring lost its monomer)."""
        st, dev = self.state, self.state.device
        removed = self._scratch("detached", 2, wp.int32)
        removed.zero_()
        for slot, group in ((0, st.linkers), (1, st.motors)):
            if group.count:
                wp.launch(kb.refresh_attachments, group.count,
                          [filament_pool, group.end_cyl.flatten(), group.end_monomer.flatten(),
                           group.end_frac.flatten(), group.alive, removed, slot], device=dev)
        detached = removed.numpy()
        changed = False
        for group, unbound, lost in zip((st.linkers, st.motors), self._unbound, detached):
            if unbound or lost:
                alive = group.host("alive") != 0
                group.replace(**{k: group.host(k)[alive] for k in group.specs})
                changed = True
        if changed:
            self.counters.assign(np.array([st.linkers.count, st.motors.count, 0, 0], dtype=np.int32))
            self._unbound = (0, 0)
        self.pool = self._struct()

    def update_rates(self, filament_pool) -> None:
        """Force-dependent unbinding and walking rates (and motor bound heads) at relaxed positions."""
        st = self.state
        for motor, group in ((0, st.linkers), (1, st.motors)):
            if group.count:
                wp.launch(kb.update_rates, group.count, [self.pool, filament_pool, st.beads.x, motor],
                          device=st.device)


def empty_binding_pool(device: str) -> kb.BindingPool:
    """A pool with no rows, for networks without linkers or motors."""
    bp = kb.BindingPool()
    one_i = lambda: wp.zeros(2, dtype=wp.int32, device=device)  # noqa: E731
    one_f = lambda: wp.zeros(2, dtype=wp.float64, device=device)  # noqa: E731
    for name in ("site_start", "site_first", "site_cyl", "site_m", "occupant", "lpair", "lpair_start", "mpair",
                 "mpair_start", "l_cyl", "l_alive", "l_comp", "l_next", "l_head", "m_cyl", "m_alive", "m_comp",
                 "m_next", "m_heads", "m_head"):
        setattr(bp, name, one_i())
    for name in ("l_frac", "l_u", "l_k", "l_rest", "l_rate", "m_frac", "m_u", "m_k", "m_rest", "m_rate", "m_bound",
                 "m_walk"):
        setattr(bp, name, one_f())
    bp.counters = wp.zeros(kb.COUNTERS, dtype=wp.int32, device=device)
    bp.spacing, bp.offset = 10, 5
    bp.linker_slot0 = bp.motor_slot0 = -1
    bp.linker_force = bp.xi = bp.stall = bp.motor_force = bp.beta = 1.0
    bp.heads_min = bp.heads_max = 1
    return bp
