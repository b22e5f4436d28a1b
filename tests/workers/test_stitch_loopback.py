"""The stitch by tasks interrupted on the loopback cluster with the S3 store (issue 29).

A ``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1 (:class:`cluster_sim.LoopbackCluster`,
which starts a worker again when it exits), the tiles and the mosaic in moto's S3 server on
loopback, the bucket versioned so that every write of an object is kept. Compared with the same
tiles stitched in this process from a local folder:

* a worker process killed (SIGKILL) mid-blend: the stitch goes on and gives the same mosaic;
* the scheduler killed mid-pyramid (once a chunk of level 1 is in the store, before they all are):
  the stitch fails, and once the scheduler is back its re-run gives the same mosaic, taking up
  the plan and every chunk already written and checked (no chunk of level 0 written twice).
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from pipeline.options import StitchOptions
from workers.bench.stitch import make_campaign
from workers.campaign.stitch import open_tiles
from workers.campaign.stitch_job import stitch_tiles

try:
    from tests.workers import cluster_sim as sim
except ImportError:  # tests/workers is not a package: pytest put its folder on sys.path
    import cluster_sim as sim

pytestmark = pytest.mark.slow

#: small chunks: many chunks a level, so the interruptions land while some are still to be made
OPTS = StitchOptions(chunk=128)


@pytest.fixture(scope="module")
def tiles(tmp_path_factory):
    """A 1 x 2 grid of synthetic fitted tiles of 256^2 in a local folder, their names and hints: a
    mosaic of 3 x 4 chunks at level 0 and 2 x 2 at level 1, so that each interruption lands with
    some chunks of its level written and some still to be made."""
    made = make_campaign(tmp_path_factory.mktemp("tiles"), 1, 2)
    return made, [np.array(h) for h in made["hints"]]


@pytest.fixture(scope="module")
def reference(tiles, tmp_path_factory) -> dict[str, np.ndarray]:
    """The tiles stitched in this process from the local folder: what every interrupted run must give."""
    made, hints = tiles
    opened, names, specs = open_tiles(made["paths"], None, mask_spheres=False)
    out = tmp_path_factory.mktemp("ref") / "ref.zarr"
    stitch_tiles(specs, str(out), hints=hints, opts=OPTS, names=names, base_attrs=opened[0].attrs, scheduler="threads")
    return _arrays(zarr.open_group(str(out), mode="r"))


@pytest.fixture(scope="module")
def s3(tiles):
    """(bucket, store options, fsspec file system, cluster_sim.Versioned, the tiles' specs in the bucket)."""
    import s3fs


    made, _ = tiles
    with sim.s3_server() as (endpoint, bucket):
        versioned = sim.Versioned(endpoint, bucket)
        options = sim.store_options(endpoint)
        fs = s3fs.S3FileSystem(**options)
        urls = sim.push_tiles(fs, bucket, made["paths"])
        opened, names, specs = open_tiles(urls, None, mask_spheres=False, options=options)
        yield bucket, options, fs, versioned, (opened, names, specs)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """Two workers that see none of the tests' files (a private tmpfs over them, when possible)."""
    logs = Path(os.environ.get("TESSERA_TEST_ARTIFACTS") or "/var/tmp") / f"stitch-loopback-{os.getpid()}"
    logs.mkdir(parents=True, exist_ok=True)
    c = sim.LoopbackCluster(logs, tmp_path_factory.getbasetemp(), n_workers=2)
    try:
        c.wait_for_workers(2, timeout=300)  # a loaded machine starts them slowly
        yield c
    finally:
        c.close()


def _arrays(group) -> dict[str, np.ndarray]:
    return {f"{name}/{k}": group[name][k][...] for name in group.group_keys() if name != "OME"
            for k in group[name].array_keys()}


def _stitch(cluster, s3, hints, out: str) -> dict:
    """The stitch of the bucket's tiles into ``out`` on the cluster, as the job runs it."""
    _, options, _, _, (opened, names, specs) = s3
    client = cluster.client()
    try:
        return stitch_tiles(specs, out, options=options, hints=hints, opts=OPTS, names=names,
                            base_attrs=opened[0].attrs, scheduler=client)
    finally:
        client.close()


def _markers(fs, path: str, level: int) -> list[str]:
    fs.invalidate_cache()
    try:
        return [p for p in fs.ls(f"{path}.stitch/chunks/{level}", detail=False) if p.endswith(".json")]
    except FileNotFoundError:
        return []


def _same_mosaic(s3, path: str, reference) -> None:
    _, options, fs, _, _ = s3
    fs.invalidate_cache()
    got = _arrays(zarr.open_group(zarr.storage.FsspecStore.from_url(f"s3://{path}", storage_options=options,
                                                                    read_only=True), mode="r"))
    assert got.keys() == reference.keys()
    for name in reference:
        np.testing.assert_array_equal(got[name], reference[name], err_msg=name)


def _watch(predicate, action, timeout: float = 120) -> tuple[threading.Thread, list]:
    """A thread calling ``action()`` once ``predicate()`` holds; the list gets ``action``'s result."""
    done: list = []

    def run():
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not done:
            if predicate():
                done.append(action())
            time.sleep(0.05)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, done


def test_a_worker_killed_mid_blend_leaves_the_same_mosaic(tiles, reference, s3, cluster):
    bucket, _, fs, _, _ = s3
    path = f"{bucket}/killed-worker.zarr"
    victim = cluster.workers[0]

    def kill():
        os.killpg(victim.pid, signal.SIGKILL)  # the worker process dies mid-blend
        return victim.pid

    watcher, killed = _watch(lambda: len(_markers(fs, path, 0)) >= 3, kill)
    info = _stitch(cluster, s3, tiles[1], f"s3://{path}")
    watcher.join(5)
    assert killed, "the stitch ended before a worker could be killed"
    assert info["timings"]["blend"]["read"] > 0  # the workers read the tiles from the bucket
    _same_mosaic(s3, path, reference)
    cluster.wait_for_workers(2, timeout=300)


def test_the_scheduler_restarted_mid_pyramid_the_rerun_gives_the_same_mosaic(tiles, reference, s3, cluster):
    bucket, _, fs, versioned, _ = s3
    path = f"{bucket}/restarted.zarr"
    state: dict = {}

    def kill():
        cluster.kill_scheduler()
        time.sleep(1.0)  # the workers lose the scheduler; what they wrote until then stays
        state["level1"] = len(_markers(fs, path, 1))
        return True

    watcher, killed = _watch(lambda: len(_markers(fs, path, 1)) >= 1, kill)
    with pytest.raises(Exception):  # the job loses its scheduler mid-pyramid
        _stitch(cluster, s3, tiles[1], f"s3://{path}")
    watcher.join(10)
    assert killed, "the stitch ended before the scheduler could be killed"
    plan = json.loads(fs.cat_file(f"{path}.stitch/plan.json"))
    rows, cols = plan["shape"]
    level1 = -(-((rows + 1) // 2) // plan["chunk"]) * -(-((cols + 1) // 2) // plan["chunk"])
    assert 1 <= state["level1"] < level1, (state, level1)  # mid-pyramid: some chunks of level 1, not all
    cluster.start_scheduler()
    cluster.wait_for_workers(2, timeout=300)
    info = _stitch(cluster, s3, tiles[1], f"s3://{path}")  # the job re-run
    steps = info["timings"]
    assert "registration" not in steps  # the plan was taken up: no pair registered again
    assert steps["pyramid"]["skipped"] >= state["level1"]
    level0 = [k for k in versioned.writes(f"{path.split('/', 1)[1]}/mean/0/c/")]
    assert level0 and len(level0) == len(set(level0)), level0  # no chunk of level 0 made twice
    assert steps["blend"]["skipped"] > 0
    _same_mosaic(s3, path, reference)
