"""The public entry: :func:`solve` dispatches each pixel to the cheapest exact path."""

from __future__ import annotations

import numpy as np

from pipeline.errors import FitError, ParameterError
from pipeline.solvers.batched import solve_batched
from pipeline.solvers.conditioning import condition_report
from pipeline.solvers.lts import lts_fit
from pipeline.solvers.model import SOLVERS, Conditioning, LTSOptions, SolveResult
from pipeline.solvers.shared import pseudo_inverse

#: Pixels per slice of the batched per-pixel path (a (slice, N, K) float64 temporary is ~40 MB
#: for N = 100 lights, K = 6).
_BATCH = 8192

#: Pixels with the same mask are solved with one shared factorisation when at least this many
#: share it (below, the batched per-pixel path is cheaper). Both give the same solution.
_MIN_GROUP = 8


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
    A = A.astype(dtype, copy=False)
    info = {}
    if A.ndim == 2:
        info = condition_report(A, conditioning=cond, constant=constant)
        info.pop("singular_values")
    how = {"solver": solver, "cond": cond, "constant": constant, "dtype": dtype}
    if solver == "lts":
        valid = np.ones((P, N), dtype=bool) if weights is None else (np.asarray(weights) > 0)
        base = solve(A, Y, weights=valid, solver="qr", conditioning=cond, constant=constant, dtype=dtype)
        return lts_fit(A, Y, valid, base, cond, constant, dtype, lts or LTSOptions(), info)
    out = SolveResult(np.zeros((P, A.shape[-1]), dtype=dtype), np.zeros(P, dtype=bool),
                      np.zeros(P, dtype=bool), np.zeros(P, dtype=bool), None, info)
    if weights is None:
        full = np.ones(P, dtype=bool)
        W = None
    else:
        W = np.asarray(weights)
        full = np.all(W == 1, axis=1) if W.dtype != bool else np.all(W, axis=1)
    if A.ndim == 2 and np.any(full):
        _solve_unmasked(A, Y, full, out, **how)
        rest = ~full
    else:
        rest = np.ones(P, dtype=bool) if A.ndim == 3 or W is None else ~full
        if A.ndim == 3 and W is None:
            W = np.ones((P, N), dtype=dtype)
    if A.ndim == 2 and W is not None and W.dtype == bool and np.any(rest):
        _solve_mask_groups(A, Y, W, rest, out, **how)
    _solve_in_slices(A, Y, W, rest, out, **how)
    return out


def _solve_unmasked(A, Y, full, out: SolveResult, *, solver, cond, constant, dtype):
    """The pixels with every sample (``full``) by one product with the shared pseudo-inverse."""
    X, sinfo = pseudo_inverse(A, solver=solver, conditioning=cond, constant=constant, dtype=dtype)
    if full.all():  # the common case: no fancy-indexed copy of Y
        out.coef = Y @ X.T
    else:
        out.coef[full] = Y[full] @ X.T
    out.rank_deficient[full] = sinfo["rank_deficient"]
    out.regularised[full] = sinfo["lambda"] > 0
    out.info["lambda"] = sinfo["lambda"]


def _solve_mask_groups(A, Y, W, rest, out: SolveResult, *, solver, cond, constant, dtype):
    """Pixels of ``rest`` sharing a boolean mask share the masked matrix: one factorisation per
    pattern at least ``_MIN_GROUP`` of them share; those pixels are taken out of ``rest``."""
    K = A.shape[-1]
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
        out.coef[members] = Y[members][:, m] @ X.T
        out.rank_deficient[members] = sinfo["rank_deficient"]
        out.regularised[members] = sinfo["lambda"] > 0
        rest[members] = False


def _solve_in_slices(A, Y, W, rest, out: SolveResult, *, solver, cond, constant, dtype):
    """The pixels of ``rest`` as batched systems, in slices of ``_BATCH`` pixels: bounded memory
    for the (P, N, K) temporaries."""
    N = Y.shape[1]
    for sl in np.array_split(np.flatnonzero(rest), max(1, -(-int(rest.sum()) // _BATCH))):
        if sl.size == 0:
            continue
        Ar = A[sl] if A.ndim == 3 else A
        Wr = (W[sl] if W is not None else np.ones((sl.size, N))).astype(dtype)
        c, rd, rg = solve_batched(Ar, Y[sl], Wr, solver, cond, constant, dtype)
        out.coef[sl], out.rank_deficient[sl], out.regularised[sl] = c, rd, rg
