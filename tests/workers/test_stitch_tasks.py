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


def _stitch(tiles, out: Path, scheduler="threads", progress=None):
    _, opened, names, specs, hints = tiles
    return stitch_tiles(specs, str(out), hints=hints, opts=OPTS, names=names, base_attrs=opened[0].attrs,
                        scheduler=scheduler, progress=progress)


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
    monkeypatch.setattr(stitchjob, "_run_chunks", lambda plan, t, r, s: (plans.append(plan), real(plan, t, r, s)))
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


def test_pairs_batched_out_of_order_come_back_to_their_own_pair(tiles, tmp_path, monkeypatch):
    """Pairs run in batches of one size of overlap (registration) or in tile order (gains): each
    match and each ratio the job solves with is the one its own pair's task found."""
    from workers.campaign import stitch_pairs

    _, _, _, specs, _ = tiles
    seen, solved, found = {}, {}, {}
    real_judge, real_gains, real_gain = stitchjob.judge_and_place, stitchjob.estimate_gains, stitch_pairs.gain_task

    def judge(matches, candidates, *args):
        seen["pairs"] = [(m.i, m.j) if m is not None else pair for m, pair in zip(matches, candidates)]
        seen["candidates"] = list(candidates)
        alignment = real_judge(matches, candidates, *args)
        alignment.placement.used.reverse()  # placed pairs out of tile order: the gains' tasks take them sorted
        return alignment

    def gain(tile_i, tile_j, *args):
        out = real_gain(tile_i, tile_j, *args)
        found[(tile_i["url"], tile_j["url"])] = out["ratio"]
        return out

    def gains(n, ratios, **kwargs):
        solved["ratios"] = ratios
        return real_gains(n, ratios, **kwargs)

    monkeypatch.setattr(stitchjob, "judge_and_place", judge)
    monkeypatch.setattr(stitchjob, "estimate_gains", gains)
    monkeypatch.setattr(stitch_pairs, "gain_task", gain)
    monkeypatch.setattr(stitchjob, "PAIRS_PER_TASK", 2)  # several batches on six tiles
    _stitch(tiles, tmp_path / "m.zarr")
    assert seen["pairs"] == seen["candidates"] and len(seen["pairs"]) > 2
    assert len(solved["ratios"]) > 2
    for i, j, ratio, _ in solved["ratios"]:
        np.testing.assert_equal(ratio, found[(specs[i]["url"], specs[j]["url"])])


class Interrupt(Exception):
    pass


def _interrupted(tiles, out: Path, monkeypatch) -> None:
    """A stitch into ``out`` interrupted after its chunks, before the metadata."""
    def stop(*args, **kwargs):
        raise Interrupt()

    with monkeypatch.context() as m:
        m.setattr(stitchjob, "_finish", stop)
        with pytest.raises(Interrupt):
            _stitch(tiles, out)


