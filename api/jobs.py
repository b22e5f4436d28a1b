"""Jobs run on dask distributed, never in a request; their state lives in the database.

The request only writes a ``queued`` row. A :class:`JobRunner` (one per service process) claims
queued rows and submits :func:`execute_job` to the cluster of :func:`workers.runtime.cluster.get_client`:
a ``LocalCluster`` the service starts, an existing scheduler (``TESSERA_CLUSTER=tcp://...``), or a
SLURM / Kubernetes cluster (``TESSERA_CLUSTER=slurm|kubernetes`` + ``TESSERA_CLUSTER_CONFIG``). The task calls
``workers.campaign.run.run_campaign(campaign_dir, out, options=params, scheduler=address,
progress=progress)`` and writes progress, step, heartbeat, logs and the final state straight into
the database, guarded by the attempt's ``owner`` token, so that

* a service restart with an external scheduler finds the task still heart-beating: re-attached;
* a task that died with its service (its LocalCluster) stops heart-beating: after
  ``job_lease_seconds`` (at once after a clean stop, which re-queues its jobs) the job is queued
  again and re-run, with the same output folder and the list of steps already done;
* a stale attempt (cancelled, re-queued, taken over) notices at its next progress call that it no
  longer owns the row and stops, writing nothing;
* an attempt that fails while its dask worker is closing (the scheduler gone) writes nothing
  either: its lease runs out and the job is re-run.

When a job ends, the runner hands its public status to a bounded pool that POSTs it, signed, to the
job's callback URL (if any; public hosts only, :mod:`api.callbacks`), with retries and backoff.
At most ``max_concurrent_jobs`` jobs of one institution run at once; the rest wait queued.
"""

from __future__ import annotations

import importlib
import json
import logging
import os
import re
import shutil
import socket
import tempfile
import threading
import time
import traceback
import uuid
import zipfile
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timedelta, timezone
from functools import partial
from pathlib import Path

from distributed import Future, fire_and_forget, get_worker, secede
from fsspec.core import url_to_fs
from sqlalchemy import Engine, func, select, update
from sqlalchemy.orm import Session, sessionmaker

from api import models
from api.callbacks import CallbackRefused, institution_secret, post, resolve
from api.db import make_engine, make_sessionmaker
from api.limits import prune
from api.schemas.jobs import job_public
from api.settings import Settings
from api.storage import Storage
from pipeline.errors import CaptureError, FormatError, TesseraError
from pipeline.io.export_iiif import export_iiif
from pipeline.io.result import open_result, open_store_result
from pipeline.options import CampaignOptions
from workers.runtime.backends import load_cluster_config, resolve_cluster
from workers.runtime.cluster import client_for, get_client
from workers.runtime.lineage import current_task, restart_workers, running_workers
from workers.store.campaign import run_campaign_in_store
from workers.store.export import export_in_store
from storage.store import fetch_tree, push_tree, store_path
from workers.store.worker import worker_closing

logger = logging.getLogger(__name__)

TERMINAL = ("succeeded", "failed", "cancelled")
TIME_LIMIT = "time limit"


def over_time(limit: float, step: str) -> str:
    return (f"stopped at step {step or 'start'}: ran longer than the job time limit of {limit:g} s "
            "(job_time_limit_seconds): use fewer or smaller tiles, or ask the operator to raise it")
DEFAULT_JOB_FUNCTION = "workers.campaign.run:run_campaign"


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


class JobStopped(Exception):
    """Raised inside a job's progress callback when the attempt must stop (cancel / lost ownership)."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def add_log(session: Session, job_id: str, message: str, level: str = "info") -> None:
    session.add(models.JobLog(job_id=job_id, message=message[:20000], level=level))


# ------------------------------------------------------------------------------- the task (worker)

_engines: dict[str, Engine] = {}
_engines_lock = threading.Lock()


def _task_engine(url: str) -> sessionmaker[Session]:
    with _engines_lock:
        if url not in _engines:
            _engines[url] = make_engine(url)
        return make_sessionmaker(_engines[url])


def load_function(spec: str):
    """Import ``module:function``."""
    module, _, name = spec.partition(":")
    return getattr(importlib.import_module(module), name)


class _ThreadLogHandler(logging.Handler):
    """Collects warnings logged by the job's own thread (the orchestration of run_campaign)."""

    def __init__(self, thread_id: int):
        super().__init__(level=logging.WARNING)
        self.thread_id = thread_id
        self.records: list[tuple[str, str]] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.thread == self.thread_id and record.name != __name__ and len(self.records) < 1000:
            self.records.append((record.levelname.lower(), f"{record.name}: {record.getMessage()}"))


