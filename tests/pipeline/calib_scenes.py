"""Simulated scenes the light-calibration tests share, rendered once per test session.

Callers must not modify the arrays (copy first).
"""

from __future__ import annotations

from functools import cache

import numpy as np

from pipeline.simulate import load_scene, render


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
