"""Choosing the Warp device and the floating-point precision of a run."""

from __future__ import annotations

import logging
import os

import warp as wp

__all__ = ["DeviceError", "resolve_device", "precision_types", "PRECISION_NAMES", "NRM_LOOPS"]

PRECISION_NAMES = ("float32", "float64")

NRM_LOOPS = {"auto": None, "host": True, "device": False}
"""Where the exact NRM's event loop runs, by name, as ``Simulation(nrm_host=...)`` takes it (None: the
host CPU when the device is a GPU)."""


class DeviceError(ValueError):
    """A device or precision this machine cannot provide."""


def _init_warp() -> None:
    """Initialise Warp once, without its banner (set WARPMEDYAN_VERBOSE_WARP=1 to see it)."""
    if not os.environ.get("WARPMEDYAN_VERBOSE_WARP"):
        wp.config.quiet = True
        wp.config.log_level = logging.ERROR
    wp.init()


def resolve_device(device: str = "auto") -> str:
    """Map "cpu", "cuda", "cuda:N" or "auto" (CUDA if present, else CPU) to a Warp device name.

    Raises ValueError naming the devices this machine has when the request cannot be met.
    """
    _init_warp()
    names = [d.alias for d in wp.get_devices()]
    if device == "auto":
        return "cuda:0" if wp.is_cuda_available() else "cpu"
    if device == "cuda":
        device = "cuda:0"
    if device not in names:
        raise DeviceError(f"device '{device}' is not available here; choose one of: auto, {', '.join(names)}")
    return device


def precision_types(precision: str) -> tuple[type, type]:
    """(scalar, vec3) Warp types for "float32" or "float64"."""
    if precision == "float32":
        return wp.float32, wp.vec3f
    if precision == "float64":
        return wp.float64, wp.vec3d
    raise DeviceError(f"precision must be one of {', '.join(PRECISION_NAMES)} (got {precision!r})")
