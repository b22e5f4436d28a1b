"""Small helpers shared by the API tests: tiny capture sets, institutions, archive builders."""

from __future__ import annotations

import base64
import hashlib
import io
import json
import os
import socket
import subprocess
import sys
import threading
import time
import zipfile
from pathlib import Path

import numpy as np

from api import models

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


class PeakRSS:
    """The largest growth of this process's resident memory while the block runs (sampled every 2 ms)."""

    def __enter__(self):
        self.page = os.sysconf("SC_PAGE_SIZE")
        self.start = self._rss()
        self.peak = self.start
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def _rss(self) -> int:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * self.page

    def _sample(self):
        while not self._stop.wait(0.002):
            self.peak = max(self.peak, self._rss())

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.grown = self.peak - self.start


def within(seconds: float, fn):
    """``fn()`` in a thread; fails (instead of hanging) when it takes longer than ``seconds``."""
    out = {}
    thread = threading.Thread(target=lambda: out.setdefault("value", fn()), daemon=True)
    t0 = time.perf_counter()
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), f"took more than {seconds} s"
    return out["value"], time.perf_counter() - t0


def serve(data: Path, database_url: str | None, port: int, *, wait: bool = True, **env: str) -> subprocess.Popen:
    code = ("import sys; from api.main import create_app; from api.settings import Settings; "
            "from api.server import run; s = Settings(); "
            "run(create_app(s), s, host='127.0.0.1', port=int(sys.argv[1]), log_level='warning')")
    environ = {**os.environ, "TESSERA_DATA_DIR": str(data), "TESSERA_RUN_JOBS": "false",
               "TESSERA_ADMIN_KEY": ADMIN, **{f"TESSERA_{k.upper()}": v for k, v in env.items()}}
    if database_url:
        environ["TESSERA_DATABASE_URL"] = database_url
    proc = subprocess.Popen([sys.executable, "-c", code, str(port)], env=environ,
                            stdout=subprocess.DEVNULL, stderr=open(data.parent / f"serve-{port}.log", "wb"))
    if wait:
        wait_served(proc, data, port)
    return proc


