"""Security through HTTP: keys, isolation between institutions on every route, upload checks."""

from __future__ import annotations

import base64
import io
import os
import re
import tarfile

import pytest

from tests.api.helpers import (
    ADMIN,
    PREFIX,
    capture_files,
    files_payload,
    lambert_capture,
    new_institution,
    zip_bytes,
)

TUS = {"Tus-Resumable": "1.0.0"}


def _meta(**kv: str) -> str:
    return ",".join(f"{k} {base64.b64encode(v.encode()).decode()}" for k, v in kv.items())


@pytest.fixture
def world(client, tmp_path):
    """Institution A with a campaign, a tile with a valid capture set, an upload and a queued job."""
    a = new_institution(client, "A")
    b = new_institution(client, "B")
    cap = capture_files(lambert_capture(tmp_path / "cap"))
    c = client.post(f"{PREFIX}/campaigns", json={"name": "ceiling", "tiles": [{"name": "t00"}]}, headers=a).json()
    r = client.post(f"{PREFIX}/campaigns/{c['id']}/tiles/t00/files", files=files_payload(cap), headers=a)
    assert r.status_code == 201, r.text
    job = client.post(f"{PREFIX}/campaigns/{c['id']}/jobs", json={"params": {}}, headers=a)
    assert job.status_code == 202, job.text
    client.post(f"{PREFIX}/campaigns", json={"name": "other", "tiles": [{"name": "t01"}]}, headers=a)
    c2 = client.get(f"{PREFIX}/campaigns", headers=a).json()["data"][1]
    up = client.post(f"{PREFIX}/uploads", headers={**a, **TUS, "Upload-Length": "10",
                                                   "Upload-Metadata": _meta(campaign=c2["id"], tile="t01",
                                                                            filename="x.png")})
    assert up.status_code == 201, up.text
    key_id = client.get(f"{PREFIX}/institutions/me/keys", headers=a).json()["data"][0]["id"]
    return {"a": a, "b": b, "campaign": c["id"], "campaign2": c2["id"], "tile": "t00", "file": next(iter(cap)),
            "job": job.json()["id"], "upload": up.headers["Location"].rsplit("/", 1)[1], "key": key_id}


def _requests(w):
    """One request per route that names a resource, with A's identifiers."""
    c, t, f, j, u, k = w["campaign"], w["tile"], w["file"], w["job"], w["upload"], w["key"]
    patch = {"headers": {**TUS, "Upload-Offset": "0", "Content-Type": "application/offset+octet-stream"},
             "content": b"0123456789"}
    return {
        ("DELETE", "/institutions/me/keys/{key_id}"): (f"/institutions/me/keys/{k}", {}),
        ("GET", "/campaigns/{campaign_id}"): (f"/campaigns/{c}", {}),
        ("DELETE", "/campaigns/{campaign_id}"): (f"/campaigns/{c}", {}),
        ("PATCH", "/campaigns/{campaign_id}"): (f"/campaigns/{c}", {"json": {"iiif": {"rights": None}}}),
        ("POST", "/campaigns/{campaign_id}/tiles"): (f"/campaigns/{c}/tiles", {"json": {"name": "t9"}}),
        ("GET", "/campaigns/{campaign_id}/tiles"): (f"/campaigns/{c}/tiles", {}),
        ("GET", "/campaigns/{campaign_id}/tiles/{tile}"): (f"/campaigns/{c}/tiles/{t}", {}),
        ("DELETE", "/campaigns/{campaign_id}/tiles/{tile}"): (f"/campaigns/{c}/tiles/{t}", {}),
        ("POST", "/campaigns/{campaign_id}/tiles/{tile}/files"): (
            f"/campaigns/{c}/tiles/{t}/files", {"files": [("files", ("n.png", b"x"))]}),
        ("POST", "/campaigns/{campaign_id}/tiles/{tile}/archive"): (
            f"/campaigns/{c}/tiles/{t}/archive", {"files": [("archive", ("a.zip", zip_bytes({"n.png": b"x"})))]}),
        ("GET", "/campaigns/{campaign_id}/tiles/{tile}/files"): (f"/campaigns/{c}/tiles/{t}/files", {}),
        ("GET", "/campaigns/{campaign_id}/tiles/{tile}/files/{name}"): (f"/campaigns/{c}/tiles/{t}/files/{f}", {}),
        ("DELETE", "/campaigns/{campaign_id}/tiles/{tile}/files/{name}"): (
            f"/campaigns/{c}/tiles/{t}/files/{f}", {}),
        ("POST", "/campaigns/{campaign_id}/jobs"): (f"/campaigns/{c}/jobs", {"json": {"params": {}}}),
        ("HEAD", "/uploads/{upload_id}"): (f"/uploads/{u}", {}),
        ("PATCH", "/uploads/{upload_id}"): (f"/uploads/{u}", patch),
        ("DELETE", "/uploads/{upload_id}"): (f"/uploads/{u}", {"headers": TUS}),
        ("GET", "/jobs/{job_id}"): (f"/jobs/{j}", {}),
        ("POST", "/jobs/{job_id}/cancel"): (f"/jobs/{j}/cancel", {}),
        ("GET", "/jobs/{job_id}/logs"): (f"/jobs/{j}/logs", {}),
        ("GET", "/results/{job_id}"): (f"/results/{j}", {}),
        ("GET", "/results/{job_id}/export"): (f"/results/{j}/export", {}),
        ("GET", "/results/{job_id}/manifest.json"): (f"/results/{j}/manifest.json", {}),
        ("GET", "/results/{job_id}/viewer"): (f"/results/{j}/viewer", {}),
        ("GET", "/results/{job_id}/iiif/{layer}/info.json"): (f"/results/{j}/iiif/rgb/info.json", {}),
        ("GET", "/results/{job_id}/iiif/{layer}/{region}/{size}/{rotation}/{quality}.{fmt}"): (
            f"/results/{j}/iiif/rgb/full/max/0/default.png", {}),
        ("GET", "/results/{job_id}/layers/{layer}"): (f"/results/{j}/layers/rgb", {}),
        ("GET", "/results/{job_id}/iiif/{layer}"): (f"/results/{j}/iiif/colour", {}),
        ("POST", "/results/{job_id}/viewer-token"): (f"/results/{j}/viewer-token", {}),
        ("GET", "/results/{job_id}/viewer"): (f"/results/{j}/viewer", {}),
        ("GET", "/results/{job_id}/viewer/{path}"): (f"/results/{j}/viewer/index.html", {}),
    }


