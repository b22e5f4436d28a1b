"""The service under attack and under load (issue 18): every case found by probing it, with its status.

Each test runs on SQLite and on the project's test PostgreSQL (deploy/setup-postgres.sh). Where a
case is about memory or time, the test measures it: the bomb submit under an RSS ceiling, the
million-row ``.lp`` under a time limit, the slow client dropped within the header timeout.
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import hmac
import json
import stat
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from api import models
from api.settings import Settings
from tests.api.helpers import (
    ADMIN,
    PREFIX,
    bomb_tiff,
    capture_files,
    files_payload,
    free_port,
    lambert_capture,
    new_institution,
    wait_for,
)
from tests.api.helpers import TUS, PeakRSS
from tests.api.helpers import campaign as _campaign
from tests.api.helpers import finished_job as _finished_job
from tests.api.helpers import ready as _ready
from tests.api.helpers import tus_meta as _meta
from tests.api.helpers import upload_files as _upload
from tests.api.helpers import serve as _serve
from tests.api.helpers import within as _within

MiB = 1024**2



# ---------------------------------------------------------------- 1, 2: bounded work per request


def test_bomb_tiff_is_refused_from_its_header_under_an_rss_ceiling(make_client, capture, tmp_path):
    """A 60 KB TIFF claiming 30000 x 30000 uint16 (1.8 GB decoded): 422 naming max_image_pixels, with
    the submit's memory under 100 MB and its time under 5 s (decoding it took 1.86 GB and 4.9 s)."""
    client = make_client()
    h = new_institution(client, "A")
    cid = _campaign(client, h)
    files = dict(capture)
    del files["image001.png"]
    files["image001.tif"] = bomb_tiff(tmp_path / "bomb.tif").read_bytes()
    files["lights.lp"] = files["lights.lp"].replace(b"image001.png", b"image001.tif")
    _upload(client, h, cid, files)
    with PeakRSS() as rss:
        r, seconds = _within(30, lambda: client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={}, headers=h))
    assert r.status_code == 422, r.text
    [p] = [p for p in r.json()["problems"] if "max_image_pixels" in p["message"]]
    assert p["path"] == "t00/image001.tif" and "30000 x 30000" in p["message"]
    assert rss.grown < 100 * MiB, f"the submit took {rss.grown / MiB:.0f} MB"
    assert seconds < 5


def test_million_row_lp_is_refused_in_a_second(make_client, capture):
    """10^6 rows naming the tile's 8 images: 422 in under 2 s (each row used to decode its image again)."""
    client = make_client(max_file_bytes=64 * MiB, max_request_bytes=64 * MiB)
    h = new_institution(client, "A")
    cid = _campaign(client, h)
    names = sorted(n for n in capture if n.endswith(".png"))
    rows = "".join(f"{names[i % 8]} 0 0 1\n" for i in range(10**6))
    files = {**capture, "lights.lp": f"{10**6}\n{rows}".encode()}
    _upload(client, h, cid, files)
    r, seconds = _within(60, lambda: client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={}, headers=h))
    assert r.status_code == 422, r.text
    assert any("more than 8 light rows but the capture set holds 8 images" in p["message"] for p in r.json()["problems"])
    assert seconds < 2.0, f"the submit took {seconds:.2f} s"


def test_a_listed_image_is_read_once(tmp_path, monkeypatch):
    """The job's full validation decodes an image named by several rows once."""
    from pipeline.io import capture as capture_module
    from pipeline.io.capture import open_capture

    path = lambert_capture(tmp_path / "cap", n=8)
    lp = path / "lights.lp"
    lines = lp.read_text().splitlines()
    lp.write_text("\n".join(["12"] + lines[1:] + lines[1:5]) + "\n")
    calls = []
    real = capture_module.probe_image
    monkeypatch.setattr(capture_module, "probe_image", lambda f, **kw: calls.append(f) or real(f, **kw))
    cs = open_capture(path)
    assert len(cs) == 12 and len(calls) == 8 == len(set(calls))


# ---------------------------------------------------------------- 3: viewer tokens


