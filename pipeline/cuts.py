"""Cuts on the mean value (thesis §4.4): thresholds on the MV histogram give material classes.

The MV histogram has one peak per class of material. Thresholds come from the user
(``FitOptions.thresholds``) or automatically from the histogram, by multi-level Otsu (the
thresholds maximising the between-class variance, :func:`skimage.filters.threshold_multiotsu`)
or a one-dimensional Gaussian mixture fitted by EM to the binned values (thresholds where the
weighted densities of neighbouring components cross). Both work from a histogram
``(counts, edges)`` with fixed edges, so a blockwise engine adds up block histograms and gets
the same thresholds as the whole image.
"""

from __future__ import annotations

import warnings

import numpy as np

from pipeline.errors import ParameterError

__all__ = ["METHODS", "auto_thresholds", "check_thresholds", "classify", "histogram"]

METHODS = ("otsu", "gmm")
DEFAULT_BINS = 256


def histogram(values: np.ndarray, *, bins: int = DEFAULT_BINS, range: tuple[float, float] = (0.0, 1.0)):
    """Histogram of MV with fixed edges (so block histograms add up).

    Parameters
    ----------
    values : ndarray
        MV values (any shape); non-finite values are ignored, values outside ``range`` clipped in.
    bins : int
    range : (float, float)

    Returns
    -------
    counts : (bins,) int64 ndarray
    edges : (bins + 1,) float64 ndarray
    """
    v = np.asarray(values).ravel()
    if v.size and not (np.isfinite(v).all() and v.min() >= range[0] and v.max() <= range[1]):
        v = np.clip(v[np.isfinite(v)], range[0], range[1])  # only then a copy: MV is finite and in [0, 1]
    counts, edges = np.histogram(v, bins=bins, range=range)
    return counts.astype(np.int64), edges


def check_thresholds(thresholds) -> tuple[float, ...]:
    """Validate user thresholds: finite, strictly increasing; returns them as a tuple."""
    t = tuple(float(x) for x in thresholds)
    if not all(np.isfinite(t)):
        raise ParameterError(f"thresholds={list(t)}: every threshold must be a finite number")
    if any(b <= a for a, b in zip(t, t[1:])):
        raise ParameterError(f"thresholds={list(t)} must be strictly increasing, e.g. 0.15 0.44")
    return t


def classify(mean: np.ndarray, thresholds) -> np.ndarray:
    """Material class per pixel: the number of thresholds at or below its MV.

    Parameters
    ----------
    mean : ndarray (any shape)
    thresholds : sequence of float, increasing (n - 1 values for n classes)

    Returns
    -------
    classes : uint8 ndarray, same shape, values 0..len(thresholds)
    """
    t = check_thresholds(thresholds)
    if len(t) > 254:
        raise ParameterError(f"{len(t)} thresholds: at most 254 (classes are uint8)")
    m = np.nan_to_num(np.asarray(mean, dtype=np.float64), nan=0.0)
    return np.searchsorted(np.asarray(t), m, side="right").astype(np.uint8)


def _otsu(counts, centres, n):
    from skimage.filters import threshold_multiotsu  # lazy: skimage.filters, loaded when _otsu() runs, not at every command's start

    return list(threshold_multiotsu(classes=n, hist=(counts, centres)))