ADMIN_ROUTES = {("POST", "/institutions/{institution_id}/keys")}
"""Operator routes (X-Admin-Key, not an institution's key): tested in test_abuse."""


def _routes(app, with_params: bool = True):
    """(METHOD, path) of every institution route, from the OpenAPI document (FastAPI nests included routers)."""
    out = set()
    for path, methods in app.openapi()["paths"].items():
        if ("{" in path) == with_params:
            out.update((m.upper(), path.removeprefix(PREFIX)) for m in methods)
    return out - ADMIN_ROUTES


def test_every_resource_route_is_covered(client, world):
    # the table must name every route with a path parameter, so none escapes the 404 test
    table = set(_requests(world))
    routes = _routes(client.app)
    assert len(routes) >= 25
    assert not routes - table, f"routes not covered by the isolation test: {sorted(routes - table)}"
    assert not table - routes, f"table names routes that do not exist: {sorted(table - routes)}"


def test_other_institution_gets_404_on_every_route(client, world):
    b = world["b"]
    for (method, template), (path, kwargs) in _requests(world).items():
        if (method, template) not in _routes(client.app):
            continue
        headers = {**kwargs.pop("headers", {}), **b}
        r = client.request(method, PREFIX + path, headers=headers, **kwargs)
        assert r.status_code == 404, (method, template, r.status_code, r.text)
        if method != "HEAD":
            assert "not found" in r.json()["detail"], (method, template, r.text)
    # tus creation naming A's campaign in its metadata
    r = client.post(f"{PREFIX}/uploads", headers={**b, **TUS, "Upload-Length": "5", "Upload-Metadata": _meta(
        campaign=world["campaign"], tile="t00", filename="z.png")})
    assert r.status_code == 404 and "not found" in r.json()["detail"]
    # lists show only B's own (none)
    for path in ("/campaigns", "/jobs", "/results"):
        r = client.get(PREFIX + path, headers=b)
        if r.status_code != 404:  # /results may not exist yet as a list
            assert r.status_code == 200 and r.json()["count"] == 0, (path, r.text)
    # A still has everything
    a = world["a"]
    assert client.get(f"{PREFIX}/campaigns/{world['campaign']}", headers=a).status_code == 200
    files = client.get(f"{PREFIX}/campaigns/{world['campaign']}/tiles/t00/files", headers=a).json()
    assert files["count"] == 9  # 8 images + lights.lp
    assert client.get(f"{PREFIX}/jobs/{world['job']}", headers=a).json()["status"] == "queued"
    assert client.head(f"{PREFIX}/uploads/{world['upload']}", headers={**a, **TUS}).status_code == 200


