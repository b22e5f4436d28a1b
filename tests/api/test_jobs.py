"""The job machinery through HTTP: queued -> dask -> progress -> done, failure, cancel, callback, re-run.

These use ``tests.api.jobfuncs`` (run_campaign's signature, quick and deterministic); the real
pipeline runs in the end-to-end tests.
"""

from __future__ import annotations

import json
import threading
from datetime import datetime, timedelta, timezone
from http.server import BaseHTTPRequestHandler, HTTPServer

import pytest
from fastapi.testclient import TestClient

from api.main import create_app
from tests.api.helpers import PREFIX, capture_files, files_payload, lambert_capture, new_institution, wait_for
from tests.api.jobfuncs import KNOBS


@pytest.fixture
def job_client(settings):
    s = settings.model_copy(update={"run_jobs": True, "cluster_processes": False, "cluster_workers": 1,
                                    "job_function": "tests.api.jobfuncs:quick", "job_poll_seconds": 0.05,
                                    "job_lease_seconds": 2.0, "callback_allow_hosts": ["127.0.0.1"],
                                    "callback_backoff_seconds": 0.1})
    with TestClient(create_app(s)) as c:
        wait_for(lambda: c.get(f"{PREFIX}/health").json()["jobs"] == "running", 60, what="dask to start")
        yield c


@pytest.fixture
def ready(job_client, tmp_path):
    h = new_institution(job_client, "J")
    c = job_client.post(f"{PREFIX}/campaigns", json={"name": "c", "tiles": [{"name": "t00"}]}, headers=h).json()
    cap = capture_files(lambert_capture(tmp_path / "cap"))
    r = job_client.post(f"{PREFIX}/campaigns/{c['id']}/tiles/t00/files", files=files_payload(cap), headers=h)
    assert r.status_code == 201
    return job_client, h, c["id"]


def _wait_status(client, h, job_id, statuses, timeout=60):
    return wait_for(lambda: (j := client.get(f"{PREFIX}/jobs/{job_id}", headers=h).json())["status"] in statuses
                    and j, timeout, what=f"job {job_id} to reach {statuses}")


def knobs(monkeypatch, **values):
    """The stand-in job's own knobs (tests.api.jobfuncs.quick), for the jobs submitted next."""
    monkeypatch.setenv(KNOBS, json.dumps(values))


def test_job_runs_on_dask_and_reports_progress(ready, monkeypatch):
    client, h, cid = ready
    knobs(monkeypatch, steps=4, delay=0.05)
    r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"export": False}, headers=h)
    assert r.status_code == 202 and r.json()["status"] == "queued"
    assert r.headers["Location"] == f"{PREFIX}/jobs/{r.json()['id']}"
    job_id = r.json()["id"]
    seen = set()

    def poll():
        j = client.get(f"{PREFIX}/jobs/{job_id}", headers=h).json()
        seen.add((j["status"], j["step"]))
        return j["status"] in ("succeeded", "failed") and j

    job = wait_for(poll, 60, 0.02, "the job to end")
    assert job["status"] == "succeeded", job
    assert job["progress"] == 1.0 and job["step"] == "done" and job["attempts"] == 1
    assert job["steps_done"] == ["step 0", "step 1", "step 2", "step 3", "done"]
    assert any(s == "running" for s, _ in seen)
    logs = [e["message"] for e in client.get(f"{PREFIX}/jobs/{job_id}/logs", headers=h).json()["data"]]
    assert logs[0].startswith("queued") and any(m.startswith("attempt started") for m in logs)
    assert "step: step 2" in logs and logs[-1] == "finished"
    # while it ran the campaign was frozen; now it is free again
    assert client.post(f"{PREFIX}/campaigns/{cid}/tiles", json={"name": "t01"}, headers=h).status_code == 201


def test_campaign_is_frozen_while_a_job_runs(ready, monkeypatch):
    client, h, cid = ready
    knobs(monkeypatch, steps=50, delay=0.1)
    job_id = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={}, headers=h).json()["id"]
    r = client.post(f"{PREFIX}/campaigns/{cid}/tiles/t00/files", files=[("files", ("x.png", b"x"))], headers=h)
    assert r.status_code == 409 and job_id in r.json()["detail"]
    r = client.delete(f"{PREFIX}/campaigns/{cid}", headers=h)
    assert r.status_code == 409
    r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={}, headers=h)
    assert r.status_code == 409
    _wait_status(client, h, job_id, ("running",))
    r = client.post(f"{PREFIX}/jobs/{job_id}/cancel", headers=h)
    assert r.status_code == 202 and r.json()["cancel_requested"] is True
    job = _wait_status(client, h, job_id, ("cancelled", "succeeded", "failed"))
    assert job["status"] == "cancelled" and job["progress"] < 1.0
    logs = [e["message"] for e in client.get(f"{PREFIX}/jobs/{job_id}/logs", headers=h).json()["data"]]
    assert "cancel requested" in logs and any(m.startswith("cancelled at step") for m in logs)
    r = client.post(f"{PREFIX}/jobs/{job_id}/cancel", headers=h)
    assert r.status_code == 409 and "cancelled already" in r.json()["detail"]


