import numpy as np
import pytest
from numpy.testing import assert_allclose

from pipeline.errors import ParameterError, StitchError
from stitching.harmonise import (
    estimate_gains,
    harmonise_layer,
    light_rotation,
    relight_luminance,
    rotate_coefficients,
    rotate_normals,
)

RNG = np.random.default_rng(4)
LIGHTS = np.array([[0.3, 0.2, 0.9327], [-0.5, 0.4, 0.7681], [0.1, -0.7, 0.7071], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("basis,k", [("ptm", 6), ("hsh2", 4), ("hsh3", 9)])
@pytest.mark.parametrize("angle", [90.0, -90.0, 180.0, 33.0])
def test_rotated_coefficients_relight_like_the_original_at_the_rotated_light(basis, k, angle):
    coef = RNG.normal(size=(k, 3, 4)).astype(np.float32)
    turned = rotate_coefficients(coef, angle, basis)
    # the tile's light l seen from the mosaic is R l: same reflectance
    mosaic_lights = LIGHTS @ light_rotation(angle).T
    assert_allclose(relight_luminance(turned, mosaic_lights, basis), relight_luminance(coef, LIGHTS, basis),
                    atol=1e-5)  # float32 coefficients


def test_ptm_rotation_mixes_the_quadratic_terms_as_the_quadratic_form():
    # L = lu^2 in the tile; the tile turned by 30 degrees: (c lu + s lv)^2 in the mosaic
    coef = np.zeros((6, 1, 1), np.float32)
    coef[0] = 1.0
    c, s = np.cos(np.deg2rad(30)), np.sin(np.deg2rad(30))
    assert_allclose(rotate_coefficients(coef, 30.0)[:, 0, 0], [c * c, s * s, 2 * c * s, 0, 0, 0], atol=1e-6)
    # 90 degrees: lu becomes lv
    coef = np.zeros((6, 1, 1), np.float32)
    coef[3] = 1.0
    assert_allclose(rotate_coefficients(coef, 90.0)[:, 0, 0], [0, 0, 0, 0, 1, 0], atol=1e-6)


def test_basis_not_closed_under_rotation_is_refused():
    with pytest.raises(StitchError, match="basis 'drew' cannot be rotated by 45.000 degrees"):
        rotate_coefficients(np.ones((6, 2, 2)), 45.0, "drew")
    assert_allclose(rotate_coefficients(np.ones((6, 2, 2)), 0.0, "drew"), 1.0)
    with pytest.raises(ParameterError, match="coefficients have 4 planes but basis 'ptm' has 6"):
        rotate_coefficients(np.ones((4, 2, 2)), 90.0, "ptm")


def test_normals_rotate_as_vectors_and_gains_scale_by_power():
    n = np.zeros((3, 1, 1), np.float32)
    n[0] = 1.0
    assert_allclose(rotate_normals(n, 90.0)[:, 0, 0], [0, 1, 0], atol=1e-6)  # x right -> y up (ccw)
    v = np.full((2, 2), 2.0, np.float32)
    assert_allclose(harmonise_layer("variance", v, factor=0.5), 0.5)  # squared
    assert_allclose(harmonise_layer("g3", v, factor=0.5), 0.25)  # cubed
    assert_allclose(harmonise_layer("rgb", np.ones((3, 2, 2)), factor=0.5), 1.0)  # colour is scale-free
    assert harmonise_layer("classes", np.ones((2, 2), np.uint8), factor=0.5).dtype == np.uint8


def test_gains_from_ratios():
    true = np.array([1.0, 1.2, 0.8, 1.1])
    pairs = [(0, 1), (1, 2), (2, 3), (0, 3), (0, 2)]
    # r_ij = value_i / value_j with value_k ~ 1 / g_k (g_k brings tile k to the common scale)
    ratios = [(i, j, true[j] / true[i] * (1 + 0.002 * RNG.standard_normal()), 1000.0) for i, j in pairs]
    gains = estimate_gains(5, ratios, root=0)
    assert_allclose(gains[:4], true, rtol=0.005)  # noise 0.2 % per ratio
    assert gains[4] == 1.0  # a tile without ratios keeps its gain


def test_overlap_points_are_a_bounded_coarser_grid_past_max_points():
    from stitching.harmonise import overlap_points

    shift = np.array([[1.0, 0, 768], [0, 1.0, 0], [0, 0, 1.0]])  # 1024^2 tiles side by side, 256 px of overlap
    full_i, _ = overlap_points((1024, 1024), (1024, 1024), shift, max_points=10**9)
    assert full_i.shape[1] > 60000  # the step-2 grid of the overlap
    assert overlap_points((1024, 1024), (1024, 1024), shift)[0].shape[1] <= 16384  # the default bound
    few_i, few_j = overlap_points((1024, 1024), (1024, 1024), shift, max_points=5000)
    assert 5000 // 16 < few_i.shape[1] <= 5000
    assert np.all((few_i[0] - 1) % 2 == 0) and np.all((few_i[1] - 1) % 2 == 0)  # on the step-2 grid still
    np.testing.assert_allclose(few_j[0], few_i[0] - 768)
