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

from pipeline.solvers.conditioning import condition_report
from pipeline.solvers.lstsq import solve
from pipeline.solvers.model import FLOAT_DTYPES, SOLVERS, Conditioning, LTSOptions, SolveResult, predict
from pipeline.solvers.shared import pseudo_inverse

__all__ = [
    "FLOAT_DTYPES",
    "SOLVERS",
    "Conditioning",
    "LTSOptions",
    "SolveResult",
    "condition_report",
    "predict",
    "pseudo_inverse",
    "solve",
]
