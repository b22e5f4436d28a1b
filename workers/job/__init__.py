"""One job of the service, as a library: stage the inputs, run the campaign, export, report the result.

The public face:

- :class:`JobSpec` (:mod:`workers.job.spec`): a job description (the campaign, the result, the
  options, the export, the store the files live in); :func:`load_job` reads one from a JSON file;
- :func:`run_job` (:mod:`workers.job.run`): runs a job as the service's attempts do, and as
  ``tessera job JOB.json`` does; its progress callback may raise :class:`JobStopped`;
- :func:`export_result`, :func:`export_stored_result`, :func:`public_erti`, :func:`public_relight`
  (:mod:`workers.job.export`): the static export beside a result, naming no server path;
- :class:`StagedJob` (:mod:`workers.job.staging`): a job's scratch copies of the store's files.

What the service keeps (:mod:`api.jobs`): claiming queued jobs, the attempt's heartbeat and its state
in the database, stopping jobs, callbacks, and the wording of errors for the tenant.
"""

from workers.job.export import export_result, export_stored_result, public_erti, public_relight
from workers.job.run import JobStopped, load_function, run_job
from workers.job.spec import DEFAULT_FUNCTION, JobSpec, JobStore, load_job
from workers.job.staging import StagedJob, finished_in_store, finished_result

__all__ = ["DEFAULT_FUNCTION", "JobSpec", "JobStopped", "JobStore", "StagedJob", "export_result",
           "export_stored_result", "finished_in_store", "finished_result", "load_function", "load_job",
           "public_erti", "public_relight", "run_job"]
