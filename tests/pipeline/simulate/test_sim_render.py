"""The simulator's core: shapes, dtypes, the truth, and the shading model against closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from pipeline.simulate import load_scene, render
from pipeline.simulate.materials import MATERIAL_IDS
from pipeline.simulate.renderer import HEADROOM

SMALL = {"size": [64, 64]}


@pytest.fixture(scope="module")
def mosaic():
    return render(load_scene("mosaic", {"size": [96, 96]}))


def test_mosaic_images_and_truth(mosaic):
    n, h, w, c = mosaic.images.shape
    assert n >= 24 and (h, w, c) == (96, 96, 3)
    assert mosaic.images.dtype == np.uint16
    assert mosaic.lights.shape == (n, 3) and mosaic.true_lights.shape == (n, 3)
    # no effect named: the .lp holds the true lights exactly
    assert np.array_equal(mosaic.lights, mosaic.true_lights)
    t = mosaic.truth
    assert t["normals"].shape == (3, h, w) and t["albedo"].shape == (3, h, w)
    assert t["gloss"].shape == (h, w) and t["materials"].dtype == np.uint8
    assert_allclose(np.linalg.norm(t["normals"], axis=0), 1.0, atol=1e-5)  # float32 rounding
    for name, arr in t.items():
        assert np.all(np.isfinite(arr)), name
    present = set(np.unique(t["materials"]))
    assert {MATERIAL_IDS[m] for m in ("stone", "glass", "gold", "grout")} <= present
    # gloss truth: stone and grout are matte, glass and gold are not
    assert t["gloss"][t["materials"] == MATERIAL_IDS["stone"]].max() == 0
    assert t["gloss"][t["materials"] == MATERIAL_IDS["gold"]].min() > 0.3
    # tesserae are tilted: not every normal is the plane's
    tilt = np.degrees(np.arccos(t["normals"][2][t["materials"] == MATERIAL_IDS["stone"]]))
    assert 2.0 < np.median(tilt) < 15.0  # preset tilt_deg = 6 (std of each slope component)
    assert mosaic.info["effects"] == []


def test_auto_exposure_keeps_headroom(mosaic):
    # without saturation nothing may clip: the largest value stays below HEADROOM of full scale
    assert mosaic.images.max() <= HEADROOM * 65535 + 1
    assert mosaic.images.max() > 0.3 * 65535  # and the range is used


def test_render_is_deterministic():
    a = render(load_scene("mosaic", SMALL))
    b = render(load_scene("mosaic", SMALL))
    assert np.array_equal(a.images, b.images)
    c = render(load_scene("mosaic", {**SMALL, "seed": 99}))
    assert not np.array_equal(a.truth["materials"], c.truth["materials"])


def _flat_scene(material, directions=None, **extra):
    data = {
        "name": "flat", "size": [32, 40], "exposure": 50000.0,
        "surface": {"kind": "flat", "material": material},
        "lights": {"kind": "list", "directions": directions or [[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]]},
    }
    data.update(extra)
    from pipeline.simulate.scene import scene_from_dict

    return scene_from_dict(data)


def test_lambertian_matches_cosine_law():
    sim = render(_flat_scene("white"))
    # white albedo 0.9, lights at 0 and 36.87 degrees from the normal: DN = 50000 * 0.9 * cos
    expected = 50000 * 0.9 * np.array([1.0, 0.8])
    assert_allclose(sim.images[:, 10, 10, :].astype(float), expected[:, None].repeat(3, 1), atol=0.51)  # rounding


def test_blinn_lobe_and_gold_coloured_specular():
    # gold: albedo (0.30, 0.21, 0.06), ks 0.85 * (1, 0.78, 0.34), exponent 60. With the light at
    # the viewer, h = n, so the specular term is ks exactly; off the mirror direction it is
    # ks * cos(theta_h)^60.
    theta = np.radians(20.0)
    dirs = [[0.0, 0.0, 1.0], [np.sin(theta), 0.0, np.cos(theta)]]
    sim = render(_flat_scene("gold", dirs, exposure=30000.0))
    albedo = np.array([0.30, 0.21, 0.06])
    ks = 0.85 * np.array([1.0, 0.78, 0.34])
    v = sim.images[:, 5, 5, :].astype(float) / 30000.0
    assert_allclose(v[0], albedo + ks, atol=1e-4)  # 1 DN / 30000
    cos_h = np.cos(theta / 2)
    assert_allclose(v[1], albedo * np.cos(theta) + ks * cos_h**60, atol=1e-4)
    # the specular colour is the metal's, not white: its channel ratios follow ks
    spec = v[0] - albedo
    assert_allclose(spec / spec[0], ks / ks[0], atol=1e-3)


def test_grey_channel_option():
    sim = render(load_scene("mosaic", {**SMALL, "channels": 1}))
    assert sim.images.shape[-1] == 1


def test_srgb_encoding_brightens_midtones():
    lin = render(_flat_scene("white", exposure=20000.0))
    srgb = render(_flat_scene("white", exposure=20000.0, encoding="srgb"))
    x = 20000 * 0.9 / 65535
    expected = 1.055 * x ** (1 / 2.4) - 0.055
    assert_allclose(srgb.images[0, 3, 3] / 65535, expected, atol=1e-4)  # 16-bit rounding
    assert srgb.images[0, 3, 3, 0] > lin.images[0, 3, 3, 0]
    assert srgb.meta["encoding"] == "srgb"


@pytest.mark.parametrize("preset", ["mosaic", "leaf", "coins", "chart", "dome-sphere", "freehand",
                                    "freehand-two-spheres"])
def test_presets_render_small(preset):
    # presets with spheres keep their size (the spheres are placed in pixels)
    scene = load_scene(preset, {"size": [96, 128]} if preset in ("mosaic", "leaf", "coins", "chart") else None)
    sim = render(scene)
    assert sim.images.dtype == np.uint16 and sim.images.max() > 1000
    assert np.all(np.isfinite(sim.truth["normals"]))


def test_mosaic_classes_separate_on_mean_luminance():
    # thesis section 4.4: the MV histogram of a mosaic has one peak per class (glossy, gold, matte)
    sim = render(load_scene("mosaic-classes", {"size": [128, 128]}))
    m = sim.images.astype(np.float32).mean(axis=-1)
    mv = (m / m.max()).mean(axis=0)
    mats = sim.truth["materials"]
    glass = mv[mats == MATERIAL_IDS["glass"]]
    gold = mv[mats == MATERIAL_IDS["gold"]]
    matte = mv[np.isin(mats, [MATERIAL_IDS["stone"], MATERIAL_IDS["grout"]])]
    # 98th percentile of one class below the 2nd of the next: the cuts fall in clear gaps
    assert np.percentile(glass, 98) < np.percentile(gold, 2)
    assert np.percentile(gold, 98) < np.percentile(matte, 2)
