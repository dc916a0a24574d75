"""Spreading reductions over bins, so that many GPU threads do not contend for one address.

A quantity reduced over a launch (a term's energy, Σ f·f, max |f|) owns ``BINS`` consecutive float64
entries of a buffer starting at its offset; thread ``tid`` adds into ``offset + bin_of(tid)`` and the
host folds the bins (sum or max) when it reads the buffer. On the CPU the bins cost nothing.
"""

import warp as wp

REDUCTION_BINS = 256
BINS = wp.constant(REDUCTION_BINS)


@wp.func
def bin_of(tid: int):
    """The bin of thread ``tid``: tid mod BINS."""
    return tid % BINS
