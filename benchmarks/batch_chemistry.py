"""A batch's chemistry window, by where the NRM's event loop runs and how the replicas are launched:
on the host CPU (warpmedyan/host_launch.py), or on the device with the engines' advances on one CUDA
stream per replica or one after another (ring scene at steady-state composition). Two batches with
the same seeds, one per loop, stepped alternately.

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
    parser.add_argument("--loops", nargs="+", choices=("host", "device"), default=["host", "device"],
                        help="where the NRM event loop runs, one batch each")
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    scene = ring_scene("nrm")
    batches = {}
    for loop in args.loops:
        start = time.perf_counter()
        batches[loop] = Batch(sims=[Simulation(scene, device=args.device, seed=1 + r, nrm_host=loop == "host")
                                    for r in range(args.replicas)])
        device = wp.get_device(batches[loop].device)
        print(f"{args.replicas} ring replicas on {device.name}, NRM on the {loop}, built in "
              f"{time.perf_counter() - start:.1f} s", flush=True)
        for _ in range(args.warmup):
            batches[loop].step()
    for _ in range(args.windows):
        for loop, batch in batches.items():
            for overlap in (True, False) if loop == "device" else (True,):
                wp.synchronize_device(device)
                start = time.perf_counter()
                batch.chemistry(overlap)
                wp.synchronize_device(device)
                ms = 1e3 * (time.perf_counter() - start) / batch.replicas
                how = "streams" if overlap else "one after another"
                print(f"NRM on the {loop}, {how}: {ms:.1f} ms per replica", flush=True)
                batch.mechanics()


if __name__ == "__main__":
    main()
