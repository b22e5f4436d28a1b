"""The service under attack, second round (issue 32): state shared by every server on one database.

The two-server cases run two real server processes (``tests.api.helpers.serve``) on one database,
SQLite or the project's test PostgreSQL.
"""

from __future__ import annotations

import hashlib
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

from tests.api.helpers import ADMIN, PREFIX, TUS, serve_two, stop, tus_meta


@pytest.fixture
def servers(tmp_path, database_url):
    """``servers(**settings)``: two server processes on one database with these settings (as env)."""
    data = tmp_path / "data"
    data.mkdir()
    procs = []
    yield lambda **env: serve_two(data, database_url, procs, **env)
    stop(procs)


def test_a_patch_that_lost_its_lease_never_lands(servers):
    """Server 1 gets 300 kB and stalls past the lease; server 2 PATCHes from 0 with 600 kB (500 kB, a
    pause, 100 kB); meanwhile server 1 gets 100 kB more: 409. Server 2: 204, and the stored file is its
    body byte for byte (server 1's 100 kB used to land at offset 300000)."""
    import httpx

    a, b = servers(upload_lease_seconds="2")
    size = 600_000
    with httpx.Client(base_url=a, timeout=30) as http:
        key = http.post("/institutions", json={"name": "R"}, headers={"X-Admin-Key": ADMIN}).json()["api_key"]["key"]
        h = {"X-API-Key": key}
        cid = http.post("/campaigns", json={"name": "c", "tiles": [{"name": "t00"}]}, headers=h).json()["id"]
        r = http.post("/uploads", headers={**h, **TUS, "Upload-Length": str(size),
                                           "Upload-Metadata": tus_meta(campaign=cid, tile="t00", filename="big.tif")})
        path = r.headers["Location"].split(PREFIX, 1)[1]
    first, winner = b"1" * size, bytes(range(256)) * (size // 256) + bytes(size % 256)
    s1_stalled, s2_most, s1_done = threading.Event(), threading.Event(), threading.Event()
    codes: dict[str, int] = {}
    patch = {**h, **TUS, "Upload-Offset": "0", "Content-Type": "application/offset+octet-stream"}

    def one():
        def body():
            yield first[:300_000]
            s1_stalled.set()
            s2_most.wait(30)
            yield first[300_000:400_000]

        with httpx.Client(base_url=a, timeout=60) as http:
            codes["one"] = http.patch(path, content=body(), headers=patch).status_code
        s1_done.set()

    def two():
        def body():
            yield winner[:500_000]
            time.sleep(0.5)  # written by the server before server 1 resumes
            s2_most.set()
            s1_done.wait(30)
            yield winner[500_000:]

        s1_stalled.wait(30)
        time.sleep(2.8)  # server 1's lease (2 s) runs out
        with httpx.Client(base_url=b, timeout=60) as http:
            codes["two"] = http.patch(path, content=body(), headers=patch).status_code

    threads = [threading.Thread(target=f) for f in (one, two)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert codes == {"one": 409, "two": 204}, codes
    with httpx.Client(base_url=a, timeout=30, headers=h) as http:
        stored = http.get(f"/campaigns/{cid}/tiles/t00/files/big.tif").content
        listed = http.get(f"/campaigns/{cid}/tiles/t00/files").json()["data"]
    assert stored == winner, f"first difference at byte {next(i for i in range(size) if stored[i] != winner[i])}"
    assert listed[0]["sha256"] == hashlib.sha256(winner).hexdigest()


def _institution(url: str, name: str) -> dict[str, str]:
    import httpx

    r = httpx.post(f"{url}/institutions", json={"name": name}, headers={"X-Admin-Key": ADMIN}, timeout=30)
    assert r.status_code == 201, r.text
    return {"X-API-Key": r.json()["api_key"]["key"]}


def _at_once(urls: list[str], n: int, call) -> list[int]:
    """``call(client, i)`` ``n`` times from 20 concurrent clients, alternating the two servers; the codes."""
    import httpx

    clients = [httpx.Client(base_url=urls[i % 2], timeout=60) for i in range(20)]
    barrier = threading.Barrier(20)

    def run(worker: int) -> list[int]:
        barrier.wait()
        return [call(clients[worker], i).status_code for i in range(worker, n, 20)]

    try:
        with ThreadPoolExecutor(20) as pool:
            return sorted(c for codes in pool.map(run, range(20)) for c in codes)
    finally:
        for c in clients:
            c.close()


def test_limits_hold_exactly_across_two_servers_under_20_clients(servers, tmp_path):
    """Two servers configured for 60 requests a minute, 5 bad keys, 5 campaigns, 3 keys, 3 MB: the probe
    got 120 requests, 10 bad keys, 8 campaigns, 7 keys and 7.2 MB of tus reservations through, and
    three active jobs of one campaign. Now each limit holds exactly."""
    urls = servers(requests_per_minute="60", auth_failures="5", auth_lockout_seconds="600", max_campaigns="5",
                   max_keys="3", max_stored_bytes="3000000")
    rate = _institution(urls[0], "rate")
    assert _at_once(urls, 120, lambda c, i: c.get("/campaigns", headers=rate)) == [200] * 60 + [429] * 60

    quota = _institution(urls[1], "quota")
    codes = _at_once(urls, 8, lambda c, i: c.post("/campaigns", json={"name": f"c{i}", "tiles": [{"name": "t00"}]},
                                                  headers=quota))
    assert codes == [201] * 5 + [403] * 3
    codes = _at_once(urls, 7, lambda c, i: c.post("/institutions/me/keys", json={"name": f"k{i}"}, headers=quota))
    assert codes == [201] * 2 + [403] * 5  # the first key counts

    tus = _institution(urls[0], "tus")
    import httpx

    cid = httpx.post(f"{urls[0]}/campaigns", json={"name": "u", "tiles": [{"name": "t00"}]}, headers=tus).json()["id"]
    codes = _at_once(urls, 8, lambda c, i: c.post("/uploads", headers={
        **tus, **TUS, "Upload-Length": "900000", "Upload-Metadata": tus_meta(campaign=cid, tile="t00",
                                                                             filename=f"f{i}.tif")}))
    assert codes == [201] * 3 + [403] * 5

    from tests.api.helpers import capture_files, files_payload, lambert_capture

    jobs = _institution(urls[1], "jobs")
    cid = httpx.post(f"{urls[1]}/campaigns", json={"name": "j", "tiles": [{"name": "t00"}]}, headers=jobs).json()["id"]
    cap = capture_files(lambert_capture(tmp_path / "cap", n=8))
    assert httpx.post(f"{urls[1]}/campaigns/{cid}/tiles/t00/files", files=files_payload(cap), headers=jobs,
                      timeout=30).status_code == 201
    codes = _at_once(urls, 3, lambda c, i: c.post(f"/campaigns/{cid}/jobs", json={"export": False}, headers=jobs))
    assert codes == [202, 409, 409]

    bad = {"X-API-Key": "tsk_000000000000_guess"}  # last: it locks this address out
    assert _at_once(urls, 10, lambda c, i: c.get("/campaigns", headers=bad)) == [401] * 5 + [429] * 5
    assert httpx.get(f"{urls[1]}/campaigns", headers=rate, timeout=30).status_code == 429  # every server


def test_x_forwarded_for_from_an_untrusted_peer_is_ignored(servers):
    """Rotating X-Forwarded-For from loopback bypassed the lockout, and could lock out any chosen
    address for valid keys: without trusted_proxies the peer's address counts."""
    import httpx

    a, _ = servers(auth_failures="3")
    h = _institution(a, "A")
    for i in range(3):
        r = httpx.get(f"{a}/campaigns", headers={"X-API-Key": "tsk_000000000000_guess", "X-Forwarded-For": f"10.0.0.{i}"})
        assert r.status_code == 401
    r = httpx.get(f"{a}/campaigns", headers={**h, "X-Forwarded-For": "10.9.9.9"})
    assert r.status_code == 429, r.text


def _ready_campaign(url: str, tmp_path, name: str = "A"):
    import httpx

    from tests.api.helpers import capture_files, files_payload, lambert_capture

    h = _institution(url, name)
    cid = httpx.post(f"{url}/campaigns", json={"name": "c", "tiles": [{"name": "t00"}]}, headers=h).json()["id"]
    cap = capture_files(lambert_capture(tmp_path / f"cap-{name}", n=8))
    assert httpx.post(f"{url}/campaigns/{cid}/tiles/t00/files", files=files_payload(cap), headers=h,
                      timeout=30).status_code == 201
    return h, cid, cap


def _raw_request(url: str, head: str, body: bytes) -> socket.socket:
    """Open a connection to the server of ``url`` and send ``head`` (request line and headers) and
    ``body``; the caller sends the rest and reads the answer."""
    host, port = url.split("//", 1)[1].split("/", 1)[0].split(":")
    sock = socket.create_connection((host, int(port)), timeout=30)
    sock.sendall(head.encode() + body)
    return sock


def _status(sock: socket.socket) -> int:
    data = b""
    while b"\r\n" not in data:
        got = sock.recv(4096)
        if not got:
            return 0
        data += got
    return int(data.split(b" ", 2)[1])


def test_an_upload_in_flight_when_a_job_is_submitted_does_not_land(servers, tmp_path):
    """A slow multipart upload replacing lights.lp is started, a job is submitted on the other server
    (202), then the upload finishes: 409, and the tile keeps the .lp the job checked (the upload
    used to land, 201)."""
    import httpx

    a, b = servers()
    h, cid, cap = _ready_campaign(a, tmp_path)
    boundary = "tesseraboundary"
    part = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"files\"; filename=\"lights.lp\"\r\n"
            "Content-Type: application/octet-stream\r\n\r\n").encode() + b"8\n" + b"x" * 1000
    rest = f"\r\n--{boundary}--\r\n".encode()
    head = (f"POST {PREFIX}/campaigns/{cid}/tiles/t00/files HTTP/1.1\r\nHost: x\r\nX-API-Key: {h['X-API-Key']}\r\n"
            f"Content-Type: multipart/form-data; boundary={boundary}\r\nContent-Length: {len(part) + len(rest)}\r\n\r\n")
    sock = _raw_request(a, head, part)
    time.sleep(0.5)
    r = httpx.post(f"{b}/campaigns/{cid}/jobs", json={"export": False}, headers=h, timeout=30)
    assert r.status_code == 202, r.text
    sock.sendall(rest)
    assert _status(sock) == 409
    sock.close()
    got = httpx.get(f"{b}/campaigns/{cid}/tiles/t00/files/lights.lp", headers=h, timeout=30).content
    assert got == cap["lights.lp"]


def test_a_tus_patch_whose_body_stops_is_dropped_at_the_timeout(servers, tmp_path):
    """A PATCH that sends 2 bytes of 10 and stalls: 408 within header_timeout_seconds (1 s); it held
    its connection for over 100 s."""
    import httpx

    a, _ = servers(header_timeout_seconds="1")
    h = _institution(a, "A")
    cid = httpx.post(f"{a}/campaigns", json={"name": "c", "tiles": [{"name": "t00"}]}, headers=h).json()["id"]
    loc = httpx.post(f"{a}/uploads", headers={**h, **TUS, "Upload-Length": "10", "Upload-Metadata": tus_meta(
        campaign=cid, tile="t00", filename="x.tif")}).headers["Location"]
    path = loc.split("//", 1)[1].split("/", 1)[1]
    head = (f"PATCH /{path} HTTP/1.1\r\nHost: x\r\nX-API-Key: {h['X-API-Key']}\r\nTus-Resumable: 1.0.0\r\n"
            "Upload-Offset: 0\r\nContent-Type: application/offset+octet-stream\r\nContent-Length: 10\r\n\r\n")
    t0 = time.monotonic()
    sock = _raw_request(a, head, b"01")
    code = _status(sock)
    sock.close()
    assert code in (408, 0) and time.monotonic() - t0 < 4, (code, time.monotonic() - t0)


# ---------------------------------------------------------------- 11: trickled bodies, open uploads per key


def _trickle(url: str, head: str, body: bytes, *, piece: int, every: float):
    """Send ``head`` then ``body`` ``piece`` bytes every ``every`` seconds (a thread) while waiting for
    the answer: (status, seconds until it came, bytes sent by then)."""
    sock = _raw_request(url, head, b"")
    sent, stop = [0], threading.Event()

    def feed():
        while sent[0] < len(body) and not stop.wait(every):
            try:
                sock.sendall(body[sent[0]:sent[0] + piece])
            except OSError:  # the server closed the connection
                return
            sent[0] += piece

    feeder = threading.Thread(target=feed, daemon=True)
    t0 = time.monotonic()
    feeder.start()
    sock.settimeout(15)
    try:
        code = _status(sock)
    except TimeoutError:
        code = 0
    seconds = time.monotonic() - t0
    stop.set()
    feeder.join(5)
    sock.close()
    return code, seconds, sent[0]


def test_a_tus_patch_trickled_below_the_minimum_rate_is_cut_and_its_upload_stays_consistent(servers):
    """A PATCH trickling 100 bytes every 0.3 s (333 bytes/s, never a gap of header_timeout_seconds) was
    read for as long as it trickled. With min_body_rate 1000 over 1.5 s: 408 within 3 s, the bytes that
    came are kept (HEAD), and the upload, continued from there, is the whole file byte for byte."""
    import httpx

    a, b = servers(min_body_rate="1000", body_rate_window_seconds="1.5")
    h = _institution(a, "A")
    cid = httpx.post(f"{a}/campaigns", json={"name": "c", "tiles": [{"name": "t00"}]}, headers=h).json()["id"]
    body = bytes(range(256)) * 80
    loc = httpx.post(f"{a}/uploads", headers={**h, **TUS, "Upload-Length": str(len(body)), "Upload-Metadata": tus_meta(
        campaign=cid, tile="t00", filename="x.tif")}).headers["Location"]
    path = loc.split(PREFIX, 1)[1]
    head = (f"PATCH {PREFIX}{path} HTTP/1.1\r\nHost: x\r\nX-API-Key: {h['X-API-Key']}\r\nTus-Resumable: 1.0.0\r\n"
            f"Upload-Offset: 0\r\nContent-Type: application/offset+octet-stream\r\nContent-Length: {len(body)}\r\n\r\n")
    code, seconds, sent = _trickle(a, head, body, piece=100, every=0.3)
    assert code == 408 and seconds < 3, (code, seconds)
    offset = int(httpx.head(f"{b}{path}", headers={**h, **TUS}).headers["Upload-Offset"])
    assert 0 < offset <= sent, (offset, sent)
    r = httpx.patch(f"{b}{path}", content=body[offset:], headers={
        **h, **TUS, "Upload-Offset": str(offset), "Content-Type": "application/offset+octet-stream"})
    assert r.status_code == 204, r.text
    assert httpx.get(f"{a}/campaigns/{cid}/tiles/t00/files/x.tif", headers=h).content == body


def test_a_file_upload_trickled_below_the_minimum_rate_is_cut(servers):
    """The same trickle as a multipart upload: 408 within 3 s, nothing stored."""
    import httpx

    a, _ = servers(min_body_rate="1000", body_rate_window_seconds="1.5")
    h = _institution(a, "A")
    cid = httpx.post(f"{a}/campaigns", json={"name": "c", "tiles": [{"name": "t00"}]}, headers=h).json()["id"]
    boundary = "tesseraboundary"
    body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"files\"; filename=\"x.tif\"\r\n"
            "Content-Type: application/octet-stream\r\n\r\n").encode() + b"x" * 20000 + f"\r\n--{boundary}--\r\n".encode()
    head = (f"POST {PREFIX}/campaigns/{cid}/tiles/t00/files HTTP/1.1\r\nHost: x\r\nX-API-Key: {h['X-API-Key']}\r\n"
            f"Content-Type: multipart/form-data; boundary={boundary}\r\nContent-Length: {len(body)}\r\n\r\n")
    code, seconds, _ = _trickle(a, head, body, piece=100, every=0.3)
    assert code == 408 and seconds < 3, (code, seconds)
    assert httpx.get(f"{a}/campaigns/{cid}/tiles/t00/files", headers=h).json()["data"] == []


