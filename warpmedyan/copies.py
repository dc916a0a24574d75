"""Batched device copies: rows of many columns moved by one launch (kernels/copies.py).

A :class:`CopyTable` collects jobs (copy rows of one array into another, optionally only the rows a
mask keeps, and with row indices offset or renumbered through a map; fill rows with a value), then
:meth:`CopyTable.launch` writes their table to the device and copies every word in one launch. The
host work per job is a few integer operations, against one launch or ``wp.copy`` per column before: on
a GPU the host's cost per launch, not the bytes, is what a batch of small columns pays.
"""

from __future__ import annotations

import contextlib

import numpy as np
import warp as wp

from .kernels import copies as kc
from .launches import PatchedLaunches

__all__ = ["CopyTable", "Scratch", "CHECK_OVERLAPS"]

CHECK_OVERLAPS = False
"""Check each launch's jobs for memory that one job writes while another reads or writes it (an
unfiltered copy of an array onto itself excepted), and raise ValueError. The CPU runs a launch's
threads in order, which hides such races; a GPU does not. The tests turn it on (tests/conftest.py)."""


def _row_bytes(array: wp.array) -> int:
    """Bytes per row of a contiguous array (its first dimension), a multiple of 4."""
    if not array.is_contiguous:
        raise ValueError("batched copies need contiguous arrays")
    step = array.strides[0]
    if step % 4:
        raise ValueError(f"rows of {step} bytes are not whole 4-byte words")
    return step


