"""Light presets: domes, free-hand clusters; the scene model's validation."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from pipeline.errors import FormatError
from pipeline.simulate import list_presets, load_scene
from pipeline.simulate.lights import dome_lights, free_hand_lights
from pipeline.simulate.scene import LightsSpec


@pytest.mark.parametrize("name, count", [("broncolor-48", 48), ("poly-58", 58), ("flash-18", 18)])
def test_domes(name, count):
    d = dome_lights(name)
    assert d.shape == (count, 3)
    assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert d[:, 2].min() > 0.15  # lowest ring >= 12 degrees above the horizon
    # a dome surrounds the object: the horizontal components balance out
    assert np.linalg.norm(d[:, :2].mean(axis=0)) < 1e-9
    assert len(np.unique(d.round(9), axis=0)) == count


def test_free_hand_is_irregular_and_one_sided():
    spec = LightsSpec(kind="free-hand", count=40, azimuth_deg=30.0, spread_deg=60.0)
    d = free_hand_lights(spec, np.random.default_rng(0))
    assert d.shape == (40, 3)
    az = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    assert np.all(np.abs(((az - 30.0) + 180) % 360 - 180) <= 60.0 + 1e-9)  # inside the sector
    el = np.degrees(np.arcsin(d[:, 2]))
    assert el.min() >= 20.0 and el.max() <= 70.0
    # one-sided: the mean horizontal direction is far from zero (a dome's is zero)
    assert np.linalg.norm(d[:, :2].mean(axis=0)) > 0.3
    # irregular: azimuth gaps are uneven (a ring's are all equal)
    gaps = np.diff(np.sort(az))
    assert gaps.std() > 0.3 * gaps.mean()


def test_presets_exist():
    assert {"mosaic", "leaf", "coins", "ceiling", "chart", "dome-sphere", "freehand-two-spheres"} <= set(list_presets())
    assert load_scene("mosaic").lights.dome == "broncolor-48"
    two = load_scene("freehand-two-spheres")
    assert len(two.spheres) == 2 and two.effects.near_lights.distance == 1250.0
    assert load_scene("dome-sphere").spheres[0].r == 70.0


def test_overrides_deep_merge():
    s = load_scene("mosaic", {"size": [64, 64], "surface": {"grout": 3.0}})
    assert s.size == (64, 64) and s.surface.grout == 3.0 and s.surface.tessera_size == 14.0
    # another kind of surface starts from its own defaults (no mosaic keys carried over)
    leaf = load_scene("mosaic", {"surface": {"kind": "leaf", "veins": 3}})
    assert leaf.surface.kind == "leaf" and leaf.surface.veins == 3 and leaf.surface.bulge == 4.0


@pytest.mark.parametrize("overrides, message", [
    ({"size": [4, 64]}, r"preset mosaic: size: .*height and width must be in \[8, 16384\], got \[4, 64\]"),
    ({"lights": {"kind": "free-hand", "elevation_deg": [50, 20]}},
     r"lights: .*elevation_deg must satisfy 0 < min <= max < 90, got \[50.0, 20.0\]"),
    ({"effects": {"nois": True}}, r"effects.nois: unknown key"),
    ({"spheres": [{"cx": 10, "cy": 10, "r": 40}]}, r"spheres\[0\] .* does not fit in the 256x256 image"),
    ({"exposure": -1}, r"exposure: .*'auto' or a positive number"),
    ({"lights": {"kind": "list"}}, r"kind = 'list' needs 'directions'"),
])
def test_invalid_scenes_name_the_key(overrides, message):
    with pytest.raises(FormatError, match=message):
        load_scene("mosaic", overrides)


def test_unknown_material_in_mix(tmp_path):
    from pipeline.errors import ParameterError
    from pipeline.simulate import render

    with pytest.raises(ParameterError, match=r"surface: unknown material 'marble'"):
        render(load_scene("mosaic", {"size": [16, 16], "surface": {"mix": {"marble": 1.0}}}))
    # a material the scene defines is accepted and gets its own id
    s = load_scene("mosaic", {"size": [32, 32], "surface": {"mix": {"marble": 1.0}},
                              "materials": {"marble": {"albedo": 0.8, "ks": 0.1, "exponent": 20}}})
    sim = render(s)
    assert "marble" in sim.info["materials"].values()
