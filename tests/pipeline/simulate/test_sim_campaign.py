"""Campaigns: overlapping tiles of one big scene, each a capture set with its own lights."""

from __future__ import annotations

import json

import numpy as np
import pytest
from numpy.testing import assert_allclose

from pipeline.errors import ParameterError
from pipeline.io.capture import open_capture
from pipeline.simulate import Campaign, load_scene, render, write_simulation
from pipeline.simulate.materials import MATERIAL_IDS

SMALL = {"campaign": {"tiles": [2, 3], "tile_size": [64, 64], "overlap": 0.25, "sphere_radius": 6.0},
         "lights": {"count": 12}}


def small(**campaign):
    over = {**SMALL, "campaign": {**SMALL["campaign"], **campaign}}
    return load_scene("ceiling", over)


@pytest.fixture(scope="module")
def camp() -> Campaign:
    return render(small())


def test_tiles_cover_the_big_scene_with_overlap(camp):
    assert [t.name for t in camp.tiles] == ["t00", "t01", "t02", "t10", "t11", "t12"]
    step = 48  # round(64 * (1 - 0.25))
    assert camp.info["size"] == [step + 64, 2 * step + 64]
    for t in camp.tiles:
        r, c = t.grid
        assert t.offset == (c * step, r * step) and t.rotation == 0.0
        assert t.images.shape == (12, 64, 64, 3) and t.images.dtype == np.uint16
        x, y = (int(v) for v in t.offset)
        big = camp.truth["normals"][:, y : y + 64, x : x + 64]
        own = t.simulation.truth["normals"]
        not_sphere = t.simulation.truth["materials"] != MATERIAL_IDS["sphere"]
        # outside the sphere (its anti-aliased rim keeps the background normals) the tile is the crop
        assert_allclose(own[:, not_sphere], big[:, not_sphere], atol=1e-6)
        assert (~not_sphere).sum() > 50


def test_each_tile_its_own_lights_near_and_a_sphere(camp):
    lights = [t.simulation.true_lights for t in camp.tiles]
    assert not np.allclose(lights[0], lights[1])
    for t in camp.tiles:
        meta = t.simulation.meta
        assert meta["source"] == "free-hand"
        assert len(meta["light_positions"]) == 12
        (s,) = meta["spheres"]
        assert s["r"] == 6.0 and 6.0 <= s["cx"] <= 57 and 6.0 <= s["cy"] <= 57
        # lights are near: 1250 px +- 8 %
        d = np.linalg.norm(t.simulation.truth["light_positions"], axis=1)
        assert d.min() >= 1250 * 0.92 - 1e-9 and d.max() <= 1250 * 1.08 + 1e-9


def test_tiles_render_lazily_and_identically(tmp_path, monkeypatch):
    import pipeline.simulate.writer as writer

    camp = render(small())
    assert not any(t.rendered for t in camp.tiles)  # nothing rendered until asked
    first = camp.tiles[0].images.copy()
    camp.tiles[0].release()
    assert np.array_equal(camp.tiles[0].images, first)  # rendered again, identically
    camp.tiles[0].release()
    live = []
    real = writer._write_capture_set

    def counting(path, sim):
        live.append(sum(t.rendered for t in camp.tiles))
        return real(path, sim)

    monkeypatch.setattr(writer, "_write_capture_set", counting)
    write_simulation(camp, tmp_path / "c")
    assert live == [1] * len(camp.tiles)  # the writer holds one tile's images at a time
    assert not any(t.rendered for t in camp.tiles)


def test_one_exposure_for_all_tiles(camp):
    assert len({t.simulation.info["exposure"] for t in camp.tiles}) == 1
    assert all(t.gain == 1.0 for t in camp.tiles)


def test_exposure_spread_scales_each_tile():
    base = render(small())
    spread = render(small(exposure_spread=0.2))
    gains = [t.gain for t in spread.tiles]
    assert len(set(gains)) == len(gains) and all(0.8 <= g <= 1.2 for g in gains)
    for a, b, g in zip(base.tiles, spread.tiles, gains):
        bright = a.images > 2000
        ratio = b.images[bright].astype(float) / a.images[bright].astype(float)
        # same lights and surface, images scaled by the gain; the auto exposure is lowered by 1/(1+s)
        assert_allclose(np.median(ratio), g / 1.2, rtol=2e-3)