def test_missing_wrong_and_revoked_keys_are_401(client, world):
    routes = _requests(world)
    bad = {"none": {}, "wrong": {"X-API-Key": "tsk_000000000000_nope"}, "garbage": {"X-API-Key": "hello"},
           "bearer-wrong": {"Authorization": "Bearer tsk_000000000000_x"}}
    plain = sorted(_routes(client.app, with_params=False) - {("GET", "/health"), ("POST", "/institutions")})
    assert len(plain) >= 9
    for label, headers in bad.items():
        for method, template in [r for r in routes if r in _routes(client.app)] + plain:
            path, kwargs = routes.get((method, template), (template, {}))
            kwargs = dict(kwargs)
            h = {**kwargs.pop("headers", {}), **headers}
            r = client.request(method, PREFIX + path, headers=h, **kwargs)
            assert r.status_code == 401, (label, method, path, r.status_code, r.text)
            if method != "HEAD":
                expected = "missing API key" if label == "none" else "invalid API key"
                assert r.json()["detail"].startswith(expected), (label, method, path, r.text)
    # bearer with the right key works; a revoked key stops working
    key = world["a"]["X-API-Key"]
    assert client.get(f"{PREFIX}/campaigns", headers={"Authorization": f"Bearer {key}"}).status_code == 200
    new = client.post(f"{PREFIX}/institutions/me/keys", json={"name": "second"}, headers=world["a"]).json()
    assert client.get(f"{PREFIX}/institutions/me", headers={"X-API-Key": new["key"]}).json()["name"] == "A"
    assert client.delete(f"{PREFIX}/institutions/me/keys/{new['id']}", headers=world["a"]).status_code == 204
    r = client.get(f"{PREFIX}/institutions/me", headers={"X-API-Key": new["key"]})
    assert r.status_code == 401 and r.json()["detail"] == "invalid API key"
    # health and docs need no key
    assert client.get(f"{PREFIX}/health").status_code == 200
    assert client.get("/docs").status_code == 200
    assert client.get(f"{PREFIX}/openapi.json").status_code == 200


def test_keys_are_stored_hashed(client, settings):
    import sqlalchemy as sa

    h = new_institution(client, "C")
    key = h["X-API-Key"]
    engine = sa.create_engine(settings.sqlalchemy_url)
    with engine.connect() as conn:
        rows = conn.execute(sa.text("SELECT key_hash, prefix FROM api_keys")).all()
    engine.dispose()
    assert rows and all(key not in (row[0] + row[1]) for row in rows)
    assert all(re.fullmatch(r"[0-9a-f]{64}", row[0]) for row in rows)


def test_institution_creation_needs_the_admin_key(client):
    r = client.post(f"{PREFIX}/institutions", json={"name": "X"})
    assert r.status_code == 401 and "missing admin key" in r.json()["detail"]
    r = client.post(f"{PREFIX}/institutions", json={"name": "X"}, headers={"X-Admin-Key": "wrong"})
    assert r.status_code == 401 and r.json()["detail"] == "invalid admin key"
    r = client.post(f"{PREFIX}/institutions", json={"name": "X"}, headers={"X-API-Key": ADMIN})
    assert r.status_code == 401
    new_institution(client, "X")
    r = client.post(f"{PREFIX}/institutions", json={"name": "X"}, headers={"X-Admin-Key": ADMIN})
    assert r.status_code == 409 and "exists already" in r.json()["detail"]


# ------------------------------------------------------------------------------------- uploads


@pytest.fixture
def tile(client):
    h = new_institution(client, "U")
    c = client.post(f"{PREFIX}/campaigns", json={"name": "c", "tiles": [{"name": "t00"}]}, headers=h).json()
    return h, f"{PREFIX}/campaigns/{c['id']}/tiles/t00", c["id"]


def _nothing_stored(client, settings, h, url):
    assert client.get(f"{url}/files", headers=h).json()["count"] == 0
    stored = [p for p in (settings.data_dir / "institutions").rglob("*") if p.is_file()]
    staged = [p for p in (settings.data_dir / "tmp").rglob("*") if p.is_file()]
    assert stored == [] and staged == [], (stored, staged)


