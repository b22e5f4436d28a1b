"""The fused per-pixel kernel of :func:`pipeline.fit.fit_block` for its common case.

Where the lights are shared (an ``.lp``, not near lights), the solver has a shared pseudo-inverse
(``necf``, ``qr``, ``svd``) and a pixel has every sample valid (integer input, none saturated,
none below the shadow floor, every luminance > 0), every layer of the pixel is a fixed sequence
of small dot products:
``p = X L`` with the factorised pseudo-inverse ``X`` (the one :func:`pipeline.solvers.solve`
uses), the residuals, G2/G3, MV and variance, the colour (brightest image, or the gamma rule
where gloss is detected, §4.3) and ``b = X_ps lin`` for the normal; where that first fit puts a
sample in attached shadow, the normal is refitted without it (the 3 x 3 normal equations of the
lights left, in float64, where they are well-conditioned and the solver adds no ridge; else by
the numpy path, ``ps_todo``). numpy does each as a pass
over ``(pixel, light)`` arrays (about 30 of them, each a temporary); here it is one pass over
tiles of :data:`TILE` pixels whose luminances stay in cache, each step a loop over the tile's
pixels that compiles to SIMD. The pixels it does not take (``todo``) go through the numpy path of ``fit_block``
unchanged, so every rule of the fit (masks, fallbacks, flags) has one definition.

The numba kernel ``_kernel`` stays one long function: its steps share the tile's luminances and
running sums in registers and cache, and splitting it into calls would cost speed.

The arithmetic is the numpy path's, in the fit's working precision (float32 by default, float64
on request; the samples are decoded to float64 first), summed in a different order (per pixel,
over the lights in order): the layers agree to rounding (tests/pipeline/test_fastfit.py compares
both on every case: 1e-9 in float64, float32's rounding in float32).
"""

from __future__ import annotations

import numpy as np

try:  # numba is a dependency; the numpy path stays the definition and the fallback
    import numba
except ImportError:  # pragma: no cover - exercised only without numba installed
    numba = None

__all__ = ["available", "fused_fit", "jit", "matmul_into", "max_channel_sum", "readonly"]


def available() -> bool:
    """Whether the fused kernel can run here (numba importable)."""
    return numba is not None


def jit(fn):
    # compiled on first use, cached on disk (__pycache__) for the next processes
    if numba is None:  # pragma: no cover
        return fn
    return numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"reassoc", "contract", "nsz"})(fn)


@jit
def matmul_into(a, b, out):
    """``out = a @ b`` for a few rows of ``a`` and a tile's columns of ``b``: each row of ``out`` a
    sum over ``a``'s columns in order, the loop over the tile's columns innermost (SIMD). For
    these shapes ((3-9, 48-144) x (48-144, 256)) it is faster than BLAS, whose blocking is made for
    large matrices (BENCHMARKS.md, peer)."""
    for k in range(a.shape[0]):
        for t in range(b.shape[1]):
            out[k, t] = 0.0
        for i in range(a.shape[1]):
            e = a[k, i]
            for t in range(b.shape[1]):
                out[k, t] += e * b[i, t]


#: pixels fitted together: every light's samples of a tile are a short contiguous run, each step over
#: the lights is a loop over the tile's pixels that the compiler vectorises (SIMD), and the products
#: with the pseudo-inverses are small matrix products (:func:`matmul_into`). 256 pixels x 48 lights x 4 bytes = 48 kB
#: per (light, pixel) array in float32, in L2.
TILE = 256


