"""Steady state from a checkpoint: wall time per simulated second of R replicas continued from a
trajectory past its growth phase, extrapolated to the paper's 2000 s.

benchmarks/data/ring_disk_f3_340s.vtkhdf is such a checkpoint: `examples/ring_disk.toml` with treadmilling
factor 3, `[chemistry] diffusion_step = 0.01` and the preconditioner shift of 1 pN/nm it had then (it has 10
since), seed 7, run from t = 0 to 340 s on an NVIDIA H200 in 308 s
(NMII and α-actinin added at 301 s; at 340 s 563 filaments, 3,521 cylinders, 3,773 bound α-actinin and 181
NMII), kept as its last snapshot and checkpoint. Another is made with, e.g.,

    warpmedyan run SCENE.toml --out ring.vtkhdf --time 340

The R replicas of a measurement are ``Batch.branch`` of the trajectory with base seed ``--seed``
(``warpmedyan run --branch``): they start from its last checkpoint and part from their first window on.
The minimizer settings of the batch and of its replicas get the measurement's ``max_displacement`` and
``preconditioner``, and their mechanics its ``volume_range``. The trajectory is only read.

For each R of ``--replicas``, each ``--max-displacement`` (nm; the minimizer's bead move per step), each
``--volume-range`` (nm; the closest approach below which two cylinders exclude each other) and each
``--preconditioner`` (L-BFGS's, docs/mechanics.md §6.3) and each ``--shift`` (its μ, pN/nm):
``--warmup`` untimed windows (compilation, graph capture), then ``--windows`` timed ones with one
device synchronization at each end (on the CPU each replica steps alone unless ``--minimize together``,
warpmedyan/batch.py). Reported: ms per window and per replica-window, wall seconds per
simulated second per replica, hours for 2000 s of every replica of the batch, the mean and the slowest
replica's minimizer iterations per window, and the share of :class:`~warpmedyan.batch.Batch`'s own
phase timers (chemistry, gather, minimization, rates; their ends are host reads, so each includes its
device work). ``--phases`` then runs as many windows again with every phase of
benchmarks/ring_phases.py bracketed by device synchronizations (ms per replica-window; the brackets add
their own cost). ``--out`` writes the table into docs/performance.md.

    python benchmarks/steady_state.py benchmarks/data/ring_disk_f3_340s.vtkhdf [--device cuda:0] [--replicas 1 15]
        [--windows 30] [--warmup 5] [--max-displacement 1 2] [--volume-range 27] [--preconditioner contacts filament]
        [--shift 1 3] [--seed 1] [--minimize default together] [--phases]
        [--json out.json] [--out docs/performance.md]
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import time
from pathlib import Path

import warp as wp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from chemistry import nrm_loop, write_block  # noqa: E402
from ring_phases import Phases  # noqa: E402

from warpmedyan.batch import Batch  # noqa: E402
from warpmedyan.device import resolve_device  # noqa: E402
from warpmedyan.scene import PRECONDITIONERS  # noqa: E402

PAPER_TIME = 2000.0
"""Simulated seconds of one trajectory of the paper's ring scene."""


def measure(path: str, device: str, replicas: int, max_displacement: float, volume_range: float,
            preconditioner: str, shift: float, together: bool | None, args: argparse.Namespace,
            phases: Phases | None) -> dict:
    batch = Batch.branch(path, replicas, seed=args.seed, device=device, together=together)
    minimizer = dataclasses.replace(batch.scene.minimizer, max_displacement=max_displacement,
                                    preconditioner=preconditioner, preconditioner_shift=shift)
    mechanics = dataclasses.replace(batch.scene.mechanics, volume_range=volume_range)
    batch.set_scene(dataclasses.replace(batch.scene, minimizer=minimizer, mechanics=mechanics))
    sims, start_time = batch.sims, batch.sims[0].time
    for _ in range(args.warmup):
        batch.step()
    for key in batch.timings:
        batch.timings[key] = 0.0
    iterations, slowest = 0, 0
    wp.synchronize_device(device)
    start = time.perf_counter()
    for _ in range(args.windows):
        done = [r.iterations for r in batch.step() if r is not None]
        iterations, slowest = iterations + sum(done), slowest + max(done, default=0)
    wp.synchronize_device(device)
    wall = (time.perf_counter() - start) / args.windows
    window = batch.scene.chemistry.window
    per_replica = wall / replicas
    timed = sum(batch.timings.values())
    shares = {k: v / timed for k, v in batch.timings.items()}  # before the bracketed windows add to them
    phase_ms = {}
    if phases is not None:
        phases.seconds.clear()
        phases.on = True
        for _ in range(args.windows):
            batch.step()
        phases.on = False
        phase_ms = {k: 1e3 * v / (args.windows * replicas) for k, v in phases.seconds.items()}
    lead = sims[0].state
    return {"replicas": replicas, "together": batch.together, "max_displacement": max_displacement,
            "volume_range": volume_range, "preconditioner": preconditioner,
            "shift": shift, "from_time": start_time, "nrm_loop": nrm_loop(batch.sims[0]),
            "ms_per_window": 1e3 * wall, "ms_per_replica_window": 1e3 * per_replica,
            "s_per_simulated_s_per_replica": per_replica / window,
            "hours_for_2000_s": wall / window * PAPER_TIME / 3600.0,
            "iterations_per_window": iterations / (args.windows * replicas),
            "slowest_iterations_per_window": slowest / args.windows,
            "phase_shares": shares,
            "phases_ms_per_replica_window": phase_ms,
            "first_replica": {"filaments": lead.filaments.count, "cylinders": lead.cylinders.count,
                              "linkers": lead.linkers.count, "motors": lead.motors.count}}


