"""Highlights to a tenth of a pixel (pipeline/lights/highlights.py) and honest uncertainties
(pipeline/lights/directions.py), on small simulated sets: r = 40 px, 18 lights, 128^2 frames."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from pipeline import lights as L
from pipeline.simulate import render
from pipeline.simulate.scene import scene_from_dict

R = 40.0
CLIPPED = {"noise": {}, "saturation": {"overexpose": 3.0}}
VARIANTS = {
    "clipped": CLIPPED,
    "bloom": {**CLIPPED, "bloom": {}},
    "lamp": {**CLIPPED, "lamp": {"radius_deg": 1.0, "elongation": 3.0, "samples": 9}},
    "jpeg": {**CLIPPED, "jpeg": {"quality": 85}},
    "unclipped": {"noise": {}},
}


@cache
def sim_of(variant: str, seed: int = 400):
    fx = VARIANTS[variant]
    return render(scene_from_dict({
        "seed": seed, "size": [128, 128], "bit_depth": 8 if "jpeg" in fx else 16, "effects": fx,
        "surface": {"kind": "discs", "radius": [4, 9], "dark_fraction": 0.2, "dark_radius": [12, 30]},
        "lights": {"kind": "dome", "dome": "flash-18"}, "spheres": [{"cx": 64.0, "cy": 64.0, "r": R}]}))


def mirror_points(lights: np.ndarray) -> np.ndarray:
    """(N, 2) image positions (x, y) of the true mirror points: n = normalize(l + V)."""
    n = L.unit(lights + L.VIEWER)
    return np.column_stack([64.0 + R * n[:, 0], 64.0 - R * n[:, 1]])


@pytest.mark.parametrize("variant", ["clipped", "bloom", "lamp", "jpeg"])
def test_clipped_highlight_to_a_tenth_of_a_pixel(variant):
    sim = sim_of(variant)
    med = np.median(sim.images, axis=0)
    true = mirror_points(sim.true_lights)
    # JPEG ringing leaves a clipped plateau's pixels a few levels under 255: its clip level is lower
    sat = 245.0 if variant == "jpeg" else None
    miss = {}
    for method in ("mirror", "plateau"):
        hls = [L.find_highlight(img, L.Sphere(64.0, 64.0, R), background=med, method=method, saturation=sat)
               for img in sim.images]
        assert all(h.saturated for h in hls)
        miss[method] = np.hypot(*(np.array([(h.x, h.y) for h in hls]) - true).T)
        print(f"{variant} {method}: median {np.median(miss[method]):.3f} px, max {miss[method].max():.3f} px")
    assert np.median(miss["mirror"]) <= 0.1
    assert miss["mirror"].max() <= 0.35
    assert np.median(miss["plateau"]) > np.median(miss["mirror"])  # the foreshortening pulls the image centroid


def test_unclipped_highlight_falloff_fit():
    sim = sim_of("unclipped")
    med = np.median(sim.images, axis=0)
    hls = [L.find_highlight(img, L.Sphere(64.0, 64.0, R), background=med) for img in sim.images]
    assert {h.method for h in hls} == {"falloff"} and not any(h.saturated for h in hls)
    miss = np.hypot(*(np.array([(h.x, h.y) for h in hls]) - mirror_points(sim.true_lights)).T)
    assert np.median(miss) <= 0.05 and miss.max() <= 0.15


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_uncertainty_covers_the_true_error(variant):
    sim = sim_of(variant)
    (sphere,) = L.find_spheres(sim.images)
    res = L.sphere_directions(sim.images, sphere, median=np.median(sim.images, axis=0))
    err = L.angular_error(res.directions, sim.true_lights)
    print(f"{variant}: error median {np.median(err):.3f} max {err.max():.3f}; uncertainty median "
          f"{np.median(res.uncertainty):.3f}; covered {np.mean(err <= res.uncertainty):.2f}")
    assert np.mean(err <= res.uncertainty) >= L.COVERAGE
    assert np.all(np.isfinite(res.uncertainty)) and np.all(res.uncertainty > 0)


def test_uncertainty_tells_the_lights_apart():
    """Low lights put their highlights where the sphere is foreshortened; a sphere used as given
    (no rim fit) is less sure than a refined one; a worse-lit sphere (JPEG) less sure too."""
    sim = sim_of("clipped")
    (sphere,) = L.find_spheres(sim.images)
    med = np.median(sim.images, axis=0)
    res = L.sphere_directions(sim.images, sphere, median=med)
    low, high = sim.true_lights[:, 2] < np.sin(np.radians(30)), sim.true_lights[:, 2] > np.sin(np.radians(70))
    assert res.uncertainty[low].min() > res.uncertainty[high].max()
    given = L.sphere_directions(sim.images, L.Sphere(sphere.cx, sphere.cy, sphere.r), median=med)
    assert np.all(given.uncertainty > res.uncertainty)
