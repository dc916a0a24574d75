"""NVIDIA's Multi-Process Service (MPS) for the processes that share one GPU: those of ``run --processes P
--mps`` and the workers of ``sweep --local-cluster N --mps``.

Without MPS each process has a CUDA context of its own, and the card runs one context at a time: the
processes' kernels take turns. A batch of a few ring replicas fills little of the card (5 replicas are
about 17,000 cylinders, a thread each, against the 270,000 threads an H200 holds at once), so by turns the
card is mostly idle. Under MPS the processes' kernels go to one server and run side by side: on an H200,
15 ring replicas from the 340 s checkpoint took 6.71 ms per replica-window as 15 processes of 1 without
MPS and 1.42–1.49 with it, 3 processes of 5 3.70 without and 2.65 with (``benchmarks/processes.py --mps``;
docs/performance.md, table ``mps-s28:cuda:0``).

:func:`daemon` starts a control daemon of its own (``nvidia-cuda-mps-control -d``), whose pipe and log
folders lie in a new temporary folder, so that it serves only the processes given its environment
(``CUDA_MPS_PIPE_DIRECTORY``, ``CUDA_MPS_LOG_DIRECTORY``) and leaves any other MPS daemon of the machine
alone; at the end it is told to quit, and the folder is removed (kept where the quit fails, so that the
daemon can still be stopped by hand). A CUDA process that cannot reach it runs without MPS, silently:
:func:`connected` tells whether any process did.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

from .device import BLOCKING_SYNC_VARIABLE

__all__ = ["MAX_CLIENTS", "MpsError", "connected", "daemon", "machine_wide", "servers", "start_refusal",
           "unconnected", "CONTROL"]

CONTROL = "nvidia-cuda-mps-control"
"""The MPS control program (CUDA's driver package installs it beside nvidia-smi)."""

MAX_CLIENTS = 48
"""Client processes one MPS server takes per GPU on Volta and later cards (NVIDIA's MPS documentation)."""

TIMEOUT_S = 30.0
"""Seconds a call of the control program may take."""

DEFAULT_PIPE = "/tmp/nvidia-mps"
"""The pipe folder of an MPS daemon started without CUDA_MPS_PIPE_DIRECTORY (a machine-wide one)."""


class MpsError(RuntimeError):
    """The MPS daemon could not be started."""


def device_refusal(given: str, resolved: str) -> str | None:
    """Why ``--mps`` cannot run on the device ``given`` (as the user spelt it), ``resolved`` to this name, or
    None: MPS shares a CUDA device."""
    if resolved.startswith("cuda"):
        return None
    return f"--mps needs a CUDA device (--device {given} is {resolved}); leave --mps out on the CPU"


def clients_refusal(clients: int, what: str, option: str) -> str | None:
    """Why ``--mps`` cannot serve ``clients`` processes (``what`` they are, given by ``option``), or None."""
    if clients <= MAX_CLIENTS:
        return None
    return f"--mps takes at most {MAX_CLIENTS} {what}, the clients MPS serves on one GPU (got {option} {clients})"


def start_refusal(err: MpsError, who: str) -> str:
    """What a run or sweep says where the daemon could not start (``err``) for its ``who`` (processes, workers)."""
    return f"--mps: {err}; leave --mps out to run the {who} by turns"


def unconnected(who: str) -> str:
    """The warning where none of the ``who`` (processes, workers) connected to the daemon (:func:`connected`)."""
    return (f"no {who} connected to the MPS daemon, so they share the GPU by turns (is MPS allowed on this GPU "
            "and driver?)")


def _control(env: dict[str, str], command: str | None = None) -> subprocess.CompletedProcess:
    """The control program with ``env``: the daemon started (``-d``) or, given ``command``, that command sent
    to the running daemon on its standard input (``get_server_list``, ``quit``)."""
    if command is None:
        return subprocess.run([CONTROL, "-d"], env=env, capture_output=True, text=True, timeout=TIMEOUT_S)
    return subprocess.run([CONTROL], input=command + "\n", env=env, capture_output=True, text=True,
                          timeout=TIMEOUT_S)


def _quit(env: dict[str, str]) -> bool:
    """Tell the daemon of ``env`` to quit; whether that was done. Warns where not: the daemon may then run
    on, and its folders are kept so that it can be stopped by hand."""
    try:
        done = _control(env, "quit")
        failure = f"exited with status {done.returncode}" if done.returncode != 0 else None
    except (OSError, subprocess.TimeoutExpired) as err:
        failure = f"could not run ({err})"
    if failure is not None:
        warnings.warn(f"{CONTROL} quit {failure}: the MPS daemon may still run; stop it with "
                      f"'echo quit | CUDA_MPS_PIPE_DIRECTORY={env['CUDA_MPS_PIPE_DIRECTORY']} {CONTROL}'",
                      RuntimeWarning, stacklevel=3)
    return failure is None


@contextlib.contextmanager
def _sigterm_unwinds():
    """While the block runs in the main thread, a SIGTERM that would end the process at once (its default
    action) raises :class:`~warpmedyan.simulation.Interrupted` instead, so that the blocks around it close
    (the daemon quits). Handlers installed inside the block take precedence while they are installed."""
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) != signal.SIG_DFL:
        yield
        return
    from .simulation import Interrupted

    def interrupt(signum, _frame):
        raise Interrupted(signum)

    signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