def test_viewer_tokens_are_bound_to_one_result_and_their_key(make_client, capture, tmp_path):
    client = make_client()
    h, cid = _ready(client, capture)
    job = _finished_job(client, h, cid, tmp_path)
    other = _finished_job(client, h, cid, tmp_path)
    second = client.post(f"{PREFIX}/institutions/me/keys", json={"name": "viewer"}, headers=h).json()
    k2 = {"X-API-Key": second["key"]}
    token = client.post(f"{PREFIX}/results/{job}/viewer-token", headers=k2).json()["token"]
    base = f"{PREFIX}/results/{job}"
    assert client.get(f"{base}/viewer/?token={token}").status_code == 200
    assert client.get(f"{base}/viewer/erti.json", params={"token": token}).status_code == 200
    # it cannot renew itself, open the downloads, or open another result
    assert client.post(f"{base}/viewer-token", params={"token": token}).status_code == 401
    assert client.get(f"{base}/export", params={"token": token}).status_code == 401
    assert client.get(f"{base}/layers/rgb", params={"token": token}).status_code == 401
    assert client.get(f"{base}", params={"token": token}).status_code == 401
    assert client.get(f"{PREFIX}/results/{other}/viewer/", params={"token": token}).status_code == 401
    # a forged expiry, a non-ASCII token
    key_id, expires, sig = token.split(".")
    assert client.get(f"{base}/viewer/", params={"token": f"{key_id}.{int(expires) + 99}.{sig}"}).status_code == 401
    assert client.get(f"{base}/viewer/", params={"token": "é.1.x"}).status_code == 401
    # it dies with its key
    assert client.delete(f"{PREFIX}/institutions/me/keys/{second['id']}", headers=h).status_code == 204
    r = client.get(f"{base}/viewer/", params={"token": token})
    assert r.status_code == 401 and "viewer token" in r.json()["detail"]


def test_viewer_tokens_expire(make_client, capture, tmp_path):
    from api.routes.results import make_token

    client = make_client()
    h, cid = _ready(client, capture)
    job = _finished_job(client, h, cid, tmp_path)
    key_id = client.get(f"{PREFIX}/institutions/me/keys", headers=h).json()["data"][0]["id"]
    token, _ = make_token(client.app.state.secret, job, key_id, -5)
    assert client.get(f"{PREFIX}/results/{job}/viewer/", params={"token": token}).status_code == 401
    token, _ = make_token(client.app.state.secret, job, key_id, 60)
    assert client.get(f"{PREFIX}/results/{job}/viewer/", params={"token": token}).status_code == 200


# ---------------------------------------------------------------- 4: two servers, one upload


def test_two_servers_racing_one_upload_end_with_one_consistent_file(two_servers):
    """Two PATCH Upload-Offset: 0 of one upload, one per server process, at once: one 204, one 409, and
    the file (and its SHA-256) is the winner's body, not a mix."""
    import httpx

    a, b = two_servers
    with httpx.Client(base_url=a, timeout=30) as http:
        key = http.post("/institutions", json={"name": "R"}, headers={"X-Admin-Key": ADMIN}).json()["api_key"]["key"]
        h = {"X-API-Key": key}
        cid = http.post("/campaigns", json={"name": "c", "tiles": [{"name": "t00"}]}, headers=h).json()["id"]
        size = 32 * 64 * 1024
        r = http.post("/uploads", headers={**h, **TUS, "Upload-Length": str(size),
                                           "Upload-Metadata": _meta(campaign=cid, tile="t00", filename="big.tif")})
        path = r.headers["Location"].split(PREFIX, 1)[1]
    bodies = {a: b"A" * size, b: b"B" * size}
    results: dict[str, int] = {}
    barrier = threading.Barrier(2)

    def send(url: str) -> None:
        def chunks():
            body = bodies[url]
            for i in range(0, size, 64 * 1024):
                yield body[i:i + 64 * 1024]
                time.sleep(0.02)  # both PATCHes overlap for about 0.6 s

        barrier.wait()
        with httpx.Client(base_url=url, timeout=60) as http:
            results[url] = http.patch(path, content=chunks(), headers={
                **h, **TUS, "Upload-Offset": "0", "Content-Type": "application/offset+octet-stream"}).status_code

    threads = [threading.Thread(target=send, args=(u,)) for u in (a, b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(results.values()) == [204, 409], results
    winner = next(u for u, code in results.items() if code == 204)
    with httpx.Client(base_url=b, timeout=30, headers=h) as http:
        listed = http.get(f"/campaigns/{cid}/tiles/t00/files").json()["data"]
        assert [(f["name"], f["sha256"]) for f in listed] == [("big.tif", hashlib.sha256(bodies[winner]).hexdigest())]
        assert http.get(f"/campaigns/{cid}/tiles/t00/files/big.tif").content == bodies[winner]


# ---------------------------------------------------------------- 5: request size limit, chunked


def test_a_chunked_multipart_body_is_cut_at_the_limit(make_client):
    """No Content-Length, 20 MiB of multipart against a 1 MiB limit: 413 having read at most the limit
    plus one chunk (the form parser used to spool all of it to the temp folder first)."""
    client = make_client()
    h = new_institution(client, "A")
    cid = _campaign(client, h)
    chunk = 64 * 1024
    head = (b"--XyZ\r\nContent-Disposition: form-data; name=\"files\"; filename=\"a.tif\"\r\n"
            b"Content-Type: application/octet-stream\r\n\r\n")
    pulled = 0
    sent: list[dict] = []

    async def receive():
        nonlocal pulled
        body = head if pulled == 0 else bytes(chunk)
        pulled += len(body)
        return {"type": "http.request", "body": body, "more_body": pulled < 20 * MiB}

    async def send(message):
        sent.append(message)

    path = f"{PREFIX}/campaigns/{cid}/tiles/t00/files"
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
             "scheme": "http", "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
             "headers": [(b"host", b"testserver"), (b"x-api-key", h["X-API-Key"].encode()),
                         (b"content-type", b"multipart/form-data; boundary=XyZ"),
                         (b"transfer-encoding", b"chunked")],
             "client": ("127.0.0.1", 50000), "server": ("testserver", 80)}
    asyncio.run(client.app(scope, receive, send))
    start = next(m for m in sent if m["type"] == "http.response.start")
    body = json.loads(b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body"))
    assert start["status"] == 413 and "max_request_bytes" in body["detail"]
    assert pulled <= MiB + chunk, f"read {pulled / MiB:.1f} MiB of a body over a 1 MiB limit"
    assert client.get(f"{PREFIX}/campaigns/{cid}/tiles/t00/files", headers=h).json()["count"] == 0


def test_a_json_body_is_cut_at_its_own_limit(make_client):
    client = make_client(max_json_bytes=4096)
    h = new_institution(client, "A")
    r = client.post(f"{PREFIX}/campaigns", content=b'{"name": "' + b"x" * 10000 + b'"}',
                    headers={**h, "Content-Type": "application/json"})
    assert r.status_code == 413 and "max_json_bytes" in r.json()["detail"]


# ---------------------------------------------------------------- 6: callbacks


@pytest.mark.parametrize("url", [
    "http://127.0.0.1:9/hook", "http://localhost/hook", "http://2130706433/hook", "http://[::1]/hook",
    "http://169.254.169.254/latest/meta-data", "http://10.1.2.3/hook", "http://192.168.0.1/hook",
    "http://metadata.google.internal/computeMetadata/v1/", "http://[::ffff:127.0.0.1]/hook",
])
def test_callbacks_to_internal_hosts_are_refused_at_submit(make_client, capture, url):
    client = make_client()
    h, cid = _ready(client, capture)
    r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"callback_url": url}, headers=h)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert "not a public address" in detail or "does not resolve" in detail, detail
    assert client.get(f"{PREFIX}/jobs", headers=h).json()["count"] == 0


