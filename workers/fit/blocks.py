"""The fit's tasks: each fits a run of blocks in turn, reading and writing beside its arithmetic.

A task (:func:`fit_and_write`) takes the blocks of one run (:func:`runs`). While its thread fits a
block, the process's reader thread reads the next block's samples and its writer thread writes the
previous block's layers and marker (:func:`workers.fit.results.write_block`): the reads wait for
the device and the writes compress in zarr's threads, with the GIL released, and the arithmetic goes
on meanwhile. One block is fitted at a time per task, so the arithmetic's temporaries are those of
one block; beside them are the next block's samples and the previous block's layers. Every read and
write has ended when the task returns (or raises); a block counts as done once its marker is
written.

The runs shorten towards the end of the fit (guided: each about half of what is left per worker
thread), so that no worker is left with a long run while the others are idle. The client learns
of each block as its marker appears (:func:`workers.fit.results.written_blocks`), not only when its run ends; a run fitted
again after its worker was lost skips the blocks already written.
"""

from __future__ import annotations

import concurrent.futures
import json
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io.tiles import TiledStack, kept_pool
from workers.fit import results

__all__ = ["BlockSource", "fit_and_write", "runs", "Ending", "RUN_SHARE", "RUN_MAX", "POLL_S"]

#: A run is about ``1 / RUN_SHARE`` of the blocks left per worker thread ...
RUN_SHARE = 2
#: ... and at most this many blocks.
RUN_MAX = 16
#: How often the client looks for the blocks written (their markers), in seconds.
POLL_S = 0.1


@dataclass(frozen=True)
class BlockSource:
    """The input's samples as a task reads them: one block at a time, every light and channel, on
    the task's worker (``array``: the array-like of :attr:`workers.fit.input.FitInput.array`). A
    scratch stack's blocks are read into buffers the task reuses (:meth:`buffer`; ``None`` for
    other inputs): a new buffer of a block's size would be page-faulted in afresh every time."""

    array: Any

    def buffer(self) -> np.ndarray | None:
        return self.array.buffer() if isinstance(self.array, TiledStack) else None

    def read(self, region: tuple[slice, slice], buffer: np.ndarray | None = None) -> np.ndarray:
        rows, cols = region
        if buffer is not None:
            return self.array.block(rows, cols, buffer)
        return np.asarray(self.array[:, rows, cols, :])


def runs(todo: list, slots: int) -> list[list]:
    """``todo`` cut into consecutive runs, longest first (:data:`RUN_SHARE`, :data:`RUN_MAX`), for
    a cluster of ``slots`` worker threads."""
    out, k = [], 0
    while k < len(todo):
        size = min(RUN_MAX, max(1, math.ceil((len(todo) - k) / (RUN_SHARE * max(1, slots)))))
        out.append(todo[k : k + size])
        k += size
    return out


class Ending:
    """The futures of a fit's runs, as they end (on the client)."""

    def __init__(self, futures: list):
        self.remaining = set(futures)
        self._ended = threading.Event()
        for fut in futures:
            fut.add_done_callback(lambda _: self._ended.set())

    def ended(self) -> list:
        """The futures done and not yet taken, once one is or after :data:`POLL_S`."""
        self._ended.wait(POLL_S)
        self._ended.clear()
        done = [fut for fut in self.remaining if fut.done()]
        self.remaining.difference_update(done)
        return done


def _split_written(partial: Path, blocks: list) -> tuple[list[dict], list]:
    """The records of ``blocks`` whose markers are written, and the other blocks."""
    records, todo = [], []
    for ij, region in blocks:
        try:
            records.append(json.loads(results.marker_path(partial, ij).read_text()))
        except FileNotFoundError:
            todo.append((ij, region))
    return records, todo


def _timed(fn: Callable, *args):
    t0 = time.perf_counter()
    return fn(*args), time.perf_counter() - t0


def fit_and_write(source: BlockSource, fit: Callable, group_path: str, layout, blocks: list) -> list[dict]:
    """Fit and write ``blocks`` (``[(ij, (rows, cols)), ...]``) in turn; return their records (as
    :func:`workers.fit.results.write_block`'s, with the block's ``read_s`` and ``fit_s``). Runs on
    the workers; ``fit`` is :func:`pipeline.blockwise.block_fit`'s. A block whose marker is
    written already (this run fitted again after its worker was lost) is not read again: its
    samples may be freed; its record is its marker's."""
    records, blocks = _split_written(Path(group_path), blocks)
    if not blocks:
        return records
    reader, writer = kept_pool("tessera-fit-read", 1), kept_pool("tessera-fit-write", 1)
    buffers = [source.buffer(), source.buffer()]  # np.empty: pages are touched only when read into
    reading = reader.submit(_timed, source.read, blocks[0][1], buffers[0])
    writing = None  # the previous block's write, and its read and fit seconds
    try:
        for k, (ij, region) in enumerate(blocks):
            samples, read_s = reading.result()
            # block k + 1 into the buffer of block k - 1, whose fit has ended
            reading = (reader.submit(_timed, source.read, blocks[k + 1][1], buffers[(k + 1) % 2])
                       if k + 1 < len(blocks) else None)
            packed, fit_s = _timed(fit, samples, *region)
            samples = None  # while the next block is fitted, only its own samples are held
            if writing is not None:
                records.append(_written(*writing))
            writing = writer.submit(results.write_block, packed, group_path, layout, ij, region), read_s, fit_s
            packed = None  # the writer holds it until written
        records.append(_written(*writing))
        writing = None
    finally:
        concurrent.futures.wait([f for f in (reading, writing and writing[0]) if f is not None])
    return records


def _written(write: concurrent.futures.Future, read_s: float, fit_s: float) -> dict:
    """The record of a block once written (the write's error raised here), with its seconds."""
    return {**write.result(), "read_s": read_s, "fit_s": fit_s}
