"""Data files in an S3-compatible object store (``TESSERA_STORAGE_URL=s3://...``).

A REAL S3 server on loopback (moto's ThreadedMotoServer on a free 127.0.0.1 port, the bucket made
by the fixture), the service started with ``storage_url=s3://bucket/prefix``: a simulated two-tile
campaign (64 x 64 tiles, 12 lights) uploaded through HTTP (t00 as files, t01 as a zip through tus),
the job run by ``workers.campaign.run.run_campaign`` on staged scratch copies, then IIIF tile, manifest,
viewer and export served from the bucket. Asserted: the files are objects in the bucket, nothing is
left in the local data dir (the scratch copies are removed), another institution's key gets 404.
A fast part checks the :class:`api.storage.Storage` operations on ``memory://`` and ``file://``,
reading a result through zarr's FsspecStore, and the settings.
"""

from __future__ import annotations

import base64
import io
import json
import uuid
import zipfile
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from api.settings import Settings
from api.storage import Storage, StoredFile
from storage.store import fetch_tree, push_tree
from tests.api.helpers import ADMIN, PREFIX, create_campaign, free_port, sha256, upload_campaign, wait_for, zip_bytes
from tests.api.jobfuncs import KNOBS

KEY, SECRET, REGION = "testing-key", "testing-secret", "us-east-1"


# ------------------------------------------------------------------------------- fast: memory://


@pytest.mark.parametrize("scheme", ["memory", "file"])
def test_storage_operations_in_an_fsspec_store(tmp_path, scheme):
    root = (f"memory://tessera-{uuid.uuid4().hex[:8]}/prefix" if scheme == "memory"
            else f"file://{tmp_path / 'shared'}")
    storage = Storage(tmp_path / "data", root)
    assert storage.remote
    tile = storage.tile_dir("i1", "c1", "t00")
    temp = storage.temp_path(".upload")
    temp.write_bytes(b"abc")
    storage.place(StoredFile("a.png", temp, 3, sha256(b"abc")), tile)
    assert not temp.exists()  # moved into the store, not copied
    assert storage.url_of(tile / "a.png").startswith(f"{scheme}://")
    assert storage.fs.cat_file(storage.store_path(tile / "a.png")) == b"abc"
    storage.write_text(storage.capture_dir("i1", "c1") / "campaign.json", '{"name": "x"}')
    with storage.local_copy(storage.capture_dir("i1", "c1")) as local:
        assert (local / "t00" / "a.png").read_bytes() == b"abc"
        assert json.loads((local / "campaign.json").read_text()) == {"name": "x"}
        scratch = local
    assert not scratch.exists()  # the scratch copy is removed after the check
    storage.unlink(tile / "a.png")
    storage.unlink(tile / "a.png")  # twice: no error, like unlink(missing_ok=True)
    assert not storage.fs.exists(storage.store_path(tile / "a.png"))
    storage.remove_tree(storage.campaign_dir("i1", "c1"))
    assert not storage.fs.exists(storage.store_path(storage.campaign_dir("i1", "c1")))
    # nothing but the empty staging folders was made on local disk
    assert [p for p in (tmp_path / "data").rglob("*") if p.is_file()] == []


def test_push_tree_puts_the_named_file_last(tmp_path):
    """The root zarr.json of a result goes last, so a half-uploaded result is never readable."""
    import fsspec

    fs = fsspec.filesystem("memory")
    local = tmp_path / "r"
    (local / "a" / "0").mkdir(parents=True)
    for rel in ("zarr.json", "a/zarr.json", "a/0/c"):
        (local / rel).write_text(rel)
    order = []
    put = fs.put_file
    fs.put_file = lambda src, dst, **kw: (order.append(dst), put(src, dst, **kw))
    try:
        target = f"/push-{uuid.uuid4().hex[:8]}"
        assert push_tree(fs, local, target, last=("zarr.json",)) == 3
    finally:
        del fs.put_file
    assert order[-1] == f"{target}/zarr.json" and len(order) == 3
    back = tmp_path / "back"
    assert len(fetch_tree(fs, target, back)) == 3
    assert (back / "a" / "0" / "c").read_text() == "a/0/c"


