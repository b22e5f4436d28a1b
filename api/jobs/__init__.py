"""Jobs run on dask distributed, never in a request; their state lives in the database.

The request only writes a ``queued`` row. The service's part of a job, by subject:

- :mod:`api.jobs.runner`: :class:`JobRunner` (one per service process) claims queued rows, submits
  their attempts to dask, re-queues lost ones and ends overdue ones;
- :mod:`api.jobs.attempt`: :func:`execute_job`, one attempt as a task on a dask worker: it calls
  the library's :func:`workers.job.run_job` (stage, run the campaign, export) and writes the job's
  progress, heartbeat, log and final state, guarded by the attempt's ``owner`` token;
- :mod:`api.jobs.stopping`: the dask workers computing a stopped job's tasks are restarted;
- :mod:`api.jobs.delivery`: the ended jobs' callbacks, signed, from a bounded pool with retries
  (public hosts only, :mod:`api.callbacks`);
- :mod:`api.jobs.records`: the job's states and its log.

How a library error is said (the job's ``error``, a request's status) is :mod:`api.errors`' one table.

This package's ``__init__`` imports nothing: the routes take :mod:`api.jobs.records` without loading
dask, which only the runner (started with the service, :func:`api.main.create_app`) and the attempts need.
"""
