"""Many device copies in one launch: a table of jobs, each a run of 4-byte words from one address to
another (warpmedyan/copies.py writes the table).

A window moves dozens of small columns: every replica's mechanical rows into a batch's state, the
relaxed positions back, the kept rows of a compaction. One launch or copy per column costs the host
about the same time whatever its size, so they are done as one launch over all their words. Row j of
the table is one job,

    table[j] = (source, destination, first word, shift, words per row, keep, index, map, map rows),

addresses as int64 (0: none), and job j owns the words first[j] ≤ w < first[j + 1] of the launch (row
``jobs`` holds the total), so a thread finds its job by bisection over the first words. Every column
of the state is made of 4-byte words (int32 and float32 one, float64 two, vec3 three or six), so words
are copied bit for bit, except:

- without a source, the words are filled with ``shift``;
- with a map (an int32 array of ``map rows``), the words are row indices and each index v ≥ 0 becomes
  map[v] (−1, "none", stays); otherwise a nonzero shift is added to each index ≥ 0;
- with ``keep`` (int32, one per source row) and ``index`` (its exclusive prefix sum), only row r with
  keep[r] != 0 is copied, to row index[r] of the destination: the kept rows stay in order.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

SRC = wp.constant(0)
DST = wp.constant(1)
FIRST = wp.constant(2)
SHIFT = wp.constant(3)
ROW_WORDS = wp.constant(4)
KEEP = wp.constant(5)
INDEX = wp.constant(6)
MAP = wp.constant(7)
MAP_ROWS = wp.constant(8)
COLUMNS = 9


@wp.func
def job_of(table: wp.array2d(dtype=wp.int64), jobs: int, w: wp.int64):
    """The job that owns word w: the last j < jobs with first[j] ≤ w (empty jobs own none)."""
    lo = int(0)
    hi = jobs
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if table[mid, FIRST] <= w:
            lo = mid
        else:
            hi = mid
    return lo


@wp.func
def int32_at(address: wp.int64, n: int):
    """The n int32 at ``address`` as an array."""
    return wp.array(ptr=wp.uint64(address), shape=(n,), dtype=wp.int32)


@wp.kernel
def copy_words(table: wp.array2d(dtype=wp.int64), jobs: int):
    """One word of one job (see the module's docstring)."""
    w = wp.int64(wp.tid())
    j = job_of(table, jobs, w)
    k = int(w - table[j, FIRST])
    n = int(table[j + 1, FIRST] - table[j, FIRST])
    width = int(table[j, ROW_WORDS])
    out = k
    if table[j, KEEP] != wp.int64(0):  # a dropped row is not read at all: its indices may be stale
        r = k // width
        if int32_at(table[j, KEEP], n // width)[r] == 0:
            return
        out = int32_at(table[j, INDEX], n // width + 1)[r] * width + k - r * width
    shift = wp.int32(table[j, SHIFT])
    v = shift
    if table[j, SRC] != wp.int64(0):
        v = int32_at(table[j, SRC], n)[k]
        if v >= 0:
            if table[j, MAP] != wp.int64(0):
                v = int32_at(table[j, MAP], int(table[j, MAP_ROWS]))[v]
            else:
                v += shift
    int32_at(table[j, DST], n)[out] = v
