"""The service under attack, second round (issue 32): one request's work bounded, jobs that stop.

Each case of the probe is a test here, on SQLite and on the project's test PostgreSQL. Where a case
is about memory or time the test measures it in this process (the TestClient serves in it): the
high cases must get their 4xx in under 2 s with under 100 MB of growth.
"""

from __future__ import annotations

import io
import tarfile
import threading
import time
from pathlib import Path

import pytest

from tests.api.helpers import (
    PREFIX,
    PeakRSS,
    campaign,
    capture_files,
    finished_job,
    lambert_capture,
    new_institution,
    ready,
    tar_header_bomb,
    upload_files,
    wait_for,
    within,
)

MiB = 1024**2



def _post_archive(client, h, cid, name: str, data: bytes):
    return client.post(f"{PREFIX}/campaigns/{cid}/tiles/t00/archive", headers=h,
                       files=[("archive", (name, data, "application/octet-stream"))])


# ---------------------------------------------------------------- 1: tar header bombs


@pytest.mark.parametrize("kind, codec", [(b"L", "bz2"), (b"x", "bz2"), (b"L", "gz")])
def test_a_tar_header_bomb_is_refused_before_tarfile_reads_it(make_client, kind, codec):
    """A 15 kB tar.bz2 (316 kB tar.gz) whose GNU long name (or PAX header) is 300 MB: 413 in under 2 s and under 100 MB
    (it cost +587 MB before its 400; the PAX one was stored, 201, at +897 MB)."""
    client = make_client(max_request_bytes=MiB)
    h = new_institution(client, "A")
    cid = campaign(client, h)
    bomb = tar_header_bomb(kind, 300 * MiB, codec=codec)
    assert len(bomb) < 400_000  # bz2: 15 kB, gzip: 316 kB
    with PeakRSS() as rss:
        r, seconds = within(60, lambda: _post_archive(client, h, cid, f"bomb.tar.{codec}", bomb))
    assert r.status_code == 413, r.text
    assert ("PAX header" if kind == b"x" else "GNU long name") in r.json()["detail"]
    assert seconds < 2.0, f"took {seconds:.2f} s"
    assert rss.grown < 100 * MiB, f"grew {rss.grown / MiB:.0f} MB"
    assert client.get(f"{PREFIX}/campaigns/{cid}/tiles/t00/files", headers=h).json()["count"] == 0


def test_folders_in_an_archive_count_as_members(make_client, capture):
    """6000 folder entries beside a capture set, against max_archive_members 5000: 413 (folders were
    skipped uncounted: 200 000 of them in a 940 kB tar.gz took 15 s and were accepted)."""
    client = make_client(max_archive_members=5000)
    h = new_institution(client, "A")
    cid = campaign(client, h)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        for i in range(6000):
            info = tarfile.TarInfo(f"d{i:05d}")
            info.type = tarfile.DIRTYPE
            tf.addfile(info)
        for name, data in capture.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))
    r, seconds = within(60, lambda: _post_archive(client, h, cid, "dirs.tar.gz", buf.getvalue()))
    assert r.status_code == 413 and "more than 5000 members" in r.json()["detail"], r.text
    assert seconds < 2.0


def test_a_plain_tar_with_folders_under_the_limit_is_unpacked(make_client, capture):
    """The scan agrees with tarfile on a real archive: one top folder, its entry, the files."""
    client = make_client()
    h = new_institution(client, "A")
    cid = campaign(client, h)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:bz2", format=tarfile.PAX_FORMAT) as tf:
        info = tarfile.TarInfo("set")
        info.type = tarfile.DIRTYPE
        tf.addfile(info)
        for name, data in capture.items():
            info = tarfile.TarInfo(f"set/{name}")
            info.size = len(data)
            info.pax_headers = {"comment": "x" * 2000}
            tf.addfile(info, io.BytesIO(data))
    r = _post_archive(client, h, cid, "set.tar.bz2", buf.getvalue())
    assert r.status_code == 201, r.text
    assert sorted(f["name"] for f in r.json()["data"]) == sorted(capture)


# ---------------------------------------------------------------- 2: .lp memory at submit