def test_a_result_is_read_straight_from_the_store(tmp_path):
    """open_store_result goes through zarr's FsspecStore: same attributes and pixels as on disk."""
    import fsspec

    from pipeline.io.result import open_store_result
    from pipeline.errors import FormatError
    from pipeline.io.result import create_result, open_result

    local = tmp_path / "r.zarr"
    group = create_result(local, height=16, width=24, n_coefficients=6, attrs={"basis": "ptm"}, chunk=8,
                          layers=("mean",))
    values = np.random.default_rng(1).random(group["mean"].shape).astype(group["mean"].dtype)
    group["mean"][...] = values
    target = f"/res-{uuid.uuid4().hex[:8]}"
    push_tree(fsspec.filesystem("memory"), local, target, last=("zarr.json",))
    res = open_store_result(f"memory://{target}")
    disk = open_result(local)
    assert (res.width, res.height, res.layers) == (disk.width, disk.height, disk.layers) == (24, 16, ["mean"])
    assert res.attrs["basis"] == "ptm"
    np.testing.assert_array_equal(res.read("mean"), values)  # exact: the same bytes, no conversion
    with pytest.raises(FormatError, match="not a zarr group in the store"):
        open_store_result(f"memory:///nosuch-{uuid.uuid4().hex[:8]}")


def test_a_job_stages_its_files_in_and_its_result_out(tmp_path):
    """The worker side of a store job: capture in from the store, result + export out, scratch removed."""
    import fsspec

    from workers.job import JobStore, StagedJob, finished_result
    from pipeline.io.result import create_result

    fs = fsspec.filesystem("memory")
    root = f"/job-{uuid.uuid4().hex[:8]}"
    fs.pipe_file(f"{root}/capture/campaign.json", b'{"name": "c"}')
    fs.pipe_file(f"{root}/capture/t00/a.lp", b"1\na.png 0 0 1\n")
    store = JobStore(url=f"memory://{root}", scratch=str(tmp_path / "scratch"))
    staged = StagedJob(store, f"memory://{root}/capture", f"memory://{root}/jobs/j1/result", "j1")
    campaign, out = staged.fetch()
    assert Path(campaign, "t00", "a.lp").read_bytes() == b"1\na.png 0 0 1\n"
    assert Path(campaign, "campaign.json").is_file() and not Path(out).exists()
    assert not finished_result(Path(out))  # nothing finished yet: the job runs
    create_result(out, height=8, width=8, n_coefficients=6, attrs={}, chunk=8, layers=("mean",))
    (Path(out).parent / "export").mkdir()
    (Path(out).parent / "export" / "index.html").write_text("<html>")
    (Path(out).parent / "export.zip").write_bytes(b"PK")
    url = staged.push(Path(out))
    assert url == f"memory://{root}/jobs/j1/result"
    assert fs.exists(f"{root}/jobs/j1/result/zarr.json") and fs.exists(f"{root}/jobs/j1/result/mean/zarr.json")
    assert fs.cat_file(f"{root}/jobs/j1/export/index.html") == b"<html>"
    assert fs.cat_file(f"{root}/jobs/j1/export.zip") == b"PK"
    staged.cleanup()
    assert list((tmp_path / "scratch").iterdir()) == []  # the scratch folder is gone
    again = StagedJob(store, f"memory://{root}/capture", f"memory://{root}/jobs/j1/result", "j1")
    _, out2 = again.fetch()  # a re-run finds the finished result in the store and reuses it
    assert finished_result(Path(out2))
    again.cleanup()
    empty = StagedJob(store, f"memory://{root}/nothing", f"memory://{root}/jobs/j2/result", "j2")
    with pytest.raises(FileNotFoundError, match="no capture files at memory://"):
        empty.fetch()
    empty.cleanup()


