"""What the robust solver buys (issue 6): on the simulated mosaic, gloss is an outlier for the
matte model, so ``lts`` gives better normals on glossy tesserae than least squares (``qr``)."""

from __future__ import annotations

import numpy as np

from pipeline.fit import FitOptions, fit_stack
from pipeline.simulate import load_scene, render
from workers.bench.accuracy import angular_error_deg


def test_lts_gives_lower_normal_error_on_glossy_pixels():
    sim = render(load_scene("mosaic", {"size": [64, 64]}))
    glossy = sim.truth["gloss"] > 0
    assert glossy.sum() > 100  # the preset has glass and gold tesserae
    err = {}
    for solver in ("qr", "lts"):
        layers = fit_stack(sim.images, sim.lights, options=FitOptions(solver=solver))
        err[solver] = float(np.median(angular_error_deg(layers["normals"], sim.truth["normals"])[glossy]))
    print(f"median normal error on glossy pixels: qr {err['qr']:.2f} deg, lts {err['lts']:.2f} deg")
    # a margin of 20%, so the test does not pass on noise between two equal estimators
    assert err["lts"] < 0.8 * err["qr"]
