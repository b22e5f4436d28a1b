"""The fused per-pixel kernel of :func:`pipeline.fit.fit_block` for per-pixel (near) lights.

With near lights every pixel has its own light directions, so no pseudo-inverse is shared
(:mod:`pipeline.fastfit` needs one): the numpy path then builds a ``(pixel, light, term)`` design
matrix, conditions it and factorises it pixel by pixel (batched QR), and does the same for the
photometric-stereo normal. Here each pixel is one pass over its lights: the PTM design rows from
its own directions, the conditioned normal equations (centred, unit columns: 21 products a light
for the six terms) solved by Cholesky in float64, the residuals, G2/G3, MV and variance, the
colour (brightest image, or the gamma rule where gloss is detected), and the normal from the
3 x 3 normal equations of its lights (refitted without the lights the first fit puts in attached
shadow).

A pixel is taken where every sample is valid (finite, none saturated, none below the shadow floor,
every luminance > 0) and both systems are well-conditioned (every Cholesky pivot of the
conditioned system above :data:`MIN_PIVOT` of the largest; the numpy path's QR flags a pixel
rank-deficient only far below that). The other pixels (``todo``), and the normals of pixels whose
photometric-stereo system is not well-conditioned (``ps_todo``), go through the numpy path of
:mod:`pipeline.pixelfit` unchanged, so every rule of the fit (masks, fallbacks, flags) keeps one
definition. The kernel (``_kernel``, one pass over the pixels, each pixel's steps in turn) stays one
function: its steps share the pixel's luminances and sums.

The solution is the numpy path's least-squares solution (the conditioning changes the arithmetic,
not the solution), computed in float64 and stored in the fit's working precision: in float64 the
two agree to ~1e-12, in float32 to the numpy path's own float32 rounding
(tests/pipeline/test_fastnear.py). :func:`pipeline.pixelfit.fit_checked_block` calls it and
sends the pixels it leaves to the numpy path.
"""

from __future__ import annotations

import numpy as np

from pipeline.bases import get_basis
from pipeline.fastfit import available, cholesky_solve, class_is_glossy, jit, numba, readonly, set_unit_normal

__all__ = ["MIN_PIVOT", "fit_near_pixels", "light_field", "takes", "unit_lights"]

#: Smallest Cholesky pivot of a conditioned system (relative to the largest) the kernel solves
#: itself; below it the numpy path's QR (and its rank-deficiency test) solves the pixel.
MIN_PIVOT = 1e-3


def takes(opts, n_lights: int) -> bool:
    """Whether the kernel fits blocks with these options: the PTM basis, a solver with a plain
    least-squares solution (no ridge, no robust fit), the default conditioning, enough lights."""
    K = get_basis(opts.basis).size
    min_valid = K if opts.min_valid is None else int(opts.min_valid)
    cond = opts.conditioning
    return (available() and opts.basis == "ptm" and opts.solver in ("necf", "qr", "svd") and cond.tikhonov == 0
            and cond.centre and cond.scale and n_lights >= max(min_valid, K))


@jit
def _ps_solve(lights, p, values, mask, b, G, r, d):
    """Photometric stereo of pixel ``p``: ``b`` the least-squares solution of ``b . l_i = v_i`` over
    the lights with ``mask`` set, from the 3 x 3 normal equations with unit columns. False where
    the system is not well-conditioned. ``G`` (3, 3), ``r`` and ``d`` (3,): work arrays."""
    G[:, :] = 0.0
    r[:] = 0.0
    for i in range(values.shape[0]):
        if mask[i]:
            l0 = lights[i, p, 0]
            l1 = lights[i, p, 1]
            l2 = lights[i, p, 2]
            v = values[i]
            G[0, 0] += l0 * l0
            G[1, 0] += l1 * l0
            G[1, 1] += l1 * l1
            G[2, 0] += l2 * l0
            G[2, 1] += l2 * l1
            G[2, 2] += l2 * l2
            r[0] += l0 * v
            r[1] += l1 * v
            r[2] += l2 * v
    for j in range(3):
        d[j] = np.sqrt(G[j, j]) if G[j, j] > 0.0 else 1.0
    for j in range(3):
        r[j] /= d[j]
        for k in range(j + 1):
            G[j, k] /= d[j] * d[k]
    if not cholesky_solve(G, r, 3, b, MIN_PIVOT):
        return False
    for j in range(3):
        b[j] /= d[j]
    return True


