"""``tessera bench api``: a bounded loopback load test of the service, into BENCHMARKS.md (## api).

Starts ``tessera serve`` as a subprocess on a free 127.0.0.1 port with a temporary data folder, then
runs ``--clients`` concurrent clients for ``--seconds``. Each client has its own campaign and tile and
loops: a multipart upload of small files, a resumable (tus) upload in chunks, and polls (job status,
tus offset, file listing). At the end every upload acknowledged by the service must be listed with its
SHA-256 (no lost upload) and no request may have failed. Latency percentiles per operation, and the
ratio of the median under load to the median of the same request on the idle service measured first
in the same run (the reference).
"""

from __future__ import annotations

import base64
import hashlib
import os
import secrets
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import typer

from pipeline.errors import ParameterError, TesseraError
from pipeline.io.capture import write_capture
from workers.bench.common import machine_line, markdown_table, write_section
from workers.runtime.children import end_with_parent

PREFIX = "/api/v1"


@dataclass
class LoadReport:
    clients: int
    seconds: float
    latencies: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    idle: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    errors: list[str] = field(default_factory=list)
    throttled: dict[str, int] = field(default_factory=lambda: defaultdict(int))  # intended 429s per request
    uploaded: int = 0
    lost: int = 0
    bytes_up: int = 0
    elapsed: float = 0.0
    job_id: str = ""
    load_before: float = -1.0
    load_after: float = -1.0
    job_status: str = ""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _meta(**kv: str) -> str:
    return ",".join(f"{k} {base64.b64encode(v.encode()).decode()}" for k, v in kv.items())


def start_server(data: Path, admin: str, database_url: str | None = None) -> tuple[subprocess.Popen, str]:
    """``tessera serve`` on loopback (1 worker thread: this measures the service, not the fit)."""
    import httpx  # lazy: httpx, loaded when start_server() runs, not at every command's start

    port = _free_port()
    cmd = [sys.executable, "-c", "import sys; from workers.cli import main; sys.exit(main())", "serve",
           "--host", "127.0.0.1", "--port", str(port), "--data-dir", str(data), "--threads", "--cluster-workers", "1",
           "--log-level", "warning"]
    if database_url:
        cmd += ["--database-url", database_url]
    proc = subprocess.Popen(cmd, env={**os.environ, "TESSERA_ADMIN_KEY": admin}, stdout=subprocess.DEVNULL,
                            preexec_fn=end_with_parent,
                            stderr=open(data / "serve.log", "ab"))
    url = f"http://127.0.0.1:{port}"
    end = time.monotonic() + 90
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"tessera serve exited ({proc.returncode}); see {data / 'serve.log'}")
        try:
            health = httpx.get(url + PREFIX + "/health", timeout=2).json()
            if "jobs_error" in health:
                proc.kill()
                raise RuntimeError(f"tessera serve: {health['jobs_error']}")
            if health.get("jobs") == "running":
                return proc, url
        except (httpx.HTTPError, ValueError):
            pass
        time.sleep(0.3)
    proc.kill()
    raise RuntimeError("tessera serve did not start within 90 s")


