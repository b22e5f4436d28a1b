"""Hand-over: a session's set goes into the service (run here on loopback, uvicorn in a thread) as
one tus upload whose connection is cut in the middle by a proxy, and resumed."""

from __future__ import annotations

import hashlib
import socket
import threading
import time

import httpx
import pytest
import uvicorn

from api.main import create_app
from api.settings import Settings
from tests.api.helpers import ADMIN, PREFIX, free_port, wait_for


class CuttingProxy:
    """A loopback TCP proxy that drops the connection once, after ``cut_at`` request bytes of a PATCH.

    Counts the connections it saw and the body bytes the server received before the cut.
    """

    def __init__(self, upstream: int, cut_at: int, port: int):
        self.upstream, self.cut_at = upstream, cut_at
        self.port = port
        self.cuts = 0
        self.patches = 0
        self.offsets: list[int] = []  # Upload-Offset of each PATCH
        self.sock = socket.create_server(("127.0.0.1", self.port))
        self.sock.settimeout(0.2)
        self.stop = False
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        while not self.stop:
            try:
                client, _ = self.sock.accept()
            except TimeoutError:
                continue
            threading.Thread(target=self._pipe, args=(client,), daemon=True).start()

    def _pipe(self, client):
        server = socket.create_connection(("127.0.0.1", self.upstream))

        def back():
            try:
                while data := server.recv(65536):
                    client.sendall(data)
            except OSError:
                pass
            finally:
                client.close()

        threading.Thread(target=back, daemon=True).start()
        sent, cut_here = 0, False
        try:
            while data := client.recv(65536):
                if data.startswith(b"PATCH "):
                    self.patches += 1
                    head = data.split(b"\r\n\r\n", 1)[0].decode("latin-1").lower()
                    self.offsets += [int(h.split(":")[1]) for h in head.split("\r\n") if h.startswith("upload-offset:")]
                    cut_here = self.cuts == 0
                    sent = 0
                if cut_here:
                    room = self.cut_at - sent
                    if len(data) >= room:
                        server.sendall(data[:room])
                        self.cuts += 1
                        time.sleep(0.3)
                        raise ConnectionAbortedError
                    sent += len(data)
                server.sendall(data)
        except OSError:
            pass
        finally:
            for s in (server, client):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()

    def close(self):
        self.stop = True
        self.thread.join(2)
        self.sock.close()


@pytest.fixture
def service(tmp_path):
    """(server port, key, campaign, proxy port): the service's public URL is its proxy's, as behind any
    reverse proxy, so that the upload Locations it hands out lead through the proxy too."""
    proxy_port = free_port()
    settings = Settings(data_dir=tmp_path / "data", run_jobs=False, admin_key=ADMIN,
                        public_url=f"http://127.0.0.1:{proxy_port}")
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_for(lambda: server.started, 30, what="uvicorn to start")
    url = f"http://127.0.0.1:{port}"
    key = httpx.post(url + PREFIX + "/institutions", json={"name": "Ravenna"},
                     headers={"X-Admin-Key": ADMIN}).json()["api_key"]["key"]
    cid = httpx.post(url + PREFIX + "/campaigns", json={"name": "San Vitale", "tiles": [{"name": "t00"}]},
                     headers={"X-API-Key": key}).json()["id"]
    yield port, key, cid, proxy_port
    server.should_exit = True
    thread.join(30)


def tile_files(port, key, cid) -> dict[str, str]:
    r = httpx.get(f"http://127.0.0.1:{port}{PREFIX}/campaigns/{cid}/tiles/t00/files", headers={"X-API-Key": key})
    return {f["name"]: f["sha256"] for f in r.json()["data"]}


def test_acquire_upload_resumes_a_cut_upload(tmp_path, service, run_cli, monkeypatch):
    port, key, cid, proxy_port = service
    from workers.acquire.upload import pack_set

    monkeypatch.chdir(tmp_path)
    sim = ["--simulate", "mosaic", "--set", "size=[40,56]", "--set", "lights.dome=flash-18", "--dome", "d.toml"]
    # the set's zip is known once the session is done: take the session first, then send it
    code, out, err = run_cli("acquire", "dome", *sim, "--out", "set")
    assert code == 0, err
    size = pack_set(tmp_path / "set", tmp_path / "probe.zip").stat().st_size
    proxy = CuttingProxy(port, cut_at=int(size * 0.4), port=proxy_port)
    try:
        url = f"http://127.0.0.1:{proxy.port}{PREFIX}/campaigns/{cid}/tiles/t00"
        # run again on the finished set: nothing to take, the set is handed over
        code, out, err = run_cli("acquire", "dome", *sim, "--out", "set", "--upload", url, "--api-key", key)
        assert code == 0, err
        assert f"uploaded set ({size} bytes" in out
    finally:
        proxy.close()
    assert proxy.cuts == 1 and proxy.patches >= 2, (proxy.cuts, proxy.patches, proxy.offsets, size, out)  # cut once in the middle, then resumed from HEAD
    assert proxy.offsets[0] == 0 and 0 < proxy.offsets[-1] < size * 0.4  # the bytes before the cut were kept
    sent = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in (tmp_path / "set").iterdir()
            if p.name != "acquisition.json"}
    assert tile_files(port, key, cid) == sent
    assert not (tmp_path / "set.upload").exists()  # the upload's own state is gone once it completed


def test_upload_refused_by_the_service_is_one_line(tmp_path, service):
    port, key, cid, _ = service
    from tests.api.helpers import lambert_capture
    from workers.acquire.upload import UploadError, upload_set

    cap = lambert_capture(tmp_path / "cap")
    with pytest.raises(UploadError, match=r"the service refused the set \(404: .*nosuch"):
        upload_set(cap, f"http://127.0.0.1:{port}{PREFIX}/campaigns/{cid}/tiles/nosuch", api_key=key, retry_delay=0)
    with pytest.raises(UploadError, match=r"failed after 2 attempts .*run the same command again to resume"):
        upload_set(cap, f"http://127.0.0.1:{free_port()}{PREFIX}/campaigns/{cid}/tiles/t00", api_key=key,
                   retries=1, retry_delay=0)
