"""The stitch as tasks (issue 29): chunks written with CRC markers, a re-run resuming from the
chunks written and checked (a chunk cut short or lost made again), the plan's chunks reaching only
the tiles that cover them, and the same mosaic with a worker process killed mid-stitch. The stitch
of tiles in an S3 store on worker processes is test_stitch_loopback.py's."""

from __future__ import annotations

import json
from pathlib import Path

import dask
import numpy as np
import pytest
import zarr

from pipeline.io.result import open_result
from pipeline.options import StitchOptions
from workers.campaign import stitch_job as stitchjob
from workers.bench.stitch import make_campaign
from workers.campaign.stitch import open_tiles
from workers.campaign.stitch_job import stitch_tiles

OPTS = StitchOptions(chunk=128)


@pytest.fixture(scope="module")
def tiles(tmp_path_factory):
    """A 2 x 3 grid of synthetic fitted tiles of 256^2 (25 % overlap), their specs and hints."""
    made = make_campaign(tmp_path_factory.mktemp("tiles"), 2, 3)
    opened, names, specs = open_tiles(made["paths"], None, mask_spheres=False)
    return made, opened, names, specs, [np.array(h) for h in made["hints"]]


def _stitch(tiles, out: Path):
    _, opened, names, specs, hints = tiles
    with dask.config.set(scheduler="threads"):
        return stitch_tiles(specs, str(out), hints=hints, opts=OPTS, names=names, base_attrs=opened[0].attrs)


@pytest.fixture(scope="module")
def reference(tiles, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ref.zarr"
    info = _stitch(tiles, out)
    return out, info


def _arrays(path) -> dict[str, np.ndarray]:
    group = zarr.open_group(str(path), mode="r")
    return {f"{name}/{k}": group[name][k][...] for name in group.group_keys() if name != "OME"
            for k in group[name].array_keys()}


def test_stitch_report_and_result(reference):
    out, info = reference
    res = open_result(out)
    assert res.attrs["stitch"]["unplaced"] == []
    assert res.levels("mean") >= 2
    steps = info["timings"]
    assert steps["blend"]["tasks"] > 0
    assert steps["blend"]["skipped"] == 0 and steps["blend"]["written"] > 0
    assert not Path(f"{out}.stitch").exists()  # the plan and markers are gone once the mosaic is whole
    for name, a in _arrays(out).items():
        assert np.isfinite(a).all(), name


def test_each_chunk_reaches_only_the_tiles_that_cover_it(tiles, reference, tmp_path, monkeypatch):
    plans = []
    real = stitchjob._run_chunks
    monkeypatch.setattr(stitchjob, "_run_chunks", lambda plan, t, r: (plans.append(plan), real(plan, t, r)))
    _stitch(tiles, tmp_path / "m.zarr")
    plan = plans[0]
    c = plan["chunk"]
    from stitching.blend import tile_bbox

    sizes = [len(reach) for reach in plan["chunks"].values()]
    assert max(sizes) < len(plan["tiles"]) and min(sizes) >= 1
    for key, reach in plan["chunks"].items():
        cy, cx = map(int, key.split("."))
        for n, t in enumerate(plan["tiles"]):
            x0, x1, y0, y1 = tile_bbox(t["shape"], np.asarray(t["transform"]))
            overlaps = x0 < (cx + 1) * c and x1 > cx * c and y0 < (cy + 1) * c and y1 > cy * c
            assert (n in reach) >= overlaps, (key, n)


class Interrupt(Exception):
    pass


def test_a_rerun_resumes_from_the_chunks_written_and_checked(tiles, reference, tmp_path, monkeypatch):
    ref, _ = reference
    out = tmp_path / "m.zarr"

    def stop(*args, **kwargs):
        raise Interrupt()

    with monkeypatch.context() as m:
        m.setattr(stitchjob, "_finish", stop)  # interrupted after the chunks, before the metadata
        with pytest.raises(Interrupt):
            _stitch(tiles, out)
    markers = sorted(Path(f"{out}.stitch/chunks/0").glob("*.json"))
    assert len(markers) > 2
    # one chunk cut short (a half-written object), one lost: both are made again, the others kept
    cut = json.loads(markers[0].read_text())["chunks"]
    key = next(k for k, crc in cut.items() if crc is not None and k.startswith("coefficients/"))
    obj = out / key
    obj.write_bytes(obj.read_bytes()[: obj.stat().st_size // 2])
    lost = next(k for k, crc in json.loads(markers[1].read_text())["chunks"].items() if crc is not None)
    (out / lost).unlink()
    info = _stitch(tiles, out)
    blend = info["timings"]["blend"]
    assert blend["skipped"] == blend["tasks"] - 2
    assert info["timings"]["pyramid"]["skipped"] == info["timings"]["pyramid"]["tasks"]
    assert "registration" not in info["timings"]  # the plan was reused: no pair registered again
    a, b = _arrays(ref), _arrays(out)
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


@pytest.mark.slow
def test_a_worker_killed_mid_stitch_leaves_the_same_mosaic(tiles, reference, tmp_path):
    import os
    import signal
    import threading
    import time

    from workers.runtime.cluster import client_for

    _, opened, names, specs, hints = tiles
    ref, _ = reference
    out = tmp_path / "m.zarr"
    killed = []
    with client_for(None, n_workers=2, memory_limit="2GiB", set_as_default=False) as client, \
            dask.config.set(scheduler=client.get):
        pids = list(client.run(os.getpid).values())

        def kill_once_chunks_are_written():
            deadline = time.monotonic() + 600
            while time.monotonic() < deadline and not killed:
                if len(list(Path(f"{out}.stitch/chunks/0").glob("*.json"))) >= 3:
                    os.kill(pids[0], signal.SIGKILL)  # a worker process dies mid-blend
                    killed.append(pids[0])
                time.sleep(0.05)

        killer = threading.Thread(target=kill_once_chunks_are_written, daemon=True)
        killer.start()
        stitch_tiles(specs, str(out), hints=hints, opts=OPTS, names=names, base_attrs=opened[0].attrs)
        killer.join(5)
    assert killed, "the stitch ended before a worker could be killed"
    a, b = _arrays(ref), _arrays(out)
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