def execute_job(job_id: str, owner: str, database_url: str, campaign_dir: str, out: str, params: dict,
                scheduler: str | None, job_function: str, heartbeat_seconds: float, export: bool = True,
                store: dict | None = None, time_limit: float | None = None) -> str:
    """Run one attempt of a job (on a dask worker). Returns the final status it wrote (or 'stale').

    With ``store`` (:meth:`api.storage.Storage.job_store`: the fsspec URL, its options and a local
    scratch folder), ``campaign_dir`` and ``out`` are URLs in that store, so the workers need no
    shared file system. A campaign job's fits, stitch and export are then tasks that read and write
    the store (:func:`_campaign_in_store`): the mosaic is written at ``out``, the export beside it. A
    job of another ``job_function`` has the capture files staged into a scratch folder on this worker,
    runs there, and its result and export are put back into the store (the result's root
    ``zarr.json`` last); the scratch folder is removed.
    """
    try:
        secede()  # long-running: free the worker's slot for the job's own dask tasks
    except ValueError:  # not on a dask worker (called directly)
        pass
    factory = _task_engine(database_url)
    spawned = _Spawned(current_task(), scheduler)
    state = {"step": "", "steps_done": [], "last_write": 0.0, "stop": None, "fraction": 0.0}
    began = time.monotonic()
    lock = threading.Lock()

    def write(values: dict, *, log: str | None = None, level: str = "info") -> bool:
        with lock, factory() as s:
            n = s.execute(update(models.Job).where(models.Job.id == job_id, models.Job.owner == owner)
                          .values(heartbeat_at=utcnow(), **values)).rowcount
            if n and log:
                add_log(s, job_id, log, level)
            row = s.execute(select(models.Job.cancel_requested).where(models.Job.id == job_id)).first()
            s.commit()
        if not n:
            state["stop"] = state["stop"] or "the attempt no longer owns the job (re-queued or taken over)"
        elif row is not None and row[0]:
            state["stop"] = state["stop"] or "cancelled"
        return bool(n)

    def progress(fraction: float, step: str) -> None:
        fraction = min(max(float(fraction), 0.0), 1.0) if fraction == fraction else 0.0
        fraction = max(fraction, state["fraction"])  # monotone for the client
        state["fraction"] = fraction
        step = str(step)[:200]
        now = time.monotonic()
        values: dict = {"progress": fraction, "step": step}
        log = None
        coarse = step.split(":")[0].strip()  # "fit t00: fit: block 3/40" -> "fit t00"
        if coarse != state["step"]:
            if state["step"] and state["step"] not in state["steps_done"]:
                state["steps_done"].append(state["step"])
            values["steps_done"] = list(state["steps_done"])
            state["step"] = coarse
            log = f"step: {step}"
        if log or now - state["last_write"] > 0.25 or fraction >= 1.0:
            state["last_write"] = now
            write(values, log=log)
        if time_limit is not None and now - began > time_limit:
            state["stop"] = state["stop"] or TIME_LIMIT
        if state["stop"]:
            spawned.find()
            raise JobStopped(state["stop"])

    stop_beat = threading.Event()

    def beat() -> None:
        while not stop_beat.wait(heartbeat_seconds):
            try:
                write({})
            except Exception:  # a busy database: try again at the next beat, well within the lease
                logger.warning("job %s: heartbeat failed", job_id, exc_info=True)

    if not write({}, log=f"attempt started on {socket.gethostname()} (pid {os.getpid()})"):
        return "stale"
    beater = threading.Thread(target=beat, name=f"heartbeat-{job_id}", daemon=True)
    beater.start()
    handler = _ThreadLogHandler(threading.get_ident())
    logging.getLogger().addHandler(handler)
    status, values, message, level = "failed", {}, "", "error"
    staged = None
    try:
        with factory() as s:
            state["steps_done"] = list(s.get(models.Job, job_id).steps_done or [])
        run = load_function(job_function)
        if store and job_function == DEFAULT_JOB_FUNCTION:  # tiles, stitch and export: tasks on the store
            write({}, log="staging the capture files from the store tile by tile, each on the worker that fits it; "
                          "the stitch and the export are tasks that read and write the store")
            staged = _StagedJob(store, campaign_dir, out, job_id)
            result = _campaign_in_store(staged, campaign_dir, out, params, scheduler, progress, export, write)
        else:
            if store:
                write({}, log="staging the capture files from the store into a scratch folder")
                staged = _StagedJob(store, campaign_dir, out, job_id)
                campaign_dir, out = staged.fetch()
            result = _campaign_here(run, campaign_dir, out, params, scheduler, progress, export, write, staged)
        status, message, level = "succeeded", "finished", "info"
        values = {"progress": 1.0, "result_path": result, "error": None}
    except Exception as exc:  # stopped on purpose, or the job failed
        reason = exc.reason if isinstance(exc, JobStopped) else state["stop"]  # the job may wrap our stop
        if reason == "cancelled":
            status, message, level = "cancelled", "cancelled at step " + (state["step"] or "start"), "info"
        elif reason == TIME_LIMIT:
            message = over_time(time_limit, state["step"])
            values = {"error": message}
        elif reason:
            status = "stale"
        elif worker_closing():  # this attempt's worker is closing (its scheduler gone): its error is the
            status = "stale"    # cluster's; the job's lease runs out and the job is re-run, not failed
            logger.warning("job %s: the attempt's worker closed under it (%s: %s); left to be re-run", job_id,
                           type(exc).__name__, exc)
        else:
            error_id = uuid.uuid4().hex[:12]
            logger.error("job %s failed (error id %s)\n%s", job_id, error_id, traceback.format_exc())

            text = tenant_message(exc, campaign_dir)
            known = isinstance(exc, TesseraError)  # the input's fault, said in full; else a server's error
            values = {"error": (text if known else f"{text} (error id {error_id})")[:4000]}
            message = f"failed at step {state['step'] or 'start'}: {text} (error id {error_id}; the details are in " \
                      "the server's log)"
    finally:
        stop_beat.set()
        logging.getLogger().removeHandler(handler)
        if staged is not None:
            staged.cleanup()
    if status != "stale":
        with lock, factory() as s:
            n = s.execute(update(models.Job).where(models.Job.id == job_id, models.Job.owner == owner).values(
                status=status, finished_at=utcnow(), heartbeat_at=utcnow(), owner=None,
                steps_done=state["steps_done"] + ([state["step"]] if status == "succeeded" and state["step"]
                                                  and state["step"] not in state["steps_done"] else []),
                **values)).rowcount
            if n:
                for lvl, text in handler.records:
                    add_log(s, job_id, text, lvl)
                add_log(s, job_id, message, level)
            s.commit()
        status = status if n else "stale"
    spawned.stop(factory, job_id)
    return status


