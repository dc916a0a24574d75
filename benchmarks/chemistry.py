"""Chemistry speed on the paper's ring scene (4 µm × 400 nm disk, 8 × 8 × 1 compartments of
500 × 500 × 400 nm): 820 filaments of 148 monomers lying in the shifted disk (the paper's mean length
and ≈ 40 µM total actin), G-actin at its steady-state 0.17 µM, 0.1 µM formin, 4 µM α-actinin and
0.06 µM NMII, all channels of the full network. Measured: exact NRM events per second and the wall
time of one 10 ms window for NRM and tau-leaping (ε = 0.03), chemistry only (the per-window site,
near-site and weight preparation included), after a warm-up that lets linkers and motors bind. A second
table times the NRM engine alone on G-actin diffusion for 1 and 64 replicas in one launch (filament
networks run one replica per engine so far).

    python benchmarks/chemistry.py [--devices cpu cuda:0] [--out docs/performance.md]
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from warpmedyan import Scene, Simulation  # noqa: E402
from warpmedyan.chemistry import CompartmentGrid, NRMEngine, ReactionNetwork  # noqa: E402
from warpmedyan.device import resolve_device  # noqa: E402
from warpmedyan.state import split_monomers  # noqa: E402

FILAMENTS, MONOMERS = 820, 148


def ring_scene(engine: str, diffusion_step: float = 0.0, max_displacement: float = 1.0) -> Scene:
    """The ring scene at steady-state composition, filaments flat in the shifted disk (z in 150..250 nm);
    ``diffusion_step`` (s) is the scene's [chemistry] diffusion_step (0: exact, the default) and
    ``max_displacement`` (nm) its [minimizer] max_displacement (1, the default)."""
    rng = np.random.default_rng(0)
    m = split_monomers(MONOMERS)
    offsets = np.concatenate([[0.0], np.cumsum(m)]) * 2.7
    filaments = []
    while len(filaments) < FILAMENTS:
        centre = np.array([*rng.uniform(100, 3900, 2), rng.uniform(150, 250)])
        angle = rng.uniform(0, 2 * math.pi)
        d = np.array([math.cos(angle), math.sin(angle), 0.0])
        beads = centre + (offsets - offsets[-1] / 2)[:, None] * d
        if np.hypot(beads[:, 0] - 2000, beads[:, 1] - 2000).max() < 1890:
            filaments.append({"beads": beads.tolist(), "monomers": list(m)})
    return Scene.from_dict({
        "boundary": {"shape": "cylinder", "radius": 2000.0, "height": 400.0},
        "filaments": filaments,
        "minimizer": {"max_displacement": max_displacement},
        "chemistry": {"engine": engine, "actin": {"concentration": 0.17}, "formin": {"concentration": 0.1},
                      "alpha_actinin": {"concentration": 4.0}, "myosin": {"concentration": 0.06},
                      "diffusion_step": diffusion_step},
    })


def measure_ring(device: str, engine: str, windows: int = 20) -> dict:
    sim = Simulation(ring_scene(engine), device=device, seed=1)
    for _ in range(30):  # 0.3 s of warm-up: compile, bind linkers and motors
        sim.advance_chemistry(0.01)
    wp.synchronize_device(device)
    before = sim.engine.events().sum()
    t = time.perf_counter()
    for _ in range(windows):
        sim.advance_chemistry(0.01)
    wp.synchronize_device(device)
    wall = time.perf_counter() - t
    events = int(sim.engine.events().sum() - before)
    return {"events": events, "rate": events / wall, "window_ms": 1e3 * wall / windows,
            "channels": sim.network.channels, "linkers": sim.state.linkers.count, "motors": sim.state.motors.count,
            "leaps": float(sim.engine.leaps()[0]) / (windows + 30) if engine == "tau" else None}


def measure_diffusion(device: str, replicas: int, window: float) -> tuple[float, int]:
    scene = Scene.from_dict({"boundary": {"shape": "cylinder", "radius": 2000.0, "height": 400.0}})
    grid = CompartmentGrid(scene.boundary, scene.compartment_size)
    net = ReactionNetwork(["G"], grid.count)
    net.add_diffusion("G", 2.0e7, grid)
    eng = NRMEngine(net, np.where(grid.fraction > 0, 10, 0), device, seed=1, replicas=replicas)
    eng.advance(0.01)
    wp.synchronize_device(device)
    before = eng.events().sum()
    t = time.perf_counter()
    eng.advance(window)
    wp.synchronize_device(device)
    wall = time.perf_counter() - t
    events = int(eng.events().sum() - before)
    return events / wall, events


def nrm_loop(sim) -> str:
    """Where a replica's exact NRM event loop runs ("host" CPU or "device"), or the other engine's name."""
    return ("host" if sim.engine.host else "device") if sim.engine_name == "nrm" else sim.engine_name


def write_block(path: Path, tag: str, lines: list[str]) -> None:
    block = "\n".join([f"<!-- {tag} -->", *lines, f"<!-- /{tag} -->"])
    text = path.read_text()
    pat = re.compile(rf"<!-- {re.escape(tag)} -->.*?<!-- /{re.escape(tag)} -->", re.S)
    text = pat.sub(lambda m: block, text) if pat.search(text) else text.rstrip() + "\n\n" + block + "\n"
    path.write_text(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", nargs="+", default=["cpu"])
    parser.add_argument("--out", default=str(ROOT / "docs" / "performance.md"))
    args = parser.parse_args()
    for device in args.devices:
        device = resolve_device(device)
        name = wp.get_device(device).name if device.startswith("cuda") else "CPU, one thread"
        day = time.strftime("%Y-%m-%d")
        ring = {engine: measure_ring(device, engine) for engine in ("nrm", "tau")}
        for engine, r in ring.items():
            print(device, engine, r, flush=True)
        n, tau = ring["nrm"], ring["tau"]
        write_block(Path(args.out), f"chemistry-ring:{device}", [
            f"### Ring-scene chemistry on {name} ({device})",
            f"Measured {day} with `benchmarks/chemistry.py`, warm, one replica: {FILAMENTS} filaments of "
            f"{MONOMERS} monomers, {n['channels']} channels, {n['linkers']} linkers and {n['motors']} motors "
            "bound after the 0.3 s warm-up; 20 windows of 10 ms, chemistry only.", "",
            "| engine | events/s | wall time per 10 ms window (ms) | leaps per window |", "|---|---:|---:|---:|",
            f"| NRM (exact) | {n['rate']:.3g} | {n['window_ms']:.3g} | – |",
            f"| tau-leaping, ε = 0.03 | {tau['rate']:.3g} | {tau['window_ms']:.3g} | {tau['leaps']:.3g} |",
        ])
        rows = []
        for replicas in (1, 64):
            rate, events = measure_diffusion(device, replicas, 1.0 if replicas == 1 else 0.2)
            rows.append(f"| {replicas} | {events} | {rate:.3g} |")
            print(device, replicas, events, f"{rate:.3g} events/s", flush=True)
        write_block(Path(args.out), f"chemistry:{device}", [
            f"### Exact NRM engine alone on {name} ({device})",
            f"Measured {day} with `benchmarks/chemistry.py`, warm: G-actin diffusion on the ring disk's "
            "8 × 8 × 1 compartments (52 inside, 208 jump channels), 10 copies each.", "",
            "| replicas | events timed | events/s (all replicas) |", "|---:|---:|---:|", *rows])


if __name__ == "__main__":
    main()
