"""The near sites of a window: each binding species' candidate sites per compartment, for one replica or
for several at once (kernels/binding.py has the listing's kernels and its model).

A listing takes the sites of R replicas as one common list, replica r's n_r sites at site0[r] ..
site0[r + 1] − 1, and lists them in one set of launches: two radix sorts, one scan and nine kernels
whatever R. The keys of both sorts start with the replica, so that no cell and no compartment joins two
replicas, and each replica's sites keep the order they have alone: every value a replica gets (its
partner counts, ranks, near lists, compartment starts and Fenwick trees) is the one its own listing gives,
bit for bit, laid out in runs of the common arrays:

- rows (``partners``, ``rank``): S · site0[r] + s · n_r + i for site i as a site of species s (S species);
- entries and slots (``near``, ``site_entries``): entry0(r) + n_r · first_slot[s] + ..., with entry0(r) =
  first_slot[S] · site0[r] (kernels/binding.py ``entry0``);
- compartment starts (``near_start``): r · S · (compartments + 1) + s · (compartments + 1) + c;
- Fenwick trees (``fen``): entry0(r) + S · r + n_r · first_slot[s] + s + j.

A simulation lists its own sites (R = 1, the runs are its lists). A batch lists all its replicas'
(warpmedyan/batch.py): it gathers their sites into the common list, lists them, and scatters each
replica's runs back into its own lists, one launch of copies each way (warpmedyan/copies.py), so that
each replica's engine, pool and host mirror see the lists of a replica alone.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .copies import CopyTable, Scratch
from .kernels import binding as kb
from .launches import PatchedLaunches

__all__ = ["BatchListing", "CELL_KEYS", "NearListing", "RUNS"]

RUNS = {"near": wp.int32, "site_entries": wp.int32, "near_start": wp.int32, "partners": wp.int32, "fen": wp.int64}
"""The lists a listing leaves in its scratch, under these names (with their types), and a replica's binding reads."""

CELL_KEYS = 2 ** 31
"""Cells of all replicas' site grids at most: the cell keys are int32 (a larger batch lists its replicas one by one)."""


