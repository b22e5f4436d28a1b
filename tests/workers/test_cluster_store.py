"""A tile task on an object store (issue 19): its blocks copied into the store as it fits, a task
interrupted mid-tile resumed from them, and a task whose worker closes under it trusted with nothing.

The store is moto's S3 server on loopback with a versioned bucket: the versions it keeps (one per
PUT of a key) count the objects written, independently of the code under test.
"""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from pipeline.io.result import open_result
from storage.store import store_path

try:
    from tests.workers import chunk_data as cd
    from tests.workers import cluster_sim as sim
except ImportError:  # tests/workers is not a package: pytest put its folder on sys.path
    import chunk_data as cd
    import cluster_sim as sim

CHUNK = 16  # a 64 x 48 tile: 4 x 3 = 12 blocks


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """(fs, store mapping, tile URL, local capture folder, the bucket as cluster_sim.Versioned): one
    tile's capture in a versioned bucket (every write kept)."""
    import s3fs

    from storage.store import push_tree

    cap, _, _ = cd.write_set(tmp_path_factory.mktemp("store") / "t00", 64, 48, 12)
    with sim.s3_server() as (endpoint, bucket):
        versioned = sim.Versioned(endpoint, bucket)
        fs = s3fs.S3FileSystem(**sim.store_options(endpoint))
        push_tree(fs, cap, f"{bucket}/capture/t00")
        scratch = tmp_path_factory.mktemp("scratch")
        yield fs, {"url": f"s3://{bucket}", "options": sim.store_options(endpoint), "scratch": str(scratch),
                   "retry_seconds": 5}, f"s3://{bucket}/capture/t00", cap, versioned


@pytest.fixture(scope="module")
def reference(store, tmp_path_factory):
    from workers.fit.run import run_fit

    _, _, _, cap, _ = store
    return open_result(run_fit(cap, tmp_path_factory.mktemp("ref") / "ref.zarr", chunk=CHUNK))


def _same(result, reference) -> None:
    assert result.layers == reference.layers
    for name in reference.layers:
        np.testing.assert_array_equal(np.asarray(result.array(name)[...]), np.asarray(reference.array(name)[...]),
                                      err_msg=name)


class Interrupt(Exception):
    pass


def _stopped_after_five_blocks(monkeypatch):
    """The fit's block writes fail once five blocks are written (their markers counted in the partial
    fit; the tile's blocks are written one at a time), as a worker lost there would stop it."""
    from pathlib import Path

    from workers.fit import results as fitstore

    real = fitstore.write_block

    def write_block(packed, group_path, layout, ij, region):
        if len(list((Path(group_path) / fitstore.MARKERS).glob("*.json"))) >= 5:
            raise Interrupt("stopped by the test")
        return real(packed, group_path, layout, ij, region)

    monkeypatch.setattr(fitstore, "write_block", write_block)