@jit
def cholesky_solve(G, r, n, x, min_pivot):
    """Solve ``G x = r`` for the symmetric ``n`` x ``n`` system in the lower triangle of ``G``
    (float64; ``G`` is overwritten by its Cholesky factor; ``x`` may be ``r``). False (``x``
    undefined) where a pivot is not positive or is below ``min_pivot`` of the largest (with a system
    scaled to a unit diagonal the pivots bound its condition number)."""
    for j in range(n):
        if not G[j, j] > 0.0:
            return False
    big = 0.0
    small = np.inf
    for j in range(n):
        s = G[j, j]
        for k in range(j):
            s -= G[j, k] * G[j, k]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        big = max(big, d)
        small = min(small, d)
        G[j, j] = d
        for i in range(j + 1, n):
            t = G[i, j]
            for k in range(j):
                t -= G[i, k] * G[j, k]
            G[i, j] = t / d
    if not small > min_pivot * big:
        return False
    for i in range(n):  # forward: C y = r
        t = r[i]
        for k in range(i):
            t -= G[i, k] * x[k]
        x[i] = t / G[i, i]
    for i in range(n - 1, -1, -1):  # backward: C^T x = y
        t = x[i]
        for k in range(i + 1, n):
            t -= G[k, i] * x[k]
        x[i] = t / G[i, i]
    return True


@jit
def set_unit_normal(nrm, nfb, p, b0, b1, b2):
    """Pixel ``p``'s normal: ``b`` made unit into ``nrm[:, p]``; (0, 0, 1) with ``nfb[p]`` set where
    ``b`` is zero or faces away from the camera."""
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


@jit
def class_is_glossy(thresholds, class_glossy, mu):
    """Whether the material class of a pixel of mean value ``mu`` (its index: the thresholds at or
    below ``mu``) is one where the colour's gamma rule applies."""
    cls = 0
    for j in range(thresholds.shape[0]):
        if thresholds[j] <= mu:
            cls += 1
    return class_glossy[cls]