def test_failed_job_keeps_its_message(ready, monkeypatch):
    client, h, cid = ready
    knobs(monkeypatch, fail=True)
    job_id = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={}, headers=h).json()["id"]
    job = _wait_status(client, h, job_id, ("failed", "succeeded"))
    assert job["status"] == "failed"
    assert job["error"] == "tile t00: 2 lights, a PTM needs at least 6: capture more images"
    logs = client.get(f"{PREFIX}/jobs/{job_id}/logs", headers=h).json()["data"]
    assert logs[-1]["level"] == "error" and "failed at step step 2" in logs[-1]["message"]


def test_callback_is_called_when_the_job_ends(ready):
    client, h, cid = ready
    got: list[dict] = []

    class Hook(BaseHTTPRequestHandler):
        def do_POST(self):  # the VRE is down the first time, then answers
            got.append(json.loads(self.rfile.read(int(self.headers["Content-Length"]))))
            self.send_response(503 if len(got) == 1 else 204)
            self.end_headers()

        def log_message(self, *args):
            pass

    server = HTTPServer(("127.0.0.1", 0), Hook)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{server.server_port}/hook"
        job_id = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"callback_url": url}, headers=h).json()["id"]
        wait_for(lambda: len(got) >= 2, 60, what="the callback and its retry")
        assert got[1]["id"] == job_id and got[1]["status"] == "succeeded" and got[1]["progress"] == 1.0
        job = wait_for(lambda: (j := client.get(f"{PREFIX}/jobs/{job_id}", headers=h).json())["callback_state"]
                       in ("delivered", "failed") and j, 10, what="callback state")
        assert job["callback_state"] == "delivered" and len(got) == 2
        logs = [e["message"] for e in client.get(f"{PREFIX}/jobs/{job_id}/logs", headers=h).json()["data"]]
        assert "callback delivered (2 attempts)" in logs
    finally:
        server.shutdown()


def test_lost_job_is_requeued_and_rerun(ready, monkeypatch):
    """A job whose attempt died (no heartbeat for the lease) runs again, keeping its steps done."""
    from api import models

    client, h, cid = ready
    knobs(monkeypatch, steps=2)
    first = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={}, headers=h).json()["id"]
    _wait_status(client, h, first, ("succeeded",))  # the submit wrote campaign.json
    # a dead service's attempt: running, heartbeat a minute old, a foreign owner
    with client.app.state.sessionmaker() as s:
        job = models.Job(institution_id=s.get(models.Campaign, cid).institution_id, campaign_id=cid,
                         status="running", owner="dead-host:1:x/1", attempts=1, params={},
                         heartbeat_at=datetime.now(timezone.utc) - timedelta(seconds=60), step="step 0",
                         steps_done=["ingest"])
        s.add(job)
        s.commit()
        job_id = job.id
    job = _wait_status(client, h, job_id, ("succeeded", "failed"))
    assert job["status"] == "succeeded" and job["attempts"] == 2
    assert job["steps_done"][0] == "ingest"
    logs = [e["message"] for e in client.get(f"{PREFIX}/jobs/{job_id}/logs", headers=h).json()["data"]]
    assert any("no heartbeat" in m and "re-queued" in m for m in logs)
    assert any(m.startswith("attempt 2 submitted") for m in logs)


