"""Which worker a stitch task is meant for: the mosaic cut by space among the workers.

A stitch task decodes the tile chunks it needs into its process's cache
(:data:`workers.campaign.stitch_store.CHUNKS`). Left to the scheduler, the pairs and chunks of one
neighbourhood land on every worker, and each worker decodes most tiles. :func:`partition` cuts the
tasks, by where they lie, into one run of neighbours per worker (its share of the work in proportion
to its threads), and a task made under :func:`pinned` asks for its run's worker: each worker decodes
its own part's tiles and those along its borders. The task across a cut is left to the first
worker free (:data:`FREE`): it evens out the ends of the workers' runs.

The ask is loose (dask's ``allow_other_workers``): a task whose worker is gone runs on another, and
an idle worker may still take a busy one's tasks. Only a distributed client's workers are cut
(:func:`workers_of`); the threads or sync schedulers ignore the annotations and none are made.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence

import dask
import numpy as np

__all__ = ["FREE", "partition", "batch_owners", "owners", "pinned", "region_owners", "tile_centre", "workers_of"]


def workers_of(scheduler) -> dict[str, int] | None:
    """The workers (address -> threads) of ``scheduler`` when it is a distributed client with at
    least two; None for any other scheduler (nothing to choose between)."""
    info = getattr(scheduler, "scheduler_info", None)
    if info is None:
        return None
    workers = {addr: int(w.get("nthreads", 1) or 1) for addr, w in info()["workers"].items()}
    return workers if len(workers) >= 2 else None


#: the owner of a task left to whichever worker is free first (:func:`owners`, :func:`pinned`)
FREE = ""


def partition(points: Sequence[Sequence[float]], weights: Sequence[float], workers: dict[str, int],
              free: bool = False) -> list[str]:
    """The tasks to share out (their centres (x, y) and weights) cut among the workers (address ->
    threads): the tasks in rows across the spread's shorter side (by the longer axis, then the
    other), cut into one run of them per worker, each run's share of the weight its worker's share
    of the threads. A run's border is a staircase, not a straight line: the runs' weights stay even
    when the tasks are few and coarse. Returns each task's worker, in the order given; with
    ``free``, the task across a cut (a cut falls inside its weight) is :data:`FREE`."""
    pts = np.asarray(points, float).reshape(-1, 2)
    w = np.asarray(weights, float)
    major = int(np.ptp(pts[:, 1]) >= np.ptp(pts[:, 0])) if len(pts) else 1
    order = np.lexsort((pts[:, 1 - major], pts[:, major]))
    names = sorted(workers)
    shares = np.cumsum([workers[n] for n in names], dtype=float)
    cuts = shares[:-1] / shares[-1] * w.sum()
    end = np.cumsum(w[order])
    start = end - w[order]
    # each task to the run its weight's midpoint falls in
    runs = np.searchsorted(cuts, 0.5 * (start + end), side="right")
    across = ((start[:, None] < cuts[None, :]) & (cuts[None, :] < end[:, None])).any(axis=1)
    out: list[str] = [FREE] * len(pts)
    for k, run, cut in zip(order, runs, across):
        out[k] = FREE if free and cut else names[int(run)]
    return out


def owners(points: Sequence[Sequence[float]], weights: Sequence[float], workers: dict[str, int] | None
           ) -> list[str | None]:
    """Each task's worker (:func:`partition`), the task across each cut :data:`FREE` (it evens out
    the workers' ends); all None without ``workers`` (:func:`workers_of`)."""
    if workers is None or not len(points):
        return [None] * len(points)
    return partition(points, weights, workers, free=True)


def batch_owners(batches: Sequence[Sequence[tuple]], centres, workers: dict[str, int] | None) -> list[str | None]:
    """The worker each batch of pairs ``(i, j, ...)`` is meant for (:func:`owners`), by the mean centre of
    its pairs' tiles (``centres``: per tile index, (x, y) in one frame; None: no batch is pinned),
    weighed by its pairs."""
    if centres is None:
        return [None] * len(batches)
    points = [np.mean([centres[k] for pair in b for k in pair[:2]], axis=0) for b in batches]
    return owners(points, [len(b) for b in batches], workers)


def region_owners(plan: dict, cells: dict[tuple[int, int], list[tuple[int, int]]], workers: dict[str, int] | None
                  ) -> dict[tuple[int, int], str | None]:
    """The worker each region of the blend is meant for (:func:`owners`; ``cells``: region (ry, rx) ->
    its chunks (cy, cx) of level 0), by its centre, weighed by its chunks' pixels times the tiles
    reaching them (``plan["chunks"]``)."""
    rows, cols = plan["shape"]
    c = plan["chunk"]
    weights = [sum((min(rows, (cy + 1) * c) - cy * c) * (min(cols, (cx + 1) * c) - cx * c)
                   * len(plan["chunks"][f"{cy}.{cx}"]) for cy, cx in cs) for cs in cells.values()]
    points = [((rx + 0.5) * 2 * c, (ry + 0.5) * 2 * c) for ry, rx in cells]
    return dict(zip(cells, owners(points, weights, workers)))


def tile_centre(shape: Sequence[int], transform) -> np.ndarray:
    """The centre (x, y) of a tile of ``shape`` (rows, cols) under ``transform`` (3 x 3, tile -> mosaic)."""
    h, w = shape
    return (np.asarray(transform, float) @ np.array([(w - 1) / 2, (h - 1) / 2, 1.0]))[:2]


def pinned(owner: str | None):
    """The context in which dask tasks made ask for worker ``owner`` (loosely: any worker may still
    run them). A :data:`FREE` task asks for none and comes after the others (dask's priority -1):
    the scheduler holds it back (dask queues tasks without restrictions) until a worker has run
    out of its own; None: nothing asked."""
    if owner is None:
        return contextlib.nullcontext()
    if owner == FREE:
        return dask.annotate(priority=-1)
    return dask.annotate(workers=[owner], allow_other_workers=True)
