"""The reaction network a scene needs, built once; both engines read it. Channels with a zero rate and
species a scene does not name are left out.

Per compartment c with inside volume V_c (nm³) and N = 6.022e-7 copies per µM per nm³:

    polymerization at an end     a = k_on/(N V_c) · G_c · Σ_ends ratchet          k_on in 1/(µM·s)
    depolymerization at an end   a = k_off · #(ends of filaments with > 2 monomers)
    destruction                  a = k_d · #(2-monomer filaments), releasing 2 G-actin (and a formin)
    formin dissociation          a = k_fd · #(formin-bound barbed ends), releasing the formin
    formin nucleation            a = k_nu · (V_ref/V_c) · F_c · G_c  when G_c ≥ 2, consuming 2 G-actin
    α-actinin binding            a = k_on/(N V_c) · L_c · B_c        B_c: binding candidates of c (kernels/binding.py)
    NMII binding                 a = k_b · (V_ref/V_c) · M_c · B_c   k_b in MEDYAN's copy-number units
    unbinding, walking           a = Σ over the bound molecules of c of their force-dependent rates

k_nu (1/s) is read as MEDYAN states it, per (formin, G-actin) pair in a compartment of the paper's
V_ref = 500 × 500 × 400 nm³, i.e. a bimolecular constant k_nu · V_ref · N ≈ 0.30 µM⁻¹s⁻¹ for the
paper's 0.005 s⁻¹; rescaling by V_ref/V_c keeps it independent of the compartment size chosen.
Diffusion: channels of chemistry.ReactionNetwork.add_diffusion with D in nm²/s (per direction, or per
compartment: ``diffusion_channels``), or none where the scene splits diffusion from the reactions
(``diffusion_step`` > 0, warpmedyan/diffusion_split.py).
"""

from __future__ import annotations

import numpy as np

from .chemistry import COPIES_PER_UM_NM3, CompartmentGrid, ReactionNetwork
from .kernels import filament_chemistry as kfc
from .scene import Scene
from .scene_chemistry import REFERENCE_COMPARTMENT_NM3, diffusion_layout

__all__ = ["build_network", "diffusion_constants", "initial_counts", "copies", "total_copies"]

UM2_PER_S_TO_NM2 = 1.0e6
"""1 µm²/s in nm²/s."""


def build_network(scene: Scene, grid: CompartmentGrid, can_nucleate: np.ndarray | None = None,
                  diffusion_channels: str | None = None) -> ReactionNetwork:
    """Channels for ``scene.chemistry`` on ``grid``; nucleation only where ``can_nucleate`` (a point of
    the compartment lies far enough inside the shifted boundary); diffusion channels laid out per
    ``diffusion_channels`` ("direction" or "compartment"; None: the scene's engine's, diffusion_layout)."""
    chem = scene.chemistry
    per = diffusion_channels or diffusion_layout(chem, chem.engine)
    net = ReactionNetwork(list(chem.species), grid.count)
    n = grid.count
    live = [c for c in range(n) if grid.fraction[c] > 0]
    for name, d in diffusion_constants(scene).items():
        if d > 0 and n > 1 and chem.diffusion_step == 0:  # else split (warpmedyan/diffusion_split.py)
            net.add_diffusion(name, d, grid, per=per)
    a = chem.actin
    for c in live:
        g = net.slot("actin", c)
        per_copy = 1.0 / (COPIES_PER_UM_NM3 * grid.volume[c])
        formin_slot = net.slot("formin", c) if chem.formin else -1

        def weighted(kind_name, rate, weight, action, reactants=(), products=(), aux=-1):
            if rate > 0:
                net.add_channel(kind_name, rate, reactants, products, weight=weight * n + c, action=action,
                                compartment=c, aux=aux)

        weighted("barbed_polymerization", a.barbed_on * per_copy, kfc.BARBED_POLY, kfc.POLYMERIZE_BARBED, [g])
        weighted("pointed_polymerization", a.pointed_on * per_copy, kfc.POINTED_POLY, kfc.POLYMERIZE_POINTED, [g])
        weighted("barbed_depolymerization", a.barbed_off, kfc.BARBED_DEPOLY, kfc.DEPOLYMERIZE_BARBED, (), [g])
        weighted("pointed_depolymerization", a.pointed_off, kfc.POINTED_DEPOLY, kfc.DEPOLYMERIZE_POINTED, (), [g])
        weighted("destruction", a.destruction, kfc.DIMER, kfc.DESTROY, (), [g, g], aux=formin_slot)
        if chem.formin:
            weighted("formin_dissociation", chem.formin.dissociation, kfc.FORMIN_BOUND, kfc.RELEASE_FORMIN, (),
                     [formin_slot])
            ok = can_nucleate is None or bool(can_nucleate[c])
            rate = chem.formin.nucleation * REFERENCE_COMPARTMENT_NM3 / grid.volume[c]
            if ok and rate > 0:
                net.add_channel("nucleation", rate, [formin_slot, g], (), action=kfc.NUCLEATE, compartment=c, aux=g)
        if chem.linkers:
            slot = net.slot("alpha_actinin", c)
            weighted("linker_binding", chem.linkers.binding * per_copy, kfc.LINKER_PAIRS, kfc.BIND_LINKER, [slot])
            weighted("linker_unbinding", 1.0, kfc.LINKER_UNBIND, kfc.UNBIND_LINKER, aux=slot)
        if chem.motors:
            slot = net.slot("myosin", c)
            weighted("motor_binding", chem.motors.binding * REFERENCE_COMPARTMENT_NM3 / grid.volume[c],
                     kfc.MOTOR_PAIRS, kfc.BIND_MOTOR, [slot])
            weighted("motor_unbinding", 1.0, kfc.MOTOR_UNBIND, kfc.UNBIND_MOTOR, aux=slot)
            weighted("motor_walking", 1.0, kfc.MOTOR_WALK, kfc.WALK_MOTOR, aux=slot)
    if a.clamped:
        net.clamped.update(net.slot("actin", c) for c in range(n))
    return net


def diffusion_constants(scene: Scene) -> dict[str, float]:
    """Each diffusing species' D in nm²/s (the scene gives µm²/s), in slot order."""
    return {name: part.diffusion * UM2_PER_S_TO_NM2 for name, part in scene.chemistry.diffusing().items()}


def total_copies(concentration: float, grid: CompartmentGrid) -> int:
    """round(c N V): the molecules ``concentration`` µM makes in the whole inside volume."""
    return int(round(concentration * COPIES_PER_UM_NM3 * grid.volume.sum()))


def copies(concentration: float, grid: CompartmentGrid, rng: np.random.Generator) -> np.ndarray:
    """(compartments,) copy numbers for ``concentration`` µM spread over the inside volume: the total
    round(c N V) placed multinomially with probabilities V_c / V (a well-mixed start)."""
    return rng.multinomial(total_copies(concentration, grid), grid.volume / grid.volume.sum())


def initial_counts(scene: Scene, grid: CompartmentGrid, net: ReactionNetwork, rng: np.random.Generator) -> np.ndarray:
    """(slots,) copy numbers at t = 0. A clamped species holds round(c N V_c) in every compartment."""
    chem = scene.chemistry
    counts = np.zeros(net.slots, dtype=np.int64)
    for name, part in chem.diffusing().items():
        i = net.species.index(name)
        if name == "actin" and chem.actin.clamped:
            values = np.rint(part.concentration * COPIES_PER_UM_NM3 * grid.volume)
        else:
            values = copies(part.concentration, grid, rng)
        counts[i * grid.count: (i + 1) * grid.count] = values
    return counts
