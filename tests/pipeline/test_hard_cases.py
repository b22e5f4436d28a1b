"""Hard cases stay numerically stable (issue 6): no NaN or Inf, each layer within a stated
tolerance of a float64 reference, or the pixel flagged with its reason.

The cases are built by :mod:`workers.bench.hardcases` (10 x 10 pixels each); the reference is
``numpy.linalg.lstsq`` per pixel on its valid samples, independent of :mod:`pipeline.solvers`.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.bases import design_matrix
from pipeline.errors import FitError
from pipeline.fit import FLAG_BITS, FitOptions, fit_stack
from pipeline.solvers import condition_report
from workers.bench.hardcases import build_cases, naive_g2_running_sums, reference_fit

CASES = build_cases()
LS_SOLVERS = ("necf", "qr", "svd")

# Tolerances on the fitted luminance A p at the sample lights (L is in [0, 1]). Layers are stored
# float32, so even a float64 fit is rounded to float32 (relative 6e-8 of coefficients of order 1).
# float32 working precision: eps32 = 6e-8 times the condition number after centring and scaling
# (at most ~35 for the well-posed cases here), times a few for accumulation over 40 samples:
# 1e-5. necf squares the condition number: 2e-5.
PRED_TOL = {("float64", "necf"): 1e-6, ("float64", "qr"): 1e-6, ("float64", "svd"): 1e-6,
            ("float32", "necf"): 2e-5, ("float32", "qr"): 1e-5, ("float32", "svd"): 1e-5}


def _fit(case, dtype, solver):
    opts = FitOptions(dtype=dtype, solver=solver, thresholds=(0.3, 0.6), **case.options)
    return fit_stack(case.stack, case.lights, options=opts)


def _all_finite(layers):
    return {k: bool(np.all(np.isfinite(v))) for k, v in layers.items()}


@pytest.mark.parametrize("name", sorted(CASES))
@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("solver", LS_SOLVERS + ("lts",))
def test_no_nan_or_inf_ever(name, dtype, solver):
    layers = _fit(CASES[name], dtype, solver)
    assert all(_all_finite(layers).values()), _all_finite(layers)
    n = layers["normals"]
    np.testing.assert_allclose(np.linalg.norm(n, axis=0), 1.0, atol=1e-5)  # unit, even when fallen back
    assert np.all(n[2] >= 0)


@pytest.mark.parametrize("name", sorted(CASES))
@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("solver", LS_SOLVERS)
def test_within_tolerance_of_float64_reference_or_flagged(name, dtype, solver):
    """Least-squares solvers: the fitted luminance and G2 agree with the reference per pixel,
    unless the pixel carries a reason flag. (``lts`` is a different estimator: it trims the gloss,
    so it is compared with least squares only in the accuracy benchmark.)"""
    case = CASES[name]
    layers = _fit(case, dtype, solver)
    ref = reference_fit(case.stack, case.lights)
    A = design_matrix(case.lights, "ptm")
    P = ref["coef"].shape[0]
    coef = layers["coefficients"].reshape(6, P).T.astype(np.float64)
    flags = layers["flags"].ravel()
    ok = flags == 0
    tol = PRED_TOL[(dtype, solver)]
    dpred = np.abs(coef @ A.T - ref["fitted"]).max(axis=1)
    bad = ok & (dpred > tol)
    assert not np.any(bad), f"{bad.sum()} unflagged pixels off by up to {dpred[bad].max():.2e} (tol {tol})"
    # G2 = mean r^2: an error dr in the residuals moves it by at most 2 sqrt(G2) dr + dr^2
    g2, g2_ref = layers["g2"].ravel().astype(np.float64), ref["g2"]
    g2_tol = 2 * np.sqrt(g2_ref) * tol + tol**2 + 1e-7 * g2_ref  # + float32 storage of G2
    bad = ok & (np.abs(g2 - g2_ref) > g2_tol)
    assert not np.any(bad), f"G2 off by {np.abs(g2 - g2_ref)[bad].max():.2e} on {bad.sum()} pixels"


#: Least share of a case's pixels outside its ``marked`` ones that a fit leaves unflagged (so the
#: tolerance test above, which skips flagged pixels, cannot pass by flagging them all): 1 unless the
#: case flags more by design. coplanar: every pixel is rank deficient; 16-bit-extremes: its rows of
#: 0 (black) and of 65535 (saturated), 20 of 100; flat: the 3 pixels beside the 3x3 patch whose PTM
#: maximum is on the patch's rim fall back too.
UNFLAGGED_FLOOR = {"coplanar": 0.0, "16-bit-extremes": 0.8, "flat": 0.95}


@pytest.mark.parametrize("name", sorted(CASES))
@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("solver", LS_SOLVERS)
def test_most_pixels_are_fitted_unflagged(name, dtype, solver):
    case = CASES[name]
    flags = _fit(case, dtype, solver)["flags"].ravel()
    unmarked = np.ones(flags.size, bool) if case.marked is None else ~np.asarray(case.marked).ravel()
    share = float(np.mean(flags[unmarked] == 0))
    assert share >= UNFLAGGED_FLOOR.get(name, 1.0), f"only {share:.0%} of the pixels unflagged"


@pytest.mark.parametrize("name", [n for n, c in CASES.items() if c.expect_flag])
@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("solver", LS_SOLVERS + ("lts",))
def test_expected_reason_is_flagged(name, dtype, solver):
    case = CASES[name]
    layers = _fit(case, dtype, solver)
    bit = FLAG_BITS[case.expect_flag]
    has = (layers["flags"] >> bit & 1).astype(bool)
    where = case.marked if case.marked is not None else np.ones(has.shape, bool)
    assert np.all(has[where]), f"{(~has[where]).sum()} of {where.sum()} pixels lack {case.expect_flag!r}"


def test_black_and_saturated_pixels_get_documented_fallbacks():
    layers = _fit(CASES["black"], "float32", "qr")
    mark = CASES["black"].marked
    assert np.all(layers["coefficients"][:, mark] == 0)
    np.testing.assert_allclose(layers["rgb"][:, mark], 1.0)  # neutral colour
    n = layers["normals"][:, mark]
    np.testing.assert_allclose(n, np.broadcast_to(np.array([0, 0, 1.0])[:, None], n.shape))
    sat = _fit(CASES["saturated"], "float32", "qr")
    assert np.all(sat["mean"][CASES["saturated"].marked] > 0.99)  # MV counts every sample


def test_condition_numbers_are_reported():
    """The free-hand one-sided and near-zenith sets are worse conditioned than a spread dome,
    and centring + scaling the columns improves every case."""
    conds = {}
    for name in ("one-sided", "near-zenith", "half-masked", "coplanar"):
        rep = condition_report(design_matrix(CASES[name].lights, "ptm"),
                               conditioning=FitOptions().conditioning, constant=5)
        conds[name] = rep
        print(f"{name}: cond(A) = {rep['condition']:.3g}, after centring+scaling "
              f"{rep['condition_conditioned']:.3g}, rank {rep['rank']}")
        assert rep["condition_conditioned"] <= rep["condition"]
    assert conds["one-sided"]["condition"] > 10 * conds["half-masked"]["condition"]
    assert conds["near-zenith"]["condition"] > 10 * conds["half-masked"]["condition"]
    assert conds["coplanar"]["rank"] < 6 or conds["coplanar"]["condition"] > 1e6


def test_g2_from_residuals_beats_running_sums_in_float32():
    case = CASES["g2-cancellation"]
    ref = reference_fit(case.stack, case.lights)
    ours = _fit(case, "float32", "qr")["g2"].ravel().astype(np.float64)
    naive = naive_g2_running_sums(ref["L"], ref["fitted"]).astype(np.float64)
    err_ours = np.abs(ours - ref["g2"]) / ref["g2"]
    err_naive = np.abs(naive - ref["g2"]) / ref["g2"]
    print(f"G2 ~ {np.median(ref['g2']):.2e}: relative error residuals {np.median(err_ours):.1e}, "
          f"running sums {np.median(err_naive):.1e}")
    assert np.median(err_ours) < 1e-3  # residual form: float32 rounding of r, relative ~1e-4
    assert np.median(err_naive) > 100 * np.median(err_ours)  # cancellation of terms ~ 0.8


@pytest.mark.parametrize("basis,minimum", [("ptm", 6), ("hsh2", 4), ("hsh3", 9)])
def test_fewer_lights_than_the_basis_needs_is_refused(basis, minimum):
    case = CASES["half-masked"]
    n = minimum - 1
    with pytest.raises(FitError, match=rf"^{n} lights but basis '{basis}' has {minimum} terms: at least {minimum}"):
        fit_stack(case.stack[:n], case.lights[:n], options=FitOptions(basis=basis))
