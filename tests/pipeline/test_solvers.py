"""Solvers: recovery of known coefficients (shared, masked, per-pixel A), LTS against outliers,
rank deficiency, Tikhonov, conditioning, errors."""

import time

import numpy as np
import pytest
from numpy.testing import assert_allclose

from pipeline.bases import design_matrix, get_basis
from pipeline.errors import FitError, ParameterError
from pipeline.solvers import Conditioning, LTSOptions, condition_report, pseudo_inverse, solve

from .fit_synth import dome_lights

SOLVERS = ("necf", "qr", "svd", "lts")
# float64: the systems are well conditioned (cond(A) ~ 6, ~1.6 after centring and scaling), so
# every solver reaches ~1e-14; 1e-9 leaves room for necf's squared condition number.
# float32: eps = 1.2e-7 times cond ~ 10 (necf: cond^2 of the centred/scaled A ~ 3) -> ~1e-6; 1e-4
# is the bound.
TOL = {np.float64: 1e-9, np.float32: 1e-4}


def _relerr(p, q):
    return np.max(np.linalg.norm(p - q, axis=1) / np.linalg.norm(q, axis=1))


@pytest.fixture(scope="module")
def ptm_case():
    rng = np.random.default_rng(3)
    lights = dome_lights(48)
    A = design_matrix(lights, "ptm")
    p = rng.normal(size=(500, 6))
    p[:, 5] += 2.0
    return A, p, p @ A.T, rng


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("solver", SOLVERS)
def test_recovery_shared(ptm_case, solver, dtype):
    A, p, Y, _ = ptm_case
    res = solve(A, Y, solver=solver, constant=5, dtype=dtype)
    assert res.coef.dtype == dtype
    assert _relerr(res.coef.astype(np.float64), p) < TOL[dtype]
    assert not res.rank_deficient.any()


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("solver", SOLVERS)
def test_recovery_masked_batched(ptm_case, solver, dtype):
    A, p, Y, rng = ptm_case
    W = rng.random(Y.shape) > 0.3  # ~30% of the samples masked, a different set per pixel
    Ybad = np.where(W, Y, 50.0)  # masked samples carry garbage: they must not count
    res = solve(A, Ybad, weights=W, solver=solver, constant=5, dtype=dtype)
    assert _relerr(res.coef.astype(np.float64), p) < TOL[dtype]


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("solver", SOLVERS)
def test_recovery_per_pixel_design(solver, dtype):
    rng = np.random.default_rng(4)
    P, N = 200, 40
    base = dome_lights(N)
    l = base[None] + rng.normal(scale=0.05, size=(P, N, 3))
    l /= np.linalg.norm(l, axis=-1, keepdims=True)
    A = design_matrix(l, "ptm")  # (P, N, 6)
    p = rng.normal(size=(P, 6))
    Y = np.einsum("pnk,pk->pn", A, p)
    res = solve(A, Y, solver=solver, constant=5, dtype=dtype)
    assert _relerr(res.coef.astype(np.float64), p) < TOL[dtype]


@pytest.mark.parametrize("basis", ["drew", "hsh2", "hsh3"])
def test_recovery_other_bases(basis):
    rng = np.random.default_rng(5)
    b = get_basis(basis)
    A = design_matrix(dome_lights(48), basis)
    p = rng.normal(size=(100, b.size))
    for solver in SOLVERS:
        res = solve(A, p @ A.T, solver=solver, constant=b.constant)
        assert _relerr(res.coef, p) < 1e-9, solver


def test_lts_recovers_with_25_percent_outliers_where_qr_does_not(ptm_case):
    A, p, Y, _ = ptm_case
    rng = np.random.default_rng(11)
    P, N = Y.shape
    out = np.argsort(rng.random((P, N)), axis=1) < N // 4  # exactly 12 of 48 per pixel
    Yo = Y + out * rng.choice([-1.0, 1.0], size=Y.shape) * rng.uniform(0.5, 3.0, size=Y.shape)
    t0 = time.perf_counter()
    qr = solve(A, Yo, solver="qr", constant=5)
    t_qr = time.perf_counter() - t0
    t0 = time.perf_counter()
    lts = solve(A, Yo, solver="lts", constant=5)
    t_lts = time.perf_counter() - t0
    e_qr = np.linalg.norm(qr.coef - p, axis=1) / np.linalg.norm(p, axis=1)
    e_lts = np.linalg.norm(lts.coef - p, axis=1) / np.linalg.norm(p, axis=1)
    print(f"25% outliers: qr median rel. error {np.median(e_qr):.3g}, lts max {e_lts.max():.3g}; "
          f"bare solve time lts/qr = {t_lts / t_qr:.0f}x (500 pixels)")
    # inliers are exact, so a correct LTS fit is exact up to rounding (1e-9 as above)
    assert e_lts.max() < 1e-9
    assert np.median(e_qr) > 1e-2  # least squares is pulled off by the outliers
    assert lts.inliers is not None
    # the reweighted fit keeps every inlier and drops every outlier
    assert np.array_equal(lts.inliers, ~out)


