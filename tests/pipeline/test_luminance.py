"""Luminance scale and the light-independent colour (max rule and gamma rule)."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from pipeline.errors import FitError, ParameterError
from pipeline.luminance import global_scale, luminance, mean_channel, pixel_colour, srgb_to_linear


def test_global_scale_is_largest_mean_channel():
    s = np.zeros((3, 2, 2, 3), np.uint16)
    s[1, 0, 1] = (300, 600, 900)  # mean 600
    s[2, 1, 1] = (1000, 0, 0)  # mean 333.3: a bright channel is not the mean
    assert global_scale(s) == pytest.approx(600.0)
    L = luminance(s, global_scale(s))
    assert L.max() == pytest.approx(1.0) and L.min() >= 0


def test_global_scale_ignores_nan_and_refuses_black():
    s = np.zeros((2, 1, 1, 1))
    s[0, 0, 0, 0] = np.nan
    with pytest.raises(FitError, match="every image of the capture set is black"):
        global_scale(s)
    s[1, 0, 0, 0] = 0.5
    assert global_scale(s) == 0.5


def test_luminance_bad_scale():
    with pytest.raises(ParameterError, match=r"scale=0 must be a finite number > 0"):
        luminance(np.ones((1, 1, 1, 1)), 0)


def _vals():
    # one pixel, 5 lights: a reddish matte response and a white highlight at light 4 (pixel-major)
    base = np.array([0.6, 0.3, 0.3])
    L = np.array([0.2, 0.5, 0.7, 0.75, 1.0])
    v = L[:, None] * base[None] / base.mean()
    v[4] = (1.0, 1.0, 1.0)
    return v[None], L[None]


def test_colour_from_brightest_image_for_matte():
    v, L = _vals()
    rgb, fb = pixel_colour(v, L, glossy=np.array([False]))
    assert_allclose(rgb[:, 0], [1.0, 1.0, 1.0])  # the highlight's white
    assert not fb.any()


def test_colour_gamma_rule_for_glossy():
    v, L = _vals()
    rgb, _ = pixel_colour(v, L, glossy=np.array([True]), gamma=0.7)
    # 0.7 * 1.0 = 0.7 is light 2: the material colour, normalised to mean 1
    assert_allclose(rgb[:, 0], np.array([0.6, 0.3, 0.3]) / 0.4, rtol=1e-12)
    assert rgb[:, 0].mean() == pytest.approx(1.0)


def test_colour_skips_invalid_samples_and_flags_black():
    v, L = _vals()
    valid = np.ones_like(L, bool)
    valid[0, 4] = False  # saturated highlight not allowed as the colour source
    rgb, _ = pixel_colour(v, L, valid=valid, glossy=np.array([False]))
    assert_allclose(rgb[:, 0], np.array([0.6, 0.3, 0.3]) / 0.4, rtol=1e-12)
    rgb, fb = pixel_colour(np.zeros((1, 3, 3)), np.zeros((1, 3)))
    assert fb.all() and np.array_equal(rgb, np.ones((3, 1)))
    with pytest.raises(ParameterError, match=r"gamma=1.5 must be in \(0, 1\]"):
        pixel_colour(v, L, gamma=1.5)


def test_grey_input_colour_is_white():
    rgb, fb = pixel_colour(np.full((4, 2, 1), 0.3), np.full((4, 2), 0.3))
    assert rgb.shape == (3, 4) and np.all(rgb == 1) and not fb.any()


def test_srgb_decode_known_points():
    assert_allclose(srgb_to_linear(np.array([0.0, 0.04045, 0.5, 1.0])), [0.0, 0.04045 / 12.92, 0.21404114, 1.0], rtol=1e-6)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32, np.float64])
@pytest.mark.parametrize("out", [np.float32, np.float64])
def test_mean_channel_sums_planes_to_the_same_numbers_as_mean(dtype, out):
    """mean_channel adds the channel planes (5x faster than numpy's mean over a 3-long axis);
    the numbers are those of ``astype(out).mean(-1)``, bit for bit (same sums, same order)."""
    rng = np.random.default_rng(3)
    x = (rng.random((3, 5, 7, 3)) * 60000).astype(dtype)
    for a in (x, x[..., :1]):
        m = mean_channel(a, dtype=out)
        assert m.dtype == out
        np.testing.assert_array_equal(m, a.astype(out).mean(axis=-1))
