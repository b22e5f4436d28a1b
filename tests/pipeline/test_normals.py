"""Normals: PTM maximum (eq. 2.37/2.38) with its guard; photometric stereo (shared, near lights)."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from pipeline.normals import ps_normals, ptm_normals

from .fit_synth import dome_lights, random_normals


def _angle(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1, 1)))


def test_ptm_normal_is_the_maximum():
    # L = -a (lu - u0)^2 - b (lv - v0)^2 + c expanded: p0 = -a, p1 = -b, p2 = 0, p3 = 2 a u0, p4 = 2 b v0
    u0, v0, a, b = 0.3, -0.2, 0.8, 0.5
    coef = np.array([[-a, -b, 0.0, 2 * a * u0, 2 * b * v0, 1.0]])
    n, fb = ptm_normals(coef)
    assert_allclose(n[0], [u0, v0, np.sqrt(1 - u0**2 - v0**2)], rtol=1e-12)
    assert not fb.any()


def test_ptm_normal_guard_flat_and_not_a_maximum():
    coef = np.array(
        [
            [0.0, 0.0, 0.0, 0.2, 0.1, 0.9],  # flat: denominator 0 -> Lambertian reading (p3, p4, p5)
            [0.5, 0.5, 0.0, 0.2, 0.1, 0.9],  # a minimum, not a maximum
            [-1e-3, -1e-3, 0.0, 0.5, 0.0, 0.2],  # maximum far outside the unit disk
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],  # black
        ]
    )
    n, fb = ptm_normals(coef)
    assert fb.all()
    assert np.isfinite(n).all()
    assert_allclose(np.linalg.norm(n, axis=1), 1.0, rtol=1e-12)
    assert_allclose(n[0], np.array([0.2, 0.1, 0.9]) / np.linalg.norm([0.2, 0.1, 0.9]), rtol=1e-12)
    assert_allclose(n[3], [0, 0, 1])


@pytest.mark.parametrize("solver", ["qr", "necf", "svd", "lts"])
def test_ps_normals_recover_lambertian_with_attached_shadows(solver):
    lights = dome_lights(48, min_elev=10)
    normals = random_normals((20, 20), tilt=0.5).reshape(-1, 3)  # up to ~45 deg: some lights behind
    rho = np.linspace(0.2, 0.9, normals.shape[0])
    L = rho[:, None] * np.clip(normals @ lights.T, 0, None)
    assert (L == 0).any()  # attached shadows are present
    n, albedo, fb = ps_normals(L, lights, valid=L > 0, solver=solver)
    # exact data on the lit samples: angles to rounding (arccos near 1 resolves ~sqrt(2 eps) rad
    # = 1.2e-6 deg, so 1e-5 deg), albedo 1e-9 relative
    assert _angle(n, normals).max() < 1e-5
    assert_allclose(albedo, rho, rtol=1e-9)
    assert not fb.any()


def test_ps_second_pass_drops_attached_shadow_without_a_mask():
    lights = dome_lights(48, min_elev=10)
    normals = random_normals((10, 10), tilt=0.6).reshape(-1, 3)
    L = np.clip(normals @ lights.T, 0, None)
    n, _, _ = ps_normals(L, lights)  # no mask given: zeros in the first pass bias b
    err = _angle(n, normals)
    shadowed = (normals @ lights.T < 0).any(axis=1)
    print(f"PS without a shadow mask: median error {np.median(err[shadowed]):.3g} deg on shadowed pixels")
    # one refit on the samples the first fit puts in light: much better than ignoring shadows
    # (first pass alone is off by several degrees); 1 degree is the bar for matte pixels
    assert np.median(err[shadowed]) < 1.0


def test_ps_normals_near_lights_per_pixel():
    rng = np.random.default_rng(0)
    P, N = 64, 30
    pos = np.concatenate([dome_lights(N)[:, :2] * 300, np.full((N, 1), 250.0)], 1)
    xy = rng.uniform(-50, 50, size=(P, 2))
    d = pos[None] - np.concatenate([xy, np.zeros((P, 1))], 1)[:, None]
    l = d / np.linalg.norm(d, axis=-1, keepdims=True)  # (P, N, 3)
    normals = random_normals((P,), tilt=0.3)
    L = np.clip(np.einsum("pnk,pk->pn", l, normals), 0, None)
    n, _, fb = ps_normals(L, l, valid=L > 0)
    assert _angle(n, normals).max() < 1e-5 and not fb.any()


def test_ps_fallback_for_black_and_too_few_samples():
    lights = dome_lights(10)
    L = np.zeros((2, 10))
    L[1, :2] = 0.5
    valid = L > 0
    n, albedo, fb = ps_normals(L, lights, valid=valid)
    assert fb.all()
    assert_allclose(n[0], [0, 0, 1])
    assert np.isfinite(n).all() and np.isfinite(albedo).all()
