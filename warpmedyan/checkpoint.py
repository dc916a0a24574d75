"""Everything a run needs to continue exactly: the state's live rows, the engine's schedule and random
state, the filament and binding counters, the host random generator, the clock and the window count.

A checkpoint is a flat mapping name → array plus scalar attributes, written into the trajectory by
:meth:`~warpmedyan.trajectory.TrajectoryWriter.checkpoint`. Restoring it into a Simulation built from
the same scene, seed, device and precision continues the run bit for bit on the CPU (the NRM's stream
is re-seeded per window from the window count; the minimizer keeps no state between windows).
"""

from __future__ import annotations

import json

import numpy as np

from .state import GROWTH_THRESHOLD

ENTITIES = ("beads", "cylinders", "filaments", "linkers", "motors", "loads")
SCHEDULE = ("counts", "time", "rng", "prop", "tau", "fired")
TAU_EXTRA = ("scale", "accepted", "dropped_events")

__all__ = ["capture", "refiled_events", "restore"]


def capture(sim) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, attributes) of the simulation's full state."""
    payload = {}
    attrs = {"time": sim.time, "windows": sim.windows_done, "rng": json.dumps(sim.rng.bit_generator.state),
             "unconverged": sim.unconverged_minimizations}
    for name in ENTITIES:
        group = getattr(sim.state, name)
        for key in group.specs:
            payload[f"{name}/{key}"] = group.host(key)
        attrs[f"capacity_{name}"] = group.capacity  # restored too: tau-leaping's drops depend on room
    if sim.chemistry is not None:
        eng = sim.engine
        for key in SCHEDULE:
            payload[f"engine/{key}"] = getattr(eng.schedule, key).numpy()
        if hasattr(eng, "accepted"):
            for key in TAU_EXTRA:
                payload[f"engine/{key}"] = getattr(eng, key).numpy()
            attrs["exact_windows"] = eng.exact_windows
        payload["filament_counters"] = sim.filament_chemistry.counters.numpy()
        if sim.binding is not None:
            payload["binding_counters"] = sim.binding.counters.numpy()
        attrs.update(engine_window=eng.window, engine_clock=eng.clock,
                     events_applied=len(sim.chemistry.events) - len(sim._pending_events))
    return payload, attrs


def restore(sim, group, recorded_network=None) -> None:
    """Load a checkpoint (an h5py group written from :func:`capture`) into ``sim``. Given the
    ``recorded_network`` (a ReactionNetwork) where it differs from ``sim``'s (another layout of the
    diffusion channels), the copy numbers are loaded and the events refiled (:func:`refiled_events`), and
    the caller draws the schedule anew (NRMEngine.redraw: a branch)."""
    a = group.attrs
    for name in ENTITIES:
        entity = getattr(sim.state, name)
        entity.reserve(int(GROWTH_THRESHOLD * int(a[f"capacity_{name}"])))  # the same doublings as the run
        entity.replace(**{key: group[f"{name}/{key}"][()] for key in entity.specs})
    sim.time = float(a["time"])
    sim.windows_done = int(a["windows"])
    sim.rng.bit_generator.state = json.loads(a["rng"])
    sim.unconverged_minimizations = int(a["unconverged"])
    if sim.chemistry is not None:
        eng = sim.engine
        for key in SCHEDULE if recorded_network is None else ("counts", "time", "rng"):
            _assign(getattr(eng.schedule, key), group, f"engine/{key}")
        if recorded_network is not None:
            fired = group["engine/fired"][()]
            _check_shape(fired.shape, (max(eng.replicas * recorded_network.channels, 1),), "engine/fired")
            eng.schedule.fired.assign(refiled_events(recorded_network, sim.network, fired))
        if hasattr(eng, "accepted"):
            for key in TAU_EXTRA:
                _assign(getattr(eng, key), group, f"engine/{key}")
            eng.exact_windows = int(a.get("exact_windows", 0))
        eng.window, eng.clock = int(a["engine_window"]), float(a["engine_clock"])
        eng.mark_stale()  # the checkpoint's schedule may not have been rescaled since its last transport
        sim.filament_chemistry.counters.assign(group["filament_counters"][()])
        sim.filament_chemistry.rebuild_pool()
        if sim.binding is not None:
            sim.binding.counters.assign(group["binding_counters"][()])
            sim.binding.rebuild_pool()
        sim._pending_events = list(sim.chemistry.events)[int(a["events_applied"]):]
    sim.forcefield.refresh_terms()


def refiled_events(recorded, network, fired: np.ndarray) -> np.ndarray:
    """(channels of ``network``,) int64: the cumulative firings ``fired`` of the ``recorded`` network's
    channels, each filed under the first channel of ``network`` with its kind, compartment and first
    reactant: a per-compartment diffusion channel gathers its compartment's per-direction ones (and the
    first of those takes them the other way), every other channel is the same in both, so the events per
    kind that trajectories record are kept."""
    first = {}
    for j in range(network.channels):
        first.setdefault((network.kind[j], network.compartment[j], network.r0[j]), j)
    out = np.zeros(network.channels, dtype=np.int64)
    for j in range(recorded.channels):
        key = (recorded.kind[j], recorded.compartment[j], recorded.r0[j])
        if key in first:
            out[first[key]] += fired[j]
        elif fired[j]:
            raise ValueError(f"a fired {recorded.kind[j]} channel of the checkpoint has no counterpart in this network")
    return out


def _assign(array, group, key: str) -> None:
    """``array`` ← the checkpoint's ``key``, which must have its shape (Warp's assign would copy what fits)."""
    saved = group[key][()]
    _check_shape(saved.shape, array.shape, key)
    array.assign(saved)


def _check_shape(saved: tuple, needed: tuple, key: str) -> None:
    if saved != needed:
        raise ValueError(f"the checkpoint's {key} has shape {saved} where this simulation's reaction network "
                         f"needs {needed}: the trajectory was written with another network than its recorded "
                         "scene builds (a scene changed in Python after it was read records its original text)")
