"""Resumable uploads (tus 1.0 core + creation + checksum + termination) through HTTP."""

from __future__ import annotations

import base64
import hashlib

import pytest

from tests.api.helpers import PREFIX, new_institution, sha256

TUS = {"Tus-Resumable": "1.0.0"}
OCTETS = "application/offset+octet-stream"


def meta(**kv: str) -> str:
    return ",".join(f"{k} {base64.b64encode(v.encode()).decode()}" for k, v in kv.items())


@pytest.fixture
def target(client):
    h = new_institution(client, "U")
    c = client.post(f"{PREFIX}/campaigns", json={"name": "c", "tiles": [{"name": "t00"}]}, headers=h).json()
    return h, c["id"]


def create(client, h, cid, data: bytes, name="big.tif", **extra):
    r = client.post(f"{PREFIX}/uploads", headers={**h, **TUS, "Upload-Length": str(len(data)),
                                                  "Upload-Metadata": meta(campaign=cid, tile="t00", filename=name,
                                                                          **extra)})
    assert r.status_code == 201, r.text
    assert r.headers["Tus-Resumable"] == "1.0.0"
    return r.headers["Location"]


def patch(client, h, loc, chunk: bytes, offset: int, **headers):
    return client.patch(loc, content=chunk, headers={**h, **TUS, "Upload-Offset": str(offset),
                                                     "Content-Type": OCTETS, **headers})


def test_options_advertise_the_protocol(client, target):
    h, _ = target
    r = client.options(f"{PREFIX}/uploads", headers=h)
    assert r.status_code == 204
    assert r.headers["Tus-Version"] == "1.0.0"
    assert set(r.headers["Tus-Extension"].split(",")) == {"creation", "termination", "checksum", "expiration"}
    assert "sha1" in r.headers["Tus-Checksum-Algorithm"]


def test_upload_in_pieces_then_resume_from_head(client, target):
    h, cid = target
    data = bytes(range(256)) * 40  # 10240 bytes
    loc = create(client, h, cid, data, sha256=sha256(data))
    assert client.head(loc, headers={**h, **TUS}).headers["Upload-Offset"] == "0"
    r = patch(client, h, loc, data[:3000], 0)
    assert r.status_code == 204 and r.headers["Upload-Offset"] == "3000"
    # the client lost track: a PATCH at the wrong offset is refused with the server's offset
    r = patch(client, h, loc, data[5000:], 5000)
    assert r.status_code == 409 and r.headers["Upload-Offset"] == "3000"
    head = client.head(loc, headers={**h, **TUS})
    assert head.headers["Upload-Offset"] == "3000" and head.headers["Upload-Length"] == str(len(data))
    # chunk checksums (tus checksum extension): a wrong one drops the chunk
    bad = base64.b64encode(hashlib.sha1(b"other").digest()).decode()
    r = patch(client, h, loc, data[3000:6000], 3000, **{"Upload-Checksum": f"sha1 {bad}"})
    assert r.status_code == 460 and "does not match" in r.json()["detail"]
    assert client.head(loc, headers={**h, **TUS}).headers["Upload-Offset"] == "3000"
    good = base64.b64encode(hashlib.sha1(data[3000:6000]).digest()).decode()
    assert patch(client, h, loc, data[3000:6000], 3000, **{"Upload-Checksum": f"sha1 {good}"}).status_code == 204
    # the file is not in the tile until complete
    assert client.get(f"{PREFIX}/campaigns/{cid}/tiles/t00/files", headers=h).json()["count"] == 0
    r = patch(client, h, loc, data[6000:], 6000)
    assert r.status_code == 204 and r.headers["Upload-Offset"] == str(len(data))
    files = client.get(f"{PREFIX}/campaigns/{cid}/tiles/t00/files", headers=h).json()["data"]
    assert files == [{**files[0], "name": "big.tif", "size": len(data), "sha256": sha256(data)}]
    got = client.get(f"{PREFIX}/campaigns/{cid}/tiles/t00/files/big.tif", headers=h)
    assert got.content == data
    assert patch(client, h, loc, b"x", len(data)).status_code == 409  # complete already


