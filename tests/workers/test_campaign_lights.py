"""A campaign's light calibration hands its arrays to the tile's fit; the ``.lp`` is only an output."""

import numpy as np
import pytest

import workers.campaign.run
from pipeline.errors import CaptureError
from pipeline.io.lp import checked_lights, read_lp, write_lp
from pipeline.io.result import open_result
from pipeline.options import CampaignOptions, FitOptions, StitchOptions
from pipeline.simulate import load_scene, render, write_simulation
from workers.campaign.run import run_campaign

# one tile with a calibration sphere; the simulated dome's lights are off by a few degrees from the
# nominal ones its .lp holds (light-position error), so the calibrated directions differ from them
SCENE = {"campaign": {"tiles": [1, 1], "tile_size": [128, 128], "sphere_radius": 18}}


def test_tile_fit_takes_the_calibrated_lights_not_the_lp(tmp_path, monkeypatch):
    folder = write_simulation(render(load_scene("mosaic", SCENE)), tmp_path / "campaign")
    nominal = read_lp(folder / "t00" / "lights.lp")
    calibrated = []

    def calibrate_then_overwrite_the_lp(capture, out, **kwargs):
        res = real_run_lights(capture, out, **kwargs)
        calibrated.append(res)
        # after the calibration the .lp says something else (a valid file: the tile's nominal
        # lights): a fit that read its lights back from it would fit with these
        write_lp(res.lp, nominal.names, nominal.lights)
        return res

    real_run_lights = workers.campaign.run.run_lights
    monkeypatch.setattr(workers.campaign.run, "run_lights", calibrate_then_overwrite_the_lp)
    options = CampaignOptions(fit=FitOptions(basis="ptm"), fit_chunk=64, keep_tiles=True, stitch=StitchOptions(chunk=64))
    out = run_campaign(folder, tmp_path / "mosaic.zarr", options=options)

    (res,) = calibrated
    assert res.kept.all()
    angle = np.degrees(np.arccos(np.clip(np.sum(res.directions * nominal.lights, axis=1), -1, 1)))
    assert np.median(angle) > 0.5  # the two sets of lights are told apart
    fitted = np.asarray(open_result(tmp_path / "mosaic.zarr.tiles" / "t00.zarr").attrs["lights"])
    np.testing.assert_allclose(fitted, res.directions, atol=1e-12)
    assert open_result(out).attrs["campaign"]["name"]
    # the .lp stays an output beside the calibration's report
    assert res.lp.exists() and res.lp.with_suffix(".json").exists()


def test_calibrated_lights_are_checked_as_a_lp_row_is():
    lights, notes = checked_lights(["a", "b"], [[0.0, 0.0, 2.0], [0.6, 0.8, -0.01]], source="calibration")
    np.testing.assert_allclose(lights, [[0, 0, 1], [0.6, 0.8, 0]])
    assert len(notes) == 2 and "normalised" in notes[0] and "clamped" in notes[1]
    with pytest.raises(CaptureError, match="'b' is below the horizon"):
        checked_lights(["a", "b"], [[0.0, 0.0, 1.0], [0.0, 0.6, -0.8]], source="calibration")
    with pytest.raises(CaptureError, match="'a' is not finite"):
        checked_lights(["a"], [[np.nan, 0.0, 1.0]], source="calibration")
