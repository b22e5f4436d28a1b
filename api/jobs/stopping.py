"""Stopping a stopped job's tasks: the dask workers that compute them are restarted.

dask cannot interrupt a task's thread. A job that stops (cancelled, past its time limit, taken over)
finds the workers computing its task and what that task spawned (:func:`workers.runtime.lineage.running_workers`)
and restarts them, whose nannies kill them within :data:`workers.runtime.lineage.KILL_WAIT` seconds and start
new ones: :func:`stop_tasks`, by the runner (:meth:`api.jobs.runner.JobRunner._free`) or by the
attempt itself as it ends (:class:`Spawned`).
"""

from __future__ import annotations

import logging

from distributed import Future, get_worker

from api.jobs.records import add_log
from workers.runtime.cluster import get_client
from workers.runtime.lineage import restart_workers, running_workers

logger = logging.getLogger(__name__)

__all__ = ["Spawned", "stop_tasks"]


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


class Spawned:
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
