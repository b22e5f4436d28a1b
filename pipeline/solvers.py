"""Batched linear least squares for per-pixel fits: ``min ||A p - y||`` for every pixel at once.

Four solvers, selected by name (``FitOptions.solver``) and float dtype:

``necf``
    Normal equations ``(A^T W A) p = A^T W y`` solved by Cholesky (the thesis' NECF).
``qr``
    Householder QR. With one shared ``A``: LAPACK ``geqp3`` (column pivoting). Batched (masked
    samples, near lights): ``numpy.linalg.qr`` of the stacked weighted systems, without pivoting;
    the column scaling of :class:`Conditioning` plays the part pivoting plays for rank detection.
``svd``
    Singular value decomposition with a rank cut-off: singular values below ``rcond * s_max``
    are dropped (minimum-norm solution).
``lts``
    Least trimmed squares, FAST-LTS style [1]_: random elemental starts (``lts_starts`` subsets of
    K lights, the same subsets for every pixel, drawn from a fixed seed so a block gives the same
    answer as the whole image) plus the all-sample least-squares fit; per pixel the start with the
    smallest trimmed sum of the ``h`` smallest squared residuals is refined by C-steps (refit on the
    ``h`` samples with the smallest residuals) until the trimmed sum stops decreasing; then one
    reweighting step (least squares on the samples within 2.5 robust standard deviations, the scale
    made consistent for the normal distribution). ``h = floor((n + K + 1) / 2)`` of the ``n`` valid
    samples by default (ROOT's ``TLinearFitter::EvalRobust`` default), or ``lts_fraction * n``.

Where no sample of a pixel is masked and ``A`` is shared, the solver factors ``A`` once and the
whole block is fitted by one matrix product ``P = Y X^T`` with ``X`` the (regularised)
pseudo-inverse. Masked samples (weights) give one small weighted system per pixel, solved batched
over the block (vectorised over pixels; no Python loop over pixels); pixels that share a boolean
mask (commonly the same few saturated or shadowed lights) share the masked matrix, factored once
per pattern that at least 8 pixels of the block share.

Conditioning remedies (:class:`Conditioning`), all applied as a change of variables
``A' = A T`` (``p = T q``) so they do not change the least-squares solution, only its accuracy:

- *centring*: every non-constant column minus its (weighted) mean times the constant column;
- *scaling*: every column divided by its (weighted) norm (Jacobi equilibration);
- *Tikhonov*: ``min ||A' q - y||^2 + lambda ||q||^2`` in the scaled variables (this one does change
  the solution: a bias traded for stability). ``lambda`` is relative to the unit column norms:
  either a fixed number or ``'auto'``, the smallest ``lambda`` for which
  ``cond(A'_reg) = sqrt((s_max^2 + lambda) / (s_min^2 + lambda)) <= max_condition``;
- *rank truncation*: SVD with ``rcond`` (default ``max(N, K) * eps(dtype)``, as ``numpy.linalg.lstsq``).
  ``necf`` and ``qr`` detect a rank-deficient system (Cholesky pivot or ``|R_kk|`` below the
  cut-off) and solve it by the truncated SVD instead; such pixels are reported.

Measured (float32 fits of the hard cases of ``workers.bench.hardcases`` against a float64
``numpy.linalg.lstsq`` reference, largest error of the fitted luminance, L in [0, 1]): on the
one-sided free-hand set (cond(A) = 174) necf 1.8e-4 without remedies, 4.3e-5 scaled, 4.5e-6
centred and scaled; qr 2.9e-6, 1.4e-6, 6.9e-7; svd 9.4e-7. Near the zenith (cond 476) every
variant stays below 1e-6 once centred and scaled. Tikhonov with ``max_condition=1e3`` never
triggers after centring and scaling on these sets (their conditioned condition numbers are
below 40), so it only adds bias where it does: the default is centring + scaling, no Tikhonov,
SVD cut-off at ``max(N, K) eps``.

References
----------
.. [1] P. J. Rousseeuw, K. Van Driessen, "Computing LTS regression for large data sets",
   Data Mining and Knowledge Discovery 12 (2006) 29-45.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from pipeline.errors import FitError, ParameterError

__all__ = [
    "SOLVERS",
    "Conditioning",
    "LTSOptions",
    "SolveResult",
    "condition_report",
    "predict",
    "pseudo_inverse",
    "solve",
]

SOLVERS = ("necf", "qr", "svd", "lts")
FLOAT_DTYPES = {"float32": np.float32, "float64": np.float64}


@dataclass(frozen=True)
class Conditioning:
    """Conditioning remedies applied by every solver (see the module docstring).

    Attributes
    ----------
    scale : bool
        Scale the columns of A to unit (weighted) norm.
    centre : bool
        Centre the non-constant columns (needs a constant column in the basis; ignored otherwise).
    tikhonov : float or 'auto'
        Ridge parameter lambda relative to unit column norms; 0 disables it.
    max_condition : float
        Target condition number of the regularised A when ``tikhonov='auto'``.
    rcond : float or None
        Relative singular-value cut-off; None means ``max(N, K) * eps(dtype)``.
    """

    scale: bool = True
    centre: bool = True
    tikhonov: float | str = 0.0
    max_condition: float = 1e4
    rcond: float | None = None

    def __post_init__(self):
        if isinstance(self.tikhonov, str):
            if self.tikhonov != "auto":
                raise ParameterError(f"tikhonov={self.tikhonov!r}: use a number >= 0 or 'auto'")
        elif not (np.isfinite(self.tikhonov) and self.tikhonov >= 0):
            raise ParameterError(f"tikhonov={self.tikhonov!r} must be >= 0 (or 'auto')")
        if not self.max_condition > 1:
            raise ParameterError(f"max_condition={self.max_condition!r} must be > 1")
        if self.rcond is not None and not (0 < self.rcond < 1):
            raise ParameterError(f"rcond={self.rcond!r} must be in (0, 1) or None")

    def cutoff(self, n: int, k: int, dtype) -> float:
        """The relative singular-value cut-off for an n x k system in ``dtype``.

        Never below float32's: the layers are stored float32, so a direction float32 cannot
        resolve (coefficients of 1e6 that cancel) is dropped even from a float64 fit; otherwise
        the stored coefficients would relight with errors of percent (hard case ``coplanar``).
        """
        if self.rcond is not None:
            return float(self.rcond)
        eps = max(np.finfo(dtype).eps, np.finfo(np.float32).eps)
        return float(max(n, k) * eps)


@dataclass(frozen=True)
class LTSOptions:
    """Options of the ``lts`` solver (see the module docstring).

    ``starts=None`` draws enough elemental starts that, with 25% of the samples outliers, at least
    one start is outlier-free with probability 99.9%: ``ceil(log(0.001) / log(1 - 0.75^K))``,
    clipped to [10, 100] (K = 3: 13, K = 4: 19, K = 6: 36, K = 9: 89).
    """

    fraction: float | None = None
    starts: int | None = None
    max_iter: int = 30
    seed: int = 0
    cutoff: float = 2.5

    def n_starts(self, k: int) -> int:
        """Number of random elemental starts for a K-term fit."""
        if self.starts is not None:
            return int(self.starts)
        return int(np.clip(np.ceil(np.log(1e-3) / np.log1p(-(0.75**k))), 10, 100))

    def __post_init__(self):
        if self.fraction is not None and not (0.5 <= self.fraction <= 1.0):
            raise ParameterError(f"lts_fraction={self.fraction!r} must be in [0.5, 1] or None")
        if (self.starts is not None and self.starts < 0) or self.max_iter < 1:
            raise ParameterError(
                f"lts_starts={self.starts!r} must be >= 0 and lts_max_iter={self.max_iter!r} >= 1"
            )


@dataclass
class SolveResult:
    """What :func:`solve` returns.

    Attributes
    ----------
    coef : (P, K) ndarray
        Coefficients per pixel.
    rank_deficient : (P,) bool ndarray
        The pixel's system was rank deficient (or too ill-conditioned for the solver's own
        factorisation) and was solved by the truncated SVD (minimum-norm solution).
    regularised : (P,) bool ndarray
        A Tikhonov term with lambda > 0 was applied.
    not_converged : (P,) bool ndarray
        ``lts`` only: the C-steps did not converge within ``max_iter``.
    inliers : (P, N) bool ndarray or None
        ``lts`` only: the samples of the final reweighted fit.
    info : dict
        Shared-matrix facts: ``condition`` (of A as given), ``condition_conditioned`` (after
        centring and scaling), ``rank`` (effective rank), ``lambda``.
    """

    coef: np.ndarray
    rank_deficient: np.ndarray
    regularised: np.ndarray
    not_converged: np.ndarray
    inliers: np.ndarray | None = None
    info: dict = field(default_factory=dict)


# --------------------------------------------------------------------------------------------
# conditioning transforms


def _transform(A: np.ndarray, w: np.ndarray | None, cond: Conditioning, constant: int | None):
    """T with A' = A T centred and scaled.

    A (N, K) with w None or (N,); or (P, N, K) with w (P, N) (or None). Returns T (K, K) or
    (P, K, K) in A's dtype.
    """
    batched = A.ndim == 3
    K = A.shape[-1]
    dt = A.dtype
    eye = np.eye(K, dtype=dt)
    T = np.broadcast_to(eye, A.shape[:-2] + (K, K)).copy()
    if w is None:
        w = np.ones(A.shape[:-1], dtype=dt)
    w = w.astype(dt, copy=False)
    if batched and A.shape[0] != w.shape[0]:
        A = np.broadcast_to(A, (w.shape[0],) + A.shape[1:])
    sw = np.maximum(w.sum(axis=-1), np.finfo(dt).tiny)  # () or (P,)
    if cond.centre and constant is not None:
        mu = np.einsum("...n,...nk->...k", w, A) / sw[..., None]  # weighted column means
        mc = mu[..., constant]
        ok = np.abs(mc) > 0
        ratio = np.where(ok[..., None], -mu / np.where(ok, mc, 1.0)[..., None], 0.0)
        ratio[..., constant] = 0.0
        T[..., constant, :] += ratio
    if cond.scale:
        Ap = A @ T if not batched else np.einsum("pnk,pkl->pnl", A, T)
        d = np.sqrt(np.einsum("...n,...nk->...k", w, Ap * Ap))
        d = np.where(d > 0, d, 1.0)
        T = T / d[..., None, :]
    return T


def _auto_lambda(s_max2, s_min2, kappa):
    """Smallest lambda with sqrt((s_max2 + l) / (s_min2 + l)) <= kappa."""
    k2 = kappa * kappa
    return np.maximum((s_max2 - k2 * s_min2) / (k2 - 1.0), 0.0)


# --------------------------------------------------------------------------------------------
# one shared matrix


def condition_report(A: np.ndarray, *, conditioning: Conditioning | None = None, constant=None) -> dict:
    """Condition facts of a shared design matrix.

    Parameters
    ----------
    A : (N, K) ndarray
    conditioning : Conditioning
    constant : int or None
        Index of the constant column.

    Returns
    -------
    dict
        ``condition`` (2-norm condition number of A; ``inf`` becomes ``1e300``),
        ``condition_conditioned`` (after centring and scaling), ``rank`` (effective rank at the
        cut-off), ``singular_values`` (of the conditioned A, list).
    """
    cond = conditioning or Conditioning()
    A = np.asarray(A, dtype=np.float64)
    s_raw = np.linalg.svd(A, compute_uv=False)
    T = _transform(A, None, cond, constant)
    s = np.linalg.svd(A @ T, compute_uv=False)
    cut = cond.cutoff(*A.shape, np.float64)

    def _c(sv):
        return float(sv[0] / sv[-1]) if sv[-1] > 0 else 1e300

    return {
        "condition": _c(s_raw),
        "condition_conditioned": _c(s),
        "rank": int(np.sum(s > cut * s[0])) if s[0] > 0 else 0,
        "singular_values": [float(v) for v in s],
    }


def pseudo_inverse(
    A: np.ndarray,
    *,
    solver: str = "qr",
    conditioning: Conditioning | None = None,
    constant: int | None = None,
    dtype=np.float64,
) -> tuple[np.ndarray, dict]:
    """Factor a shared A once: the matrix X with ``p = X y`` for every pixel.

    Parameters
    ----------
    A : (N, K) array_like
    solver : {'necf', 'qr', 'svd'}
    conditioning : Conditioning
    constant : int or None
    dtype : float32 or float64
        Precision of the factorisation.

    Returns
    -------
    X : (K, N) ndarray of ``dtype``
    info : dict
        ``rank_deficient`` (bool: solved by the truncated SVD), ``lambda`` (applied ridge),
        ``rank``, ``condition``, ``condition_conditioned``.
    """
    cond = conditioning or Conditioning()
    A = np.asarray(A, dtype=dtype)
    N, K = A.shape
    T = _transform(A, None, cond, constant)
    Ap = A @ T
    U, s, Vt = np.linalg.svd(Ap, full_matrices=False)
    cut = cond.cutoff(N, K, dtype)
    rank = int(np.sum(s > cut * s[0])) if s[0] > 0 else 0
    if cond.tikhonov == "auto":
        lam = float(_auto_lambda(s[0] ** 2, s[-1] ** 2, cond.max_condition))
    else:
        lam = float(cond.tikhonov)
    rank_deficient = rank < K
    if solver == "necf" and not rank_deficient:
        G = Ap.T @ Ap + lam * np.eye(K, dtype=dtype)
        try:
            c = np.linalg.cholesky(G)
            # Cholesky pivots relative to the largest: like the batched check
            piv = np.diag(c) ** 2
            if piv.min() <= cut * piv.max():
                raise np.linalg.LinAlgError("pivot")
            # triangular solves (numpy's LAPACK: scipy's trtrs has a large per-call overhead)
            Xp = np.linalg.solve(c.T, np.linalg.solve(c, Ap.T))
        except np.linalg.LinAlgError:
            rank_deficient = True
    elif solver == "qr" and not rank_deficient:
        Aa = np.vstack([Ap, np.sqrt(lam) * np.eye(K, dtype=dtype)]) if lam > 0 else Ap
        Q, R, piv = scipy.linalg.qr(Aa, mode="economic", pivoting=True, check_finite=False)
        rd = np.abs(np.diag(R))
        if rd.min() <= cut * rd.max():
            rank_deficient = True
        else:
            Z = np.linalg.solve(R, Q.T)[:, :N]  # R upper triangular, non-singular here
            Xp = np.empty_like(Z)
            Xp[piv] = Z
    elif solver not in ("necf", "qr", "svd"):
        raise ParameterError(f"solver={solver!r} has no shared pseudo-inverse; use necf, qr or svd")
    if solver == "svd" or rank_deficient:
        keep = s > cut * s[0]
        f = np.where(keep, s / (s * s + lam), 0.0).astype(dtype)
        Xp = (Vt.T * f) @ U.T
    X = (T @ Xp).astype(dtype, copy=False)
    info = {
        "rank_deficient": bool(rank_deficient),
        "lambda": lam,
        "rank": rank,
        "condition_conditioned": float(s[0] / s[-1]) if s[-1] > 0 else 1e300,
    }
    return X, info


# --------------------------------------------------------------------------------------------
# batched small systems


def _chol_batched(G: np.ndarray, tol: float):
    """Cholesky of stacked SPD (P, K, K); returns (Lower, ok) with ok False where a pivot failed."""
    P, K, _ = G.shape
    Lm = np.zeros_like(G)
    ok = np.ones(P, dtype=bool)
    dmax = np.maximum(np.max(np.einsum("pkk->pk", G), axis=1), np.finfo(G.dtype).tiny)
    for j in range(K):
        s = G[:, j, j] - np.einsum("pk,pk->p", Lm[:, j, :j], Lm[:, j, :j])
        bad = ~(s > tol * dmax)
        ok &= ~bad
        d = np.sqrt(np.where(bad, dmax, s))
        Lm[:, j, j] = d
        if j + 1 < K:
            Lm[:, j + 1 :, j] = (
                G[:, j + 1 :, j] - np.einsum("pik,pk->pi", Lm[:, j + 1 :, :j], Lm[:, j, :j])
            ) / d[:, None]
    return Lm, ok


def _forward(Lm, b):
    y = np.empty_like(b)
    for i in range(b.shape[1]):
        y[:, i] = (b[:, i] - np.einsum("pk,pk->p", Lm[:, i, :i], y[:, :i])) / Lm[:, i, i]
    return y


def _backward(U, b):
    """Solve U x = b for upper-triangular stacked U (P, K, K)."""
    K = b.shape[1]
    x = np.empty_like(b)
    for i in range(K - 1, -1, -1):
        x[:, i] = (b[:, i] - np.einsum("pk,pk->p", U[:, i, i + 1 :], x[:, i + 1 :])) / U[:, i, i]
    return x


def _svd_solve(Aw, yw, cut, lam):
    """Minimum-norm truncated-SVD solution of stacked (P, N, K) systems; lam (P,) or scalar."""
    U, s, Vt = np.linalg.svd(Aw, full_matrices=False)
    keep = s > cut * s[:, :1]
    lam = np.broadcast_to(np.asarray(lam, dtype=Aw.dtype), (Aw.shape[0],))[:, None]
    f = np.where(keep, s / np.where(keep, s * s + lam, 1.0), 0.0)
    uty = np.einsum("pnk,pn->pk", U, yw)
    return np.einsum("pkl,pk->pl", Vt, f * uty), keep.sum(axis=1)


def _solve_batched(A, Y, W, solver, cond: Conditioning, constant, dtype):
    """Weighted least squares for stacked systems.

    A (N, K) shared or (P, N, K); Y (P, N); W (P, N) weights >= 0. Returns (coef, rank_def, reg).
    """
    P, N = Y.shape
    K = A.shape[-1]
    A = A.astype(dtype, copy=False)
    W = W.astype(dtype, copy=False)
    Y = Y.astype(dtype, copy=False)
    cut = cond.cutoff(N, K, dtype)
    G0 = _gram(W, A)  # A^T W A per pixel (P, K, K)
    if A.ndim == 2:
        # weighted column statistics for a shared A, without materialising (P, N, K)
        T = _transform_shared_weighted(A, W, cond, constant, G0)
        Ab = A
    else:
        T = _transform(A, W, cond, constant)
        Ab = A
    rank_def = np.zeros(P, dtype=bool)
    lam = np.zeros(P, dtype=dtype)
    if solver == "necf" or cond.tikhonov == "auto":
        G = np.swapaxes(T, 1, 2) @ G0 @ T  # T^T A^T W A T
        G = 0.5 * (G + np.swapaxes(G, 1, 2))
        if cond.tikhonov == "auto":
            ev = np.linalg.eigvalsh(G)
            lam = _auto_lambda(ev[:, -1], np.maximum(ev[:, 0], 0.0), cond.max_condition).astype(dtype)
        else:
            lam[:] = cond.tikhonov
    else:
        lam[:] = cond.tikhonov
    reg = lam > 0
    if Ab.ndim == 2:
        rhs = (W * Y) @ Ab
    else:
        rhs = (Ab * (W * Y)[:, :, None]).sum(axis=1)
    rhs = (rhs[:, None, :] @ T)[:, 0, :]  # T^T A^T W y

    def _aw():
        sw = np.sqrt(W)
        Ap = np.matmul(Ab[None] if Ab.ndim == 2 else Ab, T)
        return Ap * sw[:, :, None], Y * sw

    if solver == "necf":
        Gr = G + lam[:, None, None] * np.eye(K, dtype=dtype)
        Lm, ok = _chol_batched(Gr, cut)
        q = _backward(np.swapaxes(Lm, 1, 2), _forward(Lm, rhs))
        bad = ~ok
    elif solver == "qr":
        Aw, yw = _aw()
        if np.any(reg):
            ridge = np.sqrt(lam)[:, None, None] * np.eye(K, dtype=dtype)
            Aw = np.concatenate([Aw, ridge], axis=1)
            yw = np.concatenate([yw, np.zeros((P, K), dtype=dtype)], axis=1)
        Q, R = np.linalg.qr(Aw, mode="reduced")
        rd = np.abs(np.einsum("pkk->pk", R))
        bad = ~(rd.min(axis=1) > cut * rd.max(axis=1))
        Rs = R.copy()
        idx = np.arange(K)
        if np.any(bad):
            Rs[np.flatnonzero(bad)[:, None], idx, idx] = 1.0
        q = _backward(Rs, np.einsum("pnk,pn->pk", Q, yw))
    elif solver == "svd":
        Aw, yw = _aw()
        q, rk = _svd_solve(Aw, yw, cut, lam)
        bad = np.zeros(P, dtype=bool)
        rank_def |= rk < K
    else:  # pragma: no cover - dispatch guards this
        raise ParameterError(f"solver={solver!r}")
    if np.any(bad):
        Aw, yw = _aw()
        q[bad], _ = _svd_solve(Aw[bad], yw[bad], cut, lam[bad])
        rank_def |= bad
    coef = (T @ q[:, :, None])[:, :, 0]
    return coef.astype(dtype, copy=False), rank_def, reg


def _gram(W: np.ndarray, A: np.ndarray) -> np.ndarray:
    """``A^T diag(w) A`` per pixel: W (P, N); A (N, K) shared (one BLAS product) or (P, N, K)."""
    if A.ndim == 2:
        N, K = A.shape
        outer = (A[:, :, None] * A[:, None, :]).reshape(N, K * K)
        return (W @ outer).reshape(W.shape[0], K, K)
    return np.matmul(np.swapaxes(A * W[:, :, None], 1, 2), A)


def _transform_shared_weighted(A, W, cond: Conditioning, constant, G=None):
    """Per-pixel T for a shared A (N, K) and per-pixel weights W (P, N), without (P, N, K)."""
    P = W.shape[0]
    K = A.shape[1]
    dt = A.dtype
    T = np.broadcast_to(np.eye(K, dtype=dt), (P, K, K)).copy()
    sw = np.maximum(W.sum(axis=1), np.finfo(dt).tiny)
    if cond.centre and constant is not None:
        mu = (W @ A) / sw[:, None]
        mc = mu[:, constant]
        ok = np.abs(mc) > 0
        ratio = np.where(ok[:, None], -mu / np.where(ok, mc, 1.0)[:, None], 0.0)
        ratio[:, constant] = 0.0
        T[:, constant, :] += ratio
    if cond.scale:
        # ||sqrt(w) A t_k||^2 = t_k^T (A^T W A) t_k
        if G is None:
            G = _gram(W, A)
        d2 = np.einsum("pki,pkl,pli->pi", T, G, T, optimize=True)
        d = np.sqrt(np.maximum(d2, 0.0))
        d = np.where(d > 0, d, 1.0)
        T = T / d[:, None, :]
    return T


# --------------------------------------------------------------------------------------------
# public entry


def predict(A: np.ndarray, coef: np.ndarray) -> np.ndarray:
    """The fitted values ``A p`` per pixel.

    Parameters
    ----------
    A : (N, K) or (P, N, K) ndarray
    coef : (P, K) ndarray

    Returns
    -------
    (P, N) ndarray
    """
    if A.ndim == 2:
        return coef @ A.T.astype(coef.dtype, copy=False)
    return np.einsum("pnk,pk->pn", A.astype(coef.dtype, copy=False), coef)


def _check(A, Y, weights, solver):
    if solver not in SOLVERS:
        raise ParameterError(f"solver={solver!r} is not a known solver; use one of {', '.join(SOLVERS)}")
    if Y.ndim != 2:
        raise FitError(f"values must have shape (pixels, samples); got {Y.shape}")
    N = Y.shape[1]
    if A.ndim == 2:
        ok = A.shape[0] == N
    elif A.ndim == 3:
        ok = A.shape[:2] == Y.shape
    else:
        ok = False
    if not ok:
        raise FitError(f"design matrix of shape {A.shape} does not match values of shape {Y.shape}")
    K = A.shape[-1]
    if N < K:
        raise FitError(f"{N} samples (lights) but the basis has {K} terms; at least {K} are needed")
    if weights is not None and weights.shape != Y.shape:
        raise FitError(f"weights of shape {weights.shape} do not match values of shape {Y.shape}")


def solve(
    A: np.ndarray,
    Y: np.ndarray,
    *,
    weights: np.ndarray | None = None,
    solver: str = "qr",
    conditioning: Conditioning | None = None,
    constant: int | None = None,
    dtype=np.float64,
    lts: LTSOptions | None = None,
) -> SolveResult:
    """Least-squares coefficients for every pixel.

    .. math::

        \\hat p = \\arg\\min_p \\sum_i w_i (A_i p - y_i)^2

    Parameters
    ----------
    A : (N, K) or (P, N, K) array_like
        Design matrix, shared by every pixel or one per pixel.
    Y : (P, N) array_like
        Values per pixel and sample.
    weights : (P, N) bool or float array_like, optional
        Sample weights (False / 0 = masked). None: every sample counts.
    solver : {'necf', 'qr', 'svd', 'lts'}
    conditioning : Conditioning
    constant : int or None
        Index of A's constant column (for centring).
    dtype : float32 or float64
        Working precision.
    lts : LTSOptions
        Options of the ``lts`` solver.

    Returns
    -------
    SolveResult
    """
    dtype = np.dtype(dtype).type
    if dtype not in (np.float32, np.float64):
        raise ParameterError(f"dtype={np.dtype(dtype).name!r}: use float32 or float64")
    cond = conditioning or Conditioning()
    A = np.asarray(A)
    Y = np.asarray(Y, dtype=dtype)
    _check(A, Y, weights, solver)
    P, N = Y.shape
    K = A.shape[-1]
    A = A.astype(dtype, copy=False)
    info = {}
    if A.ndim == 2:
        info = condition_report(A, conditioning=cond, constant=constant)
        info.pop("singular_values")
    if solver == "lts":
        return _lts(A, Y, weights, cond, constant, dtype, lts or LTSOptions(), info)
    coef = np.zeros((P, K), dtype=dtype)
    rank_def = np.zeros(P, dtype=bool)
    reg = np.zeros(P, dtype=bool)
    if weights is None:
        full = np.ones(P, dtype=bool)
        W = None
    else:
        W = np.asarray(weights)
        full = np.all(W == 1, axis=1) if W.dtype != bool else np.all(W, axis=1)
    if A.ndim == 2 and np.any(full):
        X, sinfo = pseudo_inverse(A, solver=solver, conditioning=cond, constant=constant, dtype=dtype)
        if full.all():  # the common case: no fancy-indexed copy of Y
            coef = Y @ X.T
        else:
            coef[full] = Y[full] @ X.T
        rank_def[full] = sinfo["rank_deficient"]
        reg[full] = sinfo["lambda"] > 0
        info["lambda"] = sinfo["lambda"]
        rest = ~full
    else:
        rest = np.ones(P, dtype=bool) if A.ndim == 3 or W is None else ~full
        if A.ndim == 3 and W is None:
            W = np.ones((P, N), dtype=dtype)
    if A.ndim == 2 and W is not None and W.dtype == bool and np.any(rest):
        # pixels sharing a mask share the masked matrix: factor it once per common pattern
        idx = np.flatnonzero(rest)
        keys = np.packbits(W[idx], axis=1)
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        inverse = inverse.ravel()
        for g in np.flatnonzero(counts >= _MIN_GROUP):
            members = idx[inverse == g]
            m = W[members[0]]
            if m.sum() < K:
                continue
            X, sinfo = pseudo_inverse(A[m], solver=solver, conditioning=cond, constant=constant, dtype=dtype)
            coef[members] = Y[members][:, m] @ X.T
            rank_def[members] = sinfo["rank_deficient"]
            reg[members] = sinfo["lambda"] > 0
            rest[members] = False
    # the batched systems in slices of _BATCH pixels: bounded memory for (P, N, K) temporaries
    for sl in np.array_split(np.flatnonzero(rest), max(1, -(-int(rest.sum()) // _BATCH))):
        if sl.size == 0:
            continue
        Ar = A[sl] if A.ndim == 3 else A
        Wr = (W[sl] if W is not None else np.ones((sl.size, N))).astype(dtype)
        c, rd, rg = _solve_batched(Ar, Y[sl], Wr, solver, cond, constant, dtype)
        coef[sl], rank_def[sl], reg[sl] = c, rd, rg
    return SolveResult(coef, rank_def, reg, np.zeros(P, dtype=bool), None, info)


#: Pixels per slice of the batched per-pixel path (a (slice, N, K) float64 temporary is ~40 MB
#: for N = 100 lights, K = 6).
_BATCH = 8192


#: Pixels with the same mask are solved with one shared factorisation when at least this many
#: share it (below, the batched per-pixel path is cheaper). Both give the same solution.
_MIN_GROUP = 8


# --------------------------------------------------------------------------------------------
# least trimmed squares


def _trimmed(r2: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Sum of the h smallest values per row of r2 (P, N); h (P,) ints >= 1."""
    kth = np.unique(h - 1)
    part = np.partition(r2, kth, axis=1)
    if kth.size == 1:
        return part[:, : kth[0] + 1].sum(axis=1)
    cs = np.cumsum(part, axis=1)
    return np.take_along_axis(cs, (h - 1)[:, None], axis=1)[:, 0]