def stop_server(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(60)
    except subprocess.TimeoutExpired:
        proc.kill()


def run_load(url: str, admin: str, *, clients: int = 20, seconds: float = 60.0, file_bytes: int = 32 * 1024,
             tus_bytes: int = 256 * 1024, tus_chunk: int = 64 * 1024) -> LoadReport:
    """Run the load against a service at ``url`` (loopback) and check that nothing was lost."""
    import httpx  # lazy: httpx, loaded when run_load() runs, not at every command's start

    report = LoadReport(clients=clients, seconds=seconds)
    with httpx.Client(base_url=url + PREFIX, timeout=60) as http:
        key = http.post("/institutions", json={"name": f"bench-{secrets.token_hex(4)}"},
                        headers={"X-Admin-Key": admin}).raise_for_status().json()["api_key"]["key"]
        headers = {"X-API-Key": key}
        _measure_idle(http, headers, report)
        poll_campaign, report.job_id = _start_small_job(http, headers)
    lock = threading.Lock()
    sizes = (file_bytes, tus_bytes, tus_chunk)
    threads = [threading.Thread(target=_run_client, name=f"load-{i}",
                                args=(url, headers, i, report, lock, seconds, poll_campaign, sizes))
               for i in range(clients)]
    t0 = time.perf_counter()
    report.load_before = os.getloadavg()[0]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    report.elapsed = time.perf_counter() - t0
    report.load_after = os.getloadavg()[0]
    with httpx.Client(base_url=url + PREFIX, timeout=60, headers=headers) as http:
        report.job_status = _get_waiting(http, f"/jobs/{report.job_id}").json()["status"]
    return report


def _measure_idle(http, headers: dict[str, str], report: LoadReport) -> None:
    """The reference: 30 reads of the idle service by one client."""
    for _ in range(30):
        for name, call in (("GET /health", lambda: http.get("/health")),
                           ("GET /campaigns", lambda: http.get("/campaigns", headers=headers))):
            t0 = time.perf_counter()
            call().raise_for_status()
            report.idle[name].append(time.perf_counter() - t0)


def _start_small_job(http, headers: dict[str, str]) -> tuple[str, str]:
    """A real (small) job on the service's dask while the clients upload (they poll it):
    ``(campaign id, job id)``."""
    cid = http.post("/campaigns", json={"name": "poll-target", "tiles": [{"name": "t00"}]},
                    headers=headers).raise_for_status().json()["id"]
    http.post(f"/campaigns/{cid}/tiles/t00/files", headers=headers,
              files=[("files", (k, v)) for k, v in _small_capture().items()]).raise_for_status()
    job = http.post(f"/campaigns/{cid}/jobs", json={"params": {"calibrate_lights": False}}, headers=headers)
    return cid, job.raise_for_status().json()["id"]


def _get_waiting(http, path: str):
    """``GET path``, waiting out the service's 429s (requests_per_minute) as it says."""
    r = http.get(path)
    while r.status_code == 429:
        time.sleep(float(r.headers.get("Retry-After", "1")))
        r = http.get(path)
    return r


def _run_client(url: str, headers: dict[str, str], index: int, report: LoadReport, lock: threading.Lock,
                seconds: float, poll_campaign: str, sizes: tuple[int, int, int]) -> None:
    """One client: its own campaign and tile, a loop of uploads and polls for ``seconds``, then the
    check that every upload it was acknowledged is listed with its SHA-256."""
    import httpx  # lazy: httpx, loaded when run_load() starts its clients

    file_bytes, tus_bytes, tus_chunk = sizes
    with httpx.Client(base_url=url + PREFIX, timeout=60, headers=headers) as http:
        client = _LoadClient(http, index, report, lock, httpx.HTTPError)
        camp = client.timed("POST /campaigns", lambda: http.post("/campaigns", json={
            "name": f"load-{index}", "tiles": [{"name": "t00"}]}))
        if camp is None:
            return
        campaign = camp.json()["id"]
        tile = f"/campaigns/{campaign}/tiles/t00"
        end = time.monotonic() + seconds
        n = 0
        while time.monotonic() < end:
            n += 1
            client.upload_files(tile, n, file_bytes)
            client.upload_tus(campaign, n, tus_bytes, tus_chunk)
            client.poll(tile, campaign, poll_campaign)
        listed = _get_waiting(http, f"{tile}/files")
        have = {f["name"]: f["sha256"] for f in listed.json()["data"]} if listed.status_code == 200 else {}
        lost = sum(1 for k, v in client.expected.items() if have.get(k) != v)
        with lock:
            report.uploaded += len(client.expected)
            report.lost += lost


class _LoadClient:
    """The requests of one client, each timed into the shared report (under its lock)."""

    def __init__(self, http, index: int, report: LoadReport, lock: threading.Lock, http_error: type[Exception]):
        self.http = http
        self.rng = np.random.default_rng(index)
        self.report = report
        self.lock = lock
        self.http_error = http_error
        self.expected: dict[str, str] = {}  # name -> SHA-256 of every upload the service acknowledged

    def _error(self, text: str) -> None:
        with self.lock:
            self.report.errors.append(text)

    def timed(self, name: str, fn):
        """``fn()``'s response, its latency recorded under ``name``; None (an error recorded) for a
        failed request or an HTTP error. A 429 is the limit working: waited out as told, sent again."""
        while True:
            t0 = time.perf_counter()
            try:
                r = fn()
            except self.http_error as exc:
                self._error(f"{name}: {type(exc).__name__}: {exc}")
                return None
            if r.status_code != 429 or "Retry-After" not in r.headers:
                break
            with self.lock:
                self.report.throttled[name] += 1
            time.sleep(min(float(r.headers["Retry-After"]), 60.0) * (0.5 + self.rng.random()))
        dt = time.perf_counter() - t0
        with self.lock:
            self.report.latencies[name].append(dt)
        if r.status_code >= 400:
            self._error(f"{name}: HTTP {r.status_code} {r.text[:200]}")
            return None
        return r

    def upload_files(self, tile: str, n: int, file_bytes: int) -> None:
        """A multipart upload of 4 files, each acknowledged with its SHA-256."""
        files = {f"f{n:05d}_{k}.tif": self.rng.bytes(file_bytes) for k in range(4)}
        r = self.timed("POST files (4 x %d KiB)" % (file_bytes // 1024),
                       lambda: self.http.post(f"{tile}/files", files=[("files", (k, v)) for k, v in files.items()]))
        if r is None:
            return
        got = {f["name"]: f["sha256"] for f in r.json()["data"]}
        for k, v in files.items():
            if got.get(k) == hashlib.sha256(v).hexdigest():
                self.expected[k] = got[k]
            else:
                self._error(f"upload {k}: acknowledged without the right checksum")
        with self.lock:
            self.report.bytes_up += sum(len(v) for v in files.values())

    def upload_tus(self, campaign: str, n: int, tus_bytes: int, tus_chunk: int) -> None:
        """A resumable (tus) upload in chunks, its offset read after each."""
        blob = self.rng.bytes(tus_bytes)
        digest = hashlib.sha256(blob).hexdigest()
        r = self.timed("POST /uploads (tus create)", lambda: self.http.post("/uploads", headers={
            "Tus-Resumable": "1.0.0", "Upload-Length": str(len(blob)),
            "Upload-Metadata": _meta(campaign=campaign, tile="t00", filename=f"big{n:05d}.tif", sha256=digest)}))
        if r is None:
            return
        loc = r.headers["Location"]
        for off in range(0, len(blob), tus_chunk):
            chunk = blob[off:off + tus_chunk]
            r = self.timed("PATCH /uploads (%d KiB)" % (tus_chunk // 1024), lambda: self.http.patch(
                loc, content=chunk, headers={"Tus-Resumable": "1.0.0", "Upload-Offset": str(off),
                                             "Content-Type": "application/offset+octet-stream"}))
            if r is None:
                return
            self.timed("HEAD /uploads (offset)", lambda: self.http.head(loc, headers={"Tus-Resumable": "1.0.0"}))
        self.expected[f"big{n:05d}.tif"] = digest
        with self.lock:
            self.report.bytes_up += len(blob)

    def poll(self, tile: str, campaign: str, poll_campaign: str) -> None:
        """The reads a client polls: its files, its campaign, the job list and the running job."""
        self.timed("GET files (listing)", lambda: self.http.get(f"{tile}/files"))
        self.timed("GET /campaigns/{id}", lambda: self.http.get(f"/campaigns/{campaign}"))
        self.timed("GET /jobs", lambda: self.http.get("/jobs", params={"campaign_id": poll_campaign}))
        self.timed("GET /jobs/{id}", lambda: self.http.get(f"/jobs/{self.report.job_id}"))


def _small_capture() -> dict[str, bytes]:
    """A 64 x 64 Lambertian capture set with 12 lights (the lead's write_capture), as file bytes."""
    n = 12
    az = np.linspace(0, 2 * np.pi, n, endpoint=False)
    el = np.deg2rad(np.linspace(30, 70, n))
    lights = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    albedo = 0.3 + 0.6 * np.random.default_rng(1).random((64, 64, 3))
    with tempfile.TemporaryDirectory() as tmp:
        path = write_capture(Path(tmp) / "cap", [np.clip(albedo * l[2] * 255, 0, 255).astype(np.uint8)
                                                 for l in lights], lights, fmt="png")
        return {p.name: p.read_bytes() for p in sorted(path.iterdir()) if p.is_file()}


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values) * 1000, q)) if values else float("nan")