class _Hook:
    """A local HTTP endpoint recording the callbacks; ``delay`` s before answering ``status``."""

    def __init__(self, status: int = 204, delay: float = 0.0):
        self.got: list[tuple[dict, bytes]] = []
        hook = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                body = self.rfile.read(int(self.headers["Content-Length"]))
                time.sleep(delay)
                hook.got.append((dict(self.headers), body))
                self.send_response(status)
                self.end_headers()

            def log_message(self, *args):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        threading.Thread(target=self.server.serve_forever, daemon=True).start()
        self.url = f"http://127.0.0.1:{self.server.server_port}/hook"

    def close(self):
        self.server.shutdown()


def _ended_jobs(client, cid, urls) -> list[str]:
    with client.app.state.sessionmaker() as s:
        inst = s.get(models.Campaign, cid).institution_id
        jobs = [models.Job(institution_id=inst, campaign_id=cid, status="succeeded", callback_url=u) for u in urls]
        s.add_all(jobs)
        s.commit()
        return [j.id for j in jobs]


def _runner(client):
    from api.jobs.runner import JobRunner

    app = client.app
    return JobRunner(app.state.settings, app.state.sessionmaker, app.state.storage, app.state.secret)


def _callback_state(client, h, job_id):
    return client.get(f"{PREFIX}/jobs/{job_id}", headers=h).json()["callback_state"]


def test_callbacks_are_signed_and_sent_outside_the_runner_tick(make_client, capture):
    """Allow-listed local hosts only; four slow endpoints do not hold the tick nor another job's callback;
    each body carries the HMAC of the institution's secret; the state says delivered or failed."""
    client = make_client(callback_allow_hosts=["127.0.0.1"], callback_workers=8, callback_backoff_seconds=0.05)
    h, cid = _ready(client, capture)
    r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"callback_url": "http://127.0.0.1:9/x"}, headers=h)
    assert r.status_code == 202, r.text  # allowed by the setting
    client.post(f"{PREFIX}/jobs/{r.json()['id']}/cancel", headers=h)
    slow, fast, broken = _Hook(delay=5.0), _Hook(), _Hook(status=500)
    runner = _runner(client)
    try:
        jobs = _ended_jobs(client, cid, [slow.url] * 4 + [fast.url, broken.url])
        t0 = time.perf_counter()
        runner.callbacks.send()
        assert time.perf_counter() - t0 < 2.5  # the tick only hands them to the pool (serially: 20 s)
        wait_for(lambda: _callback_state(client, h, jobs[4]) == "delivered", 4.0, 0.02, "the fast callback")
        assert len(slow.got) == 0  # still answering slowly: the fast one did not wait for them
        wait_for(lambda: _callback_state(client, h, jobs[5]) == "failed", 5, 0.05, "the broken callback")
        assert len(broken.got) == 3  # callback_attempts, with backoff
        wait_for(lambda: all(_callback_state(client, h, j) == "delivered" for j in jobs[:4]), 15, 0.05, "slow ones")
        secret = client.get(f"{PREFIX}/institutions/me/callback-secret", headers=h).json()["secret"].encode()
        headers, body = fast.got[0]
        assert headers["X-Tessera-Signature"] == "sha256=" + hmac.new(secret, body, hashlib.sha256).hexdigest()
        assert json.loads(body)["id"] == jobs[4]
        logs = [e["message"] for e in client.get(f"{PREFIX}/jobs/{jobs[5]}/logs", headers=h).json()["data"]]
        assert logs == ["callback failed (3 attempts)"]  # not the remote's answer
    finally:
        runner.callbacks.shutdown(wait=True)
        for hook in (slow, fast, broken):
            hook.close()


