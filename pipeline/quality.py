"""Measuring the quality of a rendering against the photos (thesis §5.3, eq. 5.1, 5.2).

.. math::

    \\mathrm{MSE}_{eRTI}(O, R) = \\frac{1}{N_c N_p N_i} \\sum_i \\sum_c \\sum_{(u,v)}
                                 (O^c_i(u, v) - R^c_i(u, v))^2

``O_i`` is the photo under light ``i``, ``R_i`` the rendering for the same light. The value is in the
squared units of the inputs; tessera's workers pass both divided by the input's full scale (255 or
65535), so the MSE is in units of the full range squared and ``psnr(mse)`` uses a peak of 1.

The sum is separable over images and pixels, so :class:`MSEAccumulator` adds one image (or one block
of one image) at a time and the whole capture set never needs to be in memory.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.errors import ParameterError

__all__ = ["mse", "mse_erti", "psnr", "MSEAccumulator", "CurveMinimum", "curve_minimum", "line_sse"]


def line_sse(a: np.ndarray, b: np.ndarray, w: np.ndarray, obs: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Sum over pixels and channels of ``(obs - min((a + t_k b) w, 1))^2`` for every ``t_k``.

    The rendering of a pixel and channel along a line of parameters (:func:`pipeline.render.luminance_line`)
    is ``min((a + t b) w, 1)`` with every term >= 0, so its squared error is a quadratic in ``t`` up
    to the ``t`` where it saturates and a constant after. Binning the pixels by that ``t`` over the
    grid gives the error at every grid value from four weighted counts.

    Parameters
    ----------
    a, b : (row, col) or (channel, row, col) ndarrays, or scalars
    w : (channel, row, col) ndarray
        The colour weight (``rgb`` times the luminance scale over the full range).
    obs : (channel, row, col) ndarray
        The photo over its full range.
    t : (n,) ndarray, increasing

    Returns
    -------
    (n,) ndarray of float64
    """
    aw = np.broadcast_to(np.asarray(a) * w, w.shape).ravel()  # a, b: (row, col), per channel, or scalars
    c = np.broadcast_to(np.asarray(b) * w, w.shape).ravel()
    o = obs.ravel()
    e = o - aw
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # +inf: never saturates
        t_sat = np.where(c > 0, (1.0 - aw) / np.where(c > 0, c, 1.0), np.where(aw < 1.0, np.inf, -np.inf))
    n = len(t)
    k = np.searchsorted(t, t_sat, side="left")  # unsaturated at grid values t_j, j < k
    e2 = np.bincount(k, weights=e * e, minlength=n + 1)
    ec = np.bincount(k, weights=e * c, minlength=n + 1)
    c2 = np.bincount(k, weights=c * c, minlength=n + 1)
    sat = np.bincount(k, weights=(o - 1.0) ** 2, minlength=n + 1)

    def above(v):  # above(v)[j] = sum over k > j of v[k]: the pixels unsaturated at t_j
        return np.cumsum(v[::-1])[::-1][1:]

    return above(e2) - 2.0 * t * above(ec) + t * t * above(c2) + np.cumsum(sat)[:n]


def _pair(observed, rendered) -> tuple[np.ndarray, np.ndarray]:
    o = np.asarray(observed, dtype=np.float64)
    r = np.asarray(rendered, dtype=np.float64)
    if o.shape != r.shape:
        raise ParameterError(
            f"observed and rendered must have the same shape, got {o.shape} and {r.shape}; "
            "render every light of the capture at the capture's size"
        )
    if o.size == 0:
        raise ParameterError("observed: empty; give at least one image")
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(r))):
        raise ParameterError("observed/rendered: contain NaN or Inf")
    return o, r


def mse(observed, rendered) -> float:
    """MSE of two images (eq. 5.1): the mean over channels and pixels of the squared difference.

    Parameters
    ----------
    observed, rendered : array_like, same shape (any layout, e.g. (row, col, channel))

    Returns
    -------
    float
    """
    o, r = _pair(observed, rendered)
    return float(np.mean((o - r) ** 2))


