"""The fit's tasks (workers.fit.blocks): runs of blocks, each block's read and write beside the
arithmetic of its neighbours (the next block read into the other of the task's two buffers), a
failed write raised and no later block written."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from workers.fit import blocks, results

WAIT = 10.0  # seconds a step waits for its neighbour before the test counts it as not overlapped


def _blocks(n):
    return [((0, k), (slice(0, 2), slice(2 * k, 2 * k + 2))) for k in range(n)]


class _Source:
    """Blocks read into the task's buffers, as a scratch stack's are."""

    def __init__(self):
        self.read_in = set()

    def buffer(self):
        return np.empty((3, 2, 2, 1), dtype=np.uint8)

    def read(self, region, buffer):
        k = region[1].start // 2
        buffer[...] = k
        self.read_in.add(k)
        return buffer


def test_runs_cover_the_blocks_in_order_longest_first():
    todo = list(range(64))
    runs = blocks.runs(todo, slots=2)
    assert [b for run in runs for b in run] == todo
    sizes = [len(run) for run in runs]
    assert sizes == sorted(sizes, reverse=True) and sizes[0] <= blocks.RUN_MAX and sizes[-1] == 1
    assert len(runs) < len(todo)  # runs, not one task per block
    assert blocks.runs([], 2) == [] and blocks.runs([7], 4) == [[7]]


def test_the_next_block_is_read_and_the_last_written_while_a_block_is_fitted(monkeypatch):
    source = _Source()
    writing = set()

    def write_block(packed, group_path, layout, ij, region):
        writing.add(ij[1])
        return {"ij": list(ij), "value": int(packed[0, 0, 0])}

    def fit(samples, rows, cols):
        k = int(samples[0, 0, 0, 0])
        if k + 1 < 4:  # the next block is read before this fit returns
            assert _waited(lambda: k + 1 in source.read_in), f"block {k + 1} was not read during block {k}'s fit"
            assert (samples == k).all(), "the next block was read into this block's buffer"
        if k >= 1:  # the previous block's write too
            assert _waited(lambda: k - 1 in writing), f"block {k - 1} was not written during block {k}'s fit"
        return np.full((1, 2, 2), 10 + k, dtype=np.float32)

    monkeypatch.setattr(results, "write_block", write_block)
    records = blocks.fit_and_write(source, fit, "unused", None, _blocks(4))
    assert [r["ij"] for r in records] == [[0, k] for k in range(4)]
    assert [r["value"] for r in records] == [10, 11, 12, 13]
    assert all(r["read_s"] >= 0 and r["fit_s"] >= 0 for r in records)


def _waited(cond) -> bool:
    deadline = time.monotonic() + WAIT
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_a_failed_write_is_raised_and_no_later_block_is_written(monkeypatch):
    written = []

    def write_block(packed, group_path, layout, ij, region):
        if ij == (0, 1):
            raise OSError("disk full")
        written.append(ij)
        return {"ij": list(ij)}

    monkeypatch.setattr(results, "write_block", write_block)
    with pytest.raises(OSError, match="disk full"):
        blocks.fit_and_write(_Source(), lambda s, r, c: np.zeros((1, 2, 2), np.float32), "unused", None, _blocks(5))
    assert written == [(0, 0)]


def test_a_run_fitted_again_skips_the_blocks_whose_markers_are_written(tmp_path, monkeypatch):
    # a run is fitted again when its worker is lost; its blocks written by then may have had their
    # samples freed, so they are not read again
    (tmp_path / results.MARKERS).mkdir()
    results.marker_path(tmp_path, (0, 1)).write_text(json.dumps({"ij": [0, 1], "from": "marker"}))
    source = _Source()
    monkeypatch.setattr(results, "write_block", lambda packed, gp, layout, ij, region: {"ij": list(ij)})
    records = blocks.fit_and_write(source, lambda s, r, c: np.zeros((1, 2, 2), np.float32), str(tmp_path), None,
                                   _blocks(3))
    assert source.read_in == {0, 2}
    assert sorted(r["ij"] for r in records) == [[0, 0], [0, 1], [0, 2]]
    assert [r for r in records if r["ij"] == [0, 1]] == [{"ij": [0, 1], "from": "marker"}]
    assert results.written_blocks(tmp_path) == {(0, 1)}