class NearListing:
    """The near-site listing of :mod:`near_sites` over ``scratch`` (its work arrays and the lists of
    :data:`RUNS`), for the binding species ``species`` (kernels/binding.py ``SiteSpecies``, with its
    ``first_slot`` cumulative slots and ``total_cells`` cells) and ``compartments`` compartments."""

    def __init__(self, species: kb.SiteSpecies, first_slot: list[int], total_cells: int, compartments: int,
                 scratch: Scratch, launches: PatchedLaunches):
        self.species, self.first_slot, self.total_cells = species, first_slot, total_cells
        self.species_count = len(first_slot) - 1  # S, the species listed together
        self.compartments = compartments
        self.scratch, self._launches = scratch, launches
        self.site0 = np.zeros(1, dtype=np.int64)  # the last listing's site offsets (replicas + 1)

    def _upload_offsets(self, counts: list[int]) -> wp.array:
        """site0 on the device for replicas of ``counts`` sites (one upload; the kernels derive each replica's
        first entry from it, kernels/binding.py ``entry0``)."""
        self.site0 = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        site0 = self.scratch.array("site0", len(counts) + 1, wp.int32)
        site0.assign(self.site0.astype(np.int32))
        return site0

    def count_partners(self, counts: list[int], points: wp.array, fil: wp.array) -> tuple[wp.array, wp.array]:
        """(partners, rank) of the rows (see :mod:`near_sites`) of replicas of ``counts`` sites at ``points``
        on filaments ``fil`` (the common list): each row's rank in its replica's species' cell order (the
        sites sorted by the cell of the species' site grid they lie in, then by index: one stable radix
        sort on the replica's, then the species' cell index) and its partners that follow it in that order,
        the sites of its replica on other filaments between the species' r_min and r_max nm of it
        (kernels/binding.py ``count_partners``). One thread per row meets the sites after it in its cell
        and in the 13 cells after its own, half the sites that a query of the 27 cells around it would meet."""
        site0 = self._upload_offsets(counts)
        return self._count_partners(len(counts), site0, points, fil)

    def _count_partners(self, replicas: int, site0: wp.array, points: wp.array, fil: wp.array):
        scratch, sp = self.scratch, self.species
        rows, cells = self.species_count * int(self.site0[-1]), replicas * self.total_cells
        if cells > CELL_KEYS:
            raise ValueError(f"{replicas} replicas of {self.total_cells} site cells overflow the int32 cell keys")
        keys = scratch.array("cell_keys", 2 * rows, wp.int32)  # the sort needs twice the length
        order = scratch.array("cell_order", 2 * rows, wp.int32)
        start = scratch.array("cell_start", cells, wp.int32)
        end = scratch.array("cell_end", cells, wp.int32)
        self._launches(kb.cell_keys, max(rows, cells), [points, sp, site0, replicas, rows], [keys, order, start, end])
        wp.utils.radix_sort_pairs(keys, order, rows, end_bit=max(1, cells.bit_length()))
        sorted_x = scratch.array("cell_x", rows, wp.vec3f)
        sorted_fil = scratch.array("cell_fil", rows, wp.int32)
        rank = scratch.array("rank", rows, wp.int32)
        self._launches(kb.cell_ranges, rows, [keys, rows, site0, replicas, sp, order, points, fil],
                       [start, end, sorted_x, sorted_fil, rank])
        partners = scratch.array("partners", rows, wp.int32)
        self._launches(kb.count_partners, rows, [keys, start, end, order, sorted_x, sorted_fil, sp, site0, replicas],
                       [partners])
        return partners, rank

    def run(self, counts: list[int], points: wp.array, fil: wp.array, occupant: wp.array, filament_pool) -> None:
        """List the near sites of replicas of ``counts`` sites (each at least 2) at ``points``, on filaments
        ``fil``, with occupants ``occupant`` (the common list; ``filament_pool``: any replica's, for the
        compartments): every species' entries, each replica's sorted by compartment, then cell order, their
        compartment starts, and the Fenwick trees of their free weights (each entry's partners where its
        site is free), into the lists of :data:`RUNS`. Each site enters the compartments its pairs'
        midpoints can lie in, and one radix sort orders the entries of all replicas and species. The sort
        carries each entry's slot, from which ``entry_sites`` finds its site and each site its entries
        (``site_entries``), with which the engine keeps the free weights as sites are taken and freed. No
        pair is stored, and nothing is read back to the host."""
        scratch, sp, comps, replicas = self.scratch, self.species, self.compartments, len(counts)
        site0 = self._upload_offsets(counts)
        partners, rank = self._count_partners(replicas, site0, points, fil)
        total = int(self.site0[-1])
        rows, entries = self.species_count * total, self.first_slot[-1] * total
        keys = scratch.array("near_keys", 2 * entries, wp.int64)  # the radix sort needs twice the length
        slots_of = scratch.array("near_slots", 2 * entries, wp.int32)
        self._launches(kb.near_entries, rows, [filament_pool, points, sp, site0, replicas, rank],
                       [keys, slots_of])
        # int64 keys sorted over the bits they use cost what int32 keys cost, without a size limit
        wp.utils.radix_sort_pairs(keys, slots_of, entries, end_bit=max(1, ((comps + 1) * rows).bit_length()))
        starts = replicas * self.species_count * (comps + 1)
        start = scratch.array("near_start", starts, wp.int32)
        self._launches(kb.compartment_starts, starts, [keys, entries, site0, comps, sp], [start])
        sites = scratch.array("near", entries, wp.int32)
        site_entries = scratch.array("site_entries", entries, wp.int32)
        self._launches(kb.entry_sites, entries, [keys, slots_of, sp, site0, replicas, comps],
                       [sites, site_entries])
        weights = scratch.array("near_weights", entries, wp.int64)
        self._launches(kb.entry_partners, entries, [sites, partners, occupant, sp, site0, replicas], [weights])
        cum = scratch.starts("near_cum", weights, entries, wp.int64)
        fen = scratch.array("fen", entries + self.species_count * replicas, wp.int64)
        self._launches(kb.fenwick_build, entries, [cum, sp, site0, replicas], [fen])

    def run_lengths(self, r: int) -> dict[str, tuple[int, int]]:
        """(first, length) of replica r's run of each list of :data:`RUNS` in the last listing."""
        n, first = int(self.site0[r + 1] - self.site0[r]), int(self.site0[r])
        per = self.species_count * (self.compartments + 1)
        entry0, entries = self.first_slot[-1] * first, self.first_slot[-1] * n
        return {"near": (entry0, entries), "site_entries": (entry0, entries), "near_start": (r * per, per),
                "partners": (self.species_count * first, self.species_count * n),
                "fen": (entry0 + self.species_count * r, entries + self.species_count)}


class BatchListing:
    """The near sites of a batch's replicas in one listing (:class:`NearListing` over common lists): their
    sites gathered into the common list in one launch, listed, and each replica's runs scattered back
    into its own lists (its binding's scratch, the names of :data:`RUNS`) in one launch."""

    def __init__(self, device: str):
        self.scratch = Scratch(device)
        self._launches = PatchedLaunches(device)
        self._gather, self._scatter = CopyTable(device), CopyTable(device)
        self._listing: NearListing | None = None

    def list(self, bindings: list, filament_pool) -> None:
        """List the near sites of ``bindings`` (each replica's ``BindingChemistry``, its sites prepared, at
        least 2 of them, species the same; ``filament_pool``: any replica's, for the compartments) and leave
        each one's lists as its own listing would. Replicas whose cells exceed :data:`CELL_KEYS` together
        list their sites one by one."""
        first = bindings[0]
        if len(bindings) * first.total_cells > CELL_KEYS:
            for b in bindings:
                b.list_near(filament_pool)
            return
        if self._listing is None:
            self._listing = NearListing(first.site_species, first.first_slot, first.total_cells, first.grid.count,
                                        self.scratch, self._launches)
        counts = [b.n_sites for b in bindings]
        total = sum(counts)
        common = {name: self.scratch.array("common_" + name, total, dtype)
                  for name, dtype in (("site_x", wp.vec3f), ("site_fil", wp.int32), ("occupant", wp.int32))}
        at = 0
        for b, n in zip(bindings, counts):
            for name, out in common.items():
                self._gather.copy(out, b.sites[name], n, dst_row=at)
            at += n
        self._gather.launch()
        self._listing.run(counts, common["site_x"], common["site_fil"], common["occupant"], filament_pool)
        for r, b in enumerate(bindings):
            for name, (start, length) in self._listing.run_lengths(r).items():
                self._scatter.copy(b.scratch.reserve(name, length, RUNS[name]), self.scratch.buffer(name), length,
                                   src_row=start)
        self._scatter.launch()
        for b in bindings:
            b.take_runs()
