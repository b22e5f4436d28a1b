"""The fused per-pixel kernel of :func:`pipeline.fit.fit_block` for its common case.

Where the lights are shared (an ``.lp``, not near lights), the solver has a shared pseudo-inverse
(``necf``, ``qr``, ``svd``) and a pixel has every sample valid (integer input, none saturated,
none below the shadow floor, every luminance > 0, and the first photometric-stereo fit puts no
sample in attached shadow), every layer of the pixel is a fixed sequence of small dot products:
``p = X L`` with the factorised pseudo-inverse ``X`` (the one :func:`pipeline.solvers.solve`
uses), the residuals, G2/G3, MV and variance, the colour (brightest image, or the gamma rule
where gloss is detected, §4.3) and ``b = X_ps lin`` for the normal. numpy does each as a pass
over ``(pixel, light)`` arrays (about 30 of them, each a temporary); here it is one pass over a
pixel's samples in cache. The pixels it does not take (``todo``) go through the numpy path of
``fit_block`` unchanged, so every rule of the fit (masks, fallbacks, flags) has one definition.

The arithmetic is the numpy path's, summed in float64 in a different order: the layers agree to
rounding (tests/pipeline/test_fastfit.py compares both on every case, 1e-9 in float64).
"""

from __future__ import annotations

import numpy as np

try:  # numba is a dependency; the numpy path stays the definition and the fallback
    import numba
except ImportError:  # pragma: no cover - exercised only without numba installed
    numba = None

__all__ = ["available", "fused_fit"]


def available() -> bool:
    """Whether the fused kernel can run here (numba importable)."""
    return numba is not None


def _jit(fn):
    # compiled on first use, cached on disk (__pycache__) for the next processes
    if numba is None:  # pragma: no cover
        return fn
    return numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract", "nsz"})(fn)


@_jit
def _ps(lin, Xps, lights, nrm, nfb, p):
    """``b = X_ps lin``; False if a sample is in attached shadow (``b . l <= 0``), else the unit
    normal (``(0, 0, 1)`` and ``nfb`` where ``|b| = 0`` or ``b_z <= 0``, as ps_normals)."""
    N = lin.shape[0]
    b0 = 0.0
    b1 = 0.0
    b2 = 0.0
    for i in range(N):
        b0 += Xps[0, i] * lin[i]
        b1 += Xps[1, i] * lin[i]
        b2 += Xps[2, i] * lin[i]
    for i in range(N):
        if not b0 * lights[i, 0] + b1 * lights[i, 1] + b2 * lights[i, 2] > 0.0:
            return False
    rho = np.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    if rho > 0.0 and b2 > 0.0:
        nrm[0, p] = b0 / rho
        nrm[1, p] = b1 / rho
        nrm[2, p] = b2 / rho
    else:
        nrm[0, p] = 0.0
        nrm[1, p] = 0.0
        nrm[2, p] = 1.0
        nfb[p] = True
    return True


@_jit
def _kernel(raw, scale, sat_level, shadow_floor, X, A, lut, Xps, lights, do_ps, gamma, gloss_detect, glossy_ok,
            thresholds, class_glossy, use_classes, coef, rgb, g2, g3, mean, var, nrm, nfb, todo):
    N, P, ch = raw.shape
    K = X.shape[0]
    L = np.empty(N)
    lin = np.empty(N)
    r = np.empty(N)
    inv_ch = 1.0 / ch
    for p in range(P):
        # luminance, saturation, linear values
        ok = True
        imax = 0
        lmax = -1.0
        for i in range(N):
            s = 0.0
            top = 0.0
            for c in range(ch):
                v = float(raw[i, p, c])
                s += v
                if v > top:
                    top = v
            if top >= sat_level:
                ok = False
                break
            li = s * inv_ch / scale
            if not (li > 0.0 and li >= shadow_floor):
                ok = False
                break
            L[i] = li
            if li > lmax:
                lmax = li
                imax = i
            if lut.shape[0] > 0:
                t = 0.0
                for c in range(ch):
                    t += lut[raw[i, p, c]]
                lin[i] = t * inv_ch
            else:
                lin[i] = li
        if not ok:
            todo[p] = True
            continue
        # photometric stereo first: a sample in attached shadow sends the pixel to the numpy path
        if do_ps and not _ps(lin, Xps, lights, nrm, nfb, p):
            todo[p] = True
            continue
        # the matte fit and its residuals
        for k in range(K):
            acc = 0.0
            for i in range(N):
                acc += X[k, i] * L[i]
            coef[k, p] = acc
        s2 = 0.0
        s3 = 0.0
        for i in range(N):
            f = 0.0
            for k in range(K):
                f += A[i, k] * coef[k, p]
            d = f - L[i]
            r[i] = d
            a = abs(d)
            s2 += a * a
            s3 += a * a * a
        g2[p] = s2 / N
        g3[p] = s3 / N
        mu = 0.0
        for i in range(N):
            mu += L[i]
        mu /= N
        sv = 0.0
        for i in range(N):
            d = L[i] - mu
            sv += d * d
        mean[p] = mu
        var[p] = sv / N
        # colour: the brightest image; the gamma rule where gloss is detected in a glossy class
        glossy = glossy_ok
        if use_classes:
            cls = 0
            for t in range(thresholds.shape[0]):
                if thresholds[t] <= mu:
                    cls += 1
            glossy = class_glossy[cls]
        idx = imax
        if glossy and -r[imax] > gloss_detect * L[imax]:
            target = gamma * lmax
            best = np.inf
            for i in range(N):
                d = abs(L[i] - target)
                if d < best:
                    best = d
                    idx = i
        m = 0.0
        for c in range(ch):
            m += float(raw[idx, p, c])
        m *= inv_ch
        if ch == 1:
            rgb[0, p] = 1.0
            rgb[1, p] = 1.0
            rgb[2, p] = 1.0
        else:
            for c in range(3):
                rgb[c, p] = float(raw[idx, p, c]) / m


