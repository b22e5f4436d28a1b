"""One attempt of a job, as a task on a dask worker: :func:`execute_job`.

The attempt runs the job (:func:`workers.job.run_job`) and writes its progress, step, heartbeat, log
and final state straight into the database, every write guarded by the attempt's ``owner`` token:

* a stale attempt (cancelled, re-queued, taken over) notices at its next progress call that it no
  longer owns the row and stops (:class:`workers.job.JobStopped`), writing nothing more;
* an attempt past ``job_time_limit_seconds`` stops at its next progress call, failed, naming the limit;
* an attempt that fails while its dask worker is closing (the scheduler gone) writes nothing: its
  lease runs out and the job is re-run;
* a library error fails the job with its message, any other with an error id (:mod:`api.errors`);
* warnings logged by the attempt's own thread go into the job's log.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import traceback
import uuid
from contextlib import contextmanager
from typing import NamedTuple

from distributed import secede
from sqlalchemy import Engine, select, update
from sqlalchemy.orm import Session, sessionmaker

from api import models
from api.db import make_engine, make_sessionmaker
from api.errors import rule_of, tenant_message
from api.jobs.records import TIME_LIMIT, add_log, over_time, utcnow
from api.jobs.stopping import Spawned
from workers.job import JobSpec, JobStopped, run_job
from workers.runtime.lineage import current_task
from workers.store.worker import worker_closing

logger = logging.getLogger(__name__)

__all__ = ["Attempt", "execute_job"]

_engines: dict[str, Engine] = {}
_engines_lock = threading.Lock()


def _task_engine(url: str) -> sessionmaker[Session]:
    """One engine per database and worker process, shared by the attempts it runs."""
    with _engines_lock:
        if url not in _engines:
            _engines[url] = make_engine(url)
        return make_sessionmaker(_engines[url])


class _ThreadLogHandler(logging.Handler):
    """Collects warnings logged by the job's own thread (the orchestration of run_campaign)."""

    def __init__(self, thread_id: int):
        super().__init__(level=logging.WARNING)
        self.thread_id = thread_id
        self.records: list[tuple[str, str]] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.thread == self.thread_id and not record.name.startswith("api.jobs") and len(self.records) < 1000:
            self.records.append((record.levelname.lower(), f"{record.name}: {record.getMessage()}"))


class Outcome(NamedTuple):
    """How an attempt ended: the job's state (or ``stale``: write nothing), its row's values, the log line."""

    status: str
    values: dict
    message: str
    level: str


def execute_job(job_id: str, owner: str, database_url: str, job: dict, scheduler: str | None,
                heartbeat_seconds: float, time_limit: float | None = None) -> str:
    """Run one attempt of a job (on a dask worker). Returns the final status it wrote (or 'stale').

    ``job`` is the job's description (:class:`workers.job.JobSpec`'s fields), validated here, so a bad
    one fails the job; ``scheduler`` is the cluster the job's own tasks go to."""
    try:
        secede()  # long-running: free the worker's slot for the job's own dask tasks
    except ValueError:  # not on a dask worker (called directly)
        pass
    attempt = Attempt(job_id, owner, _task_engine(database_url), scheduler, time_limit)
    if not attempt.write({}, log=f"attempt started on {socket.gethostname()} (pid {os.getpid()})"):
        return "stale"
    handler = _ThreadLogHandler(threading.get_ident())
    logging.getLogger().addHandler(handler)
    try:
        with attempt.beating(heartbeat_seconds):
            outcome = attempt.run(job)
    finally:
        logging.getLogger().removeHandler(handler)
    status = attempt.finish(outcome, handler.records)
    attempt.spawned.stop(attempt.factory, job_id)
    return status


