"""The service under attack, second round (issue 32, deliver 2): a stopped job frees its cores.

A job inside one long computation (the probe's ``lts_starts`` 10^7) kept a core busy after cancel:
dask cannot interrupt a thread. The runner now restarts the workers running the job's task and the
tasks it spawned (:mod:`workers.runtime.lineage`), so their processes, and the loops in them, are gone
within the stated time: ``job_stop_grace_seconds`` + ``job_poll_seconds`` + 2 s. The service runs
a LocalCluster of worker processes (nannies), as it does by default.
"""

from __future__ import annotations

import time
from pathlib import Path

import psutil

from tests.api.helpers import PREFIX, campaign, capture_files, lambert_capture, new_institution, upload_files, wait_for

GRACE, POLL = 2.0, 0.2
STATED = GRACE + POLL + 2.0  # the nanny asks the worker to close and kills it 1 s later


def _service(make_client, workers: int, **settings):
    client = make_client(run_jobs=True, cluster_processes=True, cluster_workers=workers, job_poll_seconds=POLL,
                         job_stop_grace_seconds=GRACE, job_function="tests.api.jobfuncs:spin", **settings)
    wait_for(lambda: client.get(f"{PREFIX}/health").json()["jobs"] == "running", 120, what="dask to start")
    return client, new_institution(client, "A")


def _submit(client, h, tmp_path, name: str) -> str:
    cid = campaign(client, h, name=name)
    upload_files(client, h, cid, capture_files(lambert_capture(tmp_path / f"cap-{name}", n=8)))
    r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"export": False}, headers=h)
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _burning(client, n: int) -> list[int]:
    """The pids of the ``n`` processes burning a core for the spin job (written by its tasks)."""
    data = Path(client.app.state.settings.data_dir)
    files = wait_for(lambda: (f := sorted(data.rglob("spin-*.pid"))) and len(f) == n and f, 90, 0.1,
                     f"{n} burning tasks")
    time.sleep(0.3)
    return [int(f.read_text()) for f in files]


