"""One design matrix shared by every pixel: factored once into a pseudo-inverse."""

from __future__ import annotations

import numpy as np

from pipeline.errors import ParameterError
from pipeline.solvers.conditioning import auto_lambda, transform
from pipeline.solvers.model import Conditioning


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
    T = transform(A, None, cond, constant)
    Ap = A @ T
    U, s, Vt = np.linalg.svd(Ap, full_matrices=False)
    cut = cond.cutoff(N, K, dtype)
    rank = int(np.sum(s > cut * s[0])) if s[0] > 0 else 0
    if cond.tikhonov == "auto":
        lam = float(auto_lambda(s[0] ** 2, s[-1] ** 2, cond.max_condition))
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
        import scipy.linalg  # lazy: scipy.linalg, loaded by the first pivoted QR (the command line's start does without it)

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
