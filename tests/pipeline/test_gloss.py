"""G2/G3 (normalised by valid samples; residual form, float32-safe) and MV/variance."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from pipeline.gloss import gloss, mean_variance


def test_g2_g3_known_residuals_and_valid_normalisation():
    r = np.array([[0.1, -0.2, 0.3, 5.0]])
    valid = np.array([[True, True, True, False]])
    g2, g3 = gloss(r, valid)
    assert_allclose(g2, [(0.01 + 0.04 + 0.09) / 3], rtol=1e-12)
    assert_allclose(g3, [(0.001 + 0.008 + 0.027) / 3], rtol=1e-12)
    g2, g3 = gloss(r, np.zeros_like(valid))
    assert g2[0] == 0 and g3[0] == 0


def test_residual_form_beats_running_sums_in_float32():
    # a good fit on a bright pixel: L ~ 0.9, residuals ~ 1e-4. Running sums
    # (sum L^2 - 2 sum L f + sum f^2) / N cancel ~1 against ~1 in float32 (eps 6e-8 relative ->
    # absolute error ~1e-7 on a G2 of 1e-8); the residual form keeps ~1e-7 relative error.
    rng = np.random.default_rng(0)
    f = (0.9 + 0.05 * rng.random((200, 48))).astype(np.float64)
    L = f + 1e-4 * rng.standard_normal(f.shape)
    ref = np.mean((f - L) ** 2, axis=1)
    f32, L32 = f.astype(np.float32), L.astype(np.float32)
    g2, _ = gloss(f32 - L32)
    running = ((L32 * L32).sum(1) - 2 * (L32 * f32).sum(1) + (f32 * f32).sum(1)) / 48
    err_res = np.max(np.abs(g2 - ref) / ref)
    err_run = np.max(np.abs(running - ref) / ref)
    print(f"G2 float32 relative error: residual form {err_res:.2g}, running sums {err_run:.2g}")
    assert err_res < 1e-2  # dominated by rounding L, f to float32 (6e-8 / 1e-4 residuals ~ 1e-3)
    assert err_run > 10 * err_res


def test_mean_variance_two_pass_and_valid():
    L = np.array([[0.2, 0.4, 0.6, 100.0]])
    valid = np.array([[True, True, True, False]])
    m, v = mean_variance(L, valid)
    assert_allclose(m, [0.4])
    assert_allclose(v, [np.var([0.2, 0.4, 0.6])])
    # a large offset: the two-pass form keeps the variance of the float32 values to ~1e-3
    # relative (the one-pass E[L^2] - E[L]^2 would lose it entirely: 1e8 vs 1e-5)
    big = (np.full((1, 10), 1e4) + np.arange(10) * 1e-2).astype(np.float32)
    m, v = mean_variance(big)
    assert v[0] == pytest.approx(np.var(big.astype(np.float64)), rel=1e-3)