def _alive(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def _freed(pids: list[int], seconds: float) -> float:
    """Seconds until no process of ``pids`` is left (fails after ``seconds``)."""
    t0 = time.monotonic()
    wait_for(lambda: not any(_alive(p) for p in pids), seconds, 0.05, f"the burning workers {pids} to go")
    return time.monotonic() - t0


def _cancel_frees(client, h, job: str, pids: list[int], what: str) -> None:
    """Cancel ``job``: it ends cancelled, and ``pids`` are gone within the stated time (printed)."""
    t0 = time.monotonic()
    assert client.post(f"{PREFIX}/jobs/{job}/cancel", headers=h).status_code == 202
    seconds = _freed(pids, STATED + 10)
    print(f"{what}: cancel to freed: {time.monotonic() - t0:.2f} s")
    assert seconds < STATED, seconds
    assert client.get(f"{PREFIX}/jobs/{job}", headers=h).json()["status"] == "cancelled"


def _logs(client, h, job) -> list[str]:
    return [e["message"] for e in client.get(f"{PREFIX}/jobs/{job}/logs", headers=h).json()["data"]]


def test_cancel_frees_the_cores_of_a_job_and_of_the_tasks_it_spawned(make_client, tmp_path):
    """The job waits on a task that burns a core and submitted another that burns the other core
    (two workers): cancel ends the job, and both worker processes are gone within the stated time; the
    restarted cluster then runs a new job."""
    client, h = _service(make_client, 2)
    job = _submit(client, h, tmp_path, "spin-2")
    pids = _burning(client, 2)
    assert len(set(pids)) == 2 and all(_alive(p) for p in pids), pids  # one per worker
    _cancel_frees(client, h, job, pids, "spin")
    wait_for(lambda: any(m.startswith("stopped its tasks: restarted dask worker(s)") for m in _logs(client, h, job)),
             10, what="the log of the restart")
    other = _submit(client, h, tmp_path, "steps-2")
    end = wait_for(lambda: (j := client.get(f"{PREFIX}/jobs/{other}", headers=h).json())["status"] in
                   ("succeeded", "failed") and j, 60, 0.1, "the next job")
    assert end["status"] == "succeeded", end


def test_the_time_limit_frees_the_cores_the_same_way(make_client, tmp_path):
    """Nobody cancels: past job_time_limit_seconds (3 s) the job fails naming the limit and its burning
    worker process is gone within the limit plus the stated time of its start."""
    client, h = _service(make_client, 1, job_time_limit_seconds=3)
    job = _submit(client, h, tmp_path, "spin-1")
    pids = _burning(client, 1)
    started = client.get(f"{PREFIX}/jobs/{job}", headers=h).json()["started_at"]
    from datetime import datetime, timezone

    ran = (datetime.now(timezone.utc) - datetime.fromisoformat(started).replace(tzinfo=timezone.utc)).total_seconds()
    seconds = _freed(pids, 3 + STATED + 10)
    print(f"start to freed: {ran + seconds:.2f} s (limit 3 s)")
    assert ran + seconds < 3 + STATED, (ran, seconds)
    end = client.get(f"{PREFIX}/jobs/{job}", headers=h).json()
    assert end["status"] == "failed" and "job_time_limit_seconds" in end["error"], end


def test_another_jobs_task_on_a_restarted_worker_is_run_again(make_client, tmp_path):
    """One worker runs both a steady job and the spin job; cancelling the spin job restarts that worker,
    killing the steady job's attempt with it: dask runs its task again, and the job succeeds with
    two attempt starts (its attempts count stays 1: the runner did not re-queue it)."""
    client, h = _service(make_client, 1)
    steady = _submit(client, h, tmp_path, "steps-25")
    wait_for(lambda: client.get(f"{PREFIX}/jobs/{steady}", headers=h).json()["step"] == "step 2", 60,
             what="the steady job to be under way")
    job = _submit(client, h, tmp_path, "spin-1")
    pids = _burning(client, 1)
    assert client.post(f"{PREFIX}/jobs/{job}/cancel", headers=h).status_code == 202
    _freed(pids, STATED + 10)
    end = wait_for(lambda: (j := client.get(f"{PREFIX}/jobs/{steady}", headers=h).json())["status"] in
                   ("succeeded", "failed", "cancelled") and j, 90, 0.2, "the steady job to end")
    logs = _logs(client, h, steady)
    assert end["status"] == "succeeded" and end["attempts"] == 1, (end, logs)
    assert sum(m.startswith("attempt started") for m in logs) == 2, logs


def test_the_probes_lts_job_is_stopped_by_cancel_and_its_cores_freed(make_client, tmp_path):
    """The probe's case with the real run_campaign: an lts fit at the largest accepted values (500
    starts, 200 C-steps) on blocks of 16 x 16 pixels keeps both workers busy; cancel ends the job, the
    two worker processes are gone within the stated time, and the new ones are idle (nothing of the job
runs again)."""
    import os

    client = make_client(run_jobs=True, cluster_processes=True, cluster_workers=2, job_poll_seconds=POLL,
                         job_stop_grace_seconds=GRACE)
    wait_for(lambda: client.get(f"{PREFIX}/health").json()["jobs"] == "running", 120, what="dask to start")
    h = new_institution(client, "A")
    cid = campaign(client, h)
    upload_files(client, h, cid, capture_files(lambert_capture(tmp_path / "cap", n=12, size=64)))
    params = {"fit": {"solver": "lts", "lts_starts": 500, "lts_max_iter": 200}, "fit_chunk": 16}
    r = client.post(f"{PREFIX}/campaigns/{cid}/jobs", json={"params": params, "export": False}, headers=h)
    assert r.status_code == 202, r.text
    job = r.json()["id"]
    dask = client.app.state.runner.client
    pids = list(dask.run(os.getpid).values())
    procs = [psutil.Process(p) for p in pids]
    for p in procs:
        p.cpu_percent()

    def busy() -> bool:  # both workers fit blocks (a core each)
        time.sleep(0.5)
        load = [p.cpu_percent() for p in procs]  # both, for the next window
        return "block" in client.get(f"{PREFIX}/jobs/{job}", headers=h).json()["step"] and min(load) > 30

    wait_for(busy, 120, 0, "both workers to fit blocks")
    _cancel_frees(client, h, job, pids, "lts")
    dask.wait_for_workers(2, timeout=60)
    fresh = [psutil.Process(p) for p in dask.run(os.getpid).values()]
    for p in fresh:
        p.cpu_percent()

    def idle() -> bool:  # over 1 s, once they have started (a new worker runs its preload)
        time.sleep(1.0)
        return all(p.cpu_percent() < 20 for p in fresh)

    wait_for(idle, 10, 0, "the new workers to be idle")
