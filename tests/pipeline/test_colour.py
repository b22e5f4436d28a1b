"""Colour and exposure calibration (pipeline/colour.py) on the simulator."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from pipeline import colour as C
from pipeline.errors import CalibrationError, FormatError, ParameterError
from pipeline.simulate import load_scene, render
from pipeline.simulate.scene import scene_from_dict


def test_white_balance_eq_3_3():
    w = np.array([0.8, 0.9, 0.6])
    g = C.white_balance(w)
    assert_allclose(g, w.mean() / w)  # diag(1/Rw, 1/Gw, 1/Bw), mean-preserving
    assert_allclose(g * w, w.mean())
    with pytest.raises(CalibrationError, match=r"white patch values .* are not all positive; check the white_region"):
        C.white_balance([0.5, 0.0, 0.4])


def test_white_patch_removes_a_colour_cast():
    sim = render(load_scene("dome-sphere", {"size": [96, 256], "spheres": [], "white_patch": {"region": [200, 16, 40, 24]}}))
    cast = np.array([1.25, 1.0, 0.7])  # the camera's white balance, applied here as the test's effect
    img = sim.images[10].astype(np.float64) * cast
    g = C.white_balance(C.patch_mean(img, (200, 16, 40, 24)))
    assert_allclose(g / g.mean(), (1 / cast) / (1 / cast).mean(), rtol=1e-3)  # a grey patch: exactly the cast
    balanced = C.apply_gains(img, g)
    patch = balanced[16:40, 200:240].reshape(-1, 3).mean(axis=0)
    assert_allclose(patch / patch.mean(), 1.0, atol=1e-3)


def test_patch_checks():
    img = np.full((20, 30, 3), 1000, np.uint16)
    with pytest.raises(ParameterError, match=r"region=\[25, 0, 10, 5\] is not inside the 30x20 image"):
        C.patch_mean(img, (25, 0, 10, 5))
    img[:5, :5] = 65535
    with pytest.raises(CalibrationError, match=r"white: 100% of the white patch is saturated; lower the exposure"):
        C.patch_mean(img, (0, 0, 5, 5), name="white")


@pytest.fixture(scope="module")
def white_target():
    """A flat white target under the 48 LEDs, each LED with its own intensity and colour."""
    scene = scene_from_dict({"size": [32, 32], "surface": {"kind": "flat", "material": "white"},
                             "lights": {"kind": "dome", "dome": "broncolor-48"},
                             "effects": {"light_spread": {"intensity": 0.1, "colour": 0.05}}})
    return render(scene)


def test_dome_gains_recover_each_light(white_target):
    sim = white_target
    means = sim.images.reshape(len(sim.images), -1, 3).astype(np.float64).mean(axis=1)
    cal = C.dome_gains(means, sim.lights, dome="broncolor-48")
    true = sim.truth["light_gains"]  # how much brighter (per channel) each LED is
    corrected = cal.combined() * true
    # after the gains every LED looks the same: 16-bit rounding of ~30000 DN leaves 1e-4
    assert_allclose(corrected / corrected.mean(axis=0), 1.0, atol=2e-4)
    assert np.ptp(true[:, 0] / true[:, 0].mean()) > 0.2  # and the spread was real


def test_dome_calibration_round_trip_and_checks(white_target):
    sim = white_target
    means = sim.images.reshape(len(sim.images), -1, 3).astype(np.float64).mean(axis=1)
    cal = C.dome_gains(means, sim.lights, dome="broncolor-48", names=list(sim.names), region=(0, 0, 32, 32))
    back = C.DomeCalibration.from_dict(cal.to_dict())
    assert back.dome == "broncolor-48" and back.names == list(sim.names) and back.region == (0, 0, 32, 32)
    assert_allclose(back.gains, cal.gains, rtol=1e-8)
    with pytest.raises(FormatError, match=r"d.json: not a tessera dome calibration"):
        C.DomeCalibration.from_dict({"gains": []}, source="d.json")
    bad = cal.to_dict()
    bad["gains"] = bad["gains"][:-1]
    with pytest.raises(FormatError, match=r"d.json: gains \(47, 3\), lights \(48, 3\), .* do not agree"):
        C.DomeCalibration.from_dict(bad, source="d.json")
    low = sim.lights.copy()
    low[3] = [0.999, 0.0, 0.01]
    with pytest.raises(CalibrationError, match=r"img3: light at lw=0.010, too close to the horizon"):
        C.dome_gains(means, low, names=[f"img{i}" for i in range(48)])


@pytest.fixture(scope="module")
def mosaic_brightness():
    sim = render(load_scene("mosaic", {"size": [64, 64], "effects": {"noise": {}}}))
    b = np.median(sim.images.astype(np.float64).mean(axis=3), axis=(1, 2))
    return b, sim.lights


def test_exposure_check_flags_only_the_off_images(mosaic_brightness):
    b, lights = mosaic_brightness
    clean = C.exposure_outliers(b, lights)
    assert not clean.outliers.any()
    off = b.copy()
    off[3] *= 1.5  # +0.58 stop
    off[30] *= 0.7  # -0.51 stop
    check = C.exposure_outliers(off, lights)
    assert set(np.nonzero(check.outliers)[0]) == {3, 30}
    # the robust model is barely moved by the two outliers: their offsets within 0.05 stop
    assert_allclose(check.stops[[3, 30]] - clean.stops[[3, 30]], np.log2([1.5, 0.7]), atol=0.05)
    # the correction brings a flagged image onto the model (not onto its own noise): 0.05 stop
    model = b / 2 ** clean.stops
    assert_allclose(off[[3, 30]] * check.correction[[3, 30]], model[[3, 30]], rtol=0.035)
    # a quarter stop is below the default third-of-a-stop threshold
    small = b.copy()
    small[5] *= 2 ** 0.25
    assert not C.exposure_outliers(small, lights).outliers[5]
    with pytest.raises(CalibrationError, match=r"image 2 is black"):
        C.exposure_outliers(np.where(np.arange(len(b)) == 2, 0.0, b), lights)
