"""Gloss coefficients and per-pixel statistics (thesis §4.3 eq. 4.4, 4.5; §4.4 eq. 4.6, 4.7).

.. math::

    G_2 = \\frac{1}{n} \\sum_{i \\in V} (f_{matte}(l_i) - L_i)^2, \\qquad
    G_3 = \\frac{1}{n} \\sum_{i \\in V} |f_{matte}(l_i) - L_i|^3

with ``V`` the pixel's valid samples and ``n = |V|`` (the normalisation the thesis leaves open:
the mean over the valid samples). The residuals are formed explicitly, ``r = A p - L``, and then
squared: no running sums ``sum L^2 - 2 sum L f + sum f^2``, which cancel catastrophically in
float32 where the fit is good.
"""

from __future__ import annotations

import numpy as np

__all__ = ["gloss", "mean_variance"]


def gloss(residual: np.ndarray, valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """G2 and G3 from the residuals of the matte fit.

    Parameters
    ----------
    residual : (pixel, light) ndarray
        ``f_matte(l_i) - L_i``.
    valid : (pixel, light) bool ndarray, optional
        Samples that count; None: all.

    Returns
    -------
    g2, g3 : (pixel,) ndarray
        0 where a pixel has no valid sample.
    """
    r = np.abs(residual)
    if valid is None or valid.all():
        den = r.dtype.type(max(r.shape[1], 1))
    else:
        r = np.where(valid, r, r.dtype.type(0))
        den = np.maximum(valid.sum(axis=1), 1).astype(r.dtype)
    # row-wise sums of r^2 and |r|^3 without (pixel, light) temporaries
    g2 = np.einsum("ij,ij->i", r, r) / den
    g3 = np.einsum("ij,ij,ij->i", r, r, r) / den
    return g2, g3


def mean_variance(L: np.ndarray, valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Mean value MV (eq. 4.6) and variance (eq. 4.7) of the luminance over the lights.

    Two passes (mean first, then the mean squared deviation), normalised by the number of
    samples counted (``1/N`` as the thesis, not ``1/(N-1)``).

    Parameters
    ----------
    L : (pixel, light) ndarray
    valid : (pixel, light) bool ndarray, optional
        Samples that count (for example the finite ones); None: all.

    Returns
    -------
    mean, variance : (pixel,) ndarray
    """
    if valid is None or valid.all():
        mean = L.mean(axis=1)
        d = L - mean[:, None]
        return mean, np.einsum("ij,ij->i", d, d) / L.dtype.type(max(L.shape[1], 1))
    n = np.maximum(valid.sum(axis=1), 1).astype(L.dtype)
    Lv = np.where(valid, L, 0.0)
    mean = Lv.sum(axis=1) / n
    d = np.where(valid, L - mean[:, None], L.dtype.type(0))
    var = np.einsum("ij,ij->i", d, d) / n
    return mean, var