def wait_served(proc: subprocess.Popen, data: Path, port: int) -> None:
    """Wait until the server ``proc`` started by :func:`serve` answers on ``port``."""
    import httpx

    def up():
        if proc.poll() is not None:
            raise AssertionError(f"server exited: {(data.parent / f'serve-{port}.log').read_text()[-2000:]}")
        try:
            return httpx.get(f"http://127.0.0.1:{port}{PREFIX}/health", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    wait_for(up, 60, 0.1, "the server to start")


def tar_header(name: str, size: int, kind: bytes = b"0") -> bytes:
    """One raw 512-byte ustar/GNU header (what tarfile writes), for archives tarfile would not write."""
    h = bytearray(512)
    h[0:len(name)] = name.encode()
    h[100:108], h[108:116], h[116:124] = b"0000644\0", b"0000000\0", b"0000000\0"
    h[124:136], h[136:148], h[148:156] = b"%011o\0" % size, b"%011o\0" % 0, b" " * 8
    h[156:157], h[257:265] = kind, b"ustar  \0"
    h[148:156] = b"%06o\0 " % sum(h)
    return bytes(h)


def _compress(data: bytes, codec: str) -> bytes:
    import bz2
    import gzip

    return bz2.compress(data, 9) if codec == "bz2" else gzip.compress(data, 9)


def tar_header_bomb(kind: bytes, size: int, *, codec: str = "bz2") -> bytes:
    """A few hundred bytes of tar.bz2 (or .gz) whose first header is a GNU long name (``b"L"``) or a
    PAX header (``b"x"``) of ``size`` bytes (a multiple of 1 MiB), then one small regular member.

    The long data is 1 MiB streams repeated (bz2 and gzip readers join concatenated streams), so it
    is made in milliseconds."""
    mib = 1 << 20
    assert size % mib == 0
    if kind == b"x":  # one PAX record of exactly ``size`` bytes: "<size> comment=aaa...\n"
        prefix = f"{size} comment=".encode()
        first, last = prefix + b"a" * (mib - len(prefix) - 1), b"\n"  # with the middles and the newline: size bytes
    else:
        first, last = b"a" * mib, b""
    head = _compress(tar_header("././@LongLink" if kind == b"L" else "PaxHeader", size, kind) + first, codec)
    middle = _compress(b"a" * mib, codec) * (size // mib - 1)
    return head + middle + _compress(last + tar_header("img.png", 1) + b"x" + bytes(511) + bytes(1024), codec)


TUS = {"Tus-Resumable": "1.0.0"}


def tus_meta(**kv: str) -> str:
    return ",".join(f"{k} {base64.b64encode(v.encode()).decode()}" for k, v in kv.items())

def campaign(client, h, name="c", tiles=("t00",)) -> str:
    r = client.post(f"{PREFIX}/campaigns", json={"name": name, "tiles": [{"name": t} for t in tiles]}, headers=h)
    assert r.status_code == 201, r.text
    return r.json()["id"]


def upload_files(client, h, cid, files, tile="t00"):
    r = client.post(f"{PREFIX}/campaigns/{cid}/tiles/{tile}/files", files=files_payload(files), headers=h)
    assert r.status_code == 201, r.text

def ready(client, capture, name="A"):
    h = new_institution(client, name)
    cid = campaign(client, h)
    upload_files(client, h, cid, capture)
    return h, cid

def finished_job(client, h, cid, tmp_path, *, result: bool = False) -> str:
    """A succeeded job row with an export folder (and, with ``result``, a small real result)."""
    factory = client.app.state.sessionmaker
    storage = client.app.state.storage
    with factory() as s:
        inst = s.get(models.Campaign, cid).institution_id
        job = models.Job(institution_id=inst, campaign_id=cid, status="succeeded")
        s.add(job)
        s.flush()
        out = storage.job_dir(inst, cid, job.id) / "result"
        if result:
            from pipeline.io.result import write_result

            rng = np.random.default_rng(0)
            write_result(out, {"rgb": rng.random((3, 40, 48), dtype=np.float32),
                               "mean": rng.random((40, 48), dtype=np.float32)}, {"basis": "ptm"})
        export = out.parent / "export"
        export.mkdir(parents=True)
        (export / "index.html").write_text("<!doctype html><title>viewer</title>")
        (export / "erti.json").write_text("{}")
        (out.parent / "export.zip").write_bytes(b"PK\x05\x06" + bytes(18))
        job.result_path = str(out)
        s.commit()
        return job.id


def serve_two(data: Path, database_url: str | None, procs: list, **env: str) -> list[str]:
    """Two server processes on one database (appended to ``procs``); their API base URLs. The schema
    is migrated here first, so both start at once and each finds it at head."""
    from api.db import make_engine, migrate
    from api.settings import Settings

    engine = make_engine(Settings(data_dir=data, database_url=database_url).sqlalchemy_url)
    try:
        migrate(engine)
    finally:
        engine.dispose()
    ports = [free_port()]
    while len(ports) < 2:  # two free ports, not one twice
        if (port := free_port()) not in ports:
            ports.append(port)
    started = [serve(data, database_url, port, wait=False, **env) for port in ports]
    procs.extend(started)
    for proc, port in zip(started, ports):
        wait_served(proc, data, port)
    return [f"http://127.0.0.1:{port}{PREFIX}" for port in ports]


def stop(procs: list) -> None:
    for p in procs:
        p.terminate()
    for p in procs:
        try:
            p.wait(20)
        except subprocess.TimeoutExpired:
            p.kill()


def upload_campaign(http, campaign: Path) -> tuple[dict, str]:
    """A new institution, and the simulated campaign at ``campaign`` uploaded to it through the API
    (its tiles' files as multipart posts): the institution's key header and the campaign's id."""
    h = {"X-API-Key": http.post("/institutions", json={"name": "A"},
                                headers={"X-Admin-Key": ADMIN}).json()["api_key"]["key"]}
    doc = json.loads((campaign / "campaign.json").read_text())
    cid = create_campaign(http, h, doc)
    for t in doc["tiles"]:
        files = [("files", (p.name, p.read_bytes())) for p in sorted((campaign / t["path"]).iterdir())
                 if p.is_file()]
        r = http.post(f"/campaigns/{cid}/tiles/{t['name']}/files", headers=h, files=files)
        assert r.status_code == 201, r.text
    return h, cid


def create_campaign(http, h: dict, doc: dict) -> str:
    """The campaign of a simulated ``campaign.json`` (its name, capture type, tiles and positions) made
    through the API; its id."""
    c = http.post("/campaigns", headers=h, json={
        "name": doc["name"], "capture_type": doc.get("capture_type", "free-hand"),
        "tiles": [{"name": t["name"], **({"position": t["position"]} if t.get("position") else {})}
                  for t in doc["tiles"]]})
    assert c.status_code == 201, c.text
    return c.json()["id"]
