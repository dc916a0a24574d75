"""Launching a kernel on the host CPU over arrays that live on a GPU, and host launches that run side
by side on several CPU cores.

The NRM's event loop is one serial thread per replica: a CPU core runs it about 20 times faster than
one GPU thread (docs/performance.md, "Where the NRM runs"). :class:`HostMirror` keeps a host copy of
every array a launch reads, copies them device → host on the current stream, waits for that stream,
launches the kernel on ``"cpu"``, and copies the arrays the kernel may write back host → device on
the same stream, waiting for them, so that later device work and host reads see the result.

A :class:`HostLaunch` is such a launch in its three steps. A batch stages the launches of all its
replicas, then runs them on a pool of threads (:func:`run_host_launches`): Warp calls a CPU kernel
through ctypes, which releases Python's GIL while the kernel runs, so the replicas' event loops run
on as many cores as there are threads. The launches write disjoint arrays (each replica's own), so
the results are those of running them one after another.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor, wait

import warp as wp

from .launches import launch_key

__all__ = ["HostLaunch", "HostMirror", "host_threads", "run_host_launches"]


class HostLaunch:
    """A recorded CPU kernel launch, with the copies around it: :meth:`wait` for the copies to the
    host (queued on ``stream``), :meth:`run` the kernel (from any thread), :meth:`finish` by copying
    ``back`` (device array, host copy) pairs to the device on ``stream`` and waiting for them.

    A recorded launch holds its struct arguments by reference (Warp packs them when it runs): nothing
    may change a struct instance it was given between recording and :meth:`run`. The engines' pools
    get a new instance where their arrays are reallocated and change in place only when a window is
    prepared, before its launches are recorded; the mirror sets its kept host instance when it stages a
    launch, after its previous launch has run (:class:`HostMirror`). Its kernel must not
    use tiles either: Warp's CPU kernels keep their tile storage in a module-level static, which
    threads would share."""

    def __init__(self, command, back: list[tuple[wp.array, wp.array]] = (), stream: wp.Stream | None = None):
        self.command, self.back, self.stream = command, list(back), stream
        self.ran = False

    def wait(self) -> None:
        if self.stream is not None:
            wp.synchronize_stream(self.stream)

    def run(self) -> None:
        self.command.launch()
        self.ran = True

    def finish(self) -> None:
        for a, buf in self.back:
            wp.copy(a, buf, stream=self.stream)
        if self.stream is not None:  # the results are on the device before any host read of them
            wp.synchronize_stream(self.stream)

    def complete(self) -> None:
        """All three steps, here and now."""
        self.wait()
        self.run()
        self.finish()


def record_cpu_launch(kernel, dim: int, inputs: list) -> HostLaunch:
    """A launch of ``kernel`` on the CPU device over host arrays, recorded to run later."""
    return HostLaunch(wp.launch(kernel, dim, inputs, device="cpu", record_cmd=True))


def host_threads() -> int:
    """CPU cores this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def run_host_launches(launches: list[HostLaunch], pool: ThreadPoolExecutor | None) -> None:
    """Complete staged launches: wait for all their copies, run the kernels on ``pool`` (in order
    when None or only one), then finish them in order."""
    for launch in launches:
        launch.wait()
    if pool is None or len(launches) < 2:
        for launch in launches:
            launch.run()
    else:
        futures = [pool.submit(launch.run) for launch in launches]
        wait(futures)  # all of them, so that none still runs when an error is raised
        for future in futures:
            future.result()  # the first error, if any: the launches are then not finished
    for launch in launches:
        launch.finish()


class HostMirror:
    """Host copies (pinned where the device is a GPU) of the arrays of one engine's launches.

    A buffer is kept per argument name (``"fs.cyl_next"``: field ``cyl_next`` of a struct argument
    ``fs``). A one-dimensional one is reallocated, a quarter longer, only when the device array
    outgrows it (launches use a view of its first rows); another only when its shape or type changes
    (pinned allocations are slow). ``read_only`` names
    the arrays (or whole struct arguments) no launch writes; they are not copied back. The same device
    array given twice (same address, shape and type) shares one host copy. On the CPU device the mirror
    still copies (tests use it to prove the round trip loses nothing).

    A struct argument's host instance is kept per argument name too, and only the fields whose host copy
    or value changed are set again (filling a Warp struct costs several µs a field, about 1 ms for the
    engines' two pools). That one instance serves each launch, so a launch staged here must have run
    before the next is staged: an engine completes each launch before it stages another.
    """

    def __init__(self, device, read_only: frozenset[str] = frozenset()):
        self.device = wp.get_device(device)
        self.read_only = read_only
        self._buffers: dict[str, wp.array] = {}
        self._structs: dict[str, tuple[object, dict]] = {}  # name → (host instance, field → key of its value)
        self._staged: HostLaunch | None = None  # the last launch staged, which must run before the next

    def launch(self, kernel, dim: int, named_inputs: dict) -> None:
        """``wp.launch(kernel, dim, inputs)`` on the host, ``inputs`` the values of ``named_inputs``
        in order: arrays on the mirror's device and struct instances holding them are mirrored; other
        arrays (already on the host) and scalars are passed as they are."""
        self.stage(kernel, dim, named_inputs).complete()

    def stage(self, kernel, dim: int, named_inputs: dict) -> HostLaunch:
        """The launch of :meth:`launch` with its copies to the host queued on the current stream, to
        be completed by the caller (:class:`HostLaunch`)."""
        if self._staged is not None and not self._staged.ran:
            raise RuntimeError("a launch staged on this host mirror has not run yet, and the next would change "
                               "the struct instances it holds; run it first")
        copies: dict[tuple, wp.array] = {}  # (device pointer, shape, type) → host copy, within this launch
        back: list[tuple[wp.array, wp.array]] = []
        stream = self.device.stream if self.device.is_cuda else None

        def host(name: str, a):
            if not isinstance(a, wp.array) or a.device != self.device:
                return a
            key = (a.ptr, a.shape, a.dtype)
            if key in copies:
                return copies[key]
            buf = self._buffers.get(name)
            if a.ndim == 1:  # per-window lists change length every window: keep room, copy into a view
                if buf is None or buf.dtype != a.dtype or buf.shape[0] < a.shape[0]:
                    buf = wp.empty(a.shape[0] + a.shape[0] // 4, dtype=a.dtype, device="cpu",
                                   pinned=self.device.is_cuda)
                    self._buffers[name] = buf
                buf = buf[: a.shape[0]]
            elif buf is None or buf.shape != a.shape or buf.dtype != a.dtype:
                buf = wp.empty(a.shape, dtype=a.dtype, device="cpu", pinned=self.device.is_cuda)
                self._buffers[name] = buf
            wp.copy(buf, a, stream=stream)
            copies[key] = buf
            if name not in self.read_only and name.split(".")[0] not in self.read_only:
                back.append((a, buf))
            return buf

        inputs = []
        for name, value in named_inputs.items():
            if wp.types.is_struct(value):
                kept = self._structs.get(name)
                if kept is None or type(kept[0]) is not type(value):
                    kept = self._structs[name] = (value._cls(), {})
                mirrored, keys = kept
                for field in value._cls.vars:
                    copy = host(f"{name}.{field}", getattr(value, field))
                    key = launch_key(copy)
                    if key is None or keys.get(field) != key:
                        setattr(mirrored, field, copy)
                        keys[field] = key
                inputs.append(mirrored)
            else:
                inputs.append(host(name, value))
        launch = record_cpu_launch(kernel, dim, inputs)
        launch.back, launch.stream = back, stream
        self._staged = launch
        return launch
