"""Kernel launches packed once and replayed.

``wp.launch`` converts every argument into a C parameter block on each call: about 100 µs for a
dozen arguments in CPython, most of the host time of a minimizer iteration (a dozen launches), and on
a GPU that host time, not the kernels, bounds the iteration (docs/performance.md). A launch recorded
with ``record_cmd=True`` replays the packed block for a few µs. :class:`PatchedLaunches` keeps one
record per kernel and argument types and sets the arguments that changed before it replays it.
"""

from __future__ import annotations

import ctypes
import math
from contextlib import contextmanager

import warp as wp

__all__ = ["PatchedLaunches", "block_lanes", "launch_key"]


_SCALARS = frozenset({bool, int, float, wp.int32, wp.int64, wp.uint32, wp.float32, wp.float64})
_FLOATS = frozenset({float, wp.float32, wp.float64})


def block_lanes(device) -> int:
    """The threads per block of the kernels that work block by block (kernels/minimizer.py ``fold_blocks``,
    ``fold_history_blocks``, ``lbfgs_fold_direction``, ``lbfgs_next``), which they are launched with as
    both their trailing launch dimension and their ``block_dim``: one block per folded quantity. On a GPU
    it is Warp's default block (256 threads: Warp builds a module once per block size, so the module's
    other launches share the build), on the CPU one thread, whose tile reductions then run in order."""
    return 1 if wp.get_device(device).is_cpu else 256


def launch_key(value):
    """What identifies an argument: an array by its memory, shape, strides and type (a reallocated array
    is a new launch); a scalar by type and value; a vector or matrix by its bytes; a struct is not
    cached (its fields can change in place): None."""
    if isinstance(value, wp.array):
        return value.ptr, value.shape, value.strides, value.dtype
    kind = type(value)
    if kind in _FLOATS:  # the sign tells -0.0 from 0.0, which compare equal
        return kind, value, math.copysign(1.0, value)
    if kind in _SCALARS:
        return kind, value
    if wp.types.is_struct(value):
        return None
    if issubclass(kind, ctypes.Array):  # a vector or matrix: its bytes (reading the components costs µs)
        return kind, bytes(value)
    return kind, value


