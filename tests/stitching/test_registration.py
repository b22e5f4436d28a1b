import numpy as np
import pytest
from numpy.testing import assert_allclose

from pipeline.errors import ParameterError
from stitching.registration import (
    null_threshold,
    overlap_score,
    register_pair,
    registration_layer,
    similarity,
    transform_angle,
)

from .synth import cut, texture

BIG = texture((420, 420), seed=3)


def _pair(t_a, t_b, shape=(128, 128)):
    a, b = cut(BIG, t_a, shape), cut(BIG, t_b, shape)
    return registration_layer(a), registration_layer(b), np.linalg.inv(t_a) @ t_b


def _corner_error(found, truth, shape=(128, 128)):
    h, w = shape
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float).T
    return float(np.hypot(*((found @ corners)[:2] - (truth @ corners)[:2])).max())


def test_similarity_angle_round_trip():
    for angle in (-170.0, -30.0, 0.0, 12.5, 90.0, 179.0):
        assert_allclose(transform_angle(similarity(angle=angle, tx=3, ty=-2)), angle, atol=1e-9)
    # counter-clockwise on screen: the tile's x axis points up the screen (negative rows) at +90
    assert_allclose(similarity(angle=90.0)[:2, :2] @ [1.0, 0.0], [0.0, -1.0], atol=1e-12)


def test_registration_layer_ignores_gain_and_slow_light_falloff():
    img = BIG[:128, :128] + 5.0
    yy, xx = np.mgrid[:128, :128]
    lit = 2.5 * img * (1.0 + 0.3 * xx / 128.0) + 0.02 * yy
    a, b = registration_layer(img), registration_layer(lit)
    # the high-pass removes exposure and a slow gradient; 0.95 leaves room for the multiplicative ramp
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.95
    assert a.dtype == np.float32 and abs(float(a.mean())) < 1e-4 and abs(float(a.std()) - 1) < 1e-3


def test_registration_layer_rejects_bad_sigma():
    with pytest.raises(ParameterError, match="sigma must be > 0"):
        registration_layer(BIG, sigma=0)


@pytest.mark.parametrize("offset", [(90.3, 5.7), (-3.25, 97.6), (88.8, -90.1)])
def test_seeded_phase_correlation_recovers_subpixel_shift(offset):
    t_a = similarity(tx=150.0, ty=150.0)
    t_b = similarity(tx=150.0 + offset[0], ty=150.0 + offset[1])
    la, lb, truth = _pair(t_a, t_b)
    hint = truth.copy()
    hint[:2, 2] += [4.0, -3.0]  # approximate positions a few pixels off
    m = register_pair(la, lb, hint=hint)
    # phase correlation upsampled 50x on a cubic-resampled texture: 0.1 px is 5x the resolution
    assert _corner_error(m.transform, truth) < 0.1
    assert m.method == "phase" and m.score > 0.9


@pytest.mark.parametrize("angle", [90.0, 7.3, -178.0])
def test_sift_registration_recovers_rotation_without_hint(angle):
    t_a = similarity(tx=140.0, ty=140.0)
    rot = similarity(angle=angle)
    centre = rot[:2, :2] @ [63.5, 63.5]
    t_b = rot.copy()
    t_b[:2, 2] = [140.0 + 63.5 + 60.4, 140.0 + 63.5 + 20.2] - centre
    la, lb, truth = _pair(t_a, t_b)
    m = register_pair(la, lb)
    assert m is not None and m.method == "sift"
    # the targets: 0.5 px and 0.1 degree
    assert _corner_error(m.transform, truth) < 0.5
    assert abs(transform_angle(m.transform) - angle) < 0.1


def test_random_strips_score_below_threshold_true_overlap_above():
    t_a = similarity(tx=150.0, ty=150.0)
    la, lb, truth = _pair(t_a, similarity(tx=230.0, ty=152.0))
    threshold, scores = null_threshold([la, lb], shape=(128, 48), n=30)
    assert scores.size == 30 and threshold >= 0.2
    good = register_pair(la, lb, hint=truth)
    assert good.score > threshold
    # a tile that claims the same overlap but shows another part of the surface
    far = registration_layer(cut(BIG, similarity(tx=10.0, ty=290.0), (128, 128)))
    bad = register_pair(la, far, hint=truth)
    assert bad.score < threshold


