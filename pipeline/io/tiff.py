"""Rows of uncompressed TIFFs straight from the file: no decode, only the bytes of the rows asked.

An uncompressed TIFF whose first page is stored contiguously (one plane, strips or a single
strip in order) is a ``(row, col, sample)`` array at a fixed offset of the file. :func:`tiff_strip`
finds that layout (parsed once per file version and process: a fit block reads 48 images, and
parsing each file for every block cost as much as the reading), :func:`with_rows` maps just the
rows a block needs. Every other TIFF (compressed, tiled, separate planes) gets ``None`` and is
decoded whole, once, by :func:`pipeline.io.images.read_image`.
"""

from __future__ import annotations

import functools
import mmap
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import tifffile

__all__ = ["TiffStrip", "tiff_strip", "with_rows"]

T = TypeVar("T")


@dataclass(frozen=True)
class TiffStrip:
    """Where an uncompressed TIFF stores its first page contiguously: ``shape`` (row, col,
    sample) of ``dtype`` (the file's byte order) from byte ``offset``."""

    offset: int
    shape: tuple[int, int, int]
    dtype: np.dtype

    @property
    def row_bytes(self) -> int:
        return self.shape[1] * self.shape[2] * self.dtype.itemsize


def tiff_strip(path: str) -> TiffStrip | None:
    """The contiguous layout of a TIFF's first page, or None (compressed, tiled in pieces,
    separate planes, truncated...)."""
    st = os.stat(path)
    return _tiff_strip_cached(str(path), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=4096)
def _tiff_strip_cached(path: str, mtime_ns: int, size: int) -> TiffStrip | None:
    try:
        with tifffile.TiffFile(path) as tf:
            page = tf.pages[0]
            if not page.is_memmappable:
                return None
            planes, depth, length, width, samples = page.shaped
            if planes != 1 or depth != 1:
                return None
            dtype = np.dtype(tf.byteorder + page.dtype.char)
            strip = TiffStrip(int(page.dataoffsets[0]), (int(length), int(width), int(samples)), dtype)
    except (OSError, ValueError, tifffile.TiffFileError):
        return None  # the general decode reports what is wrong with the file
    if strip.offset + strip.shape[0] * strip.row_bytes > size:
        return None  # truncated
    return strip


def with_rows(path: str, strip: TiffStrip, rows: range, fn: Callable[[np.ndarray], T]) -> T:
    """``fn(view)`` on rows ``rows`` (step 1) of the image, a read-only ``(row, col, sample)`` view
    of just those rows of the file mapped into memory; the view must not outlive the call."""
    if len(rows) == 0:
        return fn(np.empty((0,) + strip.shape[1:], dtype=strip.dtype))
    start = strip.offset + rows.start * strip.row_bytes
    length = len(rows) * strip.row_bytes
    base = start - start % mmap.ALLOCATIONGRANULARITY
    with open(path, "rb") as fh:
        m = mmap.mmap(fh.fileno(), length + start - base, access=mmap.ACCESS_READ, offset=base)
    try:
        return fn(np.frombuffer(m, strip.dtype, count=length // strip.dtype.itemsize,
                                offset=start - base).reshape((len(rows),) + strip.shape[1:]))
    finally:
        try:
            m.close()
        except BufferError:  # a view kept by an exception's traceback: freed with it
            pass
