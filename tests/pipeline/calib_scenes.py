"""Simulated scenes the light-calibration tests share, rendered once per test session.

Callers must not modify the arrays (copy first).
"""

from __future__ import annotations

from functools import cache

import numpy as np

from pipeline.simulate import load_scene, render
from pipeline.simulate.scene import scene_from_dict


@cache
def dome_sphere():
    """The dome-sphere preset (48 LEDs, sphere r = 70 px at (90, 128)) with sensor noise."""
    sim = render(load_scene("dome-sphere", {"effects": {"noise": {}}}))
    return sim, np.median(sim.images, axis=0)


@cache
def freehand():
    """Free hand, 40 near lights at 1250 px (+-10%), two spheres r = 40 px, with sensor noise."""
    sim = render(load_scene("freehand-two-spheres", {"effects": {"noise": {}}}))
    return sim, np.median(sim.images, axis=0)


DISCS_SIZE, DISCS_R = 160, 30.0
DISCS_SURFACE = {"kind": "discs", "radius": [3, 7], "dark_fraction": 0.25, "dark_radius": [8, 16]}


def discs_scene(seed, spheres=None, **extra):
    """160^2 round tesserae (a quarter near-black, r 8-16 px > r / 4 of the sphere), 18 lights,
    clipped highlights, noise; one sphere r = 30 px anywhere in the frame unless ``spheres``."""
    if spheres is None:
        rng = np.random.default_rng(seed)
        cx, cy = rng.uniform(DISCS_R, DISCS_SIZE - 1 - DISCS_R, 2)
        spheres = [{"cx": float(cx), "cy": float(cy), "r": DISCS_R}]
    data = {"seed": seed, "size": [DISCS_SIZE, DISCS_SIZE], "surface": DISCS_SURFACE,
            "lights": {"kind": "dome", "dome": "flash-18"}, "effects": {"noise": {}, "saturation": {}},
            "spheres": spheres}
    data.update(extra)
    return scene_from_dict(data)