def _block(label: str, report: LoadReport) -> list[str]:
    rows = []
    for name, values in sorted(report.latencies.items()):
        rows.append([name, len(values), report.throttled.get(name, 0), _pct(values, 50), _pct(values, 90),
                     _pct(values, 99),
                     max(values) * 1000 if values else float("nan")])
    idle = {k: statistics.median(v) * 1000 for k, v in report.idle.items()}
    lines = [
        f"### {label}",
        "",
        f"{report.clients} clients for {report.seconds:g} s (ran {report.elapsed:.1f} s): "
        f"**{len(report.errors)} errors**, **{sum(report.throttled.values())} intended 429s** "
        f"(requests_per_minute; each waited out and sent again), "
        f"**{report.uploaded} uploads acknowledged, {report.lost} lost** "
        f"(every acknowledged file listed afterwards with its SHA-256), "
        f"{report.bytes_up / 1e6:.1f} MB uploaded ({report.bytes_up / 1e6 / max(report.elapsed, 1e-9):.2f} MB/s), "
        f"{sum(len(v) for v in report.latencies.values()) / max(report.elapsed, 1e-9):.0f} requests/s. "
        f"A small real job (one 64 x 64 tile, 12 lights) ran on the service's dask during the load and was "
        f"polled: it ended `{report.job_status}`.",
        "",
        "Latency per request under load, milliseconds:",
        "",
        markdown_table(["request", "n", "429s", "p50", "p90", "p99", "max"], rows),
        "",
        "Reference in the same run (idle service, one client, median of 30): "
        + ", ".join(f"`{k}` {v:.1f} ms" for k, v in idle.items()) + ".",
    ]
    if "GET /campaigns" in idle and "GET /campaigns/{id}" in report.latencies:
        ratio = _pct(report.latencies["GET /campaigns/{id}"], 50) / idle["GET /campaigns"]
        lines.append(f"Ratio p50 under load / idle for a campaign read: {ratio:.1f}x.")
    if report.errors:
        lines += ["", "First errors:", ""] + [f"- {e}" for e in report.errors[:5]]
    return lines + [""]