class CopyTable:
    """Jobs for one launch on ``device``. Every launch of one table must go to one stream: the
    table's device buffer is kept between launches, and only the stream's order makes a launch read
    its table before the next upload overwrites it. A launch of the same jobs as the last one (the
    host mirror's packing, window after window) uploads nothing: the buffer still holds their table."""

    def __init__(self, device: str):
        self.device = device
        self._rows: list[list[int]] = []  # per job: the table's columns, words in place of first word
        self._arrays: list[wp.array] = []  # the jobs' arrays, alive until their launch is queued
        self._buffer: wp.array | None = None
        self._uploaded: tuple[list, wp.array, int] | None = None  # (jobs, table view, words) of the last upload
        self._launches = PatchedLaunches(device)

    def __len__(self) -> int:
        return len(self._rows)

    def copy(self, dst: wp.array, src: wp.array, rows: int, dst_row: int = 0, src_row: int = 0, shift: int = 0,
             keep: wp.array | None = None, index: wp.array | None = None, remap: wp.array | None = None) -> None:
        """dst[dst_row : dst_row + rows] = src[src_row : src_row + rows] (rows of equal size).

        - ``shift`` ≠ 0 (an int32 index column): every copied index ≥ 0 is raised by it;
        - ``remap`` (int32): every copied index v ≥ 0 becomes remap[v] instead;
        - ``keep`` and ``index`` (int32, from source row src_row on): only the rows r with keep[r] != 0
          are copied, to dst_row + index[r] (index: the exclusive prefix sum of keep, rows + 1 long)."""
        step = _row_bytes(dst)
        if _row_bytes(src) != step:
            raise ValueError(f"rows of {_row_bytes(src)} and {step} bytes cannot be copied into each other")
        self._check(dst, dst_row, rows)
        self._check(src, src_row, rows)
        if (shift or remap is not None) and src.dtype != wp.int32:
            raise ValueError(f"index shifts and maps apply to int32 columns, not {src.dtype.__name__}")
        if any(a is not None and (a.dtype != wp.int32 or not a.is_contiguous) for a in (keep, index, remap)):
            raise ValueError("keep, index and remap must be contiguous int32 arrays")
        if (keep is None) != (index is None):
            raise ValueError("a row filter needs both keep and index")
        if keep is not None:
            self._check(keep, src_row, rows)
            self._check(index, src_row, rows + 1)
        if rows == 0:
            return
        filter_at = (keep.ptr + 4 * src_row, index.ptr + 4 * src_row) if keep is not None else (0, 0)
        self._rows.append([src.ptr + src_row * step, dst.ptr + dst_row * step, rows * step // 4, shift, step // 4,
                           *filter_at, remap.ptr if remap is not None else 0,
                           remap.shape[0] if remap is not None else 0])
        self._arrays += [a for a in (src, dst, keep, index, remap) if a is not None]

    def copy_words(self, dst: wp.array, src: wp.array, words: int, dst_word: int = 0, src_word: int = 0) -> None:
        """Words dst_word … dst_word + words of ``dst`` = words src_word … of ``src``: contiguous arrays of
        any types, seen as flat runs of 4-byte words (e.g. columns packed into one staging buffer)."""
        self.add(self.job_words(dst, src, words, dst_word, src_word), dst, src)

    @staticmethod
    def job_words(dst: wp.array, src: wp.array, words: int, dst_word: int = 0, src_word: int = 0) -> list | None:
        """The job of :meth:`copy_words`, checked, for :meth:`add` (None for no words): a caller that
        repeats one copy keeps its job and adds it again while both arrays stay."""
        for a, first in ((dst, dst_word), (src, src_word)):
            size = _row_bytes(a) * a.shape[0] // 4 if a.ndim else 0
            if first < 0 or words < 0 or first + words > size:
                raise ValueError(f"words {first}..{first + words} lie outside an array of {size}")
        return [src.ptr + 4 * src_word, dst.ptr + 4 * dst_word, words, 0, words, 0, 0, 0, 0] if words else None

    def add(self, job: list | None, *arrays: wp.array) -> None:
        """Queue a job made by :meth:`job_words` (None: nothing), with the arrays it reads and writes,
        which must be the ones it was made for (kept alive until the launch is queued)."""
        if job is not None:
            self._rows.append(job)
            self._arrays += arrays

    def fill(self, dst: wp.array, rows: int, value: int, dst_row: int = 0) -> None:
        """dst[dst_row : dst_row + rows] = value (int32 words)."""
        self._check(dst, dst_row, rows)
        if rows:
            step = _row_bytes(dst)
            self._rows.append([0, dst.ptr + dst_row * step, rows * step // 4, value, step // 4, 0, 0, 0, 0])
            self._arrays.append(dst)

    def _upload(self, rows: list[list[int]], stream) -> tuple[wp.array, int]:
        """Write the table of ``rows`` (one row per job, then one closing row; each job's words replaced by
        its first word) to the device buffer: (its view, the words in all)."""
        table = np.zeros((len(rows) + 1, kc.COLUMNS), dtype=np.int64)
        table[:-1] = rows
        table[1:, kc.FIRST] = np.cumsum(table[:-1, kc.FIRST])  # words per job → first words
        table[0, kc.FIRST] = 0
        if CHECK_OVERLAPS:
            _check_overlaps(table)
        if self._buffer is None or self._buffer.shape[0] < table.shape[0]:
            # made on the launch's stream, without waiting for the current one: a GPU's allocations are
            # stream-ordered, and on a busy current stream this one would complete after the launch read it
            with wp.ScopedStream(stream, sync_enter=False) if stream is not None else contextlib.nullcontext():
                self._buffer = wp.empty((2 * table.shape[0], kc.COLUMNS), dtype=wp.int64, device=self.device)
        view = self._buffer[: table.shape[0]]
        wp.copy(view, wp.array(table, dtype=wp.int64, device="cpu", copy=False), stream=stream)
        words = int(table[-1, kc.FIRST])
        self._uploaded = ([list(job) for job in rows], view, words)  # a copy: a caller's kept job may change
        return view, words

    @staticmethod
    def _check(array: wp.array, first: int, rows: int) -> None:
        if first < 0 or rows < 0 or first + rows > array.shape[0]:
            raise ValueError(f"rows {first}..{first + rows} lie outside an array of {array.shape[0]}")

    def launch(self, stream: wp.Stream | None = None) -> None:
        """Run every job queued so far in one launch (on ``stream``, default the device's current one),
        then forget them (a refused launch forgets them too)."""
        if not self._rows:
            return
        rows, self._rows = self._rows, []
        arrays, self._arrays = self._arrays, []  # kept to the end: a CUDA free after the launch is stream-ordered
        if self._uploaded is not None and self._uploaded[0] == rows:
            _, view, words = self._uploaded
        else:
            view, words = self._upload(rows, stream)
        command = self._launches.command(kc.copy_words, words, [view, len(rows)])
        if command is not None:
            command.launch(stream=stream)
        del arrays


def _check_overlaps(table: np.ndarray) -> None:
    """Raise ValueError where a job of ``table`` (kernels/copies.py's layout) writes bytes that another
    job writes, or that any job reads (source, keep, index, map), but a job's own unfiltered copy of an
    array onto itself."""
    jobs, words = table[:-1], np.diff(table[:, kc.FIRST])
    lo = jobs[:, kc.DST]
    hi = lo + 4 * words
    order = np.argsort(lo, kind="stable")
    lo, hi = lo[order], hi[order]
    if np.any(lo[1:] < hi[:-1]):
        raise ValueError("two jobs of one launch write the same memory")
    rows = words // np.maximum(jobs[:, kc.ROW_WORDS], 1)
    reads = [(jobs[:, kc.SRC], 4 * words, True), (jobs[:, kc.KEEP], 4 * rows, False),
             (jobs[:, kc.INDEX], 4 * (rows + 1), False), (jobs[:, kc.MAP], 4 * jobs[:, kc.MAP_ROWS], False)]
    in_place = (jobs[:, kc.SRC] == jobs[:, kc.DST]) & (jobs[:, kc.KEEP] == 0)
    for start, size, is_source in reads:
        used = start != 0
        at = np.searchsorted(lo, start + size, side="left") - 1  # the last write starting before the read ends
        hit = used & (at >= 0) & (hi[np.maximum(at, 0)] > start)
        own = order[np.maximum(at, 0)] == np.arange(len(jobs))
        if np.any(hit & ~(is_source & own & in_place)):
            raise ValueError("a job of one launch reads memory that a job of the same launch writes")


class Scratch:
    """Device work arrays kept between windows by name (the per-window lists and compaction buffers
    reuse their memory instead of allocating it afresh), grown with a quarter to spare. A list's new
    buffer is zeroed (elements no launch writes stay 0, such as a prefix sum's first start). Lists
    (:meth:`array`) and column copies (:meth:`rows`) have separate names, so that a column's copy never
    shares memory with a list of the same name (such as a mask read while the copy is written)."""

    def __init__(self, device: str):
        self.device = device
        self._lists: dict[str, wp.array] = {}
        self._views: dict[str, wp.array] = {}  # the last view of each list, returned again for the same length
        self._columns: dict[str, wp.array] = {}

    def array(self, name: str, n: int, dtype) -> wp.array:
        """``n`` elements (at least one) of ``dtype``: a view of the kept buffer, the last call's view again
        where ``n`` is the same (making a view costs several µs of host time)."""
        n = max(n, 1)
        view = self._views.get(name)
        if view is not None and view.shape[0] == n and view.dtype == dtype:
            return view
        view = self._views[name] = self.reserve(name, n, dtype)[:n]
        return view

    def starts(self, name: str, counts: wp.array, n: int, dtype=wp.int32) -> wp.array:
        """List ``name``: starts of length n + 1 with starts[0] = 0 and starts[i + 1] = Σ_{k ≤ i} counts[k]
        (an exclusive prefix sum, of ``dtype``), on the device. starts[0] is never written: it is zero from
        the kept buffer's allocation, and the buffer ``name`` holds only these starts."""
        start = self.array(name, n + 1, dtype)
        if n:
            wp.utils.array_scan(counts[:n], start[1:], inclusive=True)
        return start

    def reserve(self, name: str, n: int, dtype) -> wp.array:
        """The kept buffer of list ``name``, grown to hold at least ``n`` elements of ``dtype`` (no view made:
        for a caller that passes the whole buffer on, such as a copy into its first n rows)."""
        buf = self._lists.get(name)
        if buf is None or buf.shape[0] < n:
            buf = self._lists[name] = wp.zeros(max(n + n // 4, 16), dtype=dtype, device=self.device)
            self._views.pop(name, None)  # a view of the old buffer
        return buf

    def buffer(self, name: str) -> wp.array:
        """The whole kept buffer of list ``name`` (the array the last :meth:`array` of that name viewed, or
        :meth:`reserve` grew): the same array until a longer list of the name makes it grow."""
        return self._lists[name]

    def rows(self, name: str, n: int, dtype, shape: tuple[int, ...]) -> wp.array:
        """At least ``n`` rows of ``shape`` (a column's), the whole kept buffer."""
        buf = self._columns.get(name)
        if buf is None or buf.shape[0] < n or buf.dtype != dtype or buf.shape[1:] != tuple(shape):
            buf = self._columns[name] = wp.empty((n + n // 4 + 16, *shape), dtype=dtype, device=self.device)
        return buf
