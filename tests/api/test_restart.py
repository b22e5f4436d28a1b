"""Restart: stop ``tessera serve`` (a subprocess, SIGTERM) during a job, start it again; the job finishes.

The service's own LocalCluster (worker threads here, to keep the test quick; worker processes are
tested in test_jobs.py) dies with it; the clean stop re-queues the job, the
new service re-runs it with the same output folder, and run_campaign reuses the tiles already fitted
(so the second attempt starts after the last finished tile). Nothing uploaded is lost.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.api.helpers import ADMIN, PREFIX, free_port, sha256, wait_for
from tests.api.test_e2e import campaign_dir, tile_files  # noqa: F401  (module-scoped fixture)
from workers.campaign.run import tile_result_complete

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[2]


def start(data: Path, port: int, log: Path) -> subprocess.Popen:
    env = {**os.environ, "TESSERA_ADMIN_KEY": ADMIN, "TESSERA_JOB_POLL_SECONDS": "0.2",
           "TESSERA_JOB_LEASE_SECONDS": "10", "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from workers.cli import main; sys.exit(main())",
                             "serve", "--data-dir", str(data), "--port", str(port), "--cluster-workers", "2", "--threads",
                             "--log-level", "warning"], cwd=ROOT, env=env, stdout=open(log, "ab"),
                            stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}{PREFIX}/health"

    def up():
        if proc.poll() is not None:
            raise AssertionError(f"tessera serve exited with {proc.returncode}: {log.read_text()[-2000:]}")
        try:
            return httpx.get(url, timeout=2).json()["jobs"] == "running"
        except httpx.HTTPError:
            return False

    wait_for(up, 90, 0.3, "tessera serve to start with its dask cluster")
    return proc


def stop(proc: subprocess.Popen) -> int:
    """SIGTERM; uvicorn shuts down cleanly, then re-raises the signal: exit status -15 (or 0)."""
    proc.send_signal(signal.SIGTERM)
    try:
        code = proc.wait(90)
        return 0 if code == -signal.SIGTERM else code
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError("tessera serve did not stop within 90 s of SIGTERM") from None


def test_restart_during_a_job_loses_nothing(tmp_path, campaign_dir):  # noqa: F811
    data, port, log = tmp_path / "data", free_port(), tmp_path / "serve.log"
    base = f"http://127.0.0.1:{port}{PREFIX}"
    proc = start(data, port, log)
    try:
        with httpx.Client(base_url=base, timeout=60) as http:
            key = http.post("/institutions", json={"name": "R"}, headers={"X-Admin-Key": ADMIN}).json()["api_key"]["key"]
            h = {"X-API-Key": key}
            cid = http.post("/campaigns", json={"name": "ceiling", "tiles": [{"name": "t00"}, {"name": "t01"}]},
                            headers=h).json()["id"]
            uploaded = {}
            for t in ("t00", "t01"):
                files = tile_files(campaign_dir, t)
                r = http.post(f"/campaigns/{cid}/tiles/{t}/files", files=[("files", (n, d)) for n, d in files.items()],
                              headers=h)
                assert r.status_code == 201, r.text
                uploaded[t] = {n: sha256(d) for n, d in files.items()}
            job_id = http.post(f"/campaigns/{cid}/jobs", json={"params": {"calibrate_lights": False}},
                               headers=h).json()["id"]
            # stop once the first tile is fitted (the job is then in the middle of tile t01)
            job = wait_for(lambda: (j := http.get(f"/jobs/{job_id}", headers=h).json())["step"].startswith("fit t01")
                           and j or (j["status"] in ("succeeded", "failed") and j), 240, 0.1, "tile t01 to start")
            assert job["status"] == "running", f"the job ended before the stop: {job}"
    finally:
        code = stop(proc)
    assert code == 0, log.read_text()[-2000:]
    # t01's fit may have ended in the moments the service took to stop: then it is kept, not fitted again
    t01_kept = any(tile_result_complete(p) for p in data.rglob("t01.zarr"))

    proc = start(data, port, log)
    try:
        with httpx.Client(base_url=base, timeout=60) as http:
            job = wait_for(lambda: (j := http.get(f"/jobs/{job_id}", headers=h).json())["status"]
                           in ("succeeded", "failed", "cancelled") and j, 240, 0.3, "the job to finish after restart")
            logs = [e["message"] for e in http.get(f"/jobs/{job_id}/logs", headers=h).json()["data"]]
            assert job["status"] == "succeeded", (job, logs[-6:])
            assert job["attempts"] == 2 and job["progress"] == 1.0
            stopped = next(i for i, m in enumerate(logs) if m.startswith("service stopped during step fit t01"))
            second = next(i for i, m in enumerate(logs) if m.startswith("attempt 2 submitted"))
            assert stopped < second
            after = logs[second:]
            # the second attempt resumed after the finished tile: it never fitted t00 again
            assert not any(m.startswith("step: fit t00") for m in after), after
            assert any(m.startswith("step: fit t01") for m in after) != t01_kept, (t01_kept, after)
            # nothing lost: every uploaded file is there with its checksum, the result serves tiles
            for t, want in uploaded.items():
                got = {f["name"]: f["sha256"] for f in http.get(f"/campaigns/{cid}/tiles/{t}/files",
                                                                 headers=h).json()["data"]}
                assert got == want
            r = http.get(f"/results/{job_id}/iiif/colour/full/64,/0/default.jpg", headers=h)
            assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    finally:
        assert stop(proc) == 0