def to_markdown(reports: list[tuple[str, LoadReport]] | LoadReport, command: str) -> str:
    if isinstance(reports, LoadReport):
        reports = [("SQLite", reports)]
    clients = reports[0][1].clients
    lines = [
        f"Command: `{command}` ({machine_line()}; the server is `tessera serve --threads --cluster-workers 1` "
        f"on 127.0.0.1 in a subprocess; the load comes from {clients} client threads in the bench process, "
        "on the same cores, so the latencies include that contention).",
        "",
    ]
    loads = [f"{label} {r.load_before:.1f} -> {r.load_after:.1f}" for label, r in reports if r.load_before >= 0]
    if loads:
        lines += ["Machine load (1-minute load average before -> after each run, other work included): "
                  + "; ".join(loads) + ".", ""]
    for label, report in reports:
        lines += _block(label, report)
    return "\n".join(lines).rstrip() + "\n"


def _postgres_database():
    """A fresh database on the test PostgreSQL (deploy/setup-postgres.sh); returns (url, drop)."""
    import sqlalchemy as sa  # lazy: sqlalchemy, loaded when _postgres_database() runs, not at every command's start

    url = os.environ.get("TESSERA_TEST_POSTGRES_URL")
    f = Path(__file__).resolve().parents[2] / "deploy" / ".postgres-url"
    if not url and f.exists():
        url = f.read_text().strip()
    if not url:
        raise ParameterError("--postgres: no PostgreSQL; run deploy/setup-postgres.sh or set TESSERA_TEST_POSTGRES_URL")
    admin = sa.create_engine(url, isolation_level="AUTOCOMMIT")
    name = f"tessera_bench_{uuid.uuid4().hex[:8]}"
    with admin.connect() as conn:
        conn.execute(sa.text(f'CREATE DATABASE "{name}"'))

    def drop() -> None:
        with admin.connect() as conn:
            conn.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()

    return sa.engine.make_url(url).set(database=name).render_as_string(hide_password=False), drop


def register(bench_app) -> None:
    """Add ``api`` to the bench group."""

    @bench_app.command("api")
    def bench_api(
        clients: int = typer.Option(20, "--clients", min=1, max=64, help="Concurrent clients (bounded)."),
        seconds: float = typer.Option(60.0, "--seconds", min=1.0, max=600.0, help="Duration (bounded)."),
        postgres: bool = typer.Option(False, "--postgres",
                                      help="Also run on the test PostgreSQL (deploy/setup-postgres.sh)."),
        write: bool = typer.Option(True, "--write/--no-write", help="Write the ## api section of BENCHMARKS.md."),
    ) -> None:
        """Loopback load test: CLIENTS upload (multipart + tus) and poll for SECONDS; no error, no lost upload."""
        runs: list[tuple[str, LoadReport]] = []
        for label in ["SQLite"] + (["PostgreSQL"] if postgres else []):
            admin = secrets.token_urlsafe(16)
            url_db, drop = _postgres_database() if label == "PostgreSQL" else (None, lambda: None)
            try:
                with tempfile.TemporaryDirectory(prefix="tessera-bench-api-") as tmp:
                    proc, url = start_server(Path(tmp), admin, url_db)
                    try:
                        runs.append((label, run_load(url, admin, clients=clients, seconds=seconds)))
                    finally:
                        stop_server(proc)
            finally:
                drop()
        command = f"tessera bench api --clients {clients} --seconds {seconds:g}" + (" --postgres" if postgres else "")
        text = to_markdown(runs, command)
        typer.echo(text)
        if write:
            write_section("api (issue 9)", text)
        bad = [(label, r) for label, r in runs if r.errors or r.lost]
        if bad:
            raise TesseraError("bench api: " + "; ".join(f"{label}: {len(r.errors)} errors, {r.lost} lost uploads"
                                                         for label, r in bad))
