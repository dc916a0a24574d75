"""L-BFGS against Polak–Ribière CG on the states the protocol actually minimizes: force evaluations,
iterations, wall time and the energy reached, per method, from the same positions.

States: the paper's disk (actin only, treadmilling factor 1) after N growth windows, when new
filaments press on each other and on the walls, and MEDYAN's 1 µm³ actomyosin system after N windows
with NMII bound. Each state is built by stepping the protocol, then one more chemistry window is run
and the minimizers start from that unrelaxed state.

    python benchmarks/minimizer.py [--devices cpu cuda:0] [--windows 15 30] [--out docs/performance.md]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
import warnings
from pathlib import Path

import warp as wp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from chemistry import write_block  # noqa: E402

from warpmedyan import Scene, Simulation  # noqa: E402
from warpmedyan.device import resolve_device  # noqa: E402

SCENES = {
    "disk, actin only": ROOT / "examples" / "ring_disk.toml",
    "actomyosin 1 µm³": ROOT / "examples" / "actomyosin_1um.toml",
}
METHODS = (("cg", 10), ("lbfgs", 3), ("lbfgs", 5), ("lbfgs", 10))


def state(path: Path, device: str, windows: int) -> Simulation:
    scene = Scene.from_toml(path)
    sim = Simulation(scene, device=device, seed=1, engine="nrm")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(windows):
            sim.step()
    sim.advance_chemistry(sim.chemistry.window)
    return sim


def compare(sim: Simulation) -> list[dict]:
    """Minimize from the same positions with every method; evaluations are the result's
    energy-and-force evaluations."""
    x0 = sim.bead_positions().copy()
    rows = []
    try:
        for method, history in METHODS:
            sim.set_bead_positions(x0)
            settings = dataclasses.replace(sim.scene.minimizer, method=method, history=history)
            sim.forcefield.minimize(settings)  # warm: kernels compiled and loaded
            sim.set_bead_positions(x0)
            wp.synchronize()
            start = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                result = sim.forcefield.minimize(settings)
            wp.synchronize()
            rows.append({"method": method if method == "cg" else f"lbfgs m={history}", "iterations": result.iterations,
                         "evaluations": result.evaluations, "wall": time.perf_counter() - start,
                         "energy": result.energy["total"], "converged": result.converged})
    finally:
        sim.set_bead_positions(x0)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", nargs="+", default=["cpu"])
    parser.add_argument("--windows", nargs="+", type=int, default=[15, 30])
    parser.add_argument("--out", default=str(ROOT / "docs" / "performance.md"))
    args = parser.parse_args()
    for device in args.devices:
        device = resolve_device(device)
        name = wp.get_device(device).name if device.startswith("cuda") else "CPU, one thread"
        lines = [f"Minimizers on {name} ({time.strftime('%Y-%m-%d')}, warm: kernels loaded, one untimed run "
                 "first). Evaluations count energy-and-force launches; wall in ms.", "",
                 "| state | beads | method | iterations | evaluations | wall (ms) | energy reached (pN·nm) |",
                 "|---|---|---|---|---|---|---|"]
        for label, path in SCENES.items():
            for windows in args.windows:
                sim = state(path, device, windows)
                for row in compare(sim):
                    print(device, label, windows, row, flush=True)
                    lines.append(f"| {label}, {windows} windows | {sim.state.beads.count} | {row['method']} | "
                                 f"{row['iterations']} | {row['evaluations']} | {1e3 * row['wall']:.0f} | "
                                 f"{row['energy']:.4g}{'' if row['converged'] else ' (not converged)'} |")
        write_block(Path(args.out), f"minimizer:{device}", lines)


if __name__ == "__main__":
    main()