def fused_fit(raw, *, scale, sat_level, shadow_floor, X, A, lut, Xps, lights, do_ps, gamma, gloss_detect,
              glossy_all, thresholds, gloss_classes, n_classes):
    """Fit the pixels the fused kernel can take.

    Parameters
    ----------
    raw : (light, pixel, channel) uint8/uint16 ndarray
        The block's samples as stored (a reshaped view of the stack; pixels adjacent in memory,
        so a pixel's 48 samples are read from 48 cache lines that the next pixels reuse).
    scale : float
        Luminance scale.
    sat_level : float
        A sample with a channel at or above it is saturated.
    shadow_floor : float
        A sample with a lower luminance is shadowed.
    X : (K, light) ndarray
        Pseudo-inverse of the (conditioned) design matrix, as :func:`pipeline.solvers.pseudo_inverse`.
    A : (light, K) ndarray
        Design matrix.
    lut : (2**bits,) float64 ndarray or None
        sRGB decoding table of the photometric-stereo values; None: linear input (PS on L).
    Xps : (3, light) ndarray
        Pseudo-inverse of the light directions.
    lights : (light, 3) ndarray
    do_ps : bool
        Photometric-stereo normals (else ``normals`` is left to the caller).
    gamma, gloss_detect : float
        As :class:`pipeline.fit.FitOptions`.
    glossy_all : bool
        Without thresholds: whether every pixel belongs to a glossy class.
    thresholds : tuple of float or None
        MV thresholds; with ``gloss_classes`` they decide which pixels may be glossy.
    gloss_classes : tuple of int or None
    n_classes : int

    Returns
    -------
    dict of float64 arrays ``coefficients`` (K, P), ``rgb`` (3, P), ``g2``, ``g3``, ``mean``,
    ``variance`` (P,), ``normals`` (3, P); ``normal_fallback`` and ``todo`` (P,) bool: the pixels
    left to the numpy path (their layers here are undefined).
    """
    N, P, ch = raw.shape
    K = X.shape[0]
    f64 = np.float64
    out = {
        "coefficients": np.zeros((K, P), f64), "rgb": np.ones((3, P), f64), "g2": np.zeros(P, f64),
        "g3": np.zeros(P, f64), "mean": np.zeros(P, f64), "variance": np.zeros(P, f64),
        "normals": np.zeros((3, P), f64),
    }
    nfb = np.zeros(P, dtype=np.bool_)
    todo = np.zeros(P, dtype=np.bool_)
    use_classes = thresholds is not None and gloss_classes is not None
    thr = np.asarray(thresholds if thresholds is not None else (), dtype=f64)
    class_glossy = np.zeros(max(n_classes, len(thr) + 1), dtype=np.bool_)
    if gloss_classes is not None:
        for c in gloss_classes:
            if 0 <= c < class_glossy.size:
                class_glossy[c] = True
    lut = np.zeros(0, f64) if lut is None else np.asarray(lut, dtype=f64)
    _kernel(
        raw, float(scale), float(sat_level), float(shadow_floor), np.ascontiguousarray(X, f64),
        np.ascontiguousarray(A, f64), lut, np.ascontiguousarray(Xps, f64), np.ascontiguousarray(lights, f64),
        bool(do_ps), float(gamma), float(gloss_detect),
        bool(glossy_all), thr, class_glossy, bool(use_classes), out["coefficients"], out["rgb"], out["g2"], out["g3"],
        out["mean"], out["variance"], out["normals"], nfb, todo,
    )
    out["normal_fallback"] = nfb
    out["todo"] = todo
    return out
