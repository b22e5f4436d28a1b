"""Stitching fitted tiles end to end (workers.campaign.run.stitch_results) on synthetic PTM tiles."""

import json

import numpy as np
import pytest
from scipy import ndimage

from pipeline.errors import ParameterError, StitchError
from pipeline.io.result import open_result, write_result
from pipeline.io.campaign import load_campaign
from pipeline.options import StitchOptions
from stitching.align import tile_hint
from stitching.harmonise import relight_luminance, rotate_coefficients
from tests.stitching.ptm_synth import truth_layers, write_tiles
from tests.stitching.seams import coverage as _coverage
from tests.stitching.seams import seam_steps
from tests.stitching.synth import cut, grid_transforms, position_error
from workers.campaign.stitch import OUTSIDE_FLAG, side_files, stitch_results

TILE = (112, 112)
STEP = (86, 86)  # 26 px overlaps
LIGHTS = np.array([[0, 0, 1.0], [0.6, 0.3, 0.7416], [-0.5, -0.55, 0.6690], [0.2, -0.7, 0.6856]])
TRUTH = truth_layers((300, 300))
EXPOSURES = [1.0, 1.18, 0.86, 1.07]
SCALES = [0.8, 0.95, 0.7, 0.9]


def _stitch(tmp_path, angles, *, name="out.zarr", gains=True, jitter=2.0):
    truth_t = grid_transforms(2, 2, tile=TILE, step=STEP, jitter=jitter, angles=angles, seed=3)
    hints = grid_transforms(2, 2, tile=TILE, step=STEP, jitter=0.0, angles=angles, seed=3)
    tiles = tmp_path / f"tiles-{name}"
    tiles.mkdir()
    paths = write_tiles(tiles, TRUTH, truth_t, TILE, angles=angles, exposures=EXPOSURES, scales=SCALES)
    out = stitch_results(paths, tmp_path / name, hints=hints,
                         options=StitchOptions(chunk=64, gains=gains))
    return open_result(out), truth_t, paths


def _found(res):
    return {k: np.array(t["transform"]) for k, t in enumerate(res.attrs["stitch"]["tiles"]) if t["placed"]}


def _relit(res, lights):
    """Stitched luminance in input units (scale * L) at the lights: (N, Y, X)."""
    return res.attrs["luminance_scale"] * relight_luminance(res.read("coefficients"), lights)


def _truth_on_mosaic(res, truth_t, lights):
    """Truth luminance resampled on the mosaic grid through the recovered placement: (N, Y, X)."""
    found = _found(res)
    k = sorted(found)[0]
    mosaic_to_truth = truth_t[k] @ np.linalg.inv(found[k])
    coef = cut(TRUTH["coefficients"], mosaic_to_truth, (res.height, res.width))
    return relight_luminance(coef, lights)


def _seam_steps(res, truth_t):
    ratio = _relit(res, LIGHTS[:1])[0] / np.maximum(_truth_on_mosaic(res, truth_t, LIGHTS[:1])[0], 1e-6)
    return seam_steps(res, ratio)


@pytest.fixture(scope="module")
def rotated(tmp_path_factory):
    return _stitch(tmp_path_factory.mktemp("rot"), [0.0, 0.0, 0.0, 90.0])


