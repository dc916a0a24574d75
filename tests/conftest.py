"""Shared fixtures: the devices to run on (CPU always, CUDA when present) and scene builders."""

import os

import numpy as np
import pytest
import warp as wp

os.environ.setdefault("WARP_CACHE_PATH", os.path.join(os.path.dirname(__file__), "..", ".warp-cache"))

from warpmedyan import Scene, Simulation, copies  # noqa: E402
from warpmedyan.device import resolve_device  # noqa: E402

resolve_device("auto")  # initialise Warp quietly
copies.CHECK_OVERLAPS = True  # every batched copy of the tests is checked for jobs that race on a GPU
# CPU always in CI; CUDA where present (the CUDA machine's Warp may lack the CPU compiler)
DEVICES = [d for d in ("cpu", "cuda:0") if d in {dev.alias for dev in wp.get_devices()}]

# Tolerances per precision for comparing warpmedyan against references (relative, on norms).
# float32: bead coordinates of ~1e3 nm carry ~6e-5 nm rounding, so bond-length differences of a few nm
# lose ~1e-4 relative accuracy in forces (measured 3.7e-4 in the worst term); 2e-3 bounds it.
TOLERANCE = {"float64": 1e-9, "float32": 2e-3}


@pytest.fixture(params=DEVICES)
def device(request):
    return request.param


def scene_dict(filaments=(), box=2000.0, shift=10.0, **sections):
    """A box scene with explicit filaments [(beads, monomers), ...] and optional section overrides."""
    data = {
        "boundary": {"shape": "box", "size": [box, box, box], "shift": shift},
        "filaments": [{"beads": np.asarray(b).tolist(), "monomers": m if isinstance(m, int) else list(m)}
                      for b, m in filaments],
    }
    for name, value in sections.items():
        data[name] = value
    return data


def make_sim(filaments=(), device="cpu", precision="float64", seed=0, **kw):
    return Simulation(Scene.from_dict(scene_dict(filaments, **kw)), device=device, precision=precision, seed=seed)


def finite_difference_forces(sim, h=1e-4):
    """−∂E/∂x by central differences (float64), (beads, 3) pN."""
    x0 = sim.bead_positions()
    grad = np.zeros_like(x0)
    for i in range(x0.shape[0]):
        for k in range(3):
            xp = x0.copy()
            xp[i, k] += h
            sim.set_bead_positions(xp)
            ep = sim.energy()["total"]
            xp[i, k] -= 2 * h
            sim.set_bead_positions(xp)
            em = sim.energy()["total"]
            grad[i, k] = (ep - em) / (2 * h)
    sim.set_bead_positions(x0)
    return -grad


def relative_error(a, b):
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / max(np.linalg.norm(b), 1e-300))
