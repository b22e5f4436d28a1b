"""The ``rbf`` basis: per-pixel reflectance interpolated with Gaussian radial basis functions,
compressed by a PCA over the pixels.

A pixel's samples ``y`` (light, channel) are its reflectance function at the capture's lights. The
basis is learnt from the capture itself, in two steps:

1. **PCA over pixels** (:func:`learn_rbf`, on a sample of the image's pixels) of the samples divided
   by the pixel's mean colour ``rgb`` (:func:`pixel_colour`, ``mean_c = 1``): a matte pixel is then
   the same function of the light in every channel, whatever its colour, and the components spend
   themselves on shape and on the colour of highlights (gold). The mean function ``mu`` (light,
   channel) and ``K`` principal components ``E_k`` (light, channel) of those RGB vectors (length
   ``N C``); a pixel is stored as its colour and its ``K`` coefficients ``c_k = <y / rgb - mu, E_k>``
   (:func:`project`; a weighted least-squares fit where samples are shadowed or missing).
2. **Interpolation over lights**: each of the ``K + 1`` functions is known at the ``N`` capture
   lights; between them it is interpolated with Gaussian RBFs plus a linear tail,

   .. math::

       f(\\mathbf{l}) = \\sum_i w_i \\exp\\left(-\\frac{|\\mathbf{l} - \\mathbf{l}_i|^2}{2\\sigma^2}\\right)
                        + a_0 + a_1 l_u + a_2 l_v,

   the weights solved once for all functions ((N + 3) x (N + 3) system with a ridge ``reg`` on
   the Gaussian block). ``sigma`` and ``reg`` are chosen by leave-one-light-out cross-validation
   on the sampled pixels (the closed form of a linear smoother), so the interpolation is tuned to
   predict lights the capture does not have.

The rendering under a light ``l`` is then one small product: ``table`` (N + 3, K + 1, C) holds the
interpolation weights times the functions, so ``basis(l) = features(l) @ table`` (K + 1, C) and

.. math::

    I_c(\\mathbf{l}) = \\mathrm{rgb}_c \\left[\\mathrm{basis}_{0c}(\\mathbf{l})
                      + \\sum_k c_k\\, \\mathrm{basis}_{kc}(\\mathbf{l})\\right],

times the pixel's ``rgb_c``: the arithmetic of an RGB PTM with ``K`` planes, whatever the light.
Values are in units of the luminance scale (as every tessera layer).

References
----------
.. [1] G. Pintus, F. Ponchio, et al., "Objective and subjective evaluation of virtual relighting
   from reflectance transformation imaging data", GCH 2018 (RBF + PCA relighting, relight's ``rbf``).
.. [2] T. G. Dulecha, F. A. Fanni, F. Ponchio, F. Pellacini, A. Giachetti, "Neural reflectance
   transformation imaging", The Visual Computer 36, 2020.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.bases import get_basis
from pipeline.errors import FitError, ParameterError

__all__ = ["RBFModel", "choose_kernel", "features", "interpolator", "learn_rbf", "loo_error", "median_spacing",
           "model_of", "pixel_colour", "principal_components", "project", "project_stack", "render_rbf", "sample_mask",
           "DEFAULT_PLANES", "SIGMA_FACTORS", "REGS"]

DEFAULT_PLANES = 9
"""Coefficient planes of the ``rbf`` basis (relight's ``-b rbf -p 9``)."""
SIGMA_FACTORS = (0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0)
"""Candidate ``sigma`` values, in units of the median distance between neighbouring lights."""
REGS = (1e-3, 1e-2, 1e-1)
"""Candidate ridges of the Gaussian block."""
#: Pixels the PCA and the cross-validation use at most (a random sample of the pixels given).
PCA_PIXELS = 20000
LOO_PIXELS = 2000
#: Ridge of a pixel's masked (weighted) projection, relative to a unit component.
_MASKED_RIDGE = 1e-3


def _tail(lights: np.ndarray) -> np.ndarray:
    """The linear tail ``1, lu, lv`` at ``lights`` (..., 3) -> (..., 3)."""
    return np.stack([np.ones(lights.shape[:-1]), lights[..., 0], lights[..., 1]], axis=-1)


def _gauss(a: np.ndarray, b: np.ndarray, sigma: float) -> np.ndarray:
    """``exp(-|a - b|^2 / (2 sigma^2))`` for a (..., 3) and b (N, 3) -> (..., N)."""
    d2 = np.sum((a[..., None, :] - b) ** 2, axis=-1)
    return np.exp(-d2 / (2.0 * sigma * sigma))


def interpolator(lights: np.ndarray, sigma: float, reg: float) -> np.ndarray:
    """The (N + 3, N) matrix mapping a function's N samples to its RBF weights and tail."""
    n = len(lights)
    A = np.zeros((n + 3, n + 3))
    A[:n, :n] = _gauss(lights, lights, sigma) + reg * np.eye(n)
    P = _tail(lights)
    A[:n, n:] = P
    A[n:, :n] = P.T
    rhs = np.zeros((n + 3, n))
    rhs[:n] = np.eye(n)
    try:
        W = np.linalg.solve(A, rhs)
        if np.all(np.isfinite(W)) and np.linalg.cond(A) < 1e12:
            return W
    except np.linalg.LinAlgError:
        pass
    # lights on a line (a degenerate tail) or repeated lights: the least-squares solution
    return np.linalg.pinv(A, rcond=1e-12)[:, :n]


def features(light: np.ndarray, lights: np.ndarray, sigma: float) -> np.ndarray:
    """``[gauss(l, l_i) for i, 1, lu, lv]`` for light (..., 3) -> (..., N + 3)."""
    return np.concatenate([_gauss(light, lights, sigma), _tail(light)], axis=-1)


@dataclass(frozen=True)
class RBFModel:
    """A learnt ``rbf`` basis (the result's ``basis_model`` attr, :meth:`to_dict`).

    Attributes
    ----------
    lights : (N, 3) ndarray
        The capture's unit light directions (the interpolation nodes).
    sigma, reg : float
        Gaussian width (in units of the chord distance between unit vectors) and ridge.
    mean : (N, C) ndarray
        Mean reflectance function (units of the luminance scale).
    components : (K, N, C) ndarray
        Principal components (unit norm over light and channel together).
    info : dict
        How it was learnt (pixels used, cross-validation error, fallbacks).
    """

    lights: np.ndarray
    sigma: float
    reg: float
    mean: np.ndarray
    components: np.ndarray
    info: dict = field(default_factory=dict, compare=False)

    @property
    def planes(self) -> int:
        return int(self.components.shape[0])

    @property
    def channels(self) -> int:
        return int(self.mean.shape[1])

    @property
    def table(self) -> np.ndarray:
        """(N + 3, K + 1, C): interpolation weights of the mean (index 0) and the components."""
        t = self.__dict__.get("_table")
        if t is None:
            W = interpolator(self.lights, self.sigma, self.reg)
            funcs = np.concatenate([self.mean[None], self.components], axis=0)  # (K+1, N, C)
            t = np.einsum("ji,kic->jkc", W, funcs)
            object.__setattr__(self, "_table", t)
        return t

    def basis_at(self, light) -> np.ndarray:
        """The K + 1 functions at ``light`` (..., 3) (normalised here) -> (..., K + 1, C)."""
        s = np.asarray(light, dtype=np.float64)
        s = s / np.maximum(np.linalg.norm(s, axis=-1, keepdims=True), 1e-12)
        return np.tensordot(features(s, self.lights, self.sigma), self.table, axes=(-1, 0))

    def to_dict(self) -> dict:
        return {"kind": "rbf", "lights": self.lights.tolist(), "sigma": float(self.sigma), "reg": float(self.reg),
                "mean": self.mean.tolist(), "components": self.components.tolist(), "info": dict(self.info)}

    @classmethod
    def from_dict(cls, d: dict) -> RBFModel:
        try:
            if d.get("kind") != "rbf":
                raise ValueError(f"kind {d.get('kind')!r}")
            lights = np.asarray(d["lights"], dtype=np.float64)
            mean = np.asarray(d["mean"], dtype=np.float64)
            comps = np.asarray(d["components"], dtype=np.float64)
            model = cls(lights, float(d["sigma"]), float(d["reg"]), mean, comps, dict(d.get("info") or {}))
        except (KeyError, TypeError, ValueError) as exc:
            raise ParameterError(f"basis_model: not an rbf model ({exc}); fit the capture again") from None
        n = len(lights)
        if lights.shape != (n, 3) or mean.shape[0] != n or comps.ndim != 3 or comps.shape[1:] != mean.shape:
            raise ParameterError(f"basis_model: inconsistent shapes lights {lights.shape}, mean {mean.shape}, "
                                 f"components {comps.shape}; fit the capture again")
        if not all(np.all(np.isfinite(a)) for a in (lights, mean, comps)) or not model.sigma > 0:
            raise ParameterError("basis_model: holds non-finite values or sigma <= 0; fit the capture again")
        return model


def sample_mask(raw: np.ndarray, *, scale: float, sat_level: float, shadow_floor: float,
                mask_saturated: bool = False):
    """Samples in units of the scale and the masks of a pixel-major block.

    Parameters
    ----------
    raw : (P, N, C) array
    scale : float
    sat_level : float
        A sample with a channel at or above it is saturated.
    shadow_floor : float
        A sample with mean channel / scale below it is shadowed.
    mask_saturated : bool
        Whether saturated samples are left out of the fit. Default False: a clipped highlight is
        kept as it is, which relit held-out photos better (icon-handheld, images 0, 6, 12 held
        out: 31.6 dB kept against 31.1 dB masked), the held-out photo being clipped there too.

    Returns
    -------
    y : (P, N, C) float32, NaN/Inf replaced by 0
    valid : (P, N) bool (finite, not shadowed, and not saturated with ``mask_saturated``)
    finite : (P, N) bool
    """
    raw = np.asarray(raw)
    if np.issubdtype(raw.dtype, np.integer):
        finite = np.ones(raw.shape[:2], dtype=bool)
        sat = np.max(raw, axis=-1) >= sat_level
        y = raw.astype(np.float32)
    else:
        finite = np.all(np.isfinite(raw), axis=-1)
        y = np.where(finite[..., None], raw, 0.0).astype(np.float32)
        sat = np.max(y, axis=-1) >= sat_level
    y *= np.float32(1.0 / scale)
    shadow = y.mean(axis=-1) < shadow_floor if shadow_floor > 0 else np.zeros_like(finite)
    valid = finite & ~shadow
    if mask_saturated:
        valid &= ~sat
    return y, valid, finite


#: Smallest channel of the colour a pixel's samples are divided by (a nearly black channel would
#: otherwise blow its normalised samples up).
COLOUR_FLOOR = 0.02


def pixel_colour(y: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Each pixel's light-independent colour: the channels' sums over its valid samples divided by
    their mean (``mean_c = 1``; (1, ..., 1) for a black pixel), floored at :data:`COLOUR_FLOOR`.

    Parameters
    ----------
    y : (P, N, C) array
    valid : (P, N) bool array

    Returns
    -------
    (P, C) float64
    """
    s = np.einsum("pic,pi->pc", y, valid.astype(y.dtype), dtype=np.float64)
    m = s.mean(axis=1, keepdims=True)
    col = np.where(m > 1e-12, s / np.where(m > 1e-12, m, 1.0), 1.0)
    return np.maximum(col, COLOUR_FLOOR)


def median_spacing(lights: np.ndarray) -> float:
    d = np.sqrt(np.sum((lights[:, None] - lights[None]) ** 2, axis=-1))
    d[np.diag_indices_from(d)] = np.inf
    nn = d.min(axis=1)
    nn = nn[np.isfinite(nn) & (nn > 1e-6)]
    return float(np.median(nn)) if nn.size else 0.1


def loo_error(Y: np.ndarray, lights: np.ndarray, sigma: float, reg: float) -> float:
    """Mean squared leave-one-light-out error of interpolating the rows of Y (S, N)."""
    S = features(lights, lights, sigma) @ interpolator(lights, sigma, reg)  # the smoother
    denom = np.maximum(1.0 - np.diag(S), 1e-6)
    r = (Y - Y @ S.T) / denom
    return float(np.mean(r * r))


def principal_components(X: np.ndarray, K: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Mean (D,), ``K`` principal axes (K, D) and the fraction of the variance they keep, of the rows
    of ``X`` (S, D). Axes with no variance left (a flat capture, too few rows) are zero: their
    coefficients are 0 and they render nothing."""
    X = np.asarray(X, dtype=np.float64)
    mu = X.mean(axis=0)
    X = X - mu
    # the principal axes from the D^2 scatter matrix (cheaper than an SVD of the pixels)
    ev, vec = np.linalg.eigh(X.T @ X)
    order = np.argsort(ev)[::-1]
    ev, vec = np.maximum(ev[order], 0.0), vec[:, order]
    comps = np.zeros((K, X.shape[1]))
    k = min(K, vec.shape[1], len(X))
    comps[:k] = vec[:, :k].T
    comps[:k][ev[:k] <= 1e-12 * max(float(ev[0]) if ev.size else 0.0, 1e-30)] = 0.0
    total = float(np.sum(ev))
    return mu, comps, float(np.sum(ev[:k]) / total) if total > 0 else 1.0


def choose_kernel(y: np.ndarray, lights: np.ndarray, rng, *, sigmas=None, regs=REGS) -> tuple[float, float, float]:
    """The ``(sigma, reg)`` of the candidates with the least leave-one-light-out error of
    interpolating the functions ``y`` (P, N, C) known at ``lights`` (N, 3), and that error (mean
    square); ``sigmas`` default :data:`SIGMA_FACTORS` times the lights' median spacing."""
    P, N, C = y.shape
    spacing = median_spacing(lights)
    cand = [float(np.clip(f * spacing, 0.02, 2.0)) for f in SIGMA_FACTORS] if sigmas is None else list(sigmas)
    sub = np.arange(P) if P <= LOO_PIXELS else rng.choice(P, LOO_PIXELS, replace=False)
    Y = y[sub].transpose(0, 2, 1).reshape(-1, N)  # each pixel's channel as a function of light
    err, sigma, reg = min((loo_error(Y, lights, sg, rg), sg, rg) for sg in cand for rg in regs)
    return float(sigma), float(reg), float(err)


def learn_rbf(samples, valid, lights, *, planes: int = DEFAULT_PLANES, seed: int = 0,
              sigmas=None, regs=REGS) -> RBFModel:
    """Learn the ``rbf`` basis from a sample of pixels.

    Parameters
    ----------
    samples : (P, N, C) array_like
        Pixel-major samples in units of the luminance scale (see :func:`sample_mask`).
    valid : (P, N) bool array_like
        Samples the PCA may use (a pixel with every sample valid enters the PCA).
    lights : (N, 3) array_like
        Unit light directions.
    planes : int
        K, the coefficient planes.
    seed : int
        Seed of the pixel subsample (the model is reproducible).
    sigmas : sequence of float, optional
        Candidate Gaussian widths; default :data:`SIGMA_FACTORS` times the median spacing of the lights.
    regs : sequence of float
        Candidate ridges.

    Returns
    -------
    RBFModel
        ``info`` records ``pixels`` (entering the PCA), ``pca_fallback`` (True when fewer than
        ``4 K`` pixels had every sample valid, so pixels with masked samples were used as they are),
        ``loo_rmse`` (the chosen kernel's leave-one-light-out error) and ``explained`` (fraction of
        the sample variance the K components keep).
    """
    y = np.asarray(samples, dtype=np.float64)
    lights = np.asarray(lights, dtype=np.float64)
    if y.ndim != 3 or y.shape[1] != len(lights) or lights.shape[-1:] != (3,):
        raise FitError(f"samples {y.shape} and lights {lights.shape} disagree: give (P, N, C) and (N, 3)")
    if int(planes) < 1:
        raise ParameterError(f"planes={planes!r}: give at least 1 coefficient plane (relight uses 9)")
    lights = lights / np.linalg.norm(lights, axis=1, keepdims=True)
    P, N, C = y.shape
    valid = np.asarray(valid, dtype=bool)
    y = np.where(np.isfinite(y), y, 0.0)
    full = np.all(valid, axis=1)
    K = int(planes)
    fallback = int(full.sum()) < 4 * K
    rng = np.random.default_rng(seed)
    pool = np.arange(P) if fallback else np.flatnonzero(full)
    if pool.size == 0:
        raise FitError("no pixels to learn the rbf basis from; the capture is empty")
    pick = pool if pool.size <= PCA_PIXELS else rng.choice(pool, PCA_PIXELS, replace=False)
    y = y[pick] / pixel_colour(y[pick], valid[pick] | fallback)[:, None, :]
    mu, comps, explained = principal_components(y.reshape(len(pick), N * C), K)
    sigma, reg, err = choose_kernel(y, lights, rng, sigmas=sigmas, regs=regs)
    info = {"pixels": int(len(pick)), "pca_fallback": bool(fallback), "loo_rmse": float(np.sqrt(err)),
            "explained": explained, "light_spacing": median_spacing(lights)}
    return RBFModel(lights, float(sigma), float(reg), mu.reshape(N, C), comps.reshape(K, N, C), info)


def project(samples, valid, finite, model: RBFModel, *, min_valid: int | None = None):
    """The K coefficients of each pixel (least squares on its valid samples).

    Parameters
    ----------
    samples : (P, N, C) array
        In units of the luminance scale, NaN replaced (:func:`sample_mask`).
    valid, finite : (P, N) bool arrays
    model : RBFModel
    min_valid : int, optional
        Fewest valid samples a pixel's own masked fit needs (default ``max(3, ceil(K / C))``);
        below it the pixel is fitted on every finite sample and flagged.

    Returns
    -------
    coefficients : (K, P) float64
    colour : (C, P) float64
        The pixels' colour (:func:`pixel_colour`), which the rendering multiplies by.
    fallback : (P,) bool
        Pixels fitted on all finite samples (fewer than ``min_valid`` valid).
    """
    y = np.asarray(samples)
    P, N, C = y.shape
    if (N, C) != model.mean.shape:
        raise FitError(f"samples have {N} lights x {C} channels but the rbf model was learnt on "
                       f"{model.mean.shape[0]} x {model.mean.shape[1]}")
    K = model.planes
    E = model.components.reshape(K, N * C)
    need = max(3, -(-K // C)) if min_valid is None else int(min_valid)
    nvalid = valid.sum(axis=1)
    fallback = nvalid < need
    w = np.where(fallback[:, None], finite, valid)
    colour = pixel_colour(y, w)
    y = y / colour[:, None, :].astype(y.dtype)
    r = (y - model.mean.astype(y.dtype)).reshape(P, N * C)
    coef = (r @ E.T.astype(r.dtype)).astype(np.float64)  # exact where every sample is valid (orthonormal E)
    masked = np.flatnonzero(~np.all(w, axis=1))
    if masked.size:
        wm = w[masked].astype(np.float64)  # (M, N)
        Ec = model.components.reshape(K, N, C)
        # G_m = E diag(w_m) E^T as one product: the per-light outer products of the components
        outer = np.einsum("kic,lic->ikl", Ec, Ec).reshape(N, K * K)
        G = (wm @ outer).reshape(-1, K, K) + _MASKED_RIDGE * np.eye(K)
        rm = (r[masked].reshape(-1, N, C) * wm[..., None]).reshape(-1, N * C)
        b = rm @ E.T.astype(rm.dtype)
        coef[masked] = np.linalg.solve(G, b[..., None])[..., 0]
    coef = np.where(np.isfinite(coef), coef, 0.0)
    return np.ascontiguousarray(coef.T), np.ascontiguousarray(colour.T), fallback


#: Pixels per band of :func:`project_stack`'s numpy path (its (pixel, light, channel) float
#: temporaries then stay a few MB each, whatever the block).
_BAND_PIXELS = 16384


def project_stack(stack, model: RBFModel, *, scale: float, sat_level: float, shadow_floor: float,
                  min_valid: int | None = None, fused: bool = True):
    """:func:`project` of a block's samples as stored, masked by :func:`sample_mask`.

    8/16-bit samples and finite float32 ones go through the fused kernel (:mod:`pipeline.fastproject`:
    a matrix product per tile of pixels, weighted solves only for pixels with a masked sample, no
    copy of the samples); others (or ``fused=False``) through :func:`sample_mask` and :func:`project` in bands
    of pixels. Either way nothing larger than the block's samples is held.

    Parameters
    ----------
    stack : (N, row, col, C) array
    model : RBFModel
    scale, sat_level, shadow_floor : float
        As :func:`sample_mask`.
    min_valid : int, optional
        As :func:`project`.
    fused : bool
        Whether the fused kernel may be used.

    Returns
    -------
    As :func:`project`, over the block's row-major pixels.
    """
    stack = np.asarray(stack)
    N, R, W, C = stack.shape
    raw = stack.reshape(N, R * W, C)
    fusable = stack.dtype.kind == "u" and stack.dtype.itemsize <= 2 or stack.dtype == np.float32 and np.isfinite(raw).all()
    if fused and fusable and (N, C) == model.mean.shape:
        from pipeline import fastproject  # lazy: pipeline.fastproject, loaded when project_stack() runs

        if fastproject.available():
            return fastproject.project_samples(raw, model, scale=scale, shadow_floor=shadow_floor,
                                               min_valid=min_valid, ridge=_MASKED_RIDGE)
    parts = []
    for p0 in range(0, max(R * W, 1), _BAND_PIXELS):
        sub = np.ascontiguousarray(raw[:, p0 : p0 + _BAND_PIXELS].transpose(1, 0, 2))
        y, valid, finite = sample_mask(sub, scale=scale, sat_level=sat_level, shadow_floor=shadow_floor)
        parts.append(project(y, valid, finite, model, min_valid=min_valid))
    return tuple(np.concatenate([q[i] for q in parts], axis=-1) for i in range(3))


def render_rbf(coefficients, model: RBFModel, light, colour=None, *, rows_per_step: int = 64) -> np.ndarray:
    """Render the ``rbf`` basis under one light.

    Parameters
    ----------
    coefficients : (K, row, col) array_like
    model : RBFModel
    colour : (C, row, col) array_like, optional
        The pixels' colour from :func:`project` (the result's ``rgb`` layer); None: 1.
    light : (3,) or (row, col, 3) array_like
        Unit direction, shared or per pixel (normalised here).

    Returns
    -------
    (C, row, col) ndarray of float64, >= 0, in units of the luminance scale.
    """
    coef = np.asarray(coefficients, dtype=np.float64)
    if coef.ndim != 3 or coef.shape[0] != model.planes:
        raise ParameterError(f"coefficients: expected ({model.planes}, row, col) for the rbf model, got {coef.shape}")
    s = np.asarray(light, dtype=np.float64)
    K, R, W = coef.shape
    if s.shape == (3,):
        b = model.basis_at(s)  # (K+1, C)
        out = np.tensordot(b[1:].T, coef, axes=(1, 0))
        out += b[0][:, None, None]
        return _coloured(out, colour)
    out = np.empty((model.channels, R, W))
    for r0 in range(0, R, rows_per_step):
        r1 = min(R, r0 + rows_per_step)
        b = model.basis_at(s[r0:r1])  # (rows, col, K+1, C)
        out[:, r0:r1] = np.moveaxis(b[..., 0, :] + np.einsum("rwkc,krw->rwc", b[..., 1:, :], coef[:, r0:r1]), -1, 0)
    return _coloured(out, colour)


def _coloured(out: np.ndarray, colour) -> np.ndarray:
    """``out`` (a float64 array of the caller's, reused where the shapes allow) times ``colour``, >= 0."""
    if colour is not None:
        col = np.asarray(colour, dtype=np.float64)
        if col.shape[0] != out.shape[0] and out.shape[0] > 1:  # a colour model under a grey layer
            out = out.mean(axis=0, keepdims=True)
        out = out * col if col.shape != out.shape else np.multiply(out, col, out=out)
    return np.maximum(out, 0.0, out=out)


def model_of(attrs) -> RBFModel | None:
    """The learnt basis of a result (its ``basis_model`` attr), or None for a closed-form basis.

    Raises :class:`ParameterError` when the basis is learnt and the model is missing or broken."""
    basis = attrs.get("basis") or "ptm"
    if not get_basis(basis).learned:
        return None
    d = attrs.get("basis_model")
    if not d:
        raise ParameterError(f"basis {basis!r} but the result has no basis_model attr; fit the capture again")
    return RBFModel.from_dict(d)
