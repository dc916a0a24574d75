"""Where a batch's host time goes: cProfile over a Batch's windows, per replica-window.

On a GPU a batch's window is bound by the host (docs/batch.md): the Python that issues each replica's
launches, sorts, scans and reads. cProfile measures that host time function by function. Each line of
the output is a function with its calls and its own time (``tottime``: the time in the function, not
in the functions it calls) and its time with its callees (``cumtime``), both per replica-window; the
``--top`` lines with the most own time, then those with the most time with callees.

cProfile's cost per call (about 1 µs) inflates functions made of many small calls, such as the host
mirror's staging, two or three times. ``--timers`` measures instead, without the profiler, the host's
wall time inside each function of ``TIMED`` (with their callees, waits on the device included; a
function that calls itself counts once): the real split of a window's host time, function by function.
Each output also gives the time of Python's garbage collector over the profiled windows (its collections,
timed by ``gc.callbacks``). The windows run with the heap frozen, as a run's do
(``warpmedyan.simulation.frozen_heap``), unless ``--thawed``.
``--device-time`` records instead the device's own activity (``wp.timing_begin`` with ``TIMING_ALL``:
each kernel launch, graph launch, copy and fill on a CUDA device, with its time on the device): per
replica-window their count and device ms by kind, then the ``--top`` names with the most device time.
Their sum against the wall time tells whether the window is bound by the host or by the device (several
processes on one card share its time). Sorts and scans run inside Warp's native code and are not
recorded; a replayed graph counts as one activity. With ``--ungraphed`` the minimizer launches each
trial from the host instead of replaying its graph, so that its kernels are listed one by one; those
trials then evaluate the full pair list and rebuild the preconditioner at every iteration, which the
graph's conditional branches skip, so their volume exclusion and preconditioner rows overstate the graph's.

The batch is ``Batch.branch`` of a trajectory's last checkpoint (``--checkpoint``, e.g. the kept ring
checkpoint at 340 s) or a scene from t = 0 (``--scene``), ``--replicas`` replicas with base seed 1;
``--warmup`` windows untimed (compiles, graphs), then ``--windows`` windows under the profiler. The
profiler adds its own cost to every Python call (about 1 µs), so the lines are for comparing functions,
and benchmarks/ring_phases.py or steady_state.py for throughput.

    python benchmarks/host_profile.py (--checkpoint FILE | --scene FILE) [--device cuda:0] [--replicas 15]
        [--windows 20] [--warmup 5] [--shift 10] [--together] [--top 40] [--stats out.prof]
        [--timers | --device-time [--ungraphed]] [--thawed]
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import cProfile
import dataclasses
import functools
import gc
import importlib
import pstats
import sys
import time
from pathlib import Path

import warp as wp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from chemistry import nrm_loop  # noqa: E402

import warpmedyan.batch  # noqa: E402
from warpmedyan.batch import Batch  # noqa: E402
from warpmedyan.scene import Scene  # noqa: E402
from warpmedyan.simulation import frozen_heap  # noqa: E402


TIMED = ("batch.Batch.chemistry", "batch.Batch._begin_chemistry", "batch.Batch._advance_engines",
         "host_launch.HostMirror.stage", "host_launch.run_host_launches", "host_launch.HostLaunch.finish",
         "binding.BindingChemistry.prepare", "binding.BindingChemistry.prepare_sites",
         "binding.BindingChemistry.list_near", "binding.BindingChemistry.prepare_rows",
         "near_sites.BatchListing.list", "near_sites.NearListing.run", "near_sites.NearListing._count_partners",
         "binding.BindingChemistry.link_bound", "batch.Batch._finish_bindings",
         "binding.BindingChemistry.before_launch", "binding.BindingChemistry.after_launch",
         "binding.BindingChemistry.finish_window", "binding.BindingChemistry._drop_unbound",
         "filament_chemistry.FilamentChemistry.prepare", "filament_chemistry.FilamentChemistry.before_launch",
         "filament_chemistry.FilamentChemistry.after_launch", "filament_chemistry.FilamentChemistry.compact",
         "simulation.Simulation.begin_chemistry", "simulation.Simulation.count_sites",
         "simulation.Simulation.begin_engine", "simulation.Simulation.end_chemistry",
         "simulation.Simulation.transport_at", "diffusion_split.DiffusionPropagator.apply",
         "simulation.Simulation.close_chemistry", "batch.Batch.mechanics", "batch.Batch._gather", "batch.minimize",
         "mechanics.ForceField.load_forces", "simulation.Simulation.update_rates")
"""Functions of warpmedyan (module.owner.name) that ``--timers`` times."""


class Timers:
    """Wraps each function of ``TIMED`` (that the imported warpmedyan has) to add its wall seconds and
    calls while ``on``."""

    def __init__(self):
        self.on = False
        self.seconds: collections.Counter = collections.Counter()
        self.calls: collections.Counter = collections.Counter()
        self._open: collections.Counter = collections.Counter()
        for path in TIMED:
            module, *owner, name = path.split(".")
            target = importlib.import_module(f"warpmedyan.{module}")
            for part in owner:
                target = getattr(target, part)
            if hasattr(target, name):  # an older tree, timed against this one, may lack it
                setattr(target, name, self._wrap(getattr(target, name), path))

    def _wrap(self, original, label: str):
        def timed(*args, **kwargs):
            if not self.on or self._open[label]:
                return original(*args, **kwargs)
            self._open[label] += 1
            start = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                self.seconds[label] += time.perf_counter() - start
                self.calls[label] += 1
                self._open[label] -= 1
        return timed

    def lines(self, per: int) -> list[str]:
        out = [f"{'calls':>9} {'host ms':>9}  function (per replica-window, with callees)"]
        for label in TIMED:
            if self.calls[label]:
                out.append(f"{self.calls[label] / per:9.2f} {1e3 * self.seconds[label] / per:9.3f}  {label}")
        return out


class CollectorTimer:
    """The garbage collector's collections and their wall seconds while ``on`` (``gc.callbacks``)."""

    def __init__(self):
        self.on, self.seconds, self.collections, self._start = False, 0.0, 0, None
        gc.callbacks.append(self._callback)

    def _callback(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._start = time.perf_counter()
        elif self.on and self._start is not None:
            self.seconds += time.perf_counter() - self._start
            self.collections += 1

    def line(self, per: int, frozen: int) -> str:
        """The collector's ms per replica-window; ``frozen``: the objects the heap's freeze held (0: none)."""
        heap = f"{frozen} objects frozen, as in a run" if frozen else "heap not frozen: --thawed"
        return (f"garbage collector: {1e3 * self.seconds / per:.3f} ms per replica-window in {self.collections} "
                f"collections ({heap})")


KINDS = {wp.TIMING_KERNEL: "kernel", wp.TIMING_KERNEL_BUILTIN: "builtin kernel", wp.TIMING_MEMCPY: "copy",
         wp.TIMING_MEMSET: "fill", wp.TIMING_GRAPH: "graph"}
"""The activity kinds of ``wp.TimingResult.filter``."""


def device_lines(results: list, top: int, per: int, wall: float) -> list[str]:
    """The device's activities (``wp.timing_end``'s results) per replica-window: count and ms by kind,
    their sum against the wall ms, then the ``top`` names by device ms."""
    by_kind, by_name = collections.defaultdict(lambda: [0, 0.0]), collections.defaultdict(lambda: [0, 0.0])
    for result in results:
        for table, key in ((by_kind, KINDS.get(result.filter, str(result.filter))), (by_name, result.name)):
            table[key][0] += 1
            table[key][1] += result.elapsed
    busy = sum(ms for _, ms in by_kind.values())
    out = [f"device busy {busy / per:.3f} ms of {1e3 * wall / per:.3f} wall ms per replica-window",
           f"{'count':>9} {'dev ms':>9}  kind (per replica-window)"]
    out += [f"{n / per:9.2f} {ms / per:9.4f}  {kind}" for kind, (n, ms) in sorted(by_kind.items())]
    out.append(f"{'count':>9} {'dev ms':>9}  name (per replica-window, by device ms)")
    rows = sorted(by_name.items(), key=lambda item: item[1][1], reverse=True)[:top]
    out += [f"{n / per:9.2f} {ms / per:9.4f}  {name}" for name, (n, ms) in rows]
    return out


def batch_of(args: argparse.Namespace) -> Batch:
    """The batch to profile, its minimizer's preconditioner shift set to ``--shift`` where given, its
    replicas stepped together (``--together``, a GPU's default) or not (the CPU's default)."""
    together = True if args.together else None
    if args.checkpoint:
        batch = Batch.branch(args.checkpoint, args.replicas, seed=1, device=args.device, together=together)
    else:
        batch = Batch(Scene.from_toml(args.scene), replicas=args.replicas, device=args.device, seed=1,
                      together=together)
    if args.shift is not None:
        minimizer = dataclasses.replace(batch.scene.minimizer, preconditioner_shift=args.shift)
        batch.set_scene(dataclasses.replace(batch.scene, minimizer=minimizer))
    return batch


def lines(stats: pstats.Stats, key: str, top: int, per: int) -> list[str]:
    """The ``top`` functions by ``key`` (tottime or cumtime): calls and µs per replica-window."""
    rows = sorted(stats.stats.items(), key=lambda item: item[1][2 if key == "tottime" else 3], reverse=True)
    out = [f"{'calls':>9} {'own µs':>9} {'with callees µs':>16}  function (per replica-window, by {key})"]
    for (path, line, name), (_, calls, own, total, _) in rows[:top]:
        where = f"{Path(path).name}:{line}" if line else path
        out.append(f"{calls / per:9.1f} {1e6 * own / per:9.1f} {1e6 * total / per:16.1f}  {name} ({where})")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="a trajectory whose last checkpoint the replicas branch from")
    source.add_argument("--scene", help="a scene file whose replicas start at t = 0")
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--replicas", type=int, default=15)
    parser.add_argument("--windows", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--shift", type=float, help="the preconditioner's μ (pN/nm); default: the scene's")
    parser.add_argument("--together", action="store_true",
                        help="step the replicas together on the CPU too (one chemistry and one minimization for all)")
    parser.add_argument("--top", type=int, default=40)
    parser.add_argument("--stats", help="write the raw profile here (pstats format)")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--timers", action="store_true", help="time the functions of TIMED instead of cProfile")
    mode.add_argument("--device-time", action="store_true",
                      help="record the CUDA device's activities (kernels, graphs, copies, fills) instead of cProfile")
    parser.add_argument("--ungraphed", action="store_true",
                        help="with --device-time: launch the minimizer's trials from the host, kernel by kernel")
    parser.add_argument("--thawed", action="store_true",
                        help="profile the windows without freezing the heap for the garbage collector "
                             "(a run freezes it)")
    args = parser.parse_args()
    if args.ungraphed and not args.device_time:
        parser.error("--ungraphed lists the minimizer's kernels for --device-time; give both")
    if args.ungraphed:
        warpmedyan.batch.minimize = functools.partial(warpmedyan.batch.minimize, capture=False)
    timers = Timers() if args.timers else None  # wrapped before the batch binds any of them
    batch = batch_of(args)
    for _ in range(args.warmup):
        batch.step()
    wp.synchronize_device(args.device)
    profile = cProfile.Profile()
    start = time.perf_counter()
    if timers is not None:
        timers.on = True
    elif args.device_time:
        wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    else:
        profile.enable()
    collector = CollectorTimer()
    with contextlib.nullcontext() if args.thawed else frozen_heap():
        collector.on = True
        for _ in range(args.windows):
            batch.step()
        wp.synchronize_device(args.device)
        collector.on, frozen = False, gc.get_freeze_count()
    profile.disable()
    wall = time.perf_counter() - start
    activities = wp.timing_end() if args.device_time else None
    per = args.windows * args.replicas
    under = "with timers" if timers is not None else "with device timing" if args.device_time else "under the profiler"
    print(f"{wp.get_device(args.device).name}: {args.replicas} replicas, {args.windows} windows, "
          f"{1e3 * wall / per:.2f} ms per replica-window {under}; NRM loop: {nrm_loop(batch.sims[0])}")
    print(collector.line(per, frozen))
    if timers is not None:
        print("\n".join(timers.lines(per)))
        return
    if activities is not None:
        print("\n".join(device_lines(activities, args.top, per, wall)))
        return
    stats = pstats.Stats(profile)
    if args.stats:
        stats.dump_stats(args.stats)
    for key in ("tottime", "cumtime"):
        print("\n".join(lines(stats, key, args.top, per)), "\n")


if __name__ == "__main__":
    main()
