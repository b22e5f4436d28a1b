"""Directions without a sphere (uncalibrated photometric stereo), on the simulator's scenes."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import lights as L
from pipeline.errors import CalibrationError, ParameterError

from . import calib_scenes

SPHERE = 12  # the simulator's material id of the calibration sphere (truth.json)


@pytest.fixture(scope="module")
def dome():
    sim, _ = calib_scenes.dome_sphere()
    assert sim.info["materials"][str(SPHERE)] == "sphere"
    return sim, sim.truth["materials"] != SPHERE


def test_dome_with_two_anchors(dome):
    sim, mask = dome
    true = sim.true_lights
    est = L.estimate_directions(sim.images, mask=mask, anchors={0: true[0], 20: true[20]})
    err = L.angular_error(est.directions, true)
    print(f"sphere-free, dome, 2 anchors: median {np.median(err):.2f} deg, max {err.max():.2f} deg")
    assert est.azimuth_method == "anchors"
    # equal LEDs and Lambertian stone: what is left is the mean-normal assumption, ~400 tesserae
    # tilted 6 deg (std) -> ~0.3 deg; measured 0.13 deg median
    assert np.median(err) <= 0.5 and err.max() <= 1.0
    np.testing.assert_allclose(est.intensity, 1.0, atol=0.01)  # the dome's LEDs are equal here


def test_dome_without_anchors_refused(dome):
    sim, mask = dome
    with pytest.raises(CalibrationError, match=r"falloff changes the brightness by .*far lights.*anchors"):
        L.estimate_directions(sim.images, mask=mask)


def test_one_anchor_refused(dome):
    sim, mask = dome
    with pytest.raises(ParameterError, match=r"anchors: give the known directions of at least two images"):
        L.estimate_directions(sim.images, mask=mask, anchors={0: sim.true_lights[0]})


def test_freehand_falloff_cue():
    sim, _ = calib_scenes.freehand()
    true = L.unit(sim.truth["light_positions"])  # the direction from the image centre
    est = L.estimate_directions(sim.images, mask=sim.truth["materials"] != SPHERE)
    err = L.angular_error(est.directions, true)
    print(f"sphere-free, free hand (falloff cue): median {np.median(err):.2f} deg, max {err.max():.2f} deg")
    assert est.azimuth_method == "falloff" and est.azimuth_fit > 0.9
    # a starting estimate: a near light's direction changes by ~9 deg across the tile (not rank 3)
    # and the distances vary by +-10% (intensities +-20%, against the equal-intensity assumption);
    # measured 4.9 deg median. 10 deg still seeds a refinement; a wrong azimuth or mirror would
    # give tens of degrees
    assert np.median(err) <= 10.0
    assert np.all(est.directions[:, 2] >= 0)
