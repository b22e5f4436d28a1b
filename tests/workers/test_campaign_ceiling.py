"""`run_campaign` end to end on the simulated free-hand `ceiling` campaign (issue 8's harmonisation).

The preset as `make demo` and `tessera bench stitch --sim` use it, made small: 3 x 3 tiles of
128 px, each with its own 36 near lights all around it (25-70 degrees), glossy gold and glass
tesserae, a calibration sphere per tile and a 10 % spread of exposures. The numbers come from
`workers.bench.stitch.sim_agreement`, the benchmark's own measure (see its docstring).
"""

import json

import numpy as np
import pytest

from pipeline.io.result import open_result
from pipeline.simulate import load_scene, render, write_simulation
from workers.bench.stitch import sim_agreement
from pipeline.options import CampaignOptions, FitOptions, StitchOptions
from workers.campaign.run import run_campaign
from workers.campaign.stitch import SPHERE_FLAG, stitch_results

pytestmark = pytest.mark.slow

SCENE = {"campaign": {"tiles": [3, 3], "tile_size": [128, 128], "position_error": 2.0, "exposure_spread": 0.1,
                      "sphere_radius": 10.0}}


@pytest.fixture(scope="module")
def ceiling(tmp_path_factory):
    from workers.runtime.cluster import client_for

    tmp = tmp_path_factory.mktemp("ceiling")
    folder = write_simulation(render(load_scene("ceiling", SCENE)), tmp / "campaign")
    with client_for(None) as client:
        out = run_campaign(folder, tmp / "mosaic.zarr", options=CampaignOptions(fit=FitOptions(basis="ptm"), fit_chunk=64,
                                                                     stitch=StitchOptions(chunk=128)),
                           scheduler=client.scheduler.address)
    return open_result(out), folder


def test_neighbouring_overlaps_agree_in_relit_luminance(ceiling):
    res, folder = ceiling
    numbers = sim_agreement(res, folder)
    assert numbers["placed"] == 9 and numbers["neighbours"] == 12 and numbers["skipped"] == 0, numbers
    assert numbers["px"] < 0.5 and numbers["deg"] < 0.1, numbers  # issue 8's registration targets
    # Issue 8: after harmonisation the overlaps of neighbouring tiles agree in relit luminance within 1 %.
    # Measured where a per-tile gain is what decides it: at the lights both tiles sampled, on the
    # Lambertian pixels (the simulator's stone and grout), as the median over those lights of the
    # per-light median ratio over the overlap. 1 % is the issue's target; the tiles' exposures differ
    # by up to 20 % before it. What is left is the PTM's own misfit of the cosine, which differs with
    # each tile's light set (0.1-0.4 % per pair here, 0.37 % worst over the benchmark's 24 pairs).
    assert numbers["matte"] < 0.01, numbers
    # the gains undo the simulator's exposures: 1 %, as on the dome-lit matte campaign
    assert numbers["gain"] < 0.01, numbers
    # At the zenith every tile extrapolates (its highest light is at 70 degrees) and each PTM is off
    # the truth there by its own amount (3-6 %, see sim_agreement's zenith_truth): the 1 % is
    # not a harmonisation property there. 2 % bounds it (it was 7 % with one-sided light clusters).
    assert numbers["zenith"] < 0.02, numbers
    assert 0.0 < numbers["zenith_truth"][0] <= numbers["zenith_truth"][1] < 0.1, numbers


def test_without_gains_the_same_measure_sees_the_exposures(ceiling, tmp_path):
    res, folder = ceiling
    tiles = [res.path.parent / f"{res.path.name}.tiles" / f"{t['name']}.zarr" for t in res.attrs["stitch"]["tiles"]]
    off = open_result(stitch_results(tiles, tmp_path / "off.zarr", names=[p.stem for p in tiles],
                                     options=StitchOptions(gains=False, chunk=128)))
    assert sim_agreement(off, folder)["matte"] > 0.03


def test_calibration_sphere_flagged_only_where_no_other_tile_covers_it(ceiling):
    res, folder = ceiling
    bits = res.attrs["flag_bits"]
    assert SPHERE_FLAG in bits
    flagged = (res.read("flags").astype(np.int64) >> bits[SPHERE_FLAG]) & 1 == 1
    info = res.attrs["stitch"]
    truth = json.loads((folder / "truth" / "tiles.json").read_text())
    # each tile's sphere sits near its bottom-right corner: only the bottom-right tile's is not seen by
    # another tile (its neighbours below and to the right cover the others)
    centres = []
    for t, tt in zip(info["tiles"], truth):
        sph = tt["spheres"][0]
        centres.append((np.array(t["transform"]) @ [sph["cx"], sph["cy"], 1.0])[:2])
    rows, cols = np.nonzero(flagged)
    assert rows.size > np.pi * 10 ** 2  # the whole disc (radius 10 px) with its margin
    centre = np.array([cols.mean(), rows.mean()])
    last = [k for k, tt in enumerate(truth) if tt["grid"] == [2, 2]][0]
    assert np.hypot(*(centre - centres[last])) < 2.0
    for k, c in enumerate(centres):
        if k != last:
            assert not flagged[int(round(c[1])), int(round(c[0]))], truth[k]["name"]
    for name in res.layers:
        assert np.isfinite(res.read(name)).all(), name
