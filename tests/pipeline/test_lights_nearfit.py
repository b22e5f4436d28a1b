"""Near-light correction end to end: spheres -> positions -> per-pixel fit -> held-out relighting.

On the free-hand preset (40 lights at 1250 px +-10%, two spheres) the lights' positions are
triangulated from the spheres; a PTM fitted with per-pixel directions and the inverse-square
falloff corrected relights held-out lights better than a PTM fitted with one direction per image.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import lights as L
from pipeline.fit import FitOptions, fit_block
from pipeline.luminance import global_scale
from pipeline.quality import psnr
from pipeline.render import RenderParams, relight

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
    train = ~held
    step = 3  # every 3rd pixel each way: the whole tile's extent (where the falloff varies), 1/9 of the work
    sub = (slice(None), slice(None, None, step), slice(None, None, step))
    yy, xx = np.mgrid[:h, :w][(slice(None),) + sub[1:]]
    # matte stone and grout (materials 0, 1): where a PTM models the light; glass and gold are glossy
    # and their highlights dominate both errors equally; the spheres are not part of the surface
    surface = np.ones(yy.shape, bool)
    for s in spheres:
        surface &= (xx - s.cx) ** 2 + (yy - s.cy) ** 2 > (1.2 * s.r) ** 2
    matte = surface & (sim.truth["materials"][sub[1:]] <= 1)
    options = FitOptions(basis="ptm", solver="qr", encoding="linear")
    params = RenderParams(mode="ptm")
    imgs = images[sub]

    # one direction per image: the direction from the image centre to the light
    dirs = L._unit(positions)
    scale_a = global_scale(imgs[train])
    layers_a = fit_block(imgs[train], dirs[train], scale=scale_a, options=options)
    rend_a = np.stack([relight(layers_a, dirs[i], params) * scale_a for i in np.nonzero(held)[0]])

    # per-pixel directions and the falloff divided out before the fit, put back after relighting
    field = L.near_light_field(positions, (h, w))
    fdirs, ffall = field.directions[sub], field.falloff[sub]
    corrected = imgs.astype(np.float32) / ffall[..., None]
    scale_b = global_scale(corrected[train])
    layers_b = fit_block(corrected[train], fdirs[train], scale=scale_b, options=options)
    rend_b = np.stack([relight(layers_b, fdirs[i], params) * scale_b * ffall[i][None]
                       for i in np.nonzero(held)[0]])

    observed = np.moveaxis(imgs[held], -1, 1)  # (light, channel, row, col) like the renderings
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
