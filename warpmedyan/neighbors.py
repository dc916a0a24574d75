"""Candidate cylinder pairs for volume exclusion: a Verlet list built from a ``wp.HashGrid``.

The list holds every pair whose midpoints were within ``cutoff + skin`` when it was built. The energy
kernel applies the exact ``cutoff`` on current positions, so as long as no midpoint has moved more than
``skin / 2`` since the build, the list is complete and the energy does not depend on when it was built.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .kernels import neighbors as kn

__all__ = ["CandidatePairs"]

SAME_FILAMENT_SKIP = 2
"""Cylinders of one filament within this many positions of each other do not exclude each other."""


class CandidatePairs:
    """Pairs (i < j) of cylinders that may interact, on the state's device."""

    def __init__(self, device: str, cutoff: float, skin: float = 20.0):
        self.device = device
        self.cutoff = float(cutoff)
        self.skin = float(skin)
        self.grid = wp.HashGrid(64, 64, 64, device=device)
        self.capacity = 1024
        self.pairs = wp.zeros((self.capacity, 2), dtype=wp.int32, device=device)
        self.counter = wp.zeros(1, dtype=wp.int32, device=device)
        self.midpoints = None
        self.count = 0
        self.moved_since_build = np.inf  # an upper bound on any bead's displacement (nm)

    def build(self, x: wp.array, cylinders) -> None:
        """Rebuild from bead positions ``x`` and the cylinder arrays (one host read of the pair count)."""
        n = cylinders.count
        if self.midpoints is None or self.midpoints.shape[0] < n:
            self.midpoints = wp.zeros(max(n, 1), dtype=wp.vec3f, device=self.device)
        wp.launch(kn.cylinder_midpoints, n, [x, cylinders.bead0, cylinders.bead1], [self.midpoints],
                  device=self.device)
        radius = self.cutoff + self.skin
        self.grid.build(self.midpoints[:n], radius)
        while True:
            self.counter.zero_()
            wp.launch(kn.candidate_pairs, n,
                      [self.grid.id, self.midpoints, cylinders.filament, cylinders.position, wp.float32(radius),
                       SAME_FILAMENT_SKIP, self.capacity], [self.pairs, self.counter], device=self.device)
            self.count = int(self.counter.numpy()[0])
            if self.count <= self.capacity:
                break
            self.capacity = 2 * self.count
            self.pairs = wp.zeros((self.capacity, 2), dtype=wp.int32, device=self.device)
        self.moved_since_build = 0.0

    def stale_after(self, displacement: float) -> bool:
        """Whether a further move of up to ``displacement`` nm could leave a pair out of the list."""
        return self.moved_since_build + displacement > 0.5 * self.skin