def test_a_callback_host_that_rebinds_to_loopback_is_not_called(make_client, capture, monkeypatch):
    """Public at submit, loopback when sent: refused at send, the local endpoint never reached."""
    import socket

    client = make_client(callback_backoff_seconds=0.0)
    h, cid = _ready(client, capture)
    hook = _Hook()
    port = hook.server.server_port
    answers = iter([("93.184.216.34",), ("127.0.0.1",), ("127.0.0.1",), ("127.0.0.1",)])
    real = socket.getaddrinfo

    def fake(host, *args, **kwargs):
        if host != "rebind.example":
            return real(host, *args, **kwargs)
        (address,) = next(answers)
        return [(socket.AF_INET, socket.SOCK_STREAM, 6, "", (address, port))]

    monkeypatch.setattr(socket, "getaddrinfo", fake)
    url = f"http://rebind.example:{port}/hook"
    r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"callback_url": url}, headers=h)
    assert r.status_code == 202, r.text
    job = r.json()["id"]
    with client.app.state.sessionmaker() as s:
        s.get(models.Job, job).status = "succeeded"
        s.commit()
    runner = _runner(client)
    try:
        runner.callbacks.send()
        wait_for(lambda: _callback_state(client, h, job) == "failed", 5, 0.05, "the refused callback")
        assert hook.got == []
    finally:
        runner.callbacks.shutdown(wait=True)
        hook.close()


# ---------------------------------------------------------------- 7: quotas and limits


def test_quotas_on_campaigns_keys_and_stored_bytes(make_client, capture):
    client = make_client(max_campaigns=2, max_keys=2, max_stored_bytes=300_000)
    h = new_institution(client, "A")
    cid = _campaign(client, h, "one")
    _campaign(client, h, "two")
    r = client.post(f"{PREFIX}/campaigns", json={"name": "three"}, headers=h)
    assert r.status_code == 403 and "max_campaigns" in r.json()["detail"]
    assert client.post(f"{PREFIX}/institutions/me/keys", json={}, headers=h).status_code == 201
    r = client.post(f"{PREFIX}/institutions/me/keys", json={}, headers=h)
    assert r.status_code == 403 and "max_keys" in r.json()["detail"]
    _upload(client, h, cid, {"a.tif": bytes(150_000)})
    r = client.post(f"{PREFIX}/campaigns/{cid}/tiles/t00/files", files=files_payload({"b.tif": bytes(160_000)}),
                    headers=h)
    assert r.status_code == 403 and "max_stored_bytes" in r.json()["detail"]
    r = client.post(f"{PREFIX}/uploads", headers={**h, **TUS, "Upload-Length": "160000", "Upload-Metadata": _meta(
        campaign=cid, tile="t00", filename="c.tif")})
    assert r.status_code == 403 and "max_stored_bytes" in r.json()["detail"]
    assert [f["name"] for f in client.get(f"{PREFIX}/campaigns/{cid}/tiles/t00/files", headers=h).json()["data"]] \
        == ["a.tif"]


def test_requests_per_minute_give_429_with_retry_after(make_client):
    client = make_client(requests_per_minute=5)
    h = new_institution(client, "A")
    other = new_institution(client, "B")
    codes = [client.get(f"{PREFIX}/campaigns", headers=h).status_code for _ in range(6)]
    assert codes == [200] * 5 + [429]
    r = client.get(f"{PREFIX}/campaigns", headers=h)
    assert r.status_code == 429 and 1 <= int(r.headers["Retry-After"]) <= 60
    assert "requests_per_minute" in r.json()["detail"]
    assert client.get(f"{PREFIX}/campaigns", headers=other).status_code == 200  # per institution


def test_repeated_bad_keys_lock_the_address_out(make_client):
    client = make_client(auth_failures=3, auth_lockout_seconds=30)
    h = new_institution(client, "A")
    for _ in range(3):
        assert client.get(f"{PREFIX}/campaigns", headers={"X-API-Key": "tsk_000000000000_guess"}).status_code == 401
    r = client.get(f"{PREFIX}/campaigns", headers=h)  # even the right key, from that address
    assert r.status_code == 429 and int(r.headers["Retry-After"]) >= 1 and "bad keys" in r.json()["detail"]


