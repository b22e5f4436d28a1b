"""Least trimmed squares (FAST-LTS style): elemental starts, C-steps, one reweighting step."""

from __future__ import annotations

import numpy as np

from pipeline.solvers.batched import solve_batched
from pipeline.solvers.conditioning import condition_report
from pipeline.solvers.model import Conditioning, LTSOptions, SolveResult, predict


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


def lts_fit(A, Y, valid, base: SolveResult, cond: Conditioning, constant, dtype, opts: LTSOptions, info):
    """The ``lts`` solver's fit of every pixel; ``base`` is the least-squares fit on the ``valid`` samples.

    The steps of :mod:`pipeline.solvers`: trimmed size ``h``, the best of the elemental starts and the
    base fit, C-steps until the trimmed sum stops decreasing, one reweighting step.
    """
    K = A.shape[-1]
    n = valid.sum(axis=1)
    h = _trimmed_size(n, K, Y.shape[1], opts)
    start = _best_start(A, Y, valid, h, base.coef, cond, constant, dtype, opts)
    best, best_obj, not_conv = _c_steps(A, Y, valid, h, start, cond, constant, dtype, opts)
    final, inl = _reweight(A, Y, valid, h, n, best, best_obj, cond, constant, dtype, opts)
    return SolveResult(final, base.rank_deficient.copy(), base.regularised.copy(), not_conv, inl, info)


def _trimmed_size(n: np.ndarray, K: int, N: int, opts: LTSOptions) -> np.ndarray:
    """h per pixel: ``floor((n + K + 1) / 2)`` of its ``n`` valid samples, or ``fraction * n``."""
    if opts.fraction is None:
        h = (n + K + 1) // 2
    else:
        h = np.ceil(opts.fraction * n).astype(np.int64)
    return np.clip(h, min(K, N), np.maximum(n, 1)).astype(np.int64)


def _best_start(A, Y, valid, h, coef, cond: Conditioning, constant, dtype, opts: LTSOptions):
    """Per pixel, the start (base fit or an elemental one) with the smallest h-th squared residual."""
    inf = np.array(np.inf, dtype=dtype)
    all_valid = bool(valid.all())
    AT = np.ascontiguousarray(A.T) if A.ndim == 2 else None

    def objective(coef):
        # start selection by the h-th smallest squared residual (the LMS criterion: one
        # partition, no sum); the C-steps minimise the trimmed sum itself
        r2 = coef @ AT if AT is not None else predict(A, coef)
        r2 -= Y
        r2 *= r2
        if not all_valid:
            r2[~valid] = inf
        return _kth_smallest(r2, h)

    best = coef.copy()
    best_obj = objective(best)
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
        o = objective(c)
        o = np.where(usable & np.isfinite(o), o, inf)
        better = o < best_obj
        best[better] = c[better]
        best_obj = np.where(better, o, best_obj)
    return best


def _c_steps(A, Y, valid, h, best, cond: Conditioning, constant, dtype, opts: LTSOptions):
    """Refit on the h samples with the smallest residuals while the trimmed sum decreases.

    Returns the coefficients, their trimmed sums and the pixels still improving at ``max_iter``.
    """
    P = Y.shape[0]
    inf = np.array(np.inf, dtype=dtype)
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
        c, _, _ = solve_batched(Aa, Y[idx], w, "necf", cond, constant, dtype)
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
    return best, best_obj, not_conv


def _reweight(A, Y, valid, h, n, best, best_obj, cond: Conditioning, constant, dtype, opts: LTSOptions):
    """Least squares on the samples within ``cutoff`` robust sigmas; returns (coef, inliers)."""
    from scipy.stats import chi2  # lazy: scipy.stats, loaded when _reweight() runs

    K = A.shape[-1]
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
        c, _, _ = solve_batched(Ae, Y[enough], inl[enough], "necf", cond, constant, dtype)
        final[enough] = c
    inl[~enough] = valid[~enough]
    return final, inl
