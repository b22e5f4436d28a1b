"""The bytes of an HP PTM 1.2 ``PTM_FORMAT_LRGB`` file (format in :mod:`pipeline.io.export_ptm`): a
tessera luminance PTM and colour as LRGB coefficients and colour bytes, and their quantisation."""

from __future__ import annotations

import numpy as np

from pipeline.errors import ParameterError

__all__ = ["ptm_lrgb_planes", "quantize_ptm"]


def ptm_lrgb_planes(coefficients, rgb, *, gain: float) -> tuple[np.ndarray, np.ndarray]:
    """Turn a tessera luminance PTM and colour into LRGB PTM coefficients and colour bytes.

    Parameters
    ----------
    coefficients : (6, row, col) array_like
        Luminance PTM in the HP order (lu^2, lv^2, lu lv, lu, lv, 1), ``L`` in [0, 1].
    rgb : (3, row, col) array_like
        Light-independent colour, mean over channels 1 (eq. 2.33); negative values are clipped.
    gain : float
        ``luminance_scale / full_range``: display value of ``L * rgb = 1``.

    Returns
    -------
    a : (6, row, col) ndarray of float64
        Coefficients in byte units.
    rgb8 : (3, row, col) ndarray of uint8
    """
    coefficients = np.asarray(coefficients, dtype=np.float64)
    rgb = np.clip(np.asarray(rgb, dtype=np.float64), 0.0, None)
    if coefficients.shape[0] != 6 or coefficients.ndim != 3:
        raise ParameterError(f"coefficients: expected (6, row, col), got {coefficients.shape}")
    if rgb.shape != (3,) + coefficients.shape[1:]:
        raise ParameterError(f"rgb: expected {(3,) + coefficients.shape[1:]}, got {rgb.shape}")
    if not np.isfinite(gain) or gain <= 0:
        raise ParameterError(f"gain: must be finite and > 0, got {gain}")
    rgb_max = float(rgb.max()) if rgb.size and rgb.max() > 0 else 1.0
    rgb8 = np.clip(np.rint(255.0 * rgb / rgb_max), 0, 255).astype(np.uint8)
    a = coefficients * (255.0 * gain * rgb_max)
    return a, rgb8


def quantize_ptm(a) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quantise coefficient planes to bytes with a float scale and an integer bias per plane.

    ``byte = round(a / scale + bias)``, decoded ``a = (byte - bias) * scale``; the range of each plane
    is widened to include 0 so the integer bias fits, and every value is within ``scale / 2``.

    Parameters
    ----------
    a : (6, row, col) array_like

    Returns
    -------
    raw : (6, row, col) uint8; scale : (6,) float64; bias : (6,) int64
    """
    a = np.asarray(a, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise ParameterError("coefficients: contain NaN or Inf; fix the result before writing a PTM")
    lo = np.minimum(a.min(axis=(1, 2)), 0.0)
    hi = np.maximum(a.max(axis=(1, 2)), 0.0)
    span = hi - lo
    scale = np.where(span > 0, span / 255.0, 1.0)
    bias = np.clip(np.rint(-lo / scale), 0, 255).astype(np.int64)
    # the rounded bias shifts the range: widen the scale so both ends still fit in 0..255
    up = np.where(bias < 255, hi / np.maximum(255 - bias, 1), 0.0)
    down = np.where(bias > 0, -lo / np.maximum(bias, 1), 0.0)
    scale = np.maximum(scale, np.maximum(up, down))
    scale = np.where(scale > 0, scale, 1.0)
    raw = np.clip(np.rint(a / scale[:, None, None] + bias[:, None, None]), 0, 255).astype(np.uint8)
    return raw, scale, bias