@pytest.mark.parametrize("newline", [True, False])
def test_a_40_mb_lp_costs_what_its_first_rows_cost(make_client, capture, newline):
    """One image and a 40 MB ``.lp`` of " x" rows (or one 40 MB line): 422 in under 2 s, under 100 MB
    (the submit cost +813 MB: the file was read whole and every row became an object)."""
    client = make_client(max_file_bytes=48 * MiB, max_request_bytes=48 * MiB)
    h = new_institution(client, "A")
    cid = campaign(client, h)
    body = b"1\nimage001.png 0 0 1\n" + (b" x\n" if newline else b" x") * (40 * MiB // (3 if newline else 2))
    upload_files(client, h, cid, {"image001.png": capture["image001.png"], "lights.lp": body})
    del body
    with PeakRSS() as rss:
        r, seconds = within(60, lambda: client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={}, headers=h))
    assert r.status_code == 422, r.text
    messages = " ".join(p["message"] for p in r.json()["problems"])
    assert ("more than 1 light rows" if newline else "line longer than 4096 characters") in messages
    assert seconds < 2.0, f"took {seconds:.2f} s"
    assert rss.grown < 100 * MiB, f"grew {rss.grown / MiB:.0f} MB"


# ---------------------------------------------------------------- 3: IIIF upscaling with a viewer link


def _token_image(client, capture, tmp_path):
    h, cid = ready(client, capture)
    job = finished_job(client, h, cid, tmp_path, result=True)
    token = client.post(f"{PREFIX}/results/{job}/viewer-token", headers=h).json()["token"]
    return h, job, token


def test_iiif_upscaling_stops_at_the_layers_own_size(make_client, capture, tmp_path):
    """``0,0,1,1/^4096,4096`` with a viewer link: 400 at once, under 100 MB (four of them took the
    server from 387 to 3704 MB); ``^`` up to the layer's own size (48 x 40; iiif_upscale_side 16 here)
    still works."""
    client = make_client(iiif_upscale_side=16)
    _, job, token = _token_image(client, capture, tmp_path)
    base = f"{PREFIX}/results/{job}/iiif/colour"
    with PeakRSS() as rss:
        r, seconds = within(30, lambda: client.get(f"{base}/0,0,1,1/^4096,4096/0/default.png", params={"token": token}))
    assert r.status_code == 400 and "48 x 40" in r.json()["detail"], r.text
    assert client.get(f"{base}/0,0,1,1/^49,/0/default.png", params={"token": token}).status_code == 400
    assert seconds < 2.0 and rss.grown < 100 * MiB
    assert client.get(f"{base}/0,0,1,1/^max/0/default.png", params={"token": token}).status_code == 200
    r = client.get(f"{base}/0,0,4,4/^48,40/0/default.png", params={"token": token})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"


@pytest.mark.parametrize("by", ["token", "key"])
def test_iiif_images_at_once_are_capped_per_token_and_per_key(make_client, capture, tmp_path, monkeypatch, by):
    """With iiif_concurrency 1, a second image request of the same viewer link (or key) while one
    renders gets 429 with Retry-After; another key is served meanwhile."""
    from api.iiif import LayerRenderer

    client = make_client(iiif_concurrency=1)
    h, job, token = _token_image(client, capture, tmp_path)
    other = client.post(f"{PREFIX}/institutions/me/keys", json={"name": "b"}, headers=h).json()["key"]
    entered, release = threading.Event(), threading.Event()
    real = LayerRenderer.render

    def slow(self, *args):
        if not entered.is_set():
            entered.set()
            release.wait(10)
        return real(self, *args)

    monkeypatch.setattr(LayerRenderer, "render", slow)
    url = f"{PREFIX}/results/{job}/iiif/colour/full/max/0/default.png"
    auth = {"params": {"token": token}} if by == "token" else {"headers": h}
    first = {}
    t = threading.Thread(target=lambda: first.setdefault("r", client.get(url, **auth)))
    t.start()
    assert entered.wait(10)
    try:
        r = client.get(url, **auth)
        assert r.status_code == 429 and r.headers["Retry-After"] == "1", r.text
        assert "iiif_concurrency" in r.json()["detail"]
        assert client.get(url, headers={"X-API-Key": other}).status_code == 200
    finally:
        release.set()
        t.join(10)
    assert first["r"].status_code == 200
    assert client.get(url, **auth).status_code == 200  # the slot is given back