def test_open_uploads_are_capped_per_key_exactly_across_two_servers(servers):
    """max_open_uploads 3 was a cap of the institution: one key's uploads refused every other key's.
    Now each key has its own 3, exactly, under 20 concurrent clients on two servers."""
    import httpx

    urls = servers(max_open_uploads="3")
    first = _institution(urls[0], "K")
    r = httpx.post(f"{urls[1]}/institutions/me/keys", json={"name": "second"}, headers=first)
    assert r.status_code == 201, r.text
    second = {"X-API-Key": r.json()["key"]}
    cid = httpx.post(f"{urls[0]}/campaigns", json={"name": "u", "tiles": [{"name": "t00"}]}, headers=first).json()["id"]

    def create(h, tag):
        return lambda c, i: c.post("/uploads", headers={**h, **TUS, "Upload-Length": "0", "Upload-Metadata": tus_meta(
            campaign=cid, tile="t00", filename=f"{tag}{i}.tif")})

    assert _at_once(urls, 8, create(first, "a")) == [201] * 3 + [403] * 5
    assert _at_once(urls, 8, create(second, "b")) == [201] * 3 + [403] * 5
    with httpx.Client(base_url=urls[1]) as c:
        r = create(first, "c")(c, 0)
    assert r.status_code == 403 and "this API key has 3 incomplete uploads" in r.json()["detail"], r.text
