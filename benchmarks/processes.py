"""Replicas over processes: P processes on one device, each stepping a Batch of R ring replicas (or of a
scene's), timed together.

A batch waits for its slowest replica's minimization and prepares its replicas' chemistry one after
another on one CPU core; separate processes overlap both (on a GPU, their launches share the card).
This measures which split of P × R replicas gives the most replica-windows per second.

Each process builds its batch (benchmarks/chemistry.py's ring_scene, the diffusion split at
``--diffusion-step``; process p uses base seed 1000 p + 1) and relaxes it, or, with ``--checkpoint``,
branches its replicas from that trajectory's checkpoint (Batch.branch, the checkpoint's scene as it is, as
benchmarks/steady_state.py does), or, with ``--scene``, builds them from that scene file from t = 0 (e.g.
examples/actomyosin_1um.toml, MEDYAN's benchmark system, whose ≥ 100× target is a GPU's throughput over
replicas). ``--shift`` sets the preconditioner's μ (pN/nm) of every replica. Each
process runs ``--warmup`` untimed windows, waits at a barrier (a file) until every process is ready, and
times ``--windows`` windows. Reported per layout: each process's wall per window, and ms per
replica-window = the slowest process's wall per window / (P R), with the largest minimizer iteration
count of each window in each process.

What bounds several processes on one card: ``--waits`` counts, in each process over its timed windows, the
host's waits for the device (``wp.array.numpy`` reads and the stream and device synchronizations) and the
wall time spent in them, per replica-window; ``--device-time`` sums instead the device time of every CUDA
activity each process issued (``wp.timing_begin``, as benchmarks/host_profile.py), per replica-window. If a
process's device time grows with the processes beside it while its work stays the same, the card spends
the difference switching between their contexts. Either option adds its own cost to the timed windows.
Every process also reports its CPU time (user + system, all its threads) per replica-window, and its main
thread's alone: P processes whose CPU times add up to the host's cores are bound by the host, not the card.

Two levers on the host side: ``--pin`` gives each process its own share of the CPU cores
(``os.sched_setaffinity``: process p gets cores p k … p k + k − 1, k = cores // P), so its pool of event-loop
threads has k threads instead of one per core of the machine in every process; ``--blocking-sync`` makes
each process's CUDA context sleep in a synchronization (``CU_CTX_SCHED_BLOCKING_SYNC`` on the device's
primary context, which Warp uses) instead of spinning on a core, as CUDA's default does where the machine
has more cores than contexts. ``--device-loops K`` runs the exact NRM's event loops of the first K processes
on the device (one GPU thread per replica) instead of the host, so that the card takes some of the host's
work where the host's cores are what bounds them. ``--host-threads K`` caps each process's pool of
event-loop threads at K (``WARPMEDYAN_HOST_THREADS``) without pinning, so that P processes run P K threads
on the machine's cores instead of P × cores.

Without MPS the processes' CUDA contexts take turns on the card, so P processes whose kernels each fill a
small part of it (a batch of 5 ring replicas: about 17,000 cylinders, a thread each) run one after another.
``--mps`` starts NVIDIA's Multi-Process Service for each layout (warpmedyan/mps.py: a daemon of its own, as
``warpmedyan run --mps`` starts) and stops it afterwards, so that their kernels can run side by side; the
result records the MPS servers the daemon ran (one while the processes are connected) or why it could not
start.

    python benchmarks/processes.py [--device cuda:0] [--layouts 1x15 3x5 5x3 15x1] [--windows 8]
        [--warmup 6] [--diffusion-step 0.01] [--max-displacement 1.0] [--checkpoint ring.vtkhdf | --scene FILE]
        [--shift 10] [--waits | --device-time] [--pin] [--blocking-sync] [--device-loops K] [--host-threads K]
        [--mps] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # this checkout's warpmedyan, in the workers too
    sys.path.insert(0, str(ROOT))

from warpmedyan import mps  # noqa: E402
from warpmedyan.device import BLOCKING_SYNC_VARIABLE  # noqa: E402


WAITS = (("array.numpy", "array", "numpy"), ("synchronize_stream", None, "synchronize_stream"),
         ("synchronize_device", None, "synchronize_device"), ("synchronize", None, "synchronize"))
"""The host's waits for the device that ``--waits`` counts: (label, the attribute of ``warp`` holding it or None
for ``warp`` itself, the function's name)."""


def count_waits(wp) -> dict[str, list]:
    """Wrap every function of WAITS so that each call adds 1 and its wall seconds to its label's [calls,
    seconds] (kept for the rest of the process: the worker ends after its windows)."""
    counts = {}
    for label, owner_name, name in WAITS:
        owner = getattr(wp, owner_name) if owner_name else wp
        original, tally = getattr(owner, name), counts.setdefault(label, [0, 0.0])

        def waited(*args, _original=original, _tally=tally, **kwargs):
            start = time.perf_counter()
            try:
                return _original(*args, **kwargs)
            finally:
                _tally[0] += 1
                _tally[1] += time.perf_counter() - start
        setattr(owner, name, waited)
    return counts


