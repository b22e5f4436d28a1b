"""The job runner: one per service process, it claims queued jobs and submits their attempts to dask.

A :class:`JobRunner` submits :func:`api.jobs.attempt.execute_job` for each job it claims to the
cluster of :func:`workers.runtime.cluster.get_client`: a ``LocalCluster`` the service starts, an existing
scheduler (``TESSERA_CLUSTER=tcp://...``), or a SLURM / Kubernetes cluster
(``TESSERA_CLUSTER=slurm|kubernetes`` + ``TESSERA_CLUSTER_CONFIG``). Each tick it also

* re-queues the jobs whose attempt stopped heart-beating for ``job_lease_seconds`` (a task that
  died with its service, its LocalCluster), or fails them after ``job_max_attempts``; a service
  restart with an external scheduler finds its tasks still heart-beating: re-attached;
* ends its jobs that were cancelled or ran past ``job_time_limit_seconds`` and did not stop
  themselves within ``job_stop_grace_seconds``, and restarts the workers computing their tasks
  (:func:`api.jobs.stopping.stop_tasks`);
* deletes the expired incomplete uploads (:func:`api.uploads.expire_uploads`);
* hands the ended jobs' callbacks to their pool (:class:`api.jobs.delivery.CallbackDelivery`).

At most ``max_concurrent_jobs`` jobs of one institution run at once; the rest wait queued. A clean
stop re-queues the jobs on the service's own cluster at once.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from datetime import timedelta, timezone

from distributed import fire_and_forget
from sqlalchemy import func, select, update
from sqlalchemy.orm import Session, sessionmaker

from api import models
from api.jobs.attempt import execute_job
from api.jobs.delivery import CallbackDelivery
from api.jobs.records import add_log, over_time, utcnow
from api.jobs.stopping import stop_tasks
from api.limits import prune
from api.settings import Settings
from api.storage import Storage
from api.uploads import expire_uploads
from workers.runtime.backends import load_cluster_config, resolve_cluster
from workers.runtime.cluster import get_client
from workers.runtime.lineage import running_workers

logger = logging.getLogger(__name__)

__all__ = ["JobRunner"]


class JobRunner:
    """Claims queued jobs, submits them to dask, re-queues lost ones, sends callbacks."""

    def __init__(self, settings: Settings, factory: sessionmaker[Session], storage: Storage,
                 secret: bytes = b""):
        self.settings = settings
        self.factory = factory
        self.storage = storage
        self.id = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self._stop = threading.Event()
        #: the ended jobs' callbacks, signed with keys derived from ``secret`` (the service's key)
        self.callbacks = CallbackDelivery(settings, factory, secret, self._stop)
        self._thread: threading.Thread | None = None
        self._futures: dict[str, object] = {}  # owner token -> dask future
        self._stopping: dict[str, float] = {}  # job id -> when its cancel was first seen (monotonic)
        self._freeing = ThreadPoolExecutor(1, thread_name_prefix="tessera-job-stop")  # restarts workers
        self.client = None
        self.cluster = None
        self.address: str | None = None
        self.error: str | None = None
        self._last_expiry = 0.0

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive() and self.client is not None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="tessera-job-runner", daemon=True)
        self._thread.start()

    def _connect(self) -> None:
        spec = resolve_cluster(self.settings.cluster, self.settings.scheduler)
        self.client = get_client(spec, n_workers=self.settings.cluster_workers,
                                 processes=self.settings.cluster_processes, timeout="20s",
                                 config=load_cluster_config(self.settings.cluster_config), set_as_default=False)
        self.cluster = self.client.cluster  # None on an existing scheduler: not ours to close
        self.address = self.client.scheduler.address
        logger.info("job runner %s on dask %s", self.id, self.address)

    def _loop(self) -> None:
        try:
            self._connect()
        except Exception as exc:  # keep the service up; health reports the runner off
            self.error = f"cannot start dask: {exc}"
            logger.error(self.error)
            return
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception:  # a bad tick must not kill the runner
                logger.exception("job runner tick failed")
            self._stop.wait(self.settings.job_poll_seconds)

    # one round of bookkeeping; public so tests can drive it
    def tick(self) -> None:
        if time.monotonic() - self._last_expiry > min(60.0, self.settings.upload_idle_seconds / 4):
            self._last_expiry = time.monotonic()
            with self.factory() as s:
                n = expire_uploads(s, self.storage, self.settings)
                prune(s.get_bind())
            if n:
                logger.info("deleted %d expired incomplete uploads", n)
        self._reap_stale()
        self._stop_overdue()
        self._watch_futures()
        self._claim_queued()
        self.callbacks.send()

    def _claim_queued(self) -> None:
        with self.factory() as s:
            queued = s.scalars(select(models.Job).where(models.Job.status == "queued")
                               .order_by(models.Job.created_at).limit(200)).all()
            running = dict(s.execute(select(models.Job.institution_id, func.count()).where(
                models.Job.status == "running").group_by(models.Job.institution_id)).all())
            for job in queued:
                if not job.cancel_requested and running.get(job.institution_id, 0) >= self.settings.max_concurrent_jobs:
                    continue  # max_concurrent_jobs of this institution run already: it waits its turn
                owner = self._take(s, job)
                if owner is None:
                    continue
                try:
                    description = self._description(job)
                except OSError as exc:  # the job's folder cannot be made: that is the job's error
                    self._fail_before_start(s, job.id, owner, exc)
                    continue
                running[job.institution_id] = running.get(job.institution_id, 0) + 1
                future = self.client.submit(
                    execute_job, job.id, owner, self.settings.sqlalchemy_url, description, self.address,
                    max(self.settings.job_lease_seconds / 4, 0.2), time_limit=self.settings.job_time_limit_seconds,
                    key=f"tessera-job-{job.id}-{owner.rpartition('/')[2]}", pure=False)
                fire_and_forget(future)  # it runs on even if this service (its client) goes away
                self._futures[owner] = (job.id, future)

    def _take(self, s: Session, job: models.Job) -> str | None:
        """Claim a queued ``job`` for an attempt of this runner (its owner token), or end a cancelled one
        (None; None too when another runner took it first)."""
        if job.cancel_requested:
            s.execute(update(models.Job).where(models.Job.id == job.id, models.Job.status == "queued")
                      .values(status="cancelled", finished_at=utcnow()))
            add_log(s, job.id, "cancelled before it started")
            s.commit()
            return None
        attempt = job.attempts + 1
        owner = f"{self.id}/{attempt}"
        n = s.execute(update(models.Job).where(models.Job.id == job.id, models.Job.status == "queued")
                      .values(status="running", owner=owner, attempts=attempt, heartbeat_at=utcnow(),
                              started_at=job.started_at or utcnow())).rowcount
        if not n:
            s.rollback()
            return None
        done = ", ".join(job.steps_done or []) or "none"
        add_log(s, job.id, f"attempt {attempt} submitted to dask {self.address} (steps done: {done})")
        s.commit()
        return owner

    def _description(self, job: models.Job) -> dict:
        """The job's description (:class:`workers.job.JobSpec`'s fields, validated by the attempt): its
        files under ``data_dir``, or their URLs in the store (no shared file system needed)."""
        campaign = self.storage.capture_dir(job.institution_id, job.campaign_id)
        out = self.storage.job_dir(job.institution_id, job.campaign_id, job.id) / "result"
        store = self.storage.job_store()
        if store is None:
            out.parent.mkdir(parents=True, exist_ok=True)
            where = {"campaign": str(campaign), "out": str(out)}
        else:
            where = {"campaign": self.storage.url_of(campaign), "out": self.storage.url_of(out), "store": store}
        return {**where, "params": dict(job.params or {}), "export": bool(job.export),
                "function": self.settings.job_function}

    def _fail_before_start(self, s: Session, job_id: str, owner: str, exc: OSError) -> None:
        error_id = uuid.uuid4().hex[:12]
        logger.error("job %s: cannot prepare its folder (error id %s)", job_id, error_id, exc_info=exc)
        reason = exc.strerror or type(exc).__name__
        text = (f"{type(exc).__name__}: cannot create the job's folder on the server ({reason}); the operator "
                f"must fix the data folder's permissions or space (error id {error_id})")
        n = s.execute(update(models.Job).where(models.Job.id == job_id, models.Job.owner == owner).values(
            status="failed", owner=None, error=text, finished_at=utcnow())).rowcount
        if n:
            add_log(s, job_id, f"failed at step start: {text}", "error")
        s.commit()

    def _watch_futures(self) -> None:
        now = utcnow()
        for owner, (job_id, future) in list(self._futures.items()):
            if not future.done():
                with self.factory() as s:  # the task may still wait for a thread: keep its lease
                    s.execute(update(models.Job).where(models.Job.id == job_id, models.Job.owner == owner)
                              .values(heartbeat_at=now))
                    s.commit()
                continue
            del self._futures[owner]
            if future.status != "error":
                continue
            exc = future.exception()
            with self.factory() as s:
                job = s.get(models.Job, job_id)
                if job is None or job.owner != owner:
                    continue
                text = f"{type(exc).__name__}: {exc}"
                if type(exc).__name__ == "KilledWorker" and job.attempts < self.settings.job_max_attempts:
                    job.status, job.owner = "queued", None
                    add_log(s, job_id, f"the dask worker died ({text}); re-queued", "warning")
                else:
                    job.status, job.owner, job.error, job.finished_at = "failed", None, text[:4000], now
                    add_log(s, job_id, f"failed outside the job: {text}", "error")
                s.commit()

    def _stop_overdue(self) -> None:
        """End this runner's running jobs that were cancelled, or ran past ``job_time_limit_seconds``, and
        whose attempt has not stopped itself (at its next progress step) within ``job_stop_grace_seconds``:
        the job's row ends (cancelled / failed), the attempt loses its ownership (it writes nothing more)
        and :meth:`_free` stops its tasks."""
        if not self._futures:
            return
        now = utcnow()
        limit, grace = self.settings.job_time_limit_seconds, self.settings.job_stop_grace_seconds
        with self.factory() as s:
            for owner, (job_id, future) in list(self._futures.items()):
                job = s.get(models.Job, job_id)
                if job is None or job.owner != owner or job.status != "running":
                    continue
                started = job.started_at if job.started_at.tzinfo else job.started_at.replace(tzinfo=timezone.utc)
                if job.cancel_requested:
                    since = self._stopping.setdefault(job_id, time.monotonic())
                    if time.monotonic() - since < grace:
                        continue
                    values = {"status": "cancelled"}
                    message = f"cancelled at step {job.step or 'start'} (stopped by the runner)"
                elif (now - started).total_seconds() > limit + grace:
                    message = over_time(limit, job.step)
                    values = {"status": "failed", "error": message}
                else:
                    continue
                n = s.execute(update(models.Job).where(models.Job.id == job_id, models.Job.owner == owner)
                              .values(owner=None, finished_at=now, **values)).rowcount
                if n:
                    add_log(s, job_id, message, "info" if values["status"] == "cancelled" else "error")
                s.commit()
                self._stopping.pop(job_id, None)
                del self._futures[owner]
                self._freeing.submit(self._free, job_id, future)

    def _free(self, job_id: str, future) -> None:
        """Stop a stopped job's tasks (in the runner's pool, so the tick does not wait): find the workers
        running its task and what that spawned (:func:`workers.runtime.lineage.running_workers`), cancel its
        future and restart those workers (:func:`stop_tasks`)."""
        try:
            workers = running_workers(self.client, future.key)
            self.client.cancel(future, force=True)
            stop_tasks(self.client, self.factory, job_id, workers)
        except Exception:  # a dying cluster: its workers go with it
            logger.exception("job %s: stopping its tasks failed", job_id)

    def _reap_stale(self) -> None:
        limit = utcnow() - timedelta(seconds=self.settings.job_lease_seconds)
        mine = {owner for owner in self._futures}
        with self.factory() as s:
            stale = s.scalars(select(models.Job).where(models.Job.status == "running",
                                                       models.Job.heartbeat_at < limit)).all()
            for job in stale:
                if job.owner in mine:
                    continue
                if job.cancel_requested:
                    values = {"status": "cancelled", "owner": None, "finished_at": utcnow()}
                    message = "cancelled (its attempt had stopped)"
                elif job.attempts >= self.settings.job_max_attempts:
                    values = {"status": "failed", "owner": None, "finished_at": utcnow(),
                              "error": f"lost {job.attempts} times (no heartbeat for "
                                       f"{self.settings.job_lease_seconds:g} s)"}
                    message = values["error"]
                else:
                    values = {"status": "queued", "owner": None}
                    message = (f"no heartbeat for {self.settings.job_lease_seconds:g} s during step "
                               f"{job.step or 'start'}: re-queued")
                n = s.execute(update(models.Job).where(models.Job.id == job.id, models.Job.owner == job.owner,
                                                       models.Job.status == "running").values(**values)).rowcount
                if n:
                    add_log(s, job.id, message, "warning")
            s.commit()

    def stop(self) -> None:
        """Clean stop: close dask; jobs on the service's own cluster are re-queued at once.

        With an external scheduler the tasks keep running there and keep writing their state: the
        next service finds them heart-beating (re-attached) and nothing is re-queued.
        """
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
        self.callbacks.shutdown()
        self._freeing.shutdown(wait=True, cancel_futures=True)
        owners = list(self._futures) if self.cluster is not None else []
        if owners:
            with self.factory() as s:
                for owner in owners:
                    job_id = self._futures[owner][0]
                    n = s.execute(update(models.Job).where(models.Job.id == job_id, models.Job.owner == owner,
                                                           models.Job.status == "running")
                                  .values(status="queued", owner=None)).rowcount
                    if n:
                        job = s.get(models.Job, job_id)
                        add_log(s, job_id, f"service stopped during step {job.step or 'start'}: "
                                           "re-queued, it runs again when a service starts", "warning")
                s.commit()
        self._futures.clear()
        try:
            if self.client is not None:
                self.client.close(timeout=10)
            if self.cluster is not None:
                self.cluster.close(timeout=10)
        except Exception:  # closing a dying cluster may raise; the process is going away
            logger.warning("closing dask failed", exc_info=True)