def test_the_memory_probe_sees_a_150_mb_allocation():
    """PeakRSS sees 150 MB allocated in this process (so the ceilings above can fail)."""
    with PeakRSS() as rss:
        block = b"\x01" * (150 * MiB)
        time.sleep(0.05)
    del block
    assert rss.grown > 100 * MiB


# ---------------------------------------------------------------- 5: every numeric option is bounded


@pytest.mark.parametrize("params, field", [
    ({"fit": {"solver": "lts", "lts_starts": 10_000_000}}, "lts_starts"),
    ({"fit": {"solver": "lts", "lts_starts": 10**18}}, "lts_starts"),
    ({"fit": {"solver": "lts", "lts_max_iter": 10**12}}, "lts_max_iter"),
    ({"stitch": {"min_overlap": 10**30}}, "min_overlap"),
    ({"stitch": {"max_levels": 10**18}}, "max_levels"),
    ({"fit": {"min_valid": 10**30}}, "min_valid"),
])
def test_options_past_their_bound_get_422_naming_the_field(make_client, capture, params, field):
    """The probe's values were accepted (202) and kept a core busy past cancel."""
    client = make_client()
    h, cid = ready(client, capture)
    r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"params": params}, headers=h)
    assert r.status_code == 422, r.text
    assert field in [e["loc"][-1] for e in r.json()["detail"]]
    assert client.get(f"{PREFIX}/jobs", headers=h).json()["count"] == 0


def test_every_numeric_option_has_an_upper_bound_in_its_schema():
    """So no accepted value can run longer than the job's time limit: the models say how far each goes."""
    from pipeline.options import CampaignOptions, ExportOptions, QualityOptions

    def unbounded(schema: dict, defs: dict, path: str) -> list[str]:
        if "$ref" in schema:
            return unbounded(defs[schema["$ref"].split("/")[-1]], defs, path)
        out = []
        for key in ("anyOf", "oneOf", "allOf", "prefixItems"):
            for i, sub in enumerate(schema.get(key, [])):
                out += unbounded(sub, defs, f"{path}[{i}]")
        if "items" in schema and isinstance(schema["items"], dict):
            out += unbounded(schema["items"], defs, f"{path}[]")
        for name, sub in schema.get("properties", {}).items():
            out += unbounded(sub, defs, f"{path}.{name}")
        if schema.get("type") in ("integer", "number") and "maximum" not in schema and "exclusiveMaximum" not in schema:
            out.append(path)
        return out

    inside = {"CampaignOptions.fit.thresholds[0][]"}  # MV cuts: FitOptions' validator keeps them in (0, 1)
    missing = []
    for model in (CampaignOptions, ExportOptions, QualityOptions):
        schema = model.model_json_schema()
        missing += unbounded(schema, schema.get("$defs", {}), model.__name__)
    assert sorted(set(missing) - inside) == []


# ---------------------------------------------------------------- 9: callbacks to IPv4 inside IPv6, port 0


@pytest.mark.parametrize("url", [
    "http://[::7f00:1]/hook", "http://[64:ff9b::7f00:1]/hook", "http://[2002:7f00:1::1]/hook",
    "http://[2002:a9fe:a9fe::1]/hook", "http://192.0.0.8/hook", "http://[2001:0:4136:e378:8000:63bf:3fff:fdd2]/h",
    "http://8.8.8.8:0/hook",
])
def test_callbacks_to_embedded_ipv4_and_port_0_are_refused(make_client, capture, url):
    client = make_client()
    h, cid = ready(client, capture)
    r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"callback_url": url}, headers=h)
    assert r.status_code == 422, r.text
    assert "not a public address" in r.text or "port" in r.text, r.text
    assert client.get(f"{PREFIX}/jobs", headers=h).json()["count"] == 0


def test_a_public_nat64_address_is_still_a_public_callback():
    from api.callbacks import resolve

    assert resolve("http://[64:ff9b::808:808]/hook", []).address == "64:ff9b::808:808"


# ---------------------------------------------------------------- 13: malformed headers and paths: 4xx, never 500