def _kth_smallest(r2: np.ndarray, h: np.ndarray) -> np.ndarray:
    kth = np.unique(h - 1)
    part = np.partition(r2, kth, axis=1)
    return np.take_along_axis(part, (h - 1)[:, None], axis=1)[:, 0]


def _elemental_subsets(A: np.ndarray, opts: LTSOptions, cond: Conditioning, constant):
    """Random subsets of K sample indices with a well-conditioned (shared) A; fixed seed."""
    N, K = A.shape[-2:]
    rng = np.random.default_rng(opts.seed)
    subsets = []
    tries = 0
    want = opts.n_starts(K)
    while len(subsets) < want and tries < 20 * max(want, 1):
        tries += 1
        S = np.sort(rng.choice(N, size=K, replace=False))
        if A.ndim == 3:
            # per-pixel A: no shared matrix to check, and the subsets must not depend on the
            # block's pixels (blocks = whole image); a degenerate start simply loses
            subsets.append(S)
            continue
        rep = condition_report(np.asarray(A[S], dtype=np.float64), conditioning=cond, constant=constant)
        if rep["condition_conditioned"] < 1e3:
            subsets.append(S)
    return subsets


def _lts(A, Y, weights, cond: Conditioning, constant, dtype, opts: LTSOptions, info):
    P, N = Y.shape
    K = A.shape[-1]
    valid = np.ones((P, N), dtype=bool) if weights is None else (np.asarray(weights) > 0)
    n = valid.sum(axis=1)
    if opts.fraction is None:
        h = (n + K + 1) // 2
    else:
        h = np.ceil(opts.fraction * n).astype(np.int64)
    h = np.clip(h, min(K, N), np.maximum(n, 1)).astype(np.int64)
    inf = np.array(np.inf, dtype=dtype)

    all_valid = bool(valid.all())
    AT = np.ascontiguousarray(A.T) if A.ndim == 2 else None

    def objective(coef):
        # start selection by the h-th smallest squared residual (the LMS criterion: one
        # partition, no sum); the C-steps below minimise the trimmed sum itself
        r2 = coef @ AT if AT is not None else predict(A, coef)
        r2 -= Y
        r2 *= r2
        if not all_valid:
            r2[~valid] = inf
        return _kth_smallest(r2, h), r2

    # start 0: weighted least squares over the valid samples
    base = solve(A, Y, weights=valid, solver="qr", conditioning=cond, constant=constant, dtype=dtype)
    best = base.coef.copy()
    best_obj, _ = objective(best)
    for S in _elemental_subsets(A, opts, cond, constant):
        usable = np.all(valid[:, S], axis=1)
        if not np.any(usable):
            continue
        if A.ndim == 2:
            try:
                Xs = np.linalg.inv(A[S].astype(np.float64)).astype(dtype)
            except np.linalg.LinAlgError:
                continue
            c = Y[:, S] @ Xs.T
        else:
            c = np.einsum("pkn,pn->pk", np.linalg.pinv(A[:, S, :]), Y[:, S])
        o, _ = objective(c)
        o = np.where(usable & np.isfinite(o), o, inf)
        better = o < best_obj
        best[better] = c[better]
        best_obj = np.where(better, o, best_obj)

    # C-steps on the pixels that still move
    best_obj = _trimmed(np.where(valid, (predict(A, best) - Y) ** 2, inf), h)
    active = np.ones(P, dtype=bool)
    not_conv = np.zeros(P, dtype=bool)
    tol = 8 * np.finfo(dtype).eps
    for it in range(opts.max_iter):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        Aa = A if A.ndim == 2 else A[idx]
        r2 = (predict(Aa, best[idx]) - Y[idx]) ** 2
        r2 = np.where(valid[idx], r2, inf)
        thr = _kth_smallest(r2, h[idx])
        w = (r2 <= thr[:, None]) & valid[idx]
        c, _, _ = _solve_batched(Aa, Y[idx], w, "necf", cond, constant, dtype)
        r2n = np.where(valid[idx], (predict(Aa, c) - Y[idx]) ** 2, inf)
        o = _trimmed(r2n, h[idx])
        improved = o < best_obj[idx] * (1 - tol)
        upd = idx[improved]
        best[upd] = c[improved]
        best_obj[upd] = o[improved]
        active[:] = False
        active[upd] = True
        if it == opts.max_iter - 1:
            not_conv[upd] = True

    # reweighting: least squares on the samples within cutoff robust sigmas
    from scipy.stats import chi2  # lazy: scipy.stats takes 0.4 s to import, and only LTS needs it

    alpha = np.clip(h / np.maximum(n, 1), 1e-6, 1.0)
    q = chi2.ppf(alpha, 1)
    fac = np.where(alpha < 1.0, alpha / np.maximum(chi2.cdf(q, 3), 1e-300), 1.0)
    sigma = np.sqrt(np.maximum(best_obj, 0.0) / h * fac).astype(dtype)
    floor = 100 * np.finfo(dtype).eps * np.maximum(np.max(np.abs(np.where(valid, Y, 0)), axis=1), 1.0)
    sigma = np.maximum(sigma, floor)
    r = np.abs(predict(A, best) - Y)
    inl = valid & (r <= opts.cutoff * sigma[:, None])
    enough = inl.sum(axis=1) >= K
    final = best.copy()
    if np.any(enough):
        Ae = A if A.ndim == 2 else A[enough]
        c, rd, rg = _solve_batched(Ae, Y[enough], inl[enough], "necf", cond, constant, dtype)
        final[enough] = c
    inl[~enough] = valid[~enough]
    return SolveResult(final, base.rank_deficient.copy(), base.regularised.copy(), not_conv, inl, info)
