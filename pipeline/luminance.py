"""Luminance and light-independent colour (thesis §2.5.1 eq. 2.33, §4.2, §4.3).

Per pixel and light the mean channel ``m_i = mean_c a^c_i``; one global scale, the largest ``m``
over all pixels and lights, makes the luminance ``L_i = m_i / scale`` lie in [0, 1]. The colour
``rgb`` satisfies ``a^c_i / scale = L_i rgb_c`` at the image it is taken from, so ``mean_c rgb = 1``.
It comes from the image where ``L`` is largest; for glossy pixels (whose maximum shows the light's
own colour) from the image whose ``L`` is nearest ``gamma * max L`` (§4.3).
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import FitError, ParameterError

__all__ = ["global_scale", "linear_to_srgb", "luminance", "mean_channel", "pixel_colour", "srgb_to_linear"]


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """Decode sRGB-encoded values in [0, 1] to linear light (IEC 61966-2-1).

    Parameters
    ----------
    x : ndarray
        Encoded values, nominally in [0, 1] (values outside are clipped).

    Returns
    -------
    ndarray of the same shape and float dtype.
    """
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Encode linear light in [0, 1] with the sRGB transfer curve (IEC 61966-2-1); the inverse of
    :func:`srgb_to_linear`. Values outside [0, 1] are clipped (a display shows no more)."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def mean_channel(stack: np.ndarray, *, dtype=np.float64) -> np.ndarray:
    """Mean over the channels of a stack.

    Parameters
    ----------
    stack : (light, row, col, channel) array_like
        Any numeric dtype; channel 1 or 3.
    dtype : float dtype of the result.

    Returns
    -------
    m : (light, row, col) ndarray
    """
    s = np.asarray(stack)
    if s.ndim != 4:
        raise FitError(f"stack must have shape (light, row, col, channel); got {s.shape}")
    # channel plane by channel plane, summed in ``dtype`` as ``astype(dtype).mean(-1)`` sums them
    # (the same numbers), 4-5x faster: numpy reduces a 3-long last axis element by element
    m = s[..., 0].astype(dtype)
    for c in range(1, s.shape[-1]):
        np.add(m, s[..., c], out=m, dtype=dtype)
    if s.shape[-1] > 1:
        m /= dtype(s.shape[-1])
    return m


def global_scale(stack: np.ndarray) -> float:
    """The luminance scale: the largest mean-channel value over all pixels and lights.

    Parameters
    ----------
    stack : (light, row, col, channel) array_like
        The whole capture set (or a block of it; the global scale is the maximum of the blocks').

    Returns
    -------
    float
        ``max m > 0``; NaN and Inf samples are ignored.

    Raises
    ------
    FitError
        If every sample is black (or not finite): no scale can make ``L`` span [0, 1].
    """
    m = mean_channel(stack)
    m = np.where(np.isfinite(m), m, 0.0)
    top = float(m.max()) if m.size else 0.0
    if not top > 0:
        raise FitError(
            "every image of the capture set is black (largest mean-channel value 0); "
            "check the exposure and the image files"
        )
    return top


def max_mean_channel(values: np.ndarray, *, compiled: bool = True) -> float:
    """Largest mean-over-channels value of ``(..., channel)`` 8/16-bit samples, exactly.

    The number :func:`global_scale` gives, from the integer channel sums (exact) divided once by
    the channel count, in one pass over the samples: numba's when ``compiled`` (and available),
    else numpy's, channel by channel (a reduction over a length-3 last axis is ~6x slower).
    """
    values = np.asarray(values)
    if values.size == 0:
        return 0.0
    if compiled:
        from pipeline import fastfit  # lazy: pipeline.fastfit, loaded when max_mean_channel() runs, not at every command's start

        if fastfit.available():
            return fastfit.max_channel_sum(values) / values.shape[-1]
    total = values[..., 0].astype(np.int32)
    for ch in range(1, values.shape[-1]):
        total += values[..., ch]
    return int(total.max()) / values.shape[-1]


def luminance(stack: np.ndarray, scale: float, *, dtype=np.float64) -> np.ndarray:
    """``L = mean_c(a) / scale``.

    Parameters
    ----------
    stack : (light, row, col, channel) array_like
    scale : float
        The global scale from :func:`global_scale` (> 0).
    dtype : float dtype of the result.

    Returns
    -------
    L : (light, row, col) ndarray
    """
    if not (np.isfinite(scale) and scale > 0):
        raise ParameterError(f"scale={scale!r} must be a finite number > 0 (see global_scale)")
    return mean_channel(stack, dtype=dtype) / dtype(scale)


def pixel_colour(
    values: np.ndarray,
    L: np.ndarray,
    *,
    valid: np.ndarray | None = None,
    glossy: np.ndarray | None = None,
    gamma: float = 0.7,
    dtype=np.float64,
) -> tuple[np.ndarray, np.ndarray]:
    """Light-independent colour per pixel.

    Parameters
    ----------
    values : (pixel, light, channel) ndarray
        Channel values (any positive units; only ratios matter); pixel-major, the layout
        :func:`pipeline.fit.fit_block` works in.
    L : (pixel, light) ndarray
        Luminance.
    valid : (pixel, light) bool ndarray, optional
        Samples allowed as the colour source (not saturated, finite). A pixel with no valid sample
        uses all of them.
    glossy : (pixel,) bool ndarray, optional
        Pixels that take the colour from the image with ``L`` nearest ``gamma * max L``.
    gamma : float in (0, 1]
    dtype : float dtype of the result.

    Returns
    -------
    rgb : (3, pixel) ndarray
        ``a_c / m`` at the chosen image, so ``mean_c rgb = 1``; grey input gives ones.
    fallback : (pixel,) bool ndarray
        The chosen sample was black: ``rgb = (1, 1, 1)``.
    """
    if not (0 < gamma <= 1):
        raise ParameterError(f"gamma={gamma!r} must be in (0, 1]")
    p, n, ch = values.shape
    if valid is None:
        Lv = L
        valid = None
    else:
        none = ~np.any(valid, axis=1)
        if np.any(none):  # no valid sample: use them all
            valid = valid | none[:, None]
        Lv = np.where(valid, L, -np.inf)
    imax = np.argmax(Lv, axis=1)
    rows = np.arange(p)
    idx = imax
    if glossy is not None and np.any(glossy):
        g = np.flatnonzero(glossy)
        target = gamma * Lv[g, imax[g]]
        dist = L[g] - target[:, None]
        np.abs(dist, out=dist)
        if valid is not None:
            dist[~valid[g]] = np.inf
        idx = imax.copy()
        idx[g] = np.argmin(dist, axis=1)
    a = values[rows, idx, :].astype(dtype)  # (pixel, channel)
    m = a.mean(axis=1)
    ok = np.isfinite(m) & (m > 0)
    if ch == 1:
        return np.ones((3, p), dtype=dtype), ~ok
    rgb = np.where(ok[:, None], a / np.where(ok, m, 1.0)[:, None], 1.0).T
    return np.ascontiguousarray(rgb, dtype=dtype), ~ok
