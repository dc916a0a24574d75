"""``warpmedyan run --processes P``: one run's replicas as P batches, each in a process of its own on
the same device.

A batch prepares its replicas' chemistry one after another on one CPU core, with Python's lock held,
so on a GPU most of a window of many replicas is that host work (docs/performance.md). Separate
processes do it side by side: 15 ring replicas as 3 processes of 5 took 6.8 ms per replica and window
on an H200, against 9.6 as one batch of 15. On the CPU device, each process steps its own batch on a
core of its own. With ``--mps`` the processes are the clients of an MPS daemon started for the run
(warpmedyan/mps.py), so that their kernels share the GPU at once instead of by turns, and each waits for the
GPU asleep (the daemon's ``WARPMEDYAN_BLOCKING_SYNC=1``: ``device.set_blocking_sync``), as measured
(docs/performance.md, table ``mps-s28:cuda:0``).

The parent checks the request (``cli._plan``, which draws the base seed if none was given) and starts the
processes (``spawn``, as CUDA requires). Replicas first … first + count − 1 go to one process
(:func:`groups`), whose batch has the seeds and recorded indices of one batch of all
(:class:`~warpmedyan.batch.Batch` ``first``). The processes go step by step, each step only once every
process has finished the one before:

1. build the batch, reading files only (a resume's trajectories are re-opened later);
2. create the trajectories (or re-open a resume's);
3. run.

A refusal or a signal before step 3 stops them all: whatever step 2 created is deleted, so a refused
request (a device a process cannot open, an output it cannot create) exits 2 and leaves no output, and a
resume's files keep their snapshots (re-opening one may drop rows past its checkpoint, as any resume
does). During the run a process reports its progress, then its end: done, stopped by a signal (its
trajectories keep every finished snapshot, as a run alone does) or failed. SIGINT and SIGTERM given to
the parent are passed on to the processes, and the parent waits for their checkpoints. Exit status: 0,
128 + the signal number, 1 where a process failed, or 2 for a refused request.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import sys
import time
from multiprocessing.connection import wait

from . import mps as mps_service

__all__ = ["run_in_processes", "groups", "auto_processes"]

PROGRESS_EVERY = 0.5
"""Wall seconds between two progress messages of a process."""

REPLICAS_PER_GPU_PROCESS = 5
"""Replicas per process that ``--processes auto`` aims at on a GPU: 15 ring replicas took 5.65–5.91 ms per
replica-window as 3 processes of 5 or 5 of 3 on an H100, against 8.78–8.90 as one batch and 9.67 as 15
processes of 1, between which the card switches (docs/performance.md, table ``processes-s16:cuda:0``)."""


def auto_processes(replicas: int, device: str, cores: int, mps: bool = False) -> int:
    """The processes of ``--processes auto`` for ``replicas`` on ``device`` with ``cores`` CPU cores: on a
    GPU ⌈replicas / REPLICAS_PER_GPU_PROCESS⌉, at most one per two cores (each also runs event loops on a
    pool of threads), or under MPS (``mps``, warpmedyan/mps.py) one per replica, at most cores − 1 and MPS's
    MAX_CLIENTS (15 ring replicas as 15 processes of 1 under MPS took 1.42–1.49 ms per replica-window on a
    16-core H200 machine, 3 processes of 5 2.65: docs/performance.md, table ``mps-s28:cuda:0``); on the CPU
    one per core (a batch there steps its replicas one after another); at most one per replica."""
    if device.startswith("cuda") and mps:
        wanted = max(1, min(cores - 1, mps_service.MAX_CLIENTS))
    elif device.startswith("cuda"):
        wanted = min(-(-replicas // REPLICAS_PER_GPU_PROCESS), max(1, cores // 2))
    else:
        wanted = cores
    return max(1, min(wanted, replicas))


def groups(replicas: int, processes: int) -> list[tuple[int, int]]:
    """(first replica, replicas) of each process: contiguous, sizes differing by at most one."""
    size, extra = divmod(replicas, processes)
    out, first = [], 0
    for p in range(processes):
        count = size + (p < extra)
        out.append((first, count))
        first += count
    return out


@contextlib.contextmanager
def _environment(variables: dict[str, str]):
    """``os.environ`` with ``variables`` set for the duration of the block, then as it was."""
    before = {name: os.environ.get(name) for name in variables}
    os.environ.update(variables)
    try:
        yield
    finally:
        for name, value in before.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def run_in_processes(args, plan) -> int:
    """Run ``plan`` (cli.RunPlan, checked) as ``args.processes`` batches in processes of their own, with
    ``args.mps`` connected to an MPS daemon of their own (cli.UsageError, before any process starts,
    where it cannot start)."""
    from . import cli
    from .simulation import Interrupted

    if not getattr(args, "mps", False):
        return _run_processes(args, plan, {})
    try:
        with mps_service.daemon() as variables:  # MpsError comes from its start alone
            return _run_processes(args, plan, variables)
    except mps_service.MpsError as err:
        raise cli.UsageError(mps_service.start_refusal(err, "processes")) from None
    except Interrupted as err:  # a SIGTERM outside the processes' own handling (starting or stopping the daemon)
        print(f"warpmedyan run: stopped by signal {signal.Signals(err.signum).name}", file=sys.stderr)
        return 128 + err.signum


def _run_processes(args, plan, variables: dict[str, str]) -> int:
    """:func:`run_in_processes`, the processes started with the environment ``variables`` added."""
    from . import cli

    context = multiprocessing.get_context("spawn")
    procs, pipes = [], []
    stop: dict[str, int | None] = {"signum": None}

    def forward(signum, _frame):
        stop["signum"] = signum
        for proc in procs:
            with contextlib.suppress(ProcessLookupError, ValueError):  # ended meanwhile
                os.kill(proc.pid, signum)

    previous = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with _environment(variables):  # a spawned process starts with the parent's environment
            for first, count in groups(len(plan.outs), args.processes):
                mine, theirs = context.Pipe()
                proc = context.Process(target=_process_main, args=(args, plan, first, count, theirs),
                                       name=f"warpmedyan-run-{first}")
                proc.start()
                theirs.close()
                procs.append(proc)
                pipes.append(mine)
        ready = _collect(pipes, procs)
        if _any_not(ready, "ready") or stop["signum"] is not None:
            return _abort(pipes, procs, ready, stop["signum"], "")
        facts = [message[1] for message in ready]
        seeds = [seed for fact in facts for seed in fact["seeds"]]
        connected = bool(variables) and mps_service.connected(variables)  # each process has built its batch on the GPU
        if variables and not connected:
            print(f"warpmedyan run: warning: {mps_service.unconnected('process')}", file=sys.stderr)
        what = cli._what(plan.outs, args.processes) + (" under MPS" if connected else "")
        print(cli._describe_run(what, facts[0], seeds, facts[0]["base_seed"],
                                facts[0]["branched_at"], args, plan.until), file=sys.stderr)
        for pipe in pipes:
            _send(pipe, "files")
        created = _collect(pipes, procs)
        if _any_not(created, "created") or stop["signum"] is not None:
            kept = ("; the trajectories keep their snapshots" if plan.kind == "resume" else
                    "; the trajectories it had created were deleted")
            return _abort(pipes, procs, created, stop["signum"], kept)
        start, began_at = time.perf_counter(), facts[0]["time"]
        for pipe in pipes:
            _send(pipe, "run")
        ends = _collect(pipes, procs, cli.Progress(plan.until, sys.stderr.isatty()), began_at)
        return _report(ends, plan, time.perf_counter() - start, began_at, stop["signum"])
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        for pipe in pipes:  # a process still waiting for a word then sees the end of its pipe
            pipe.close()
        for proc in procs:
            proc.join()


def _send(pipe, message) -> None:
    try:
        pipe.send(message)
    except (BrokenPipeError, EOFError, OSError):
        pass  # the process has ended; its own message (or its exit code) says why


def _any_not(messages: list[tuple], kind: str) -> bool:
    return any(message[0] != kind for message in messages)


def _collect(pipes: list, procs: list, progress=None, began_at: float = 0.0) -> list[tuple]:
    """The next message of every process but its progress reports, as they come ("gone", exit code for
    one that ended without one). Progress reports (during the run) show the slowest process's simulated
    time, from ``began_at`` (s), on ``progress`` (cli.Progress)."""
    out: list[tuple | None] = [None] * len(pipes)
    times, events = [began_at] * len(pipes), [0] * len(pipes)
    waiting = dict(enumerate(pipes))
    while waiting:
        for k in [k for k, pipe in waiting.items() if pipe in wait(list(waiting.values()), timeout=1.0)]:
            try:
                message = waiting[k].recv()
            except EOFError:
                procs[k].join()
                message = ("gone", procs[k].exitcode)
            if message[0] == "progress":
                times[k], events[k] = message[1], message[2]
                progress.show(min(times), sum(events))
                continue
            out[k] = message
            del waiting[k]
    return out


def _abort(pipes: list, procs: list, messages: list[tuple], signum: int | None, kept: str) -> int:
    """Before any run began: tell every process to stop (deleting what it created), say why; the exit status.
    A signal wins over a refusal, and a refusal of the request (status 2) over any other failure."""
    from . import cli

    for pipe in pipes:
        _send(pipe, "abort")
    for proc in procs:
        proc.join()
    stopped = [message[1] for message in messages if message[0] == "stopped"]
    if signum is not None or stopped:
        signum = signum if signum is not None else stopped[0]
        print(f"warpmedyan run: stopped by signal {signal.Signals(signum).name} before the run began{kept}",
              file=sys.stderr)
        return 128 + signum
    refused = [message for message in messages if message[0] == "refused"]
    if refused and refused[0][1] == cli.EXIT_BAD_INPUT:
        print(f"warpmedyan: error: {refused[0][2]}", file=sys.stderr)
        return cli.EXIT_BAD_INPUT
    k, message = next((k, m) for k, m in enumerate(messages) if m[0] not in ("ready", "created"))
    why = message[2] if message[0] == "refused" else f"it ended without a word (exit code {message[1]})"
    print(f"warpmedyan run: process {k} could not start: {why}", file=sys.stderr)
    return 1


def _report(ends: list[tuple], plan, wall: float, began_at: float, signum: int | None) -> int:
    """Print how the runs ended; the exit status. A process that ended without a word after a signal was
    passed on counts as stopped by it."""
    if sys.stderr.isatty():
        print(file=sys.stderr)
    stopped = [end[1] for end in ends if end[0] == "interrupted"]
    if signum is not None:
        stopped += [signum for end in ends if end[0] == "gone"]
    failed = [(k, end) for k, end in enumerate(ends) if end[0] == "failed" or (end[0] == "gone" and signum is None)]
    for k, end in failed:
        why = end[1] if end[0] == "failed" else f"ended without a word (exit code {end[1]})"
        print(f"warpmedyan run: process {k} failed: {why}; its trajectories keep every finished snapshot",
              file=sys.stderr)
    if stopped:
        print(f"warpmedyan run: stopped by signal {signal.Signals(stopped[0]).name}; the trajectories keep "
              "every finished snapshot (resume them with --resume and the same --processes)", file=sys.stderr)
        return 128 + stopped[0]
    if failed:
        return 1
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
    """One process: build replicas first … first + count − 1 of ``plan`` reading its files only (the parent
    has checked the request), report ready; on "files" create (or re-open) their trajectories and report
    that; on "run" run them. A signal before "files" is answered "stopped"; "abort" (or the parent's end)
    before "run" deletes the trajectories it created; a signal from "files" on stops the run after its
    first window (Simulation.run's ``stop``), so that every trajectory has a checkpoint."""
    from . import cli
    from .device import DeviceError
    from .scene import SceneError
    from .simulation import Interrupted

    signals: dict[str, int | None] = {"signum": None}
    for s in (signal.SIGINT, signal.SIGTERM):  # until the run's own handlers (Simulation.run) take over
        signal.signal(s, lambda signum, _frame: signals.__setitem__("signum", signum))

    def go_on(expect: str | None) -> bool:
        """Whether to go on: no signal so far and (if ``expect``) the parent said ``expect``."""
        if expect is not None:
            try:
                if pipe.recv() != expect:
                    return False
            except EOFError:
                return False
        if signals["signum"] is not None:
            _send(pipe, ("stopped", signals["signum"]))
            return False
        return True

    try:
        sims, batch, _ = cli._build(args, plan, first, count, open_files=False)
    except (SceneError, DeviceError, cli.UsageError) as err:
        _send(pipe, ("refused", cli.EXIT_BAD_INPUT, str(err)))
        return
    except Exception as err:  # reported by the parent, which exits with status 1
        _send(pipe, ("refused", 1, f"{type(err).__name__}: {err}"))
        return
    if not go_on(None):
        return
    lead = sims[0]
    facts = cli._sim_facts(lead) | {
        "seeds": [s.seed for s in sims], "base_seed": batch.seed if batch is not None else None,
        "branched_at": batch.branched[1] if batch is not None and batch.branched is not None else None}
    _send(pipe, ("ready", facts))
    if not go_on("files"):
        return
    outs = plan.outs[first:first + count]
    try:
        writers = cli._open_writers(plan, sims, batch, outs)
    except cli.UsageError as err:
        _send(pipe, ("refused", cli.EXIT_BAD_INPUT, str(err)))
        return
    _send(pipe, ("created",))
    try:
        word = pipe.recv()
    except EOFError:
        word = None
    if word != "run":
        cli._discard_writers(plan, writers, outs)
        return
    # from here on a signal, recorded in ``signals`` as the run's handlers record theirs, stops the run at the
    # end of a window, after a snapshot and a checkpoint: every trajectory can be resumed
    if plan.kind == "resume":
        for writer in writers:
            writer.finish(False)  # until this continuation reaches its own end
    last = [0.0]

    def progress(sim) -> None:
        now = time.perf_counter()
        if now - last[0] >= PROGRESS_EVERY:
            last[0] = now
            pipe.send(("progress", sim.time, int(sim.engine.events().sum())))

    try:
        if len(sims) == 1:
            result = lead.run(until=plan.until, writer=writers[0], progress=progress, stop=signals)
        else:
            result = batch.run(until=plan.until, writers=writers, progress=progress, stop=signals)
    except Interrupted as err:
        _send(pipe, ("interrupted", err.signum))
        return
    except Exception as err:  # a failed minimization, a CUDA error, a full disk: reported by the parent
        _send(pipe, ("failed", f"{type(err).__name__}: {err}"))
        return
    _send(pipe, ("done", {"time": lead.time, "snapshots": result.snapshots,
                          "unconverged": result.unconverged_minimizations, "peak_bytes": _peak_bytes(lead.device)}))


def _peak_bytes(device: str) -> int | None:
    """This process's peak use of the device's memory pool (None on the CPU or without pools)."""
    import warp as wp

    try:
        return int(wp.get_mempool_used_mem_high(device))
    except (ValueError, RuntimeError):
        return None
