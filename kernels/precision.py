"""The two precisions every generic kernel is instantiated for."""

from collections.abc import Callable

import warp as wp

PRECISIONS = ((wp.float32, wp.vec3f), (wp.float64, wp.vec3d))
"""(scalar, vec3) pairs: a run's positions, forces and constants use one pair; energies are float64."""


_CONCRETE: dict[tuple[int, type], wp.Kernel] = {}


def overload_precisions(kernel: wp.Kernel, arg_types: Callable[[type, type], dict]) -> wp.Kernel:
    """Register ``kernel``'s float32 and float64 overloads; ``arg_types(scalar, vec3)`` maps each
    generic argument name to its concrete type."""
    for scalar, vec3 in PRECISIONS:
        _CONCRETE[(id(kernel), scalar)] = wp.overload(kernel, arg_types(scalar, vec3))
    return kernel


def for_precision(kernel: wp.Kernel, scalar: type) -> wp.Kernel:
    """The concrete overload of a generic kernel for ``scalar`` (the kernel itself if not generic).
    Launching it skips Warp's per-launch type inference, which dominates small launches on the CPU."""
    return _CONCRETE.get((id(kernel), scalar), kernel)
