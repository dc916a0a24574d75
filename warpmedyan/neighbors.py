"""Candidate cylinder pairs for volume exclusion: a Verlet list built from a ``wp.HashGrid``.

The list holds every pair whose midpoints were within ``cutoff + skin`` and whose closest approach was
below ``reach + skin`` (the scene's ``volume_range``) when it was built. The energy kernel applies the
exact ``cutoff`` and ``reach`` on current positions. As long as no bead has moved more than ``skin / 2``
since the build, no midpoint and no point of a cylinder has either, so neither distance of a pair has
changed by more than ``skin``: the list is complete and the energy does not depend on when it was built.

The L-BFGS trials evaluate a pruned copy instead, the *active* list (as GROMACS prunes its pair list
dynamically between rebuilds): the pairs of the list within ``cutoff + m`` and ``reach + m`` at its last
prune, m = max(``prune_skin``, 2 max_displacement). It is pruned again, inside the minimizer's graph,
once a bead's move since plus one step could exceed m/2; until then it holds every pair within the
cutoff and reach of the trial, so the trials' energies and forces are those of the full list. On the CPU
they are the same bit for bit: the active list keeps the list's order, and a pair out of reach adds
nothing to either sum.

Chemistry may add, remove or renumber cylinders between minimizations; until the list is checked
(:meth:`CandidatePairs.verify`: one launch, one read) it counts as stale. The check keeps it where every
cylinder row is as at the build and no bead has moved too far, which skips most rebuilds of windows in
which no cylinder was made or lost.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .kernels import neighbors as kn
from .launches import PatchedLaunches

__all__ = ["CandidatePairs"]

MAX_GRID_CELLS = 1 << 21
"""Cells of the hashed grid of a batch at most (two int32 per cell: 16 MB)."""

SKIN_NM = 40.0
"""Default skin (nm). The device L-BFGS rebuilds the list once a bead has moved skin/2 − max_displacement
since the build. With 20 nm, actomyosin_1um windows rebuilt 2.5 times per window on average, since the
minimizer moves some beads 50–230 nm in one window; 40 nm halved the rebuilds and cut the minimization
by 10–20% there, and left the ring scene's unchanged (1.3× the candidate pairs, a third of the rebuilds)."""

PRUNE_SKIN_NM = 8.0
"""Default prune skin (nm) of the active list. On the ring scene at steady state 8,444 of the 25,206
candidate pairs lie within range + 8 nm (4,762 within range); the rejected rows were half the cost of a
CPU evaluation (docs/performance.md, fifteenth stop)."""

SAME_FILAMENT_SKIP = 2
"""Cylinders of one filament within this many positions of each other do not exclude each other."""


