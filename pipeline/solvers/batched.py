"""Batched small systems: one weighted least-squares system per pixel, vectorised over the pixels."""

from __future__ import annotations

import numpy as np

from pipeline.errors import ParameterError
from pipeline.solvers.conditioning import auto_lambda, gram, transform, transform_shared_weighted
from pipeline.solvers.model import Conditioning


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


def svd_solve(Aw, yw, cut, lam):
    """Minimum-norm truncated-SVD solution of stacked (P, N, K) systems; lam (P,) or scalar."""
    U, s, Vt = np.linalg.svd(Aw, full_matrices=False)
    keep = s > cut * s[:, :1]
    lam = np.broadcast_to(np.asarray(lam, dtype=Aw.dtype), (Aw.shape[0],))[:, None]
    f = np.where(keep, s / np.where(keep, s * s + lam, 1.0), 0.0)
    uty = np.einsum("pnk,pn->pk", U, yw)
    return np.einsum("pkl,pk->pl", Vt, f * uty), keep.sum(axis=1)


def solve_batched(A, Y, W, solver, cond: Conditioning, constant, dtype):
    """Weighted least squares for stacked systems.

    A (N, K) shared or (P, N, K); Y (P, N); W (P, N) weights >= 0. Returns (coef, rank_def, reg).
    """
    P, N = Y.shape
    K = A.shape[-1]
    A = A.astype(dtype, copy=False)
    W = W.astype(dtype, copy=False)
    Y = Y.astype(dtype, copy=False)
    cut = cond.cutoff(N, K, dtype)
    G0 = gram(W, A)  # A^T W A per pixel (P, K, K)
    if A.ndim == 2:
        # weighted column statistics for a shared A, without materialising (P, N, K)
        T = transform_shared_weighted(A, W, cond, constant, G0)
        Ab = A
    else:
        T = transform(A, W, cond, constant)
        Ab = A
    rank_def = np.zeros(P, dtype=bool)
    lam = np.zeros(P, dtype=dtype)
    if solver == "necf" or cond.tikhonov == "auto":
        G = np.swapaxes(T, 1, 2) @ G0 @ T  # T^T A^T W A T
        G = 0.5 * (G + np.swapaxes(G, 1, 2))
        if cond.tikhonov == "auto":
            ev = np.linalg.eigvalsh(G)
            lam = auto_lambda(ev[:, -1], np.maximum(ev[:, 0], 0.0), cond.max_condition).astype(dtype)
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
        q, rk = svd_solve(Aw, yw, cut, lam)
        bad = np.zeros(P, dtype=bool)
        rank_def |= rk < K
    else:  # pragma: no cover - dispatch guards this
        raise ParameterError(f"solver={solver!r}")
    if np.any(bad):
        Aw, yw = _aw()
        q[bad], _ = svd_solve(Aw[bad], yw[bad], cut, lam[bad])
        rank_def |= bad
    coef = (T @ q[:, :, None])[:, :, 0]
    return coef.astype(dtype, copy=False), rank_def, reg
