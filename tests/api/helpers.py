"""Small helpers shared by the API tests: tiny capture sets, institutions, archive builders."""

from __future__ import annotations

import hashlib
import io
import os
import socket
import time
import zipfile
from pathlib import Path

import numpy as np

ADMIN = "admin-test-key"
PREFIX = "/api/v1"


def lambert_capture(path: Path, *, n: int = 8, size: int = 24, seed: int = 0) -> Path:
    """A tiny Lambertian capture set written with the lead's ``write_capture`` (8-bit PNG)."""
    from pipeline.io.capture import write_capture

    rng = np.random.default_rng(seed)
    az = np.linspace(0, 2 * np.pi, n, endpoint=False)
    el = np.full(n, np.deg2rad(45.0))
    lights = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    albedo = 0.3 + 0.6 * rng.random((size, size, 3))
    images = [np.clip(albedo * max(l[2], 0) * 255, 0, 255).astype(np.uint8) for l in lights]
    return write_capture(path, images, lights, fmt="png")


def capture_files(path: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(Path(path).iterdir()) if p.is_file()}


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def new_institution(client, name: str) -> dict[str, str]:
    r = client.post(f"{PREFIX}/institutions", json={"name": name}, headers={"X-Admin-Key": ADMIN})
    assert r.status_code == 201, r.text
    return {"X-API-Key": r.json()["api_key"]["key"]}


def zip_bytes(members: dict[str, bytes], *, symlinks: dict[str, str] | None = None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
        for name, target in (symlinks or {}).items():
            info = zipfile.ZipInfo(name)
            info.external_attr = (0o120777 << 16)
            zf.writestr(info, target)
    return buf.getvalue()


def files_payload(files: dict[str, bytes]) -> list:
    return [("files", (name, data, "application/octet-stream")) for name, data in files.items()]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout: float, interval: float = 0.1, what: str = "condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def postgres_url() -> str | None:
    url = os.environ.get("TESSERA_TEST_POSTGRES_URL")
    if not url:
        f = Path(__file__).resolve().parents[2] / "deploy" / ".postgres-url"
        url = f.read_text().strip() if f.exists() else None
    return url or None


def bomb_tiff(path: Path, *, side: int = 30000, rows_per_strip: int = 1000) -> Path:
    """A deflate TIFF of a few tens of KB whose header claims ``side x side`` uint16 (zeros).

    Every strip points at the same compressed bytes, so the file stays small while a decoder fills
    ``side**2 * 2`` bytes (30000: 1.8 GB).
    """
    import struct
    import zlib

    strip = zlib.compress(bytes(side * rows_per_strip * 2), 9)
    n = -(-side // rows_per_strip)
    entries = [(256, 4, 1, side), (257, 4, 1, side), (258, 3, 1, 16), (259, 3, 1, 8), (262, 3, 1, 1),
               (273, 4, n, None), (277, 3, 1, 1), (278, 4, 1, rows_per_strip), (279, 4, n, None), (284, 3, 1, 1)]
    ifd_at = 8
    ifd_size = 2 + 12 * len(entries) + 4
    offsets_at = ifd_at + ifd_size
    counts_at = offsets_at + 4 * n
    data_at = counts_at + 4 * n
    out = bytearray(b"II*\x00" + struct.pack("<I", ifd_at) + struct.pack("<H", len(entries)))
    for tag, typ, count, value in entries:
        if tag == 273:
            value = offsets_at
        elif tag == 279:
            value = counts_at
        out += struct.pack("<HHII", tag, typ, count, value) if typ == 4 or count > 1 else \
            struct.pack("<HHIHH", tag, typ, count, value, 0)
    out += struct.pack("<I", 0)
    out += struct.pack(f"<{n}I", *([data_at] * n))
    out += struct.pack(f"<{n}I", *([len(strip)] * n))
    out += strip
    Path(path).write_bytes(bytes(out))
    return Path(path)