def test_a_job_whose_worker_closes_under_it_is_run_again_not_failed(settings, tmp_path):
    """An attempt that fails while its dask worker is closing (its scheduler gone, or the worker
    stopped) writes nothing: dask runs the task again on the other worker, which finishes the job."""
    s = settings.model_copy(update={"run_jobs": True, "cluster_processes": False, "cluster_workers": 2,
                                    "job_function": "tests.api.jobfuncs:lose_worker", "job_poll_seconds": 0.05,
                                    "job_lease_seconds": 5.0})
    with TestClient(create_app(s)) as client:
        wait_for(lambda: client.get(f"{PREFIX}/health").json()["jobs"] == "running", 60, what="dask to start")
        h = new_institution(client, "L")
        c = client.post(f"{PREFIX}/campaigns", json={"name": "c", "tiles": [{"name": "t00"}]}, headers=h).json()
        cap = capture_files(lambert_capture(tmp_path / "cap"))
        assert client.post(f"{PREFIX}/campaigns/{c['id']}/tiles/t00/files", files=files_payload(cap),
                           headers=h).status_code == 201
        job_id = client.post(f"{PREFIX}/campaigns/{c['id']}/jobs", json={"export": False}, headers=h).json()["id"]
        job = _wait_status(client, h, job_id, ("succeeded", "failed"))
        logs = [e["message"] for e in client.get(f"{PREFIX}/jobs/{job_id}/logs", headers=h).json()["data"]]
        assert job["status"] == "succeeded", (job, logs)
        assert sum(m.startswith("attempt started") for m in logs) == 2, logs  # the lost run, then the rerun


def test_job_runs_in_worker_processes(settings, tmp_path, monkeypatch):
    """The service's default LocalCluster has worker processes: the task reaches the database from there."""
    from pathlib import Path

    monkeypatch.setenv("PYTHONPATH", str(Path(__file__).resolve().parents[2]))
    s = settings.model_copy(update={"run_jobs": True, "cluster_processes": True, "cluster_workers": 1,
                                    "job_function": "tests.api.jobfuncs:quick", "job_poll_seconds": 0.1})
    with TestClient(create_app(s)) as client:
        wait_for(lambda: client.get(f"{PREFIX}/health").json()["jobs"] == "running", 90, what="dask to start")
        h = new_institution(client, "P")
        cid = client.post(f"{PREFIX}/campaigns", json={"name": "c", "tiles": [{"name": "t00"}]}, headers=h).json()["id"]
        cap = capture_files(lambert_capture(tmp_path / "cap"))
        client.post(f"{PREFIX}/campaigns/{cid}/tiles/t00/files", files=files_payload(cap), headers=h)
        job_id = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"export": False}, headers=h).json()["id"]
        job = _wait_status(client, h, job_id, ("succeeded", "failed"), timeout=90)
        assert job["status"] == "succeeded", job
        logs = [e["message"] for e in client.get(f"{PREFIX}/jobs/{job_id}/logs", headers=h).json()["data"]]
        started = next(m for m in logs if m.startswith("attempt started"))
        import os

        assert f"(pid {os.getpid()})" not in started  # it ran in another process


def test_restarted_service_reattaches_to_jobs_on_an_external_scheduler(settings, tmp_path, monkeypatch):
    """With --scheduler, a job keeps running on the cluster while the service restarts: same attempt."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                      dashboard_address="127.0.0.1:0") as cluster:
        s = settings.model_copy(update={"run_jobs": True, "scheduler": cluster.scheduler_address,
                                        "job_function": "tests.api.jobfuncs:quick", "job_poll_seconds": 0.05,
                                        "job_lease_seconds": 3.0})
        with TestClient(create_app(s)) as client:
            wait_for(lambda: client.get(f"{PREFIX}/health").json()["jobs"] == "running", 60, what="the runner")
            h = new_institution(client, "X")
            cid = client.post(f"{PREFIX}/campaigns", json={"name": "c", "tiles": [{"name": "t00"}]},
                              headers=h).json()["id"]
            cap = capture_files(lambert_capture(tmp_path / "cap"))
            client.post(f"{PREFIX}/campaigns/{cid}/tiles/t00/files", files=files_payload(cap), headers=h)
            knobs(monkeypatch, steps=30, delay=0.2)
            job_id = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"export": False}, headers=h).json()["id"]
            _wait_status(client, h, job_id, ("running",))
            wait_for(lambda: client.get(f"{PREFIX}/jobs/{job_id}", headers=h).json()["step"] == "step 2", 30,
                     what="the job to be under way")
        # the service is down; the job goes on on the cluster
        with TestClient(create_app(s)) as client:
            job = _wait_status(client, h, job_id, ("succeeded", "failed", "cancelled"), timeout=60)
            assert job["status"] == "succeeded" and job["attempts"] == 1, job
            logs = [e["message"] for e in client.get(f"{PREFIX}/jobs/{job_id}/logs", headers=h).json()["data"]]
            assert not any("re-queued" in m for m in logs), logs
            assert sum(m.startswith("attempt started") for m in logs) == 1