def test_the_last_key_cannot_be_revoked_and_the_operator_can_issue_one(make_client):
    client = make_client()
    h = new_institution(client, "A")
    me = client.get(f"{PREFIX}/institutions/me", headers=h).json()
    [key] = client.get(f"{PREFIX}/institutions/me/keys", headers=h).json()["data"]
    r = client.delete(f"{PREFIX}/institutions/me/keys/{key['id']}", headers=h)
    assert r.status_code == 409 and "last active key" in r.json()["detail"]
    assert client.post(f"{PREFIX}/institutions/{me['id']}/keys", json={"name": "x"}, headers=h).status_code == 401
    r = client.post(f"{PREFIX}/institutions/{me['id']}/keys", json={"name": "by the operator"},
                    headers={"X-Admin-Key": ADMIN})
    assert r.status_code == 201, r.text
    assert client.get(f"{PREFIX}/institutions/me", headers={"X-API-Key": r.json()["key"]}).json()["id"] == me["id"]
    assert client.post(f"{PREFIX}/institutions/nope/keys", json={}, headers={"X-Admin-Key": ADMIN}).status_code == 404
    # with two keys, one can go
    assert client.delete(f"{PREFIX}/institutions/me/keys/{key['id']}", headers=h).status_code == 204


@pytest.mark.parametrize("chunk", [8, 64, 127, 5000, 12.5])
def test_stitch_chunk_has_a_floor(make_client, capture, chunk):
    """params.stitch.chunk=8 wrote 3030 files in 41 s: the service's floor (min_stitch_chunk, 128) and
    ceiling hold beyond what the options allow (16..8192)."""
    client = make_client()
    h, cid = _ready(client, capture)
    r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"params": {"stitch": {"chunk": chunk}}}, headers=h)
    assert r.status_code == 422, r.text
    assert "chunk" in json.dumps(r.json()["detail"])
    assert client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"params": {"stitch": {"chunk": 128}}},
                       headers=h).status_code == 202


def test_concurrent_jobs_per_institution_are_capped(make_client, tmp_path, monkeypatch):
    from tests.api.jobfuncs import KNOBS

    monkeypatch.setenv(KNOBS, json.dumps({"steps": 10, "delay": 0.1}))
    client = make_client(run_jobs=True, cluster_processes=False, cluster_workers=1, max_concurrent_jobs=2,
                         job_function="tests.api.jobfuncs:quick", job_poll_seconds=0.05)
    wait_for(lambda: client.get(f"{PREFIX}/health").json()["jobs"] == "running", 60, what="dask to start")
    h = new_institution(client, "A")
    cap = capture_files(lambert_capture(tmp_path / "c4", n=8))
    jobs = []
    for i in range(4):
        cid = _campaign(client, h, f"c{i}")
        _upload(client, h, cid, cap)
        r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"export": False}, headers=h)
        jobs.append(r.json()["id"])
    most = 0

    def all_done():
        nonlocal most
        listed = client.get(f"{PREFIX}/jobs", headers=h).json()["data"]
        most = max(most, sum(j["status"] == "running" for j in listed))
        return all(j["status"] in ("succeeded", "failed") for j in listed)

    wait_for(all_done, 90, 0.02, "the four jobs")
    assert most == 2
    assert [client.get(f"{PREFIX}/jobs/{j}", headers=h).json()["status"] for j in jobs] == ["succeeded"] * 4


def test_a_slow_client_is_dropped_at_the_header_timeout(tmp_path):
    """Headers dripped one line every 0.3 s: the connection is closed at the 1.5 s header timeout (it was
    held 60-75 s)."""
    import socket

    data = tmp_path / "data"
    data.mkdir()
    port = free_port()
    proc = _serve(data, None, port, header_timeout_seconds="1.5")
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
            sock.sendall(b"GET /api/v1/health HTTP/1.1\r\nHost: x\r\n")
            t0 = time.perf_counter()
            closed = None
            while time.perf_counter() - t0 < 10:
                try:
                    sock.sendall(b"X-Slow: 1\r\n")
                    sock.settimeout(0.3)
                    if sock.recv(1024) == b"":
                        closed = time.perf_counter() - t0
                        break
                except socket.timeout:
                    continue
                except OSError:
                    closed = time.perf_counter() - t0
                    break
        assert closed is not None and closed < 3.0, f"held for {closed or '>10'} s"
        # a normal client is served meanwhile
        import httpx

        assert httpx.get(f"http://127.0.0.1:{port}{PREFIX}/health", timeout=5).status_code == 200
    finally:
        proc.terminate()
        proc.wait(20)


# ---------------------------------------------------------------- 8: malformed input gets a 4xx


