"""The ``rbf`` basis: per-pixel reflectance interpolated with Gaussian radial basis functions,
compressed by a PCA over the pixels.

A pixel's samples ``y`` (light, channel) are its reflectance function at the capture's lights. The
basis is learnt from the capture itself, in two steps:

1. **PCA over pixels** (:func:`learn_rbf`, on a sample of the image's pixels): the mean function
   ``mu`` (light, channel) and ``K`` principal components ``E_k`` (light, channel) of the pixels'
   RGB sample vectors (length ``N C``). A pixel is stored as its ``K`` coefficients
   ``c_k = <y - mu, E_k>`` (:func:`project`; a weighted least-squares fit where samples are
   shadowed, saturated or missing).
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

    \\mathrm{rgb}_c(\\mathbf{l}) = \\mathrm{basis}_{0c}(\\mathbf{l})
                                  + \\sum_k c_k\\, \\mathrm{basis}_{kc}(\\mathbf{l}),

the same arithmetic as an RGB PTM with ``K`` planes, whatever the light. Values are in units of the
luminance scale (as every tessera layer).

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

from pipeline.errors import FitError, ParameterError

__all__ = ["RBFModel", "learn_rbf", "project", "render_rbf", "sample_mask", "DEFAULT_PLANES", "SIGMA_FACTORS",
           "REGS"]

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


def _interpolator(lights: np.ndarray, sigma: float, reg: float) -> np.ndarray:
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


def _features(light: np.ndarray, lights: np.ndarray, sigma: float) -> np.ndarray:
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
            W = _interpolator(self.lights, self.sigma, self.reg)
            funcs = np.concatenate([self.mean[None], self.components], axis=0)  # (K+1, N, C)
            t = np.einsum("ji,kic->jkc", W, funcs)
            object.__setattr__(self, "_table", t)
        return t

    def basis_at(self, light) -> np.ndarray:
        """The K + 1 functions at ``light`` (..., 3) (normalised here) -> (..., K + 1, C)."""
        s = np.asarray(light, dtype=np.float64)
        s = s / np.maximum(np.linalg.norm(s, axis=-1, keepdims=True), 1e-12)
        return np.tensordot(_features(s, self.lights, self.sigma), self.table, axes=(-1, 0))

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


def sample_mask(raw: np.ndarray, *, scale: float, sat_level: float, shadow_floor: float):
    """Samples in units of the scale and the masks of a pixel-major block.

    Parameters
    ----------
    raw : (P, N, C) array
    scale : float
    sat_level : float
        A sample with a channel at or above it is saturated.
    shadow_floor : float
        A sample with mean channel / scale below it is shadowed.

    Returns
    -------
    y : (P, N, C) float32, NaN/Inf replaced by 0
    valid : (P, N) bool (finite, not saturated, not shadowed)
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
    return y, finite & ~sat & ~shadow, finite


def _median_spacing(lights: np.ndarray) -> float:
    d = np.sqrt(np.sum((lights[:, None] - lights[None]) ** 2, axis=-1))
    d[np.diag_indices_from(d)] = np.inf
    nn = d.min(axis=1)
    nn = nn[np.isfinite(nn) & (nn > 1e-6)]
    return float(np.median(nn)) if nn.size else 0.1


def _loo_error(Y: np.ndarray, lights: np.ndarray, sigma: float, reg: float) -> float:
    """Mean squared leave-one-light-out error of interpolating the rows of Y (S, N)."""
    S = _features(lights, lights, sigma) @ _interpolator(lights, sigma, reg)  # the smoother
    denom = np.maximum(1.0 - np.diag(S), 1e-6)
    r = (Y - Y @ S.T) / denom
    return float(np.mean(r * r))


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
    X = y[pick].reshape(len(pick), N * C).astype(np.float64)
    mu = X.mean(axis=0)
    X -= mu
    # the principal axes from the (N C)^2 scatter matrix (cheaper than an SVD of the pixels)
    ev, vec = np.linalg.eigh(X.T @ X)
    order = np.argsort(ev)[::-1]
    ev, vec = np.maximum(ev[order], 0.0), vec[:, order]
    comps = np.zeros((K, N * C))
    k = min(K, vec.shape[1], len(pick))
    comps[:k] = vec[:, :k].T
    # components with no variance left (a flat capture, too few pixels) stay zero: their
    # coefficients are 0 and they render nothing
    comps[:k][ev[:k] <= 1e-12 * max(float(ev[0]) if ev.size else 0.0, 1e-30)] = 0.0
    total = float(np.sum(ev))
    explained = float(np.sum(ev[:k]) / total) if total > 0 else 1.0

    spacing = _median_spacing(lights)
    cand = [float(np.clip(f * spacing, 0.02, 2.0)) for f in SIGMA_FACTORS] if sigmas is None else list(sigmas)
    sub = pick if pick.size <= LOO_PIXELS else rng.choice(pick, LOO_PIXELS, replace=False)
    Y = y[sub].transpose(0, 2, 1).reshape(-1, N)  # each pixel's channel as a function of light
    scores = [(_loo_error(Y, lights, sg, rg), sg, rg) for sg in cand for rg in regs]
    err, sigma, reg = min(scores)
    info = {"pixels": int(pick.size), "pca_fallback": bool(fallback), "loo_rmse": float(np.sqrt(err)),
            "explained": explained, "light_spacing": spacing}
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
    r = (y - model.mean.astype(y.dtype)).reshape(P, N * C)
    coef = (r @ E.T.astype(r.dtype)).astype(np.float64)  # exact where every sample is valid (orthonormal E)
    need = max(3, -(-K // C)) if min_valid is None else int(min_valid)
    nvalid = valid.sum(axis=1)
    fallback = nvalid < need
    w = np.where(fallback[:, None], finite, valid)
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
    return np.ascontiguousarray(coef.T), fallback


def render_rbf(coefficients, model: RBFModel, light, *, rows_per_step: int = 64) -> np.ndarray:
    """Render the ``rbf`` basis under one light.

    Parameters
    ----------
    coefficients : (K, row, col) array_like
    model : RBFModel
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
        out = b[0][:, None, None] + np.tensordot(b[1:].T, coef, axes=(1, 0))
        return np.maximum(out, 0.0)
    out = np.empty((model.channels, R, W))
    for r0 in range(0, R, rows_per_step):
        r1 = min(R, r0 + rows_per_step)
        b = model.basis_at(s[r0:r1])  # (rows, col, K+1, C)
        out[:, r0:r1] = np.moveaxis(b[..., 0, :] + np.einsum("rwkc,krw->rwc", b[..., 1:, :], coef[:, r0:r1]), -1, 0)
    return np.maximum(out, 0.0)
