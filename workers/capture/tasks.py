"""The ingest's tasks: images decoded once, written into a store, and recorded, on the workers
(:func:`workers.capture.ingest.ingest_capture` maps them).

A task into the fit's scratch stack (:class:`workers.capture.ingest.TileStack`) takes several
images and writes each while it decodes the next; a task into an ingested store takes one.
"""

from __future__ import annotations

import concurrent.futures
import time

import numpy as np

from pipeline.io.capture import CaptureSet
from pipeline.io.checksum import crc32
from pipeline.io.tiles import kept_pool
from pipeline.luminance import max_mean_channel

__all__ = ["ingest_images", "task_images", "SCRATCH_IMAGES_PER_TASK"]

#: Images decoded per task into the fit's scratch stack (:func:`ingest_images`): each task's
#: first decode and last write are not overlapped, and the cluster's last task is up to this many
#: images long.
SCRATCH_IMAGES_PER_TASK = 4


def ingest_images(capture: CaptureSet, images: list[int], store) -> list[dict]:
    """Decode each of ``images`` once, write it into the store, and return its record: CRC-32 and
    largest mean-channel value (from the same decoded array), decode and write seconds. Runs on
    the workers.

    Each image is written by this process's writer thread (:func:`_writer`) while this thread
    takes its record and decodes the next one: a scratch stack's direct write waits for the
    device, with the GIL released. Memory: two decoded images. Every write has ended when the
    task returns (or raises)."""
    records: list[dict] = []
    pending = None  # the record of the image being written, and its write
    try:
        for i in images:
            t0 = time.perf_counter()
            img = capture.read(i)
            decode_s = time.perf_counter() - t0
            if pending is not None:
                _written(*pending)
            write = _writer().submit(_write_image, store, i, img)
            records.append({"i": int(i), "crc32": crc32(img), "max_m": max_mean_channel(img), "decode_s": decode_s})
            pending = records[-1], write
            img = None  # the writer holds it until written
        if pending is not None:
            _written(*pending)
    finally:
        if pending is not None:
            concurrent.futures.wait([pending[1]])
    return records


def _write_image(store, i: int, img: np.ndarray) -> float:
    t0 = time.perf_counter()
    store.write(i, img)
    return time.perf_counter() - t0


def _written(record: dict, write: concurrent.futures.Future) -> None:
    """Wait for ``record``'s image to be written (its error raised here) and add the write's seconds."""
    record["write_s"] = write.result()


def _writer() -> concurrent.futures.ThreadPoolExecutor:
    """This process's one writer thread (kept: its write buffer is reused by the next image)."""
    return kept_pool("tessera-ingest-write", 1)


def task_images(todo: list[int], layout: str) -> list[list[int]]:
    """The images of each ingest task: :data:`SCRATCH_IMAGES_PER_TASK` at a time into the fit's
    scratch stack (a task's writes overlap its decodes), one at a time into a store."""
    size = SCRATCH_IMAGES_PER_TASK if layout == "tiles" else 1
    return [todo[k : k + size] for k in range(0, len(todo), size)]