def test_a_rerun_resumes_from_the_chunks_written_and_checked(tiles, reference, tmp_path, monkeypatch):
    ref, _ = reference
    out = tmp_path / "m.zarr"
    _interrupted(tiles, out, monkeypatch)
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
    assert blend["skipped"] == blend["chunks"] - 2
    assert info["timings"]["pyramid"]["skipped"] == info["timings"]["pyramid"]["chunks"]
    assert "registration" not in info["timings"]  # the plan was reused: no pair registered again
    a, b = _arrays(ref), _arrays(out)
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_a_chunk_of_level_1_lost_is_made_again_from_level_0_read_back(tiles, reference, tmp_path, monkeypatch):
    """A region task makes its chunk of level 1 from the level-0 chunks it blended, in memory; when
    those were already written and checked (a re-run), it reads them back from the store instead."""
    ref, _ = reference
    out = tmp_path / "m.zarr"
    _interrupted(tiles, out, monkeypatch)
    marker = sorted(Path(f"{out}.stitch/chunks/1").glob("*.json"))[0]
    lost = [k for k, crc in json.loads(marker.read_text())["chunks"].items() if crc is not None]
    for key in lost:
        (out / key).unlink()
    info = _stitch(tiles, out)
    steps = info["timings"]
    assert steps["blend"]["skipped"] == steps["blend"]["chunks"]  # level 0 kept, not blended again
    assert steps["pyramid"]["skipped"] == steps["pyramid"]["chunks"] - 1 and steps["pyramid"]["read"] > 0
    a, b = _arrays(ref), _arrays(out)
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
    with client_for(None, n_workers=2, memory_limit="2GiB", set_as_default=False) as client:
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
        stitch_tiles(specs, str(out), hints=hints, opts=OPTS, names=names, base_attrs=opened[0].attrs,
                     scheduler=client)
        killer.join(5)
    assert killed, "the stitch ended before a worker could be killed"
    a, b = _arrays(ref), _arrays(out)
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_two_stitches_on_two_clients_in_two_threads_keep_to_their_own_and_leave_dask_config_alone(
        tiles, reference, tmp_path):
    """The scheduler is given to every ``dask.compute`` of the stitch, never set in dask's config:
    each stitch's tasks run on its own client's workers, and dask's config is the same during and after."""
    import threading

    from workers.runtime.cluster import client_for

    ref, _ = reference
    before = dask.config.get("scheduler", None)
    seen, infos, errors = [], {}, []

    def run(name, client):
        try:
            infos[name] = _stitch(tiles, tmp_path / f"{name}.zarr", scheduler=client,
                                  progress=lambda f, s: seen.append(dask.config.get("scheduler", None)))
        except Exception as exc:  # reported below: a thread's exception is not raised in the test
            errors.append(exc)

    with client_for(None, n_workers=1, processes=False) as a, client_for(None, n_workers=1, processes=False) as b:
        for client in (a, b):
            client.get_task_stream()  # the schedulers record their task streams from here on
        threads = [threading.Thread(target=run, args=(name, client)) for name, client in (("a", a), ("b", b))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(600)
        assert not errors, errors
        for name, client in (("a", a), ("b", b)):
            keys = [str(t["key"]) for t in client.get_task_stream()]
            regions = sum(k.startswith("region_task") for k in keys)
            assert regions == infos[name]["timings"]["blend"]["tasks"] > 0, (name, regions)
            pairs = sum(k.startswith("pair_batch_task") for k in keys)
            assert pairs == infos[name]["timings"]["registration"]["tasks"] > 0, (name, pairs)
    assert seen and all(s == before for s in seen), set(map(str, seen))
    assert dask.config.get("scheduler", None) == before
    want = _arrays(ref)
    for name in ("a", "b"):
        got = _arrays(tmp_path / f"{name}.zarr")
        assert got.keys() == want.keys()
        for key in want:
            np.testing.assert_array_equal(got[key], want[key], err_msg=f"{name}: {key}")


def test_the_gains_bilinear_samples_are_map_coordinates_bit_for_bit():
    """Every plane sampled at once with ``map_coordinates(order=1, mode="nearest")``'s own
    arithmetic: the samples (float64) equal its, points on whole pixels and the window's last
    row and column included."""
    from scipy.ndimage import map_coordinates

    from workers.campaign.stitch_pairs import _sample, _sample_box

    rng = np.random.default_rng(3)
    tile = (rng.random((6, 90, 120), dtype=np.float32) * 3 - 1)
    xs, ys = rng.uniform(10, 119, 3000), rng.uniform(20, 89, 3000)
    xs[:50], ys[50:100] = np.floor(xs[:50]), np.floor(ys[50:100])
    xs[100:110], ys[110:120] = 119.0, 89.0
    pts = np.stack([xs, ys])
    box = _sample_box((90, 120), pts)
    window = tile[box]
    want = np.stack([map_coordinates(p.astype(np.float64), [ys - box[1].start, xs - box[2].start], order=1,
                                     mode="nearest") for p in window])
    np.testing.assert_array_equal(_sample(window, box, pts), want)
    np.testing.assert_array_equal(_sample(window[0], box, pts), want[0])


def test_whole_chunks_written_by_the_stitch_are_zarrs_own_bytes(tmp_path):
    """A whole chunk encoded by ``write_regions`` (no codec pipeline) is the object zarr's own
    assignment stores: inner and edge chunks, a chunk of zeros (absent either way) and one of -0.0
    (stored: zarr compares bits), float32 and uint16."""
    from pipeline.io.result import RESULT_CODEC
    from workers.campaign.stitch_store import write_regions

    rng = np.random.default_rng(5)
    cases = {"inner": (Ellipsis, slice(0, 64), slice(64, 128)), "edge": (Ellipsis, slice(64, 100), slice(128, 150)),
             "zeros": (Ellipsis, slice(0, 64), slice(0, 64)), "minus0": (Ellipsis, slice(64, 100), slice(0, 64))}
    layers = (("f", np.float32, (3,)), ("u", np.uint16, ()))
    writes = []
    for name, dtype, lead in layers:
        for case, sel in cases.items():
            shape = lead + tuple(len(range(*s.indices(n))) for s, n in zip(sel[1:], (100, 150)))
            values = (rng.random(shape) * 1000).astype(dtype)
            if case == "zeros":
                values[...] = 0
            if case == "minus0":
                values[...] = -0.0 if dtype == np.float32 else 0
            writes.append((name, sel, values))
    stores = {}
    for how in ("zarr", "ours"):
        root = zarr.open_group(str(tmp_path / f"{how}.zarr"), mode="w")
        for name, dtype, lead in layers:
            root.create_array(name, shape=lead + (100, 150), chunks=lead + (64, 64), dtype=dtype, fill_value=0,
                              compressors=RESULT_CODEC)
        if how == "zarr":
            for name, sel, values in writes:
                root[name][sel] = values
        else:
            write_regions(str(tmp_path / "ours.zarr"), None, writes, token="t")
        stores[how] = {p.relative_to(tmp_path / f"{how}.zarr"): p.read_bytes()
                       for p in (tmp_path / f"{how}.zarr").rglob("*") if p.is_file() and "c" in p.parts}
    assert stores["ours"] == stores["zarr"]
    assert any(p.parts[0] == "f" for p in stores["zarr"]) and len(stores["zarr"]) >= 5