class CandidatePairs:
    """Pairs (i < j) of cylinders that may interact, on the state's device: the first ``count`` rows of
    ``pairs`` ((capacity, 2), with the count also in ``counter`` on the device). A rebuild writes the
    same arrays unless the pairs outgrow the capacity, so graphs that read them stay valid."""

    def __init__(self, device: str, cutoff: float, reach: float = np.inf, skin: float = SKIN_NM,
                 prune_skin: float = PRUNE_SKIN_NM):
        self.device = device
        self.cutoff = float(cutoff)
        self.reach = float(reach)
        self.skin = float(skin)
        self.prune_skin = float(prune_skin)
        self.grid = wp.HashGrid(64, 64, 64, device=device)
        self._launches = PatchedLaunches(device)
        self.pitch, self.lattice = wp.vec3d(0.0, 0.0, 0.0), wp.vec3i(1, 1, 1)
        self.capacity = 1024
        self.pairs = wp.zeros((self.capacity, 2), dtype=wp.int32, device=device)
        self.counter = wp.zeros(1, dtype=wp.int32, device=device)
        self.midpoints = self.grid_points = None
        self.rows = None  # per cylinder at the build: beads, filament, position, replica (kernels/neighbors.py)
        self.built_cylinders = 0
        self.built_for = None  # (cutoff, reach, skin) of the last build
        self._moved = wp.zeros(1, dtype=wp.float64, device=device)
        self.reference = None  # the bead positions at the last build (the device L-BFGS measures moves from them)
        self._keys = self._order = self._unsorted = None  # the sort's buffers
        # the active list (module docstring): its pairs and count, the positions at its prune and the
        # largest move since (on the device), and the flag of a prune due
        self.active = wp.zeros_like(self.pairs)
        self.active_counter = wp.zeros(1, dtype=wp.int32, device=device)
        self.active_reference = None
        self.active_moved = wp.zeros(1, dtype=wp.float64, device=device)
        self.active_due = wp.zeros(1, dtype=wp.int32, device=device)
        self.count = 0
        self.moved_since_build = np.inf  # bounds every bead's displacement since the build (nm), while verified
        self.unverified = False  # whether cylinders may have changed since the build (:meth:`mark_changed`)

    def build(self, x: wp.array, cylinders, replica: wp.array) -> None:
        """Rebuild from bead positions ``x`` and the cylinder arrays (one host read of the pair count).
        ``replica`` (per bead) keeps the replicas of a batch apart: no pair joins two of them, and the
        grid sees each replica at its own place of the layout (:meth:`lay_out`)."""
        n, dev = cylinders.count, self.device
        if self.midpoints is None or self.midpoints.shape[0] < n:
            self.midpoints = wp.zeros(max(n, 1), dtype=wp.vec3f, device=dev)
            self.grid_points = wp.zeros_like(self.midpoints)
            self.rows = wp.zeros((self.midpoints.shape[0], 5), dtype=wp.int32, device=dev)
        self._launches(kn.cylinder_midpoints, n,
                       [x, cylinders.bead0, cylinders.bead1, replica, self.pitch, self.lattice, cylinders.filament,
                        cylinders.position], [self.midpoints, self.grid_points, self.rows])
        self.built_cylinders = n
        if self.reference is None or self.reference.shape != x.shape or self.reference.dtype != x.dtype:
            self.reference = wp.empty_like(x)
        wp.copy(self.reference, x)
        radius = self.cutoff + self.skin
        self.grid.build(self.grid_points[:n], radius)
        while True:
            self.counter.zero_()
            self._launches(kn.candidate_pairs, n,
                           [wp.uint64(self.grid.id), self.grid_points, self.midpoints, x, cylinders.bead0,
                            cylinders.bead1, replica, cylinders.filament, cylinders.position, wp.float32(radius),
                            wp.float64(min(self.reach + self.skin, radius)), SAME_FILAMENT_SKIP, self.capacity],
                           [self.pairs, self.counter])
            self.count = int(self.counter.numpy()[0])
            if self.count <= self.capacity:
                break
            self.capacity = 2 * self.count
            self.pairs = wp.zeros((self.capacity, 2), dtype=wp.int32, device=dev)
            self.active = wp.zeros_like(self.pairs)
        if self.count > 1:
            self._sort(n)
        self.moved_since_build = 0.0
        self.unverified = False
        self.built_for = (self.cutoff, self.reach, self.skin)

    def forget_active(self, x: wp.array) -> None:
        """Mark the active list for a prune before the next trial (at the start of a minimization and
        after each build), with room for the positions ``x`` it will be pruned at (allocated here, outside
        any graph capture)."""
        ref = self.active_reference
        if ref is None or ref.shape != x.shape or ref.dtype != x.dtype:
            self.active_reference = wp.empty_like(x)
        self.active_moved.fill_(np.inf)

    def mark_changed(self) -> None:
        """Chemistry (or a write of the positions) may have changed the cylinders or moved beads: the list
        is stale until :meth:`verify` or a build."""
        self.unverified = True

    def verify(self, x: wp.array, cylinders, replica: wp.array) -> None:
        """After :meth:`mark_changed`: keep the list if every cylinder row is the build's (same count,
        beads, filament, position, replica) and set ``moved_since_build`` to the largest move of a
        cylinder's bead since the build (nm; one launch and one host read), else mark it for a rebuild
        (infinite). A list kept holds every pair that a new build would hold within the cutoff and reach."""
        if not self.unverified:
            return
        self.unverified = False
        n = cylinders.count
        if (self.rows is None or n != self.built_cylinders or self.reference.shape != x.shape
                or self.reference.dtype != x.dtype):
            self.moved_since_build = np.inf
            return
        self._moved.zero_()
        if n:
            self._launches(kn.moves_since_build, n,
                           [x, self.reference, cylinders.bead0, cylinders.bead1, cylinders.filament,
                            cylinders.position, replica, self.rows], [self._moved])
        moved = float(self._moved.numpy()[0])
        self.moved_since_build = np.inf if moved >= kn.UNLISTED else moved

    def _sort(self, cylinders: int) -> None:
        """Put the pairs in (i, j) order (a stable radix sort on i · cylinders + j)."""
        dev, count = self.device, self.count
        if self._keys is None or self._keys.shape[0] < 2 * count:
            self._keys = wp.zeros(2 * self.capacity, dtype=wp.int64, device=dev)
            self._order = wp.zeros(2 * self.capacity, dtype=wp.int32, device=dev)
        self._launches(kn.pair_keys, count, [self.pairs, wp.int64(cylinders)], [self._keys, self._order])
        wp.utils.radix_sort_pairs(self._keys, self._order, count)
        if self._unsorted is None or self._unsorted.shape[0] != self.capacity:
            self._unsorted = wp.zeros_like(self.pairs)
        wp.copy(self._unsorted, self.pairs, count=2 * count)
        self._launches(kn.gather_pairs, count, [self._unsorted, self._order], [self.pairs])

    def lay_out(self, replicas: int, extent: tuple[float, float, float]) -> None:
        """Place the replicas of a batch in a lattice for the grid: ``extent`` (nm, the boundary's) plus
        twice the search radius plus 1 µm apart, as few along each axis as keep the lattice near
        cubic, and size the hashed grid (at most MAX_GRID_CELLS cells) to hold the whole lattice, so
        that cells of different replicas rarely share a hash."""
        radius = self.cutoff + self.skin
        pitch = np.asarray(extent, dtype=float) + 2.0 * radius + 1000.0
        lattice = np.ones(3, dtype=int)
        while lattice.prod() < replicas:  # grow the axis along which the lattice is shortest
            lattice[np.argmin(lattice * pitch)] += 1
        self.pitch, self.lattice = wp.vec3d(*pitch), wp.vec3i(*(int(k) for k in lattice))
        dims = np.maximum(64, np.ceil(lattice * pitch / radius)).astype(int)
        while dims.prod() > MAX_GRID_CELLS:
            dims = np.maximum(1, dims // 2)
        self.grid = wp.HashGrid(*(int(d) for d in dims), device=self.device)

    def stale_after(self, displacement: float) -> bool:
        """Whether a further move of up to ``displacement`` nm could leave a pair out of the list (always
        while it is unverified, or if its cutoff, reach or skin was changed since the build)."""
        return (self.unverified or self.built_for != (self.cutoff, self.reach, self.skin)
                or self.moved_since_build + displacement > 0.5 * self.skin)
