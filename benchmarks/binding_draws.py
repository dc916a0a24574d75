"""Binding draws against bindings: how many times the binding channels fire per chemistry window, and how
many of those firings bind, for actomyosin_1um from t = 0 and for trajectories' checkpoints.

A binding channel of compartment c fires at k · L_c · B_c, B_c its candidates (docs/chemistry.md §3);
a firing that draws no free pair binds nothing. The firings per window are estimated from the channels'
propensities at the end of each window (Σ a_j × window, averaged over the windows), the bindings from
the engine's count of firings that bound (``NRMEngine.events``). Their ratio is the share of the event
loop's binding work that binds. Reported with the sites and the share of them free at the end.

    python benchmarks/binding_draws.py [--windows 100] [--warmup 20] [--checkpoint ring.vtkhdf ...]
        [--out docs/performance.md]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from chemistry import write_block  # noqa: E402

from warpmedyan import Scene, Simulation  # noqa: E402
from warpmedyan.kernels.binding import FREE  # noqa: E402

KINDS = ("linker_binding", "motor_binding")


def measure(sim: Simulation, windows: int) -> dict:
    """Binding firings (estimated) and bindings per window of each species over ``windows`` windows."""
    kind = np.array(sim.network.kind)
    fired0 = sim.engine.events()[0].copy()
    drawn = {k: 0.0 for k in KINDS}
    for _ in range(windows):
        sim.step()
        prop = sim.engine.schedule.prop.numpy()[: sim.network.channels]
        for k in KINDS:
            drawn[k] += float(prop[kind == k].sum()) * sim.scene.chemistry.window
    fired = sim.engine.events()[0] - fired0
    occupant = sim.binding.sites["occupant"].numpy()
    out = {"time": sim.time, "sites": len(occupant), "free": float(np.mean(occupant == int(FREE)))}
    for k in KINDS:
        out[k] = (drawn[k] / windows, float(fired[kind == k].sum()) / windows)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--windows", type=int, default=100)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--checkpoint", nargs="*", default=[], help="also from these trajectories' checkpoints")
    parser.add_argument("--out", default=str(ROOT / "docs" / "performance.md"))
    args = parser.parse_args()
    scene = Scene.from_toml(ROOT / "examples" / "actomyosin_1um.toml")
    scene = dataclasses.replace(scene, chemistry=dataclasses.replace(scene.chemistry, diffusion_step=0.01))
    runs = {"actomyosin_1um from t = 0, diffusion split 0.01 s": Simulation(scene, device="cpu", seed=1)}
    for path in args.checkpoint:
        runs[f"{Path(path).name} from its checkpoint"] = Simulation.from_trajectory(path, device="cpu", seed=3)
    rows = []
    for label, sim in runs.items():
        for _ in range(args.warmup):
            sim.step()
        r = measure(sim, args.windows)
        print(label, r, flush=True)
        cells = [f"{d:.3g} / {b:.2f}" if d else "–" for d, b in (r[k] for k in KINDS)]
        rows.append(f"| {label} | {r['time']:.2f} | {r['sites']} | {100 * r['free']:.0f}% | {cells[0]} | {cells[1]} |")
    write_block(Path(args.out), "binding-draws:cpu", [
        "### Binding draws against bindings (cpu)",
        f"Measured {time.strftime('%Y-%m-%d')} with `benchmarks/binding_draws.py`: {args.windows} windows after "
        f"{args.warmup}; firings per window estimated from the binding channels' propensities at each window's end, "
        "bindings counted by the engine.", "",
        "| run | t at the end (s) | sites | free | α-actinin: firings / bindings per window | NMII: firings / bindings per window |",
        "|---|---:|---:|---:|---|---|", *rows])


if __name__ == "__main__":
    main()
