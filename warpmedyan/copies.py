"""Batched device copies: rows of many columns moved by one launch (kernels/copies.py).

A :class:`CopyTable` collects jobs (copy rows of one array into another, optionally adding an offset to
row indices; fill rows with a value), then :meth:`CopyTable.launch` writes their table to the device
and copies every word in one launch. The host work per job is a few integer operations, against one
launch or ``wp.copy`` per column before: on a GPU the host's cost per launch, not the bytes, is what a
batch of small columns pays.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .kernels import copies as kc

__all__ = ["CopyTable"]


def _row_bytes(array: wp.array) -> int:
    """Bytes per row of a contiguous array (its first dimension), a multiple of 4."""
    if not array.is_contiguous:
        raise ValueError("batched copies need contiguous arrays")
    step = array.strides[0]
    if step % 4:
        raise ValueError(f"rows of {step} bytes are not whole 4-byte words")
    return step


class CopyTable:
    """Jobs for one launch on ``device``; the table's device buffer is kept between launches (jobs
    queue on one stream, so a launch reads its table before the next upload overwrites it)."""

    def __init__(self, device: str):
        self.device = device
        self._rows: list[tuple[int, int, int, int, int]] = []  # (src, dst, words, shift, words per row)
        self._arrays: list[wp.array] = []  # the jobs' arrays, alive until their launch is queued
        self._buffer: wp.array | None = None

    def __len__(self) -> int:
        return len(self._rows)

    def copy(self, dst: wp.array, src: wp.array, rows: int, dst_row: int = 0, src_row: int = 0,
             shift: int = 0) -> None:
        """dst[dst_row : dst_row + rows] = src[src_row : src_row + rows] (rows of equal size); with a
        nonzero ``shift`` (an int32 index column), every copied index ≥ 0 is raised by it."""
        step = _row_bytes(dst)
        if _row_bytes(src) != step:
            raise ValueError(f"rows of {_row_bytes(src)} and {step} bytes cannot be copied into each other")
        self._check(dst, dst_row, rows)
        self._check(src, src_row, rows)
        if rows:
            self._rows.append((src.ptr + src_row * step, dst.ptr + dst_row * step, rows * step // 4, shift,
                               step // 4))
            self._arrays += [src, dst]

    def fill(self, dst: wp.array, rows: int, value: int, dst_row: int = 0) -> None:
        """dst[dst_row : dst_row + rows] = value (int32 words)."""
        self._check(dst, dst_row, rows)
        if rows:
            step = _row_bytes(dst)
            self._rows.append((0, dst.ptr + dst_row * step, rows * step // 4, value, step // 4))
            self._arrays.append(dst)

    @staticmethod
    def _check(array: wp.array, first: int, rows: int) -> None:
        if first < 0 or rows < 0 or first + rows > array.shape[0]:
            raise ValueError(f"rows {first}..{first + rows} lie outside an array of {array.shape[0]}")

    def launch(self, alive: wp.array | None = None, index: wp.array | None = None) -> None:
        """Run every job queued so far in one launch, then forget them. With ``alive`` and ``index``
        (kernels/copies.py keep_words), only rows r with alive[r] != 0 are copied, to row index[r]."""
        if not self._rows:
            return
        rows = np.asarray(self._rows, dtype=np.int64)
        self._rows = []
        arrays, self._arrays = self._arrays, []  # kept to the end: a CUDA free after the launch is stream-ordered
        table = np.zeros((len(rows) + 1, kc.COLUMNS), dtype=np.int64)
        table[:-1, [0, 1, 3, 4]] = rows[:, [0, 1, 3, 4]]
        table[1:, 2] = np.cumsum(rows[:, 2])
        if self._buffer is None or self._buffer.shape[0] < table.shape[0]:
            self._buffer = wp.zeros((2 * table.shape[0], kc.COLUMNS), dtype=wp.int64, device=self.device)
        view = self._buffer[: table.shape[0]]
        view.assign(table)
        words, jobs = int(table[-1, 2]), len(rows)
        if alive is None:
            wp.launch(kc.copy_words, words, [view, jobs], device=self.device)
        else:
            wp.launch(kc.keep_words, words, [view, jobs, alive, index], device=self.device)
        del arrays