@jit
def _kernel(raw, ch, scale, sat_level, shadow_floor, X, A, lut, Xps, lights, do_ps, ps_refit, gamma, gloss_detect,
            glossy_ok, thresholds, class_glossy, use_classes, coef, rgb, g2, g3, mean, var, nrm, nfb, todo, ps_todo,
            refitted):
    N = raw.shape[0]
    P = raw.shape[1] // ch
    K = X.shape[0]
    T = TILE
    L = np.empty((N, T), X.dtype)
    lin = np.empty((N, T), X.dtype)
    ck = np.empty((K, T), X.dtype)
    F = np.empty((N, T), X.dtype)
    bad = np.empty(T, dtype=np.bool_)
    shade = np.empty(T, dtype=np.bool_)
    lmax = np.empty(T, X.dtype)
    imax = np.empty(T, dtype=np.int64)
    b = np.empty((3, T), X.dtype)
    s2 = np.empty(T, X.dtype)
    lum = np.empty(T, X.dtype)
    top = np.empty(T, X.dtype)
    s3 = np.empty(T, X.dtype)
    mu = np.empty(T, X.dtype)
    sv = np.empty(T, X.dtype)
    inv_ch = 1.0 / ch
    to_l = inv_ch / scale  # one product per sample, not a division
    has_lut = lut.shape[0] > 0
    for p0 in range(0, P, T):
        n = min(T, P - p0)
        for t in range(n):
            bad[t] = False
            shade[t] = False
            lmax[t] = -1.0
            imax[t] = 0
        # luminance, saturation, shadow and the linear values, light by light (the channel
        # loops are written out: the loop over the tile's pixels is then the innermost one; the
        # samples are read from one contiguous run per light, and summed as integers)
        for i in range(N):
            row = raw[i, p0 * ch : (p0 + n) * ch]  # this light's samples of the tile, channels interleaved
            if ch == 3:
                for t in range(n):
                    a0 = np.int32(row[3 * t])
                    a1 = np.int32(row[3 * t + 1])
                    a2 = np.int32(row[3 * t + 2])
                    lum[t] = float(a0 + a1 + a2) * to_l
                    top[t] = float(max(max(a0, a1), a2))
            else:
                for t in range(n):
                    v0 = float(row[t])
                    lum[t] = v0 * to_l
                    top[t] = v0
            for t in range(n):
                li = lum[t]
                bad[t] |= (top[t] >= sat_level) | (not (li > 0.0)) | (li < shadow_floor)
                L[i, t] = li
                gt = li > lmax[t]
                lmax[t] = li if gt else lmax[t]
                imax[t] = i if gt else imax[t]
            if has_lut:
                if ch == 3:
                    for t in range(n):
                        lin[i, t] = (lut[row[3 * t]] + lut[row[3 * t + 1]] + lut[row[3 * t + 2]]) * inv_ch
                else:
                    for t in range(n):
                        lin[i, t] = lut[row[t]] * inv_ch
        if n < T:  # the last tile: the missing pixels' samples are zeros (their results are not kept)
            for i in range(N):
                for t in range(n, T):
                    L[i, t] = 0.0
                    lin[i, t] = 0.0
        # photometric stereo first: a pixel the first fit puts a sample of in attached shadow gets
        # its normal from the numpy path (refitted without those samples), the rest from here
        if do_ps:
            matmul_into(Xps, lin if has_lut else L, b)
            for i in range(N):
                l0 = lights[i, 0]
                l1 = lights[i, 1]
                l2 = lights[i, 2]
                for t in range(n):
                    shade[t] |= not (b[0, t] * l0 + b[1, t] * l1 + b[2, t] * l2 > 0.0)
        # the matte fit (products of small matrices) and its residuals
        matmul_into(X, L, ck)
        np.dot(A, ck, F)
        for t in range(n):
            s2[t] = 0.0
            s3[t] = 0.0
            mu[t] = 0.0
            sv[t] = 0.0
        for i in range(N):
            for t in range(n):
                a = abs(F[i, t] - L[i, t])
                s2[t] += a * a
                s3[t] += a * a * a
                mu[t] += L[i, t]
        for t in range(n):
            mu[t] /= N
        for i in range(N):
            for t in range(n):
                d = L[i, t] - mu[t]
                sv[t] += d * d
        # per pixel: the outputs, the normal and the colour
        for t in range(n):
            p = p0 + t
            if bad[t]:
                todo[p] = True
                continue
            for k in range(K):
                coef[k, p] = ck[k, t]
            g2[p] = s2[t] / N
            g3[p] = s3[t] / N
            mean[p] = mu[t]
            var[p] = sv[t] / N
            if do_ps:
                n0 = b[0, t]
                n1 = b[1, t]
                n2 = b[2, t]
                taken = True
                if shade[t]:
                    # refit without the samples the first fit puts in attached shadow where that is
                    # plain least squares on a well-conditioned system; else the numpy path's
                    taken = ps_refit
                    if taken:
                        taken, n0, n1, n2 = _ps_refit(lin if has_lut else L, t, lights, n0, n1, n2)
                    refitted[p] = taken
                    ps_todo[p] = not taken
                if taken:
                    set_unit_normal(nrm, nfb, p, n0, n1, n2)
            # colour: the brightest image; the gamma rule where gloss is detected in a glossy class
            glossy = class_is_glossy(thresholds, class_glossy, mu[t]) if use_classes else glossy_ok
            im = imax[t]
            idx = im
            if glossy:
                f = 0.0
                for k in range(K):
                    f += A[im, k] * ck[k, t]
                if -(f - L[im, t]) > gloss_detect * L[im, t]:
                    target = gamma * lmax[t]
                    best = np.inf
                    for i in range(N):
                        d = abs(L[i, t] - target)
                        if d < best:
                            best = d
                            idx = i
            m = 0.0
            for c in range(ch):
                m += float(raw[idx, p * ch + c])
            m *= inv_ch
            if ch == 1:
                rgb[0, p] = 1.0
                rgb[1, p] = 1.0
                rgb[2, p] = 1.0
            else:
                for c in range(3):
                    rgb[c, p] = float(raw[idx, p * ch + c]) / m


#: largest condition number of the refit's 3 x 3 normal equations the kernel solves itself (that
#: of the light directions kept is its square root): above it the numpy path's QR solves it
REFIT_MAX_CONDITION = 1e4