def pin(process: int, processes: int) -> None:
    """Restrict this process to its share of the cores: p k … p k + k − 1 of the sorted cores, k = cores // P."""
    cores = sorted(os.sched_getaffinity(0))
    share = max(1, len(cores) // processes)
    os.sched_setaffinity(0, cores[(process * share) % len(cores):][:share])


def worker(task: dict) -> None:
    """One process: a batch of task["replicas"] ring replicas, timed after the barrier opens."""
    if task["pin"]:
        pin(task["process"], task["processes"])
    if task["host_threads"]:
        os.environ["WARPMEDYAN_HOST_THREADS"] = str(task["host_threads"])
    else:
        os.environ.pop("WARPMEDYAN_HOST_THREADS", None)  # every core, whatever the parent's environment
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import dataclasses

    import warp as wp
    from chemistry import nrm_loop, ring_scene

    from warpmedyan.batch import Batch
    from warpmedyan.scene import Scene
    from warpmedyan.simulation import frozen_heap

    seed = 1000 * task["process"] + 1
    nrm_host = False if task["process"] < task["device_loops"] else None
    if task["checkpoint"]:
        batch = Batch.branch(task["checkpoint"], task["replicas"], seed=seed, device=task["device"], nrm_host=nrm_host)
    else:
        scene = (Scene.from_toml(task["scene"]) if task["scene"]
                 else ring_scene("nrm", task["diffusion_step"], task["max_displacement"]))
        batch = Batch(scene, replicas=task["replicas"], device=task["device"], seed=seed, nrm_host=nrm_host)
        for sim in batch.sims:
            sim.minimize()
    if task["shift"] is not None:
        minimizer = dataclasses.replace(batch.scene.minimizer, preconditioner_shift=task["shift"])
        batch.set_scene(dataclasses.replace(batch.scene, minimizer=minimizer))
    for _ in range(task["warmup"]):
        batch.step()
    wp.synchronize_device(task["device"])
    Path(task["ready"]).touch()
    while not Path(task["go"]).exists():
        time.sleep(0.01)
    waits = count_waits(wp) if task["waits"] else None
    if task["device_time"]:
        wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    start, cpu_start, main_start = time.perf_counter(), os.times(), time.thread_time()
    slowest = []
    with frozen_heap():  # as a run's windows
        for _ in range(task["windows"]):
            slowest.append(max((r.iterations for r in batch.step() if r is not None), default=0))
        wp.synchronize_device(task["device"])
    wall, cpu_end, main_cpu = time.perf_counter() - start, os.times(), time.thread_time() - main_start
    per = task["windows"] * task["replicas"]
    cpu = (cpu_end.user - cpu_start.user) + (cpu_end.system - cpu_start.system)
    out = {"per_window_ms": 1e3 * wall / task["windows"], "slowest_iterations": slowest,
           "nrm_loop": nrm_loop(batch.sims[0]), "cpu_ms_per_replica_window": 1e3 * cpu / per,
           "main_cpu_ms_per_replica_window": 1e3 * main_cpu / per,
           "cores": len(os.sched_getaffinity(0))}
    if waits is not None:
        out["waits_per_replica_window"] = {label: [calls / per, 1e3 * seconds / per]
                                           for label, (calls, seconds) in waits.items()}
    if task["device_time"]:
        out["device_ms_per_replica_window"] = sum(r.elapsed for r in wp.timing_end()) / per
    Path(task["out"]).write_text(json.dumps(out))


def measure(layout: tuple[int, int], args: argparse.Namespace, workdir: Path) -> dict:
    """P processes × R replicas at once, under MPS with ``--mps``; their results and the throughput."""
    if not args.mps:
        return _measure(layout, args, workdir, None)
    try:
        with mps.daemon() as variables:  # MpsError comes from its start alone
            return _measure(layout, args, workdir, variables)
    except mps.MpsError as error:
        return {"processes": layout[0], "replicas": layout[1], "error": f"MPS: {error}"}


def _measure(layout: tuple[int, int], args: argparse.Namespace, workdir: Path, mps_variables: dict | None) -> dict:
    """P processes × R replicas at once, connected to the MPS daemon of ``mps_variables`` (warpmedyan/mps.py) or
    to none."""
    processes, replicas = layout
    tasks = []
    for p in range(processes):
        task = {"process": p, "processes": processes, "replicas": replicas, "device": args.device,
                "warmup": args.warmup, "windows": args.windows, "diffusion_step": args.diffusion_step,
                "max_displacement": args.max_displacement, "checkpoint": args.checkpoint, "scene": args.scene,
                "shift": args.shift, "waits": args.waits, "device_time": args.device_time,
                "pin": args.pin, "blocking_sync": args.blocking_sync, "device_loops": args.device_loops,
                "host_threads": args.host_threads,
                "ready": str(workdir / f"ready{p}"),
                "go": str(workdir / "go"), "out": str(workdir / f"out{p}.json")}
        Path(workdir / f"task{p}.json").write_text(json.dumps(task))
        tasks.append(task)
    env = dict(os.environ, **(mps_variables or {}))
    env.pop(BLOCKING_SYNC_VARIABLE, None)  # --blocking-sync alone decides, with or without MPS
    if args.blocking_sync:
        env[BLOCKING_SYNC_VARIABLE] = "1"  # each worker sets it before Warp first uses CUDA (device._init_warp)
    procs = [subprocess.Popen([sys.executable, __file__, "--worker", str(workdir / f"task{p}.json")], env=env)
             for p in range(processes)]
    while not all(Path(t["ready"]).exists() for t in tasks):
        if any(p.poll() not in (None, 0) for p in procs):
            break
        time.sleep(0.05)
    try:
        servers = mps.servers(mps_variables) if mps_variables is not None else None
    except (OSError, subprocess.SubprocessError) as error:
        servers = f"could not list them: {error}"
    Path(tasks[0]["go"]).touch()
    for p in procs:
        p.wait()
    results = [json.loads(Path(t["out"]).read_text()) for t in tasks if Path(t["out"]).exists()]
    if len(results) < processes:
        return {"processes": processes, "replicas": replicas, "error": "a process failed"}
    slowest = max(r["per_window_ms"] for r in results)
    return {"processes": processes, "replicas": replicas, **({"mps_servers": servers} if mps_variables else {}),
            "per_window_ms": [round(r["per_window_ms"], 2) for r in results],
            "ms_per_replica_window": slowest / (processes * replicas),
            "nrm_loop": sorted({r["nrm_loop"] for r in results}),
            "slowest_iterations": [r["slowest_iterations"] for r in results],
            **{key: [round(r[key], 3) for r in results]
               for key in ("cpu_ms_per_replica_window", "main_cpu_ms_per_replica_window")},
            "cores": [r["cores"] for r in results],
            **{key: [r[key] for r in results] for key in ("waits_per_replica_window", "device_ms_per_replica_window")
               if key in results[0]}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--layouts", nargs="+", default=["1x15", "3x5", "5x3", "15x1"],
                        help="PxR: P processes of R replicas each")
    parser.add_argument("--windows", type=int, default=8)
    parser.add_argument("--warmup", type=int, default=6)
    parser.add_argument("--diffusion-step", type=float, default=0.01)
    parser.add_argument("--max-displacement", type=float, default=1.0)
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--checkpoint", help="branch every process's replicas from this trajectory's checkpoint")
    source.add_argument("--scene", help="a scene file whose replicas start at t = 0 instead of the ring scene "
                                        "(--diffusion-step and --max-displacement then do nothing)")
    parser.add_argument("--shift", type=float, help="the preconditioner's shift μ (pN/nm), else the scene's")
    probe = parser.add_mutually_exclusive_group()
    probe.add_argument("--waits", action="store_true",
                       help="count each process's waits for the device (calls and ms per replica-window)")
    probe.add_argument("--device-time", action="store_true",
                       help="sum each process's device time of CUDA activities (ms per replica-window)")
    parser.add_argument("--pin", action="store_true", help="give each process its own share of the CPU cores")
    parser.add_argument("--host-threads", type=int, default=0,
                        help="threads of each process's pool of host launches (WARPMEDYAN_HOST_THREADS; 0: every core)")
    parser.add_argument("--blocking-sync", action="store_true",
                        help="CUDA synchronizations sleep instead of spinning (CU_CTX_SCHED_BLOCKING_SYNC)")
    parser.add_argument("--device-loops", type=int, default=0, metavar="K",
                        help="the first K processes run their exact NRM event loops on the device")
    parser.add_argument("--mps", action="store_true",
                        help="run each layout's processes under an MPS daemon started for it (nvidia-cuda-mps-control)")
    parser.add_argument("--json")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.host_threads < 0:
        parser.error("--host-threads must be >= 0 (0: every core)")
    if args.worker:
        worker(json.loads(Path(args.worker).read_text()))
        return
    out = []
    for text in args.layouts:
        layout = tuple(int(v) for v in text.lower().split("x"))
        with tempfile.TemporaryDirectory() as workdir:
            result = measure(layout, args, Path(workdir))
        print(json.dumps(result), flush=True)
        out.append(result)
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "layouts": out}, indent=1))


if __name__ == "__main__":
    main()
