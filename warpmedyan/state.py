"""The mutable state of a network: structure-of-arrays device arrays with capacities.

Entities and their arrays (shapes are (capacity,) or (capacity, 2); the first ``count`` rows are live):

- beads:     x (vec3, nm), free (scalar, 1 = free, 0 = pinned)
- cylinders: bead0, bead1 (bead indices, pointed → barbed), monomers, filament (−1: removed, awaiting
             compaction), position (index along its filament, increasing toward the barbed end), next and
             prev (neighbouring cylinders toward the barbed / pointed end, −1 at the ends), first (filament
             monomer index of its pointed-side monomer)
- filaments: pointed, barbed (end cylinders), minus, plus (monomer indices: the filament holds monomers
             minus ≤ m < plus, counted cumulatively so that growth and shrinkage at either end are
             recorded), formin (1: formin-bound barbed end), alive (0: destroyed), ident (persistent id),
             birth (s); per end (pointed, barbed): ratchet (polymerization rate factor), end_comp
             (compartment), end_next (chemistry bookkeeping, kernels/filament_chemistry.py)
- linkers:   end_cyl (int32, 2), end_frac (2), stiffness (pN/nm), rest_length (nm), end_monomer (2: the
             attachment's monomer coordinate along its filament, a binding site m at m + ½), alive (0:
             unbound, awaiting compaction), comp (compartment), list_next, unbinding (1/s), all float64
             but the indices
- motors:    the linker arrays plus heads (int32), bound_heads and walking (2, 1/s per end);
             stiffness = k_head × bound_heads
- loads:     bead, force (vec3, pN), reference (vec3, nm): constant external forces

Each entity's arrays share one capacity and grow together on the host (doubling) when an addition would
fill them past :data:`GROWTH_THRESHOLD`; nothing is ever dropped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from .device import precision_types
from .scene import MAX_MONOMERS_PER_CYLINDER, MONOMER_LENGTH_NM, Filament, Scene

__all__ = ["EntityArrays", "State", "array_layout", "build_state", "GROWTH_THRESHOLD"]

GROWTH_THRESHOLD = 0.9
"""Fraction of a capacity at which the arrays of an entity grow."""


class EntityArrays:
    """Device arrays of one entity with a common capacity.

    specs: name → (Warp dtype, trailing shape); arrays are reachable as attributes.
    """

    def __init__(self, specs: dict[str, tuple[type, tuple[int, ...]]], capacity: int, device: str):
        self.specs = specs
        self.device = device
        self.count = 0
        self.capacity = max(int(capacity), 8)
        self.arrays = {name: wp.zeros((self.capacity, *shape), dtype=dtype, device=device)
                       for name, (dtype, shape) in specs.items()}

    def __getattr__(self, name: str) -> wp.array:
        try:
            return self.__dict__["arrays"][name]
        except KeyError:
            raise AttributeError(name) from None

    def reserve(self, needed: int) -> None:
        """Make room for ``needed`` rows, keeping a fill fraction below GROWTH_THRESHOLD (arrays are
        reallocated then: read them through this object, not from references kept elsewhere)."""
        if needed <= GROWTH_THRESHOLD * self.capacity:
            return
        capacity = self.capacity
        while needed > GROWTH_THRESHOLD * capacity:
            capacity *= 2
        for name, (dtype, shape) in self.specs.items():
            grown = wp.zeros((capacity, *shape), dtype=dtype, device=self.device)
            if self.count:
                wp.copy(grown[: self.count], self.arrays[name][: self.count])
            self.arrays[name] = grown
        self.capacity = capacity

    def append(self, **rows: np.ndarray) -> None:
        """Append host rows (every array of the entity must be given, same leading length)."""
        n = len(next(iter(rows.values())))
        if set(rows) != set(self.specs):
            raise ValueError(f"append needs exactly {sorted(self.specs)}")
        self.reserve(self.count + n)
        if n == 0:
            return
        for name, values in rows.items():
            self.arrays[name][self.count : self.count + n].assign(np.asarray(values))
        self.count += n

    def replace(self, **rows: np.ndarray) -> None:
        """Make the given host rows (every array, same leading length) the live rows."""
        if set(rows) != set(self.specs):
            raise ValueError(f"replace needs exactly {sorted(self.specs)}")
        self.count = 0
        self.append(**rows)

    def host(self, name: str) -> np.ndarray:
        """A host copy of the live rows of one array."""
        return self.arrays[name][: self.count].numpy()


def array_layout(*parts) -> tuple:
    """What a struct over these arrays depends on: each array's address and shape (those of every column
    of an :class:`EntityArrays`); other parts (capacities, counts) as they are. Equal layouts mean a
    struct built over the arrays still points at the live ones (a reallocation changes the address)."""
    out = []
    for part in parts:
        if isinstance(part, EntityArrays):
            out.extend((a.ptr, a.shape) for a in part.arrays.values())
        else:
            out.append(part)
    return tuple(out)


@dataclass
class State:
    """All entity arrays of one network on one device, in one precision."""

    device: str
    precision: str
    beads: EntityArrays
    cylinders: EntityArrays
    filaments: EntityArrays
    linkers: EntityArrays
    motors: EntityArrays
    loads: EntityArrays

    @property
    def scalar(self) -> type:
        return precision_types(self.precision)[0]

    @property
    def vec3(self) -> type:
        return precision_types(self.precision)[1]

    def bead_positions(self) -> np.ndarray:
        """Bead coordinates (beads, 3), nm, as float64 numpy."""
        return self.beads.host("x").astype(np.float64)

    def set_bead_positions(self, x: np.ndarray) -> None:
        """Overwrite every bead's coordinates (nm); external-load reference positions stay as built."""
        x = np.asarray(x, dtype=np.float64).reshape(self.beads.count, 3)
        self.beads.x.assign(np.concatenate([x, np.zeros((self.beads.capacity - len(x), 3))]))


