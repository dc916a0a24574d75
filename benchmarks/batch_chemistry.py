"""How much of a batch's chemistry the CUDA streams overlap: one chemistry window of every replica,
the engines' advances on one stream per replica, against one after another (ring scene at
steady-state composition).

    python benchmarks/batch_chemistry.py --device cuda --replicas 8 --windows 2

Prints one line per window and mode (ms per replica, a device sync before and after); not a pass/fail
test. Each timed chemistry window is followed by the batch's mechanics, untimed.
"""

import argparse
import sys
import time
import warnings
from pathlib import Path

import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from chemistry import ring_scene  # noqa: E402

from warpmedyan import Simulation  # noqa: E402
from warpmedyan.batch import Batch  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--replicas", type=int, default=8)
    parser.add_argument("--windows", type=int, default=2, help="timed windows per mode")
    parser.add_argument("--warmup", type=int, default=2, help="untimed full windows first")
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    start = time.perf_counter()
    scene = ring_scene("nrm")
    batch = Batch(sims=[Simulation(scene, device=args.device, seed=1 + r) for r in range(args.replicas)])
    device = wp.get_device(batch.device)
    print(f"{args.replicas} ring replicas on {device.name}, built in {time.perf_counter() - start:.1f} s", flush=True)
    for _ in range(args.warmup):
        batch.step()
    for _ in range(args.windows):
        for overlap in (True, False):
            wp.synchronize_device(device)
            start = time.perf_counter()
            batch.chemistry(overlap)
            wp.synchronize_device(device)
            ms = 1e3 * (time.perf_counter() - start) / batch.replicas
            print(f"{'streams' if overlap else 'one after another'}: {ms:.1f} ms per replica", flush=True)
            batch.mechanics()


if __name__ == "__main__":
    main()