def _campaign_here(run, campaign_dir: str, out: str, params: dict, scheduler, progress, export: bool, write,
                   staged: _StagedJob | None) -> str:
    """A job on local files (or on staged copies of the store's): run it, export the result, put both
    back into the store when staged. Returns the result's path (its URL when staged)."""
    result = Path(out)
    if _finished_result(result):
        write({}, log="reusing the finished result of an earlier attempt")
    else:
        share = 0.9 if export else 1.0
        options = CampaignOptions.model_validate(params)  # as validated at submit
        args = () if isinstance(run, partial) else (Path(campaign_dir),)
        result = Path(run(*args, result, options=options, scheduler=scheduler,
                          progress=lambda f, s: progress(share * float(f), s)) or out)
    if export:
        progress(0.92, "export")
        try:
            export_result(result, result.parent / "export", title=_campaign_name(campaign_dir))
        except Exception as exc:  # the result stands without its static export
            write({}, log=f"no static export: {type(exc).__name__}: {exc}", level="warning")
    if staged is not None:
        progress(0.96, "upload")
        result = staged.push(result)
    return str(result)


def _campaign_in_store(staged: _StagedJob, campaign_url: str, out_url: str, params: dict, scheduler, progress,
                       export: bool, write) -> str:
    """A campaign job whose files stay in the store: the tiles' fits, the stitch and the export are
    tasks that read and write the store, so no tile result and no level of the mosaic comes to this
    machine (:func:`workers.store.campaign.run_campaign_in_store` with ``mosaic_url``,
    :func:`workers.store.export.export_in_store`). Returns the mosaic's URL (the result)."""
    if _finished_in_store(out_url, staged.store):
        write({}, log="reusing the finished result of an earlier attempt")
    else:
        share = 0.9 if export else 1.0
        _, local_out = staged.fetch(capture=False)  # the campaign's local description only
        run_campaign_in_store(campaign_url, Path(local_out), store=staged.store, result_url=out_url,
                              mosaic_url=out_url, options=CampaignOptions.model_validate(params), scheduler=scheduler,
                              progress=lambda f, s: progress(share * float(f), s))
    if export:
        progress(0.92, "export")
        try:
            export_stored_result(out_url, staged.store, scheduler, title=staged.campaign_name(),
                                 progress=lambda f, s: progress(0.92 + 0.07 * float(f), s))
        except JobStopped:
            raise
        except Exception as exc:  # the result stands without its static export
            text = re.sub(r"\b[a-z][a-z0-9+.-]*://\S*?([^/\s]+)(?=[\s,;:)'\"]|$)", r"\1", str(exc))  # no store URL
            write({}, log=f"no static export: {type(exc).__name__}: {text}", level="warning")
    return out_url


