"""The ``[chemistry]`` table of a scene: diffusing species, filament-end rates, formin, timed events.

Units: concentrations in µM, diffusion constants in µm²/s (as papers quote them; converted to nm²/s
where the network is built), first-order rates in 1/s, polymerization in 1/(µM·s), forces in pN,
times in s. Defaults are the paper's (eLife 2022, Table 2; LITERATURE.md 1.4) where it gives them;
the diffusion constants it does not give are scaled from actin's 20 µm²/s by Stokes–Einstein,
D ∝ M^(−1/3) (docs/chemistry.md). Every key is documented in docs/scene.md.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Actin", "Chemistry", "Formin", "TimedEvent", "read_chemistry", "SPECIES_DEFAULT_DIFFUSION"]

SPECIES_DEFAULT_DIFFUSION = {"actin": 20.0, "formin": 13.0}
"""µm²/s. Actin from the paper (Hu & Papoian 2010); formin (mDia1, ≈150 kDa) is 20 × (42/150)^(1/3)."""

REFERENCE_COMPARTMENT_NM3 = 500.0 * 500.0 * 400.0
"""The paper's compartment (nm³): the copy-number units in which MEDYAN states k_nu."""


@dataclass(frozen=True)
class Actin:
    """G-actin and the filament-end reactions (rates after the treadmilling factor is applied)."""

    concentration: float  # µM of diffusing G-actin at t = 0
    diffusion: float  # µm²/s
    clamped: bool  # held at ``concentration`` in every compartment (a buffered reservoir)
    barbed_on: float  # 1/(µM·s)
    barbed_off: float  # 1/s
    pointed_on: float  # 1/(µM·s)
    pointed_off: float  # 1/s
    destruction: float  # 1/s, a filament of exactly two monomers → 2 G-actin
    ratchet_force: float  # pN, F0 of the Brownian ratchet k = k0 exp(−F/F0)


@dataclass(frozen=True)
class Formin:
    """Formin: two-step nucleation and dissociation from the barbed end."""

    concentration: float  # µM at t = 0
    diffusion: float  # µm²/s
    nucleation: float  # 1/s per (formin, G-actin) pair in a reference compartment (REFERENCE_COMPARTMENT_NM3)
    dissociation: float  # 1/s


@dataclass(frozen=True)
class TimedEvent:
    """At ``time`` (s), add ``amount`` µM of ``species`` (negative removes, never below zero)."""

    time: float
    species: str
    amount: float


@dataclass(frozen=True)
class Chemistry:
    """Everything the reaction network of a scene is built from."""

    engine: str  # "nrm" (exact) or "tau" (tau-leaping)
    window: float  # s, chemistry between two minimizations
    tau_epsilon: float  # tau-leaping accuracy ε (Cao–Gillespie–Petzold 2006)
    actin: Actin
    formin: Formin | None
    events: tuple[TimedEvent, ...]

    @property
    def species(self) -> tuple[str, ...]:
        """Diffusing species in slot order."""
        return ("actin",) + (("formin",) if self.formin else ())


def read_chemistry(t, error) -> Chemistry:
    """Validate a ``[chemistry]`` table (a scene._Table); ``error`` is SceneError."""
    engine = t.string("engine", ("nrm", "tau"), "nrm")
    window = t.number("window", 0.01)
    tau_epsilon = t.number("tau_epsilon", 0.03, maximum=1.0)
    a = t.table("actin")
    factor = a.number("treadmilling_factor", 1.0)
    actin = Actin(
        concentration=a.number("concentration", 40.0, positive=False, minimum=0.0),
        diffusion=a.number("diffusion", SPECIES_DEFAULT_DIFFUSION["actin"], positive=False, minimum=0.0),
        clamped=bool(a._get("clamped", False)),
        barbed_on=factor * a.number("barbed_on", 11.6, positive=False, minimum=0.0),
        barbed_off=a.number("barbed_off", 1.4, positive=False, minimum=0.0),
        pointed_on=a.number("pointed_on", 1.3, positive=False, minimum=0.0),
        pointed_off=factor * a.number("pointed_off", 0.8, positive=False, minimum=0.0),
        destruction=a.number("destruction", 1.0, positive=False, minimum=0.0),
        ratchet_force=a.number("ratchet_force", 1.5),
    )
    if not isinstance(a.data.get("clamped", False), bool):
        raise error(f"'{a.key('clamped')}' must be true or false (got {a.data['clamped']!r})")
    a.finish()
    formin = None
    if t.has("formin"):
        f = t.table("formin")
        formin = Formin(
            concentration=f.number("concentration", 0.1, positive=False, minimum=0.0),
            diffusion=f.number("diffusion", SPECIES_DEFAULT_DIFFUSION["formin"], positive=False, minimum=0.0),
            nucleation=f.number("nucleation", 0.005, positive=False, minimum=0.0),
            dissociation=f.number("dissociation", 0.01, positive=False, minimum=0.0),
        )
        f.finish()
    species = ("actin",) + (("formin",) if formin else ())
    events = []
    for e in t.tables("events"):
        name = e.string("species", species)
        events.append(TimedEvent(e.number("time", positive=False, minimum=0.0), name,
                                 e.number("amount", positive=False)))
        e.finish()
    t.finish()
    return Chemistry(engine, window, tau_epsilon, actin, formin, tuple(sorted(events, key=lambda ev: ev.time)))