def test_positions_recovered_and_pyramid_written(rotated):
    res, truth_t, _ = rotated
    info = res.attrs["stitch"]
    assert info["unplaced"] == []
    px, deg = position_error(_found(res), truth_t, TILE)
    assert px < 0.5 and deg < 0.1, (px, deg)  # the targets
    # multiscale layers: level k is ceil(level k-1 / 2), chunks of 64 (the chunk option)
    assert res.levels("coefficients") >= 3
    for name in res.layers:
        shapes = [res.array(name, lv).shape for lv in range(res.levels(name))]
        for a, b in zip(shapes, shapes[1:]):
            assert b[-2:] == ((a[-2] + 1) // 2, (a[-1] + 1) // 2)
        assert res.array(name, 0).chunks[-2:] == (64, 64)
        ome = res.group[name].attrs["ome"]
        assert ome["version"] == "0.5"
        assert [ax["name"] for ax in ome["multiscales"][0]["axes"]][-2:] == ["y", "x"]
        for lv in range(res.levels(name)):
            assert np.isfinite(res.read(name, lv)).all()
    assert res.group["coefficients"].attrs["basis"] == "ptm"
    layout, report = side_files(res.path)  # beside the result: no file but zarr nodes inside it
    assert layout.parent == res.path.parent and layout.stat().st_size > 1000
    assert json.loads(report.read_text())["root"] == info["root"]
    assert not (res.path / "layout.png").exists() and not (res.path / "stitch.json").exists()


def test_stitched_result_is_an_ome_zarr_collection_a_reader_recognises(rotated):
    import warnings

    import yaozarrs

    res, _, _ = rotated
    assert res.group.attrs["ome"] == {"version": "0.5", "bioformats2raw.layout": 3}
    assert res.group["OME"].attrs["ome"]["series"] == res.layers
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the old axis unit "pixel" (not a UDUNITS length) was a warning
        yaozarrs.validate_zarr_store(str(res.path))  # structure and metadata, every series
    for name in res.layers:  # no pixel size in these captures: no unit, scales in pixels
        axes = res.group[name].attrs["ome"]["multiscales"][0]["axes"]
        assert all("unit" not in ax for ax in axes)


def test_overlaps_agree_in_relit_luminance_after_harmonisation(rotated):
    res, truth_t, paths = rotated
    info = res.attrs["stitch"]
    tiles = info["tiles"]
    checked = 0
    for p in info["pairs"]:
        if not p["accepted"]:
            continue
        ti, tj = tiles[p["i"]], tiles[p["j"]]
        mi, mj = np.array(ti["transform"]), np.array(tj["transform"])
        # points of tile i's interior that tile j also covers, 3 px from j's border
        gy, gx = np.mgrid[3:TILE[0] - 3:2, 3:TILE[1] - 3:2].astype(float)
        pts = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)])
        pj = np.linalg.inv(mj) @ mi @ pts
        inside = (pj[0] > 3) & (pj[0] < TILE[1] - 4) & (pj[1] > 3) & (pj[1] < TILE[0] - 4)
        values = []
        for t, q, path in ((ti, pts[:, inside], paths[p["i"]]), (tj, pj[:, inside], paths[p["j"]])):
            coef = open_result(path).read("coefficients")
            c = np.stack([ndimage.map_coordinates(plane, [q[1], q[0]], order=1) for plane in coef])
            c = rotate_coefficients(c[:, None, :], t["angle"])[:, 0] * t["factor"]
            values.append(relight_luminance(c, LIGHTS))
        ratio = values[0] / values[1]
        # the issue's 1 %: the tiles' relit luminance over their overlap, at every light
        assert np.all(np.abs(np.median(ratio, axis=1) - 1) < 0.01), (p["tiles"], np.median(ratio, axis=1))
        # pixel by pixel the two resamplings of a 3 px grain texture differ by interpolation noise
        assert np.median(np.abs(ratio - 1)) < 0.02
        checked += 1
    assert checked >= 4


def test_no_visible_seam_against_the_truth(rotated, tmp_path):
    res, truth_t, _ = rotated
    steps = _seam_steps(res, truth_t)
    assert steps.size >= 4
    # with gains: steps are interpolation noise, well under 1%; the exposures differ by up to 37 %
    assert steps.max() < 0.01, steps
    # the same measure sees the seams when harmonisation is off: it can fail
    off, truth_off, _ = _stitch(tmp_path, [0.0, 0.0, 0.0, 90.0], name="nogain.zarr", gains=False)
    assert _seam_steps(off, truth_off).max() > 0.05


def test_stitched_luminance_matches_truth_everywhere(rotated):
    res, truth_t, _ = rotated
    got = _relit(res, LIGHTS)
    want = _truth_on_mosaic(res, truth_t, LIGHTS)
    covered = _coverage(res).any(axis=0)
    covered = ndimage.binary_erosion(covered, iterations=3)
    ratio = got[:, covered] / want[:, covered]
    level = np.median(ratio)  # one global exposure (the root tile's)
    # a texture of 3 px grain and 22 % contrast, placed within ~0.1 px and resampled twice (cubic):
    # 3 % per pixel at the 99th percentile, 0.6 % at the median (a gain error would move both)
    assert np.percentile(np.abs(ratio / level - 1), 99) < 0.03
    assert np.median(np.abs(ratio / level - 1)) < 0.006
    # pixels no tile covers are flagged outside the mosaic; covered ones are not
    outside = (res.read("flags") & (1 << res.attrs["flag_bits"][OUTSIDE_FLAG])) > 0
    any_cover = _coverage(res).any(axis=0)
    assert outside.any() and not outside[covered].any()
    assert outside[~ndimage.binary_dilation(any_cover, np.ones((3, 3), bool))].all()


def test_rotated_tile_relights_like_the_unrotated_one(rotated, tmp_path):
    res_rot, truth_rot, paths = rotated
    res_flat, truth_flat, _ = _stitch(tmp_path, [0.0, 0.0, 0.0, 0.0], name="flat.zarr")
    oblique = LIGHTS[1:]
    a = _relit(res_rot, oblique) / _truth_on_mosaic(res_rot, truth_rot, oblique)
    b = _relit(res_flat, oblique) / _truth_on_mosaic(res_flat, truth_flat, oblique)
    region_a = ndimage.binary_erosion(_coverage(res_rot)[3], iterations=3)
    region_b = ndimage.binary_erosion(_coverage(res_flat)[3], iterations=3)
    ra = a[:, region_a] / np.median(a)
    rb = b[:, region_b] / np.median(b)
    # both relight like the truth in tile 3's area within 1 % (median), at oblique lights
    assert np.median(np.abs(ra - 1)) < 0.01 and np.median(np.abs(rb - 1)) < 0.01
    # control: the rotated tile's coefficients used without turning them into the mosaic frame
    coef = open_result(paths[3]).read("coefficients")
    turned = rotate_coefficients(coef, 90.0)
    wrong = relight_luminance(coef, oblique)
    right = relight_luminance(turned, oblique)
    assert np.median(np.abs(wrong / right - 1)) > 0.05