def _finished_in_store(url: str, store: dict) -> bool:
    """Is the mosaic at ``url`` whole (its root attrs, written last, say it is a result)?"""
    try:
        open_store_result(url, store.get("options"))
        return True
    except FormatError:
        return False


def export_stored_result(result_url: str, store: dict, scheduler: str | None, *, title: str,
                         progress=None) -> dict:
    """The static export of a result in the store, by tasks on the cluster, beside it in the store
    (``export/`` and ``export.zip``, where the service serves them from). Returns its timings."""
    parent = result_url.rstrip("/").rsplit("/", 1)[0]
    with client_for(scheduler, set_as_default=False, timeout="120s") as client:
        return export_in_store(result_url, f"{parent}/export", store, title=title, zip_url=f"{parent}/export.zip",
                               erti_hook=public_erti, progress=progress, client=client)


def relative_paths(text: str, root: str | Path) -> str:
    """``text`` with the server's paths under ``root`` (the campaign's capture folder) relative to it,
    and any other absolute path cut to its file name."""

    for prefix in sorted({str(root).rstrip("/"), os.path.realpath(str(root))}, key=len, reverse=True):
        text = text.replace(prefix + "/", "").replace(prefix, ".")
    return re.sub(r"(?<![\w.:/])/(?:[\w.+-]+/)+([\w.+-]+)", r"\1", text)


def tenant_message(exc: BaseException, campaign_dir: str | Path) -> str:
    """One line for the tenant: the real cause (type and message), with no server path in it."""

    if isinstance(exc, CaptureError):
        text = "; ".join(f"{p.path}{f':{p.line}' if p.line else ''}: {p.message}" for p in exc.problems[:20])
        text = f"capture set validation failed: {text}"
    elif isinstance(exc, TesseraError):
        text = str(exc)
    else:
        text = f"{type(exc).__name__}: {exc}"
    return relative_paths(" ".join(text.split()), campaign_dir)


