"""End to end through HTTP only, against a live uvicorn server, with SQLite and with PostgreSQL.

Institution + key -> campaign -> a simulated two-tile campaign uploaded (t00 as many files, t01 as a
zip through tus, cut mid-transfer by closing the socket and resumed from HEAD) -> job -> poll ->
IIIF info + tile + manifest -> viewer page (by key and by signed link) -> export zip.
The job is the real ``workers.campaign.run.run_campaign`` on 96 x 96 tiles with 16 lights.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import socket
import threading
import time
import zipfile
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
import uvicorn

from api.main import create_app
from api.settings import Settings
from tests.api.helpers import ADMIN, PREFIX, free_port, sha256, wait_for, zip_bytes

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def campaign_dir(tmp_path_factory) -> Path:
    """SIM's ceiling preset shrunk to a 1 x 2 campaign of 96 x 96 tiles, 16 lights."""
    pytest.importorskip("workers.campaign.run")
    from pipeline.simulate import render
    from pipeline.simulate.scene import load_scene
    from pipeline.simulate.writer import write_simulation

    scene = load_scene("ceiling", {"campaign": {"tiles": [1, 2], "tile_size": [96, 96], "overlap": 0.3,
                                                "sphere_radius": 10.0}, "lights": {"count": 16}})
    return write_simulation(render(scene), tmp_path_factory.mktemp("sim") / "campaign")


PUBLICATION = {"rights": "http://creativecommons.org/licenses/by/4.0/",
               "required_statement": {"label": "Attribution", "value": "Photo: the imaging team"},
               "provider": {"label": "Museo del Duomo", "homepage": "https://example.org/museo"}}


def tile_files(campaign_dir: Path, name: str) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((campaign_dir / name).iterdir()) if p.is_file()}


class LiveServer:
    """uvicorn serving ``create_app(settings)`` on a free loopback port, in a thread."""

    def __init__(self, settings: Settings):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        config = uvicorn.Config(create_app(settings), host="127.0.0.1", port=self.port, log_level="warning",
                                timeout_graceful_shutdown=10)
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self):
        self.thread.start()
        wait_for(lambda: self.server.started, 30, what="uvicorn to start")

        def jobs_running():
            health = httpx.get(self.url + PREFIX + "/health", timeout=5).json()
            assert "jobs_error" not in health, health
            return health["jobs"] == "running"

        wait_for(jobs_running, 60, 0.2, "the job runner (dask) to start")
        return self

    def __exit__(self, *exc):
        self.server.should_exit = True
        self.thread.join(60)


def cut_patch(port: int, path: str, key: str, data: bytes, send: int) -> None:
    """A PATCH whose connection dies after ``send`` of ``len(data)`` body bytes (a cut upload)."""
    head = (f"PATCH {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nX-API-Key: {key}\r\nTus-Resumable: 1.0.0\r\n"
            f"Upload-Offset: 0\r\nContent-Type: application/offset+octet-stream\r\n"
            f"Content-Length: {len(data)}\r\n\r\n").encode()
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.sendall(head + data[:send])
        time.sleep(0.3)
        s.shutdown(socket.SHUT_RDWR)


def meta(**kv: str) -> str:
    return ",".join(f"{k} {base64.b64encode(v.encode()).decode()}" for k, v in kv.items())