@pytest.mark.parametrize("value", ["\u00b2\u00b3", "1" * 5000, "-1", " 12", "0x10"])
@pytest.mark.parametrize("header", ["Upload-Length", "Upload-Offset"])
def test_malformed_tus_numbers_get_400(make_client, capture, header, value):
    from tests.api.helpers import TUS, tus_meta

    client = make_client()
    h, cid = ready(client, capture)
    meta = tus_meta(campaign=cid, tile="t00", filename="x.tif")
    if header == "Upload-Length":
        r = client.post(f"{PREFIX}/uploads", headers={**h, **TUS, "Upload-Length": value.encode("latin-1"),
                                                       "Upload-Metadata": meta})
    else:
        loc = client.post(f"{PREFIX}/uploads", headers={**h, **TUS, "Upload-Length": "10", "Upload-Metadata": meta})
        r = client.patch(loc.headers["Location"], content=b"0123456789", headers={
            **h, **TUS, "Upload-Offset": value.encode("latin-1"), "Content-Type": "application/offset+octet-stream"})
    assert r.status_code == 400 and header in r.json()["detail"], r.text


def test_a_nul_in_a_viewer_path_or_token_gets_a_4xx(make_client, capture, tmp_path):
    client = make_client()
    h, cid = ready(client, capture)
    job = finished_job(client, h, cid, tmp_path)
    token = client.post(f"{PREFIX}/results/{job}/viewer-token", headers=h).json()["token"]
    assert client.get(f"{PREFIX}/results/{job}/viewer/a%00b.json", params={"token": token}).status_code == 404
    assert client.get(f"{PREFIX}/results/{job}/viewer/%00", headers=h).status_code == 404
    key_id = token.split(".")[0]
    r = client.get(f"{PREFIX}/results/{job}/viewer/", params={"token": f"{key_id}.{'9' * 5000}.x"})
    assert r.status_code == 401


# ---------------------------------------------------------------- 5: jobs that stop: cancel, time limit


def _running_job(make_client, tmp_path, function: str, **settings):
    client = make_client(run_jobs=True, cluster_processes=False, cluster_workers=1, job_poll_seconds=0.1,
                         job_function=f"tests.api.jobfuncs:{function}", **settings)
    wait_for(lambda: client.get(f"{PREFIX}/health").json()["jobs"] == "running", 90, what="dask to start")
    h = new_institution(client, "A")
    cid = campaign(client, h)
    upload_files(client, h, cid, capture_files(lambert_capture(tmp_path / "cap", n=8)))
    job = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"export": False}, headers=h).json()["id"]
    wait_for(lambda: client.get(f"{PREFIX}/jobs/{job}", headers=h).json()["status"] == "running", 60,
             what="the job to run")
    return client, h, job


def _ended(client, h, job, seconds):
    t0 = time.monotonic()
    end = wait_for(lambda: (j := client.get(f"{PREFIX}/jobs/{job}", headers=h).json())["status"] in
                   ("cancelled", "failed", "succeeded") and j, seconds, 0.1, "the job to end")
    return end, time.monotonic() - t0


def test_cancel_stops_a_job_inside_one_long_computation_within_10_s(make_client, tmp_path):
    """A job in a 15 s computation that reports no progress (the probe's lts): cancel answers 202 and the
    job is cancelled within 10 s, its attempt no longer owning it (it was still running 91 s later)."""
    client, h, job = _running_job(make_client, tmp_path, "stuck")
    time.sleep(0.5)
    assert client.post(f"{PREFIX}/jobs/{job}/cancel", headers=h).status_code == 202
    end, seconds = _ended(client, h, job, 30)
    assert end["status"] == "cancelled" and seconds < 10, (end, seconds)


@pytest.mark.parametrize("function", ["forever", "stuck"])
def test_a_job_past_the_time_limit_is_stopped_naming_it(make_client, tmp_path, function):
    """job_time_limit_seconds 2: a job reporting progress stops at its next step, one inside a long
    computation is ended by the runner 5 s later; either fails naming the limit."""
    client, h, job = _running_job(make_client, tmp_path, function, job_time_limit_seconds=2)
    end, seconds = _ended(client, h, job, 30)
    assert end["status"] == "failed" and "job_time_limit_seconds" in end["error"], end
    assert seconds < 10


# ---------------------------------------------------------------- 11, 12: counts, Host


