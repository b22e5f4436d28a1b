"""The dask worker a store task runs on: whether it is closing (its scratch then goes away)."""

from __future__ import annotations

from distributed import get_worker
from distributed.core import Status

__all__ = ["current_worker", "worker_closing"]


def current_worker():
    """The dask worker running this task, or None (not on a dask worker)."""
    try:
        return get_worker()
    except ValueError:
        return None


def worker_closing() -> bool:
    """Is this task's dask worker closing (its scheduler gone, or told to stop)?

    A closing worker deletes its local directory, where a tile task's scratch is, while the task's
    thread may still run: what the task reads there from then on is not its result."""
    worker = current_worker()
    return worker is not None and worker.status in (Status.closing, Status.closing_gracefully, Status.closed,
                                                     Status.failed)
