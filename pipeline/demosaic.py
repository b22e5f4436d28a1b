"""Demosaicing a 2 x 2 Bayer mosaic: OpenCV's methods, and directional filtering with a posteriori
decision (Menon et al. 2007) [1]_ in OpenCV's filters.

````(row, col)`` uint16 samples in, ``(row, col, 3)`` uint16 RGB out. A layout names the first 2 x 2
block row by row (``RGGB``: R at (0, 0), B at (1, 1)).

- ``bilinear``, ``ea`` (edge-aware), ``vng``: ``cv2.cvtColor`` with ``COLOR_Bayer*2RGB``,
  ``*_EA``, ``*_VNG``. OpenCV's VNG takes 8-bit samples only: the mosaic is square-root encoded to
  8 bits of its own largest sample for it and decoded after (a relative step of 2 / (255 sqrt(v))
  at a level v of that sample; a linear map per image, undone exactly, so a set stays linear).
- ``menon``: the green plane interpolated along rows and along columns (Hamilton-Adams filters),
  and at each site the direction whose colour differences vary less over a 5 x 5 window kept; red
  and blue from the colour differences to green, along the kept direction at the red and blue
  sites. colour-demosaicing's ``demosaicing_CFA_Bayer_Menon2007`` (``refining_step=False``) does the
  same in numpy and scipy, several times slower than LibRaw's AHD; here it is one numba kernel over
  the mosaic mirrored at its edges (the tests compare the two inside the edges).

References
----------
.. [1] D. Menon, S. Andriani, G. Calvagno, "Demosaicing with directional filtering and a
   posteriori decision", IEEE Trans. Image Processing 16(1), 132-141, 2007.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import cv2
import numba
import numpy as np

from pipeline.bayer import LAYOUTS, METHODS


# OpenCV names a Bayer layout by the second row's second and third samples: a sensor whose first
# 2 x 2 block reads R G / G B is OpenCV's "BG". The aliases spelled by the first block
# (COLOR_BayerRGGB2RGB, ...) say the same; the table is keyed by the first block.
_CV_CODES = {
    (layout, name): getattr(cv2, f"COLOR_Bayer{layout}2RGB{suffix}")
    for layout in LAYOUTS
    for name, suffix in (("bilinear", ""), ("ea", "_EA"), ("vng", "_VNG"))
}

_PAD = 12  # full-resolution samples mirrored around the mosaic: more than the method's reach (10)


def demosaic(mosaic: np.ndarray, layout: str, method: str) -> np.ndarray:
    """The ``(row, col, 3)`` uint16 RGB of a ``(row, col)`` uint16 Bayer ``mosaic`` of ``layout``
    (even height and width) by ``method`` (one of :data:`METHODS`)."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout {layout!r} is not one of {', '.join(LAYOUTS)}")
    if method == "menon":
        return menon(mosaic, layout)
    if method not in METHODS:
        raise ValueError(f"method {method!r} is not one of {', '.join(METHODS)}")
    code = _CV_CODES[(layout, method)]
    if method != "vng":
        return cv2.cvtColor(mosaic, code)
    top = max(float(mosaic.max()), 1.0)
    encoded = np.rint(np.sqrt(mosaic.astype(np.float32) / top) * 255.0).astype(np.uint8)
    rgb = cv2.cvtColor(encoded, code).astype(np.float32) / 255.0
    return _to_uint16(np.square(rgb) * top)


def _to_uint16(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(x), 0, 65535).astype(np.uint16)