def test_a_tile_named_like_the_campaign_file_is_refused(make_client):
    client = make_client()
    h = new_institution(client, "A")
    r = client.post(f"{PREFIX}/campaigns", json={"name": "c", "tiles": [{"name": "campaign.json"}]}, headers=h)
    assert r.status_code == 422 and "reserved" in r.text
    cid = _campaign(client, h)
    r = client.post(f"{PREFIX}/campaigns/{cid}/tiles", json={"name": "campaign.json"}, headers=h)
    assert r.status_code == 422 and "reserved" in r.text


@pytest.mark.parametrize("content, expected", [
    (b"[" * 100000 + b"]" * 100000, "nested too deeply"),
    ('{"notes": "caf\u00e9"}'.encode("latin-1"), "not UTF-8"),
])
def test_a_bad_capture_json_gets_422_with_one_line(make_client, capture, content, expected):
    client = make_client()
    h = new_institution(client, "A")
    cid = _campaign(client, h)
    _upload(client, h, cid, {**capture, "capture.json": content})
    r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={}, headers=h)
    assert r.status_code == 422, r.text
    [p] = r.json()["problems"]
    assert p["path"] == "t00/capture.json" and expected in p["message"] and "\n" not in p["message"]


@pytest.mark.parametrize("region, size", [("1" * 400 + ",0,10,10", "max"), ("0,0,10,10", "1" * 400 + ","),
                                          ("pct:" + "9" * 400 + ",0,1,1", "max"), ("full", "pct:" + "1" * 400)])
def test_huge_iiif_numbers_get_400(make_client, capture, tmp_path, region, size):
    client = make_client()
    h, cid = _ready(client, capture)
    job = _finished_job(client, h, cid, tmp_path, result=True)
    assert client.get(f"{PREFIX}/results/{job}/iiif/colour/full/max/0/default.jpg", headers=h).status_code == 200
    r = client.get(f"{PREFIX}/results/{job}/iiif/colour/{region}/{size}/0/default.jpg", headers=h)
    assert r.status_code == 400, r.text


def test_non_ascii_keys_and_tokens_get_401(make_client, capture, tmp_path):
    client = make_client()
    h, cid = _ready(client, capture)
    job = _finished_job(client, h, cid, tmp_path)
    r = client.post(f"{PREFIX}/institutions", json={"name": "X"}, headers={"X-Admin-Key": "cl\u00e9".encode("latin-1")})
    assert r.status_code == 401
    r = client.get(f"{PREFIX}/campaigns", headers={"X-API-Key": ("tsk_" + "\u00e9" * 12 + "_x").encode("latin-1")})
    assert r.status_code == 401
    assert client.get(f"{PREFIX}/results/{job}/viewer/", params={"token": "\u00e9t\u00e9"}).status_code == 401


@pytest.mark.parametrize("query", ["skip=" + "1" * 24, "limit=-1", "limit=0", "skip=-3", "limit=100000"])
@pytest.mark.parametrize("route", ["/campaigns", "/jobs", "/jobs/{job}/logs"])
def test_paging_out_of_range_gets_422(make_client, capture, route, query):
    client = make_client()
    h, cid = _ready(client, capture)
    job = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={}, headers=h).json()["id"]
    r = client.get(f"{PREFIX}{route.format(job=job)}?{query}", headers=h)
    assert r.status_code == 422, r.text


# ---------------------------------------------------------------- 9: failure states


def test_a_tus_upload_refused_at_its_last_patch_leaves_no_zombie(make_client, capture):
    client = make_client(max_files_per_tile=len(capture))
    h, cid = _ready(client, capture)
    r = client.post(f"{PREFIX}/uploads", headers={**h, **TUS, "Upload-Length": "10", "Upload-Metadata": _meta(
        campaign=cid, tile="t00", filename="extra.tif")})
    loc = r.headers["Location"]
    r = client.patch(loc, content=b"0123456789", headers={**h, **TUS, "Upload-Offset": "0",
                                                            "Content-Type": "application/offset+octet-stream"})
    assert r.status_code == 413 and "the upload was deleted" in r.json()["detail"]
    assert client.head(loc, headers={**h, **TUS}).status_code == 404
    r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={}, headers=h)
    assert r.status_code == 202, r.text  # not blocked by an incomplete upload


def test_an_unwritable_job_folder_fails_the_job_with_its_cause(make_client, capture):
    client = make_client()
    h, cid = _ready(client, capture)
    job = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={}, headers=h).json()["id"]
    storage = client.app.state.storage
    me = client.get(f"{PREFIX}/institutions/me", headers=h).json()["id"]
    (storage.campaign_dir(me, cid) / "jobs").write_text("a file where the jobs' folder goes")
    _runner(client)._claim_queued()
    got = client.get(f"{PREFIX}/jobs/{job}", headers=h).json()
    assert got["status"] == "failed" and got["attempts"] == 1
    assert "cannot create the job's folder" in got["error"] and "Error" in got["error"].split(":")[0]
    assert str(storage.root) not in got["error"] and "lost" not in got["error"]


