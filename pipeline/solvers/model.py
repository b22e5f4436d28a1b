"""The solvers' vocabulary: solver names, float dtypes, the options, the result, and the model ``A p``."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import ParameterError

SOLVERS = ("necf", "qr", "svd", "lts")
FLOAT_DTYPES = {"float32": np.float32, "float64": np.float64}


@dataclass(frozen=True)
class Conditioning:
    """Conditioning remedies applied by every solver (see :mod:`pipeline.solvers`).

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
    """Options of the ``lts`` solver (see :mod:`pipeline.solvers`).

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
