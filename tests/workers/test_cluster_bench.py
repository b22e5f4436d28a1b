"""`tessera bench cluster`'s measurements and projection, and `tessera demo --tiles N --tile-size S`
(issue 19)."""

from __future__ import annotations

import math

import pytest

from pipeline.errors import ParameterError
from workers.bench.cluster import CEILING_TILES, _gaps, _grid, _task_spans, capacity
from workers.bench.cluster_stitch import pair_speedups
from workers.cli.demo import DEMO_OVERRIDES, demo_scene


def test_scheduler_gaps_are_per_worker_idle_time_between_tile_tasks():
    def rec(key, worker, start, stop):
        return {"key": key, "worker": worker, "startstops": [{"action": "compute", "start": start, "stop": stop}]}

    stream = [rec("tessera-tile-a", "w1", 0.0, 1.0), rec("tessera-tile-b", "w1", 1.05, 2.0),
              rec("tessera-tile-c", "w2", 0.0, 1.5), rec("tessera-tile-d", "w2", 1.52, 3.0),
              rec("write-block-0-0", "w2", 1.5, 1.51)]  # not a tile task: ignored
    assert sorted(round(g, 3) for g in _gaps(stream)) == [0.02, 0.05]
    assert _grid(16) == (4, 4) and _grid(6) == (2, 3) and _grid(7) == (1, 7)


def test_tile_task_spans_and_the_speed_up_per_pair_of_runs_next_to_each_other():
    stream = [{"key": "tessera-tile-a", "startstops": [{"action": "transfer", "start": 0.0, "stop": 0.5},
                                                       {"action": "compute", "start": 0.5, "stop": 2.0}]},
              {"key": "tessera-job-x", "startstops": [{"action": "compute", "start": 0.0, "stop": 9.0}]}]
    assert _task_spans(stream) == [1.5]
    runs = [{"workers": 1, "fit_wall": 10.0}, {"workers": 2, "fit_wall": 5.5},  # rep 0: 1 then 2
            {"workers": 2, "fit_wall": 6.0}, {"workers": 1, "fit_wall": 11.0}]  # rep 1: 2 then 1
    assert pair_speedups(runs, "fit_wall") == [(10.0, 5.5), (11.0, 6.0)]
    assert pair_speedups(runs[:3], "fit_wall") == [(10.0, 5.5)]  # an unpaired run is left out


def test_capacity_scales_by_pixels_and_images_and_waves_of_tiles():
    rows, model = capacity(per_tile_core_s=2.0, bytes_per_tile=1e6, stitch_s_per_mpx=0.5, tile_px=500 * 500,
                           lights=25)
    assert model["scale"] == pytest.approx(24e6 / 250_000 * 2)  # pixels x images
    tile_h = 2.0 * model["scale"] / 3600
    by_cores = {r[0]: r for r in rows}
    assert by_cores[2][1] == pytest.approx(round(50 * tile_h, 2))  # 50 waves of 2 tiles
    assert by_cores[16][1] == pytest.approx(round(math.ceil(CEILING_TILES / 16) * tile_h, 2))  # 7 waves
    assert by_cores[256][1] == pytest.approx(round(CEILING_TILES * tile_h / 256, 2))  # blocks shared out
    assert all(r[2] == pytest.approx(round(0.5 * 2400 / 3600, 2)) for r in rows)  # stitch: one process
    fits = [r[1] for r in rows]
    assert fits == sorted(fits, reverse=True)


def test_demo_keeps_its_default_and_takes_tiles_and_tile_size():
    assert demo_scene(None, None) == (DEMO_OVERRIDES, 80)  # make demo's one-minute campaign
    scene, chunk = demo_scene("16", 512)
    assert scene["campaign"]["tiles"] == [4, 4] and scene["campaign"]["tile_size"] == [512, 512] and chunk == 256
    assert demo_scene("2x5", None)[0]["campaign"]["tiles"] == [2, 5]
    for bad in ("abc", "0", "30x30"):
        with pytest.raises(ParameterError, match=rf"--tiles {bad}: give"):
            demo_scene(bad, None)