class _StagedJob:
    """A job whose files live in an fsspec store: local scratch copies in, the result and export out."""

    def __init__(self, store: dict, campaign_url: str, out_url: str, job_id: str):
        self.store = store
        self.fs, self.out = url_to_fs(out_url, **store.get("options", {}))
        self.campaign = store_path(campaign_url)
        self.out = self.out.rstrip("/")
        self.parent = self.out.rsplit("/", 1)[0]
        root = Path(store.get("scratch") or tempfile.gettempdir())
        root.mkdir(parents=True, exist_ok=True)
        self.scratch = Path(tempfile.mkdtemp(prefix=f"job-{job_id}-", dir=root))
        self.local_out = self.scratch / "job" / Path(self.out).name

    def fetch(self, *, capture: bool = True) -> tuple[str, str]:
        """Local (capture folder, result path); ``capture=False``: the capture files and the result stay in
        the store (the folder is then where the job writes the campaign's local description)."""

        folder = self.local_out.parent / f"{self.local_out.name}.campaign" if not capture else self.scratch / "capture"
        if capture:
            folder.mkdir()
            if not fetch_tree(self.fs, self.campaign, folder):
                raise FileNotFoundError(f"no capture files at {self.fs.unstrip_protocol(self.campaign)}")
        self.local_out.parent.mkdir(parents=True)
        if capture and self.fs.exists(f"{self.out}/zarr.json"):  # finished by an earlier attempt (root zarr.json last)
            fetch_tree(self.fs, self.out, self.local_out)
        return str(folder), str(self.local_out)

    def campaign_name(self) -> str:
        """The campaign's name (its ``campaign.json`` in the store), else its folder's."""
        try:
            return str(json.loads(self.fs.cat_file(f"{self.campaign}/campaign.json"))["name"])
        except (OSError, ValueError, KeyError):
            return self.campaign.rstrip("/").rsplit("/", 2)[-2]

    def push(self, result: Path) -> str:
        export, zipped = result.parent / "export", result.parent / "export.zip"
        if export.is_dir():
            push_tree(self.fs, export, f"{self.parent}/export")
        if zipped.is_file():
            self.fs.put_file(str(zipped), f"{self.parent}/export.zip")
        push_tree(self.fs, result, self.out, last=("zarr.json",))
        return self.fs.unstrip_protocol(self.out)

    def cleanup(self) -> None:
        shutil.rmtree(self.scratch, ignore_errors=True)


def stop_tasks(client, factory, job_id: str, workers: dict[str, str | None]) -> None:
    """Restart ``workers`` (:func:`workers.runtime.lineage.running_workers` of a stopped job's task), whose
    nannies kill them within :data:`workers.runtime.lineage.KILL_WAIT` seconds and start new ones, and say in
    the job's log what was done."""
    if not workers:
        return
    done = restart_workers(client, workers)
    freed = sorted(a for a, state in done.items() if state == "OK")
    left = sorted(a for a, state in done.items() if state != "OK")
    with factory() as s:
        if freed:
            add_log(s, job_id, f"stopped its tasks: restarted dask worker(s) {', '.join(freed)} (their other tasks "
                               "are run again)")
        if left:
            add_log(s, job_id, "could not stop its tasks on dask worker(s) " + ", ".join(
                f"{a} ({done[a]})" for a in left) + ": they compute on until they return", "warning")
        s.commit()


class _Spawned:
    """What an attempt's task ``root`` spawned, to stop when it stops: :meth:`find` the workers
    computing those tasks while the attempt's clients are still open (they compute on after it), and
    :meth:`stop` them once it has written its end. It talks to the scheduler through a client of its own."""

    def __init__(self, root, scheduler: str | None):
        self.root, self.scheduler = root, scheduler
        self.client = None
        self.workers: dict[str, str | None] = {}

    def find(self) -> None:
        if self.root is None or self.scheduler is None or self.client is not None:
            return
        try:
            self.client = get_client(self.scheduler, set_as_default=False)
            self.workers = running_workers(self.client, self.root, spawned_only=True)
        except Exception:  # no scheduler to ask: nothing to stop
            logger.warning("cannot find the tasks of %s", self.root, exc_info=True)

    def stop(self, factory, job_id: str) -> None:
        if self.client is None:
            return
        try:  # last: this attempt's own worker may be among them
            if get_worker().address in self.workers:  # its task is released first, so dask does not run it again
                self.client.cancel([Future(self.root, self.client)], force=True)
            stop_tasks(self.client, factory, job_id, self.workers)
        except Exception:  # a dying cluster: its workers go with it
            logger.warning("job %s: stopping the tasks it spawned failed", job_id, exc_info=True)
        finally:
            self.client.close()