def test_lts_fraction_option(ptm_case):
    A, p, Y, _ = ptm_case
    res = solve(A, Y, solver="lts", constant=5, lts=LTSOptions(fraction=0.75, starts=5))
    assert _relerr(res.coef, p) < 1e-9
    with pytest.raises(ParameterError, match=r"lts_fraction=0.2 must be in \[0.5, 1\]"):
        LTSOptions(fraction=0.2)


@pytest.mark.parametrize("solver", ["necf", "qr", "svd"])
def test_duplicated_lights_rank_deficient_flagged_and_finite(solver):
    # 8 distinct lights repeated 6 times: rank 6 is fine; but 4 distinct directions only: rank < 6
    l = dome_lights(4)
    lights = np.repeat(l, 12, axis=0)
    A = design_matrix(lights, "ptm")
    rng = np.random.default_rng(0)
    Y = rng.random((50, 48))
    res = solve(A, Y, solver=solver, constant=5)
    assert res.rank_deficient.all()
    assert np.isfinite(res.coef).all()
    # the minimum-norm solution still fits the data in the least-squares sense: residual is
    # orthogonal to the columns of A (to rounding: 1e-10 on values of order 1)
    r = res.coef @ A.T - Y
    assert np.abs(r @ A).max() < 1e-10
    # masked (batched) path reports it too
    W = np.ones(Y.shape, bool)
    W[:, 0] = False
    res2 = solve(A, Y, weights=W, solver=solver, constant=5)
    assert res2.rank_deficient.all() and np.isfinite(res2.coef).all()


def test_conditioning_does_not_change_the_least_squares_solution():
    rng = np.random.default_rng(2)
    A = design_matrix(dome_lights(30, min_elev=60, max_elev=85), "ptm")  # lights near the zenith
    Y = rng.random((20, 30))
    ref = np.linalg.lstsq(A, Y.T, rcond=None)[0].T
    for c in (Conditioning(scale=False, centre=False), Conditioning()):
        for solver in ("qr", "svd", "necf"):
            res = solve(A, Y, solver=solver, conditioning=c, constant=5)
            assert_allclose(res.coef, ref, rtol=1e-7, atol=1e-8)


def test_centring_and_scaling_reduce_the_condition_number():
    A = design_matrix(dome_lights(30, min_elev=70, max_elev=85), "ptm")
    rep = condition_report(A, constant=5)
    raw = condition_report(A, conditioning=Conditioning(scale=False, centre=False), constant=5)
    print(f"lights 70-85 deg elevation: cond(A) {rep['condition']:.3g}, conditioned {rep['condition_conditioned']:.3g}")
    assert rep["condition_conditioned"] < rep["condition"] / 10
    assert raw["condition_conditioned"] == pytest.approx(raw["condition"], rel=1e-12)
    assert rep["rank"] == 6


