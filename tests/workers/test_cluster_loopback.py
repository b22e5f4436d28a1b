"""Campaigns across processes that share no file system (issue 19), for real on loopback.

A ``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1 started here, each worker in a
mount namespace of its own with a private tmpfs over the tests' temporary root (so it cannot see
the service's data folder, the campaign's files or the other worker's scratch); the files in
moto's S3 server on loopback, reached through a TCP relay that can cut it off; the job state in
the project's PostgreSQL. Compared with the same campaign run locally (``run_campaign``):

* the service runs it on that cluster (``TESSERA_CLUSTER=tcp://...``), a worker killed (SIGKILL)
  mid-fit and the store cut off for 2 s on the way: the same mosaic;
* the scheduler killed and started again mid-campaign, while a tile has some of its blocks in the
  store: the job is re-run and finishes with the same mosaic; the tiles whose result and manifest
  were in the store are not fitted again, nor the blocks whose data and marker were (the
  versioned bucket keeps every write: each block's marker was written once);
* the store cut off for longer than the retries last: one clear error, nothing in the store that
  does not match its manifest, no mosaic; once the store is back, a re-run resumes.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import httpx
import pytest

from tests.api.conftest import pg_database  # noqa: F401  (a fixture)
from tests.api.helpers import ADMIN, PREFIX, upload_campaign

try:
    from tests.workers import cluster_sim as sim
except ImportError:  # tests/workers is not a package: pytest put its folder on sys.path
    import cluster_sim as sim

pytestmark = pytest.mark.slow

SCENE = json.loads(json.dumps(sim.SCENE))
SCENE["campaign"]["tiles"] = [1, 3]
OPTIONS = {**sim.OPTIONS, "fit_chunk": 16}  # 16 blocks a tile: a tile is caught with some blocks in the store


@pytest.fixture(scope="module")
def campaign(tmp_path_factory) -> Path:
    return sim.write_campaign(tmp_path_factory.mktemp("campaign") / "campaign", SCENE)


@pytest.fixture(scope="module")
def reference(campaign, tmp_path_factory) -> Path:
    """The campaign run locally: what every distributed run must give."""
    from workers.campaign.run import run_campaign

    from pipeline.options import CampaignOptions

    return run_campaign(campaign, tmp_path_factory.mktemp("local") / "mosaic.zarr",
                        options=CampaignOptions.model_validate(OPTIONS))


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """(bucket, proxy, store options through the proxy, fsspec file system through moto directly,
    the bucket as cluster_sim.Versioned: every write kept)."""
    import s3fs

    with sim.s3_server() as (endpoint, bucket):
        versioned = sim.Versioned(endpoint, bucket)
        proxy = sim.TcpProxy(int(endpoint.rsplit(":", 1)[1]))
        try:
            direct = s3fs.S3FileSystem(**sim.store_options(endpoint))
            yield bucket, proxy, sim.store_options(f"http://127.0.0.1:{proxy.port}"), direct, versioned
        finally:
            proxy.down()


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    if not sim.private_tmp_possible():
        pytest.skip("the workers' private file systems need root and unshare (make test runs as root)")
    logs = Path(os.environ.get("TESSERA_TEST_ARTIFACTS") or "/var/tmp") / f"loopback-{os.getpid()}"
    logs.mkdir(parents=True, exist_ok=True)
    c = sim.LoopbackCluster(logs, tmp_path_factory.getbasetemp(), n_workers=2)
    try:
        c.wait_for_workers(2)
        yield c
    finally:
        c.close()


def _fetch_result(fs, url: str, local: Path) -> Path:
    from storage.store import fetch_tree, store_path

    fs.invalidate_cache()
    assert fetch_tree(fs, store_path(url), local)
    return local


def _processing(cluster) -> dict[str, list[str]]:
    client = cluster.client()
    try:
        return {w: [str(k) for k in keys] for w, keys in client.processing().items()}
    finally:
        client.close()


def _worker_pid(cluster, address: str) -> int:
    client = cluster.client()
    try:
        return client.run(os.getpid, workers=[address])[address]
    finally:
        client.close()


class Service:
    """The service on loopback, its files in the bucket, its jobs on the loopback cluster."""

    def __init__(self, tmp: Path, db: str, bucket: str, options: dict, cluster):
        from api.settings import Settings
        from tests.api.test_e2e import LiveServer

        endpoint = options["client_kwargs"]["endpoint_url"]
        self.settings = Settings(
            data_dir=tmp / "data", storage_url=f"s3://{bucket}/tessera", s3_endpoint_url=endpoint,
            storage_options={"key": sim.KEY, "secret": sim.SECRET, "client_kwargs": {"region_name": sim.REGION}},
            database_url=db, admin_key=ADMIN, secret_key="s" * 32, cluster=cluster.address,
            job_poll_seconds=0.2, job_lease_seconds=8)
        self.server = LiveServer(self.settings)

    def __enter__(self):
        self.server.__enter__()
        self.http = httpx.Client(base_url=self.server.url + PREFIX, timeout=60)
        return self

    def __exit__(self, *exc):
        self.http.close()
        self.server.__exit__(*exc)

    def upload(self, campaign: Path) -> tuple[dict, str]:
        return upload_campaign(self.http, campaign)

    def start_job(self, h: dict, cid: str) -> str:
        r = self.http.post(f"/campaigns/{cid}/jobs", json={"params": OPTIONS, "export": False}, headers=h)
        assert r.status_code == 202, r.text
        return r.json()["id"]

    def check_running(self, h: dict, job_id: str) -> None:
        """Fail at once (with the job's log) if the job ended while the test waits for a moment in it."""
        j = self.http.get(f"/jobs/{job_id}", headers=h).json()
        if j["status"] in ("succeeded", "failed", "cancelled"):
            logs = [e["message"] for e in self.http.get(f"/jobs/{job_id}/logs", headers=h).json()["data"]]
            raise AssertionError(f"the job ended early: {j['status']} {j.get('error')} {logs[-4:]}")

    def wait(self, h: dict, job_id: str, timeout: float = 300) -> tuple[dict, list[str]]:
        def done():
            j = self.http.get(f"/jobs/{job_id}", headers=h).json()
            return j["status"] in ("succeeded", "failed", "cancelled") and j

        job = sim.wait_until(done, timeout, "the job to finish", 0.3)
        logs = [e["message"] for e in self.http.get(f"/jobs/{job_id}/logs", headers=h).json()["data"]]
        return job, logs


def _tiles_prefix(fs, bucket: str, job_id: str) -> str:
    fs.invalidate_cache()
    found = [p for p in fs.find(f"{bucket}/tessera") if f"/jobs/{job_id}/result.tiles/" in p]
    return found[0].split("/result.tiles/")[0] + "/result.tiles" if found else ""


def _manifests(fs, bucket: str, job_id: str) -> dict[str, bytes]:
    prefix = _tiles_prefix(fs, bucket, job_id)
    if not prefix:
        return {}
    fs.invalidate_cache()
    return {p.rsplit("/", 1)[1]: fs.cat_file(p) for p in fs.ls(prefix) if p.endswith(".zarr.json")}


def _failure(job: dict, logs: list[str], cluster) -> str:
    """What a failed job says (its error and every line of its log), then the cluster's logs."""
    lines = "\n".join(logs)
    return f"job {job['status']} after {job['attempts']} attempts: {job.get('error')}\n{lines}\n{cluster.logs()[-3000:]}"


def test_service_job_on_two_workers_survives_a_killed_worker_and_a_store_cut(
        tmp_path, campaign, reference, s3, cluster, pg_database):  # noqa: F811
    bucket, proxy, options, fs, versioned = s3
    with Service(tmp_path, pg_database, bucket, options, cluster) as service:
        h, cid = service.upload(campaign)
        job_id = service.start_job(h, cid)
        # a worker fitting a tile (not the one holding the job's own task) is killed mid-fit
        seen = set()  # the workers seen fitting tiles

        def fitting():
            service.check_running(h, job_id)
            now = _processing(cluster)
            seen.update(w for w, keys in now.items() if any(k.startswith("tessera-tile-") for k in keys))
            return [w for w, keys in now.items() if any(k.startswith("tessera-tile-") for k in keys)
                    and not any(k.startswith("tessera-job-") for k in keys)]

        busy = sim.wait_until(fitting, 180, "a worker fitting a tile")
        victim = _worker_pid(cluster, busy[0])
        os.kill(victim, signal.SIGKILL)
        time.sleep(1.0)
        proxy.down()  # and the store is unreachable for 2 s: retried
        time.sleep(2.0)
        proxy.up()
        job, logs = service.wait(h, job_id)
        assert job["status"] == "succeeded", _failure(job, logs, cluster)
        manifests = {k: json.loads(v) for k, v in _manifests(fs, bucket, job_id).items()}
        assert sorted(manifests) == ["t00.zarr.json", "t01.zarr.json", "t02.zarr.json"]
        workers = {m["worker"] for m in manifests.values()} | seen
        assert len(workers) >= 2  # the tiles were spread over the workers
        for m in manifests.values():  # each fitted in its own worker's private scratch, now gone
            assert "/worker-" in m["scratch"] and not Path(m["scratch"]).exists()
        assert not any((cluster.hidden / f"worker-{i}").exists() for i in range(2))  # private to the workers
        result = _fetch_result(fs, _tiles_prefix(fs, bucket, job_id).removesuffix(".tiles"), tmp_path / "fetched.zarr")
    sim.assert_same_mosaic(result, reference)
    assert victim not in {_worker_pid(cluster, w) for w in _processing(cluster)}  # it was restarted


def _block_markers(fs, bucket: str, job_id: str) -> tuple[dict[str, set[str]], set[str]]:
    """The job's tiles' block markers in the store (tile -> marker names) and the tiles with a manifest."""
    fs.invalidate_cache()
    found = [p for p in fs.find(f"{bucket}/tessera") if f"/jobs/{job_id}/result.tiles/" in p]
    markers: dict[str, set[str]] = {}
    for p in found:
        if ".zarr.partial/_tessera_blocks/" in p:
            tile = p.split("/result.tiles/")[1].split(".zarr.partial/")[0]
            markers.setdefault(tile, set()).add(p.rsplit("/", 1)[1])
    done = {p.rsplit("/", 1)[1].removesuffix(".zarr.json") for p in found if p.endswith(".zarr.json")}
    return markers, done


def _block_writes(versioned, fs, job_id: str) -> list[str]:
    """Every write of a block marker of the job's tiles the S3 server kept (the bucket is versioned)."""
    prefix = _tiles_prefix(fs, versioned.bucket, job_id).split("/", 1)[1]
    return [k for k in versioned.writes(prefix + "/") if ".zarr.partial/_tessera_blocks/" in k]


def test_scheduler_restart_mid_campaign_resumes_without_refitting_finished_tiles_or_blocks(
        tmp_path, campaign, reference, s3, cluster, pg_database):  # noqa: F811
    bucket, proxy, options, fs, versioned = s3
    with Service(tmp_path, pg_database, bucket, options, cluster) as service:
        h, cid = service.upload(campaign)
        job_id = service.start_job(h, cid)

        def a_tile_half_written():
            service.check_running(h, job_id)
            markers, done = _block_markers(fs, bucket, job_id)
            return {t: m for t, m in markers.items() if t not in done} or None

        sim.wait_until(a_tile_half_written, 240, "a tile with some of its blocks in the store", 0.05)
        cluster.kill_scheduler()
        time.sleep(1.0)  # the workers close at once, and their tasks write nothing more after that
        before = _manifests(fs, bucket, job_id)  # the tiles finished, and the blocks written
        at_kill, _ = _block_markers(fs, bucket, job_id)
        half = {t: m for t, m in at_kill.items() if f"{t}.zarr.json" not in before}
        assert half, (at_kill, sorted(before))
        cluster.start_scheduler()
        job, logs = service.wait(h, job_id)
        assert job["status"] == "succeeded", _failure(job, logs, cluster)
        assert job["attempts"] >= 2 or any("submitting them again" in m for m in logs), logs  # it was interrupted
        after = {k: json.loads(v) for k, v in _manifests(fs, bucket, job_id).items()}
        assert sorted(after) == ["t00.zarr.json", "t01.zarr.json", "t02.zarr.json"]
        for name, manifest in before.items():  # the same bytes: the same fit (its worker, its timings)
            assert after[name] == json.loads(manifest), f"{name} was fitted again"
        for tile, markers in half.items():  # its blocks in the store were taken up, checked, not fitted again
            blocks = after[f"{tile}.zarr.json"]["blocks"]
            assert blocks["restored"] >= len(markers) and blocks["resumed"] == blocks["restored"], (tile, blocks)
            assert blocks["fitted"] == 16 - blocks["resumed"], (tile, blocks)
        puts = _block_writes(versioned, fs, job_id)
        assert puts and len(puts) == len(set(puts)), puts  # no block written to the store twice
        result = _fetch_result(fs, _tiles_prefix(fs, bucket, job_id).removesuffix(".tiles"), tmp_path / "fetched.zarr")
    sim.assert_same_mosaic(result, reference)
    cluster.wait_for_workers(2)


def test_a_store_gone_for_good_fails_clearly_leaves_nothing_corrupt_and_a_rerun_resumes(
        tmp_path, campaign, reference, s3, cluster):
    from storage.store import push_tree
    from workers.store.campaign import StoreUnavailable, run_campaign_in_store, tile_manifest_ok

    bucket, proxy, options, fs, versioned = s3
    root = f"{bucket}/direct/{tmp_path.name}"
    for p in campaign.iterdir():
        if p.is_dir() and p.name != "truth":
            push_tree(fs, p, f"{root}/capture/{p.name}")
    fs.pipe_file(f"{root}/capture/campaign.json", (campaign / "campaign.json").read_bytes())
    store = {"url": f"s3://{root}", "options": options, "retry_seconds": 3}
    out_url = f"s3://{root}/result"

    def cut_when_fitting():
        sim.wait_until(lambda: any(k.startswith("tessera-tile-") for keys in _processing(cluster).values()
                                   for k in keys), 120, "the tiles' tasks")
        time.sleep(0.5)
        proxy.down()

    import threading

    cutter = threading.Thread(target=cut_when_fitting, daemon=True)
    cutter.start()
    t0 = time.monotonic()
    try:
        with pytest.raises(StoreUnavailable, match=r"the object store did not answer .* for \d+ s over \d+ "
                                                   r"attempts; check the store, then re-run the job"):
            run_campaign_in_store(f"s3://{root}/capture", tmp_path / "a" / "result", store=store,
                                  options=OPTIONS, scheduler=cluster.address, result_url=out_url)
    finally:
        cutter.join(10)
        proxy.up()
    assert time.monotonic() - t0 < 120
    fs.invalidate_cache()
    assert not fs.exists(f"{root}/result/zarr.json")  # no mosaic
    written = [p for p in fs.find(f"{root}/result.tiles") if p.endswith(".zarr.json")]
    for path in written:  # whatever is marked done is whole
        manifest = json.loads(fs.cat_file(path))
        local = tmp_path / "check" / manifest["data"]
        _fetch_result(fs, f"{path.rsplit('/', 1)[0]}/{manifest['data']}", local)
        assert tile_manifest_ok(local, manifest)
    before = {p: fs.cat_file(p) for p in written}
    result = run_campaign_in_store(f"s3://{root}/capture", tmp_path / "b" / "result", store=store,
                                   options=OPTIONS, scheduler=cluster.address, result_url=out_url)
    sim.assert_same_mosaic(result, reference)
    for path, manifest in before.items():
        assert fs.cat_file(path) == manifest  # kept, not fitted again