# ---------------------------------------------------------------- 10: nothing internal reaches a tenant


def test_capture_problems_carry_no_server_path(make_client, capture):
    client = make_client()
    h = new_institution(client, "A")
    cid = _campaign(client, h)
    lp = capture["lights.lp"].replace(b"image002.png", b"/home/photographer/set/IMG_0002.png")
    _upload(client, h, cid, {**capture, "lights.lp": lp, "image003.png": b"not a png"})
    r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={}, headers=h)
    assert r.status_code == 422
    text = json.dumps(r.json())
    assert "IMG_0002.png" in text and "image003.png" in text
    root = str(client.app.state.storage.root.resolve())
    assert root not in text and str(client.app.state.settings.data_dir) not in text
    assert all(not p["path"].startswith("/") for p in r.json()["problems"])


def test_a_failed_job_shows_an_error_id_not_a_traceback(make_client, capture, caplog):
    from api.jobs.attempt import execute_job

    client = make_client()
    h, cid = _ready(client, capture)
    job = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={}, headers=h).json()["id"]
    storage = client.app.state.storage
    me = client.get(f"{PREFIX}/institutions/me", headers=h).json()["id"]
    out = storage.job_dir(me, cid, job) / "result"
    out.parent.mkdir(parents=True)
    with client.app.state.sessionmaker() as s:
        row = s.get(models.Job, job)
        row.status, row.owner, row.attempts = "running", "test/1", 1
        s.commit()
    with caplog.at_level("ERROR", logger="api.jobs"):
        description = {"campaign": str(storage.capture_dir(me, cid)), "out": str(out), "export": False,
                       "function": "tests.api.jobfuncs:explode"}
        status = execute_job(job, "test/1", client.app.state.settings.sqlalchemy_url, description, None, 10.0)
    assert status == "failed"
    got = client.get(f"{PREFIX}/jobs/{job}", headers=h).json()
    logs = "\n".join(e["message"] for e in client.get(f"{PREFIX}/jobs/{job}/logs", headers=h).json()["data"])
    error_id = got["error"].rsplit("error id ", 1)[1].rstrip(")")
    assert got["error"].startswith("RuntimeError: internal trouble writing")
    assert "Traceback" not in logs and str(storage.root) not in logs + got["error"] and error_id in logs
    assert any(error_id in r.getMessage() and r.exc_info is None and "Traceback" in r.getMessage()
               for r in caplog.records)


def test_the_export_names_its_source_relative_to_the_campaign(make_client, capture, tmp_path):
    from workers.job import export_result
    from pipeline.io.result import write_result

    rng = np.random.default_rng(0)
    root = tmp_path / "srv" / "institutions" / "i" / "campaigns" / "c"
    th = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    lights = np.stack([0.6 * np.cos(th), 0.6 * np.sin(th), np.full(8, 0.8)], axis=1)
    out = write_result(root / "jobs" / "j" / "result", {
        "coefficients": rng.random((6, 24, 32), dtype=np.float32), "rgb": rng.random((3, 24, 32), dtype=np.float32),
        "mean": rng.random((24, 32), dtype=np.float32)},
        {"basis": "ptm", "terms": ["uu", "vv", "uv", "u", "v", "1"], "encoding": "srgb", "bit_depth": 8,
         "lights": lights.tolist(), "source": str(root / "capture" / "t00")})
    export = export_result(out, out.parent / "export", title="c")
    doc = json.loads((export / "erti.json").read_text())
    assert doc["source"] == ["t00"]
    relight = json.loads((export / "relight" / "info.json").read_text())
    assert relight["type"] == "ptm" and "source" not in relight["tessera"]
    for path in ("erti.json", "relight/info.json"):
        assert str(tmp_path) not in (export / path).read_text(), path


def test_the_database_file_is_private(make_client, database_url):
    if database_url:
        pytest.skip("PostgreSQL keeps its own files")
    client = make_client()
    path = Path(client.app.state.settings.data_dir) / "tessera.db"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600


def test_security_headers_on_html_static_and_api_routes(make_client, capture, tmp_path):
    client = make_client()
    h, cid = _ready(client, capture)
    job = _finished_job(client, h, cid, tmp_path)
    token = client.post(f"{PREFIX}/results/{job}/viewer-token", headers=h).json()["token"]
    for path, kwargs in ((f"{PREFIX}/results/{job}/viewer/", {"params": {"token": token}}),
                         (f"{PREFIX}/results/{job}/viewer/erti.json", {"params": {"token": token}}),
                         ("/docs", {}), (f"{PREFIX}/health", {}), (f"{PREFIX}/nowhere", {})):
        r = client.get(path, **kwargs)
        assert r.headers["x-content-type-options"] == "nosniff", path
        assert r.headers["x-frame-options"] == "SAMEORIGIN", path
        csp = r.headers["content-security-policy"]
        assert "default-src 'self'" in csp and "object-src 'none'" in csp and "connect-src 'self'" in csp, path
        assert r.headers["referrer-policy"] == "no-referrer", path
    assert "script-src 'self';" in client.get(f"{PREFIX}/results/{job}/viewer/",
                                              params={"token": token}).headers["content-security-policy"]


