"""``warpmedyan run --processes P``: one run's replicas as P batches, each in a process of its own on
the same device.

A batch prepares its replicas' chemistry one after another on one CPU core, with Python's lock held,
so on a GPU most of a window of many replicas is that host work (docs/performance.md). Separate
processes do it side by side: 15 ring replicas as 3 processes of 5 took 6.8 ms per replica and window
on an H200, against 9.6 as one batch of 15. On the CPU device, each process steps its own batch on a
core of its own.

The parent checks the request (``cli._plan``, which draws the base seed if none was given) and starts the
processes (``spawn``, as CUDA requires). Replicas first … first + count − 1 go to one process, which
builds its batch (seeds and recorded indices as in one batch of all: :class:`~warpmedyan.batch.Batch`
``first``), says it is ready and waits. Only when every process is ready does the parent let them
create their trajectories and run, so a request that one of them refuses (a scene whose random
filaments do not fit, say) creates no output anywhere. A process reports its progress, then its end:
done, stopped by a signal (its trajectories keep every finished snapshot, as a run alone does) or
failed. SIGINT and SIGTERM given to the parent are passed on to the processes, and the parent waits
for their checkpoints. Exit status: 0, 128 + the signal number, 1 where a process failed, or 2 for a
refused request.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import sys
import time
from multiprocessing.connection import wait

__all__ = ["run_in_processes", "groups"]

PROGRESS_EVERY = 0.5
"""Wall seconds between two progress messages of a process."""


def groups(replicas: int, processes: int) -> list[tuple[int, int]]:
    """(first replica, replicas) of each process: contiguous, sizes differing by at most one."""
    size, extra = divmod(replicas, processes)
    out, first = [], 0
    for p in range(processes):
        count = size + (p < extra)
        out.append((first, count))
        first += count
    return out


def run_in_processes(args, plan) -> int:
    """Run ``plan`` (cli.RunPlan, checked) as ``args.processes`` batches in processes of their own."""
    from . import cli

    context = multiprocessing.get_context("spawn")
    procs, pipes = [], []
    for first, count in groups(len(plan.outs), args.processes):
        mine, theirs = context.Pipe()
        proc = context.Process(target=_process_main, args=(args, plan, first, count, theirs),
                               name=f"warpmedyan-run-{first}")
        proc.start()
        theirs.close()
        procs.append(proc)
        pipes.append(mine)
    stop: dict[str, int | None] = {"signum": None}

    def forward(signum, _frame):
        stop["signum"] = signum
        for proc in procs:
            with contextlib.suppress(ProcessLookupError, ValueError):  # ended meanwhile
                os.kill(proc.pid, signum)

    previous = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        ready = _gather(pipes, procs)
        refused = [(k, message) for k, message in enumerate(ready) if message[0] != "ready"]
        if refused or stop["signum"] is not None:
            for pipe in pipes:
                _send(pipe, "stop")
            for proc in procs:
                proc.join()
            if stop["signum"] is not None:  # a process the signal ended before it was ready is no refusal
                print(f"warpmedyan run: stopped by signal {signal.Signals(stop['signum']).name} before any "
                      "output was created", file=sys.stderr)
                return 128 + stop["signum"]
            status, text = _first_refusal(refused, procs)
            if status == cli.EXIT_BAD_INPUT:
                raise cli.UsageError(text)
            print(f"warpmedyan run: {text}", file=sys.stderr)
            return status
        facts = [message[1] for message in ready]
        seeds = [seed for fact in facts for seed in fact["seeds"]]
        print(cli._describe_run(cli._what(plan.outs, args.processes), facts[0], seeds, facts[0]["base_seed"],
                                facts[0]["branched_at"], args, plan.until), file=sys.stderr)
        start, began_at = time.perf_counter(), facts[0]["time"]
        for pipe in pipes:
            _send(pipe, "go" if stop["signum"] is None else "stop")
        ends = _follow(pipes, procs, cli.Progress(plan.until, sys.stderr.isatty()))
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        for proc in procs:
            proc.join()
    return _report(ends, plan, time.perf_counter() - start, began_at, stop["signum"])


def _send(pipe, message) -> None:
    try:
        pipe.send(message)
    except (BrokenPipeError, EOFError, OSError):
        pass  # the process has ended; its own message (or its exit code) says why


def _gather(pipes: list, procs: list) -> list[tuple]:
    """The next message of every process, as they come ("gone", exit code) for one that ended without one."""
    out: list[tuple | None] = [None] * len(pipes)
    waiting = dict(enumerate(pipes))
    while waiting:
        for k in [k for k, pipe in waiting.items() if pipe in wait(list(waiting.values()), timeout=1.0)]:
            try:
                out[k] = waiting.pop(k).recv()
            except EOFError:
                procs[k].join()
                out[k] = ("gone", procs[k].exitcode)
    return out


def _first_refusal(refused: list[tuple[int, tuple]], procs: list) -> tuple[int, str]:
    """(exit status, message) of the first process that could not start."""
    k, message = refused[0]
    if message[0] == "refused":
        return message[1], message[2]
    return 1, f"process {k} ended before it was ready (exit code {procs[k].exitcode})"


def _follow(pipes: list, procs: list, progress) -> list[tuple]:
    """Each process's last message (done, interrupted, failed or gone), showing the slowest one's progress."""
    ends: list[tuple | None] = [None] * len(pipes)
    times = [0.0] * len(pipes)
    events = [0] * len(pipes)
    live = dict(enumerate(pipes))
    while live:
        for k in [k for k, pipe in live.items() if pipe in wait(list(live.values()), timeout=1.0)]:
            try:
                message = live[k].recv()
            except EOFError:
                procs[k].join()
                message = ("gone", procs[k].exitcode)
            if message[0] == "progress":
                times[k], events[k] = message[1], message[2]
                progress.show(min(times), sum(events))
                continue
            ends[k] = message
            del live[k]
    return ends


def _report(ends: list[tuple], plan, wall: float, began_at: float, signum: int | None) -> int:
    """Print how the processes ended; the exit status."""
    if sys.stderr.isatty():
        print(file=sys.stderr)
    failed = [(k, end) for k, end in enumerate(ends) if end[0] in ("failed", "gone")]
    stopped = [end for end in ends if end[0] == "interrupted"]
    for k, end in failed:
        why = end[1] if end[0] == "failed" else f"ended without a word (exit code {end[1]})"
        print(f"warpmedyan run: process {k} failed: {why}; its trajectories keep every finished snapshot",
              file=sys.stderr)
    if stopped:
        print(f"warpmedyan run: stopped by signal {signal.Signals(stopped[0][1]).name}; the trajectories keep "
              "every finished snapshot (resume them with --resume and the same --processes)", file=sys.stderr)
        return 128 + stopped[0][1]
    if failed:
        return 1
    if any(end[0] == "stopped" for end in ends):
        print(f"warpmedyan run: stopped by signal {signal.Signals(signum).name} before any output was created",
              file=sys.stderr)
        return 128 + signum
    done = [end[1] for end in ends]
    end_time = done[0]["time"]
    peak = sum(d["peak_bytes"] for d in done) if all(d["peak_bytes"] is not None for d in done) else None
    memory = "" if peak is None else (f", peak GPU memory {peak / 1e6:.0f} MB over the processes "
                                      f"({peak / len(plan.outs) / 1e6:.0f} MB a replica)")
    print(f"warpmedyan run: done, t = {end_time:g} s, {done[0]['snapshots']} snapshots, {wall:.1f} s wall "
          f"({wall / max(end_time - began_at, 1e-12):.3g} s per simulated s for all replicas){memory}, "
          f"{sum(d['unconverged'] for d in done)} unconverged minimizations", file=sys.stderr)
    return 0


def _process_main(args, plan, first: int, count: int, pipe) -> None:
    """One process: build replicas first … first + count − 1 of ``plan`` (the parent's checks are not
    repeated: another process may already hold its own files open), report ready, and on "go" write and
    run them."""
    from . import cli
    from .device import DeviceError
    from .scene import SceneError
    from .simulation import Interrupted

    try:
        sims, batch, writers = cli._build(args, plan, first, count)
    except (SceneError, DeviceError, cli.UsageError) as err:
        pipe.send(("refused", cli.EXIT_BAD_INPUT, str(err)))
        return
    except KeyboardInterrupt:
        return
    except Exception as err:  # reported by the parent, which exits with status 1
        pipe.send(("refused", 1, f"{type(err).__name__}: {err}"))
        return
    lead = sims[0]
    facts = cli._sim_facts(lead) | {
        "seeds": [s.seed for s in sims], "base_seed": batch.seed if batch is not None else None,
        "branched_at": batch.branched[1] if batch is not None and batch.branched is not None else None}
    pipe.send(("ready", facts))
    try:
        if pipe.recv() != "go":
            pipe.send(("stopped",))
            return
    except (EOFError, KeyboardInterrupt):
        return
    last = [0.0]

    def progress(sim) -> None:
        now = time.perf_counter()
        if now - last[0] >= PROGRESS_EVERY:
            last[0] = now
            pipe.send(("progress", sim.time, int(sim.engine.events().sum())))

    try:
        if writers is None:
            writers = cli._create_writers(sims, batch, plan.outs[first:first + count])
        if len(sims) == 1:
            result = lead.run(until=plan.until, writer=writers[0], progress=progress)
        else:
            result = batch.run(until=plan.until, writers=writers, progress=progress)
    except Interrupted as err:
        pipe.send(("interrupted", err.signum))
        return
    except Exception as err:  # a failed minimization, a CUDA error, a full disk: reported by the parent
        pipe.send(("failed", f"{type(err).__name__}: {err}"))
        return
    pipe.send(("done", {"time": lead.time, "snapshots": result.snapshots,
                        "unconverged": result.unconverged_minimizations, "peak_bytes": _peak_bytes(lead.device)}))


def _peak_bytes(device: str) -> int | None:
    """This process's peak use of the device's memory pool (None on the CPU or without pools)."""
    import warp as wp

    try:
        return int(wp.get_mempool_used_mem_high(device))
    except (ValueError, RuntimeError):
        return None
