"""The user-facing simulation object: a scene on a device, in a precision, from a seed."""

from __future__ import annotations

import secrets

import numpy as np

from .device import precision_types, resolve_device
from .mechanics import ForceField, MinimizeResult
from .scene import Scene
from .state import build_state

__all__ = ["Simulation"]


class Simulation:
    """A network built from ``scene`` on ``device`` ("cpu", "cuda", "cuda:N", "auto").

    precision: "float64" (default) or "float32" for positions, forces and constants (energies are
    always accumulated in float64). seed: an integer; None draws one, recorded in ``self.seed``.
    """

    def __init__(self, scene: Scene, device: str = "auto", precision: str = "float64", seed: int | None = None):
        precision_types(precision)  # validates
        self.scene = scene
        self.device = resolve_device(device)
        self.precision = precision
        self.seed = int(seed) if seed is not None else secrets.randbits(63)
        self.rng = np.random.default_rng(self.seed)
        self.state = build_state(scene, self.device, precision, self.rng)
        self.forcefield = ForceField(scene, self.state)
        self.unconverged_minimizations = 0

    def energy(self) -> dict[str, float]:
        """Energy per present term and "total", pN·nm, at the current positions."""
        return self.forcefield.evaluate(with_forces=False)[0]

    def forces(self) -> np.ndarray:
        """Total force on every bead, (beads, 3) pN (pinned beads included)."""
        return self.forcefield.evaluate(with_forces=True)[1]

    def bead_positions(self) -> np.ndarray:
        """Bead coordinates, (beads, 3) nm."""
        return self.state.bead_positions()

    def set_bead_positions(self, x: np.ndarray) -> None:
        """Overwrite every bead's coordinates, (beads, 3) nm."""
        self.state.set_bead_positions(x)

    def minimize(self, trace: bool = False) -> MinimizeResult:
        """Relax the network with the scene's minimizer settings; a non-converged result is counted in
        ``unconverged_minimizations`` and warned about."""
        result = self.forcefield.minimize(self.scene.minimizer, trace=trace)
        if not result.converged:
            self.unconverged_minimizations += 1
        return result