def _gmm(counts, centres, n, iters=200):
    w = counts.astype(np.float64)
    tot = w.sum()
    cdf = np.cumsum(w) / tot
    # initial means at quantiles, a common width, equal weights
    q = (np.arange(n) + 0.5) / n
    mu = centres[np.minimum(np.searchsorted(cdf, q), len(centres) - 1)].astype(np.float64)
    width = centres[-1] - centres[0]
    sd = np.full(n, max(width / (2 * n), 1e-6))
    pi = np.full(n, 1.0 / n)
    floor = max((centres[1] - centres[0]) if len(centres) > 1 else 1e-3, 1e-6) / 2
    for _ in range(iters):
        dens = pi * np.exp(-0.5 * ((centres[:, None] - mu) / sd) ** 2) / sd
        resp = dens / np.maximum(dens.sum(axis=1, keepdims=True), 1e-300)
        nk = (w[:, None] * resp).sum(axis=0)
        nk = np.maximum(nk, 1e-12)
        mu_new = (w[:, None] * resp * centres[:, None]).sum(axis=0) / nk
        sd = np.sqrt((w[:, None] * resp * (centres[:, None] - mu_new) ** 2).sum(axis=0) / nk)
        sd = np.maximum(sd, floor)
        pi = nk / nk.sum()
        if np.allclose(mu_new, mu, atol=1e-9):
            mu = mu_new
            break
        mu = mu_new
    order = np.argsort(mu)
    mu, sd, pi = mu[order], sd[order], pi[order]
    grid = np.linspace(centres[0], centres[-1], 4096)
    dens = pi * np.exp(-0.5 * ((grid[:, None] - mu) / sd) ** 2) / sd
    out = []
    for k in range(n - 1):
        sel = (grid >= mu[k]) & (grid <= mu[k + 1])
        if not np.any(sel):
            out.append(0.5 * (mu[k] + mu[k + 1]))
            continue
        g = grid[sel]
        d = dens[sel, k] - dens[sel, k + 1]
        cross = np.flatnonzero(np.diff(np.sign(d)) != 0)
        out.append(float(g[cross[0]]) if cross.size else float(0.5 * (mu[k] + mu[k + 1])))
    return out


def auto_thresholds(hist_or_values, n_classes: int = 3, *, method: str = "otsu", bins: int = DEFAULT_BINS):
    """Automatic MV thresholds.

    Parameters
    ----------
    hist_or_values : (counts, edges) tuple or ndarray
        A histogram from :func:`histogram` (possibly summed over blocks) or the MV values.
    n_classes : int >= 1
        Number of material classes; ``n_classes - 1`` thresholds are returned.
    method : {'otsu', 'gmm'}
    bins : int
        Bins used when values are given.

    Returns
    -------
    tuple of float
        Increasing thresholds. Where the histogram has fewer distinct occupied bins than
        classes, the thresholds are the quantiles of the histogram (with a warning).
    """
    if method not in METHODS:
        raise ParameterError(f"threshold method={method!r}: use one of {', '.join(METHODS)}")
    if not (isinstance(n_classes, (int, np.integer)) and 1 <= n_classes <= 255):
        raise ParameterError(f"n_classes={n_classes!r} must be an integer from 1 to 255")
    if isinstance(hist_or_values, tuple) and len(hist_or_values) == 2:
        counts, edges = (np.asarray(a) for a in hist_or_values)
        if edges.shape != (counts.shape[0] + 1,):
            raise ParameterError(
                f"histogram: {counts.shape[0]} counts need {counts.shape[0] + 1} edges, got {edges.shape[0]}"
            )
    else:
        counts, edges = histogram(hist_or_values, bins=bins)
    if n_classes == 1:
        return ()
    if counts.sum() <= 0:
        raise ParameterError("histogram is empty: no finite mean values to choose thresholds from")
    centres = 0.5 * (edges[:-1] + edges[1:])
    occupied = int(np.count_nonzero(counts))
    out = None
    if occupied > n_classes:
        try:
            out = _otsu(counts, centres, n_classes) if method == "otsu" else _gmm(counts, centres, n_classes)
        except (ValueError, RuntimeError):
            out = None
    if out is None or len(out) != n_classes - 1 or any(b <= a for a, b in zip(out, out[1:])):
        warnings.warn(
            f"{method} thresholds need more than {n_classes} occupied histogram bins (found "
            f"{occupied}); using quantiles instead",
            stacklevel=2,
        )
        cdf = np.cumsum(counts) / counts.sum()
        q = np.arange(1, n_classes) / n_classes
        out = list(edges[1:][np.minimum(np.searchsorted(cdf, q), len(counts) - 1)])
        out = np.maximum.accumulate(np.asarray(out)) + np.arange(len(out)) * 1e-9
        # the last edge is 1.0: keep the cuts inside (0, 1), still increasing (FitOptions checks that)
        out = list(np.minimum(out, 1.0 - 1e-9 * np.arange(len(out), 0, -1)))
    return tuple(float(x) for x in out)
