"""The service under attack, second round (issue 32): state shared by every server on one database.

The two-server cases run two real server processes (``tests.api.helpers.serve``) on one database,
SQLite or the project's test PostgreSQL.
"""

from __future__ import annotations

import hashlib
import subprocess
import threading
import time

import pytest

from tests.api.helpers import ADMIN, PREFIX, TUS, free_port, serve, tus_meta


@pytest.fixture
def lease_servers(tmp_path, database_url):
    """Two servers on one database with a 2 s tus lease."""
    data = tmp_path / "data"
    data.mkdir()
    procs, urls = [], []
    try:
        for _ in range(2):
            port = free_port()
            procs.append(serve(data, database_url, port, upload_lease_seconds="2"))
            urls.append(f"http://127.0.0.1:{port}{PREFIX}")
        yield urls
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()


def test_a_patch_that_lost_its_lease_never_lands(lease_servers):
    """Server 1 gets 300 kB and stalls past the lease; server 2 PATCHes from 0 with 600 kB (500 kB, a
    pause, 100 kB); meanwhile server 1 gets 100 kB more: 409. Server 2: 204, and the stored file is its
    body byte for byte (server 1's 100 kB used to land at offset 300000)."""
    import httpx

    a, b = lease_servers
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
