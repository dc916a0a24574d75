"""Scenes: what a simulation contains, read once from TOML (or a dict) and validated into typed objects.

Units throughout: nm, s, pN, µM. Every key is documented in ``docs/scene.md``. A scene that cannot be
simulated raises :class:`SceneError` whose message names the offending key and the fix; nothing else
in warpmedyan validates user input again.

Geometry convention: every boundary's bounding box spans ``[0, extent]`` on each axis. A sphere is
centred at ``(R, R, R)``; a cylinder (the paper's thin disk) has its axis along z through ``(R, R)``
and spans ``0 <= z <= height``; a box spans ``[0, Lx] x [0, Ly] x [0, Lz]``.
"""

from __future__ import annotations

import json
import math
import numbers
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .scene_chemistry import MAX_SPLIT_COMPARTMENTS, Chemistry, diffusion_layout, read_chemistry

__all__ = [
    "Boundary",
    "Filament",
    "Linker",
    "Mechanics",
    "MinimizerSettings",
    "Motor",
    "RandomFilaments",
    "RunSettings",
    "Scene",
    "SceneError",
    "MONOMER_LENGTH_NM",
    "MAX_MONOMERS_PER_CYLINDER",
    "compartment_shape",
]

MONOMER_LENGTH_NM = 2.7
"""Length added to a cylinder by one actin monomer (nm)."""
MINIMIZER_METHODS = ("lbfgs", "cg")
PRECONDITIONERS = ("contacts", "filament", "none")
"""L-BFGS's initial inverse Hessian: the filament preconditioner with volume exclusion's contacts, without them
(warpmedyan/preconditioner.py), or γ I."""
MAX_MONOMERS_PER_CYLINDER = 40
"""A full cylinder: 40 monomers = 108 nm."""
CUTOFF_SWITCH_NM = 2.0
"""nm below ``volume_cutoff`` (and ``volume_range``) over which volume exclusion switches a pair off
(kernels/volume_exclusion.py RANGE_SWITCH, the same value)."""

_REQUIRED = object()


def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


class SceneError(ValueError):
    """A scene that cannot be simulated. The message names the key and says how to fix it."""


