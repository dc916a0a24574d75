"""Many device copies in one launch: a table of jobs, each a run of 4-byte words from one address to
another (warpmedyan/copies.py writes the table).

A window of a batch moves dozens of small columns: every replica's mechanical rows into the batch's
state, the relaxed positions back, the kept linker and motor rows of a compaction. One launch or copy
per column costs the host about the same time whatever its size, so they are done as one launch over
all their words. Row j of the table is one job,

    table[j] = (source address, destination address, first word, shift, words per row),

and job j owns the words first[j] ≤ w < first[j + 1] of the launch (row ``jobs`` holds the total), so a
thread finds its job by bisection over the first words. Every column of the state is made of 4-byte
words (int32 and float32 one, float64 two, vec3 three or six), so words are copied bit for bit. A job
with source address 0 fills its words with ``shift``; otherwise a nonzero shift marks a column of
int32 row indices and is added to every index ≥ 0 (−1, "none", stays).
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

SRC = wp.constant(0)
DST = wp.constant(1)
FIRST = wp.constant(2)
SHIFT = wp.constant(3)
ROW_WORDS = wp.constant(4)
COLUMNS = 5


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
def job_words(table: wp.array2d(dtype=wp.int64), j: int, address: int):
    """Job j's words at the address in column ``address`` (SRC or DST), as an int32 array."""
    n = int(table[j + 1, FIRST] - table[j, FIRST])
    return wp.array(ptr=wp.uint64(table[j, address]), shape=(n,), dtype=wp.int32)


@wp.kernel
def copy_words(table: wp.array2d(dtype=wp.int64), jobs: int):
    """One word of one job: dst[k] = src[k] (+ shift on an index ≥ 0), or dst[k] = shift without a source."""
    w = wp.int64(wp.tid())
    j = job_of(table, jobs, w)
    k = int(w - table[j, FIRST])
    dst = job_words(table, j, DST)
    shift = wp.int32(table[j, SHIFT])
    if table[j, SRC] == wp.int64(0):
        dst[k] = shift
        return
    v = job_words(table, j, SRC)[k]
    if shift != 0 and v >= 0:
        v += shift
    dst[k] = v


@wp.kernel
def keep_words(table: wp.array2d(dtype=wp.int64), jobs: int, alive: wp.array(dtype=wp.int32),
               index: wp.array(dtype=wp.int32)):
    """One word of one job, a column of rows of ``words per row`` words: row r = k / words goes to row
    index[r] of the destination where alive[r] != 0 (index: the exclusive prefix sum of alive, so the
    kept rows stay in order; every job of the table uses the same rows)."""
    w = wp.int64(wp.tid())
    j = job_of(table, jobs, w)
    k = int(w - table[j, FIRST])
    width = int(table[j, ROW_WORDS])
    r = k // width
    if alive[r] != 0:
        job_words(table, j, DST)[index[r] * width + k - r * width] = job_words(table, j, SRC)[k]
