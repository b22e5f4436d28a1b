"""Surfaces: each generator's geometry and materials, and normals that agree with the heights."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from pipeline.simulate import load_scene
from pipeline.simulate.materials import MATERIAL_IDS as ID
from pipeline.simulate.renderer import build_maps


def maps_of(preset, **over):
    return build_maps(load_scene(preset, {"size": [128, 128], **over}))[0]


def _grad_normals(height):
    d_row, d_col = np.gradient(height.astype(np.float64))
    n = np.stack([-d_col, d_row, np.ones_like(height, dtype=np.float64)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def test_mosaic_normals_agree_with_tessera_planes():
    m = maps_of("mosaic")
    g = _grad_normals(m.height)
    # inside a tessera (away from grout and cell edges) the tilted plane's gradient is its normal
    inner = m.material != ID["grout"]
    for _ in range(2):
        inner[1:-1, 1:-1] &= inner[:-2, 1:-1] & inner[2:, 1:-1] & inner[1:-1, :-2] & inner[1:-1, 2:]
    same = np.ones_like(inner)
    same[1:-1, 1:-1] = (m.material[:-2, 1:-1] == m.material[2:, 1:-1])
    agree = np.sum(g * m.normals, axis=-1)[inner & same]
    # cells of one material may touch without grout where the Voronoi edge is short; 90 % is plenty
    assert np.mean(agree > 0.99999) > 0.9
    assert (m.height[m.material == ID["grout"]] == 0).all() and np.median(m.height[inner]) == pytest.approx(2.0, abs=0.5)


def test_leaf_is_matte_with_relief():
    m = maps_of("leaf")
    leaf = np.isin(m.material, [ID["leaf"], ID["vein"]])
    assert 0.15 < leaf.mean() < 0.5 and (m.material[~leaf] == ID["paper"]).all()
    assert m.ks.max() == 0.0  # a leaf needs no gloss (thesis: ks = 0)
    assert m.height[leaf].max() > 3.0 and m.height[~leaf].max() == 0.0
    assert (m.material == ID["vein"]).sum() > 50
    assert_allclose(m.normals, _grad_normals(m.height), atol=1e-5)


def test_coins_are_raised_metal_discs_on_paper():
    m = maps_of("coins")
    metals = {ID["silver"], ID["bronze"], ID["gold"]}
    coin = np.isin(m.material, list(metals))
    assert metals <= set(np.unique(m.material)) and 0.1 < coin.mean() < 0.6
    assert m.height[coin].min() >= 3.0 and m.height[~coin].max() == 0.0
    assert (m.ks.max(axis=-1)[coin] > 0.5).all() and m.ks[~coin].max() == 0.0
    assert_allclose(m.normals, _grad_normals(m.height), atol=1e-5)


def test_chart_is_flat_with_distinct_matte_patches():
    m = maps_of("chart", white_patch=None)
    assert (m.normals[..., 2] == 1.0).all() and m.ks.max() == 0.0
    patches = m.material == ID["chart"]
    colours = np.unique(m.albedo[patches].round(4), axis=0)
    assert len(colours) == 24
    assert (m.material[~patches] == ID["card"]).all()