def test_storage_settings_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("TESSERA_STORAGE_URL", "s3://bucket/prefix")
    monkeypatch.setenv("TESSERA_S3_ENDPOINT_URL", "http://127.0.0.1:9000")
    monkeypatch.setenv("TESSERA_STORAGE_OPTIONS", '{"key": "k", "client_kwargs": {"region_name": "eu-west-1"}}')
    s = Settings(data_dir=tmp_path)
    assert s.storage_url == "s3://bucket/prefix"
    # the endpoint joins the given client_kwargs instead of replacing them
    assert s.fsspec_options == {"key": "k", "client_kwargs": {"region_name": "eu-west-1",
                                                              "endpoint_url": "http://127.0.0.1:9000"}}
    monkeypatch.delenv("TESSERA_STORAGE_URL")
    local = Settings(data_dir=tmp_path)
    assert local.storage_url is None and not Storage(tmp_path / "d").remote  # default: local disk


def test_a_bad_storage_url_is_one_clear_error(tmp_path):
    from pipeline.errors import TesseraError

    with pytest.raises(TesseraError, match="TESSERA_STORAGE_URL 'nosuch://x'"):
        Storage(tmp_path / "data", "nosuch://x")


# ------------------------------------------------------------------------------- slow: real S3


@pytest.fixture(scope="module")
def s3_server():
    """moto's S3 server on a free loopback port, with one bucket: (endpoint, bucket, s3fs filesystem)."""
    pytest.importorskip("moto.server")
    s3fs = pytest.importorskip("s3fs")
    from moto.server import ThreadedMotoServer

    port = free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    endpoint = f"http://127.0.0.1:{port}"
    try:
        fs = s3fs.S3FileSystem(key=KEY, secret=SECRET, client_kwargs={"endpoint_url": endpoint,
                                                                      "region_name": REGION},
                               skip_instance_cache=True)
        bucket = f"tessera-{uuid.uuid4().hex[:8]}"
        boto3 = pytest.importorskip("boto3")  # s3fs.mkdir sends us-east-1 as a LocationConstraint, which S3 refuses
        boto3.client("s3", endpoint_url=endpoint, aws_access_key_id=KEY, aws_secret_access_key=SECRET,
                     region_name=REGION).create_bucket(Bucket=bucket)
        yield endpoint, bucket, fs
    finally:
        server.stop()


def _simulated_campaign(folder: Path, tiles: list[int]) -> Path:
    """SIM's ceiling preset shrunk to a campaign of ``tiles`` (rows, columns) of 64 x 64 tiles, 12 lights."""
    pytest.importorskip("workers.campaign.run")
    from pipeline.simulate import render
    from pipeline.simulate.scene import load_scene
    from pipeline.simulate.writer import write_simulation

    scene = load_scene("ceiling", {"campaign": {"tiles": tiles, "tile_size": [64, 64], "overlap": 0.3,
                                                "sphere_radius": 8.0}, "lights": {"count": 12}})
    return write_simulation(render(scene), folder / "campaign")


@pytest.fixture(scope="module")
def campaign_dir(tmp_path_factory) -> Path:
    """A 1 x 2 campaign of 64 x 64 tiles, 12 lights."""
    return _simulated_campaign(tmp_path_factory.mktemp("sim"), [1, 2])


@pytest.fixture(scope="module")
def campaign_2x2(tmp_path_factory) -> Path:
    """A 2 x 2 campaign of 64 x 64 tiles, 12 lights."""
    return _simulated_campaign(tmp_path_factory.mktemp("sim2x2"), [2, 2])


def _s3_settings(tmp_path: Path, s3_server, prefix: str, *, processes: bool) -> Settings:
    """The service on the S3 server's bucket under ``prefix``, two dask workers (processes or threads)."""
    endpoint, bucket, _ = s3_server
    return Settings(
        data_dir=tmp_path / "data", storage_url=f"s3://{bucket}/{prefix}", s3_endpoint_url=endpoint,
        storage_options={"key": KEY, "secret": SECRET, "client_kwargs": {"region_name": REGION}},
        database_url=f"sqlite:///{tmp_path / 'db.sqlite'}", admin_key=ADMIN, secret_key="s" * 32,
        cluster_workers=2, cluster_processes=processes, job_poll_seconds=0.2)


