"""`run_campaign` end to end on campaigns rendered by the simulator and fitted by `run_fit`.

Each campaign isolates what it tests: a matte stone mosaic under the dome (no near lights, no
spheres, no noise), with per-tile exposure gains and approximate positions; one variant has a tile
rotated by 90 degrees.
"""

import json

import numpy as np
import pytest
from scipy import ndimage

from pipeline.io.result import open_result
from pipeline.simulate import load_scene, render, write_simulation
from stitching.harmonise import relight_luminance, rotate_coefficients
from tests.stitching.seams import coverage, mosaic_to_truth, seam_steps
from tests.stitching.synth import cut, position_error
from pipeline.options import CampaignOptions, FitOptions, StitchOptions
from workers.campaign.run import run_campaign
from workers.campaign.stitch import stitch_results

pytestmark = pytest.mark.slow

SCENE = {"campaign": {"tiles": [2, 2], "tile_size": [96, 96], "overlap": 0.3, "sphere_radius": 0,
                      "exposure_spread": 0.15, "position_error": 1.5},
         "surface": {"mix": {"stone": 1.0, "glass": 0.0, "gold": 0.0}}}
ZENITH = np.array([[0.0, 0.0, 1.0]])
OBLIQUE = np.array([[0.55, 0.25, 0.7969], [-0.4, 0.5, 0.7681]])


@pytest.fixture(scope="module")
def cluster():
    from workers.runtime.cluster import client_for

    with client_for(None) as client:
        yield client.scheduler.address


def _campaign(tmp, cluster, rotations=None):
    scene = json.loads(json.dumps(SCENE))
    if rotations:
        scene["campaign"]["rotations"] = rotations
    folder = write_simulation(render(load_scene("mosaic", scene)), tmp / "campaign")
    out = run_campaign(folder, tmp / "mosaic.zarr", options=CampaignOptions(fit=FitOptions(basis="ptm"), fit_chunk=48,
                                                                     stitch=StitchOptions(chunk=64)),
                       scheduler=cluster)
    tiles = json.loads((folder / "truth" / "tiles.json").read_text())
    affines = [np.vstack([np.array(t["affine"]), [0, 0, 1.0]]) for t in tiles]
    return open_result(out), affines, tiles, folder


@pytest.fixture(scope="module")
def flat(tmp_path_factory, cluster):
    return _campaign(tmp_path_factory.mktemp("flat"), cluster)


@pytest.fixture(scope="module")
def turned(tmp_path_factory, cluster):
    return _campaign(tmp_path_factory.mktemp("turned"), cluster, rotations={"t01": 90.0})


def _found(res):
    return {k: np.array(t["transform"]) for k, t in enumerate(res.attrs["stitch"]["tiles"]) if t["placed"]}


def _truth_lambert(res, affines, folder):
    """Truth relit at the zenith (albedo luminance x n_z) on the mosaic grid."""
    albedo = np.load(folder / "truth" / "albedo.npy")
    normals = np.load(folder / "truth" / "normals.npy")
    m = mosaic_to_truth(res, affines)
    lum = cut(albedo.mean(axis=0) * np.clip(normals[2], 0, 1), m, (res.height, res.width))
    chroma = cut(albedo / albedo.mean(axis=0, keepdims=True), m, (res.height, res.width))
    return lum, chroma


def _relit(res, lights):
    return res.attrs["luminance_scale"] * relight_luminance(res.read("coefficients"), lights)


def test_positions_and_gains_recovered(flat):
    res, affines, tiles, _ = flat
    info = res.attrs["stitch"]
    assert info["unplaced"] == []
    px, deg = position_error(_found(res), affines, (96, 96))
    assert px < 0.5 and deg < 0.1, (px, deg)  # the targets; hints were ~1.5 px off
    # the per-tile gains undo the simulator's exposure gains (relative to the root tile)
    root = [t["name"] for t in info["tiles"]].index(info["root"])
    for t, truth in zip(info["tiles"], tiles):
        # 1 %: the same fit of the same matte surface under the same dome in each tile
        assert t["gain"] == pytest.approx(tiles[root]["gain"] / truth["gain"], rel=0.01)