def _entity_specs(scalar: type, vec3: type) -> dict[str, dict]:
    i32 = wp.int32
    f64 = wp.float64
    spring = {"end_cyl": (i32, (2,)), "end_frac": (f64, (2,)), "stiffness": (f64, ()), "rest_length": (f64, ()),
              "end_monomer": (f64, (2,)), "alive": (i32, ()), "comp": (i32, ()), "list_next": (i32, ()),
              "unbinding": (f64, ())}
    return {
        "beads": {"x": (vec3, ()), "free": (scalar, ())},
        "cylinders": {name: (i32, ()) for name in ("bead0", "bead1", "monomers", "filament", "position", "next",
                                                    "prev", "first")},
        "filaments": {**{name: (i32, ()) for name in ("pointed", "barbed", "minus", "plus", "formin", "alive",
                                                     "ident")}, "birth": (wp.float64, ()),
                      "ratchet": (wp.float64, (2,)), "end_comp": (i32, (2,)), "end_next": (i32, (2,))},
        "linkers": spring,
        "motors": {**spring, "heads": (i32, ()), "bound_heads": (f64, ()), "walking": (f64, (2,))},
        "loads": {"bead": (i32, ()), "force": (vec3, ()), "reference": (vec3, ())},
    }


def split_monomers(total: int) -> list[int]:
    """Monomers per cylinder for a filament of ``total`` monomers: full 40-monomer cylinders from the
    pointed end, the remainder in the barbed-end cylinder."""
    full, rest = divmod(total, MAX_MONOMERS_PER_CYLINDER)
    return [MAX_MONOMERS_PER_CYLINDER] * full + ([rest] if rest else [])


def random_filaments(scene: Scene, rng: np.random.Generator) -> list[Filament]:
    """Straight filaments placed uniformly with isotropic orientation, every bead inside the shifted
    boundary (at least a0 from each wall)."""
    spec = scene.random_filaments
    if spec is None:
        return []
    boundary = scene.boundary
    monomers = np.array(split_monomers(spec.monomers))
    offsets = np.concatenate([[0.0], np.cumsum(monomers)]) * MONOMER_LENGTH_NM
    length = offsets[-1]
    result = []
    for _ in range(spec.count):
        for _attempt in range(10000):
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            start = boundary.random_point(rng, boundary.shift) - 0.5 * length * direction
            beads = start + offsets[:, None] * direction
            if boundary.wall_distance(beads).min() >= boundary.shift:
                break
        else:
            raise ValueError("could not place a random filament inside the shifted boundary; enlarge the boundary")
        result.append(Filament(beads, monomers))
    return result


def _locate(monomers: np.ndarray, fraction: float) -> tuple[int, float]:
    """Cylinder index and fraction along it of a point at ``fraction`` of a filament's monomers."""
    cum = np.concatenate([[0], np.cumsum(monomers)])
    target = fraction * cum[-1]
    c = int(min(np.searchsorted(cum, target, side="right") - 1, len(monomers) - 1))
    return c, float((target - cum[c]) / monomers[c])


