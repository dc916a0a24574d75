"""Diffusion split from the reactions (``[chemistry] diffusion_step`` = h > 0).

By default every diffusion jump of a free molecule is an event of the engine (ReactionNetwork
.add_diffusion): on the paper's scenes nearly all events are jumps (20,017 of the ring scene's 20,087
per window, 17,851 of them α-actinin's; docs/chemistry.md §8). Free molecules diffuse independently of
each other, so their transport over an interval h has an exact law of its own: each molecule of species
s in compartment i ends in j with probability T_ij = [exp(G h)]_ij, G the generator of one molecule's
jumps (k_ij = (D/Δx²)·σ_ij/φ_i, the rates of add_diffusion), and the molecules of a compartment are
spread by a multinomial draw.

With a split, the network has no diffusion channels; the engine advances the reactions exactly (or by
leaps) over each interval [k h, (k + 1) h] of an absolute grid, and the transport moves the free
molecules at every grid time (Lie splitting). Pure diffusion is then exact at the grid times; with
reactions the error is first order in h: within an interval, reactions see the molecules where the
last transport left them. docs/performance.md measures what that costs in accuracy.

The generator is reversible with respect to the compartments' inside volumes (V_i k_ij = V_j k_ji), so
A = V^½ G V^−½ is symmetric: with A = U Λ Uᵀ, T = V^−½ U exp(Λh) Uᵀ V^½, from one symmetric
eigendecomposition per species (dense: scene_chemistry.MAX_SPLIT_COMPARTMENTS bounds the grid).
"""

from __future__ import annotations

import numpy as np

from .chemistry import CompartmentGrid, ReactionNetwork

__all__ = ["DiffusionPropagator", "transition_matrix"]

STREAM = 0x5D1FF
"""Tags the transport's random streams, apart from the engines' (seed, STREAM, grid index)."""


def transition_matrix(grid: CompartmentGrid, diffusion: float, step: float) -> np.ndarray:
    """T = exp(G·step) over the compartments with volume inside, (live, live): T[i, j] the probability
    that a molecule in live compartment i is in live compartment j ``step`` seconds later, for a
    diffusion constant ``diffusion`` (nm²/s) and the jump rates of ReactionNetwork.add_diffusion.
    Rows sum to 1."""
    live = np.flatnonzero(grid.fraction > 0)
    index = -np.ones(grid.count, dtype=int)
    index[live] = np.arange(len(live))
    G = np.zeros((len(live), len(live)))
    for i, j, k_ij, k_ji in grid.face_rates(diffusion):
        a, b = index[i], index[j]
        G[a, b] += k_ij
        G[b, a] += k_ji
    G[np.diag_indices_from(G)] = -G.sum(axis=1)
    root = np.sqrt(grid.fraction[live])  # V^½ up to a constant, which cancels
    A = root[:, None] * G / root[None, :]
    lam, U = np.linalg.eigh(0.5 * (A + A.T))
    T = (U * np.exp(np.minimum(lam, 0.0) * step)) @ U.T
    T = T / root[:, None] * root[None, :]
    T = np.clip(T, 0.0, None)
    return T / T.sum(axis=1, keepdims=True)


class DiffusionPropagator:
    """The transport of a split (module docstring) for the diffusing, non-clamped species of
    ``network``: ``diffusion`` maps species name → D (nm²/s), ``step`` is h (s).

    ``apply(counts, index)`` returns the (slots,) copy numbers after the transport at grid time index·h.
    Its random stream is a function of (seed, index) alone, so a resumed run draws what the
    uninterrupted one drew, and replicas with their own seeds draw independently."""

    def __init__(self, network: ReactionNetwork, grid: CompartmentGrid, diffusion: dict[str, float], step: float,
                 seed: int):
        self.step, self.seed = float(step), int(seed)
        self.live = np.flatnonzero(grid.fraction > 0)
        self.blocks = []  # (slots of the species' live compartments, T's rows in order, each row's order)
        for name, d in diffusion.items():
            slots = network.slot(name, 0) + self.live
            if d > 0 and len(self.live) > 1 and not set(slots.tolist()) & network.clamped:
                T = transition_matrix(grid, d, self.step)
                order = np.argsort(-T, axis=1, kind="stable")
                self.blocks.append((slots, np.take_along_axis(T, order, axis=1), order.ravel()))

    def index(self, t: float) -> int | None:
        """The grid index k of time t (s) if t = k·h (to 1e-6 of a step), else None."""
        k = round(t / self.step)
        return int(k) if k >= 1 and abs(t / self.step - k) < 1e-6 else None

    def stops(self, start: float, end: float) -> list[float]:
        """The times an advance from ``start`` to ``end`` (s) stops at: the grid times inside, then ``end``."""
        first = int(np.floor(start / self.step + 1e-6)) + 1
        inside = [k * self.step for k in range(first, int(np.ceil(end / self.step - 1e-6)))]
        return inside + [end]

    def apply(self, counts: np.ndarray, index: int) -> np.ndarray:
        """Copy numbers (slots,) after moving every free molecule of the split species by T: the n_i
        molecules in compartment i go to the compartments j by a multinomial(n_i, T[i]) draw.

        Each row's compartments are drawn in the order of decreasing T[i, j] (a multinomial's law does
        not depend on the order of its categories): numpy draws them one binomial at a time and stops once
        every molecule is placed, after 10–26 of a ring-scene row's 60 compartments on average instead of
        36–48 (its 4 species, 390 µs → 220–250 µs per transport on this development VM)."""
        rng = np.random.default_rng([self.seed, STREAM, int(index)])
        out = np.array(counts, dtype=np.int64)
        for slots, T_ordered, order in self.blocks:
            if not out[slots].any():
                continue  # nothing to move (a draw of none would leave them as they are)
            drawn = rng.multinomial(out[slots], T_ordered)  # drawn[i, k]: molecules of i that go to order[i, k]
            out[slots] = np.bincount(order, weights=drawn.ravel(), minlength=len(slots)).astype(np.int64)
        return out