class _Table:
    """Reads one TOML table, checking each key's type and range; unknown keys are errors."""

    def __init__(self, data: Any, path: str):
        if not isinstance(data, dict):
            raise SceneError(f"'{path}' must be a table (got {type(data).__name__}); write it as [{path}]")
        self.data = dict(data)
        self.path = path
        self.seen: set[str] = set()

    def key(self, name: str) -> str:
        if name.isdigit():  # an element of a list
            return f"{self.path}[{name}]"
        return f"{self.path}.{name}" if self.path else name

    def has(self, name: str) -> bool:
        self.seen.add(name)  # a key the table may hold, listed in unknown-key messages
        return name in self.data

    def _get(self, name: str, default: Any) -> Any:
        self.seen.add(name)
        if name in self.data:
            value = self.data[name]
            if value is None and default is not None:
                raise SceneError(f"'{self.key(name)}' must have a value; give one or leave the key out")
            return value
        if default is _REQUIRED:
            raise SceneError(f"missing key '{self.key(name)}'; add it (see docs/scene.md)")
        return default

    def number(self, name: str, default: Any = _REQUIRED, *, positive: bool = True, minimum: float | None = None,
               maximum: float | None = None) -> float:
        value = self._get(name, default)
        if value is None:
            return None
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
            raise SceneError(f"'{self.key(name)}' must be a number (got {value!r})")
        value = float(value)
        if not math.isfinite(value):
            raise SceneError(f"'{self.key(name)}' must be finite (got {value!r})")
        if positive and value <= 0.0:
            raise SceneError(f"'{self.key(name)}' must be positive (got {value!r}); give a value > 0")
        if minimum is not None and value < minimum:
            raise SceneError(f"'{self.key(name)}' must be >= {minimum} (got {value!r})")
        if maximum is not None and value > maximum:
            raise SceneError(f"'{self.key(name)}' must be <= {maximum} (got {value!r})")
        return value

    def integer(self, name: str, default: Any = _REQUIRED, *, minimum: int | None = None,
                maximum: int | None = None) -> int:
        value = self._get(name, default)
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
            raise SceneError(f"'{self.key(name)}' must be an integer (got {value!r})")
        value = int(value)
        if minimum is not None and value < minimum:
            raise SceneError(f"'{self.key(name)}' must be >= {minimum} (got {value!r})")
        if maximum is not None and value > maximum:
            raise SceneError(f"'{self.key(name)}' must be <= {maximum} (got {value!r})")
        return value

    def string(self, name: str, choices: tuple[str, ...], default: Any = _REQUIRED) -> str:
        value = self._get(name, default)
        if value not in choices:
            raise SceneError(f"'{self.key(name)}' must be one of {', '.join(map(repr, choices))} (got {value!r})")
        return value

    def numbers(self, name: str, length: int | None, default: Any = _REQUIRED, *, positive: bool = False) -> tuple:
        value = self._get(name, default)
        if value is None:
            return None
        if not isinstance(value, (list, tuple)) or (length is not None and len(value) != length):
            want = f"a list of {length} numbers" if length else "a list of numbers"
            raise SceneError(f"'{self.key(name)}' must be {want} (got {value!r})")
        sub = _Table({str(i): v for i, v in enumerate(value)}, self.key(name))
        return tuple(sub.number(str(i), positive=positive) for i in range(len(value)))

    def table(self, name: str) -> _Table:
        return _Table(self._get(name, {}), self.key(name))

    def tables(self, name: str) -> list[_Table]:
        value = self._get(name, [])
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, dict) for v in value):
            raise SceneError(f"'{self.key(name)}' must be an array of tables; write each entry as [[{self.key(name)}]]")
        return [_Table(v, f"{self.key(name)}[{i}]") for i, v in enumerate(value)]

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self.seen)
        if unknown:
            allowed = ", ".join(sorted(self.seen)) or "none"
            raise SceneError(
                f"unknown key '{self.key(unknown[0])}'; remove it or use one of: {allowed} (see docs/scene.md)"
            )