def mse_erti(observed, rendered) -> float:
    """MSE_eRTI (eq. 5.2) of a stack of photos and the renderings for the same lights.

    Parameters
    ----------
    observed, rendered : (light, row, col, channel) array_like, same shape
        The photos ``O_i`` and renderings ``R_i`` in the same units (and the same layout).

    Returns
    -------
    float
        ``1 / (Nc Np Ni) sum (O - R)^2``.
    """
    o, r = _pair(observed, rendered)
    if o.ndim != 4:
        raise ParameterError(f"observed: expected (light, row, col, channel), got shape {o.shape}")
    return float(np.mean((o - r) ** 2))


#: the PSNR of identical images (dB): finite, and above any PSNR an image pair can measure
PSNR_CAP = 999.0


def psnr(mse_value: float, peak: float = 1.0) -> float:
    """Peak signal-to-noise ratio in dB, ``10 log10(peak^2 / mse)``, capped at :data:`PSNR_CAP` (999 dB).

    Identical images (a zero MSE) give the cap, not inf: a fixed sentinel far above any measurable
    PSNR (one 8-bit level off in one pixel of 10^7 is 118 dB), whatever the peak.
    """
    if mse_value < 0 or not np.isfinite(mse_value):
        raise ParameterError(f"mse={mse_value!r} must be a finite number >= 0")
    if mse_value == 0:
        return PSNR_CAP
    return min(float(10.0 * np.log10(peak * peak / mse_value)), PSNR_CAP)


class MSEAccumulator:
    """Running MSE_eRTI over images or blocks of images, for many parameter sets at once.

    Parameters
    ----------
    n_curves : int
        Number of renderings compared with the same photos (one per parameter set).

    Examples
    --------
    >>> acc = MSEAccumulator(2)
    >>> acc.add(0, np.zeros((2, 2, 3)), np.ones((2, 2, 3)))
    >>> acc.add(1, np.zeros((2, 2, 3)), np.zeros((2, 2, 3)))
    >>> acc.values().tolist()
    [1.0, 0.0]
    """

    def __init__(self, n_curves: int = 1):
        if n_curves < 1:
            raise ParameterError(f"n_curves={n_curves} must be >= 1")
        self.sse = np.zeros(n_curves, dtype=np.float64)
        self.count = np.zeros(n_curves, dtype=np.int64)

    def add(self, curve: int, observed, rendered) -> None:
        """Add the squared differences of one image or block of one image to curve ``curve``."""
        o, r = _pair(observed, rendered)
        d = o - r
        flat = d.ravel()
        self.sse[curve] += float(np.dot(flat, flat))
        self.count[curve] += d.size

    def values(self) -> np.ndarray:
        """The MSE of every curve, shape (n_curves,)."""
        if np.any(self.count == 0):
            raise ParameterError("MSEAccumulator: a curve has no samples; add images before reading it")
        return self.sse / self.count


@dataclass(frozen=True)
class CurveMinimum:
    """The minimum of a sampled curve.

    Attributes
    ----------
    x, y : float
        Where the smallest sample is and its value.
    index : int
    interior : bool
        True if the minimum is not at either end of the sampled range (so the curve has a real
        minimum inside the range, not just a slope running out of it).
    """

    x: float
    y: float
    index: int
    interior: bool


def curve_minimum(x, y) -> CurveMinimum:
    """Smallest sample of a curve ``y(x)`` and whether it lies inside the range.

    Parameters
    ----------
    x, y : (n,) array_like
        Sample positions (increasing) and values.

    Returns
    -------
    CurveMinimum
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1 or x.size == 0:
        raise ParameterError(f"x and y must be 1-D of the same length, got {x.shape} and {y.shape}")
    i = int(np.argmin(y))
    return CurveMinimum(float(x[i]), float(y[i]), i, 0 < i < x.size - 1)