def test_no_seam_in_colour_and_luminance_against_truth(flat, tmp_path):
    res, affines, _, folder = flat
    lum, chroma = _truth_lambert(res, affines, folder)
    inner = ndimage.binary_erosion(coverage(res).any(axis=0), iterations=3)
    ratio_lum = np.where(inner, _relit(res, ZENITH)[0] / np.maximum(lum, 1e-6), 1.0)
    steps = seam_steps(res, ratio_lum)
    assert steps.size == 4  # the four edge-sharing pairs of a 2 x 2 campaign
    # the tiles' exposures differ by up to 15 %; after harmonisation the step is under 1 %
    assert steps.max() < 0.01, steps
    rgb = res.read("rgb")
    for c in range(3):
        colour_steps = seam_steps(res, np.where(inner, rgb[c] / np.maximum(chroma[c], 1e-6), 1.0))
        assert colour_steps.max() < 0.01, (c, colour_steps)
    # control: the same tiles stitched without gains show the steps the measure is there to find
    tiles = sorted((res.path.parent / f"{res.path.name}.tiles").glob("*.zarr"))
    off = open_result(stitch_results(tiles, tmp_path / "off.zarr", hints=None, options=StitchOptions(gains=False, chunk=64)))
    lum_off, _ = _truth_lambert(off, affines, folder)
    inner_off = ndimage.binary_erosion(coverage(off).any(axis=0), iterations=3)
    ratio_off = np.where(inner_off, _relit(off, ZENITH)[0] / np.maximum(lum_off, 1e-6), 1.0)
    assert seam_steps(off, ratio_off).max() > 0.03


def test_overlaps_agree_after_harmonisation(flat):
    res, _, _, _ = flat
    # the per-pair ratios the gains were solved from, corrected by the gains, agree within 1 %
    info = res.attrs["stitch"]
    gains = [t["gain"] for t in info["tiles"]]
    assert len(info["gain_ratios"]) >= 4  # a 2 x 2 campaign: at least its four edge-sharing pairs
    for r in info["gain_ratios"]:
        assert r["ratio"] * gains[r["i"]] / gains[r["j"]] == pytest.approx(1.0, abs=0.01)


def test_result_is_readable_and_relights_with_the_cli(flat, tmp_path):
    from workers.cli import main

    res, _, _, _ = flat
    assert res.levels("coefficients") >= 2 and res.attrs["campaign"]["name"] == "mosaic"
    for name in res.layers:
        assert np.isfinite(res.read(name)).all()
    code = main(["relight", str(res.path), "--light", "0.3", "0.2", "0.93", "--render", "ptm",
                 "--out", str(tmp_path / "relit.tif")])
    assert code == 0 and (tmp_path / "relit.tif").stat().st_size > 0


def _oblique_errors(res, affines, folder, coefficients=None):
    """Per tile: median over its interior of stitched / truth at the oblique lights (truth:
    Lambertian, albedo x max(0, n . l)), and the median absolute per-pixel deviation from it."""
    albedo = np.load(folder / "truth" / "albedo.npy").mean(axis=0)
    normals = np.load(folder / "truth" / "normals.npy")
    m = mosaic_to_truth(res, affines)
    truth = np.stack([cut(albedo * np.clip(np.tensordot(l, normals, 1), 0, None), m, (res.height, res.width))
                      for l in OBLIQUE])
    coef = res.read("coefficients") if coefficients is None else coefficients
    relit = res.attrs["luminance_scale"] * relight_luminance(coef, OBLIQUE)
    levels, spread = [], []
    for region in coverage(res):
        region = ndimage.binary_erosion(region, iterations=4)
        r = relit[:, region] / truth[:, region]
        med = np.median(r, axis=1, keepdims=True)
        levels.append(med[:, 0])
        spread.append(np.median(np.abs(r / med - 1), axis=1))
    return np.array(levels), np.array(spread)


def test_tile_rotated_90_degrees_relights_like_the_unrotated_one(flat, turned):
    res_t, aff_t, tiles_t, folder_t = turned
    res_f, aff_f, _, folder_f = flat
    assert tiles_t[1]["rotation"] == 90.0 and res_t.attrs["stitch"]["unplaced"] == []
    px, deg = position_error(_found(res_t), aff_t, (96, 96))
    assert px < 0.5 and deg < 0.1, (px, deg)
    k = 1  # t01, the rotated tile; the two campaigns are two renderings (the rotation widens the scene)
    for res, aff, folder in ((res_t, aff_t, folder_t), (res_f, aff_f, folder_f)):
        levels, spread = _oblique_errors(res, aff, folder)
        others = np.median(np.delete(levels, k, axis=0), axis=0)
        # at oblique lights tile 1 relights like its neighbours (1 %) and like the truth pixel by
        # pixel (1 %, the PTM's approximation of the Lambertian cosine included), in both campaigns
        assert np.all(np.abs(levels[k] / others - 1) < 0.01), (levels, others)
        assert np.all(spread[k] < 0.01), spread
    # control: had the rotated tile kept its own light frame (coefficients not turned by -90 deg),
    # the same measure would see it
    coef = res_t.read("coefficients")
    region = coverage(res_t)[k]
    wrong = coef.copy()
    wrong[:, region] = rotate_coefficients(coef, 90.0)[:, region]
    levels, spread = _oblique_errors(res_t, aff_t, folder_t, coefficients=wrong)
    others = np.median(np.delete(levels, k, axis=0), axis=0)
    assert np.any(np.abs(levels[k] / others - 1) > 0.03) or np.any(spread[k] > 0.03), (levels, spread)