class Attempt:
    """The attempt's state (its step, the steps done, why it must stop) and its writes to the job's row."""

    def __init__(self, job_id: str, owner: str, factory: sessionmaker[Session], scheduler: str | None,
                 time_limit: float | None):
        self.job_id, self.owner, self.factory = job_id, owner, factory
        self.scheduler, self.time_limit = scheduler, time_limit
        self.spawned = Spawned(current_task(), scheduler)
        self.step, self.steps_done, self.fraction = "", [], 0.0
        self.stop: str | None = None
        self.began, self.last_write = time.monotonic(), 0.0
        self.lock = threading.Lock()

    def _mine(self):
        return update(models.Job).where(models.Job.id == self.job_id, models.Job.owner == self.owner)

    def write(self, values: dict, *, log: str | None = None, level: str = "info") -> bool:
        """Update the job's row (and its heartbeat) if this attempt still owns it; notes a cancel."""
        with self.lock, self.factory() as s:
            n = s.execute(self._mine().values(heartbeat_at=utcnow(), **values)).rowcount
            if n and log:
                add_log(s, self.job_id, log, level)
            row = s.execute(select(models.Job.cancel_requested).where(models.Job.id == self.job_id)).first()
            s.commit()
        if not n:
            self.stop = self.stop or "the attempt no longer owns the job (re-queued or taken over)"
        elif row is not None and row[0]:
            self.stop = self.stop or "cancelled"
        return bool(n)

    def note(self, message: str, level: str = "info") -> None:
        self.write({}, log=message, level=level)

    def progress(self, fraction: float, step: str) -> None:
        """The job's progress callback: monotone fraction, a log line per new step; raises
        :class:`JobStopped` when the attempt must stop."""
        fraction = min(max(float(fraction), 0.0), 1.0) if fraction == fraction else 0.0
        self.fraction = fraction = max(fraction, self.fraction)  # monotone for the client
        step = str(step)[:200]
        now = time.monotonic()
        values: dict = {"progress": fraction, "step": step}
        log = None
        coarse = step.split(":")[0].strip()  # "fit t00: fit: block 3/40" -> "fit t00"
        if coarse != self.step:
            if self.step and self.step not in self.steps_done:
                self.steps_done.append(self.step)
            values["steps_done"] = list(self.steps_done)
            self.step = coarse
            log = f"step: {step}"
        if log or now - self.last_write > 0.25 or fraction >= 1.0:
            self.last_write = now
            self.write(values, log=log)
        if self.time_limit is not None and now - self.began > self.time_limit:
            self.stop = self.stop or TIME_LIMIT
        if self.stop:
            self.spawned.find()
            raise JobStopped(self.stop)

    @contextmanager
    def beating(self, seconds: float):
        """A heartbeat every ``seconds`` while the block runs (the job's lease)."""
        stop = threading.Event()

        def beat() -> None:
            while not stop.wait(seconds):
                try:
                    self.write({})
                except Exception:  # a busy database: try again at the next beat, well within the lease
                    logger.warning("job %s: heartbeat failed", self.job_id, exc_info=True)

        beater = threading.Thread(target=beat, name=f"heartbeat-{self.job_id}", daemon=True)
        beater.start()
        try:
            yield
        finally:
            stop.set()

    def run(self, job: dict) -> Outcome:
        """Run the job to its end; how it ended."""
        campaign = str(job.get("campaign", ""))
        try:
            with self.factory() as s:
                self.steps_done = list(s.get(models.Job, self.job_id).steps_done or [])
            spec = JobSpec.model_validate(job)
            result = run_job(spec, scheduler=self.scheduler, progress=self.progress, note=self.note,
                             label=f"job-{self.job_id}")
        except Exception as exc:  # stopped on purpose, or the job failed
            return self.failed(exc, campaign)
        return Outcome("succeeded", {"progress": 1.0, "result_path": result, "error": None}, "finished", "info")

    def failed(self, exc: Exception, campaign: str) -> Outcome:
        """How an attempt that raised ``exc`` ended: stopped, stale (left to be re-run) or failed."""
        reason = exc.reason if isinstance(exc, JobStopped) else self.stop  # the job may wrap our stop
        if reason == "cancelled":
            return Outcome("cancelled", {}, "cancelled at step " + (self.step or "start"), "info")
        if reason == TIME_LIMIT:
            message = over_time(self.time_limit, self.step)
            return Outcome("failed", {"error": message}, message, "error")
        if reason:
            return Outcome("stale", {}, "", "")
        if worker_closing():  # this attempt's worker is closing (its scheduler gone): its error is the
            logger.warning("job %s: the attempt's worker closed under it (%s: %s); left to be re-run",  # cluster's
                           self.job_id, type(exc).__name__, exc)
            return Outcome("stale", {}, "", "")  # the job's lease runs out and the job is re-run, not failed
        error_id = uuid.uuid4().hex[:12]
        logger.error("job %s failed (error id %s)\n%s", self.job_id, error_id, traceback.format_exc())
        text = tenant_message(exc, campaign)
        error = text if rule_of(exc).said else f"{text} (error id {error_id})"  # the input's fault: said in full
        return Outcome("failed", {"error": error[:4000]}, f"failed at step {self.step or 'start'}: {text} (error id "
                       f"{error_id}; the details are in the server's log)", "error")

    def finish(self, outcome: Outcome, records: list[tuple[str, str]]) -> str:
        """Write the job's end (with the warnings its thread logged) if this attempt still owns it."""
        if outcome.status == "stale":
            return "stale"
        done = self.steps_done + ([self.step] if outcome.status == "succeeded" and self.step
                                  and self.step not in self.steps_done else [])
        with self.lock, self.factory() as s:
            n = s.execute(self._mine().values(status=outcome.status, finished_at=utcnow(), heartbeat_at=utcnow(),
                                              owner=None, steps_done=done, **outcome.values)).rowcount
            if n:
                for level, text in records:
                    add_log(s, self.job_id, text, level)
                add_log(s, self.job_id, outcome.message, outcome.level)
            s.commit()
        return outcome.status if n else "stale"