def test_tile_without_real_overlap_is_reported_unplaced(tmp_path):
    truth_t = grid_transforms(1, 3, tile=TILE, step=STEP, jitter=1.0, seed=5)
    hints = grid_transforms(1, 3, tile=TILE, step=STEP, jitter=0.0, seed=5)
    truth_t[2] = np.array([[1.0, 0, 170.0], [0, 1.0, 180.0], [0, 0, 1]])  # elsewhere on the surface
    paths = write_tiles(tmp_path, TRUTH, truth_t, TILE, angles=[0.0] * 3, exposures=[1.0] * 3, scales=[1.0] * 3)
    res = open_result(stitch_results(paths, tmp_path / "o.zarr", hints=hints, names=["a", "b", "c"],
                                     options=StitchOptions(chunk=64)))
    info = res.attrs["stitch"]
    assert info["unplaced"] == ["c"]
    assert [t["placed"] for t in info["tiles"]] == [True, True, False]
    refused = [p for p in info["pairs"] if "c" in p["tiles"]]
    assert refused and not any(p["accepted"] for p in refused)
    # the mosaic covers the two placed tiles only
    assert res.width < TILE[1] + STEP[1] + 5


def test_bad_inputs_refused_and_nothing_left_behind(tmp_path):
    truth_t = grid_transforms(1, 2, tile=TILE, step=STEP, seed=5)
    paths = write_tiles(tmp_path, TRUTH, truth_t, TILE, angles=[0.0] * 2, exposures=[1.0] * 2, scales=[1.0] * 2)
    other = open_result(paths[1])
    layers = {n: other.read(n) for n in other.layers}
    layers["coefficients"] = layers["coefficients"][:4]
    hsh = write_result(tmp_path / "hsh.zarr", layers, {**other.attrs, "basis": "hsh2"})
    with pytest.raises(StitchError, match="basis 'hsh2' differs"):
        stitch_results([paths[0], hsh], tmp_path / "bad.zarr")
    assert not (tmp_path / "bad.zarr").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".bad.zarr")]
    (tmp_path / "exists.zarr").mkdir()
    with pytest.raises(ParameterError, match="exists; choose a new output path"):
        stitch_results(paths, tmp_path / "exists.zarr")


def test_campaign_json_validated(tmp_path):
    with pytest.raises(Exception, match="no campaign.json there"):
        load_campaign(tmp_path)
    (tmp_path / "campaign.json").write_text('{"name": "c", "tiles": [{"name": "a", "path": "a"}]}')
    with pytest.raises(Exception, match="folder 'a' does not exist"):
        load_campaign(tmp_path)
    (tmp_path / "campaign.json").write_text('{"name": "c", "tiles": [{"name": "a", "path": "a", "position": [1]}]}')
    with pytest.raises(Exception, match=r"field 'tiles.0.position'"):
        load_campaign(tmp_path)


def test_tile_hint_matches_simulator_convention():
    # the simulator: a tile rotated by theta shows the surface turned ccw about its centre;
    # its affine (tile -> scene) is [[c, -s], [s, c]] in (col, row) about the centre
    theta, shape, pos = 30.0, (100, 80), (40.0, 25.0)
    c, s = np.cos(np.deg2rad(theta)), np.sin(np.deg2rad(theta))
    ct, rt = (shape[1] - 1) / 2, (shape[0] - 1) / 2
    xc, yc = pos[0] + ct, pos[1] + rt
    sim_affine = np.array([[c, -s, xc - c * ct + s * rt], [s, c, yc - s * ct - c * rt]])
    np.testing.assert_allclose(tile_hint(pos, theta, shape)[:2], sim_affine, atol=1e-9)
    assert tile_hint(None, 10.0, shape) is None


def test_classes_cut_again_on_the_stitched_mean_with_one_threshold(tmp_path):
    from pipeline.cuts import classify

    truth_t = grid_transforms(1, 2, tile=TILE, step=STEP, seed=5)
    paths = write_tiles(tmp_path, TRUTH, truth_t, TILE, angles=[0.0] * 2, exposures=[1.0, 1.3], scales=[1.0, 0.8])
    for p in paths:  # give the tiles MV cuts (in their own luminance scales)
        import zarr

        zarr.open_group(str(p), mode="r+").attrs["thresholds"] = [0.5]
    res = open_result(stitch_results(paths, tmp_path / "c.zarr", hints=grid_transforms(1, 2, tile=TILE, step=STEP),
                                     options=StitchOptions(chunk=64)))
    root = [t["name"] for t in res.attrs["stitch"]["tiles"]].index(res.attrs["stitch"]["root"])
    factor = res.attrs["stitch"]["tiles"][root]["factor"]
    assert res.attrs["thresholds"] == pytest.approx([0.5 * factor])
    np.testing.assert_array_equal(res.read("classes"), classify(res.read("mean"), res.attrs["thresholds"]))