# ------------------------------------------------------------------------------- the runner (service)


def _campaign_name(campaign_dir: str) -> str:
    try:
        return str(json.loads((Path(campaign_dir) / "campaign.json").read_text())["name"])
    except (OSError, ValueError, KeyError):
        return Path(campaign_dir).parent.name


def _finished_result(path: Path) -> bool:
    if not path.exists():
        return False
    try:
        open_result(path)
        return True
    except Exception:  # not (yet) a readable result: run the job
        return False


def _campaign_relative(path: str) -> str:
    """A capture path as the tenant knows it: from the campaign's ``capture`` folder on (tile/...)."""
    parts = Path(path).parts
    if "capture" in parts:
        return "/".join(parts[len(parts) - parts[::-1].index("capture"):]) or "."
    return Path(path).name


def public_erti(doc: dict) -> dict:
    """An export's ``erti.json`` for the tenant: the result's sources (server paths, store URLs) cut
    to what is inside the campaign."""
    if isinstance(doc.get("source"), (str, list)):
        sources = doc["source"] if isinstance(doc["source"], list) else [doc["source"]]
        doc["source"] = [_campaign_relative(str(p)) for p in sources]
    return doc


def export_result(result: Path, folder: Path, *, title: str) -> Path:
    """The static export (IIIF level-0 tiles, manifest, erti.json, viewer) and its zip beside it."""


    export_iiif(open_result(result), folder, overwrite=True, title=title)
    erti = folder / "erti.json"
    if erti.is_file():
        erti.write_text(json.dumps(public_erti(json.loads(erti.read_text()))))
    fd, tmp = tempfile.mkstemp(dir=folder.parent, suffix=".zip.tmp")
    os.close(fd)
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for path in sorted(folder.rglob("*")):
                if path.is_file():
                    zf.write(path, Path("export") / path.relative_to(folder))
        os.replace(tmp, folder.parent / "export.zip")
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return folder