@pytest.mark.browser
def test_the_viewer_opens_metadata_of_its_own_origin_only(tmp_path):
    import shutil

    from workers.bench.viewer import CHROMIUM, CHROMIUM_ARGS, static_server

    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: run `bash deploy/setup-browser.sh` (make test does) first")
    from playwright.sync_api import sync_playwright

    viewer = Path(__file__).resolve().parents[2] / "workers" / "viewer"
    for name in ("index.html", "viewer.js", "viewer.css"):
        shutil.copy(viewer / name, tmp_path / name)
    with static_server(tmp_path) as url, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            page = browser.new_page()
            asked = []
            page.on("request", lambda req: asked.append(req.url))
            page.goto(f"{url}index.html?erti=http://127.0.0.2:9/erti.json")
            page.wait_for_function("() => window.tesseraError", timeout=30000)
            error = page.evaluate("() => window.tesseraError")
        finally:
            browser.close()
    assert "only a file of this site" in error
    from urllib.parse import urlsplit

    assert asked and not any(urlsplit(u).hostname == "127.0.0.2" for u in asked)


def test_the_readme_lists_every_limit_with_its_default():
    """README's service section names each limit setting with the default the service really has."""
    import re

    from api.settings import GiB, MiB as MIB

    text = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    section = text.split("## The service and its limits", 1)[1].split("\n## ", 1)[0]
    rows = dict(re.findall(r"^\| `(\w+)` \| ([^|]+) \|", section, re.M))
    units = {"GiB": GiB, "MiB": MIB, "KiB": 1024}
    limits = [n for n in Settings.model_fields if n.startswith(("max_", "min_", "callback_", "auth_", "upload_"))
              or n in ("requests_per_minute", "viewer_token_seconds", "header_timeout_seconds", "keep_alive_seconds")]
    for name in limits:
        assert name in rows, f"README's limits table lacks {name}"
        default = Settings.model_fields[name].get_default(call_default_factory=True)
        shown = rows[name].strip()
        if shown == "(none)":
            assert not default, name
            continue
        number, _, unit = shown.partition(" ")
        assert float(number) * units.get(unit, 1) == default, (name, shown, default)


def test_a_tile_in_an_object_store_is_checked_from_its_headers(capture, tmp_path):
    """With an object store the submit fetches the .lp (and capture.json), not the images: their
    headers are read in the store. The problems are those of the same tile on local disk."""
    import fsspec

    from api.checks import LocalTile, StoreTile, check_tile

    files = dict(capture)
    del files["image001.png"]
    files["image001.tif"] = bomb_tiff(tmp_path / "bomb.tif").read_bytes()
    files["lights.lp"] = files["lights.lp"].replace(b"image001.png", b"image001.tif")
    files["image003.png"] = b"not a png"
    fs = fsspec.filesystem("memory")
    local = tmp_path / "local" / "t00"
    local.mkdir(parents=True)
    for name, data in files.items():
        fs.pipe_file(f"/abuse-{tmp_path.name}/t00/{name}", data)
        (local / name).write_bytes(data)
    limits = dict(max_image_pixels=10**8, max_capture_json_bytes=MiB)
    scratch = tmp_path / "scratch"
    remote = check_tile(StoreTile(fs, f"/abuse-{tmp_path.name}/t00", scratch), "t00", sorted(files), **limits)
    assert sorted(p.name for p in scratch.iterdir()) == ["lights.lp"]
    assert remote == check_tile(LocalTile(local), "t00", sorted(files), **limits)
    text = json.dumps(remote)
    assert "max_image_pixels" in text and "t00/image003.png" in text and "memory" not in text.lower()
    assert str(tmp_path) not in text


def test_a_job_that_fails_validation_names_the_files_relative_to_the_campaign(tmp_path):
    """The pixel checks run in the job: its error lists each problem with the tile's path, no server path."""
    from api.errors import tenant_message
    from pipeline.errors import CaptureError, Problem

    root = tmp_path / "srv" / "campaigns" / "c" / "capture"
    exc = CaptureError([Problem(root / "t00" / "image004.png", "cannot decode the image (the file is truncated)"),
                        Problem(root / "t01" / "lights.lp", f"image 'x.png' is listed but missing (looked for "
                                                            f"{root / 't01' / 'x.png'})", 3)])
    text = tenant_message(exc, root)
    assert text == ("capture set validation failed: t00/image004.png: cannot decode the image (the file is "
                    "truncated); t01/lights.lp:3: image 'x.png' is listed but missing (looked for t01/x.png)")
