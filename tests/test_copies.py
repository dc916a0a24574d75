"""Batched device copies (warpmedyan/copies.py): one launch gives what numpy's slicing gives, column by
column, for every dtype of the state, with index shifts, fills and a row filter."""

import numpy as np
import pytest
import warp as wp

from warpmedyan.copies import CopyTable, Scratch

DTYPES = [(wp.int32, (), np.int32), (wp.int32, (2,), np.int32), (wp.float64, (), np.float64),
          (wp.float32, (), np.float32), (wp.vec3d, (), np.float64), (wp.vec3f, (), np.float32)]


def column(rng, n, dtype, shape, np_dtype, device):
    """A device column of n rows with distinct values, and its host copy."""
    width = 3 if dtype in (wp.vec3d, wp.vec3f) else int(np.prod(shape, dtype=int))
    values = (rng.permutation(n * width) + 7).astype(np_dtype).reshape(n, *((width,) if width > 1 else ()))
    if shape:
        values = values.reshape(n, *shape)
    return wp.array(values, dtype=dtype, device=device), values


def test_many_copies_in_one_launch_equal_numpy_slicing(device):
    # 60 jobs of every dtype, with offsets on both sides and lengths 1..40, so that the bisection over
    # the jobs' first words meets jobs of every size next to each other
    rng = np.random.default_rng(3)
    table, expected, outputs = CopyTable(device), [], []
    for j in range(60):
        dtype, shape, np_dtype = DTYPES[j % len(DTYPES)]
        src, src_host = column(rng, 50, dtype, shape, np_dtype, device)
        dst, dst_host = column(rng, 60, dtype, shape, np_dtype, device)
        rows, src_row, dst_row = int(rng.integers(1, 41)), int(rng.integers(0, 10)), int(rng.integers(0, 20))
        table.copy(dst, src, rows, dst_row=dst_row, src_row=src_row)
        dst_host[dst_row: dst_row + rows] = src_host[src_row: src_row + rows]
        expected.append(dst_host)
        outputs.append(dst)
    assert len(table) == 60
    table.launch()
    assert len(table) == 0
    for j, (dst, want) in enumerate(zip(outputs, expected)):
        np.testing.assert_array_equal(dst.numpy(), want, err_msg=f"job {j}")


def test_index_columns_are_shifted_and_none_stays(device):
    src = wp.array(np.array([[0, -1], [4, 2], [-1, -1]], dtype=np.int32), device=device)
    dst = wp.full((5, 2), 9, dtype=wp.int32, device=device)
    replica = wp.zeros(6, dtype=wp.int32, device=device)
    table = CopyTable(device)
    table.copy(dst, src, 3, dst_row=1, shift=10)
    table.fill(replica, 4, 2, dst_row=1)
    table.fill(replica, 0, 5)  # no rows: nothing queued
    assert len(table) == 2
    table.launch()
    np.testing.assert_array_equal(dst.numpy(), [[9, 9], [10, -1], [14, 12], [-1, -1], [9, 9]])
    np.testing.assert_array_equal(replica.numpy(), [0, 2, 2, 2, 2, 0])


def test_a_row_filter_keeps_the_alive_rows_in_order(device):
    rng = np.random.default_rng(5)
    n = 37
    alive = (rng.random(n) < 0.5).astype(np.int32)
    index = np.concatenate([[0], np.cumsum(alive)]).astype(np.int32)
    keep, prefix = wp.array(alive, device=device), wp.array(index, device=device)
    table, cases = CopyTable(device), []
    for dtype, shape, np_dtype in DTYPES:
        src, host = column(rng, n, dtype, shape, np_dtype, device)
        dst = wp.zeros((n, *shape), dtype=dtype, device=device)
        table.copy(dst, src, n, keep=keep, index=prefix)
        cases.append((dst, host[alive == 1]))
    table.launch()
    for dst, kept in cases:
        np.testing.assert_array_equal(dst.numpy()[: len(kept)], kept)


def test_mismatched_or_outside_rows_are_refused():
    table = CopyTable("cpu")
    a = wp.zeros(4, dtype=wp.float64, device="cpu")
    with pytest.raises(ValueError, match="bytes cannot be copied"):
        table.copy(a, wp.zeros(4, dtype=wp.int32, device="cpu"), 2)
    with pytest.raises(ValueError, match="outside an array of 4"):
        table.copy(a, a, 3, dst_row=2)
    with pytest.raises(ValueError, match="outside"):
        table.fill(wp.zeros(4, dtype=wp.int32, device="cpu"), 5, 1)
    with pytest.raises(ValueError, match="apply to int32 columns"):
        table.copy(a, a, 2, shift=3)
    i = wp.zeros(4, dtype=wp.int32, device="cpu")
    with pytest.raises(ValueError, match="contiguous int32"):
        table.copy(i, i, 2, remap=a)
    with pytest.raises(ValueError, match="both keep and index"):
        table.copy(i, i, 2, keep=i)
    assert len(table) == 0