def build_state(scene: Scene, device: str, precision: str, rng: np.random.Generator) -> State:
    """Device arrays for every entity of ``scene``; random filaments are drawn from ``rng``."""
    scalar, vec3 = precision_types(precision)
    filaments = list(scene.filaments) + random_filaments(scene, rng)
    n_beads = sum(len(f.beads) for f in filaments)
    n_cyl = sum(len(f.monomers) for f in filaments)
    groups = {}
    sizes = {"beads": n_beads, "cylinders": n_cyl, "filaments": len(filaments), "linkers": len(scene.linkers),
             "motors": len(scene.motors), "loads": sum(len(f.forces) for f in filaments)}
    for name, specs in _entity_specs(scalar, vec3).items():
        groups[name] = EntityArrays(specs, math.ceil(sizes[name] / GROWTH_THRESHOLD) + 1, device)
    state = State(device, precision, **groups)

    x, free, bead0, bead1, mono, fil, pos, nxt, prv, first, pointed, barbed, plus = ([] for _ in range(13))
    load_bead, load_force, load_ref = [], [], []
    first_cyl = []
    for fi, f in enumerate(filaments):
        b_off, c_off = len(x), len(bead0)
        first_cyl.append(c_off)
        x.extend(f.beads)
        mask = np.ones(len(f.beads))
        mask[list(f.pinned)] = 0.0
        free.extend(mask)
        n = len(f.monomers)
        bead0.extend(range(b_off, b_off + n))
        bead1.extend(range(b_off + 1, b_off + n + 1))
        mono.extend(f.monomers)
        fil.extend([fi] * n)
        pos.extend(range(n))
        nxt.extend(list(range(c_off + 1, c_off + n)) + [-1])
        prv.extend([-1] + list(range(c_off, c_off + n - 1)))
        first.extend(np.concatenate([[0], np.cumsum(f.monomers)[:-1]]))
        pointed.append(c_off)
        barbed.append(c_off + n - 1)
        plus.append(int(np.sum(f.monomers)))
        for bead, force in sorted(f.forces.items()):
            load_bead.append(b_off + bead)
            load_force.append(force)
            load_ref.append(f.beads[bead])
    if x:
        state.beads.append(x=np.array(x), free=np.array(free))
        state.cylinders.append(bead0=np.array(bead0), bead1=np.array(bead1), monomers=np.array(mono),
                               filament=np.array(fil), position=np.array(pos), next=np.array(nxt),
                               prev=np.array(prv), first=np.array(first))
        n_fil = len(filaments)
        state.filaments.append(pointed=np.array(pointed), barbed=np.array(barbed), minus=np.zeros(n_fil),
                               plus=np.array(plus), formin=np.zeros(n_fil), alive=np.ones(n_fil),
                               ident=np.arange(n_fil), birth=np.zeros(n_fil), ratchet=np.ones((n_fil, 2)),
                               end_comp=np.zeros((n_fil, 2)), end_next=np.full((n_fil, 2), -1))
    if load_bead:
        state.loads.append(bead=np.array(load_bead), force=np.array(load_force), reference=np.array(load_ref))

    positions = np.array(x) if x else np.zeros((0, 3))
    cyl_beads = (np.array(bead0, dtype=int), np.array(bead1, dtype=int))

    cyl_first = np.array(first, dtype=float)
    cyl_monomers = np.array(mono, dtype=float)

    def spring_rows(springs):
        """Columns of permanent springs (comp −1: never unbound or walked by chemistry)."""
        end_cyl, end_frac, rest = [], [], []
        for s in springs:
            ends = []
            for end in (0, 1):
                f = s.filaments[end]
                c, frac = _locate(filaments[f].monomers, s.positions[end])
                c += first_cyl[f]
                ends.append(((1 - frac) * positions[cyl_beads[0][c]] + frac * positions[cyl_beads[1][c]]))
                end_cyl.append(c)
                end_frac.append(frac)
            rest.append(s.rest_length if s.rest_length is not None else float(np.linalg.norm(ends[0] - ends[1])))
        end_cyl, end_frac = np.array(end_cyl).reshape(-1, 2), np.array(end_frac).reshape(-1, 2)
        n = len(springs)
        return dict(end_cyl=end_cyl, end_frac=end_frac, rest_length=np.array(rest),
                    end_monomer=cyl_first[end_cyl] + end_frac * cyl_monomers[end_cyl], alive=np.ones(n),
                    comp=np.full(n, -1), list_next=np.full(n, -1), unbinding=np.zeros(n))

    if scene.linkers:
        state.linkers.append(**spring_rows(scene.linkers), stiffness=np.array([s.stiffness for s in scene.linkers]))
    if scene.motors:
        heads = np.array([m.heads for m in scene.motors])
        bound = scene.mechanics.motor_duty_ratio * heads
        state.motors.append(**spring_rows(scene.motors), heads=heads, bound_heads=bound,
                            stiffness=np.array([m.stiffness_per_head for m in scene.motors]) * bound,
                            walking=np.zeros((len(heads), 2)))
    return state
