"""Sphere detection by what a sphere is (pipeline/lights/detect.py) on mosaics of round tesserae.

Small frames (160 x 160, 18 lights) so the 20 seeds run in well under a minute on 2 cores.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from scipy import ndimage

from pipeline import lights as L
from pipeline.errors import CalibrationError
from pipeline.simulate import render
from pipeline.simulate.materials import MATERIAL_IDS

from . import calib_scenes
from .calib_scenes import discs_scene

R = calib_scenes.DISCS_R


@cache
def sim_of(seed):
    return render(discs_scene(seed))


def large_dark_tesserae(sim) -> int:
    labels, n = ndimage.label(sim.truth["materials"] == MATERIAL_IDS["black-glass"])
    sizes = ndimage.sum(np.ones_like(labels), labels, index=np.arange(1, n + 1))
    return int((np.sqrt(sizes / np.pi) > R / 4).sum())


def test_sphere_found_among_round_dark_tesserae_in_every_seed():
    missed = []
    for seed in range(20):
        sim = sim_of(seed)
        assert large_dark_tesserae(sim) >= 2  # the distractors the issue names are there
        true = sim.info["spheres"][0]
        try:
            found = L.search_spheres(sim.images)
        except CalibrationError as exc:
            missed.append((seed, str(exc)))
            continue
        (s,) = found.spheres
        if np.hypot(s.cx - true["cx"], s.cy - true["cy"]) > 0.3 or abs(s.r - R) > 0.3:
            missed.append((seed, (s.cx, s.cy, s.r), true))
        assert len(found.candidates) >= 3  # dark tesserae were considered and lost
    assert missed == []


def test_the_winner_is_explained_and_the_tesserae_lose_on_evidence():
    sim = sim_of(3)
    found = L.search_spheres(sim.images)
    best, *rest = found.candidates
    assert best.lit == len(sim.images) and best.spread_deg > 30 and best.score >= 0.9
    assert all(e.score < L.detect.MIN_EVIDENCE for e in rest)
    assert found.why.startswith(f"sphere ({best.disc.cx:.0f}, {best.disc.cy:.0f}) r=30: a compact highlight in "
                                "18 of 18 images") and "next best" in found.why


def test_known_lights_must_agree_with_the_highlights():
    sim = sim_of(5)
    discs = L.dark_discs(np.median(sim.images, axis=0))
    right = L.rank_spheres(sim.images, discs, known_lights=sim.true_lights)[0]
    assert right.consistency >= 0.9
    shuffled = np.random.default_rng(0).permutation(sim.true_lights)
    wrong = L.rank_spheres(sim.images, discs, known_lights=shuffled)[0]
    assert wrong.consistency < right.consistency - 0.3


def test_sphere_partly_out_of_the_frame_found():
    spheres = [{"cx": 14.0, "cy": 90.0, "r": R, "partly_outside": True}]
    sim = render(discs_scene(7, spheres=spheres))
    (s,) = L.find_spheres(sim.images)
    assert np.hypot(s.cx - 14.0, s.cy - 90.0) < 0.5 and abs(s.r - R) < 0.5
    res = L.sphere_directions(sim.images, s, median=np.median(sim.images, axis=0), skip_unlit=True)
    err = L.angular_error(res.directions[res.found], sim.true_lights[res.found])
    assert res.found.sum() >= 9 and np.median(err) <= 0.5


def test_no_sphere_says_so_and_points_to_the_alternatives():
    sim = render(discs_scene(2, spheres=[]))
    with pytest.raises(CalibrationError, match=r"^no sphere found: none of the \d+ dark round discs carries one compact "
                                               r"highlight per image \(best .*\); give it with --sphere CX CY R, or "
                                               r"estimate the lights without a sphere with --sphere-free$"):
        L.search_spheres(sim.images)


def test_several_equally_likely_spheres_refused_for_one():
    spheres = [{"cx": 40.0, "cy": 40.0, "r": R}, {"cx": 118.0, "cy": 118.0, "r": R}]
    sim = render(discs_scene(1, spheres=spheres))
    with pytest.raises(CalibrationError, match=r"^several equally likely spheres for --count 1: \(40, 40\) r=30, "
                                               r"\(118, 118\) r=30 carry highlights alike; give the one\(s\) to use "
                                               r"with --sphere CX CY R$"):
        L.search_spheres(sim.images, count=1)
    assert len(L.find_spheres(sim.images)) == 2  # without --count: both are spheres
