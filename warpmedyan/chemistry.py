"""Compartment reaction–diffusion: the grid, the reaction network, and the exact NRM engine.

This is the first part of the chemistry (diffusing species, mass-action reactions within a
compartment, diffusion between face neighbours); filament reactions come with later work.

Units: nm, s, µM; D in nm²/s. One µM in a volume V (nm³) is V × 6.022e-7 molecules.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from .kernels import reactions as kr
from .scene import Boundary

__all__ = ["CompartmentGrid", "ReactionNetwork", "NRMEngine"]


class CompartmentGrid:
    """A regular grid of compartments covering the boundary's bounding box, [0, extent].

    ``fraction[c]``: the fraction of compartment c's volume inside the boundary (the wall itself, not
    the a0-shifted barrier), by the midpoint rule on ``samples``³ points; ``faces``: (i, j, axis,
    open fraction) for face neighbours i < j, the open fraction by the midpoint rule on the shared
    face. Compartments wholly outside have fraction 0 and take part in nothing.
    """

    def __init__(self, boundary: Boundary, size: tuple[float, float, float], samples: int = 12):
        self.size = np.asarray(size, dtype=float)
        self.shape = tuple(int(math.ceil(e / h - 1e-9)) for e, h in zip(boundary.extent, self.size))
        self.count = int(np.prod(self.shape))
        u = (np.arange(samples) + 0.5) / samples
        cube = np.stack(np.meshgrid(u, u, u, indexing="ij"), axis=-1).reshape(-1, 3)
        square = np.stack(np.meshgrid(u, u, indexing="ij"), axis=-1).reshape(-1, 2)
        corners = np.stack(np.meshgrid(*[np.arange(n) for n in self.shape], indexing="ij"), axis=-1).reshape(-1, 3)
        self.corner = corners * self.size  # (count, 3) lower corner of each compartment, nm
        inside = boundary.wall_distance((self.corner[:, None, :] + cube[None] * self.size).reshape(-1, 3)) >= 0
        self.fraction = inside.reshape(self.count, -1).mean(axis=1)
        faces = []
        for axis in range(3):
            other = [a for a in range(3) if a != axis]
            for c in range(self.count):
                idx = corners[c]
                if idx[axis] + 1 >= self.shape[axis]:
                    continue
                nb = idx.copy()
                nb[axis] += 1
                j = int(np.ravel_multi_index(nb, self.shape))
                pts = np.repeat(self.corner[c][None], len(square), axis=0)
                pts[:, axis] += self.size[axis]
                pts[:, other] += square * self.size[other]
                open_fraction = float((boundary.wall_distance(pts) >= 0).mean())
                if open_fraction > 0 and self.fraction[c] > 0 and self.fraction[j] > 0:
                    faces.append((c, j, axis, open_fraction))
        self.faces = faces

    @property
    def volume(self) -> np.ndarray:
        """Volume inside the boundary of each compartment (nm³), shape (count,)."""
        return self.fraction * float(np.prod(self.size))


@dataclass
class ReactionNetwork:
    """Channels over slots (species × compartments); slot = species_index * compartments + compartment.

    Build with :meth:`add_reaction` and :meth:`add_diffusion`; rates are per-copy propensity constants
    (1/s for first order, 1/s per copy for second order) so that a = c · x0 · x1.
    """

    species: list[str]
    compartments: int
    r0: list[int] = field(default_factory=list)
    r1: list[int] = field(default_factory=list)
    p0: list[int] = field(default_factory=list)
    p1: list[int] = field(default_factory=list)
    rate: list[float] = field(default_factory=list)
    kind: list[str] = field(default_factory=list)

    def slot(self, species: str, compartment: int) -> int:
        return self.species.index(species) * self.compartments + compartment

    @property
    def slots(self) -> int:
        return len(self.species) * self.compartments

    @property
    def channels(self) -> int:
        return len(self.rate)

    def add_reaction(self, reactants: list[str], products: list[str], rate: float, kind: str,
                     compartments: range | None = None) -> None:
        """The same reaction in every compartment (or the given ones); at most two reactants/products."""
        if len(reactants) > 2 or len(products) > 2:
            raise ValueError("a channel has at most two reactants and two products")
        for c in compartments if compartments is not None else range(self.compartments):
            r = [self.slot(s, c) for s in reactants] + [-1, -1]
            p = [self.slot(s, c) for s in products] + [-1, -1]
            self._add(r[0], r[1], p[0], p[1], rate, kind)

    def add_diffusion(self, species: str, diffusion: float, grid: CompartmentGrid) -> None:
        """Jumps i → j and j → i across each open face at (D/h²)·σ_ij/φ_i, σ the open fraction of the
        face and φ the inside fraction of the source compartment. Then V_i k_ij = V_j k_ji, so the
        stationary occupancy is proportional to the inside volume (a finite-volume flux D·A·Δc/h)."""
        for i, j, axis, open_fraction in grid.faces:
            base = diffusion / grid.size[axis] ** 2 * open_fraction
            self._add(self.slot(species, i), -1, self.slot(species, j), -1, base / grid.fraction[i], "diffusion")
            self._add(self.slot(species, j), -1, self.slot(species, i), -1, base / grid.fraction[j], "diffusion")

    def _add(self, r0: int, r1: int, p0: int, p1: int, rate: float, kind: str) -> None:
        if not (rate >= 0 and math.isfinite(rate)):
            raise ValueError(f"rate of a {kind} channel must be finite and >= 0 (got {rate})")
        self.r0.append(r0)
        self.r1.append(r1)
        self.p0.append(p0)
        self.p1.append(p1)
        self.rate.append(float(rate))
        self.kind.append(kind)

    def dependencies(self) -> tuple[np.ndarray, np.ndarray]:
        """CSR (start, list): the channels whose propensity depends on a slot that channel j changes
        (j itself always included)."""
        readers: dict[int, set[int]] = {}
        for k in range(self.channels):
            for s in (self.r0[k], self.r1[k]):
                if s >= 0:
                    readers.setdefault(s, set()).add(k)
        start, deps = [0], []
        for j in range(self.channels):
            touched = {s for s in (self.r0[j], self.r1[j], self.p0[j], self.p1[j]) if s >= 0}
            affected = {j}.union(*(readers.get(s, set()) for s in touched))
            deps.extend(sorted(affected))
            start.append(len(deps))
        return np.array(start, dtype=np.int32), np.array(deps, dtype=np.int32)


class NRMEngine:
    """Exact Gibson–Bruck NRM for ``replicas`` independent copies of a network, one thread each.

    counts: initial copy numbers, (slots,) or (replicas, slots). The RNG stream of replica r in
    launch n is ``wp.rand_init(seed, stream)`` with stream = r + replicas × n (kept in ``stream``, so
    a copy of the engine's arrays is a checkpoint).
    """

    def __init__(self, network: ReactionNetwork, counts: np.ndarray, device: str, seed: int, replicas: int = 1):
        self.network, self.device, self.seed, self.replicas = network, device, int(seed) & 0x7FFFFFFF, replicas
        n, m = network.slots, network.channels
        counts = np.broadcast_to(np.asarray(counts, dtype=np.int32), (replicas, n))
        if (counts < 0).any():
            raise ValueError("copy numbers must be >= 0")
        arr = lambda a, dt: wp.array(np.asarray(a), dtype=dt, device=device)  # noqa: E731
        self.counts = arr(counts.reshape(-1), wp.int32)
        self.r0, self.r1 = arr(network.r0, wp.int32), arr(network.r1, wp.int32)
        self.p0, self.p1 = arr(network.p0, wp.int32), arr(network.p1, wp.int32)
        self.rate = arr(network.rate, wp.float64)
        start, deps = network.dependencies()
        self.dep_start, self.dep = arr(start, wp.int32), arr(deps if len(deps) else [0], wp.int32)
        self.time = wp.zeros(replicas, dtype=wp.float64, device=device)
        self.stream = arr(np.arange(replicas), wp.int32)
        self.prop = wp.zeros(replicas * m, dtype=wp.float64, device=device)
        self.tau = wp.zeros(replicas * m, dtype=wp.float64, device=device)
        self.heap = wp.zeros(replicas * m, dtype=wp.int32, device=device)
        self.where = wp.zeros(replicas * m, dtype=wp.int32, device=device)
        self.fired = wp.zeros(replicas * m, dtype=wp.int64, device=device)
        self._restart()

    def _restart(self) -> None:
        """Recompute every propensity and putative time (after copy numbers change from outside)."""
        net = self.network
        if net.channels:
            wp.launch(kr.nrm_start, self.replicas,
                      [self.counts, self.r0, self.r1, self.rate, net.slots, net.channels, self.time, self.seed,
                       self.replicas], [self.stream, self.prop, self.tau, self.heap, self.where], device=self.device)

    def advance(self, dt: float) -> None:
        """Advance every replica exactly by dt seconds."""
        net = self.network
        if net.channels:
            wp.launch(kr.nrm_advance, self.replicas,
                      [self.counts, self.r0, self.r1, self.p0, self.p1, self.rate, self.dep_start, self.dep,
                       net.slots, net.channels, wp.float64(dt), self.seed, self.replicas, self.stream],
                      [self.time, self.prop, self.tau, self.heap, self.where, self.fired], device=self.device)
        else:
            wp.launch(kr.advance_clock, self.replicas, [wp.float64(dt)], [self.time], device=self.device)

    def copy_numbers(self) -> np.ndarray:
        """(replicas, slots) copy numbers."""
        return self.counts.numpy().reshape(self.replicas, -1)

    def events(self) -> np.ndarray:
        """(replicas, channels) cumulative firings."""
        return self.fired.numpy().reshape(self.replicas, -1)

