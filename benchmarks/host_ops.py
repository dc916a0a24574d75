"""Host operations per window: the Warp launches, device copies, host reads and writes that a window of
ring-scene replicas issues, counted by the warpmedyan function that issued them.

On a GPU a small launch or copy costs the host about the same time whatever its size, and a read also
waits for the device, so these counts are what a replica's window costs the host there. They do not
depend on the machine's load: this benchmark counts, it does not time.

A batch of ``--replicas`` ring replicas (benchmarks/chemistry.py's ring_scene, with the diffusion split
at ``--diffusion-step``), minimizing together as on a GPU also on the CPU, runs ``--warmup`` windows, then
``--windows`` counted windows. Counted:

- *launch*: ``wp.launch``; *replay*: a recorded launch replayed (``wp.Launch.launch``, warpmedyan/launches.py:
  a few µs of host time against tens for a launch; recording one counts as a launch, and its first run
  as a replay); *copy*: ``wp.copy`` (also those inside ``assign``);
- *read*: ``wp.array.numpy`` (a device-to-host copy, which waits for the device);
- *write*: ``wp.array.assign`` from the host;
- *scan* and *sort*: ``wp.utils.array_scan`` and ``radix_sort_pairs`` (each several launches inside).

Every count is divided by windows × replicas. The caller is the innermost frame in warpmedyan/, or its
caller for the helpers (state.py, copies.py, launches.py).

    python benchmarks/host_ops.py [--device cpu] [--replicas 3] [--windows 5] [--warmup 3]
        [--diffusion-step 0.01] [--out docs/performance.md] [--no-table]
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
import traceback
from pathlib import Path

import warp as wp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from chemistry import ring_scene, write_block  # noqa: E402

from warpmedyan.batch import Batch  # noqa: E402
from warpmedyan.device import resolve_device  # noqa: E402

HELPERS = ("state.py", "copies.py", "launches.py")
KINDS = ("launch", "replay", "copy", "read", "write", "scan", "sort")


class Counter:
    """Wraps the Warp entry points; counts (kind, caller) while ``on``."""

    def __init__(self):
        self.on = False
        self.counts: collections.Counter = collections.Counter()
        for owner, name, kind in ((wp, "launch", "launch"), (wp.Launch, "launch", "replay"), (wp, "copy", "copy"),
                                  (wp.utils, "array_scan", "scan"),
                                  (wp.utils, "radix_sort_pairs", "sort"), (wp.array, "numpy", "read"),
                                  (wp.array, "assign", "write")):
            setattr(owner, name, self._wrap(getattr(owner, name), kind))

    def _wrap(self, original, kind):
        def counted(*args, **kwargs):
            if self.on:
                self.counts[(kind, caller())] += 1
            return original(*args, **kwargs)
        return counted


def caller() -> str:
    """module:function of the innermost warpmedyan frame (with its caller for the helpers)."""
    names = []
    for frame in reversed(traceback.extract_stack(limit=16)[:-2]):
        if "/warpmedyan/" in frame.filename:
            module = Path(frame.filename).name
            names.append(f"{module}:{frame.name}")
            if len(names) == 2 or module not in HELPERS:
                break
    return " < ".join(names) or "(outside warpmedyan)"


def measure(device: str, replicas: int, windows: int, warmup: int, diffusion_step: float) -> dict:
    counter = Counter()
    batch = Batch(ring_scene("nrm", diffusion_step), replicas=replicas, device=device, seed=1, together=True)
    for sim in batch.sims:
        sim.minimize()
    for _ in range(warmup):
        batch.step()
    counter.on = True
    for _ in range(windows):
        batch.step()
    counter.on = False
    per = windows * replicas
    rows = sorted(((kind, where, n / per) for (kind, where), n in counter.counts.items()), key=lambda r: -r[2])
    totals = {kind: sum(n for k, _, n in rows if k == kind) for kind in KINDS}
    return {"rows": rows, "totals": totals}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--replicas", type=int, default=3)
    parser.add_argument("--windows", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--diffusion-step", type=float, default=0.01)
    parser.add_argument("--out", default=str(ROOT / "docs" / "performance.md"))
    parser.add_argument("--no-table", action="store_true")
    args = parser.parse_args()
    device = resolve_device(args.device)
    result = measure(device, args.replicas, args.windows, args.warmup, args.diffusion_step)
    for kind, where, n in result["rows"]:
        print(f"{kind:7s} {where:60s} {n:7.2f}")
    print({k: round(v, 2) for k, v in result["totals"].items()})
    if args.no_table:
        return
    lines = [f"### Host operations per ring replica-window ({device})",
             f"Counted {time.strftime('%Y-%m-%d')} with `benchmarks/host_ops.py`: a batch of {args.replicas} ring "
             f"replicas, diffusion split every {args.diffusion_step} s, {args.windows} windows after "
             f"{args.warmup}; per replica and window. Totals: " +
             ", ".join(f"{k} {v:.1f}" for k, v in result["totals"].items()) + ".", "",
             "| operation | issued by | per replica-window |", "|---|---|---:|"]
    lines += [f"| {kind} | `{where}` | {n:.2f} |" for kind, where, n in result["rows"] if n >= 0.5]
    write_block(Path(args.out), f"host_ops:{device}", lines)


if __name__ == "__main__":
    main()
