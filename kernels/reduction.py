"""Spreading reductions over bins, so that many GPU threads do not contend for one address.

A quantity reduced over a launch (a term's energy, Σ f·f, max |f|) owns ``BINS`` consecutive float64
entries of a buffer starting at its offset; thread ``tid`` adds into ``offset + bin_of(tid)``, and
kernels/minimizer.py's ``fold_blocks`` folds the bins (sum or max), one block of threads per quantity.
On the CPU the bins cost nothing.

A batch of replicas (warpmedyan/batch.py) gives each replica its own copy of every block: the force
kernels find an element's replica from the ``replica`` index of one of its beads and its bin from its
row within the replica (``replica_bin``).
"""

import warp as wp

REDUCTION_BINS = 256
BINS = wp.constant(REDUCTION_BINS)
HISTORY_BINS = wp.constant(32)
"""Bins per L-BFGS and preconditioner inner product (kernels/minimizer.py ``lbfgs_history``, kernels/preconditioner.py
``solve``): fewer than BINS, because 5 · history of them are folded per replica and iteration."""


@wp.func
def bin_of(tid: int):
    """The bin of thread ``tid``: tid mod BINS."""
    return tid % BINS


@wp.func
def replica_bin(replica: wp.array(dtype=wp.int32), bead: int, first: wp.array(dtype=wp.int32), stride: int,
                slot: int, row: int):
    """The entry of element ``row`` in the block at ``slot`` of the replica r that owns ``bead``: each
    replica of a batch owns ``stride`` consecutive entries (kernels/minimizer.py fold_blocks), its rows
    of the element's entity start at ``first[r]``, and the bin is that of the row within the replica,
    so that a replica's sums group and order their terms as they would in a run of its own."""
    r = replica[bead]
    return r * stride + slot + bin_of(row - first[r])