def test_filtered_rows_of_indices_are_renumbered_through_a_map(device):
    # the compaction of removed filaments: kept cylinder rows, their bead indices renumbered to the
    # kept beads (map = exclusive prefix sum of the kept beads), −1 kept as "none"
    rng = np.random.default_rng(8)
    n, beads = 40, 25
    values = rng.integers(-1, beads, size=(n, 2)).astype(np.int32)
    keep = (rng.random(n) < 0.6).astype(np.int32)
    index = np.concatenate([[0], np.cumsum(keep)]).astype(np.int32)
    renumber = np.cumsum(rng.random(beads) < 0.7).astype(np.int32) - 1
    dst = wp.full((n, 2), 7, dtype=wp.int32, device=device)
    table = CopyTable(device)
    table.copy(dst, wp.array(values, device=device), n, keep=wp.array(keep, device=device),
               index=wp.array(index, device=device), remap=wp.array(renumber, device=device))
    table.launch()
    kept = values[keep == 1]
    expected = np.where(kept >= 0, renumber[np.maximum(kept, 0)], -1)
    np.testing.assert_array_equal(dst.numpy()[: len(kept)], expected)
    np.testing.assert_array_equal(dst.numpy()[len(kept):], 7)


def test_a_list_and_a_column_copy_of_one_name_never_share_memory():
    # the compaction of unbound rows keeps a copy of ``alive`` (a list) and gathers every column,
    # alive among them, into column copies: when both were named "motors_alive" they were one buffer,
    # and on CUDA the gather overwrote the mask it was reading (the CPU's in-order threads hid it)
    scratch = Scratch("cpu")
    a = scratch.array("motors_alive", 10, wp.int32)
    b = scratch.rows("motors_alive", 10, wp.int32, ())
    assert a.ptr != b.ptr and scratch.array("motors_alive", 8, wp.int32).ptr == a.ptr


def test_a_kept_job_copies_the_words_of_its_arrays_each_time_it_is_added(device):
    # the host mirror makes a packing job once per array (job_words) and adds it in every window's
    # launch: each launch copies the arrays' current words; a job of no words is None and adds nothing;
    # a job outside its arrays is refused when it is made
    src = wp.array(np.arange(10, dtype=np.int32), device=device)
    dst = wp.zeros(16, dtype=wp.int32, device=device)
    table = CopyTable(device)
    job = table.job_words(dst, src, 6, dst_word=4, src_word=2)
    for scale in (1, 3):
        src.assign(scale * np.arange(10, dtype=np.int32))
        table.add(job, dst, src)
        table.add(table.job_words(dst, src, 0), dst, src)
        assert len(table) == 1
        table.launch()
        want = np.zeros(16, dtype=np.int32)
        want[4:10] = scale * np.arange(2, 8)
        np.testing.assert_array_equal(dst.numpy(), want)
    with pytest.raises(ValueError, match="outside"):
        table.job_words(dst, src, 6, src_word=5)


def test_a_launch_of_the_same_jobs_again_uploads_no_table_and_copies_the_current_words(device, monkeypatch):
    # the host mirror launches the same packing jobs window after window: the table is uploaded once,
    # each launch still copies the arrays' current words, and other jobs upload their own table
    src = wp.array(np.arange(12, dtype=np.int32), device=device)
    dst = wp.zeros(12, dtype=wp.int32, device=device)
    table = CopyTable(device)
    uploads = []
    upload = table._upload
    monkeypatch.setattr(table, "_upload", lambda rows, stream: uploads.append(len(rows)) or upload(rows, stream))
    jobs = [table.job_words(dst, src, 4, dst_word=0, src_word=8), table.job_words(dst, src, 3, dst_word=6)]
    for scale in (1, 2, 5):
        src.assign(scale * np.arange(12, dtype=np.int32))
        for job in jobs:
            table.add(job, dst, src)
        table.launch()
        want = np.zeros(12, dtype=np.int32)
        want[0:4], want[6:9] = scale * np.arange(8, 12), scale * np.arange(0, 3)
        np.testing.assert_array_equal(dst.numpy(), want)
    assert uploads == [2]
    jobs[1][:] = table.job_words(dst, src, 2, dst_word=6)  # a kept job changed in place is a new table
    table.add(jobs[1], dst, src)
    dst.zero_()
    table.launch()
    np.testing.assert_array_equal(dst.numpy()[:9], [0, 0, 0, 0, 0, 0, 0, 5, 0])
    assert uploads == [2, 1]


