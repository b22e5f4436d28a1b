"""Run one job: stage its inputs, run the campaign (here, or as tasks on the store), export, report.

:func:`run_job` is what the service's job attempts and ``tessera job`` call. Its steps:

1. a campaign job in a store (:attr:`JobSpec.in_store`): the tiles' fits, the stitch and the export
   are tasks on the cluster that read and write the store; only the campaign's description comes to
   this machine (:func:`workers.store.campaign.run_campaign_in_store`,
   :func:`workers.job.export.export_stored_result`);
2. any other job in a store: its capture files are staged into a scratch folder, it runs there as on
   local files (3), and its result and export are put back (:class:`workers.job.staging.StagedJob`);
3. a job on local files: the job's function (``workers.campaign.run_campaign``) writes the result,
   then the static export goes beside it.

A finished result of an earlier attempt is reused, not computed again. An export that fails is
noted as a warning: the result stands without it. The progress callback may raise
:class:`JobStopped` to stop the job; it is passed on, never noted as a failed export.
"""

from __future__ import annotations

import importlib
import logging
import re
from collections.abc import Callable
from functools import partial
from pathlib import Path

from pipeline.errors import CaptureError
from workers.job.export import campaign_name, export_result, export_stored_result
from workers.job.spec import JobSpec
from workers.job.staging import StagedJob, finished_in_store, finished_result
from workers.store.campaign import run_campaign_in_store

logger = logging.getLogger(__name__)

__all__ = ["JobStopped", "Note", "load_function", "run_job"]

#: ``note(message, level)``: one line for the job's log ("info" or "warning")
Note = Callable[[str, str], None]
Progress = Callable[[float, str], None]
#: a store URL in a message, cut to its last part (an export's error is noted for the tenant)
_URL = re.compile(r"\b[a-z][a-z0-9+.-]*://\S*?([^/\s]+)(?=[\s,;:)'\"]|$)")


class JobStopped(Exception):
    """Raised by a job's progress callback when the job must stop (cancelled, out of time, its attempt
    no longer the job's); ``reason`` says which."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def load_function(spec: str):
    """Import ``module:function``."""
    module, _, name = spec.partition(":")
    return getattr(importlib.import_module(module), name)


def _log(message: str, level: str = "info") -> None:
    logger.log(logging.WARNING if level == "warning" else logging.INFO, "%s", message)


def run_job(job: JobSpec, *, scheduler: str | None = None, progress: Progress | None = None,
            note: Note | None = None, label: str = "job") -> str:
    """Run ``job`` (see the module docstring); returns its result's path, or its URL in the store.

    ``scheduler``: the dask scheduler the job's tasks go to (``None``: the job function's own local
    cluster); ``progress(fraction, step)``; ``note(message, level)`` for the job's log (default: this
    module's logger); ``label`` names the scratch folder of a staged job."""
    report = progress or (lambda fraction, step: None)
    note = note or _log
    run = load_function(job.function)
    if job.store is None:
        return _run_here(run, job, job.campaign, job.out, scheduler, report, note)
    staged = StagedJob(job.store, job.campaign, job.out, label)
    try:
        if job.in_store:
            note("staging the capture files from the store tile by tile, each on the worker that fits it; "
                 "the stitch and the export are tasks that read and write the store", "info")
            return _run_in_store(job, staged, scheduler, report, note)
        note("staging the capture files from the store into a scratch folder", "info")
        campaign, out = staged.fetch()
        try:
            result = _run_here(run, job, campaign, out, scheduler, report, note)
        except CaptureError as exc:  # named as the store has the files: the scratch copies go away
            raise staged.in_store(exc, campaign) from None
        report(0.96, "upload")
        return staged.push(Path(result))
    finally:
        staged.cleanup()


def _share(progress: Progress, start: float, width: float) -> Progress:
    """``progress`` of a part of the job that runs from ``start`` over ``width`` of the whole."""
    return lambda fraction, step: progress(start + width * float(fraction), step)


def _run_here(run, job: JobSpec, campaign_dir: str, out: str, scheduler, progress: Progress, note: Note) -> str:
    """A job on local files (or on staged copies of the store's): run it, export the result. Returns
    the result's path."""
    result = Path(out)
    if finished_result(result):
        note("reusing the finished result of an earlier attempt", "info")
    else:
        args = () if isinstance(run, partial) else (Path(campaign_dir),)
        result = Path(run(*args, result, options=job.params, scheduler=scheduler,
                          progress=_share(progress, 0.0, 0.9 if job.export else 1.0)) or out)
    if job.export:
        progress(0.92, "export")
        try:
            export_result(result, result.parent / "export", title=campaign_name(campaign_dir))
        except JobStopped:
            raise
        except Exception as exc:  # the result stands without its static export
            note(f"no static export: {type(exc).__name__}: {exc}", "warning")
    return str(result)


def _run_in_store(job: JobSpec, staged: StagedJob, scheduler, progress: Progress, note: Note) -> str:
    """A campaign job whose files stay in the store: no tile result and no level of the mosaic comes
    to this machine. Returns the mosaic's URL (the result)."""
    if finished_in_store(job.out, job.store):
        note("reusing the finished result of an earlier attempt", "info")
    else:
        _, local_out = staged.fetch(capture=False)  # the campaign's local description only
        run_campaign_in_store(job.campaign, Path(local_out), store=staged.store, result_url=job.out,
                              mosaic_url=job.out, options=job.params, scheduler=scheduler,
                              progress=_share(progress, 0.0, 0.9 if job.export else 1.0))
    if job.export:
        progress(0.92, "export")
        try:
            export_stored_result(job.out, staged.store, scheduler, title=staged.campaign_name(),
                                 progress=_share(progress, 0.92, 0.07))
        except JobStopped:
            raise
        except Exception as exc:  # the result stands without its static export
            text = _URL.sub(r"\1", str(exc))  # no store URL
            note(f"no static export: {type(exc).__name__}: {text}", "warning")
    return job.out