@jit
def _matte(A, L, coef, cv, mu, d, G, r, q):
    """The PTM coefficients of one pixel from its design rows ``A`` (N, 6), through the centred,
    unit-column normal equations (the constant is column 5: centred, the other columns are
    orthogonal to it, so the system is their 5 x 5 one and the mean). False where ill-conditioned.
    ``G`` (6, 6), ``cv``, ``mu``, ``d``, ``r``, ``q`` (6,): work arrays."""
    N = A.shape[0]
    K = 5
    mu[:] = 0.0
    lsum = 0.0
    for i in range(N):
        lsum += L[i]
        for k in range(K):
            mu[k] += A[i, k]
    for k in range(K):
        mu[k] /= N
    G[:, :] = 0.0
    r[:] = 0.0
    for i in range(N):
        for k in range(K):
            cv[k] = A[i, k] - mu[k]
        for j in range(K):
            r[j] += cv[j] * L[i]
            for k in range(j + 1):
                G[j, k] += cv[j] * cv[k]
    for k in range(K):  # unit columns
        d[k] = np.sqrt(G[k, k]) if G[k, k] > 0.0 else 1.0
        cv[k] = 1.0 / d[k]
    for j in range(K):
        r[j] *= cv[j]
        for k in range(j + 1):
            G[j, k] *= cv[j] * cv[k]
    if not cholesky_solve(G, r, K, q, MIN_PIVOT):
        return False
    s = 0.0
    for k in range(K):
        coef[k] = q[k] * cv[k]
        s += mu[k] * coef[k]
    coef[K] = lsum / N - s
    return True