def run_through_http(url: str, port: int, campaign_dir: Path) -> str:
    """The whole flow; returns a signed viewer link of the finished result."""
    doc = json.loads((campaign_dir / "campaign.json").read_text())
    with httpx.Client(base_url=url + PREFIX, timeout=60) as http:
        assert http.get("/health").json()["status"] == "ok"
        r = http.post("/institutions", json={"name": "Soprintendenza"}, headers={"X-Admin-Key": ADMIN})
        assert r.status_code == 201, r.text
        key = r.json()["api_key"]["key"]
        h = {"X-API-Key": key}
        tiles = [{"name": t["name"], **({"position": t["position"]} if t.get("position") else {})}
                 for t in doc["tiles"]]
        assert [t["name"] for t in tiles] == ["t00", "t01"]
        c = http.post("/campaigns", json={"name": doc["name"], "capture_type": doc.get("capture_type", "free-hand"),
                                          "tiles": tiles}, headers=h)
        assert c.status_code == 201, c.text
        cid = c.json()["id"]
        # the publication metadata the exports state: set with the campaign, changed later
        bad = http.patch(f"/campaigns/{cid}", json={"iiif": {"rights": "not a URL"}}, headers=h)
        assert bad.status_code == 422 and "rights" in bad.text
        r = http.patch(f"/campaigns/{cid}", json={"iiif": PUBLICATION}, headers=h)
        assert r.status_code == 200 and r.json()["iiif"]["provider"]["label"] == "Museo del Duomo"

        # t00: many files in one multipart request, with checksums
        t00 = tile_files(campaign_dir, "t00")
        r = http.post(f"/campaigns/{cid}/tiles/t00/files", headers=h,
                      files=[("files", (n, d)) for n, d in t00.items()],
                      data={"checksums": json.dumps({n: sha256(d) for n, d in t00.items()})})
        assert r.status_code == 201, r.text
        assert r.json()["count"] == len(t00)

        # t01: one zip through tus, cut after 40 % and resumed
        t01 = tile_files(campaign_dir, "t01")
        archive = zip_bytes(t01)
        r = http.post("/uploads", headers={**h, "Tus-Resumable": "1.0.0", "Upload-Length": str(len(archive)),
                                           "Upload-Metadata": meta(campaign=cid, tile="t01", filename="t01.zip",
                                                                   archive="1", sha256=sha256(archive))})
        assert r.status_code == 201, r.text
        loc = r.headers["Location"]
        sent = int(len(archive) * 0.4)
        assert loc.startswith(url + PREFIX + "/uploads/")
        cut_patch(port, loc.removeprefix(url), key, archive, sent)
        def server_offset() -> int:
            head = http.head(loc, headers={**h, "Tus-Resumable": "1.0.0"})
            assert head.status_code == 200, (head.status_code, head.headers)
            return int(head.headers["Upload-Offset"])

        offset = wait_for(lambda: server_offset() == sent and sent, 20,
                          what="the server to keep the bytes before the cut")
        assert offset == sent  # nothing lost, nothing invented
        assert http.get(f"/campaigns/{cid}/tiles/t01/files", headers=h).json()["count"] == 0
        rest = archive[offset:]
        r = http.patch(loc, content=rest, headers={
            **h, "Tus-Resumable": "1.0.0", "Upload-Offset": str(offset),
            "Content-Type": "application/offset+octet-stream",
            "Upload-Checksum": "sha1 " + base64.b64encode(hashlib.sha1(rest).digest()).decode()})
        assert r.status_code == 204, r.text
        assert int(r.headers["Upload-Offset"]) == len(archive)
        listed = {f["name"]: f["sha256"] for f in http.get(f"/campaigns/{cid}/tiles/t01/files", headers=h).json()["data"]}
        assert listed == {n: sha256(d) for n, d in t01.items()}

        # submit and poll
        r = http.post(f"/campaigns/{cid}/jobs", json={"params": {"calibrate_lights": False}}, headers=h)
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        fractions = []

        def done():
            j = http.get(f"/jobs/{job_id}", headers=h).json()
            fractions.append(j["progress"])
            return j["status"] in ("succeeded", "failed", "cancelled") and j

        job = wait_for(done, 300, 0.3, "the job to finish")
        logs = http.get(f"/jobs/{job_id}/logs", headers=h).json()["data"]
        assert job["status"] == "succeeded", (job, [e["message"] for e in logs][-5:])
        assert job["progress"] == 1.0 and fractions == sorted(fractions)
        assert any(s.startswith("fit t01") for s in job["steps_done"]) and "export" in job["steps_done"]

        # result, IIIF, manifest
        res = http.get(f"/results/{job_id}", headers=h).json()
        ids = {layer["id"]: layer for layer in res["layers"]}
        assert {"colour", "normals", "mean", "classes", "coeff_0", "coeff_1"} <= set(ids)
        assert res["width"] > 96 and res["height"] >= 96  # two tiles side by side, stitched
        info = http.get(ids["colour"]["info_url"], headers=h)
        assert info.status_code == 200 and info.json()["type"] == "ImageService3"
        assert (info.json()["width"], info.json()["height"]) == (res["width"], res["height"])
        tile = http.get(f"/results/{job_id}/iiif/colour/0,0,64,64/64,/0/default.jpg", headers=h)
        assert tile.status_code == 200 and tile.headers["content-type"] == "image/jpeg"
        img = cv2.imdecode(np.frombuffer(tile.content, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (64, 64, 3) and img.std() > 1.0  # a picture, not a blank
        full = http.get(f"/results/{job_id}/iiif/normals/full/max/0/default.png", headers=h)
        img = cv2.imdecode(np.frombuffer(full.content, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (res["height"], res["width"], 3)
        # flat-ish surface: normals point to the camera, blue (z) channel high on average
        assert img[..., 0].mean() > 180
        # IIIF errors are clear 4xx
        iiif = f"/results/{job_id}/iiif"
        r = http.get(f"{iiif}/colour/0,0,64,64/128,/0/default.jpg", headers=h)
        assert r.status_code == 400 and "prefix ^ to upscale" in r.json()["detail"]
        assert http.get(f"{iiif}/colour/0,0,64,64/^128,/0/default.jpg", headers=h).status_code == 200
        r = http.get(f"{iiif}/colour/99999,0,10,10/max/0/default.jpg", headers=h)
        assert r.status_code == 400 and "outside" in r.json()["detail"]
        r = http.get(f"{iiif}/colour/full/max/45/default.jpg", headers=h)
        assert r.status_code == 400 and "rotation" in r.json()["detail"]
        r = http.get(f"{iiif}/nosuch/info.json", headers=h)
        assert r.status_code == 404 and "nosuch" in r.json()["detail"]
        rot = http.get(f"{iiif}/mean/0,0,64,32/max/90/gray.png", headers=h)
        img = cv2.imdecode(np.frombuffer(rot.content, np.uint8), cv2.IMREAD_UNCHANGED)
        assert img.shape == (64, 32)  # rotated by 90: rows and columns swap
        m = http.get(f"/results/{job_id}/manifest.json", headers=h).json()
        assert m["type"] == "Manifest" and m["items"][0]["width"] == res["width"]
        assert m["rights"] == PUBLICATION["rights"] and m["provider"][0]["label"] == {"en": ["Museo del Duomo"]}
        assert m["requiredStatement"]["value"] == {"en": ["Photo: the imaging team"]}
        bodies = m["items"][0]["items"][0]["items"][0]["body"]["items"]
        service = bodies[0]["service"][0]["id"]
        assert http.get(service + "/info.json", headers=h).status_code == 200

        # viewer: with the key, and in a browser through a signed link (cookie for its own requests)
        for sneaky in ("..%2F..%2F..%2F..%2Fsecret-key", "%2e%2e/%2e%2e/%2e%2e/%2e%2e/tessera.db"):
            r = http.get(f"/results/{job_id}/viewer/{sneaky}", headers=h)
            assert r.status_code == 404, (sneaky, r.status_code)
        page = http.get(f"/results/{job_id}/viewer/", headers=h)
        assert page.status_code == 200 and "viewer.js" in page.text
        link = http.post(f"/results/{job_id}/viewer-token", headers=h).json()["url"]
        with httpx.Client(timeout=30) as browser:
            page = browser.get(link)
            assert page.status_code == 200 and "viewer.js" in page.text
            erti = browser.get(f"{url}{PREFIX}/results/{job_id}/viewer/erti.json")
            assert erti.status_code == 200 and erti.json()["format"] == "tessera-erti/1"
            # the job's default basis: the campaign's one learnt basis, which the viewer relights with
            assert erti.json()["rbf"]["planes"] == 9 and len(erti.json()["rbf"]["lights"]) % 3 == 0
            # the static export's IIIF ids: under the request's own base, as the service serves it
            here = f"{url}{PREFIX}/results/{job_id}/viewer/"
            static = browser.get(f"{here}manifest.json").json()
            assert static["id"] == f"{here}manifest.json" and static["items"][0]["id"] == f"{here}canvas/1"
            assert static["rights"] == PUBLICATION["rights"] and static["provider"] == m["provider"]
            info = browser.get(f"{here}iiif/colour/info.json").json()
            assert info["id"] == f"{here}iiif/colour"
            assert browser.get(f"{url}{PREFIX}/results/{job_id}").status_code == 401  # only the viewer

        # the static export as a download
        z = http.get(f"/results/{job_id}/export", headers=h)
        assert z.status_code == 200
        names = zipfile.ZipFile(io.BytesIO(z.content)).namelist()
        assert "export/manifest.json" in names and "export/index.html" in names
        assert any(n.startswith("export/iiif/colour/") for n in names)
        return http.post(f"/results/{job_id}/viewer-token", headers=h).json()["url"]


def _settings(tmp_path, url: str | None, processes: bool) -> Settings:
    return Settings(data_dir=tmp_path / "data", database_url=url, admin_key=ADMIN, cluster_workers=2,
                    cluster_processes=processes, job_poll_seconds=0.2)


@pytest.fixture(scope="module")
def sqlite_service(tmp_path_factory, campaign_dir):
    """A live service on SQLite that has been through the whole flow: (server, viewer link)."""
    with LiveServer(_settings(tmp_path_factory.mktemp("e2e"), None, processes=False)) as server:
        yield server, run_through_http(server.url, server.port, campaign_dir)


def test_end_to_end_sqlite(sqlite_service):
    server, link = sqlite_service
    assert link.startswith(server.url) and "token=" in link


@pytest.mark.browser
def test_viewer_link_opens_in_a_browser(sqlite_service):
    """The signed link, in headless Chromium: the WebGL viewer starts and draws the stitched result."""
    from workers.bench.viewer import CHROMIUM, CHROMIUM_ARGS, open_viewer

    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: run `bash deploy/setup-browser.sh` (make test does) first")
    from playwright.sync_api import sync_playwright

    _, link = sqlite_service
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": 400, "height": 300})
            failed = []
            page.on("response", lambda r: failed.append(f"{r.status} {r.url}") if r.status >= 400 else None)
            open_viewer(page, link)  # raises with the page's error if it does not start
            shot = cv2.imdecode(np.frombuffer(page.locator("#view").screenshot(), np.uint8), cv2.IMREAD_COLOR)
            assert failed == []  # every file the viewer asked for came through the cookie
            assert shot.std() > 5.0  # it drew the mosaic, not a blank canvas
        finally:
            browser.close()


@pytest.mark.postgres
def test_end_to_end_postgres(tmp_path, campaign_dir, pg_database):
    with LiveServer(_settings(tmp_path, pg_database, processes=False)) as server:
        run_through_http(server.url, server.port, campaign_dir)


def test_serve_demo_flow_prints_a_working_viewer_link(sqlite_service):
    """What ``tessera serve --demo`` runs once the service is up: its link opens the viewer."""
    from api.demo import run_demo

    server, _ = sqlite_service
    link = run_demo(server.url, ADMIN, timeout=300, tile_size=96)
    assert link.startswith(server.url + PREFIX + "/results/") and "/viewer/?token=" in link
    page = httpx.get(link, timeout=30)
    assert page.status_code == 200 and "viewer.js" in page.text