@dataclass(frozen=True)
class Boundary:
    """The confining boundary and its exponential repulsion ε·exp(−(d − a0)/λ).

    shape: "box" (size = edge lengths), "sphere" (radius) or "cylinder" (radius, height; alias "disk").
    repulsion ε (pN·nm), screening_length λ (nm), shift a0 (nm): the barrier sits a0 inside the wall.
    """

    shape: str
    size: tuple[float, float, float]
    radius: float
    height: float
    repulsion: float
    screening_length: float
    shift: float

    @property
    def extent(self) -> np.ndarray:
        """Edge lengths of the bounding box (nm), shape (3,)."""
        if self.shape == "box":
            return np.array(self.size, dtype=float)
        if self.shape == "sphere":
            return np.full(3, 2.0 * self.radius)
        return np.array([2.0 * self.radius, 2.0 * self.radius, self.height])

    @property
    def shape_code(self) -> int:
        """Integer shape id used by the kernels: 0 box, 1 sphere, 2 cylinder."""
        return {"box": 0, "sphere": 1, "cylinder": 2}[self.shape]

    def wall_distance(self, points: np.ndarray) -> np.ndarray:
        """Distance (nm) from each point to the nearest wall, positive inside; points (n, 3)."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        ext = self.extent
        if self.shape == "box":
            return np.minimum(p, ext - p).min(axis=1)
        if self.shape == "sphere":
            return self.radius - np.linalg.norm(p - self.radius, axis=1)
        radial = self.radius - np.linalg.norm(p[:, :2] - self.radius, axis=1)
        return np.minimum(radial, np.minimum(p[:, 2], self.height - p[:, 2]))

    def random_point(self, rng: np.random.Generator, margin: float) -> np.ndarray:
        """A uniform random point at least ``margin`` nm inside every wall."""
        ext = self.extent
        for _ in range(100000):
            p = rng.uniform(0.0, ext)
            if self.wall_distance(p)[0] >= margin:
                return p
        raise SceneError("boundary is too small for the requested filaments; enlarge it or shorten the filaments")

    @property
    def volume(self) -> float:
        """Volume enclosed by the wall (nm³)."""
        if self.shape == "box":
            return float(np.prod(self.size))
        if self.shape == "sphere":
            return 4.0 / 3.0 * math.pi * self.radius**3
        return math.pi * self.radius**2 * self.height


@dataclass(frozen=True)
class Mechanics:
    """Mechanical constants (the paper's Table SI-1 by default); see docs/scene.md for conventions."""

    stretching_k: float = 100.0  # pN/nm, for a full 108 nm cylinder; scaled by 108 nm / l0
    bending_k: float = 672.0  # pN·nm, for a full cylinder; scaled by 108 nm / l0 of the barbed-side one
    volume_k: float = 1.0e5 / 108.0**2  # pN·nm³, arc-length form U = k ∬ dl_i dl_j / r⁴ (1e5 / 108²)
    volume_cutoff: float = 135.0  # nm, between cylinder midpoints; must exceed the longest cylinder
    volume_range: float = 27.0  # nm, closest approach of the two cylinders; ≥ volume_cutoff: no such limit
    volume_regularization: float = 0.1  # nm, δ in 1/(r² + δ²)²
    linker_k: float = 8.0  # pN/nm (α-actinin)
    motor_k_per_head: float = 2.5  # pN/nm per bound head (NMII)
    motor_duty_ratio: float = 0.1  # ρ: bound heads = ρ · heads at zero load (parallel cluster model)


@dataclass(frozen=True)
class MinimizerSettings:
    """L-BFGS or Polak–Ribière conjugate gradient, each with a backtracking line search."""

    method: str = "lbfgs"  # "lbfgs" or "cg"
    history: int = 3  # L-BFGS: (s, y) pairs kept (3 was fastest, benchmarks/minimizer.py)
    force_tolerance: float = 1.0  # pN, converged when max |F_bead| < this
    max_iterations: int = 10000
    max_displacement: float = 1.0  # nm, cap on a bead's move per line-search step
    max_step: float = 1.0  # nm/pN, cap on the step length λ (x += λ·p); each search starts at 2× the last
    armijo: float = 0.4  # sufficient-decrease factor of the CG search (L-BFGS uses 1e-4)
    backtrack: float = 0.5  # λ ← backtrack·λ on rejection
    min_step: float = 1.0e-10  # nm/pN, the search gives up below this
    # L-BFGS: "contacts" (per-filament Gauss–Newton Hessian and volume exclusion's contacts), "filament" or "none"
    preconditioner: str = "contacts"
    preconditioner_shift: float = 1.0  # pN/nm, μ added to the preconditioner's diagonal
    preconditioner_refresh: int = 30  # L-BFGS iterations between rebuilds of the preconditioner


@dataclass(frozen=True)
class RunSettings:
    """How long a run lasts and how often it writes a snapshot (both in simulated seconds)."""

    time: float = 10.0
    snapshot_interval: float = 1.0


@dataclass(frozen=True)
class Filament:
    """An explicit filament: beads from the pointed end to the barbed end.

    beads: (n, 3) nm; monomers: (n−1,) monomers per cylinder, each 1..40 (rest length 2.7 nm each);
    pinned: indices of beads held fixed; forces: {bead index: constant external force (pN, 3)}.
    """

    beads: np.ndarray
    monomers: np.ndarray
    pinned: tuple[int, ...] = ()
    forces: dict[int, tuple[float, float, float]] = field(default_factory=dict)


@dataclass(frozen=True)
class RandomFilaments:
    """``count`` straight filaments of ``monomers`` monomers, placed uniformly with random orientation
    inside the shifted boundary (a0 from the wall); full 40-monomer cylinders from the pointed end and
    the remainder in the barbed-end cylinder."""

    count: int
    monomers: int


@dataclass(frozen=True)
class Linker:
    """A crosslinker between two filaments at fractional positions (0 pointed end, 1 barbed end).

    stiffness in pN/nm; rest_length in nm (None: the distance between its ends when the state is built).
    """

    filaments: tuple[int, int]
    positions: tuple[float, float]
    stiffness: float
    rest_length: float | None


@dataclass(frozen=True)
class Motor:
    """A myosin minifilament: a linker with ``heads`` heads whose stiffness is k_head × bound heads."""

    filaments: tuple[int, int]
    positions: tuple[float, float]
    heads: int
    stiffness_per_head: float
    rest_length: float | None


@dataclass(frozen=True)
class Scene:
    """A validated scene. Build with :meth:`from_toml` or :meth:`from_dict`."""

    boundary: Boundary
    compartment_size: tuple[float, float, float]
    mechanics: Mechanics
    minimizer: MinimizerSettings
    filaments: tuple[Filament, ...]
    random_filaments: RandomFilaments | None
    linkers: tuple[Linker, ...]
    motors: tuple[Motor, ...]
    chemistry: Chemistry | None = None
    run: RunSettings = RunSettings()
    source: str = ""

    @classmethod
    def from_toml(cls, path: str | Path) -> Scene:
        """Read and validate a TOML scene file."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as err:
            raise SceneError(f"cannot read scene file '{path}': {err.strerror}") from None
        except UnicodeDecodeError:
            raise SceneError(f"scene file '{path}' is not UTF-8 text; save it as UTF-8 TOML") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise SceneError(f"'{path}' is not valid TOML: {err}") from None
        return cls.from_dict(data, source=text)

    @staticmethod
    def parse_text(text: str) -> dict:
        """The dict of a scene's ``source`` text (TOML, or the JSON kept for a scene built from a dict),
        not yet validated."""
        try:
            return json.loads(text) if text.lstrip().startswith("{") else tomllib.loads(text)
        except (tomllib.TOMLDecodeError, json.JSONDecodeError) as err:
            raise SceneError(f"the scene text cannot be read: {err}") from None

    @classmethod
    def from_text(cls, text: str) -> Scene:
        """Read and validate a scene from its ``source`` text (:meth:`parse_text`), e.g. the copy stored
        in a trajectory."""
        return cls.from_dict(cls.parse_text(text), source=text)

    @classmethod
    def from_dict(cls, data: dict, source: str = "") -> Scene:
        """Validate a scene given as a Python dict with the TOML file's structure (``source``, the
        scene's text, defaults to the dict as JSON)."""
        root = _Table(data, "")
        if not source:
            source = json.dumps(data, default=lambda v: v.tolist() if hasattr(v, "tolist") else str(v))
        boundary = _read_boundary(root.table("boundary"))
        comp = root.table("compartments")
        default_size = (500.0, 500.0, 400.0) if boundary.shape == "cylinder" else (500.0, 500.0, 500.0)
        compartment_size = comp.numbers("size", 3, default_size, positive=True)
        comp.finish()
        mechanics = _read_mechanics(root.table("mechanics"))
        minimizer = _read_minimizer(root.table("minimizer"))
        filaments = tuple(_read_filament(t, boundary) for t in root.tables("filaments"))
        random_filaments = None
        if root.has("random_filaments"):
            random_filaments = _read_random_filaments(root.table("random_filaments"), boundary)
        linkers = tuple(_read_linker(t, filaments, mechanics) for t in root.tables("linkers"))
        motors = tuple(_read_motor(t, filaments, mechanics) for t in root.tables("motors"))
        chemistry = read_chemistry(root.table("chemistry"), SceneError) if root.has("chemistry") else None
        compartments = math.prod(compartment_shape(boundary.extent, compartment_size))
        if chemistry is not None and chemistry.diffusion_step > 0 and compartments > MAX_SPLIT_COMPARTMENTS:
            raise SceneError(f"'chemistry.diffusion_step' splits diffusion on at most {MAX_SPLIT_COMPARTMENTS} "
                             f"compartments; this scene has {compartments}. Give larger 'compartments.size' or "
                             "'chemistry.diffusion_step' = 0")
        run = _read_run(root.table("run"), chemistry)
        root.finish()
        return cls(boundary, compartment_size, mechanics, minimizer, filaments, random_filaments, linkers,
                   motors, chemistry, run, source)

    def summary(self) -> dict:
        """What the scene contains, for ``warpmedyan check``."""
        b, chem = self.boundary, self.chemistry
        n_random = self.random_filaments.count if self.random_filaments else 0
        return {
            "boundary": b.shape,
            "extent_nm": [float(x) for x in b.extent],
            "compartment_size_nm": list(self.compartment_size),
            "compartments": list(compartment_shape(b.extent, self.compartment_size)),
            "explicit_filaments": len(self.filaments),
            "random_filaments": n_random,
            "cylinders_explicit": int(sum(len(f.monomers) for f in self.filaments)),
            "linkers": len(self.linkers),
            "motors": len(self.motors),
            "chemistry": None if chem is None else {"engine": chem.engine, "species": list(chem.species),
                                                    "diffusion_step_s": chem.diffusion_step,
                                                    "diffusion_channels": diffusion_layout(chem, chem.engine)},
            "pinned_beads": int(sum(len(f.pinned) for f in self.filaments)),
            "external_forces": int(sum(len(f.forces) for f in self.filaments)),
            "beads_within_shift": int(sum(np.count_nonzero(b.wall_distance(f.beads) < b.shift)
                                          for f in self.filaments)),
        }


def _read_run(t: _Table, chemistry: Chemistry | None) -> RunSettings:
    run = RunSettings(t.number("time", RunSettings.time), t.number("snapshot_interval", RunSettings.snapshot_interval))
    t.finish()
    if chemistry is not None:
        if run.snapshot_interval < chemistry.window * (1 - 1e-9):
            raise SceneError(f"'{t.key('snapshot_interval')}' = {run.snapshot_interval} s is shorter than the chemistry "
                             f"window ({chemistry.window} s); snapshots are taken between windows, so make it at least that")
    return run


def _read_boundary(t: _Table) -> Boundary:
    shape = t.string("shape", ("box", "sphere", "cylinder", "disk"))
    shape = "cylinder" if shape == "disk" else shape
    size, radius, height = (0.0, 0.0, 0.0), 0.0, 0.0
    if shape == "box":
        size = t.numbers("size", 3, positive=True)
    else:
        radius = t.number("radius")
        if shape == "cylinder":
            height = t.number("height")
    repulsion = t.number("repulsion", 100.0)
    screening = t.number("screening_length", 2.7)
    shift = t.number("shift", 100.0, positive=False, minimum=0.0)
    t.finish()
    if shift / screening > 60.0:
        raise SceneError(
            f"'{t.key('shift')}' / '{t.key('screening_length')}' = {shift / screening:.3g}: the wall force "
            "ε·exp(a0/λ)/λ on a bead at the wall would not fit single precision; keep a0/λ <= 60 "
            "(the paper: 100 / 2.7 = 37)"
        )
    b = Boundary(shape, size, radius, height, repulsion, screening, shift)
    if 2.0 * shift >= float(b.extent.min()):
        raise SceneError(
            f"'{t.key('shift')}' = {shift} nm leaves no room inside a boundary {float(b.extent.min())} nm across; "
            "make it smaller than half the smallest extent"
        )
    return b


def _read_mechanics(t: _Table) -> Mechanics:
    d = Mechanics()
    m = Mechanics(
        stretching_k=t.number("stretching_k", d.stretching_k),
        bending_k=t.number("bending_k", d.bending_k),
        volume_k=t.number("volume_k", d.volume_k, positive=False, minimum=0.0),
        volume_cutoff=t.number("volume_cutoff", d.volume_cutoff),
        volume_range=t.number("volume_range", d.volume_range),
        volume_regularization=t.number("volume_regularization", d.volume_regularization),
        linker_k=t.number("linker_k", d.linker_k),
        motor_k_per_head=t.number("motor_k_per_head", d.motor_k_per_head),
        motor_duty_ratio=t.number("motor_duty_ratio", d.motor_duty_ratio, maximum=1.0),
    )
    t.finish()
    full = MAX_MONOMERS_PER_CYLINDER * MONOMER_LENGTH_NM
    if m.volume_k > 0.0 and m.volume_cutoff < full + CUTOFF_SWITCH_NM:
        raise SceneError(
            f"'{t.key('volume_cutoff')}' = {m.volume_cutoff} nm must be at least {full + CUTOFF_SWITCH_NM:g} nm: the "
            f"longest cylinder ({full:g} nm) plus the {CUTOFF_SWITCH_NM:g} nm over which pairs are switched off "
            "below the cutoff, so that no overlapping pair is missed or weakened; the default is 135"
        )
    if m.volume_k > 0.0 and m.volume_cutoff - full < m.volume_range < m.volume_cutoff:
        raise SceneError(
            f"'{t.key('volume_range')}' = {m.volume_range:g} nm needs '{t.key('volume_cutoff')}' of at least "
            f"{m.volume_range + full:g} nm (the range plus the longest cylinder, {full:g} nm), so that the midpoint "
            f"cutoff leaves out no pair within range; raise volume_cutoff, or give volume_range >= volume_cutoff "
            "for no range limit"
        )
    return m


def _read_minimizer(t: _Table) -> MinimizerSettings:
    d = MinimizerSettings()
    s = MinimizerSettings(
        method=t.string("method", MINIMIZER_METHODS, d.method),
        history=t.integer("history", d.history, minimum=1, maximum=100),
        force_tolerance=t.number("force_tolerance", d.force_tolerance),
        max_iterations=t.integer("max_iterations", d.max_iterations, minimum=1, maximum=10**9),
        max_displacement=t.number("max_displacement", d.max_displacement),
        max_step=t.number("max_step", d.max_step),
        armijo=t.number("armijo", d.armijo, maximum=0.999),
        backtrack=t.number("backtrack", d.backtrack, maximum=0.999),
        min_step=t.number("min_step", d.min_step),
        preconditioner=t.string("preconditioner", PRECONDITIONERS, d.preconditioner),
        preconditioner_shift=t.number("preconditioner_shift", d.preconditioner_shift),
        preconditioner_refresh=t.integer("preconditioner_refresh", d.preconditioner_refresh, minimum=1),
    )
    t.finish()
    return s


def compartment_shape(extent, size) -> tuple[int, ...]:
    """Compartments along each axis covering a bounding box ``extent`` with edges ``size`` (nm)."""
    return tuple(int(math.ceil(e / h - 1e-9)) for e, h in zip(extent, size))


def _check_inside(boundary: Boundary, points: np.ndarray, key: str) -> None:
    d = boundary.wall_distance(points)
    bad = np.nonzero(d < 0.0)[0]
    if bad.size:
        i = int(bad[0])
        raise SceneError(
            f"'{key}[{i}]' = {points[i].tolist()} lies {-d[i]:.4g} nm outside the {boundary.shape} boundary; "
            "move it inside (see the geometry convention in docs/scene.md)"
        )


def _read_filament(t: _Table, boundary: Boundary) -> Filament:
    raw = t._get("beads", _REQUIRED)
    if not isinstance(raw, (list, tuple, np.ndarray)) or len(raw) < 2:
        raise SceneError(f"'{t.key('beads')}' must list at least 2 beads as [[x, y, z], ...] in nm")
    bead_table = _Table({str(i): b for i, b in enumerate(raw)}, t.key("beads"))
    beads = np.array([bead_table.numbers(str(i), 3) for i in range(len(raw))], dtype=float)
    _check_inside(boundary, beads, t.key("beads"))
    n_cyl = len(beads) - 1
    raw_m = t._get("monomers", None)
    if raw_m is None:
        lengths = np.linalg.norm(np.diff(beads, axis=0), axis=1)
        monomers = np.rint(lengths / MONOMER_LENGTH_NM).astype(int)
    else:
        if _is_int(raw_m):
            raw_m = [raw_m] * n_cyl
        if not isinstance(raw_m, (list, tuple)) or len(raw_m) != n_cyl:
            raise SceneError(
                f"'{t.key('monomers')}' must be one integer or a list of {n_cyl} (one per cylinder)"
            )
        mt = _Table({str(i): v for i, v in enumerate(raw_m)}, t.key("monomers"))
        monomers = np.array([mt.integer(str(i)) for i in range(n_cyl)], dtype=int)
    for i, m in enumerate(monomers):
        if not 1 <= m <= MAX_MONOMERS_PER_CYLINDER:
            raise SceneError(
                f"'{t.key('monomers')}[{i}]' = {int(m)}: a cylinder holds 1 to {MAX_MONOMERS_PER_CYLINDER} monomers "
                f"({MONOMER_LENGTH_NM} nm each); split the filament into more beads or fix the count"
            )
    pinned_raw = t._get("pinned", [])
    if not isinstance(pinned_raw, (list, tuple)) or not all(_is_int(p) for p in pinned_raw):
        raise SceneError(f"'{t.key('pinned')}' must be a list of bead indices")
    for p in pinned_raw:
        if not 0 <= p < len(beads):
            raise SceneError(f"'{t.key('pinned')}' has bead {p}, but the filament has beads 0..{len(beads) - 1}")
    forces = {}
    for ft in t.tables("forces"):
        bead = ft.integer("bead", minimum=0, maximum=len(beads) - 1)
        if bead in forces:
            raise SceneError(f"'{ft.key('bead')}': bead {bead} already has a force; give one force per bead (their sum)")
        if bead in pinned_raw:
            raise SceneError(f"'{ft.key('bead')}': bead {bead} is pinned, so a force on it does nothing; unpin it")
        forces[bead] = ft.numbers("force", 3)
        ft.finish()
    t.finish()
    return Filament(beads, monomers, tuple(sorted({int(p) for p in pinned_raw})), forces)


def _read_random_filaments(t: _Table, boundary: Boundary) -> RandomFilaments:
    count = t.integer("count", minimum=0)
    if t.has("monomers") and t.has("length"):
        raise SceneError(f"'{t.key('length')}' and '{t.key('monomers')}' are both given; keep one of them")
    if t.has("monomers"):
        monomers = t.integer("monomers", minimum=2)
    else:
        length = t.number("length")
        monomers = max(2, int(round(length / MONOMER_LENGTH_NM)))
    t.finish()
    room = float(boundary.extent.min()) - 2.0 * boundary.shift
    if monomers * MONOMER_LENGTH_NM >= room:
        raise SceneError(
            f"'{t.path}': filaments of {monomers * MONOMER_LENGTH_NM:.1f} nm do not fit inside the shifted boundary "
            f"({room:.1f} nm across); shorten them or enlarge the boundary"
        )
    return RandomFilaments(count, monomers)


def _read_endpoints(t: _Table, filaments: tuple[Filament, ...]) -> tuple[tuple[int, int], tuple[float, float]]:
    fil = t._get("filaments", _REQUIRED)
    if not (isinstance(fil, (list, tuple)) and len(fil) == 2 and all(_is_int(f) for f in fil)):
        raise SceneError(f"'{t.key('filaments')}' must be two filament indices, e.g. [0, 1]")
    for f in fil:
        if not 0 <= f < len(filaments):
            raise SceneError(
                f"'{t.key('filaments')}' names filament {f}, but the scene lists {len(filaments)} explicit filaments "
                "(indices from 0); linkers and motors attach to explicit [[filaments]] only"
            )
    if fil[0] == fil[1]:
        raise SceneError(f"'{t.key('filaments')}' = {list(fil)}: the two ends must bind different filaments")
    positions = t.numbers("positions", 2)
    for p in positions:
        if not 0.0 <= p <= 1.0:
            raise SceneError(f"'{t.key('positions')}' must be fractions in [0, 1] along each filament (got {p})")
    return (int(fil[0]), int(fil[1])), positions


def _read_linker(t: _Table, filaments: tuple[Filament, ...], mechanics: Mechanics) -> Linker:
    fil, pos = _read_endpoints(t, filaments)
    linker = Linker(fil, pos, t.number("stiffness", mechanics.linker_k), t.number("rest_length", None, minimum=0.0,
                                                                                  positive=False))
    t.finish()
    return linker


def _read_motor(t: _Table, filaments: tuple[Filament, ...], mechanics: Mechanics) -> Motor:
    fil, pos = _read_endpoints(t, filaments)
    motor = Motor(fil, pos, t.integer("heads", 20, minimum=1),
                  t.number("stiffness_per_head", mechanics.motor_k_per_head),
                  t.number("rest_length", None, minimum=0.0, positive=False))
    t.finish()
    return motor