def test_a_tile_interrupted_mid_fit_resumes_from_the_blocks_in_the_store(store, reference, tmp_path, monkeypatch):
    from storage.store import fetch_tree
    from workers.store.campaign import fit_tile_to_store, tile_manifest_ok

    fs, st, tile_url, _, bucket = store
    result_url = f"{st['url']}/run-a/t00.zarr"
    with monkeypatch.context() as m:
        _stopped_after_five_blocks(m)
        with pytest.raises(Interrupt, match="stopped by the test"):
            fit_tile_to_store(tile_url, result_url, st, fit_options=None, chunk=CHUNK, calibrate_lights=False)
    prefix = store_path(result_url) + ".partial"
    fs.invalidate_cache()
    markers = sorted(p.rsplit("/", 1)[1] for p in fs.find(f"{prefix}/_tessera_blocks"))
    n = len(markers)
    assert n == 5, markers  # every block written before the stop, each after its chunks
    bucket_prefix = prefix.split("/", 1)[1]  # the key prefix in the bucket
    assert bucket.writes(f"{bucket_prefix}/_tessera_blocks/") == [f"{bucket_prefix}/_tessera_blocks/{m}"
                                                            for m in markers]  # each written once
    assert not fs.exists(store_path(result_url) + ".json")  # no result yet

    manifest = fit_tile_to_store(tile_url, result_url, st, fit_options=None, chunk=CHUNK, calibrate_lights=False)
    blocks = manifest["blocks"]
    assert (blocks["restored"], blocks["resumed"], blocks["fitted"]) == (n, n, 12 - n)
    assert blocks["copied"] in (12 - n - 1, 12 - n)  # not the block that completed the fit
    fs.invalidate_cache()
    assert bucket.objects(f"{bucket_prefix}/") == []  # the copy is removed once the result is in
    put = bucket.writes(f"{bucket_prefix}/_tessera_blocks/")
    assert len(put) == len(set(put)) == n + blocks["copied"]  # each block written to the store once
    objects = bucket.writes(f"{bucket_prefix}/")
    assert len(objects) == len(set(objects))  # nothing of the copy written twice
    local = tmp_path / "fetched"
    fetch_tree(fs, f"{store_path(result_url).rsplit('/', 1)[0]}/{manifest['data']}", local)
    assert tile_manifest_ok(local, manifest)
    _same(open_result(local), reference)


def test_a_copy_cut_before_its_first_block_resumes_from_nothing(store, reference, tmp_path, monkeypatch):
    """The store went away after the group's metadata was copied and before the first block's marker:
    the copy holds the fit's state but no markers' folder, and the next task fits every block."""
    from storage.store import fetch_tree
    from workers.store.campaign import fit_tile_to_store

    fs, st, tile_url, _, _ = store
    result_url = f"{st['url']}/run-d/t00.zarr"
    with monkeypatch.context() as m:
        _stopped_after_five_blocks(m)
        with pytest.raises(Interrupt):
            fit_tile_to_store(tile_url, result_url, st, fit_options=None, chunk=CHUNK, calibrate_lights=False)
    prefix = store_path(result_url) + ".partial"
    fs.invalidate_cache()
    copied = fs.find(prefix)
    fs.rm([p for p in copied if not p.endswith("/zarr.json")])  # what a cut after the metadata leaves
    fs.invalidate_cache()
    assert fs.exists(f"{prefix}/zarr.json") and not fs.find(f"{prefix}/_tessera_blocks")

    manifest = fit_tile_to_store(tile_url, result_url, st, fit_options=None, chunk=CHUNK, calibrate_lights=False)
    assert (manifest["blocks"]["restored"], manifest["blocks"]["resumed"], manifest["blocks"]["fitted"]) == (0, 0, 12)
    local = tmp_path / "fetched"
    fetch_tree(fs, f"{store_path(result_url).rsplit('/', 1)[0]}/{manifest['data']}", local)
    _same(open_result(local), reference)


def test_a_copy_removed_while_it_is_fetched_is_not_taken_up(store, tmp_path, monkeypatch):
    """The task that wrote a tile's copy finished the tile and removed the copy while another task
    fetched it: the other task starts from nothing, with no half-fetched partial left."""
    from workers.store import blocks

    fs, st, _, _, _ = store
    partial = tmp_path / "t.zarr.partial"

    def gone(fs_, prefix, local, seconds):
        (local / "coefficients").mkdir(parents=True)  # part of it fetched, then a key is gone
        raise FileNotFoundError("The specified key does not exist.")

    monkeypatch.setattr(blocks, "fetch", gone)
    copy = blocks.StoredPartial(fs, f"{store_path(st['url'])}/run-e/t00.zarr.partial", partial, seconds=1)
    copy.restore()
    assert copy.restored == 0 and not partial.exists()