def test_a_kept_buffer_is_the_same_array_until_a_longer_list_grows_it():
    # the binding pool holds these buffers: a shorter or equal list of the name keeps the buffer (so the
    # pool's field is the same array), a longer one beyond its room makes a new one
    scratch = Scratch("cpu")
    view = scratch.array("near", 100, wp.int32)
    buffer = scratch.buffer("near")
    assert buffer.ptr == view.ptr and buffer.shape[0] >= 100
    scratch.array("near", 60, wp.int32)
    scratch.array("near", buffer.shape[0], wp.int32)
    assert scratch.buffer("near") is buffer
    scratch.array("near", buffer.shape[0] + 1, wp.int32)
    assert scratch.buffer("near") is not buffer and scratch.buffer("near").shape[0] > buffer.shape[0]
    # a reserve (the batch listing's copies into a replica's lists) grows the buffer without a view; the
    # next list of the name views the new buffer, not the old one
    view = scratch.array("partners", 10, wp.int32)
    grown = scratch.reserve("partners", 500, wp.int32)
    assert grown.shape[0] >= 500 and scratch.buffer("partners") is grown
    assert scratch.reserve("partners", 20, wp.int32) is grown
    assert scratch.array("partners", 10, wp.int32).ptr == grown.ptr != view.ptr


def test_jobs_that_would_race_on_a_gpu_are_refused():
    # within one launch every job runs at once on a GPU: a job may not write what another reads or
    # writes (the conftest turns the check on for every test); a copy of an array onto itself may
    a = wp.zeros(8, dtype=wp.int32, device="cpu")
    b = wp.zeros(8, dtype=wp.int32, device="cpu")
    keep, index = wp.ones(8, dtype=wp.int32, device="cpu"), wp.zeros(9, dtype=wp.int32, device="cpu")
    table = CopyTable("cpu")
    table.copy(a, a, 8, shift=1)
    table.copy(b[:4], a[:4], 4, remap=wp.zeros(8, dtype=wp.int32, device="cpu"))
    with pytest.raises(ValueError, match="reads memory"):
        table.launch()  # the second job reads what the first writes
    table.copy(b, a, 8)
    table.fill(b, 2, 5, dst_row=6)
    with pytest.raises(ValueError, match="write the same memory"):
        table.launch()
    table.copy(b, a, 8, keep=keep, index=index)
    table.copy(keep, a, 8)
    with pytest.raises(ValueError, match="reads memory"):
        table.launch()  # the mask of the first job is the destination of the second
    table.copy(a, a, 8, shift=1)
    table.copy(b, keep, 8)
    table.launch()
    np.testing.assert_array_equal(b.numpy(), 1)


@wp.kernel
def spin(cycles: int, out: wp.array(dtype=float)):
    """One thread's long dependent chain: keeps its stream busy (about a second for 5e7 cycles on an H100)."""
    x = float(0.0)
    for _ in range(cycles):
        x = wp.sin(x + 1.0)
    out[0] = x


@pytest.mark.skipif(not wp.is_cuda_available(), reason="streams are CUDA's")
def test_a_launch_on_a_side_stream_queues_nothing_on_the_current_one():
    """A batch replica's host mirror launches its copy tables on the replica's stream. The table's first
    launch allocates its device buffer; made on the current stream, that allocation's zeroing ran after the
    side stream's upload whenever the current stream was busy, and the kernel then read null pointers (the
    CUDA error 700 of several processes on one GPU). Here the current stream is kept busy: the side stream
    must finish alone, and the table it uploaded must still be there once the current stream has run."""
    device = "cuda:0"
    src = wp.array(np.arange(1, 65, dtype=np.int32), device=device)
    dst = wp.zeros(64, dtype=wp.int32, device=device)
    side = wp.Stream(device)
    side.wait_stream(wp.get_stream(device))  # the arrays above are ready on the side stream
    table = CopyTable(device)
    table.copy_words(dst, src, 64)
    sink = wp.zeros(1, dtype=float, device=device)  # kept: a CUDA free goes to the legacy stream, which waits for all
    wp.launch(spin, dim=1, inputs=[50_000_000, sink], device=device)
    table.launch(stream=side)
    host = wp.zeros(64, dtype=wp.int32, device="cpu", pinned=True)
    wp.copy(host, dst, stream=side)
    wp.synchronize_stream(side)
    assert not wp.get_stream(device).is_complete, "the spin ended before the side stream did: lengthen it"
    np.testing.assert_array_equal(host.numpy(), np.arange(1, 65))
    wp.synchronize_device(device)
    uploaded = table._buffer.numpy()  # the one job's row (source, destination, first word), then the end's
    assert (uploaded[0, 0], uploaded[0, 1], uploaded[1, 2]) == (src.ptr, dst.ptr, 64)
