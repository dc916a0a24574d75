"""Where a batch's host time goes: cProfile over a Batch's windows, per replica-window.

On a GPU a batch's window is bound by the host (docs/batch.md): the Python that issues each replica's
launches, sorts, scans and reads. cProfile measures that host time function by function. Each line of
the output is a function with its calls and its own time (``tottime``: the time in the function, not
in the functions it calls) and its time with its callees (``cumtime``), both per replica-window; the
``--top`` lines with the most own time, then those with the most time with callees.

The batch is ``Batch.branch`` of a trajectory's last checkpoint (``--checkpoint``, e.g. the kept ring
checkpoint at 340 s) or a scene from t = 0 (``--scene``), ``--replicas`` replicas with base seed 1;
``--warmup`` windows untimed (compiles, graphs), then ``--windows`` windows under the profiler. The
profiler adds its own cost to every Python call (about 1 µs), so the lines are for comparing functions,
and benchmarks/ring_phases.py or steady_state.py for throughput.

    python benchmarks/host_profile.py (--checkpoint FILE | --scene FILE) [--device cuda:0] [--replicas 15]
        [--windows 20] [--warmup 5] [--shift 10] [--top 40] [--stats out.prof]
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import pstats
import sys
import time
from pathlib import Path

import warp as wp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from chemistry import nrm_loop  # noqa: E402

from warpmedyan.batch import Batch  # noqa: E402
from warpmedyan.scene import Scene  # noqa: E402


def batch_of(args: argparse.Namespace) -> Batch:
    """The batch to profile, its minimizer's preconditioner shift set to ``--shift`` where given."""
    if args.checkpoint:
        batch = Batch.branch(args.checkpoint, args.replicas, seed=1, device=args.device)
    else:
        batch = Batch(Scene.from_toml(args.scene), replicas=args.replicas, device=args.device, seed=1)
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
    parser.add_argument("--top", type=int, default=40)
    parser.add_argument("--stats", help="write the raw profile here (pstats format)")
    args = parser.parse_args()
    batch = batch_of(args)
    for _ in range(args.warmup):
        batch.step()
    wp.synchronize_device(args.device)
    profile = cProfile.Profile()
    start = time.perf_counter()
    profile.enable()
    for _ in range(args.windows):
        batch.step()
    wp.synchronize_device(args.device)
    profile.disable()
    wall = time.perf_counter() - start
    per = args.windows * args.replicas
    print(f"{wp.get_device(args.device).name}: {args.replicas} replicas, {args.windows} windows, "
          f"{1e3 * wall / per:.2f} ms per replica-window under the profiler; NRM loop: {nrm_loop(batch.sims[0])}")
    stats = pstats.Stats(profile)
    if args.stats:
        stats.dump_stats(args.stats)
    for key in ("tottime", "cumtime"):
        print("\n".join(lines(stats, key, args.top, per)), "\n")


if __name__ == "__main__":
    main()