@jit
def _kernel(raw, lights, scale, sat_level, shadow_floor, full, srgb, do_ps, gamma, gloss_detect, glossy_ok,
            thresholds, class_glossy, use_classes, coef, rgb, g2, g3, mean, var, nrm, nfb, todo, ps_todo):
    N, P, ch = raw.shape
    K = 6
    L = np.empty(N)
    lin = np.empty(N)
    A = np.empty((N, K))
    c = np.empty(K)
    b = np.empty(3)
    mask = np.ones(N, dtype=np.bool_)
    cv_w = np.empty(K)  # work arrays of the solves
    mu_w = np.empty(K)
    d_w = np.empty(K)
    G_w = np.empty((K, K))
    r_w = np.empty(K)
    q_w = np.empty(K)
    inv_ch = 1.0 / ch
    for p in range(P):
        bad = False
        lmax = -1.0
        imax = 0
        for i in range(N):  # luminance and the masks: any invalid sample leaves the pixel to numpy
            s = 0.0
            top = -np.inf
            for k in range(ch):
                x = np.float64(raw[i, p, k])
                bad |= not np.isfinite(x)
                s += x
                top = max(top, x)
            li = s * inv_ch / scale
            bad |= (top >= sat_level) | (not (li > 0.0)) | (li < shadow_floor)
            L[i] = li
            if li > lmax:
                lmax = li
                imax = i
        if bad:
            todo[p] = True
            continue
        for i in range(N):
            lu = lights[i, p, 0]
            lv = lights[i, p, 1]
            A[i, 0] = lu * lu
            A[i, 1] = lv * lv
            A[i, 2] = lu * lv
            A[i, 3] = lu
            A[i, 4] = lv
            A[i, 5] = 1.0
        if not _matte(A, L, c, cv_w, mu_w, d_w, G_w, r_w, q_w):
            todo[p] = True
            continue
        s2 = 0.0
        s3 = 0.0
        mu = 0.0
        for i in range(N):
            f = 0.0
            for k in range(K):
                f += A[i, k] * c[k]
            a = abs(f - L[i])
            s2 += a * a
            s3 += a * a * a
            mu += L[i]
        mu /= N
        sv = 0.0
        for i in range(N):
            dl = L[i] - mu
            sv += dl * dl
        for k in range(K):
            coef[k, p] = c[k]
        g2[p] = s2 / N
        g3[p] = s3 / N
        mean[p] = mu
        var[p] = sv / N
        if do_ps:
            if srgb:  # the mean of the sRGB-decoded channels (pipeline.luminance.srgb_to_linear)
                for i in range(N):
                    t = 0.0
                    for k in range(ch):
                        x = min(max(np.float64(raw[i, p, k]) / full, 0.0), 1.0)
                        t += x / 12.92 if x <= 0.04045 else ((x + 0.055) / 1.055) ** 2.4
                    lin[i] = t * inv_ch
            else:
                for i in range(N):
                    lin[i] = L[i]
            for i in range(N):
                mask[i] = True
            ok = _ps_solve(lights, p, lin, mask, b, G_w, r_w, d_w)
            if ok:  # refit without the lights the first fit puts in attached shadow (3 or more left)
                kept = 0
                for i in range(N):
                    mask[i] = b[0] * lights[i, p, 0] + b[1] * lights[i, p, 1] + b[2] * lights[i, p, 2] > 0.0
                    kept += mask[i]
                if kept < N and kept >= 3:
                    ok = _ps_solve(lights, p, lin, mask, b, G_w, r_w, d_w)
            if not ok:
                ps_todo[p] = True
            else:
                set_unit_normal(nrm, nfb, p, b[0], b[1], b[2])
        # colour: the brightest image; the gamma rule where gloss is detected in a glossy class
        glossy = class_is_glossy(thresholds, class_glossy, mu) if use_classes else glossy_ok
        idx = imax
        if glossy:
            f = 0.0
            for k in range(K):
                f += A[imax, k] * c[k]
            if -(f - L[imax]) > gloss_detect * L[imax]:
                target = gamma * lmax
                best = np.inf
                for i in range(N):
                    dl = abs(L[i] - target)
                    if dl < best:
                        best = dl
                        idx = i
        if ch == 1:
            for k in range(3):
                rgb[k, p] = 1.0
        else:
            m = 0.0
            for k in range(ch):
                m += np.float64(raw[idx, p, k])
            m *= inv_ch
            for k in range(3):
                rgb[k, p] = np.float64(raw[idx, p, k]) / m


def fit_near_pixels(raw: np.ndarray, lights: np.ndarray, *, scale: float, opts, full: float):
    """Fit the pixels the kernel takes.

    Parameters
    ----------
    raw : (light, pixel, channel) ndarray
        The block's samples (any numeric dtype, any strides).
    lights : (light, pixel, 3) ndarray
        Unit light directions of every pixel.
    scale, opts, full : as :func:`pipeline.pixelfit.fit_checked_block` (``full`` the samples' full range)

    Returns
    -------
    dict of float64 arrays: ``coefficients`` (6, P), ``rgb`` (3, P), ``g2``, ``g3``, ``mean``,
    ``variance`` (P,), ``normals`` (3, P); ``normal_fallback``, ``todo`` and ``ps_todo`` (P,) bool:
    the pixels left to the numpy path (their layers here are undefined) and those whose every layer
    is here but the normal.
    """
    N, P, ch = raw.shape
    out = {"coefficients": np.zeros((6, P)), "rgb": np.ones((3, P)), "g2": np.zeros(P), "g3": np.zeros(P),
           "mean": np.zeros(P), "variance": np.zeros(P), "normals": np.zeros((3, P))}
    nfb = np.zeros(P, dtype=np.bool_)
    todo = np.zeros(P, dtype=np.bool_)
    ps_todo = np.zeros(P, dtype=np.bool_)
    dt = opts.float_dtype
    if opts.thresholds is not None:
        glossy_all = opts.gloss_classes is None
    else:
        glossy_all = opts.gloss_classes is None or 0 in opts.gloss_classes
    use_classes = opts.thresholds is not None and opts.gloss_classes is not None
    thr = np.asarray(opts.thresholds if opts.thresholds is not None else (), dtype=np.float64)
    class_glossy = np.zeros(max(opts.n_classes, len(thr) + 1), dtype=np.bool_)  # the classes that may be glossy
    for c in opts.gloss_classes or ():
        if c < class_glossy.size:
            class_glossy[c] = True
    # the masks' levels as the numpy path compares them: in the working precision
    sat_level = float(dt(opts.saturation_ceiling * full))
    _kernel(readonly(raw, contiguous=False), readonly(lights, np.float64, contiguous=False), float(scale), sat_level,
            float(dt(opts.shadow_floor)), float(full), opts.encoding == "srgb", opts.normals == "ps", float(opts.gamma),
            float(opts.gloss_detect), bool(glossy_all), thr, class_glossy, bool(use_classes), out["coefficients"],
            out["rgb"], out["g2"], out["g3"], out["mean"], out["variance"], out["normals"], nfb, todo, ps_todo)
    out["normal_fallback"] = nfb
    out["todo"] = todo
    out["ps_todo"] = ps_todo
    return out