def test_tikhonov_auto_caps_the_condition_number():
    A = design_matrix(dome_lights(30, min_elev=80, max_elev=88), "ptm")
    # without centring and scaling the near-zenith A is ill-conditioned (with them it is not:
    # see the test above), so ask for half its condition number to force a lambda > 0
    plain = Conditioning(scale=False, centre=False)
    kappa = condition_report(A, conditioning=plain, constant=5)["condition_conditioned"] / 2
    cond = Conditioning(scale=False, centre=False, tikhonov="auto", max_condition=kappa)
    X, info = pseudo_inverse(A, solver="svd", conditioning=cond, constant=5)
    s = np.asarray(condition_report(A, conditioning=cond, constant=5)["singular_values"])
    lam = info["lambda"]
    assert lam > 0
    assert np.sqrt((s[0] ** 2 + lam) / (s[-1] ** 2 + lam)) == pytest.approx(kappa, rel=1e-9)
    # the same lambda in every solver, shared and batched: identical ridge solutions
    rng = np.random.default_rng(1)
    Y = rng.random((10, 30))
    ref = solve(A, Y, solver="svd", conditioning=cond, constant=5).coef
    for solver in ("necf", "qr"):
        res = solve(A, Y, solver=solver, conditioning=cond, constant=5)
        assert res.regularised.all()
        assert_allclose(res.coef, ref, rtol=1e-8, atol=1e-10)
        resb = solve(A, Y, weights=np.ones(Y.shape) * 1.0 + 0 * Y, solver=solver, conditioning=cond, constant=5)
        assert_allclose(resb.coef, ref, rtol=1e-8, atol=1e-10)
    W = np.ones(Y.shape, bool)
    W[:, -1] = False
    for solver in ("necf", "qr", "svd"):
        res = solve(A, Y, weights=W, solver=solver, conditioning=cond, constant=5)
        assert res.regularised.all() and np.isfinite(res.coef).all()


def test_too_few_samples_refused_with_count_and_minimum():
    A = design_matrix(dome_lights(5), "ptm")
    with pytest.raises(FitError, match=r"5 samples \(lights\) but the basis has 6 terms; at least 6"):
        solve(A, np.zeros((3, 5)))


def test_unknown_solver_and_dtype():
    A = design_matrix(dome_lights(10), "ptm")
    with pytest.raises(ParameterError, match=r"solver='cholesky' is not a known solver; use one of necf, qr, svd, lts"):
        solve(A, np.zeros((3, 10)), solver="cholesky")
    with pytest.raises(ParameterError, match=r"dtype='float16': use float32 or float64"):
        solve(A, np.zeros((3, 10)), dtype=np.float16)
    with pytest.raises(ParameterError, match=r"tikhonov='big'"):
        Conditioning(tikhonov="big")


@pytest.mark.parametrize("solver", ["necf", "qr", "svd"])
def test_batched_slices_and_mask_groups_give_the_same_answer(ptm_case, solver, monkeypatch):
    import pipeline.solvers.lstsq as S

    A, p, Y, rng = ptm_case
    W = rng.random(Y.shape) > 0.2
    W[:200] = W[0]  # 200 pixels share one mask: solved with one shared factorisation
    ref = solve(A, Y, weights=W, solver=solver, constant=5).coef
    monkeypatch.setattr(S, "_BATCH", 37)  # uneven slices of the per-pixel path
    monkeypatch.setattr(S, "_MIN_GROUP", 10**9)  # and no mask groups
    res = solve(A, Y, weights=W, solver=solver, constant=5).coef
    # the same least-squares solutions by different factorisations: rounding (1e-12)
    assert_allclose(res, ref, rtol=0, atol=1e-12)
    assert _relerr(res, p) < 1e-9


def test_centring_and_scaling_make_float32_necf_accurate_on_one_sided_lights():
    # free-hand lights clustered on one side (azimuth +-40 deg, elevation 20-60 deg): the PTM
    # columns are nearly collinear and necf squares their condition number
    rng = np.random.default_rng(7)
    az = np.radians(rng.uniform(-40, 40, 40))
    el = np.radians(rng.uniform(20, 60, 40))
    lights = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    A = design_matrix(lights, "ptm")
    p = rng.normal(size=(300, 6)) * 0.3
    p[:, 5] += 0.5
    Y = p @ A.T
    ref = solve(A, Y, solver="svd", constant=5, dtype=np.float64).coef @ A.T
    err = {}
    for name, c in (("none", Conditioning(scale=False, centre=False)), ("centre+scale", Conditioning())):
        for solver in ("necf", "qr"):
            fit = solve(A, Y, solver=solver, conditioning=c, constant=5, dtype=np.float32).coef
            err[name, solver] = np.abs(fit.astype(np.float64) @ A.T - ref).max()
    rep = condition_report(A, constant=5)
    print(f"one-sided lights: cond(A) {rep['condition']:.3g} -> {rep['condition_conditioned']:.3g}; float32 "
          + ", ".join(f"{s} {n}: {e:.2g}" for (n, s), e in err.items()))
    assert err["centre+scale", "necf"] < err["none", "necf"] / 3
    assert err["centre+scale", "necf"] < 1e-4 and err["centre+scale", "qr"] < 1e-5
