"""End-to-end speed: simulated seconds per wall hour of the protocol (chemistry windows, minimization,
rate updates, snapshots) for examples/actomyosin_1um.toml and examples/ring_disk.toml, with each
minimizer (``--methods``) and diffusion step (``--diffusion-steps``), the wall time split between chemistry,
minimization (with the rate update) and output, against MEDYAN's published figures.

Each scene runs a warm-up (compilation, first binding) and then a timed stretch of windows with a
snapshot every 10 windows. actomyosin_1um starts from t = 0, so it times the network's first seconds;
``--checkpoint`` adds it from a trajectory's checkpoint, e.g. benchmarks/data/actomyosin_1um_1199s.vtkhdf:
the state of a full run from t = 0 (seed 1, exact NRM) at 1199 s, which the motors have contracted
into dense clusters (13× the volume-exclusion pairs of the first seconds), with its own settings and
each ``--methods`` minimizer (no diffusion-split variants: the checkpoint's network is the exact one).
The ring scene is started at the paper's steady-state composition (the filaments and G-actin of
benchmarks/chemistry.py, NMII and α-actinin present) instead of the 300 s growth phase, which this
benchmark cannot afford.

    python benchmarks/end_to_end.py [--devices cpu cuda:0] [--windows 100] [--warmup 20]
                                    [--methods lbfgs lbfgs-unpreconditioned cg]
                                    [--scenes actomyosin_1um ring] [--diffusion-steps 0 0.01]
                                    [--checkpoint benchmarks/data/actomyosin_1um_1199s.vtkhdf]
                                    [--out docs/performance.md]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import warp as wp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from chemistry import ring_scene, write_block  # noqa: E402

from warpmedyan import Scene, Simulation  # noqa: E402
from warpmedyan.batch import _checkpoint_group  # noqa: E402
from warpmedyan.device import resolve_device  # noqa: E402
from warpmedyan.simulation import frozen_heap  # noqa: E402
from warpmedyan.trajectory import Trajectory, TrajectoryWriter  # noqa: E402

MINIMIZERS = {"lbfgs": {"method": "lbfgs"},
              "lbfgs-unpreconditioned": {"method": "lbfgs", "preconditioner": "none"},
              "cg": {"method": "cg"}}
"""The ``--methods``: L-BFGS with its default filament preconditioner, plain L-BFGS, conjugate gradients."""

MEDYAN = {  # wall seconds per simulated second (LITERATURE.md 2.2, issue 4)
    "actomyosin_1um": ("MEDYAN 4.0, one CPU core: 2.5 h per 1000 s", 9.0),
}


def measure(scene: Scene, device: str, windows: int, warmup: int, checkpoint: str | None = None) -> dict:
    """Time ``windows`` windows of ``scene`` after ``warmup`` (from t = 0, seed 1), or of the trajectory
    ``checkpoint``'s own run from its checkpoint, with ``scene``'s minimizer settings."""
    if checkpoint is None:
        sim = Simulation(scene, device=device, seed=1)
    else:
        sim = Simulation.from_trajectory(checkpoint, device=device)
        sim.scene = dataclasses.replace(sim.scene, minimizer=scene.minimizer)
    for _ in range(warmup):
        sim.step()
    split = {"output": 0.0}
    before = dict(sim.timings)
    with tempfile.TemporaryDirectory() as tmp:
        writer = TrajectoryWriter.create(Path(tmp) / "bench.vtkhdf", sim)
        start = time.perf_counter()
        with frozen_heap():  # as a run's windows
            for k in range(windows):
                result = sim.step()
                if (k + 1) % 10 == 0:
                    t = time.perf_counter()
                    writer.write(sim, result)
                    split["output"] += time.perf_counter() - t
            wp.synchronize_device(device)
        wall = time.perf_counter() - start
        writer.close()
    split.update({k: sim.timings[k] - before[k] for k in before})
    simulated = windows * sim.chemistry.window
    return {"wall_per_sim_s": wall / simulated, "sim_s_per_hour": 3600.0 * simulated / wall,
            "split": {k: v / wall for k, v in split.items()}, "cylinders": sim.state.cylinders.count,
            "linkers": sim.state.linkers.count, "motors": sim.state.motors.count}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", nargs="+", default=["cpu"])
    parser.add_argument("--windows", type=int, default=100)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--methods", nargs="+", choices=tuple(MINIMIZERS), default=list(MINIMIZERS),
                        help="minimizers to compare")
    parser.add_argument("--scenes", nargs="+", choices=("actomyosin_1um", "ring"), default=["actomyosin_1um", "ring"])
    parser.add_argument("--diffusion-steps", nargs="+", type=float, default=[0.0],
                        help="[chemistry] diffusion_step values (s; 0: every jump an event, the exact default)")
    parser.add_argument("--checkpoint", help="also time actomyosin_1um from this trajectory's checkpoint")
    parser.add_argument("--out", default=str(ROOT / "docs" / "performance.md"))
    args = parser.parse_args()
    base = {}
    if "actomyosin_1um" in args.scenes:
        base["actomyosin_1um"] = Scene.from_toml(ROOT / "examples" / "actomyosin_1um.toml")
    if "ring" in args.scenes:
        base["ring_disk (steady-state start)"] = ring_scene("nrm")
    scenes = {f"{label}, {method}" + (f", diffusion split {step:g} s" if step else ""): dataclasses.replace(
        scene, minimizer=dataclasses.replace(scene.minimizer, **MINIMIZERS[method]),
        chemistry=dataclasses.replace(scene.chemistry, diffusion_step=step))
        for label, scene in base.items() for method in args.methods for step in args.diffusion_steps}
    starts = {label: None for label in scenes}
    if args.checkpoint:
        with Trajectory(args.checkpoint) as source:
            at = float(_checkpoint_group(source.meta).attrs["time"])
        for method in args.methods:
            label = f"actomyosin_1um from its checkpoint at {at:g} s, {method}"
            scene = Scene.from_toml(ROOT / "examples" / "actomyosin_1um.toml")
            scenes[label] = dataclasses.replace(scene, minimizer=dataclasses.replace(scene.minimizer,
                                                                                     **MINIMIZERS[method]))
            starts[label] = args.checkpoint
    for device in args.devices:
        device = resolve_device(device)
        name = wp.get_device(device).name if device.startswith("cuda") else "CPU, one thread"
        rows = []
        for label, scene in scenes.items():
            r = measure(scene, device, args.windows, warmup=args.warmup, checkpoint=starts[label])
            print(device, label, r, flush=True)
            anchor = MEDYAN.get(label.split(",")[0].split()[0])
            ratio = f"{anchor[1] / r['wall_per_sim_s']:.2g}× ({anchor[0]})" if anchor else "–"
            s = r["split"]
            rows.append(f"| {label} | {r['cylinders']} / {r['linkers']} / {r['motors']} | {r['wall_per_sim_s']:.3g} | "
                        f"{r['sim_s_per_hour']:.3g} | {s['chemistry']:.0%} / {s['minimization']:.0%} / "
                        f"{s['output']:.0%} | {ratio} |")
        write_block(Path(args.out), f"end-to-end:{device}", [
            f"### End to end on {name} ({device})",
            f"Measured {time.strftime('%Y-%m-%d')} with `benchmarks/end_to_end.py`, warm ({args.warmup} windows first), "
            f"{args.windows} windows of 10 ms, a snapshot every 10 windows.", "",
            "| scene | cylinders / linkers / motors at the end | wall s per simulated s | simulated s per wall hour | "
            "chemistry / minimization / output | vs MEDYAN |", "|---|---:|---:|---:|---|---|", *rows])


if __name__ == "__main__":
    main()