def _exact(fn):
    # without fastmath (no contraction into fused multiply-adds, no reassociation): the same
    # roundings as numpy's element-wise operations, bit for bit
    return numba.njit(cache=True, nogil=True, error_model="numpy")(fn) if numba is not None else fn


@_exact
def _field_kernel(p, x, y, vig, has_vig, dirs, fall):
    for n in range(p.shape[0]):
        p0 = p[n, 0]
        p1 = p[n, 1]
        p2 = p[n, 2]
        ref = (p0 * p0 + p1 * p1) + p2 * p2
        for r in range(y.shape[0]):
            v1 = p1 - y[r]
            for c in range(x.shape[0]):
                v0 = p0 - x[c]
                d2 = (v0 * v0 + v1 * v1) + p2 * p2
                s = np.sqrt(d2)
                dirs[n, r, c, 0] = v0 / s
                dirs[n, r, c, 1] = v1 / s
                dirs[n, r, c, 2] = p2 / s
                f = ref / d2
                fall[n, r, c] = f * vig[r, c] if has_vig else f


def light_field(positions: np.ndarray, x: np.ndarray, y: np.ndarray, vig: np.ndarray | None):
    """:func:`pipeline.lights.near_light_field`'s float32 ``(directions, falloff)`` of lights at
    ``positions`` (N, 3) over the pixels at ``x`` (cols,) and ``y`` (rows,) of the surface frame, in
    one pass (numpy's arithmetic, in its order: the same bits); ``vig`` (rows, cols) or None."""
    N, R, C = len(positions), len(y), len(x)
    dirs = np.empty((N, R, C, 3), np.float32)
    fall = np.empty((N, R, C), np.float32)
    has_vig = vig is not None
    _field_kernel(readonly(positions, np.float64), readonly(x, np.float64), readonly(y, np.float64),
                  readonly(vig if has_vig else np.ones((1, 1)), np.float64), has_vig, dirs, fall)
    return dirs, fall


@_exact
def _unit_kernel(src, out):
    finite = True
    shortest = np.inf
    for j in range(src.shape[0]):
        a = np.float64(src[j, 0])
        b = np.float64(src[j, 1])
        c = np.float64(src[j, 2])
        finite &= np.isfinite(a) and np.isfinite(b) and np.isfinite(c)
        n = np.sqrt((a * a + b * b) + c * c)
        shortest = min(shortest, n)
        out[j, 0] = a / n
        out[j, 1] = b / n
        out[j, 2] = c / n
    return finite, shortest


def unit_lights(lights: np.ndarray):
    """``(lights / |lights|`` as float64, whether every value is finite, the shortest length)`` of
    (..., 3) directions in one pass: the bits of ``x / np.linalg.norm(x, axis=-1)[..., None]`` on
    ``x = lights.astype(float64)`` (the unit vectors are undefined where a value is not finite)."""
    src = readonly(np.asarray(lights).reshape(-1, 3), contiguous=False)
    if src.dtype not in (np.float32, np.float64):
        src = readonly(src, np.float64)
    out = np.empty(src.shape, np.float64)
    finite, shortest = _unit_kernel(src, out)
    return out.reshape(np.shape(lights)), bool(finite), float(shortest)