class PatchedLaunches:
    """``launches(kernel, dim, inputs, outputs)`` does ``wp.launch(kernel, dim, inputs, outputs, device)``
    through one recorded launch per kernel and argument types, whose dim and changed arguments are set in
    place before it is replayed.

    For launches whose arguments change from call to call (scratch arrays sized to a window's rows, a
    kernel launched on the linkers and then on the motors, the force field's arrays reallocated between
    minimizations), where a record kept per exact set of arguments would be made anew each time.
    ``wp.launch`` infers the kernel's signature from its arguments at every call: about 45 µs of host
    time for a kernel that takes one of the chemistry's struct pools; a replay costs a few µs, plus a few
    per changed argument or dim. A struct argument is compared by identity: a record
    holds the instance's C structure, which assigning a field changes in place, so a replay reads the
    fields' current values (tests/test_minimizer.py checks this). On a GPU a replay launches on the
    device's current stream, as ``wp.launch`` does.
    """

    def __init__(self, device):
        self.device = wp.get_device(device)
        self._records: dict[tuple, list] = {}  # signature → [record, dim, the arguments' keys]
        self._direct = False

    def __call__(self, kernel, dim, inputs, outputs=(), block_dim: int | None = None) -> None:
        """Launch ``kernel`` (``block_dim``: the threads per block, where the kernel relies on it, as the
        block-wise folds do: :func:`block_lanes`; None: Warp's default)."""
        if self._direct:
            wp.launch(kernel, dim, inputs, outputs, device=self.device, block_dim=block_dim)
            return
        command = self.command(kernel, dim, inputs, outputs, block_dim)
        if command is not None:
            command.launch()

    @property
    def capturing(self) -> bool:
        """Whether calls go straight to ``wp.launch`` for a graph capture (:meth:`direct`)."""
        return self._direct

    @contextmanager
    def direct(self):
        """Plain ``wp.launch`` for the calls inside the block, for a graph capture: it records what
        ``wp.launch`` issues, and on the CPU a replayed record would run at once instead of being recorded."""
        self._direct = True
        try:
            yield
        finally:
            self._direct = False

    def command(self, kernel, dim, inputs, outputs=(), block_dim: int | None = None) -> wp.Launch | None:
        """The recorded launch set to these arguments, not launched (None for an empty launch). It stays
        this call's until the next call for the same kernel, argument types and ``block_dim`` sets it again."""
        args, keys, signature = [], [], [kernel, block_dim]
        for value in (*inputs, *outputs):  # what _owned, _identity and _argument_type give, inline by type
            kind = type(value)
            category = _CATEGORIES.get(kind) or _categorize(kind)
            if category is _ARRAY:
                keys.append((value.ptr, value.shape, value.strides, value.dtype))
                signature.append((kind, value.dtype, value.ndim))
            elif category is _FLOAT:  # the sign tells -0.0 from 0.0, which compare equal
                keys.append((kind, value, math.copysign(1.0, value)))
                signature.append(kind)
            elif category is _SCALAR:
                keys.append((kind, value))
                signature.append(kind)
            elif category is _CTYPES:
                value = kind.from_buffer_copy(value)  # owned, as _owned does
                keys.append((kind, bytes(value)))
                signature.append(kind)
            else:
                value = _owned(value)
                keys.append(_identity(value))
                signature.append(_argument_type(value))
            args.append(value)
        signature = tuple(signature)
        entry = self._records.get(signature)
        if entry is None:
            record = wp.launch(kernel, dim, args[:len(inputs)], args[len(inputs):], device=self.device,
                               record_cmd=True, block_dim=block_dim)
            if record is not None:  # None: an empty launch, with nothing to run
                self._records[signature] = [record, dim, keys]
            return record
        record, recorded_dim, recorded = entry
        if _empty(dim):
            return None
        try:
            if dim != recorded_dim:
                record.set_dim(dim)
                entry[1] = dim
            for i, (key, old) in enumerate(zip(keys, recorded)):
                if key != old:
                    record.set_param_at_index(i, args[i])
        except Exception:  # a record left half set must not be replayed
            del self._records[signature]
            raise
        entry[2] = keys
        return record

    def clear(self) -> None:
        self._records.clear()


_ARRAY, _FLOAT, _SCALAR, _CTYPES, _OTHER = "array", "float", "scalar", "ctypes", "other"
_CATEGORIES: dict[type, str] = {}
"""The category of each argument type seen, for :meth:`PatchedLaunches.command`'s inline keys."""


def _categorize(kind: type) -> str:
    """A plain ``wp.array``; a float; another scalar; a vector or matrix (a ctypes array); or anything
    else (other arrays, structs), which takes the general functions below."""
    if kind is wp.array:
        category = _ARRAY
    elif kind in _FLOATS:
        category = _FLOAT
    elif kind in _SCALARS:
        category = _SCALAR
    elif issubclass(kind, ctypes.Array):
        category = _CTYPES
    else:
        category = _OTHER
    _CATEGORIES[kind] = category
    return category


def _identity(value):
    """What decides whether a recorded argument must be set again: :func:`launch_key`, or a struct
    instance itself (compared by identity, and kept alive by the record)."""
    return ("struct", value) if wp.types.is_struct(value) else launch_key(value)


def _owned(value):
    """A vector or matrix argument copied: the record keeps the object it is given, which its caller might
    change in place later."""
    kind = type(value)
    return kind.from_buffer_copy(value) if issubclass(kind, ctypes.Array) else value


def _argument_type(value):
    """What selects a kernel's overload: an array's dtype and dimensions, any other value's type."""
    if isinstance(value, wp.array):
        return type(value), value.dtype, value.ndim
    return type(value)


def _empty(dim) -> bool:
    return any(d == 0 for d in dim) if isinstance(dim, (tuple, list)) else dim == 0