def test_tiles_per_campaign_and_open_uploads_are_capped(make_client):
    """10k tiles (8-16 s per listing) and 1500 zero-length uploads (a 272 kB 422 on submit) were accepted."""
    from tests.api.helpers import TUS, tus_meta

    client = make_client(max_tiles_per_campaign=3, max_open_uploads=4)
    h = new_institution(client, "A")
    r = client.post(f"{PREFIX}/campaigns", json={"name": "big", "tiles": [{"name": f"t{i}"} for i in range(4)]},
                    headers=h)
    assert r.status_code == 413 and "max_tiles_per_campaign" in r.json()["detail"]
    cid = campaign(client, h, tiles=("t00", "t01"))
    assert client.post(f"{PREFIX}/campaigns/{cid}/tiles", json={"name": "t02"}, headers=h).status_code == 201
    r = client.post(f"{PREFIX}/campaigns/{cid}/tiles", json={"name": "t03"}, headers=h)
    assert r.status_code == 403 and "max_tiles_per_campaign" in r.json()["detail"]
    codes = [client.post(f"{PREFIX}/uploads", headers={**h, **TUS, "Upload-Length": "0", "Upload-Metadata": tus_meta(
        campaign=cid, tile="t00", filename=f"z{i}.tif")}).status_code for i in range(6)]
    assert codes == [201] * 4 + [403] * 2


def test_a_forged_host_is_in_no_url_and_manifests_say_how_long_to_cache(make_client, capture, tmp_path):
    client = make_client()
    h, cid = ready(client, capture)
    job = finished_job(client, h, cid, tmp_path, result=True)
    evil = {**h, "Host": "evil.example"}
    texts = [client.get(f"{PREFIX}/results/{job}/manifest.json", headers=evil),
             client.get(f"{PREFIX}/results/{job}/iiif/colour/info.json", headers=evil),
             client.post(f"{PREFIX}/results/{job}/viewer-token", headers=evil)]
    assert all(r.status_code == 200 for r in texts), [r.text for r in texts]
    assert not any("evil.example" in r.text for r in texts)
    assert texts[0].headers["Cache-Control"] == "private, max-age=300"
    public = make_client(public_url="https://rti.example.org", data_dir=tmp_path / "d2")
    h2, cid2 = ready(public, capture, name="B")
    job2 = finished_job(public, h2, cid2, tmp_path / "j2", result=True)
    manifest = public.get(f"{PREFIX}/results/{job2}/manifest.json", headers={**h2, "Host": "evil.example"}).json()
    assert manifest["id"] == f"https://rti.example.org{PREFIX}/results/{job2}/manifest.json"


def test_idle_uploads_expire_and_stop_blocking_the_campaigns_jobs(make_client, capture):
    """1500 zero-length uploads blocked the campaign's jobs (a 272 kB 422) for upload_expire_hours (72 h).
    With upload_idle_seconds 3: a never-PATCHed upload is gone 3 s after its creation and an upload is
    kept while its bytes keep landing; the submit deletes the idle ones first, so they block no job."""
    from tests.api.helpers import TUS, tus_meta

    client = make_client(upload_idle_seconds=3)
    h, cid = ready(client, capture)

    def create(name: str, length: int) -> str:
        r = client.post(f"{PREFIX}/uploads", headers={**h, **TUS, "Upload-Length": str(length),
                                                       "Upload-Metadata": tus_meta(campaign=cid, tile="t00",
                                                                                   filename=name)})
        assert r.status_code == 201, r.text
        return r.headers["Location"]

    empty, busy = create("empty.tif", 0), create("busy.tif", 10)
    time.sleep(2)
    r = client.patch(busy, content=b"01234", headers={**h, **TUS, "Upload-Offset": "0",
                                                       "Content-Type": "application/offset+octet-stream"})
    assert r.status_code == 204, r.text
    time.sleep(2)  # empty: idle 4 s; busy: 2 s since its bytes
    r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"export": False}, headers=h)
    assert r.status_code == 422 and [p["path"] for p in r.json()["problems"]] == ["t00/busy.tif"], r.text
    assert client.head(empty, headers={**h, **TUS}).status_code == 404
    time.sleep(1.5)
    r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"export": False}, headers=h)
    assert r.status_code == 202, r.text
    assert client.head(busy, headers={**h, **TUS}).status_code == 404
    uploads = Path(client.app.state.settings.data_dir) / "uploads"
    assert not list(uploads.glob("*.part")), list(uploads.iterdir())
