"""What a dask task set running: the tasks it spawned, and the workers to restart to stop them.

dask cannot interrupt a running task: cancelling a future releases it on the scheduler while its
thread computes on. To stop a task *and everything it started*, the workers running them are
restarted (their nannies kill the worker processes and start new ones).

The link from a task to what it spawned is the client it made: :func:`workers.runtime.cluster.get_client`
names a client made inside a dask task after that task (:func:`client_name`, ``Client-task-<hash of
the key>-<uuid>``), so the scheduler knows, for every client, the task it was made in, and, for
every task, the clients that want it. :func:`running_workers` follows those links from a root task
down (its clients' tasks and the tasks those still wait for, the clients made in those, ...) and
returns the workers processing any of them; :func:`restart_workers` has their nannies kill them (after :data:`KILL_WAIT` seconds) and
start new ones.

What a restart does to other work on those workers is dask's usual handling of a lost worker: their
tasks are run again on a worker (counted towards ``distributed.scheduler.allowed-failures``, after
which the task fails with ``KilledWorker``), and results held only there are computed again.
"""

from __future__ import annotations

import hashlib
import logging

logger = logging.getLogger(__name__)

__all__ = ["current_task", "client_name", "task_tag", "running_workers", "restart_workers"]

_TAG = "task"
_TAG_LENGTH = 16
KILL_WAIT = 1.0  # seconds a worker is given to close before its nanny kills it (dask's own restart: 4)


def task_tag(key) -> str:
    """The name of a client made inside the task ``key``: ``task-<16 hex digits of its hash>``."""
    return f"{_TAG}-{hashlib.sha1(str(key).encode()).hexdigest()[:_TAG_LENGTH]}"


def current_task():
    """The key of the dask task this thread runs, or None outside a task (a worker's other threads,
    the service, the command line)."""
    from distributed.worker import thread_state  # lazy: distributed's worker module, loaded on the first call

    return getattr(thread_state, "key", None)


def client_name() -> str | None:
    """The name of a client made in this thread: after the dask task the thread runs, or None."""
    key = current_task()
    return task_tag(key) if key is not None else None


def running_workers(client, key, *, spawned_only: bool = False) -> dict[str, str | None]:
    """The workers processing the task ``key`` (unless ``spawned_only``) or anything it spawned
    (through clients made in it, at any depth), the tasks those wait for included (a client wants a
    graph's last tasks; its other tasks are their dependencies): {worker address: its nanny's address,
    None without a nanny}. It runs on the scheduler (defined here, it travels by value: the scheduler needs no tessera)."""

    def on_scheduler(dask_scheduler, root, tag_length: int, spawned_only: bool) -> dict[str, str | None]:
        import hashlib  # lazy: hashlib, loaded when on_scheduler() runs (there: it travels by value)

        made_in: dict[str, list] = {}
        for cs in dask_scheduler.clients.values():  # "Client-task-<tag>-<uuid>"
            parts = cs.client_key.split("-")
            if len(parts) > 2 and parts[1] == "task":
                made_in.setdefault(parts[2], []).append(cs)
        keys, todo = {root}, [root]
        while todo:  # a task -> its clients' tasks, and what those still need computed -> ...
            key = todo.pop()
            found = [ts for cs in made_in.get(hashlib.sha1(str(key).encode()).hexdigest()[:tag_length], ())
                     for ts in cs.wants_what]
            ts = dask_scheduler.tasks.get(key)
            if ts is not None and ts.state != "memory":
                found += ts.dependencies
            for ts in found:
                if ts.key not in keys:
                    keys.add(ts.key)
                    todo.append(ts.key)
        out = {}
        for k in keys - ({root} if spawned_only else set()):
            ts = dask_scheduler.tasks.get(k)
            if ts is not None and ts.processing_on is not None:
                out[ts.processing_on.address] = ts.processing_on.nanny
        return out

    return client.run_on_scheduler(on_scheduler, root=key, tag_length=_TAG_LENGTH, spawned_only=spawned_only)


def restart_workers(client, workers: dict[str, str | None], *, wait: float = KILL_WAIT) -> dict[str, str]:
    """Restart ``workers`` (as :func:`running_workers` gives them) to stop what they compute. The nanny
    of each asks its worker to close, kills the worker's process after ``wait`` seconds (a burning
    thread never lets it close) and starts a new one; this returns once the old processes are gone.
    A worker without a nanny (a cluster of threads) cannot be restarted and is left running.
    {worker address: "OK", "no nanny" or the error}."""

    async def kill(dask_worker, seconds: float) -> str:  # on the nanny (travels by value, as above)
        await dask_worker.kill(timeout=seconds / 0.8, reason="tessera: stop a job's tasks")
        return "OK"

    out = {addr: "no nanny" for addr, nanny in workers.items() if not nanny}
    nannies = {nanny: addr for addr, nanny in workers.items() if nanny}
    if nannies:
        done = client.run(kill, seconds=wait, workers=list(nannies.values()), nanny=True, on_error="return")
        out.update({nannies.get(k, k): v if isinstance(v, str) else f"{type(v).__name__}: {v}"
                    for k, v in done.items()})
    return out