def test_whole_file_checksum_mismatch_resets_the_upload(client, target):
    h, cid = target
    data = b"abcdefgh" * 100
    loc = create(client, h, cid, data, sha256="0" * 64)
    r = patch(client, h, loc, data, 0)
    assert r.status_code == 460 and "SHA-256" in r.json()["detail"]
    assert client.head(loc, headers={**h, **TUS}).headers["Upload-Offset"] == "0"
    assert client.get(f"{PREFIX}/campaigns/{cid}/tiles/t00/files", headers=h).json()["count"] == 0


def test_protocol_errors(client, target):
    h, cid = target
    r = client.post(f"{PREFIX}/uploads", headers={**h, "Upload-Length": "3",
                                                  "Upload-Metadata": meta(campaign=cid, tile="t00", filename="a")})
    assert r.status_code == 412 and "Tus-Resumable" in r.json()["detail"]
    r = client.post(f"{PREFIX}/uploads", headers={**h, **TUS, "Upload-Length": "3",
                                                  "Upload-Metadata": meta(campaign=cid, filename="a.png")})
    assert r.status_code == 400 and "tile" in r.json()["detail"]
    r = client.post(f"{PREFIX}/uploads", headers={**h, **TUS, "Upload-Metadata": meta(campaign=cid, tile="t00",
                                                                                      filename="a.png")})
    assert r.status_code == 400 and "Upload-Length" in r.json()["detail"]
    loc = create(client, h, cid, b"abc", name="a.png")
    r = client.patch(loc, content=b"abc", headers={**h, **TUS, "Upload-Offset": "0", "Content-Type": "text/plain"})
    assert r.status_code == 415 and "offset+octet-stream" in r.json()["detail"]
    r = client.delete(loc, headers={**h, **TUS})
    assert r.status_code == 204
    assert client.head(loc, headers={**h, **TUS}).status_code == 404


def test_incomplete_upload_blocks_the_job(client, target, tmp_path):
    from tests.api.helpers import capture_files, files_payload, lambert_capture

    h, cid = target
    cap = capture_files(lambert_capture(tmp_path / "cap"))
    assert client.post(f"{PREFIX}/campaigns/{cid}/tiles/t00/files", files=files_payload(cap),
                       headers=h).status_code == 201
    loc = create(client, h, cid, b"0123456789", name="extra.png")
    patch(client, h, loc, b"01234", 0)
    r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={}, headers=h)
    assert r.status_code == 422
    assert any("incomplete" in p["message"] and "5 of 10" in p["message"] for p in r.json()["problems"])


def test_incomplete_uploads_expire(client, target, settings):
    from datetime import datetime, timedelta, timezone
    from email.utils import parsedate_to_datetime

    from api import models
    from api.uploads import expire_uploads

    h, cid = target
    old = create(client, h, cid, b"0123456789", name="old.png")
    fresh = create(client, h, cid, b"0123456789", name="fresh.png")
    patch(client, h, old, b"01234", 0)
    expires = parsedate_to_datetime(client.head(old, headers={**h, **TUS}).headers["Upload-Expires"])
    seconds = (expires - datetime.now(timezone.utc)).total_seconds()
    assert abs(seconds - settings.upload_idle_seconds) < 60  # idle from its last bytes, sooner than its age limit
    with client.app.state.sessionmaker() as s:
        row = s.get(models.Upload, old.rsplit("/", 1)[1])
        row.created_at = datetime.now(timezone.utc) - timedelta(hours=settings.upload_expire_hours + 1)
        s.commit()
    with client.app.state.sessionmaker() as s:
        assert expire_uploads(s, client.app.state.storage, settings) == 1
    assert client.head(old, headers={**h, **TUS}).status_code == 404
    assert client.head(fresh, headers={**h, **TUS}).status_code == 200
    parts = sorted(p.name for p in (settings.data_dir / "uploads").iterdir())
    assert parts == [fresh.rsplit("/", 1)[1] + ".part"]