@pytest.mark.parametrize("name", ["../evil.png", "../../etc/passwd", "/etc/passwd", "a/b.png", "..\\x.png",
                                  ".hidden", "..", "bad\x01name.png"])
def test_traversal_names_are_refused(client, settings, tile, name):
    h, url, _ = tile
    r = client.post(f"{url}/files", files=[("files", ("ok.png", b"fine")), ("files", (name, b"evil"))], headers=h)
    assert r.status_code == 400, r.text
    assert "file name" in r.json()["detail"]
    _nothing_stored(client, settings, h, url)


@pytest.mark.parametrize("name", ["../evil.png", "/abs.png", "x/../../y.png"])
def test_traversal_names_are_refused_by_tus(client, settings, tile, name):
    h, _, cid = tile
    r = client.post(f"{PREFIX}/uploads", headers={**h, **TUS, "Upload-Length": "4", "Upload-Metadata": _meta(
        campaign=cid, tile="t00", filename=name)})
    assert r.status_code == 400 and "file name" in r.json()["detail"]
    assert list(settings.data_dir.joinpath("uploads").iterdir()) == []


def test_oversize_uploads_are_refused(client, settings, tile):
    h, url, cid = tile
    big = b"\0" * (settings.max_file_bytes + 1)
    r = client.post(f"{url}/files", files=[("files", ("small.png", b"ok")), ("files", ("big.png", big))], headers=h)
    assert r.status_code == 413 and "larger than the limit" in r.json()["detail"]
    _nothing_stored(client, settings, h, url)
    # too many files in one request
    many = [("files", (f"f{i}.png", b"x")) for i in range(settings.max_files_per_request + 1)]
    r = client.post(f"{url}/files", files=many, headers=h)
    assert r.status_code == 413 and "files" in r.json()["detail"].lower()
    _nothing_stored(client, settings, h, url)
    # a request whose Content-Length is over the limit is refused before it is read
    r = client.post(f"{url}/files", content=b"x" * 10, headers={**h, "Content-Length": str(10**12),
                                                               "Content-Type": "multipart/form-data; boundary=x"})
    assert r.status_code == 413
    # tus: a declared length over the limit, and more bytes than declared
    r = client.post(f"{PREFIX}/uploads", headers={**h, **TUS, "Upload-Length": str(settings.max_file_bytes + 1),
                                                  "Upload-Metadata": _meta(campaign=cid, tile="t00", filename="a.png")})
    assert r.status_code == 413 and "larger than the limit" in r.json()["detail"]
    r = client.post(f"{PREFIX}/uploads", headers={**h, **TUS, "Upload-Length": "4",
                                                  "Upload-Metadata": _meta(campaign=cid, tile="t00", filename="a.png")})
    loc = r.headers["Location"]
    r = client.patch(loc, content=b"123456", headers={**h, **TUS, "Upload-Offset": "0",
                                                      "Content-Type": "application/offset+octet-stream"})
    assert r.status_code == 413 and "Upload-Length" in r.json()["detail"]
    assert client.head(loc, headers={**h, **TUS}).headers["Upload-Offset"] == "0"
    _nothing_stored(client, settings, h, url)


