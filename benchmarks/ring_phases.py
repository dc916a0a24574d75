"""Where a ring-scene window goes: throughput of a Batch of R ring replicas, then the same windows with
every phase bracketed by device synchronizations.

For each R of ``--replicas``: a Batch of benchmarks/chemistry.py's ring scene (the diffusion split at
``--diffusion-step``, the minimizer's ``--max-displacement``; base seed 1), relaxed, ``--warmup``
untimed windows, then

1. ``--windows`` windows without synchronizations: ms per window and per replica-window, the mean and
   the slowest replica's minimizer iterations per window, neighbour-list rebuilds per window;
2. ``--windows`` more with each phase (the chemistry's preparation, engine advance, transport,
   compactions, gather, minimization, rate updates) wrapped in ``wp.synchronize_device`` before and
   after: its ms per replica-window, and the device operations the host issued in it per replica-window
   (kernel launches, replayed or not; sorts; scans; copies; graph launches; reads to the host,
   ``array.numpy``; fills and host-to-device writes, ``zero_``, ``fill_``, ``assign``), each of which costs
   its host overhead whatever its size. The brackets add their own cost, so phases are for
   comparing phases and trees, and step 1 for throughput.

The phases nest: ``Batch.chemistry`` holds the chemistry's phases (``Batch._begin_chemistry`` the
preparation: each replica's sites, the near sites of all at once, the bound rows, the engines' refresh),
``Batch.mechanics`` the gather, the minimization and the rates, ``Batch._finish_bindings`` (a replica
alone: ``BindingChemistry.finish_window``) the unbound rows' compaction.

    python benchmarks/ring_phases.py [--device cuda:0] [--replicas 1 15] [--windows 10] [--warmup 8]
        [--diffusion-step 0.01] [--max-displacement 1.0] [--scene FILE] [--together] [--json out.json]

``--scene`` times another scene's replicas from t = 0 instead (e.g. examples/actomyosin_1um.toml).
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path

import warp as wp
import warp._src.context as wp_context

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from chemistry import nrm_loop, ring_scene  # noqa: E402

import warpmedyan.batch as batch_module  # noqa: E402
from warpmedyan.batch import Batch  # noqa: E402
from warpmedyan.binding import BindingChemistry  # noqa: E402
from warpmedyan.chemistry import NRMEngine  # noqa: E402
from warpmedyan.filament_chemistry import FilamentChemistry  # noqa: E402
from warpmedyan.mechanics import ForceField  # noqa: E402
from warpmedyan.scene import Scene  # noqa: E402
from warpmedyan.simulation import Simulation  # noqa: E402

PHASES = ((FilamentChemistry, "prepare"), (BindingChemistry, "prepare"), (BindingChemistry, "prepare_sites"),
          (BindingChemistry, "list_near"), (BindingChemistry, "prepare_rows"), (Batch, "_begin_chemistry"),
          (NRMEngine, "refresh"), (Batch, "_advance_engines"), (Simulation, "transport_at"),
          (BindingChemistry, "finish_window"), (BindingChemistry, "_drop_unbound"), (Batch, "_finish_bindings"),
          (FilamentChemistry, "compact"), (ForceField, "refresh_terms"),
          (Batch, "_gather"), (batch_module, "minimize"), (Simulation, "update_rates"), (Batch, "chemistry"),
          (Batch, "mechanics"))


OPERATIONS = ((wp, "launch", "launches"), (wp_context.Launch, "launch", "launches"),
              (wp.utils, "radix_sort_pairs", "sorts"), (wp.utils, "array_scan", "scans"),
              (wp.array, "numpy", "reads"), (wp.array, "zero_", "writes"), (wp.array, "fill_", "writes"),
              (wp.array, "assign", "writes"), (wp, "copy", "copies"), (wp, "capture_launch", "graphs"))


class Phases:
    """Wraps each phase; while ``on``, synchronizes the device around it, adds its wall seconds and
    counts the device operations (``OPERATIONS``) issued inside it, a nested phase's in its parents' too."""

    def __init__(self, device: str):
        self.device, self.on = device, False
        self.seconds: collections.defaultdict = collections.defaultdict(float)
        self.counts: collections.defaultdict = collections.defaultdict(collections.Counter)
        self._open: list[str] = []
        for owner, name in PHASES:
            if hasattr(owner, name):  # an older tree, timed against this one, may lack it
                setattr(owner, name, self._wrap(getattr(owner, name), f"{owner.__name__}.{name}"))
        for owner, name, kind in OPERATIONS:
            setattr(owner, name, self._counted(getattr(owner, name), kind))

    def _wrap(self, original, label: str):
        def bracketed(*args, **kwargs):
            if not self.on:
                return original(*args, **kwargs)
            wp.synchronize_device(self.device)
            self._open.append(label)
            start = time.perf_counter()
            try:
                result = original(*args, **kwargs)
                wp.synchronize_device(self.device)
            finally:
                self.seconds[label] += time.perf_counter() - start
                self._open.pop()
            return result
        return bracketed

    def _counted(self, original, kind: str):
        def counted(*args, **kwargs):
            if self._open:  # only inside a bracketed phase; a phase that calls itself counts once
                for label in set(self._open):
                    self.counts[label][kind] += 1
            return original(*args, **kwargs)
        return counted

    def clear(self) -> None:
        self.seconds.clear()
        self.counts.clear()


def measure(replicas: int, args: argparse.Namespace, phases: Phases) -> dict:
    scene = Scene.from_toml(args.scene) if args.scene else ring_scene("nrm", args.diffusion_step, args.max_displacement)
    batch = Batch(scene, replicas=replicas, device=args.device, seed=1, together=True if args.together else None)
    for sim in batch.sims:
        sim.minimize()
    for _ in range(args.warmup):
        batch.step()
    rebuilds = batch.forcefield.neighbor_rebuilds
    iterations, slowest = 0, 0
    wp.synchronize_device(args.device)
    start = time.perf_counter()
    for _ in range(args.windows):
        done = [r.iterations for r in batch.step() if r is not None]
        iterations, slowest = iterations + sum(done), slowest + max(done, default=0)
    wp.synchronize_device(args.device)
    wall = (time.perf_counter() - start) / args.windows
    rebuilds = (batch.forcefield.neighbor_rebuilds - rebuilds) / args.windows
    phases.clear()
    phases.on = True
    for _ in range(args.windows):
        batch.step()
    phases.on = False
    per = args.windows * replicas
    return {"replicas": replicas, "device_name": wp.get_device(args.device).name,
            "ms_per_window": 1e3 * wall, "ms_per_replica_window": 1e3 * wall / replicas,
            "s_per_simulated_s_per_replica": wall / replicas / scene.chemistry.window,
            "iterations_per_window": iterations / per, "slowest_iterations_per_window": slowest / args.windows,
            "rebuilds_per_window": rebuilds, "nrm_loop": nrm_loop(batch.sims[0]),
            "phases_ms_per_replica_window": {k: 1e3 * v / per for k, v in phases.seconds.items()},
            "operations_per_replica_window": {k: {kind: n / per for kind, n in sorted(c.items())}
                                              for k, c in phases.counts.items()},
            "bound": [(s.state.linkers.count, s.state.motors.count) for s in batch.sims]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--replicas", nargs="+", type=int, default=[1, 15])
    parser.add_argument("--windows", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=8)
    parser.add_argument("--diffusion-step", type=float, default=0.01)
    parser.add_argument("--max-displacement", type=float, default=1.0)
    parser.add_argument("--scene", help="a scene file instead of the ring scene (the two options above then do "
                                         "nothing), e.g. examples/actomyosin_1um.toml")
    parser.add_argument("--together", action="store_true",
                        help="step the replicas together on the CPU too (one chemistry and one minimization for all)")
    parser.add_argument("--json")
    args = parser.parse_args()
    phases = Phases(args.device)
    results = [measure(r, args, phases) for r in args.replicas]
    for result in results:
        print(json.dumps(result, indent=1), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "results": results}, indent=1))


if __name__ == "__main__":
    main()
