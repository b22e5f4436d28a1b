"""A campaign's tile tasks on a dask cluster: one task per tile (:func:`fit_tiles`), the tiles lost
with their scheduler submitted again, and never a tile's task beside a task of an earlier run that
still fits the same tile.

A task its client cancelled (the run failed, the job's attempt was lost) runs on until it ends: a
worker cannot stop a task's thread. The scheduler forgets the task at once, but its worker counts it
among its running tasks until the thread returns, so before a run submits its tasks every worker is
asked (:func:`_running_keys`, through the scheduler: workers on other machines too) for the tasks
whose keys name the run's tiles of the same job (:func:`tile_key`), and the run waits until there
are none. Such a task copies the tile's blocks, uploads its result and removes the tile's copy in
the store (:mod:`workers.store.blocks`); a new task for the tile running beside it would fetch that
copy as it goes. A worker that lost its scheduler (so that it is asked nothing) is closing, and a
task on a closing worker writes nothing more to the store (:func:`workers.store.worker.worker_closing`).

A lease in the store instead (the run's id written per tile, checked by the earlier task before it
writes or removes anything) would not exclude the two: neither S3 nor a shared folder has a
compare-and-swap on every backend, and a task that read its lease can act after a new run took it
over, unless leases expire by clocks and are renewed as the fit goes. An earlier task that runs
holds its worker's thread anyway, so the wait takes little from the run; a tile it finishes is not
fitted again.
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from collections.abc import Callable
from concurrent.futures import CancelledError

from distributed import as_completed

from pipeline.errors import TesseraError

logger = logging.getLogger(__name__)

__all__ = ["EARLIER_TASKS_WAIT", "RESUBMIT_ROUNDS", "RESUBMIT_WAIT", "TilesBusy", "TilesLost", "fit_tiles",
           "tile_key"]

#: how often the tiles lost with their scheduler (a restart) are submitted again, and how long the
#: scheduler and a worker are waited for each time
RESUBMIT_ROUNDS = 3
RESUBMIT_WAIT = "120s"
#: how long (seconds) a run waits for the tasks of an earlier run that still fit its tiles, and how
#: often it looks
EARLIER_TASKS_WAIT = 900.0
EARLIER_TASKS_POLL = 1.0


class TilesLost(TesseraError):
    """Tiles whose tasks were lost with their scheduler too often, or whose results do not check."""


class TilesBusy(TesseraError):
    """Tiles that a task of an earlier run still fits on the cluster after :data:`EARLIER_TASKS_WAIT`."""


def fit_tiles(client, todo: list, job: str, submit: Callable, unfinished: Callable[[list], list],
              report: Callable[[float, str], None]) -> None:
    """Fit each tile of ``todo`` (objects with a ``name``) by one task, ``submit(tile, key)`` (its
    future), on ``client``'s cluster, and wait for them; ``job`` (the job's results' location) is in
    the tasks' keys (:func:`tile_key`), ``unfinished(tiles)`` the tiles of ``tiles`` with no result.

    A tile whose task is lost with its scheduler (killed, restarted: the client reconnects to the
    new one) is submitted again once a worker is there, unless its result is there by then; a tile
    task that fails raises its error here. Each round's tasks are submitted once no task of an
    earlier round or run still fits those tiles (:func:`_after_earlier_tasks`).
    """
    total, done = len(todo), [0]

    def finished(name: str, how: str) -> None:
        done[0] += 1
        report(0.7 * done[0] / total, f"fit {name}: {how} ({done[0]}/{total})")

    for _ in range(RESUBMIT_ROUNDS):
        _after_earlier_tasks(client, todo, job, lambda s: report(0.7 * done[0] / total, s))
        left = unfinished(todo)
        for t in todo:
            if t not in left:
                finished(t.name, "finished by an earlier task")
        if not left:
            return
        lost = _fit_round(client, left, job, submit, finished)
        if not lost:
            return
        logger.warning("tiles %s: lost with the scheduler; submitting them again", [t.name for t in lost])
        client.wait_for_workers(1, timeout=RESUBMIT_WAIT)
        todo = lost
    todo = unfinished(todo)
    if todo:
        raise TilesLost(f"tiles {[t.name for t in todo]}: lost with the scheduler {RESUBMIT_ROUNDS} times; "
                        "check the cluster, then re-run the job (finished tiles are kept)")


def _fit_round(client, todo: list, job: str, submit: Callable, finished) -> list:
    """One task per tile of ``todo`` (keys of a run of their own), waited for: the tiles lost with the
    scheduler. Every task not ended is cancelled on the way out."""
    run = os.urandom(4).hex()
    futures = {submit(t, tile_key(job, t.name, run)): t for t in todo}
    lost = []
    try:
        for future in as_completed(futures, loop=client.loop):
            tile = futures[future]
            try:
                future.result()
            except CancelledError:  # its scheduler went away
                lost.append(tile)
                continue
            finished(tile.name, "done")
    finally:
        client.cancel(list(futures))
    return lost


def _after_earlier_tasks(client, todo: list, job: str, say: Callable[[str], None]) -> None:
    """Wait until no task of an earlier run fits a tile of ``todo`` on the cluster; ``say(step)``
    reports the wait (every 10 s). After :data:`EARLIER_TASKS_WAIT` seconds: :class:`TilesBusy`,
    naming the tiles and workers."""
    names = {_tile_prefix(job, t.name): t.name for t in todo}
    t0 = time.monotonic()
    said = None
    while running := _earlier_tasks(client, tuple(names)):
        waited = time.monotonic() - t0
        busy = sorted({names[p] for keys in running.values() for k in keys for p in names if k.startswith(p)})
        where = ", ".join(sorted(running))
        if waited > EARLIER_TASKS_WAIT:
            raise TilesBusy(f"tiles {busy}: a task of an earlier run of this job still fits them on {where} after "
                            f"{EARLIER_TASKS_WAIT:.0f} s (a cancelled task runs until it ends); wait for it or "
                            "restart those workers, then re-run the job (finished tiles are kept)")
        if said is None or waited - said >= 10:
            said = waited
            logger.info("tiles %s: a task of an earlier run still fits them on %s; waiting", busy, where)
            say(f"fit: waiting for an earlier run's tasks of tiles {busy} to end ({waited:.0f} s)")
        time.sleep(EARLIER_TASKS_POLL)


def _earlier_tasks(client, prefixes: tuple[str, ...]) -> dict[str, list[str]]:
    """The keys starting with one of ``prefixes`` of the tasks running on each worker (a worker
    that does not answer is left out: it is closing)."""
    answers = client.run(_running_keys, prefixes, on_error="return")
    return {w: keys for w, keys in answers.items() if isinstance(keys, list) and keys}


def _running_keys(prefixes: tuple[str, ...], dask_worker=None) -> list[str]:
    """Run on a worker (``client.run``): the keys starting with one of ``prefixes`` of the tasks whose
    thread runs there, those cancelled by their client included."""
    return sorted(k for k in (str(ts.key) for ts in dask_worker.state.all_running_tasks) if k.startswith(prefixes))


def _tile_prefix(job: str, name: str) -> str:
    """How the keys of the tasks fitting tile ``name`` of ``job`` begin (the same in every run of the
    job, no other job's)."""
    return f"tessera-tile-{name}-{hashlib.sha1(f'{job}/{name}'.encode()).hexdigest()[:10]}-"


def tile_key(job: str, name: str, run: str) -> str:
    """The key of the task fitting tile ``name`` of ``job`` in the run ``run``."""
    return _tile_prefix(job, name) + run