class JobRunner:
    """Claims queued jobs, submits them to dask, re-queues lost ones, sends callbacks."""

    def __init__(self, settings: Settings, factory: sessionmaker[Session], storage: Storage,
                 secret: bytes = b""):
        self.secret = secret  # the service's key: callback signatures are derived from it
        self.callbacks = ThreadPoolExecutor(settings.callback_workers, thread_name_prefix="tessera-callback")
        self._sending: set[str] = set()
        self.settings = settings
        self.factory = factory
        self.storage = storage
        self.id = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self._stop = threading.Event()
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
            from api.routes.uploads import expire_uploads  # lazy: api.routes.uploads, loaded when tick() runs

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
        self._send_callbacks()

    def _claim_queued(self) -> None:

        with self.factory() as s:
            queued = s.scalars(select(models.Job).where(models.Job.status == "queued")
                               .order_by(models.Job.created_at).limit(200)).all()
            running = dict(s.execute(select(models.Job.institution_id, func.count()).where(
                models.Job.status == "running").group_by(models.Job.institution_id)).all())
            for job in queued:
                if not job.cancel_requested and running.get(job.institution_id, 0) >= self.settings.max_concurrent_jobs:
                    continue  # max_concurrent_jobs of this institution run already: it waits its turn
                if job.cancel_requested:
                    s.execute(update(models.Job).where(models.Job.id == job.id, models.Job.status == "queued")
                              .values(status="cancelled", finished_at=utcnow()))
                    add_log(s, job.id, "cancelled before it started")
                    s.commit()
                    continue
                attempt = job.attempts + 1
                owner = f"{self.id}/{attempt}"
                n = s.execute(update(models.Job).where(models.Job.id == job.id, models.Job.status == "queued")
                              .values(status="running", owner=owner, attempts=attempt, heartbeat_at=utcnow(),
                                      started_at=job.started_at or utcnow())).rowcount
                if not n:
                    s.rollback()
                    continue
                running[job.institution_id] = running.get(job.institution_id, 0) + 1
                done = ", ".join(job.steps_done or []) or "none"
                add_log(s, job.id, f"attempt {attempt} submitted to dask {self.address} (steps done: {done})")
                s.commit()
                campaign_dir = self.storage.capture_dir(job.institution_id, job.campaign_id)
                out = self.storage.job_dir(job.institution_id, job.campaign_id, job.id) / "result"
                store = self.storage.job_store()
                try:
                    if store is None:
                        out.parent.mkdir(parents=True, exist_ok=True)
                    else:  # the task stages from and uploads to the store (no shared file system)
                        campaign_dir, out = self.storage.url_of(campaign_dir), self.storage.url_of(out)
                except OSError as exc:  # the job's folder cannot be made: that is the job's error
                    self._fail_before_start(s, job.id, owner, exc)
                    running[job.institution_id] -= 1
                    continue
                future = self.client.submit(
                    execute_job, job.id, owner, self.settings.sqlalchemy_url, str(campaign_dir), str(out),
                    dict(job.params or {}), self.address, self.settings.job_function,
                    max(self.settings.job_lease_seconds / 4, 0.2), bool(job.export),
                    **({"store": store} if store else {}), time_limit=self.settings.job_time_limit_seconds,
                    key=f"tessera-job-{job.id}-{attempt}", pure=False)
                fire_and_forget(future)  # it runs on even if this service (its client) goes away
                self._futures[owner] = (job.id, future)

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

    def _send_callbacks(self) -> None:
        """Hand the ended jobs' callbacks to the pool (its ``callback_workers`` send; the tick never waits)."""
        free = self.settings.callback_workers * 4 - len(self._sending)
        if free <= 0:
            return
        with self.factory() as s:
            rows = s.scalars(select(models.Job).where(
                models.Job.status.in_(TERMINAL), models.Job.callback_url.is_not(None),
                models.Job.callback_state.is_(None)).limit(free)).all()
            for job in rows:
                if not s.execute(update(models.Job).where(models.Job.id == job.id,
                                                          models.Job.callback_state.is_(None))
                                 .values(callback_state="sending")).rowcount:
                    s.rollback()
                    continue
                s.commit()
                job.callback_state = "sending"
                body = json.dumps(job_public(job).model_dump(mode="json")).encode()
                self._sending.add(job.id)
                self.callbacks.submit(self._deliver, job.id, job.institution_id, job.callback_url, body)

    def _deliver(self, job_id: str, institution_id: str, url: str, body: bytes) -> str:
        """Send one callback with retries and backoff (in the pool); the job's state: delivered or failed."""
        settings = self.settings
        secret = institution_secret(self.secret, institution_id)
        state, tried = "failed", 0
        try:
            for attempt in range(settings.callback_attempts):
                if attempt:
                    if self._stop.wait(settings.callback_backoff_seconds * 2 ** (attempt - 1)):
                        break
                tried += 1
                try:
                    target = resolve(url, settings.callback_allow_hosts)  # again: DNS may have changed
                    code = post(target, body, secret, timeout=settings.callback_timeout_seconds)
                except CallbackRefused as exc:
                    logger.warning("job %s: callback refused: %s", job_id, exc)
                    break
                except Exception as exc:  # the remote's trouble: retried, then failed (server log only)
                    logger.info("job %s: callback attempt %d: %s: %s", job_id, tried, type(exc).__name__, exc)
                    continue
                logger.info("job %s: callback attempt %d: HTTP %d", job_id, tried, code)
                if 200 <= code < 300:
                    state = "delivered"
                    break
            with self.factory() as s:
                s.execute(update(models.Job).where(models.Job.id == job_id).values(callback_state=state))
                add_log(s, job_id, f"callback {state} ({tried} attempt{'s' if tried != 1 else ''})",
                        "info" if state == "delivered" else "warning")
                s.commit()
        except Exception:  # never let a pool thread die silently
            logger.exception("job %s: callback bookkeeping failed", job_id)
        finally:
            self._sending.discard(job_id)
        return state

    def stop(self) -> None:
        """Clean stop: close dask; jobs on the service's own cluster are re-queued at once.

        With an external scheduler the tasks keep running there and keep writing their state: the
        next service finds them heart-beating (re-attached) and nothing is re-queued.
        """
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
        self.callbacks.shutdown(wait=False, cancel_futures=True)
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
