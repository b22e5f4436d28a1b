"""One learnt basis for a whole campaign (`run_campaign`'s default): tiles with their own lights
share it, the mosaic relights from it, and a tile added later is projected onto the stored basis."""

import json

import numpy as np
import pytest

from pipeline.io.lp import read_lp, write_lp
from pipeline.io.result import open_result
from pipeline.options import CampaignOptions, StitchOptions
from pipeline.render import RenderParams
from pipeline.simulate import load_scene, render, write_simulation
from workers.fit.basis import load_basis
from workers.campaign.run import BASIS_JSON, run_campaign
from workers.fit.relight import relight_result

SCENE = {"campaign": {"tiles": [1, 3], "tile_size": [64, 64], "overlap": 0.3, "sphere_radius": 0,
                      "exposure_spread": 0.15, "position_error": 1.0}}
OPTIONS = CampaignOptions(fit_chunk=32, calibrate_lights=False, stitch=StitchOptions(chunk=64))
LIGHT = np.array([0.3, 0.2, 0.9327])

pytestmark = pytest.mark.slow  # three campaign runs (about a minute on an idle 2-core machine)


@pytest.fixture(scope="module")
def cluster():
    from workers.runtime.cluster import client_for

    with client_for(None) as client:
        yield client.scheduler.address


@pytest.fixture(scope="module")
def campaign(tmp_path_factory, cluster):
    """The 3-tile campaign run first with two tiles, then with the third added."""
    tmp = tmp_path_factory.mktemp("basis")
    folder = write_simulation(render(load_scene("mosaic", SCENE)), tmp / "campaign")
    full = json.loads((folder / "campaign.json").read_text())
    for k, tile in enumerate(full["tiles"]):  # free-hand sessions: each tile lacks its own lights
        lp = read_lp(folder / tile["path"] / "lights.lp")
        keep = [i for i in range(len(lp.names)) if i % 6 != k]
        write_lp(folder / tile["path"] / "lights.lp", [lp.names[i] for i in keep], lp.lights[keep])
        for i in sorted(set(range(len(lp.names))) - set(keep)):
            (folder / tile["path"] / lp.names[i]).unlink()
    first = dict(full, tiles=full["tiles"][:2])
    (folder / "campaign.json").write_text(json.dumps(first))
    out = tmp / "mosaic.zarr"
    run_campaign(folder, out, options=OPTIONS, scheduler=cluster)
    work = tmp / "mosaic.zarr.tiles"
    before = _mtimes(work)
    two = open_result(out)
    two = {"attrs": dict(two.attrs), "img": relight_result(two, LIGHT, RenderParams(mode="ptm", basis="rbf")),
           "ratio": _overlap_ratio(two, *[t["name"] for t in first["tiles"]])}
    (folder / "campaign.json").write_text(json.dumps(full))
    run_campaign(folder, out, options=OPTIONS, scheduler=cluster, overwrite=True)
    return {"folder": folder, "work": work, "two": two, "three": open_result(out), "before": before,
            "names": [t["name"] for t in full["tiles"]]}


def _mtimes(work):
    """When the stored basis and every tile result were written."""
    return {p.parent.name if p.name == "zarr.json" else p.name: p.stat().st_mtime_ns
            for p in (work / BASIS_JSON, *work.glob("*.zarr/zarr.json"))}


def _overlap_ratio(res, name_i, name_j):
    """Median over the overlap of tile i's relit value over tile j's (the stitch's gains applied)."""
    info = {t["name"]: t for t in res.attrs["stitch"]["tiles"]}
    ti, tj = info[name_i], info[name_j]
    ri, rj = open_result(ti["result"]), open_result(tj["result"])
    params = RenderParams(mode="ptm", basis="rbf")
    # in the input's units each; the stitch's gains bring them to one exposure
    vi = relight_result(ri, LIGHT, params).astype(np.float64).mean(axis=-1) * ti["gain"]
    vj = relight_result(rj, LIGHT, params).astype(np.float64).mean(axis=-1) * tj["gain"]
    mi, mj = np.array(ti["transform"]), np.array(tj["transform"])
    gy, gx = np.mgrid[3:ri.height - 3:2, 3:ri.width - 3:2].astype(float)
    pts = mi @ np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)])
    pj = np.linalg.inv(mj) @ pts
    inside = (pj[0] >= 3) & (pj[0] <= rj.width - 4) & (pj[1] >= 3) & (pj[1] <= rj.height - 4)
    a = vi[gy.ravel()[inside].astype(int), gx.ravel()[inside].astype(int)]
    b = vj[np.rint(pj[1][inside]).astype(int), np.rint(pj[0][inside]).astype(int)]
    ok = (a > 0.05 * a.max()) & (b > 0.05 * b.max())
    assert ok.sum() > 100
    return float(np.median(a[ok] / b[ok]))


def test_the_default_campaign_is_one_learnt_basis_over_tiles_with_their_own_lights(campaign):
    two = campaign["two"]
    assert two["attrs"]["basis"] == "rbf"
    stored = load_basis(campaign["work"] / BASIS_JSON)
    assert stored.info["campaign"] and stored.info["tiles"] == 2
    assert two["attrs"]["basis_model"]["mean"] == stored.to_dict()["mean"]
    lights = [np.asarray(open_result(campaign["work"] / f"{n}.zarr").attrs["lights"]) for n in campaign["names"][:2]]
    assert lights[0].shape != lights[1].shape or not np.allclose(lights[0], lights[1])  # each tile its own lights
    assert np.all(np.isfinite(two["img"])) and two["img"].max() > 0
    # the tiles' relit values agree across their overlap once the stitch's gains are applied
    assert abs(two["ratio"] - 1) < 0.02, two["ratio"]


def test_a_tile_added_later_is_projected_onto_the_stored_basis_without_relearning(campaign):
    work, before = campaign["work"], campaign["before"]
    after = _mtimes(work)
    assert after[BASIS_JSON] == before[BASIS_JSON]  # not learnt again
    stored = load_basis(work / BASIS_JSON).to_dict()
    names = campaign["names"]
    for n in names:
        assert open_result(work / f"{n}.zarr").attrs["basis_model"]["mean"] == stored["mean"], n
    # the first two tiles' fits were reused, not refitted
    assert len(after) == len(before) + 1 and all(after[k] == v for k, v in before.items())
    three = campaign["three"]
    assert [t["placed"] for t in three.attrs["stitch"]["tiles"]] == [True] * 3
    ratio = _overlap_ratio(three, names[1], names[2])
    assert abs(ratio - 1) < 0.02, ratio


def test_relearning_is_an_explicit_option(campaign, cluster):
    # run last: it learns the fixture's basis again, from the three tiles now
    folder, work = campaign["folder"], campaign["work"]
    old = load_basis(work / BASIS_JSON)
    out = campaign["three"].path
    run_campaign(folder, out, options=OPTIONS.replace(relearn_basis=True), scheduler=cluster, overwrite=True)
    new = load_basis(work / BASIS_JSON)
    assert old.info["tiles"] == 2 and new.info["tiles"] == 3
    assert not np.allclose(new.mean, old.mean)
    for n in campaign["names"]:  # every tile projected again, onto the new basis
        assert open_result(work / f"{n}.zarr").attrs["basis_model"]["mean"] == new.to_dict()["mean"], n