@contextlib.contextmanager
def daemon():
    """A control daemon of its own for the duration of the block. Yields the environment variables that
    connect a process started with them to it ({name: value}: the two folders; a process connects when it
    first uses CUDA) and make that process's waits for the GPU sleep instead of spin
    (``WARPMEDYAN_BLOCKING_SYNC=1``, :func:`warpmedyan.device.set_blocking_sync`), as the figures above were
    measured: many processes spinning would take the machine's cores from each other.

    Raises MpsError, having left nothing behind, where the daemon cannot start (no control program, no
    temporary folder, or the program fails). A SIGTERM during the block unwinds it (:func:`_sigterm_unwinds`).
    """
    try:
        directory = Path(tempfile.mkdtemp(prefix="warpmedyan-mps-"))
    except OSError as err:
        raise MpsError(f"no temporary folder for the MPS daemon ({err})") from None
    folders = {"CUDA_MPS_PIPE_DIRECTORY": str(directory / "pipe"), "CUDA_MPS_LOG_DIRECTORY": str(directory / "log")}
    variables = {**folders, BLOCKING_SYNC_VARIABLE: "1"}
    env = dict(os.environ, **variables)
    may_run_on = False  # a daemon that did not quit keeps its folders, to be stopped by hand

    def clean_up() -> None:
        if not may_run_on:
            shutil.rmtree(directory, ignore_errors=True)

    def stop() -> None:
        nonlocal may_run_on
        may_run_on = not _quit(env)

    with contextlib.ExitStack() as stack:
        stack.callback(clean_up)
        stack.enter_context(_sigterm_unwinds())
        try:
            for folder in folders.values():
                Path(folder).mkdir()
            started = _control(env)
        except subprocess.TimeoutExpired:
            stop()  # it may have started all the same
            raise MpsError(f"{CONTROL} -d did not return within {TIMEOUT_S:g} s") from None
        except OSError as err:
            raise MpsError(f"{CONTROL} -d could not run ({err})") from None
        if started.returncode != 0:
            reason = " ".join((started.stderr or started.stdout).split()) or "no message"
            raise MpsError(f"{CONTROL} -d exited with status {started.returncode}: {reason}")
        stack.callback(stop)
        yield variables


def servers(variables: dict[str, str]) -> list[str]:
    """The process ids of the MPS servers that the daemon of ``variables`` runs: one once a CUDA process has
    connected to it, none before (or where none could)."""
    return _control(dict(os.environ, **variables), "get_server_list").stdout.split()


def connected(variables: dict[str, str]) -> bool:
    """Whether some CUDA process connected to the daemon of ``variables`` (it runs a server); False also where
    the control program cannot be asked."""
    try:
        return bool(servers(variables))
    except (OSError, subprocess.SubprocessError):
        return False


def machine_wide() -> bool:
    """Whether this process's CUDA work already goes to an MPS daemon: CUDA_MPS_PIPE_DIRECTORY is set, or a
    daemon's control pipe lies in the default folder."""
    return "CUDA_MPS_PIPE_DIRECTORY" in os.environ or (Path(DEFAULT_PIPE) / "control").exists()