def test_rotated_tile_is_the_big_scene_rotated():
    camp = render(small(rotations={"t11": 90.0}))
    tile = next(t for t in camp.tiles if t.name == "t11")
    assert tile.rotation == 90.0
    mats = tile.simulation.truth["materials"]
    x, y = (int(v) for v in tile.offset)
    crop = camp.truth["materials"][y : y + 64, x : x + 64]
    keep = np.rot90(mats, -1) != MATERIAL_IDS["sphere"]  # undo: rotate the tile back clockwise
    assert np.array_equal(np.rot90(mats, -1)[keep], crop[keep])
    # affine: tile (col, row) -> big scene (col, row)
    a = np.asarray(tile.affine)
    for col, row in [(0, 0), (63, 0), (10, 50)]:
        bc, br = a @ [col, row, 1.0]
        if mats[row, col] != MATERIAL_IDS["sphere"]:
            assert camp.truth["materials"][int(round(br)), int(round(bc))] == mats[row, col]
    # normals turn with the tile: a normal pointing +x in the big scene points +y in the tile
    big_n = camp.truth["normals"][:, y : y + 64, x : x + 64]
    own = np.rot90(tile.simulation.truth["normals"], -1, axes=(1, 2))
    assert_allclose(own[0][keep], -big_n[1][keep], atol=1e-5)
    assert_allclose(own[1][keep], big_n[0][keep], atol=1e-5)


def test_tile_at_any_angle_follows_its_affine():
    camp = render(small(rotations={"t01": 30.0}))
    tile = camp.tiles[1]
    a, mats, big = tile.affine, tile.simulation.truth["materials"], camp.truth["materials"]
    rows, cols = np.mgrid[:64, :64]
    bc = a[0, 0] * cols + a[0, 1] * rows + a[0, 2]
    br = a[1, 0] * cols + a[1, 1] * rows + a[1, 2]
    ok = (bc >= 0) & (bc <= big.shape[1] - 1) & (br >= 0) & (br <= big.shape[0] - 1)
    ok &= mats != MATERIAL_IDS["sphere"]
    assert 0.8 < ok.mean() < 0.95  # a 30-degree tile pokes out of the frame at its corners
    i, j = np.rint(br[ok]).astype(int), np.rint(bc[ok]).astype(int)
    # material ids are sampled nearest, at the same points: they agree exactly
    assert np.array_equal(big[i, j], mats[ok])
    # normals are the big scene's turned by +30 degrees; where a pixel sits on a tessera (not on
    # an edge where bilinear sampling mixes two tesserae) they agree to float precision
    t = np.radians(30.0)
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    pred = rot @ camp.truth["normals"][:2, i, j]
    assert np.median(np.abs(pred - tile.simulation.truth["normals"][:2][:, ok])) < 1e-5


def test_position_hints_error():
    exact = render(small())
    noisy = render(small(position_error=3.0, write_rotation_hints=False))
    err = np.array([h["position"] for h in noisy.hints]) - np.array([h["position"] for h in exact.hints])
    assert 0.3 < np.abs(err).max() < 15.0  # 12 draws of N(0, 3): within 5 sigma, not all tiny
    assert all("rotation" not in h for h in noisy.hints)
    assert [t.offset for t in noisy.tiles] == [t.offset for t in exact.tiles]  # the truth is unchanged


def test_unknown_rotation_tile_refused():
    with pytest.raises(ParameterError, match=r"campaign.rotations names unknown tiles \['t99'\]"):
        render(small(rotations={"t99": 90.0}))


def test_write_campaign(tmp_path, camp):
    out = write_simulation(camp, tmp_path / "ceiling")
    spec = json.loads((out / "campaign.json").read_text())
    assert spec["name"] == "ceiling" and spec["capture_type"] == "free-hand"
    assert [t["path"] for t in spec["tiles"]] == [t.name for t in camp.tiles]
    assert spec["tiles"][4]["position"] == [48.0, 48.0]
    tiles = json.loads((out / "truth" / "tiles.json").read_text())
    assert tiles[5]["offset"] == [96.0, 48.0] and tiles[5]["rotation"] == 0.0
    assert np.load(out / "truth" / "normals.npy").shape == (3, 112, 160)
    for t in spec["tiles"]:
        cs = open_capture(out / t["path"])
        assert len(cs) == 12 and cs.meta.source == "free-hand" and len(cs.meta.spheres) == 1
        assert cs.meta.light_positions is not None
        assert (out / t["path"] / "truth" / "normals.npy").is_file()


def test_write_reports_progress(tmp_path):
    seen = []
    write_simulation(render(small()), tmp_path / "p", progress=lambda f, step: seen.append((f, step)))
    assert [s for _, s in seen] == [f"tile t{r}{c}" for r in range(2) for c in range(3)]
    assert seen[-1][0] == 1.0 and all(a < b for (a, _), (b, _) in zip(seen, seen[1:]))