def test_a_copy_from_other_options_is_not_reused(store, reference, monkeypatch):
    from workers.store.campaign import fit_tile_to_store

    fs, st, tile_url, _, _ = store
    result_url = f"{st['url']}/run-b/t00.zarr"
    with monkeypatch.context() as m:
        _stopped_after_five_blocks(m)
        with pytest.raises(Interrupt):
            fit_tile_to_store(tile_url, result_url, st, fit_options={"solver": "svd"}, chunk=CHUNK,
                              calibrate_lights=False)
    manifest = fit_tile_to_store(tile_url, result_url, st, fit_options=None, chunk=CHUNK, calibrate_lights=False)
    assert manifest["blocks"]["restored"] == 5  # the copy was there, from the svd fit
    assert manifest["blocks"]["resumed"] == 0 and manifest["blocks"]["fitted"] == 12


def test_a_manifest_without_the_groups_metadata_is_no_result(tmp_path):
    from workers.store.campaign import MANIFEST_FORMAT, tile_manifest_ok

    (tmp_path / "empty").mkdir()
    assert not tile_manifest_ok(tmp_path / "empty", {"format": MANIFEST_FORMAT, "files": {}})
    assert not tile_manifest_ok(tmp_path / "missing", {"format": MANIFEST_FORMAT, "files": {}})


def test_a_tile_task_whose_worker_closes_under_it_writes_no_manifest(store, tmp_path, monkeypatch):
    """A worker whose scheduler goes away closes and deletes its local directory (the task's
    scratch) while the task's thread runs on: the task must not take what is left for its result."""
    from distributed import Client, LocalCluster, get_worker

    import workers.fit.run
    from workers.store.campaign import fit_tile_to_store

    fs, st, tile_url, _, _ = store
    result_url = f"{st['url']}/run-c/t00.zarr"
    fit = workers.fit.run.run_fit
    ended = tmp_path / "ended.txt"  # the task's outcome (the task may be pickled: no shared objects)

    def fit_then_lose_the_worker(*args, **kwargs):
        out = fit(*args, **kwargs)
        worker = get_worker()
        local = worker.local_directory
        worker.loop.add_callback(worker.close, executor_wait=False, reason="test: scheduler gone")
        deadline = time.monotonic() + 30
        while (worker.status.name == "running" or os.path.exists(local)) and time.monotonic() < deadline:
            time.sleep(0.05)
        return out

    def task():
        try:
            fit_tile_to_store(tile_url, result_url, st, fit_options=None, chunk=CHUNK, calibrate_lights=False)
            ended.write_text("returned")
        except BaseException as exc:
            ended.write_text(f"{type(exc).__name__}: {exc}")
            raise

    monkeypatch.setattr(workers.fit.run, "run_fit", fit_then_lose_the_worker)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        client.submit(task, pure=False)
        sim.wait_until(ended.exists, 120, "the tile task to end")
    assert ended.read_text().startswith("WorkerClosing: "), ended.read_text()
    assert "the worker closed during the tile's fit" in ended.read_text()
    fs.invalidate_cache()
    assert not fs.exists(store_path(result_url) + ".json")


def _earlier_run(client, log, st, tiles_at: str, base: str, finish: dict[str, bool]) -> list:
    """Tile tasks of an earlier run of the job, started, then cancelled by their client (as a run
    that failed leaves them): each runs on until ``log/release`` exists, writes its tile's manifest
    when ``finish[name]`` (it finished the tile) and records when it ended."""
    import json

    from storage.store import store_fs
    from workers.store.campaign import MANIFEST_FORMAT
    from workers.store.tile_tasks import tile_key

    def earlier(name: str, done: bool) -> None:
        (log / f"earlier-{name}-started").write_text("")
        deadline = time.monotonic() + 60
        while not (log / "release").exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        if done:
            store_fs(st).pipe_file(f"{tiles_at}/{name}.zarr.json", json.dumps({"format": MANIFEST_FORMAT}).encode())
        (log / f"earlier-{name}-ended").write_text(repr(time.monotonic()))

    futures = [client.submit(earlier, name, done, key=tile_key(base, name, "run1"), pure=False)
               for name, done in finish.items()]
    sim.wait_until(lambda: all((log / f"earlier-{n}-started").exists() for n in finish), 60, "the earlier tasks")
    client.cancel(futures)
    assert not any(client.processing().values())  # the scheduler forgot them: only their worker knows
    return [(log / f"earlier-{n}-ended") for n in finish]