def test_overlap_score_is_one_for_identical_content():
    la = registration_layer(BIG[:100, :100])
    score, n = overlap_score(la, la, np.eye(3))
    assert_allclose(score, 1.0, atol=1e-6)
    assert n == 100 * 100


def test_register_pair_rejects_bad_upsample():
    with pytest.raises(ParameterError, match="upsample must be >= 1"):
        register_pair(BIG, BIG, hint=np.eye(3), upsample=0)


def test_sift_registration_recovers_scale_of_a_closer_tile():
    t_a = similarity(tx=140.0, ty=140.0)
    t_b = similarity(angle=12.0, scale=1.0 / 1.12, tx=200.3, ty=150.6)  # seen 12 % closer, turned
    la, lb, truth = _pair(t_a, t_b)
    m = register_pair(la, lb)
    assert m is not None
    scale = np.sqrt(np.linalg.det(m.transform[:2, :2]))
    assert abs(scale - 1 / 1.12) < 2e-3  # ECC keeps the SIFT scale; RANSAC on ~100 inliers
    assert _corner_error(m.transform, truth) < 1.0


@pytest.mark.parametrize("shape", [(1, 40), (3, 5), (8, 8), (70, 33), (176, 256)])
@pytest.mark.parametrize("sigma", [0.7, 3.0, 8.0])
def test_the_registration_gaussian_is_scipys_within_float32_rounding(shape, sigma):
    """OpenCV's separable filter stands for ``scipy.ndimage.gaussian_filter(mode="reflect")``
    (the same kernel, radius 4 sigma): equal within 1e-6 of the image's range, windows smaller
    than the kernel included."""
    from scipy import ndimage

    from stitching.registration import _gaussian

    image = np.random.default_rng(7).random(shape).astype(np.float32) * 2 - 0.5
    want = ndimage.gaussian_filter(image, sigma, mode="reflect")
    got = _gaussian(image, sigma)
    assert got.dtype == np.float32 and got.shape == image.shape
    assert np.abs(got - want).max() <= 1e-6 * np.ptp(image)


def test_the_correlation_peak_by_real_ffts_is_the_complex_ones():
    """The cross-correlation of two real windows by rfft2 / irfft2: the same peak as by complex
    FFTs, its sub-pixel shift within 1e-6 px."""
    from stitching.registration import _peak_within

    a, b, _ = _pair(similarity(tx=100, ty=80), similarity(tx=103.4, ty=78.7), shape=(64, 250))

    def complex_peak(ref, mov, search):
        h, w = ref.shape
        corr = np.fft.ifft2(np.fft.fft2(ref.astype(np.float64)) * np.conj(np.fft.fft2(mov.astype(np.float64)))).real
        dy, dx = np.fft.fftfreq(h) * h, np.fft.fftfreq(w) * w
        masked = np.where((np.abs(dy)[:, None] <= search) & (np.abs(dx)[None, :] <= search), corr, -np.inf)
        iy, ix = np.unravel_index(int(np.argmax(masked)), corr.shape)

        def parabola(m1, c0, p1):
            den = m1 - 2 * c0 + p1
            return 0.0 if den >= 0 else float(np.clip(0.5 * (m1 - p1) / den, -0.5, 0.5))

        return (dy[iy] + parabola(corr[(iy - 1) % h, ix], corr[iy, ix], corr[(iy + 1) % h, ix]),
                dx[ix] + parabola(corr[iy, (ix - 1) % w], corr[iy, ix], corr[iy, (ix + 1) % w]))

    got, want = _peak_within(a, b, 8.0), complex_peak(a, b, 8.0)
    assert abs(want[0]) + abs(want[1]) > 1  # a real shift was found
    assert_allclose(got, want, atol=1e-6)