def menon(mosaic: np.ndarray, layout: str) -> np.ndarray:
    """Directional filtering with a posteriori decision [1]_ of a ``(row, col)`` uint16 mosaic:
    ``(row, col, 3)`` uint16 RGB. Another layout than RGGB is turned into RGGB by reversing its
    rows, its columns or both (``GBRG``, ``GRBG``, ``BGGR``), and its result turned back. Bands of
    rows run on threads of their own (one per core, as LibRaw's AHD runs on OpenMP's), each with
    the margin of rows it reads."""
    flip_rows, flip_cols = layout in ("GBRG", "BGGR"), layout in ("GRBG", "BGGR")
    turned = mosaic[::-1 if flip_rows else 1, ::-1 if flip_cols else 1]
    padded = cv2.copyMakeBorder(np.ascontiguousarray(turned), _PAD, _PAD, _PAD, _PAD, cv2.BORDER_REFLECT_101)
    planes = [np.ascontiguousarray(padded[dr::2, dc::2], dtype=np.float32) for dr, dc in ((0, 0), (0, 1), (1, 0), (1, 1))]
    out = np.empty((*mosaic.shape, 3), np.uint16)
    q, blocks = _PAD // 2, mosaic.shape[0] // 2  # the planes' margin; rows of 2 x 2 blocks
    cuts = np.linspace(0, blocks, min(os.cpu_count() or 1, max(1, blocks // 32)) + 1).astype(int)

    def band(k: int) -> None:
        lo, hi = cuts[k], cuts[k + 1]
        _menon_rggb(*(p[lo:hi + 2 * q] for p in planes), q, out[2 * lo:2 * hi])

    with ThreadPoolExecutor(len(cuts) - 1) as pool:
        list(pool.map(band, range(len(cuts) - 1)))
    return out[::-1 if flip_rows else 1, ::-1 if flip_cols else 1]


@numba.njit(cache=True, nogil=True)
def _menon_rggb(red, g1, g2, blue, margin, out):  # pragma: no cover - compiled; tests run it
    """:func:`menon` of an RGGB mosaic mirrored by ``2 margin`` samples at each edge, as its four
    quarter-resolution planes: red (even rows, even columns), g1 (greens of the red rows), g2 (of
    the blue rows) and blue, each indexed (a, b) for the 2 x 2 block at rows 2a, 2a + 1 and columns
    2b, 2b + 1. Pass k reads the previous passes' results one plane index away at most, so it runs
    k + 1 indices inside the margin; ``out`` gets the inside, (row, col, 3).

    A colour difference (red or blue less the green interpolated along rows, ``_ch``, or along
    columns, ``_cv``) is all that is kept of each direction: green is the sample less the kept
    difference, and red - blue at a green site the difference of its neighbours' differences."""
    n, m = red.shape
    dh_r, dv_r, dh_b, dv_b = np.empty_like(red), np.empty_like(red), np.empty_like(red), np.empty_like(red)
    for a in range(2, n - 2):  # 1. how the colour differences change between sites two apart
        for b in range(2, m - 2):
            dh_r[a, b] = abs(_ch(red, g1, a, b, 0) - _ch(red, g1, a, b + 1, 0))
            dv_r[a, b] = abs(_cv(red, g2, a, b, 0) - _cv(red, g2, a + 1, b, 0))
            dh_b[a, b] = abs(_ch(blue, g2, a, b, 1) - _ch(blue, g2, a, b + 1, 1))
            dv_b[a, b] = abs(_cv(blue, g1, a, b, 1) - _cv(blue, g1, a + 1, b, 1))
    k_r, k_b = np.empty_like(red), np.empty_like(red)  # the kept colour differences
    rows_r, rows_b = np.empty(red.shape, np.bool_), np.empty(red.shape, np.bool_)
    for a in range(3, n - 3):  # 2. the a posteriori decision over a window
        for b in range(3, m - 3):
            w_h = (dh_r[a - 1, b - 1] + dh_r[a - 1, b] + dh_b[a - 1, b - 1] + 3.0 * (dh_r[a, b - 1] + dh_r[a, b])
                   + dh_b[a, b - 1] + dh_r[a + 1, b - 1] + dh_r[a + 1, b])
            w_v = (dv_r[a - 1, b - 1] + dv_r[a, b - 1] + dv_b[a - 1, b - 1] + 3.0 * (dv_r[a - 1, b] + dv_r[a, b])
                   + dv_b[a - 1, b] + dv_r[a - 1, b + 1] + dv_r[a, b + 1])
            rows_r[a, b] = w_v >= w_h
            k_r[a, b] = _ch(red, g1, a, b, 0) if rows_r[a, b] else _cv(red, g2, a, b, 0)
            w_h = (dh_b[a - 1, b - 1] + dh_b[a - 1, b] + dh_r[a, b] + 3.0 * (dh_b[a, b - 1] + dh_b[a, b])
                   + dh_r[a + 1, b] + dh_b[a + 1, b - 1] + dh_b[a + 1, b])
            w_v = (dv_b[a - 1, b - 1] + dv_b[a, b - 1] + dv_r[a, b] + 3.0 * (dv_b[a - 1, b] + dv_b[a, b])
                   + dv_r[a, b + 1] + dv_b[a - 1, b + 1] + dv_b[a, b + 1])
            rows_b[a, b] = w_v >= w_h
            k_b[a, b] = _ch(blue, g2, a, b, 1) if rows_b[a, b] else _cv(blue, g1, a, b, 1)
    e1, e2 = np.empty_like(red), np.empty_like(red)  # red - blue at the greens of red rows, of blue rows
    for a in range(4, n - 4):  # 3. red and blue at the greens: the neighbours' differences to green
        for b in range(4, m - 4):
            e1[a, b] = 0.5 * (k_r[a, b] + k_r[a, b + 1] - k_b[a - 1, b] - k_b[a, b])
            e2[a, b] = 0.5 * (k_r[a, b] + k_r[a + 1, b] - k_b[a, b - 1] - k_b[a, b])
    for a in range(margin, n - margin):  # 4. blue at red, red at blue: the greens' red - blue, as decided
        for b in range(margin, m - margin):
            i, j = 2 * (a - margin), 2 * (b - margin)
            e = 0.5 * (e1[a, b - 1] + e1[a, b]) if rows_r[a, b] else 0.5 * (e2[a - 1, b] + e2[a, b])
            _put(out, i, j, red[a, b], red[a, b] - k_r[a, b], red[a, b] - e)
            _put(out, i, j + 1, g1[a, b] + 0.5 * (k_r[a, b] + k_r[a, b + 1]), g1[a, b],
                 g1[a, b] + 0.5 * (k_b[a - 1, b] + k_b[a, b]))
            _put(out, i + 1, j, g2[a, b] + 0.5 * (k_r[a, b] + k_r[a + 1, b]), g2[a, b],
                 g2[a, b] + 0.5 * (k_b[a, b - 1] + k_b[a, b]))
            e = 0.5 * (e2[a, b] + e2[a, b + 1]) if rows_b[a, b] else 0.5 * (e1[a, b] + e1[a + 1, b])
            _put(out, i + 1, j + 1, blue[a, b] + e, blue[a, b] - k_b[a, b], blue[a, b])


@numba.njit(cache=True, nogil=True, inline="always")
def _ch(c, g, a, b, blue):  # pragma: no cover - compiled
    """Red (``blue`` 0) or blue (1) at (a, b) less the green interpolated along its row
    (Hamilton-Adams): the greens beside it, and the curvature of its own colour."""
    left = b - 1 + blue
    return 0.5 * (c[a, b] - g[a, left] - g[a, left + 1]) + 0.25 * (c[a, b - 1] + c[a, b + 1])


@numba.njit(cache=True, nogil=True, inline="always")
def _cv(c, g, a, b, blue):  # pragma: no cover - compiled
    """As :func:`_ch`, along its column."""
    up = a - 1 + blue
    return 0.5 * (c[a, b] - g[up, b] - g[up + 1, b]) + 0.25 * (c[a - 1, b] + c[a + 1, b])


@numba.njit(cache=True, nogil=True, inline="always")
def _put(out, i, j, r, g, b):  # pragma: no cover - compiled
    """Round half up and clip to 0..65535 (the values are float32)."""
    out[i, j, 0] = np.uint16(min(max(r, 0.0), 65535.0) + 0.5)
    out[i, j, 1] = np.uint16(min(max(g, 0.0), 65535.0) + 0.5)
    out[i, j, 2] = np.uint16(min(max(b, 0.0), 65535.0) + 0.5)


@numba.njit(cache=True, nogil=True)
def bayer_lookup(visible, luts, out):  # pragma: no cover - compiled; tests run it
    """``out[i, j] = luts[i % 2, j % 2, visible[i, j]]``: a mosaic's samples through one table per
    site of its 2 x 2 block."""
    for i in range(visible.shape[0]):
        for j in range(visible.shape[1]):
            out[i, j] = luts[i & 1, j & 1, visible[i, j]]
