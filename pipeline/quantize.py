"""Scale/bias quantisation of float layers to 16 and 8 bit.

Two conventions are in use and both are kept exactly as their sources write them:

* **16 bit, thesis §4.2**: each plane ``k`` is stored as ``q = (p_raw - b_k) * s_k``, rounded, in
  ``[0, 65535]``; ``b_k`` is the plane's minimum and ``s_k = 65535 / (max_k - min_k)``, so the
  12 numbers (6 scales, 6 biases for a PTM) are enough to go back: ``p_raw = q / s_k + b_k``.
* **8 bit, relight / OpenLIME** (``info.json`` ``materials[0].scale`` and ``bias``): a texel ``t``
  in ``[0, 255]`` decodes as ``coef = (t / 255 - bias_k) * scale_k``. relight writes one scale for
  all planes (``shared_scale=True``) and one bias per plane.

The functions work on any block of pixels: pass ``lo`` and ``hi`` (the per-plane minimum and
maximum over the whole image) so every block is quantised with the same numbers.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from pipeline.errors import ParameterError

__all__ = [
    "Quantized",
    "plane_range",
    "quantize16",
    "dequantize16",
    "quantize8",
    "dequantize8",
]

_MAX16 = 65535.0
_MAX8 = 255.0


class Quantized(NamedTuple):
    """Quantised planes and the numbers that decode them.

    Attributes
    ----------
    values : (K, row, col) ndarray of uint16 or uint8
    scale : (K,) ndarray of float64
    bias : (K,) ndarray of float64
    """

    values: np.ndarray
    scale: np.ndarray
    bias: np.ndarray


def _as_planes(planes, name: str = "planes") -> np.ndarray:
    arr = np.asarray(planes)
    if arr.ndim == 2:
        arr = arr[np.newaxis]
    if arr.ndim != 3:
        raise ParameterError(
            f"{name}: expected a (K, row, col) or (row, col) array, got shape {arr.shape}"
        )
    if not np.issubdtype(arr.dtype, np.number):
        raise ParameterError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    arr = arr.astype(np.float64, copy=False)
    if not np.all(np.isfinite(arr)):
        raise ParameterError(
            f"{name}: contains NaN or Inf; fix the layer (flag the pixels) before quantising"
        )
    return arr


def plane_range(planes) -> tuple[np.ndarray, np.ndarray]:
    """Per-plane minimum and maximum.

    Parameters
    ----------
    planes : (K, row, col) or (row, col) array_like

    Returns
    -------
    lo, hi : (K,) ndarray of float64
    """
    arr = _as_planes(planes)
    return arr.min(axis=(1, 2)), arr.max(axis=(1, 2))


def _range(arr: np.ndarray, lo, hi) -> tuple[np.ndarray, np.ndarray]:
    k = arr.shape[0]
    lo_d, hi_d = arr.min(axis=(1, 2)), arr.max(axis=(1, 2))
    lo = lo_d if lo is None else np.broadcast_to(np.asarray(lo, dtype=np.float64), (k,)).copy()
    hi = hi_d if hi is None else np.broadcast_to(np.asarray(hi, dtype=np.float64), (k,)).copy()
    if np.any(hi < lo):
        raise ParameterError(f"lo/hi: every hi must be >= lo, got lo={lo.tolist()} hi={hi.tolist()}")
    return lo, hi


def quantize16(planes, *, lo=None, hi=None) -> Quantized:
    """Quantise planes to 16 bit with the thesis's scale and bias (§4.2).

    .. math:: q_k = \\operatorname{round}\\big((p_k - b_k)\\, s_k\\big),\\quad
              b_k = \\min p_k,\\quad s_k = 65535 / (\\max p_k - \\min p_k)

    Parameters
    ----------
    planes : (K, row, col) or (row, col) array_like
        Finite float planes (a (row, col) array is treated as one plane).
    lo, hi : (K,) array_like or float, optional
        Per-plane range to map to ``[0, 65535]`` (default: the planes' own minimum and maximum).
        Pass the whole image's range when quantising one block. Values outside are clipped.

    Returns
    -------
    Quantized
        ``values`` (K, row, col) uint16, ``scale`` (K,), ``bias`` (K,). A constant plane gets
        ``scale = 1`` (all zeros, decoded exactly to the bias).
    """
    arr = _as_planes(planes)
    lo, hi = _range(arr, lo, hi)
    span = hi - lo
    scale = np.where(span > 0, _MAX16 / np.where(span > 0, span, 1.0), 1.0)
    bias = lo
    q = (arr - bias[:, None, None]) * scale[:, None, None]
    q = np.clip(np.rint(q), 0.0, _MAX16).astype(np.uint16)
    return Quantized(q, scale, bias)


def _planes_scale_bias(values, scale, bias) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``values`` as (K, row, col) planes and ``scale``, ``bias`` as (K,) float64, one per plane."""
    q = _as_planes(values, "values")
    scale = np.asarray(scale, dtype=np.float64).reshape(-1)
    bias = np.asarray(bias, dtype=np.float64).reshape(-1)
    if scale.shape[0] != q.shape[0] or bias.shape[0] != q.shape[0]:
        raise ParameterError(
            f"scale/bias: need one per plane ({q.shape[0]}), got {scale.shape[0]} and {bias.shape[0]}"
        )
    return q, scale, bias


def dequantize16(values, scale, bias, *, dtype=np.float32) -> np.ndarray:
    """Invert :func:`quantize16`: ``p = q / s_k + b_k``.

    Parameters
    ----------
    values : (K, row, col) or (row, col) array_like of uint16
    scale, bias : (K,) array_like
    dtype : numpy dtype, optional
        Output dtype (float32 by default, the result's dtype).

    Returns
    -------
    (K, row, col) ndarray
    """
    q, scale, bias = _planes_scale_bias(values, scale, bias)
    if np.any(scale <= 0) or not np.all(np.isfinite(scale)):
        raise ParameterError(f"scale: every scale must be finite and > 0, got {scale.tolist()}")
    return (q / scale[:, None, None] + bias[:, None, None]).astype(dtype)


def quantize8(planes, *, lo=None, hi=None, shared_scale: bool = False) -> Quantized:
    """Quantise planes to 8 bit in the relight/OpenLIME convention.

    .. math:: t_k = \\operatorname{round}\\big(255\\,(p_k / \\mathrm{scale}_k + \\mathrm{bias}_k)\\big),
              \\quad p_k = (t_k / 255 - \\mathrm{bias}_k)\\,\\mathrm{scale}_k

    with ``scale_k = max_k - min_k`` and ``bias_k = -min_k / scale_k``.

    Parameters
    ----------
    planes : (K, row, col) or (row, col) array_like
    lo, hi : (K,) array_like or float, optional
        Per-plane range (default: the planes' own); pass the whole image's range for a block.
    shared_scale : bool, optional
        One scale for every plane (the largest range), as relight writes it; each plane then
        uses only part of the 0..255 range.

    Returns
    -------
    Quantized
        ``values`` (K, row, col) uint8, ``scale`` (K,), ``bias`` (K,).
    """
    arr = _as_planes(planes)
    lo, hi = _range(arr, lo, hi)
    span = hi - lo
    if shared_scale:
        span = np.full_like(span, span.max())
    scale = np.where(span > 0, span, 1.0)
    bias = -lo / scale
    t = _MAX8 * (arr / scale[:, None, None] + bias[:, None, None])
    t = np.clip(np.rint(t), 0.0, _MAX8).astype(np.uint8)
    return Quantized(t, scale, bias)


def dequantize8(values, scale, bias, *, dtype=np.float32) -> np.ndarray:
    """Invert :func:`quantize8`: ``coef = (t / 255 - bias_k) * scale_k``, for ``values`` (K, row, col)
    or (row, col) of uint8, with the parameters and the result of :func:`dequantize16`."""
    t, scale, bias = _planes_scale_bias(values, scale, bias)
    return ((t / _MAX8 - bias[:, None, None]) * scale[:, None, None]).astype(dtype)
