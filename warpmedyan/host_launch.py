"""Launching a kernel on the host CPU over arrays that live on a GPU.

The NRM's event loop is one serial thread per replica: a CPU core runs it about 20 times faster than
one GPU thread (docs/performance.md, "Where the NRM runs"). :class:`HostMirror` keeps a host copy of
every array a launch reads, copies them device → host on the current stream, waits for that stream,
launches the kernel on ``"cpu"``, and copies the arrays the kernel may write back host → device on
the same stream, waiting for them, so that later device work and host reads see the result.
"""

from __future__ import annotations

import warp as wp

__all__ = ["HostMirror"]


class HostMirror:
    """Host copies (pinned where the device is a GPU) of the arrays of one engine's launches.

    A buffer is kept per argument name (``"fs.cyl_next"``: field ``cyl_next`` of a struct argument
    ``fs``) and reallocated only when the device array's shape or type changes. ``read_only`` names
    the arrays (or whole struct arguments) no launch writes; they are not copied back. Arrays that
    share memory on the device share one host copy. On the CPU device the mirror still copies (tests
    use it to prove the round trip loses nothing).
    """

    def __init__(self, device, read_only: frozenset[str] = frozenset()):
        self.device = wp.get_device(device)
        self.read_only = read_only
        self._buffers: dict[str, wp.array] = {}

    def launch(self, kernel, dim: int, named_inputs: dict) -> None:
        """``wp.launch(kernel, dim, inputs)`` on the host, ``inputs`` the values of ``named_inputs``
        in order: arrays on the mirror's device and struct instances holding them are mirrored; other
        arrays (already on the host) and scalars are passed as they are."""
        copies: dict[int, wp.array] = {}  # device pointer → host copy, within this launch
        back: list[tuple[wp.array, wp.array]] = []

        def host(name: str, a):
            if not isinstance(a, wp.array) or a.device != self.device:
                return a
            if a.ptr in copies:
                return copies[a.ptr]
            buf = self._buffers.get(name)
            if buf is None or buf.shape != a.shape or buf.dtype != a.dtype:
                buf = wp.empty(a.shape, dtype=a.dtype, device="cpu", pinned=self.device.is_cuda)
                self._buffers[name] = buf
            wp.copy(buf, a)
            copies[a.ptr] = buf
            if name not in self.read_only and name.split(".")[0] not in self.read_only:
                back.append((a, buf))
            return buf

        inputs = []
        for name, value in named_inputs.items():
            if wp.types.is_struct(value):
                mirrored = value._cls()
                for field in value._cls.vars:
                    setattr(mirrored, field, host(f"{name}.{field}", getattr(value, field)))
                inputs.append(mirrored)
            else:
                inputs.append(host(name, value))
        if self.device.is_cuda:
            wp.synchronize_stream(self.device.stream)
        wp.launch(kernel, dim, inputs, device="cpu")
        for a, buf in back:
            wp.copy(a, buf)
        if self.device.is_cuda:  # the results are on the device before any host read of them
            wp.synchronize_stream(self.device.stream)
