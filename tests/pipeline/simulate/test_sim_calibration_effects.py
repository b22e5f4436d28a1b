"""The effects light calibration needs: bloom, finite lamps, JPEG, round tesserae, a sphere past the frame.

Each is off unless named (and then not computed), and does what its name says. Small scenes.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy import ndimage

from pipeline.errors import FormatError
from pipeline.simulate import effects as fxm
from pipeline.simulate import render
from pipeline.simulate.materials import MATERIAL_IDS
from pipeline.simulate.effect_specs import LampFx
from pipeline.simulate.scene import scene_from_dict

SPHERE = [{"cx": 24.0, "cy": 24.0, "r": 18.0}]


def sphere_scene(**extra):
    data = {"size": [48, 48], "surface": {"kind": "flat", "material": "card"}, "spheres": SPHERE,
            "lights": {"kind": "list", "directions": [[0.3, 0.2, 0.93], [-0.5, 0.1, 0.86]]}}
    data.update(extra)
    return scene_from_dict(data)


@pytest.mark.parametrize("effect, hook, extra", [
    ("bloom", "bloom", {}),
    ("lamp", "lamp_samples", {}),
    ("jpeg", "jpeg_roundtrip", {"bit_depth": 8}),
])
def test_effect_function_runs_only_when_named(effect, hook, extra, monkeypatch):
    def boom(*args, **kwargs):
        raise RuntimeError(f"{hook} called")

    monkeypatch.setattr(fxm, hook, boom)
    render(sphere_scene(**extra))  # not named: never reached
    with pytest.raises(RuntimeError, match=f"{hook} called"):
        render(sphere_scene(effects={effect: True}, **extra))


def test_bloom_brightens_only_around_saturated_pixels():
    plain = render(sphere_scene(effects={"saturation": {"overexpose": 6.0}}))
    bloomed = render(sphere_scene(effects={"saturation": {"overexpose": 6.0}, "bloom": {"sigma": 1.5, "strength": 0.5}}))
    clipped = plain.images[0].max(axis=-1) >= 65535
    assert clipped.any()
    ring = ndimage.binary_dilation(clipped, iterations=3) & ~clipped
    far = ~ndimage.binary_dilation(clipped, iterations=12)
    gain = bloomed.images[0].astype(float) - plain.images[0].astype(float)
    assert gain[ring].mean() > 1000  # the spill brightens the neighbours
    assert np.abs(gain[far]).max() <= 1  # and nothing far away
    assert np.all(bloomed.images[0].max(axis=-1)[clipped] >= 65535)  # the plateau stays clipped
    unsat = sphere_scene(effects={"bloom": True})  # auto exposure: nothing above full scale, no spill
    assert np.array_equal(render(unsat).images, render(sphere_scene()).images)


def test_lamp_samples_cover_an_elongated_patch_centred_on_the_light():
    d = np.array([0.4, -0.3, 0.866])
    d /= np.linalg.norm(d)
    pts = fxm.lamp_samples(d, LampFx(radius_deg=2.0, elongation=3.0, samples=40))
    mean = pts.mean(axis=0)
    assert_allclose(mean / np.linalg.norm(mean), d, atol=1e-4)
    along = np.cross([0, 0, 1.0], d)
    along /= np.linalg.norm(along)
    up = np.cross(d, along)
    ang_a = np.degrees(np.arctan2(pts @ along, pts @ d))
    ang_u = np.degrees(np.arctan2(pts @ up, pts @ d))
    assert 4.0 < np.abs(ang_a).max() <= 6.05 and 1.3 < np.abs(ang_u).max() <= 2.05


def test_lamp_elongates_the_highlight_along_the_azimuth():
    lights = {"kind": "list", "directions": [[0.0, 0.0, 1.0]]}
    point = render(sphere_scene(lights=lights, size=[64, 64], spheres=[{"cx": 32.0, "cy": 32.0, "r": 28.0}]))
    lamp = render(sphere_scene(lights=lights, size=[64, 64], spheres=[{"cx": 32.0, "cy": 32.0, "r": 28.0}],
                               effects={"lamp": {"radius_deg": 3.0, "elongation": 4.0, "samples": 60}}))

    def extent(img):
        g = img.astype(float).mean(axis=-1)
        ys, xs = np.nonzero(g > 0.5 * g.max())
        return np.ptp(xs) + 1, np.ptp(ys) + 1

    (pw, ph), (lw, lh) = extent(point.images[0]), extent(lamp.images[0])
    # a light at the zenith: its "azimuth" axis is x; the patch is 4x longer than wide
    assert lw >= 2 * pw and lw >= 2.5 * lh


def test_jpeg_blocks_the_8bit_images_and_needs_8_bits():
    base = {"bit_depth": 8, "surface": {"kind": "mosaic"}, "size": [64, 64]}
    plain = render(sphere_scene(**base))
    jpeg = render(sphere_scene(effects={"jpeg": {"quality": 50}}, **base))
    diff = np.abs(jpeg.images.astype(int) - plain.images.astype(int))
    assert diff.mean() > 0.5 and np.median(diff) <= 8
    with pytest.raises(FormatError, match=r"effects.jpeg compresses 8-bit images; set bit_depth = 8"):
        sphere_scene(effects={"jpeg": True})


def test_round_tesserae_include_near_black_ones_of_their_size():
    scene = scene_from_dict({"seed": 4, "size": [160, 160], "lights": {"dome": "flash-18"},
                             "surface": {"kind": "discs", "radius": [3, 6], "dark_fraction": 0.3,
                                         "dark_radius": [9, 14]}})
    sim = render(scene)
    dark = sim.truth["materials"] == MATERIAL_IDS["black-glass"]
    labels, n = ndimage.label(dark)
    assert n >= 5
    radii = []
    for k, sl in enumerate(ndimage.find_objects(labels), start=1):
        if sl[0].start > 0 and sl[1].start > 0 and sl[0].stop < 160 and sl[1].stop < 160:  # whole ones
            radii.append(np.sqrt((labels[sl] == k).sum() / np.pi))
            assert 0.8 < (sl[0].stop - sl[0].start) / (sl[1].stop - sl[1].start) < 1.25  # round
    assert radii and min(radii) >= 8.5 and max(radii) <= 14.5
    assert float(sim.truth["albedo"][:, dark].max()) < 0.03  # near-black
    assert (sim.truth["materials"] == MATERIAL_IDS["grout"]).mean() > 0.1  # set in grout


def test_sphere_partly_outside_the_frame():
    spec = [{"cx": 4.0, "cy": 30.0, "r": 18.0}]
    with pytest.raises(FormatError, match=r"spheres\[0\] .* does not fit in the 48x48 image"):
        sphere_scene(spheres=spec)
    sim = render(sphere_scene(spheres=[{**spec[0], "partly_outside": True}]))
    on = sim.truth["materials"] == MATERIAL_IDS["sphere"]
    assert on[:, 0].any() and 0.3 < on.sum() / (np.pi * 18**2) < 0.75
    with pytest.raises(FormatError, match=r"partly_outside keeps the centre in the 48x48 image"):
        sphere_scene(spheres=[{"cx": -2.0, "cy": 30.0, "r": 18.0, "partly_outside": True}])