def test_a_rerun_waits_for_the_cancelled_tasks_of_its_tiles_that_still_run(store, tmp_path, monkeypatch):
    """An earlier run's tile tasks cancelled by their client run on: the rerun's task for a tile
    starts once the earlier one ended (they never run side by side), and a tile the earlier task
    finished is not fitted again. The worker has threads to spare: nothing else holds the rerun."""
    from types import SimpleNamespace

    from distributed import Client, LocalCluster

    from pipeline.options import CampaignOptions
    from workers.store import campaign as sc
    from workers.store import tile_tasks

    fs, st, _, _, _ = store
    base = f"{store_path(st['url'])}/run-f/result"
    tiles_at = f"{base}.tiles"
    log = tmp_path / "log"
    log.mkdir()

    def rerun_fit(tile_url, result_url, store, **kwargs):
        (log / f"{result_url.rsplit('/', 1)[1]}-started").write_text(repr(time.monotonic()))
        return {}

    monkeypatch.setattr(sc, "fit_tile_to_store", rerun_fit)
    monkeypatch.setattr(tile_tasks, "EARLIER_TASKS_POLL", 0.1)
    steps = []
    tiles = [SimpleNamespace(name="t00", path="t00"), SimpleNamespace(name="t01", path="t01")]
    with LocalCluster(n_workers=1, threads_per_worker=4, processes=False, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        ended = _earlier_run(client, log, st, tiles_at, base, {"t00": False, "t01": True})
        releaser = threading.Timer(1.5, (log / "release").write_text, [""])
        releaser.start()
        try:
            sc._fit_on_cluster(tiles, None, "c", tiles_at, base, st, CampaignOptions(), cluster.scheduler_address,
                               lambda f, s: steps.append(s))
        finally:
            releaser.join()
            sim.wait_until(lambda: all(p.exists() for p in ended), 60, "the earlier tasks to end")
    assert (log / "t00.zarr-started").exists(), steps
    assert float((log / "t00.zarr-started").read_text()) > float((log / "earlier-t00-ended").read_text())
    assert not (log / "t01.zarr-started").exists()  # finished by the earlier task
    assert any(s.startswith("fit: waiting for an earlier run's tasks of tiles ['t00', 't01']") for s in steps), steps
    assert "fit t01: finished by an earlier task (1/2)" in steps and "fit t00: done (2/2)" in steps, steps


def test_a_rerun_whose_tiles_an_earlier_task_holds_too_long_fails_clearly(store, tmp_path, monkeypatch):
    from types import SimpleNamespace

    from distributed import Client, LocalCluster

    from pipeline.options import CampaignOptions
    from workers.store import campaign as sc
    from workers.store import tile_tasks

    fs, st, _, _, _ = store
    base = f"{store_path(st['url'])}/run-g/result"
    log = tmp_path / "log"
    log.mkdir()
    monkeypatch.setattr(tile_tasks, "EARLIER_TASKS_WAIT", 0.5)
    monkeypatch.setattr(tile_tasks, "EARLIER_TASKS_POLL", 0.1)
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        ended = _earlier_run(client, log, st, f"{base}.tiles", base, {"t00": False})
        try:
            with pytest.raises(tile_tasks.TilesBusy, match=r"tiles \['t00'\]: a task of an earlier run of this job still "
                                                   r"fits them on inproc://\S+ after 0 s .* restart those workers"):
                sc._fit_on_cluster([SimpleNamespace(name="t00", path="t00")], None, "c", f"{base}.tiles", base, st,
                                   CampaignOptions(), cluster.scheduler_address, lambda f, s: None)
        finally:
            (log / "release").write_text("")
            sim.wait_until(lambda: all(p.exists() for p in ended), 60, "the earlier task to end")