def _meta(**kv: str) -> str:
    return ",".join(f"{k} {base64.b64encode(v.encode()).decode()}" for k, v in kv.items())


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


@pytest.mark.slow
def test_campaign_through_the_api_with_an_s3_store(tmp_path, s3_server, campaign_dir):
    from tests.api.test_e2e import LiveServer

    _, bucket, fs = s3_server
    data = tmp_path / "data"
    # worker processes: the job runs in another process that can reach the files only through S3
    # (nothing is under data_dir, asserted below); ~30 s on 2 cores, threads would take ~10 s
    settings = _s3_settings(tmp_path, s3_server, "tessera", processes=True)
    doc = json.loads((campaign_dir / "campaign.json").read_text())
    with LiveServer(settings) as server, httpx.Client(base_url=server.url + PREFIX, timeout=60) as http:
        admin = {"X-Admin-Key": ADMIN}
        h = {"X-API-Key": http.post("/institutions", json={"name": "A"}, headers=admin).json()["api_key"]["key"]}
        other = {"X-API-Key": http.post("/institutions", json={"name": "B"}, headers=admin).json()["api_key"]["key"]}
        cid = create_campaign(http, h, doc)
        t00, t01 = _files(campaign_dir / "t00"), _files(campaign_dir / "t01")
        r = http.post(f"/campaigns/{cid}/tiles/t00/files", headers=h, files=[("files", (n, d)) for n, d in t00.items()])
        assert r.status_code == 201, r.text
        archive = zip_bytes(t01)  # t01: a zip through tus (the .part is staged locally, then unpacked to S3)
        r = http.post("/uploads", headers={**h, "Tus-Resumable": "1.0.0", "Upload-Length": str(len(archive)),
                                           "Upload-Metadata": _meta(campaign=cid, tile="t01", filename="t01.zip",
                                                                    archive="1", sha256=sha256(archive))})
        assert r.status_code == 201, r.text
        loc = r.headers["Location"]
        half = len(archive) // 2
        for start, end in ((0, half), (half, len(archive))):
            r = http.patch(loc, content=archive[start:end], headers={
                **h, "Tus-Resumable": "1.0.0", "Upload-Offset": str(start),
                "Content-Type": "application/offset+octet-stream"})
            assert r.status_code == 204, r.text

        # the capture files are objects in the bucket, byte for byte
        fs.invalidate_cache()
        inst = fs.ls(f"{bucket}/tessera/institutions")
        assert len(inst) == 1
        capture = f"{inst[0]}/campaigns/{cid}/capture"
        for tile, files in (("t00", t00), ("t01", t01)):
            assert sorted(p.rsplit("/", 1)[1] for p in fs.ls(f"{capture}/{tile}")) == sorted(files)
        name = sorted(t00)[0]
        assert fs.cat_file(f"{capture}/t00/{name}") == t00[name]
        got = http.get(f"/campaigns/{cid}/tiles/t00/files/{name}", headers=h)
        assert got.status_code == 200 and got.content == t00[name]
        assert got.headers["X-Checksum-SHA256"] == sha256(t00[name])

        r = http.post(f"/campaigns/{cid}/jobs", json={"params": {"calibrate_lights": False}}, headers=h)
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        assert fs.exists(f"{capture}/campaign.json")

        def done():
            j = http.get(f"/jobs/{job_id}", headers=h).json()
            return j["status"] in ("succeeded", "failed", "cancelled") and j

        job = wait_for(done, 300, 0.3, "the job to finish")  # generous: a shared, loaded machine
        logs = [e["message"] for e in http.get(f"/jobs/{job_id}/logs", headers=h).json()["data"]]
        assert job["status"] == "succeeded", (job, logs[-5:])
        assert any("staging the capture files from the store" in m for m in logs)
        assert not any("s3://" in m for m in logs)  # the store's address stays with the operator

        # result, IIIF and manifest read from the bucket
        fs.invalidate_cache()
        job_prefix = f"{inst[0]}/campaigns/{cid}/jobs/{job_id}"
        assert fs.exists(f"{job_prefix}/result/zarr.json") and fs.exists(f"{job_prefix}/export.zip")
        assert fs.exists(f"{job_prefix}/export/index.html")
        res = http.get(f"/results/{job_id}", headers=h).json()
        assert res["width"] > 64  # two tiles side by side, stitched
        tile = http.get(f"/results/{job_id}/iiif/colour/0,0,64,64/64,/0/default.jpg", headers=h)
        assert tile.status_code == 200 and tile.headers["content-type"] == "image/jpeg"
        img = cv2.imdecode(np.frombuffer(tile.content, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (64, 64, 3) and img.std() > 1.0  # a picture, not a blank
        m = http.get(f"/results/{job_id}/manifest.json", headers=h)
        assert m.status_code == 200 and m.json()["items"][0]["width"] == res["width"]
        page = http.get(f"/results/{job_id}/viewer/", headers=h)
        assert page.status_code == 200 and "viewer.js" in page.text
        erti = http.get(f"/results/{job_id}/viewer/erti.json", headers=h)
        assert erti.status_code == 200 and erti.json()["format"] == "tessera-erti/1"
        assert http.get(f"/results/{job_id}/viewer/..%2F..%2Fcapture%2Fcampaign.json", headers=h).status_code == 404
        z = http.get(f"/results/{job_id}/export", headers=h)
        assert z.status_code == 200 and "export/index.html" in zipfile.ZipFile(io.BytesIO(z.content)).namelist()

        # another institution's key: 404 on the result, its tiles, manifest, viewer, files, job
        for path in (f"/results/{job_id}", f"/results/{job_id}/iiif/colour/info.json",
                     f"/results/{job_id}/iiif/colour/0,0,64,64/64,/0/default.jpg", f"/results/{job_id}/manifest.json",
                     f"/results/{job_id}/viewer/", f"/results/{job_id}/export", f"/jobs/{job_id}",
                     f"/campaigns/{cid}/tiles/t00/files/{name}"):
            r = http.get(path, headers=other)
            assert r.status_code == 404, (path, r.status_code)

        # nothing on local disk but the (empty) staging folders: no capture, result nor scratch files
        left = [str(p.relative_to(data)) for p in data.rglob("*") if p.is_file()]
        assert left == []
        assert not (data / "institutions").exists()

        # deleting the campaign deletes its objects
        assert http.delete(f"/campaigns/{cid}", headers=h).status_code == 204
        fs.invalidate_cache()
        assert not fs.exists(f"{inst[0]}/campaigns/{cid}")


# ------------------------------------------------------------------- job machinery on memory:// (fast)


@pytest.fixture
def memory_jobs(settings):
    """The service with its files in a memory:// store (one process: dask threads) and the quick job."""
    from fastapi.testclient import TestClient

    from api.main import create_app

    url = f"memory://svc-{uuid.uuid4().hex[:8]}/data"
    s = settings.model_copy(update={"storage_url": url, "run_jobs": True, "cluster_processes": False,
                                    "cluster_workers": 1, "job_function": "tests.api.jobfuncs:quick",
                                    "job_poll_seconds": 0.05})
    with TestClient(create_app(s)) as c:
        wait_for(lambda: c.get(f"{PREFIX}/health").json()["jobs"] == "running", 60, what="dask to start")
        yield c, s


def test_jobs_validation_and_failure_with_a_memory_store(memory_jobs, tmp_path, monkeypatch):
    import fsspec

    from tests.api.helpers import capture_files, files_payload, lambert_capture, new_institution

    client, settings = memory_jobs
    fs = fsspec.filesystem("memory")
    base = settings.storage_url.removeprefix("memory://")
    h = new_institution(client, "M")
    c = client.post(f"{PREFIX}/campaigns", json={"name": "c", "tiles": [{"name": "t00"}]}, headers=h).json()
    files = f"{PREFIX}/campaigns/{c['id']}/tiles/t00/files"
    # a broken capture set: the 422 lists the problem with a path relative to the campaign
    r = client.post(files, files=files_payload({"broken.lp": b"3\nnot a line\n"}), headers=h)
    assert r.status_code == 201, r.text
    r = client.post(f"{PREFIX}/campaigns/{c['id']}/jobs", json={"params": {}}, headers=h)
    assert r.status_code == 422, r.text
    assert r.json()["problems"] and all(p["tile"] == "t00" and p["path"].startswith("t00")
                                        for p in r.json()["problems"])
    assert client.delete(f"{files}/broken.lp", headers=h).status_code == 204
    cap = capture_files(lambert_capture(tmp_path / "cap"))
    assert client.post(files, files=files_payload(cap), headers=h).status_code == 201

    def run(knobs):  # the stand-in job's own knobs (tests.api.jobfuncs.KNOBS)
        monkeypatch.setenv(KNOBS, json.dumps(knobs))
        r = client.post(f"{PREFIX}/campaigns/{c['id']}/jobs", json={}, headers=h)
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        return wait_for(lambda: (j := client.get(f"{PREFIX}/jobs/{job_id}", headers=h).json())["status"]
                        in ("succeeded", "failed", "cancelled") and j, 60, what="the job to end")

    ok = run({"steps": 2})
    assert ok["status"] == "succeeded" and "upload" in ok["steps_done"], ok
    done = [p for p in fs.find(base) if p.endswith(f"/jobs/{ok['id']}/result/done.json")]
    assert len(done) == 1 and json.loads(fs.cat_file(done[0]))["tiles"] == ["t00"]
    bad = run({"fail": True})
    assert bad["status"] == "failed" and "a PTM needs at least 6" in bad["error"]
    # locally: the database and the signing key only (no capture copies, no job scratch)
    left = sorted(p.name for p in settings.data_dir.rglob("*") if p.is_file())
    assert all(n.startswith("tessera.db") or n == "secret-key" for n in left), left


def _guard_fetches(monkeypatch) -> list[str]:
    """Every tree copied out of the store by this process (the service and its dask threads), recorded;
    a copy of anything under a job's folder (tile results, the mosaic, the export) fails, but for a
    tile's fitted blocks (``<tile>.zarr.partial``), which the tile's own fit task restores."""
    import api.storage
    import storage.store
    import workers.job.staging

    real = storage.store.fetch_tree
    sources: list[str] = []

    def guarded(fs, source, local):
        sources.append(source)
        if "/jobs/" in source and not source.rstrip("/").endswith(".partial"):
            raise AssertionError(f"{source}: a job's file copied out of the store")
        return real(fs, source, local)

    for module in (storage.store, workers.job.staging, api.storage):
        monkeypatch.setattr(module, "fetch_tree", guarded)
    return sources


@pytest.fixture
def dask_config_restored():
    """dask's configuration as it was before the test. The job's tasks run in threads of this process,
    and the clients they make (each fit's own, made the default) share its one configuration: when two
    of them close out of order, the last restores the other's ``scheduler`` and leaves it behind."""
    import copy

    import dask

    saved = copy.deepcopy(dask.config.config)
    yield
    dask.config.config.clear()
    dask.config.config.update(saved)


@pytest.mark.slow
def test_a_2x2_campaign_is_stitched_and_exported_in_the_store(tmp_path, s3_server, campaign_2x2, monkeypatch,
                                                               dask_config_restored):
    """The job's machine copies no tile result nor the mosaic out of the store (every copy out of the
    store is guarded: dask runs in threads of this process); the export in the store is the local
    export of the same mosaic, byte for byte, and the service serves it."""
    from workers.job import public_erti
    from pipeline.io.export_iiif import export_iiif
    from pipeline.io.result import open_result
    from tests.api.test_e2e import LiveServer

    _, bucket, fs = s3_server
    settings = _s3_settings(tmp_path, s3_server, "t2x2", processes=False)
    doc = json.loads((campaign_2x2 / "campaign.json").read_text())
    sources = _guard_fetches(monkeypatch)
    with LiveServer(settings) as server, httpx.Client(base_url=server.url + PREFIX, timeout=60) as http:
        h, cid = upload_campaign(http, campaign_2x2)
        job_id = http.post(f"/campaigns/{cid}/jobs", json={"params": {"calibrate_lights": False}},
                           headers=h).json()["id"]

        def done():
            j = http.get(f"/jobs/{job_id}", headers=h).json()
            return j["status"] in ("succeeded", "failed", "cancelled") and j

        job = wait_for(done, 300, 0.3, "the job to finish")
        logs = [e["message"] for e in http.get(f"/jobs/{job_id}/logs", headers=h).json()["data"]]
        assert job["status"] == "succeeded", (job, logs[-5:])
        assert [m for m in logs if "no static export" in m] == []
        # copied out of the store: only each tile's capture files and fitted blocks, by its fit's task
        assert sources and all("/capture/" in s or s.endswith(".partial") for s in sources), sources

        fs.invalidate_cache()
        job_prefix = f"{fs.ls(f'{bucket}/t2x2/institutions')[0]}/campaigns/{cid}/jobs/{job_id}"
        assert fs.exists(f"{job_prefix}/result/zarr.json") and fs.exists(f"{job_prefix}/export.zip")
        assert len(fs.ls(f"{job_prefix}/result.tiles")) >= 8  # 4 tile results and their manifests, left in the store
        res = http.get(f"/results/{job_id}", headers=h).json()
        assert res["width"] > 64 and res["height"] > 64  # 2 x 2 tiles, stitched

        # the local export of the same mosaic (fetched here by the test, around the guard)
        monkeypatch.undo()
        mosaic = tmp_path / "mosaic.zarr"
        fetch_tree(fs, f"{job_prefix}/result", mosaic)
        local = export_iiif(open_result(mosaic), tmp_path / "local", title=doc["name"])
        stored = tmp_path / "stored"
        fetch_tree(fs, f"{job_prefix}/export", stored)
        images = sorted(p.relative_to(local).as_posix() for p in (local / "iiif").rglob("*") if p.is_file())
        assert images and images == sorted(p.relative_to(stored).as_posix() for p in (stored / "iiif").rglob("*")
                                           if p.is_file())
        assert [k for k in images if (local / k).read_bytes() != (stored / k).read_bytes()] == []
        assert (stored / "manifest.json").read_bytes() == (local / "manifest.json").read_bytes()
        assert json.loads((stored / "erti.json").read_text()) == public_erti(json.loads((local / "erti.json").read_text()))
        assert not any("s3://" in str(s) for s in json.loads((stored / "erti.json").read_text())["source"])

        # served: the static export's info.json (rebased), one of its tiles, the viewer, the zip
        info = http.get(f"/results/{job_id}/viewer/iiif/colour/info.json", headers=h)
        assert info.status_code == 200 and info.json()["id"].endswith(f"/results/{job_id}/viewer/iiif/colour")
        rel = next(k for k in images if k.startswith("iiif/colour/0,0,") and k.endswith(".jpg"))
        tile = http.get(f"/results/{job_id}/viewer/{rel}", headers=h)
        assert tile.status_code == 200 and tile.content == (local / rel).read_bytes()
        assert tile.headers["content-type"] == "image/jpeg"
        assert "viewer.js" in http.get(f"/results/{job_id}/viewer/", headers=h).text
        z = http.get(f"/results/{job_id}/export", headers=h)
        assert z.status_code == 200
        names = zipfile.ZipFile(io.BytesIO(z.content)).namelist()
        assert f"export/{rel}" in names and "export/manifest.json" in names
        live = http.get(f"/results/{job_id}/iiif/colour/0,0,64,64/64,/0/default.jpg", headers=h)
        assert live.status_code == 200
