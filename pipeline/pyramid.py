"""The 2 x 2 reduction of every pyramid tessera makes: a stitched mosaic's stored levels
(:mod:`stitching.pyramid`) and the export's 8-bit levels (:mod:`pipeline.io.export_tiles`).

Each level is half the size of the previous one (odd sizes: the last row / column repeated, so
every output pixel reduces a full 2 x 2 block): the mean for real values (``mean``; integers
rounded half up, as OpenCV's area resampling does), the mean renormalised for unit vectors
(``normals``), the top-left pixel for labels (``nearest``) and the bitwise OR for bit fields
(``or``: a flagged pixel stays visible).
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.errors import ParameterError

__all__ = ["METHODS", "downsample_block"]

METHODS = ("mean", "normals", "nearest", "or")


def downsample_block(block: np.ndarray, method: str = "mean") -> np.ndarray:
    """Halve the last two axes of ``block`` (odd sizes: the last row/col is repeated).

    Parameters
    ----------
    block : (..., rows, cols) array
        ``normals``: (3, rows, cols).
    method : {"mean", "normals", "nearest", "or"}

    Returns
    -------
    (..., ceil(rows / 2), ceil(cols / 2)) array of the same dtype.
    """
    if method not in METHODS:
        raise ParameterError(f"downsampling method must be mean, normals, nearest or or; got {method!r}")
    rows, cols = block.shape[-2:]
    if method == "nearest":
        return block[..., ::2, ::2].copy()
    if rows % 2 or cols % 2:
        pad = [(0, 0)] * (block.ndim - 2) + [(0, rows % 2), (0, cols % 2)]
        block = np.pad(block, pad, mode="edge")
    a = block[..., 0::2, 0::2]
    b = block[..., 1::2, 0::2]
    c = block[..., 0::2, 1::2]
    d = block[..., 1::2, 1::2]
    if method == "or":
        return a | b | c | d
    if method == "mean" and block.dtype.kind in "iu":
        if block.dtype in (np.uint8, np.uint16) and (block.ndim == 2 or block.ndim == 3 and len(block) in (1, 3, 4)):
            return _area_mean(block)  # OpenCV: the same numbers, faster
        total = a.astype(np.int64) + b + c + d + 2
        return (total // 4).astype(block.dtype)
    work = np.float32 if block.dtype in (np.float32, np.float16) else np.float64  # float32 kept: half the memory
    out = (a.astype(work) + b + c + d) * work(0.25)
    if method == "normals":
        norm = np.sqrt((out ** 2).sum(axis=-3, keepdims=True))
        out = np.where(norm > 0, out / np.where(norm > 0, norm, 1.0), np.array([0, 0, 1.0]).reshape(3, 1, 1))
    return out.astype(block.dtype)


def _area_mean(block: np.ndarray) -> np.ndarray:
    """The rounded 2 x 2 mean of an even-sized 8/16-bit (rows, cols) or (channel, rows, cols)
    block of 1, 3 or 4 channels by OpenCV's area resampling, which for these rounds half up as
    :func:`downsample_block` does (for 2 or more than 4 channels it does not: those take numpy's
    path); a channel-first view of a channel-last image (an export's 8-bit level) is read without
    a copy."""
    image = block if block.ndim == 2 else np.moveaxis(block, 0, -1)
    rows, cols = image.shape[:2]
    half = cv2.resize(np.ascontiguousarray(image), (cols // 2, rows // 2), interpolation=cv2.INTER_AREA)
    if block.ndim == 3 and half.ndim == 2:  # OpenCV drops a single channel
        half = half[..., None]
    return half if block.ndim == 2 else np.moveaxis(half, -1, 0)
