"""Conditioning transforms: the change of variables ``A' = A T`` that centres and scales A's columns."""

from __future__ import annotations

import numpy as np

from pipeline.solvers.model import Conditioning


def transform(A: np.ndarray, w: np.ndarray | None, cond: Conditioning, constant: int | None):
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


def auto_lambda(s_max2, s_min2, kappa):
    """Smallest lambda with sqrt((s_max2 + l) / (s_min2 + l)) <= kappa."""
    k2 = kappa * kappa
    return np.maximum((s_max2 - k2 * s_min2) / (k2 - 1.0), 0.0)


def gram(W: np.ndarray, A: np.ndarray) -> np.ndarray:
    """``A^T diag(w) A`` per pixel: W (P, N); A (N, K) shared (one BLAS product) or (P, N, K)."""
    if A.ndim == 2:
        N, K = A.shape
        outer = (A[:, :, None] * A[:, None, :]).reshape(N, K * K)
        return (W @ outer).reshape(W.shape[0], K, K)
    return np.matmul(np.swapaxes(A * W[:, :, None], 1, 2), A)


def transform_shared_weighted(A, W, cond: Conditioning, constant, G=None):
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
            G = gram(W, A)
        d2 = np.einsum("pki,pkl,pli->pi", T, G, T, optimize=True)
        d = np.sqrt(np.maximum(d2, 0.0))
        d = np.where(d > 0, d, 1.0)
        T = T / d[:, None, :]
    return T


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
    T = transform(A, None, cond, constant)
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