@jit
def _ps_refit(values, t, lights, b0, b1, b2):
    """Photometric stereo of pixel ``t`` again, without the lights ``(b0, b1, b2)`` puts in
    attached shadow (``b . l <= 0``): the least-squares ``b`` over the others, from the normal
    equations in float64 (Cholesky). Returns ``(taken, b0, b1, b2)``: fewer than 3 lights left keep
    the first fit (as the numpy path does); an ill-conditioned system is not taken."""
    g00 = g01 = g02 = g11 = g12 = g22 = 0.0
    r0 = r1 = r2 = 0.0
    cnt = 0
    for i in range(values.shape[0]):
        if b0 * lights[i, 0] + b1 * lights[i, 1] + b2 * lights[i, 2] > 0.0:  # as the shade test: not shaded
            l0 = float(lights[i, 0])
            l1 = float(lights[i, 1])
            l2 = float(lights[i, 2])
            v = float(values[i, t])
            g00 += l0 * l0
            g01 += l0 * l1
            g02 += l0 * l2
            g11 += l1 * l1
            g12 += l1 * l2
            g22 += l2 * l2
            r0 += l0 * v
            r1 += l1 * v
            r2 += l2 * v
            cnt += 1
    if cnt < 3:
        return True, float(b0), float(b1), float(b2)
    # Cholesky G = C C^T; the pivots bound the condition number from below
    top = max(g00, max(g11, g22))
    if not g00 > 0.0:
        return False, float(b0), float(b1), float(b2)
    c00 = np.sqrt(g00)
    c10 = g01 / c00
    c20 = g02 / c00
    d1 = g11 - c10 * c10
    if not d1 > top / REFIT_MAX_CONDITION:
        return False, float(b0), float(b1), float(b2)
    c11 = np.sqrt(d1)
    c21 = (g12 - c20 * c10) / c11
    d2 = g22 - c20 * c20 - c21 * c21
    if not (d2 > top / REFIT_MAX_CONDITION and g00 > top / REFIT_MAX_CONDITION):
        return False, float(b0), float(b1), float(b2)
    c22 = np.sqrt(d2)
    y0 = r0 / c00  # forward: C y = r
    y1 = (r1 - c10 * y0) / c11
    y2 = (r2 - c20 * y0 - c21 * y1) / c22
    x2 = y2 / c22  # backward: C^T x = y
    x1 = (y1 - c21 * x2) / c11
    x0 = (y0 - c10 * x1 - c20 * x2) / c00
    return True, x0, x1, x2


@jit
def _max_channel_sum(a):
    ch = a.shape[1]
    if ch == 3:  # written out, so that the compiler vectorises the max over the pixels
        best3 = np.int32(0)
        for i in range(a.shape[0]):
            best3 = max(best3, np.int32(a[i, 0]) + np.int32(a[i, 1]) + np.int32(a[i, 2]))
        return np.int64(best3)
    best = np.int64(0)
    for i in range(a.shape[0]):
        s = np.int64(0)
        for c in range(ch):
            s += a[i, c]
        best = max(best, s)
    return best


def readonly(a: np.ndarray, dtype=None, *, contiguous: bool = True) -> np.ndarray:
    """A read-only view, C-contiguous unless ``contiguous`` is false (a copy only if the dtype or
    the layout needs one).

    numba compiles a kernel once per argument *type*, and a read-only array is another type: the
    inputs are always passed read-only, so that the versions ``workers.runtime.preload`` loads serve
    callers whose arrays are read-only (memory maps, cached tables) or not. (A block's bands of
    samples are strided views, a small block's samples are contiguous: two layouts, not copied.)"""
    view = (np.ascontiguousarray(a, dtype) if contiguous else np.asarray(a, dtype)).view()
    view.flags.writeable = False
    return view


