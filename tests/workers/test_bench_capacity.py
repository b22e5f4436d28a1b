"""`tessera bench capacity` (issue 29): the ceiling's and the nave's wall time from per-step rates, given or
taken from a `tessera bench bigrun` record."""

from __future__ import annotations

import json

import pytest
import typer
from typer.testing import CliRunner

from workers.bench.capacity import capacity_rows, rates_of_record


def _record(completed: bool = True) -> dict:
    def phase(step, job, workers, read=0.0, written=0.0):
        return {"step": step, "job_cpu_s": job, "workers_cpu_s": workers, "read_mb": read, "written_mb": written}

    return {"scene": {"campaign": {"tiles": [2, 5], "tile_size": [1000, 1000]}, "lights": {"count": 20}},
            "mosaic": {"mpx": 8.0},
            "steps": {"campaign": {"completed": True, "phases": [phase("start", 5, 0), phase("lights", 2, 8),
                                                                 phase("fit", 30, 120), phase("stitch", 40, 0, 300, 100)]},
                      "export": {"completed": completed, "phases": [phase("export", 48, 0, 200, 200)]}}}


def test_the_rates_of_a_record_are_per_tile_pixel_and_image_and_per_mosaic_pixel():
    rates = rates_of_record(_record())
    assert rates["fit"] == pytest.approx((2 + 8 + 30 + 120) / (10 * 1.0 * 20))  # 10 tiles of 1 Mpx x 20 images
    assert rates["stitch"] == pytest.approx(40 / 8.0) and rates["export"] == pytest.approx(48 / 8.0)
    assert rates["store_mb"] == pytest.approx(800 / 8.0)
    assert rates_of_record(_record(), fitted_tiles=4)["fit"] == pytest.approx(160 / (4 * 20))  # a resumed run's
    with pytest.raises(typer.BadParameter, match="export step did not complete"):
        rates_of_record(_record(completed=False))


def test_the_table_shares_each_step_over_the_cores():
    rows = capacity_rows({"fit": 0.5, "stitch": 2.0, "export": 3.0, "store_mb": 100.0}, tile_mpx=24.0, images=50,
                         efficiency=0.8)
    ceiling_64 = next(r for r in rows if r[0].endswith("ceiling") and r[1] == 64)
    fit_s = 100 * 24 * 50 * 0.5 / (64 * 0.8)
    stitch_s, export_s = 2.0 * 1200 / (64 * 0.8), 3.0 * 1200 / (64 * 0.8)
    assert ceiling_64[2:6] == [round(fit_s / 60, 1), round(stitch_s / 60, 2), round(export_s / 60, 2),
                               round((fit_s + stitch_s + export_s) / 60, 1)]
    assert ceiling_64[6] == pytest.approx(100 * 1200 / 1e3 / (stitch_s + export_s), abs=0.01)
    assert [r[1] for r in rows] == [2, 16, 64, 256] * 2 and rows[-1][0].endswith("nave")
    nave_2 = next(r for r in rows if r[0].endswith("nave") and r[1] == 2)
    assert nave_2[2] == round(834 * 24 * 50 * 0.5 / (2 * 0.8) / 60)  # whole minutes from 100 on


def test_the_command_takes_a_record_and_lets_a_given_rate_win(tmp_path):
    from workers.cli import app

    path = tmp_path / "bigrun.json"
    path.write_text(json.dumps(_record()))
    out = CliRunner().invoke(app, ["bench", "capacity", "--record", str(path), "--fit-rate", "0.25"])
    assert out.exit_code == 0, out.output
    assert "fit 0.250 core-s" in out.output and "stitch 5.00 and export 6.00" in out.output
    assert "fit_rate given" not in out.output and "fit given" in out.output
    path.write_text(json.dumps(_record(completed=False)))
    bad = CliRunner().invoke(app, ["bench", "capacity", "--record", str(path)])
    assert bad.exit_code != 0 and "did not complete" in bad.output
