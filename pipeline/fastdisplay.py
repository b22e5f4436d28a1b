"""The fused per-pixel kernels of the display refit (:func:`pipeline.io.export_common.display_planes`
and :func:`~pipeline.io.export_common.display_lrgb`) of a linear fit.

Per pixel, the refit renders the fit at M grid lights (a 6-term dot product each), multiplies by the
colour, sRGB-encodes the M x 3 values and refits them by the shared pseudo-inverse of the grid's PTM
weights. numpy does it as passes over (light, channel, row, col) arrays, and its cost is the sRGB
curve's ``pow`` on every value. Here each pixel's M x 3 encoded values stay in a small buffer, and
the curve is a table of :data:`LUT_SIZE` + 1 samples read with linear interpolation: its error is
below 1e-6 (largest in the interval of the curve's knee at 0.0031308, where the curve bends most),
far under an 8-bit code (3.9e-3). The numpy path in :mod:`pipeline.io.export_common` stays the definition and the
fallback; tests/pipeline/test_fastdisplay.py compares both.

Each kernel stays one function: the pixel's buffer and running sums live in it, and splitting it
into calls would cost speed.
"""

from __future__ import annotations

import numpy as np

from pipeline.fastfit import available, jit
from pipeline.luminance import linear_to_srgb

__all__ = ["LUT_SIZE", "available", "refit_lrgb", "refit_planes", "srgb_table"]

#: intervals of the sRGB curve's table over [0, 1]
LUT_SIZE = 1 << 16

_TABLE: np.ndarray | None = None


def srgb_table() -> np.ndarray:
    """The sRGB curve (:func:`pipeline.luminance.linear_to_srgb`) at ``i / LUT_SIZE``, i = 0..LUT_SIZE."""
    global _TABLE
    if _TABLE is None:
        _TABLE = linear_to_srgb(np.arange(LUT_SIZE + 1, dtype=np.float64) / LUT_SIZE)
    return _TABLE


@jit
def _encode(x, lut):
    """sRGB-encode one linear value, clipped to [0, 1] (a value that is not a number gives 0)."""
    if not x > 0.0:
        return lut[0]
    n = lut.shape[0] - 1
    t = x * n
    if t >= n:
        return lut[n]
    i = int(t)
    return lut[i] + (t - i) * (lut[i + 1] - lut[i])


@jit
def _encoded_renderings(coef, rgb, r, col, w, gain, lut, s):
    """Pixel (r, col)'s sRGB-encoded renderings at the lights of ``w`` into ``s`` (M, 3)."""
    for m in range(w.shape[0]):
        lum = 0.0
        for k in range(6):
            lum += w[m, k] * coef[k, r, col]
        for c in range(3):
            s[m, c] = _encode(gain * lum * max(rgb[c, r, col], 0.0), lut)


@jit
def refit_planes(coef, rgb, w, pinv, gain, lut, out):
    """Write into ``out`` (6, 3, rows, cols) the per-channel PTM refit of the sRGB-encoded renderings
    of ``coef`` (6, rows, cols) times ``max(rgb, 0)`` (3, rows, cols) at the lights of ``w`` (M, 6);
    ``pinv`` (6, M) is ``w``'s pseudo-inverse. Returns the sum of squared residuals and the largest."""
    m_count = w.shape[0]
    s = np.empty((m_count, 3))
    fit = np.empty((6, 3))
    sq = 0.0
    worst = 0.0
    for r in range(coef.shape[1]):
        for col in range(coef.shape[2]):
            _encoded_renderings(coef, rgb, r, col, w, gain, lut, s)
            for k in range(6):
                for c in range(3):
                    acc = 0.0
                    for m in range(m_count):
                        acc += pinv[k, m] * s[m, c]
                    fit[k, c] = acc
                    out[k, c, r, col] = acc
            for m in range(m_count):
                for c in range(3):
                    e = -s[m, c]
                    for k in range(6):
                        e += w[m, k] * fit[k, c]
                    sq += e * e
                    worst = max(worst, abs(e))
    return sq, worst


@jit
def refit_lrgb(coef, rgb, w, pinv, gain, lut, lum_out, colour_out):
    """Write into ``lum_out`` (6, rows, cols) the PTM refit of the channel mean ``E`` of the sRGB-encoded
    renderings (as :func:`refit_planes`) and into ``colour_out`` (3, rows, cols) the least-squares
    colour ``k_c = sum E S_c / sum E^2`` (0 where E is 0). Returns the squared residuals' sum and the
    largest, of ``(w p) k_c`` against the renderings."""
    m_count = w.shape[0]
    s = np.empty((m_count, 3))
    e = np.empty(m_count)
    p = np.empty(6)
    k3 = np.empty(3)
    sq = 0.0
    worst = 0.0
    for r in range(coef.shape[1]):
        for col in range(coef.shape[2]):
            _encoded_renderings(coef, rgb, r, col, w, gain, lut, s)
            ee = 0.0
            for m in range(m_count):
                e[m] = (s[m, 0] + s[m, 1] + s[m, 2]) / 3.0
                ee += e[m] * e[m]
            for c in range(3):
                acc = 0.0
                for m in range(m_count):
                    acc += s[m, c] * e[m]
                k3[c] = acc / ee if ee > 0.0 else 0.0
                colour_out[c, r, col] = k3[c]
            for k in range(6):
                acc = 0.0
                for m in range(m_count):
                    acc += pinv[k, m] * e[m]
                p[k] = acc
                lum_out[k, r, col] = acc
            for m in range(m_count):
                fitted = 0.0
                for k in range(6):
                    fitted += w[m, k] * p[k]
                for c in range(3):
                    d = fitted * k3[c] - s[m, c]
                    sq += d * d
                    worst = max(worst, abs(d))
    return sq, worst