def table(results: list[dict], device: str, args: argparse.Namespace) -> list[str]:
    name = wp.get_device(device).name if device.startswith("cuda") else "CPU"
    first = results[0]
    state = first["first_replica"]
    lines = [f"### Steady state from a checkpoint ({device})",
             f"Measured {time.strftime('%Y-%m-%d')} with `benchmarks/steady_state.py` on {name}, warm: replicas "
             f"branched at t = {first['from_time']:.0f} s from the checkpoint of `{Path(args.trajectory).name}` "
             f"(first replica at the end: {state['filaments']} filaments, {state['cylinders']} cylinders, "
             f"{state['linkers']} linkers and {state['motors']} motors bound); {args.windows} timed windows "
             f"after {args.warmup}; the NRM's event loop on the {first['nrm_loop']}.", "",
             "| replicas | minimized | max_displacement (nm) | volume_range (nm) | preconditioner | ms per window "
             "| ms per replica-window | s per simulated s per replica | h for 2000 s of all "
             "| iterations mean / slowest | chemistry / minimization |",
             "|---:|---|---:|---:|---|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        shares = r["phase_shares"]
        steps = "together" if r["together"] else "alone"
        lines.append(f"| {r['replicas']} | {steps} | {r['max_displacement']:g} | {r['volume_range']:g} | "
                     f"{r['preconditioner']}, μ = {r['shift']:g} | {r['ms_per_window']:.1f} | "
                     f"{r['ms_per_replica_window']:.2f} | {r['s_per_simulated_s_per_replica']:.2f} | "
                     f"{r['hours_for_2000_s']:.2f} | {r['iterations_per_window']:.1f} / "
                     f"{r['slowest_iterations_per_window']:.1f} | {shares['chemistry']:.0%} / "
                     f"{shares['minimization']:.0%} |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("trajectory")
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--replicas", nargs="+", type=int, default=[1, 15])
    parser.add_argument("--windows", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--max-displacement", nargs="+", type=float, default=[1.0, 2.0])
    parser.add_argument("--volume-range", nargs="+", type=float, default=[27.0])
    parser.add_argument("--preconditioner", nargs="+", choices=PRECONDITIONERS, default=["contacts"])
    parser.add_argument("--shift", nargs="+", type=float, default=[1.0], help="the preconditioner's μ, pN/nm")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--minimize", nargs="+", choices=("default", "together"), default=["default"],
                        help="'together': one minimization of all replicas, on the CPU too (where by default each "
                             "replica steps alone)")
    parser.add_argument("--phases", action="store_true")
    parser.add_argument("--json")
    parser.add_argument("--out", help="write the table into this markdown file (docs/performance.md)")
    args = parser.parse_args()
    if min(args.shift) <= 0:
        parser.error("--shift: the preconditioner's μ must be > 0 pN/nm")
    device = resolve_device(args.device)
    phases = Phases(device) if args.phases else None
    results = []
    grid = itertools.product(args.replicas, args.minimize, args.max_displacement, args.volume_range,
                             args.preconditioner, args.shift)
    for replicas, mode, cap, reach, kind, shift in grid:
        together = True if mode == "together" else None
        results.append(measure(args.trajectory, device, replicas, cap, reach, kind, shift, together, args, phases))
        print(json.dumps(results[-1]), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "results": results}, indent=1))
    if args.out:
        write_block(Path(args.out), f"steady_state:{device}", table(results, device, args))


if __name__ == "__main__":
    main()
