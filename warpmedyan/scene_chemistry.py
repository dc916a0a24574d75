"""The ``[chemistry]`` table of a scene: diffusing species, filament-end rates, formin, timed events.

Units: concentrations in µM, diffusion constants in µm²/s (as papers quote them; converted to nm²/s
where the network is built), first-order rates in 1/s, polymerization in 1/(µM·s), forces in pN,
times in s. Defaults are the paper's (eLife 2022, Table 2; LITERATURE.md 1.4) where it gives them;
the diffusion constants it does not give are scaled from actin's 20 µm²/s by Stokes–Einstein,
D ∝ M^(−1/3) (docs/chemistry.md). Every key is documented in docs/scene.md.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

__all__ = ["Actin", "Chemistry", "Formin", "Linkers", "Motors", "TimedEvent", "diffusion_layout",
           "per_compartment_applies", "read_chemistry", "SPECIES_DEFAULT_DIFFUSION"]

SPECIES_DEFAULT_DIFFUSION = {"actin": 20.0, "formin": 13.0, "alpha_actinin": 12.0, "myosin": 2.8}
"""µm²/s. Actin from the paper (Hu & Papoian 2010); the others scaled from actin's 42 kDa by
Stokes–Einstein, D ∝ M^(−1/3): formin (mDia1 dimer, ≈150 kDa), α-actinin (dimer, ≈200 kDa), an NMII
minifilament (≈30 myosins of ≈500 kDa, 15 MDa)."""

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
class Linkers:
    """α-actinin crosslinkers: binding between sites of two filaments in a distance range."""

    concentration: float  # µM of free molecules at t = 0
    diffusion: float  # µm²/s
    binding: float  # 1/(µM·s) per available pair: a = binding/(N V_c) · free · pairs
    unbinding: float  # 1/s at zero force
    unbinding_force: float  # pN, F_un of the slip bond k_off exp(F/F_un)
    range: tuple[float, float]  # nm


@dataclass(frozen=True)
class Motors:
    """NMII minifilaments: binding, catch-bond unbinding and walking of the parallel cluster model."""

    concentration: float
    diffusion: float
    binding: float  # 1/s per (motor, pair) in a reference compartment (MEDYAN's copy-number units)
    unbinding: float  # k_off per head, 1/s
    range: tuple[float, float]  # nm
    heads: tuple[int, int]  # drawn uniformly at each binding
    beta: float
    gamma: float  # 1/pN
    xi: float
    stall_force: float  # F_s per head, pN
    unbinding_force: float  # F0, pN
    step: float  # nm, the power stroke: k0 = ((1 − ρ)/ρ) · binding · step / site spacing
    walking_rest_length: str  # "keep" (set at binding) or "reset" (to the new distance after each step)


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
    linkers: Linkers | None
    motors: Motors | None
    binding_sites: int  # per full 40-monomer cylinder
    events: tuple[TimedEvent, ...]
    # tau-leaping: a window whose leap would fire fewer events than this runs exactly (None: the device's default)
    tau_exact_below: float | None = None
    # s; > 0: diffusion split from the reactions, moved every step by its exact law (warpmedyan/diffusion_split.py)
    diffusion_step: float = 0.0
    # "direction": a diffusion channel per jump direction; "compartment": one per species and compartment,
    # drawing the direction (the same process, fewer reschedules per jump; the exact NRM only); None: the
    # engine's own (diffusion_layout)
    diffusion_channels: str | None = None

    def diffusing(self) -> dict:
        """Each diffusing species of the scene, in slot order, with its table (every one has
        ``concentration`` and ``diffusion``)."""
        parts = (("actin", self.actin), ("formin", self.formin), ("alpha_actinin", self.linkers),
                 ("myosin", self.motors))
        return {name: part for name, part in parts if part is not None}

    @property
    def species(self) -> tuple[str, ...]:
        """Diffusing species in slot order."""
        return tuple(self.diffusing())


MAX_SPLIT_COMPARTMENTS = 4096
"""Most compartments a diffusion split takes (its transition matrices are dense: 128 MiB per species at
4096, warpmedyan/diffusion_split.py)."""


def _rate(t, name: str, default: float) -> float:
    """A rate, concentration or diffusion constant: a number >= 0."""
    return t.number(name, default, positive=False, minimum=0.0)


def per_compartment_applies(engine: str, diffusion_step: float) -> bool:
    """Whether diffusion channels per compartment can run: only the exact NRM fires diffusion jumps as
    events from them (tau-leaping and the split, ``diffusion_step`` > 0, read one channel per direction)."""
    return engine == "nrm" and diffusion_step == 0


def diffusion_layout(chemistry: Chemistry, engine: str) -> str:
    """The diffusion channels' layout a run of ``engine`` ("nrm" or "tau") uses: the scene's
    ``diffusion_channels`` where given, else one channel per compartment where it applies (fewer
    reschedules per jump, the same process) and one per direction otherwise."""
    if chemistry.diffusion_channels is not None:
        return chemistry.diffusion_channels
    return "compartment" if per_compartment_applies(engine, chemistry.diffusion_step) else "direction"


def read_chemistry(t, error) -> Chemistry:
    """Validate a ``[chemistry]`` table (a scene._Table); ``error`` is SceneError."""
    engine = t.string("engine", ("nrm", "tau"), "nrm")
    window = t.number("window", 0.01)
    tau_epsilon = t.number("tau_epsilon", 0.03, maximum=1.0)
    tau_exact_below = t.number("tau_exact_below", None, positive=False, minimum=0.0)  # None: the device's default
    diffusion_step = t.number("diffusion_step", 0.0, positive=False, minimum=0.0)
    if diffusion_step > window * (1.0 + 1e-9):
        raise error(f"'{t.key('diffusion_step')}' = {diffusion_step} s must not exceed '{t.key('window')}' = "
                    f"{window} s; give a step <= the window, or 0 for diffusion jumps as events")
    diffusion_channels = None  # not given: the engine's own (diffusion_layout)
    if t.has("diffusion_channels"):
        diffusion_channels = t.string("diffusion_channels", ("direction", "compartment"))
    if diffusion_channels == "compartment" and not per_compartment_applies(engine, diffusion_step):
        raise error(f"'{t.key('diffusion_channels')}' = \"compartment\" is for the exact NRM's diffusion jumps: it "
                    f"needs '{t.key('engine')}' = \"nrm\" and '{t.key('diffusion_step')}' = 0 (no split); "
                    "use \"direction\" otherwise")
    a = t.table("actin")
    factor = a.number("treadmilling_factor", 1.0)
    actin = Actin(
        concentration=_rate(a, "concentration", 40.0),
        diffusion=_rate(a, "diffusion", SPECIES_DEFAULT_DIFFUSION["actin"]),
        clamped=bool(a._get("clamped", False)),
        barbed_on=factor * _rate(a, "barbed_on", 11.6),
        barbed_off=_rate(a, "barbed_off", 1.4),
        pointed_on=_rate(a, "pointed_on", 1.3),
        pointed_off=factor * _rate(a, "pointed_off", 0.8),
        destruction=_rate(a, "destruction", 1.0),
        ratchet_force=a.number("ratchet_force", 1.5),
    )
    if not isinstance(a.data.get("clamped", False), bool):
        raise error(f"'{a.key('clamped')}' must be true or false (got {a.data['clamped']!r})")
    a.finish()
    formin = None
    if t.has("formin"):
        f = t.table("formin")
        formin = Formin(
            concentration=_rate(f, "concentration", 0.1),
            diffusion=_rate(f, "diffusion", SPECIES_DEFAULT_DIFFUSION["formin"]),
            nucleation=_rate(f, "nucleation", 0.005),
            dissociation=_rate(f, "dissociation", 0.01),
        )
        f.finish()
    linkers = None
    if t.has("alpha_actinin"):
        a = t.table("alpha_actinin")
        linkers = Linkers(
            concentration=_rate(a, "concentration", 0.0),
            diffusion=_rate(a, "diffusion", SPECIES_DEFAULT_DIFFUSION["alpha_actinin"]),
            binding=_rate(a, "binding", 0.7),
            unbinding=_rate(a, "unbinding", 0.3),
            unbinding_force=a.number("unbinding_force", 17.2),
            range=_range(a, (30.0, 40.0), error),
        )
        a.finish()
    motors = None
    if t.has("myosin"):
        m = t.table("myosin")
        heads = m._get("heads", [15, 30])
        if (not isinstance(heads, (list, tuple)) or len(heads) != 2 or not all(isinstance(h, int) for h in heads)
                or not 1 <= heads[0] <= heads[1]):
            raise error(f"'{m.key('heads')}' must be [min, max] head counts with 1 <= min <= max (got {heads!r})")
        motors = Motors(
            concentration=_rate(m, "concentration", 0.0),
            diffusion=_rate(m, "diffusion", SPECIES_DEFAULT_DIFFUSION["myosin"]),
            binding=_rate(m, "binding", 0.2),
            unbinding=m.number("unbinding", 1.7),
            range=_range(m, (175.0, 225.0), error),
            heads=(int(heads[0]), int(heads[1])),
            beta=m.number("beta", 0.2),
            gamma=_rate(m, "gamma", 0.05),
            xi=m.number("xi", 0.1),
            stall_force=m.number("stall_force", 12.62),
            unbinding_force=m.number("unbinding_force", 12.62),
            step=m.number("step", 6.0),
            walking_rest_length=m.string("walking_rest_length", ("keep", "reset"), "keep"),
        )
        m.finish()
    binding_sites = t.integer("binding_sites", 4, minimum=1, maximum=40)
    if 40 % binding_sites:
        raise error(f"'{t.key('binding_sites')}' = {binding_sites} must divide the 40 monomers of a cylinder "
                    "(1, 2, 4, 5, 8, 10, 20 or 40)")
    chemistry = Chemistry(engine, window, tau_epsilon, actin, formin, linkers, motors, binding_sites, (),
                          tau_exact_below, diffusion_step, diffusion_channels)
    species = chemistry.species
    events = []
    for e in t.tables("events"):
        name = e._get("species", None)
        if name in ("formin", "alpha_actinin", "myosin") and name not in species:
            raise error(f"'{e.key('species')}' = {name!r}: the scene has no [chemistry.{name}]; declare it "
                        "(an empty table will do) to add it at a given time")
        name = e.string("species", species)
        events.append(TimedEvent(e.number("time", positive=False, minimum=0.0), name,
                                 e.number("amount", positive=False)))
        e.finish()
    t.finish()
    return replace(chemistry, events=tuple(sorted(events, key=lambda ev: ev.time)))


def _range(t, default, error) -> tuple[float, float]:
    lo, hi = t.numbers("range", 2, default, positive=True)
    if lo >= hi:
        raise error(f"'{t.key('range')}' = [{lo}, {hi}] must be [min, max] distances in nm with min < max")
    if hi > 400.0:
        raise error(f"'{t.key('range')}' reaches {hi} nm; binding ranges above 400 nm are not supported")
    return (lo, hi)