def _tar(members: list[tuple[tarfile.TarInfo, bytes | None]]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        for info, data in members:
            if data is not None:
                info.size = len(data)
                tf.addfile(info, io.BytesIO(data))
            else:
                tf.addfile(info)
    return buf.getvalue()


def _sym(name: str, target: str, kind=tarfile.SYMTYPE) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.type, info.linkname = kind, target
    return info


@pytest.mark.parametrize("label, archive, status, message", [
    ("zip bomb (ratio)", lambda: zip_bytes({"a.png": b"\0" * 150_000}), 413, "expands"),
    ("zip over total size", lambda: zip_bytes({f"p{i}.png": os.urandom(150_000) for i in range(5)}),
     413, "unpacks to more than"),
    ("zip traversal", lambda: zip_bytes({"../../evil.png": b"x"}), 400, "climbs out"),
    ("zip absolute", lambda: zip_bytes({"/etc/evil.png": b"x"}), 400, "absolute path"),
    ("zip symlink", lambda: zip_bytes({"a.png": b"x"}, symlinks={"link.png": "/etc/passwd"}), 400, "is a link"),
    ("zip nested", lambda: zip_bytes({"a/b/c.png": b"x"}), 400, "nested folders"),
    ("tar symlink", lambda: _tar([(_sym("link.png", "../../../etc/passwd"), None)]), 400, "is a link"),
    ("tar hardlink", lambda: _tar([(_sym("hard.png", "/etc/passwd", tarfile.LNKTYPE), None)]), 400, "is a link"),
    ("tar traversal", lambda: _tar([(tarfile.TarInfo("../up.png"), b"x")]), 400, "climbs out"),
    ("tar bomb", lambda: _tar([(tarfile.TarInfo("z.png"), b"\0" * 150_000)]), 413, "expands"),
    ("not an archive", lambda: b"just some bytes, not an archive", 415, "neither a zip nor a tar"),
])
def test_bad_archives_are_refused(client, settings, tile, label, archive, status, message):
    h, url, _ = tile
    r = client.post(f"{url}/archive", files=[("archive", ("cap.zip", archive()))], headers=h)
    assert r.status_code == status, (label, r.text)
    assert message in r.json()["detail"], (label, r.text)
    _nothing_stored(client, settings, h, url)


def test_good_archives_are_extracted(client, tmp_path, tile):
    h, url, _ = tile
    cap = capture_files(lambert_capture(tmp_path / "cap"))
    r = client.post(f"{url}/archive", files=[("archive", ("t00.zip", zip_bytes({f"t00/{k}": v for k, v in cap.items()})))],
                    headers=h)
    assert r.status_code == 201, r.text
    listed = {f["name"]: f["sha256"] for f in client.get(f"{url}/files", headers=h).json()["data"]}
    from tests.api.helpers import sha256

    assert listed == {k: sha256(v) for k, v in cap.items()}
    tar = _tar([(tarfile.TarInfo(k), v) for k, v in cap.items()])
    r = client.post(f"{url}/archive", files=[("archive", ("t00.tar.gz", tar))], headers=h)
    assert r.status_code == 201 and r.json()["count"] == len(cap)


def test_checksum_mismatch_is_refused(client, settings, tile):
    h, url, _ = tile
    import json

    r = client.post(f"{url}/files", files=[("files", ("a.png", b"abc")), ("checksums", (None, json.dumps(
        {"a.png": "0" * 64})))], headers=h)
    assert r.status_code == 460 and "SHA-256" in r.json()["detail"]
    _nothing_stored(client, settings, h, url)


def test_bad_capture_sets_give_422_listing_every_problem(client, tmp_path, tile):
    h, url, cid = tile
    cap = capture_files(lambert_capture(tmp_path / "cap", n=6))
    names = sorted(k for k in cap if k.endswith(".png"))
    del cap[names[0]]  # listed in the .lp but missing
    import cv2
    import numpy as np

    ok, png = cv2.imencode(".png", np.zeros((10, 12, 3), np.uint8))  # wrong size
    cap[names[1]] = png.tobytes()
    cap[names[2]] = b"not a png at all"  # unreadable
    assert client.post(f"{url}/files", files=files_payload(cap), headers=h).status_code == 201
    client.post(f"{PREFIX}/campaigns/{cid}/tiles", json={"name": "t01"}, headers=h)  # empty tile
    r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"params": {}}, headers=h)
    assert r.status_code == 422, r.text
    body = r.json()
    assert "problem" in body["detail"]
    problems = body["problems"]
    text = "\n".join(f"{p['tile']} {p['path']} {p['message']}" for p in problems)
    assert names[0] in text and "missing" in text
    assert names[1] in text and "differs" in text
    assert names[2] in text
    assert any(p["tile"] == "t01" and "no files" in p["message"] for p in problems)
    assert all(not p["path"].startswith("/") for p in problems), "server paths must not leak"
    assert client.get(f"{PREFIX}/jobs", headers=h).json()["count"] == 0


def test_cors_is_configurable(tmp_path):
    from fastapi.testclient import TestClient

    from api.main import create_app
    from api.settings import Settings

    s = Settings(data_dir=tmp_path / "d", run_jobs=False, cors_origins=["https://vre.example.org"])
    with TestClient(create_app(s)) as c:
        r = c.options(f"{PREFIX}/campaigns", headers={"Origin": "https://vre.example.org",
                                                      "Access-Control-Request-Method": "GET"})
        assert r.headers.get("access-control-allow-origin") == "https://vre.example.org"
        r = c.options(f"{PREFIX}/campaigns", headers={"Origin": "https://evil.example.com",
                                                      "Access-Control-Request-Method": "GET"})
        assert "access-control-allow-origin" not in r.headers
