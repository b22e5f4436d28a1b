"""Near-light correction end to end: spheres -> positions -> per-pixel fit -> held-out relighting.

On the free-hand preset (40 lights at 1250 px +-10%, two spheres) the lights' positions are
triangulated from the spheres; a PTM fitted with per-pixel directions and the inverse-square
falloff corrected relights held-out lights better than a PTM fitted with one direction per image.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import lights as L
from pipeline.quality import psnr
from workers.bench.lights import near_light_heldout

from . import calib_scenes


@pytest.fixture(scope="module")
def freehand():
    return calib_scenes.freehand()


def _psnr(observed, rendered, mask):
    diff = (observed.astype(np.float64) - rendered.astype(np.float64))[:, :, mask]
    return psnr(float(np.mean(diff**2)), peak=65535.0)


def test_near_light_correction_improves_held_out_relighting(freehand):
    sim, med = freehand
    images = sim.images
    n, h, w, _ = images.shape
    spheres = [L.Sphere(60.0, 60.0, 40.0), L.Sphere(323.0, 195.0, 40.0)]
    measured = [L.sphere_directions(images, s, median=med) for s in spheres]
    positions, _ = L.near_lights(measured, (h, w))

    held = np.arange(n) % 5 == 2  # 8 held-out lights spread over the set
    step = 3  # every 3rd pixel each way: the whole tile's extent (where the falloff varies), 1/9 of the work
    yy, xx = np.mgrid[:h:step, :w:step]
    # matte stone and grout (materials 0, 1): where a PTM models the light; glass and gold are glossy
    # and their highlights dominate both errors equally; the spheres are not part of the surface
    surface = np.ones(yy.shape, bool)
    for s in spheres:
        surface &= (xx - s.cx) ** 2 + (yy - s.cy) ** 2 > (1.2 * s.r) ** 2
    matte = surface & (sim.truth["materials"][::step, ::step] <= 1)
    # one direction per image against per-pixel directions + falloff correction, same fit otherwise
    observed, rend_a, rend_b = near_light_heldout(images, positions, held, step=step)
    out = {}
    for label, m in (("surface", surface), ("matte", matte)):
        out[label] = (_psnr(observed, rend_a, m), _psnr(observed, rend_b, m))
        print(f"held-out relighting PSNR ({label} pixels): one direction per image {out[label][0]:.2f} dB, "
              f"near-light correction {out[label][1]:.2f} dB")
    assert np.all(np.isfinite(rend_b))
    # same images, same fit, same held-out lights: only the light model differs, so any gain is
    # the correction's; on matte pixels, where the PTM is the right model, it must be clear (1 dB)
    assert out["surface"][1] > out["surface"][0]
    assert out["matte"][1] > out["matte"][0] + 1.0