@pytest.mark.slow
def test_demo_runs_a_campaign_of_the_size_given(tmp_path, run_cli):
    code, out, err = run_cli("demo", "--out", str(tmp_path / "d"), "--tiles", "1x2", "--tile-size", "64",
                             "--no-export")
    assert code == 0, err
    from pipeline.io.result import open_result

    res = open_result(tmp_path / "d" / "mosaic.zarr")
    assert [t["name"] for t in res.attrs["stitch"]["tiles"]] == ["t00", "t01"]  # the 1 x 2 campaign asked for
    tiles = [open_result(p) for p in sorted((tmp_path / "d" / "mosaic.zarr.tiles").glob("*.zarr"))]
    assert [(t.height, t.width) for t in tiles] == [(64, 64), (64, 64)]


def _run(store, workers, wall):
    return {"store": store, "workers": workers, "tiles": 4, "fit_wall": wall, "stitch": float("nan"),
            "tile_fetch": 0.1, "tile_fit": 1.0, "tile_task": 1.2, "server_cpu": 0.0, "job_cpu": 0.1,
            "worker_cpu": 4.0, "overhead": 0.001, "bytes_in": 4e6, "bytes_out": 1e6, "peak_worker": 2**28,
            "workers_used": workers}


def test_the_report_has_one_table_and_speed_up_per_store():
    from workers.bench.cluster import render_markdown

    runs = [_run("s3", 1, 10.0), _run("s3", 2, 6.0), _run("s3", 2, 6.5), _run("s3", 1, 11.0),
            _run("files", 1, 8.0), _run("files", 2, 4.4), _run("files", 2, 4.2), _run("files", 1, 8.2)]
    md = render_markdown(runs, [], {"tiles": 4, "size": 128, "lights": 16, "load": "quiet"}, "cmd")
    s3, files = md.index("**Store: s3**"), md.index("**Store: files**")
    assert s3 < files
    assert "10.0 / 6.0 = 1.67x; 11.0 / 6.5 = 1.69x (median 1.68x)" in md[s3:files]
    assert "8.0 / 4.4 = 1.82x; 8.2 / 4.2 = 1.95x (median 1.89x)" in md[files:]
    assert "projected from the 1-worker runs on s3: 2.62 core-s" in md  # median of 10.0 and 11.0 over 4 tiles


def test_an_unknown_store_is_refused_naming_the_option(run_cli):
    code, out, err = run_cli("bench", "cluster", "--stores", "s3,nfs", "--no-write")
    assert code == 2 and "--stores 's3,nfs': give one or more of s3, files" in err


def test_stitch_capacity_from_the_measured_rates_shrinks_with_cores():
    from workers.bench.cluster_stitch import capacity_rows, pair_speedups, rates

    run = {"workers": 1, "stitch": 10.0, "mosaic_px": 4e6, "thresholds:task_seconds": 2.0,
           "registration:task_seconds": 1.0, "gains:task_seconds": 1.0, "blend:task_seconds": 5.0,
           "pyramid:task_seconds": 1.0, **{f"{s}:read": 4e6 for s in ("registration", "gains", "blend", "pyramid")},
           **{f"{s}:written": 0.0 for s in ("registration", "gains", "blend", "pyramid")}}
    m = rates([run, dict(run, workers=2, stitch=5.5)])
    assert m["per_mpx"]["blend"] == pytest.approx(1.25) and m["fixed"] == 2.0  # 5 core-s over 4 Mpx
    assert pair_speedups([run, dict(run, workers=2, stitch=5.0)]) == [(10.0, 5.0)]
    rows = [r for r in capacity_rows(60.0, m, 1.0) if r[0].startswith("1.2")]
    stitch_h = [r[3] for r in rows]  # 2, 16, 64, 256 cores: (2 + 2 core-s/Mpx x 1200 Mpx / cores) / 3600
    assert stitch_h == [round((2 + 2 * 1200 / c) / 3600, 3) for c in (2, 16, 64, 256)]
    assert rows[0][2] == round(50 * 60 / 3600, 3)  # 100 tiles on 2 cores: 50 waves of a 60 core-s tile
