"""Chemistry speed (first part): exact NRM events per second on the paper's ring-disk compartments
(4 µm × 400 nm disk, 500 × 500 × 400 nm compartments, 8 × 8 × 1) with G-actin diffusing at 20 µm²/s,
10 copies per inside compartment (the steady-state level, LITERATURE 2.2), for 1 and 64 replicas in one
launch. Filament reactions are not implemented yet, so this measures the engine on diffusion alone.

    python benchmarks/chemistry.py [--devices cpu cuda:0] [--out docs/performance.md]
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from warpmedyan import Scene  # noqa: E402
from warpmedyan.chemistry import CompartmentGrid, NRMEngine, ReactionNetwork  # noqa: E402
from warpmedyan.device import resolve_device  # noqa: E402


def measure(device: str, replicas: int, window: float) -> tuple[float, int]:
    scene = Scene.from_dict({"boundary": {"shape": "cylinder", "radius": 2000.0, "height": 400.0}})
    grid = CompartmentGrid(scene.boundary, scene.compartment_size)
    net = ReactionNetwork(["G"], grid.count)
    net.add_diffusion("G", 2.0e7, grid)
    start = np.where(grid.fraction > 0, 10, 0)
    eng = NRMEngine(net, start, device, seed=1, replicas=replicas)
    eng.advance(0.01)
    wp.synchronize_device(device)
    before = eng.events().sum()
    t = time.perf_counter()
    eng.advance(window)
    wp.synchronize_device(device)
    wall = time.perf_counter() - t
    events = int(eng.events().sum() - before)
    return events / wall, events


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", nargs="+", default=["cpu"])
    parser.add_argument("--out", default=str(ROOT / "docs" / "performance.md"))
    args = parser.parse_args()
    for device in args.devices:
        device = resolve_device(device)
        name = wp.get_device(device).name if device.startswith("cuda") else "CPU, one thread"
        rows = []
        for replicas in (1, 64):
            rate, events = measure(device, replicas, 1.0 if replicas == 1 else 0.2)
            rows.append((replicas, events, rate))
            print(device, replicas, events, f"{rate:.3g} events/s", flush=True)
        lines = [f"<!-- chemistry:{device} -->", f"### Exact NRM on {name} ({device})",
                 f"Measured {time.strftime('%Y-%m-%d')} with `benchmarks/chemistry.py`, warm: G-actin diffusion "
                 "on the ring disk's 8 × 8 × 1 compartments (52 inside, 208 jump channels), 10 copies each.", "",
                 "| replicas | events timed | events/s (all replicas) |", "|---:|---:|---:|"]
        lines += [f"| {r} | {e} | {v:.3g} |" for r, e, v in rows]
        lines.append(f"<!-- /chemistry:{device} -->")
        block = "\n".join(lines)
        path = Path(args.out)
        text = path.read_text()
        pat = re.compile(rf"<!-- chemistry:{re.escape(device)} -->.*?<!-- /chemistry:{re.escape(device)} -->", re.S)
        text = pat.sub(lambda m: block, text) if pat.search(text) else text.rstrip() + "\n\n" + block + "\n"
        path.write_text(text)


if __name__ == "__main__":
    main()