def max_channel_sum(values: np.ndarray) -> int:
    """Largest sum over the last (channel) axis of an 8/16-bit array, exactly (int64 sums), in
    one pass without temporaries (the scale pass reads every sample once through it)."""
    ch = values.shape[-1]
    flat = values.reshape(-1, ch)
    if flat.dtype.byteorder not in "=|":
        flat = flat.astype(flat.dtype.newbyteorder("="))
    return int(_max_channel_sum(readonly(flat))) if flat.shape[0] else 0


def _glossy_classes(gloss_classes, n: int) -> np.ndarray:
    """(n,) bool: which of the ``n`` MV classes may be glossy (those of ``gloss_classes`` in range)."""
    glossy = np.zeros(n, dtype=np.bool_)
    for c in () if gloss_classes is None else gloss_classes:
        if 0 <= c < n:
            glossy[c] = True
    return glossy


def fused_fit(raw, *, scale, sat_level, shadow_floor, X, A, lut, Xps, lights, do_ps, gamma, gloss_detect,
              glossy_all, thresholds, gloss_classes, n_classes, ps_refit=True):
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
    X : (K, light) float32 or float64 ndarray
        Pseudo-inverse of the (conditioned) design matrix, as :func:`pipeline.solvers.pseudo_inverse`.
        Its dtype is the working precision: the kernel's sums and its outputs are in it (the
        other tables are taken in it too).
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
    ps_refit : bool
        Whether the kernel refits a normal without the samples the first photometric-stereo fit
        puts in attached shadow, for a plain least-squares refit (conditioning without a ridge):
        where the lights left are well-conditioned (:data:`REFIT_MAX_CONDITION`), from the normal
        equations in float64; else the numpy path refits it.

    Returns
    -------
    dict of arrays of ``X``'s dtype: ``coefficients`` (K, P), ``rgb`` (3, P), ``g2``, ``g3``, ``mean``,
    ``variance`` (P,), ``normals`` (3, P); ``normal_fallback``, ``todo``, ``ps_todo`` and
    ``refitted`` (P,) bool: the pixels left to the numpy path (their layers here are undefined),
    those whose every layer is here but the normal (the first photometric-stereo fit puts a sample
    in attached shadow and the kernel did not refit it: the numpy path refits without it), and
    those whose normal the kernel refitted.
    """
    N, P, ch = raw.shape
    K = X.shape[0]
    ft = np.dtype(X.dtype)
    out = {
        "coefficients": np.zeros((K, P), ft), "rgb": np.ones((3, P), ft), "g2": np.zeros(P, ft),
        "g3": np.zeros(P, ft), "mean": np.zeros(P, ft), "variance": np.zeros(P, ft),
        "normals": np.zeros((3, P), ft),
    }
    nfb = np.zeros(P, dtype=np.bool_)
    todo = np.zeros(P, dtype=np.bool_)
    ps_todo = np.zeros(P, dtype=np.bool_)
    refitted = np.zeros(P, dtype=np.bool_)
    use_classes = thresholds is not None and gloss_classes is not None
    thr = np.asarray(thresholds if thresholds is not None else (), dtype=np.float64)
    class_glossy = _glossy_classes(gloss_classes, max(n_classes, len(thr) + 1))
    lut = np.zeros(0, ft) if lut is None else lut
    _kernel(
        readonly(raw.reshape(N, P * ch), contiguous=False), ch, float(scale), float(sat_level), float(shadow_floor),
        readonly(X, ft), readonly(A, ft), readonly(lut, ft), readonly(Xps, ft), readonly(lights, ft), bool(do_ps),
        bool(ps_refit), float(gamma), float(gloss_detect), bool(glossy_all), thr, class_glossy, bool(use_classes),
        out["coefficients"], out["rgb"], out["g2"], out["g3"], out["mean"], out["variance"], out["normals"], nfb, todo,
        ps_todo, refitted,
    )
    out["normal_fallback"] = nfb
    out["todo"] = todo
    out["ps_todo"] = ps_todo
    out["refitted"] = refitted
    return out
