"""The stitch's tasks pinned to workers by space (workers.campaign.stitch_owners): the tasks cut into
one run of neighbours per worker, each run's weight its worker's share of the threads; on a
distributed client of two workers every pair, gain and region task runs on the worker it was meant
for, with the same mosaic."""

from __future__ import annotations

import numpy as np
import pytest
import zarr

from pipeline.options import StitchOptions
from workers.bench.stitch import make_campaign
from workers.campaign import stitch_owners as so
from workers.campaign.stitch import open_tiles
from workers.campaign.stitch_job import stitch_tiles


def _grid(nx: int, ny: int, edge: float = 0.25):
    """Centres of an ny x nx grid of tasks, those of the last row and column lighter (the mosaic's edge)."""
    points = [(x, y) for y in range(ny) for x in range(nx)]
    weights = [(edge if x == nx - 1 else 1.0) * (edge if y == ny - 1 else 1.0) for x, y in points]
    return points, weights


def _runs(owners: list[str], points) -> list[str]:
    """The owners in the order of the rows across the longer side (y, then x here)."""
    return [o for _, o in sorted(zip([(y, x) for x, y in points], owners))]


@pytest.mark.parametrize("threads", [{"a": 1, "b": 1}, {"a": 1, "b": 3}, {"a": 2, "b": 1, "c": 1}])
def test_each_worker_gets_one_run_of_neighbours_and_its_share_of_the_weight(threads):
    points, weights = _grid(4, 5)
    owners = so.partition(points, weights, threads)
    runs = _runs(owners, points)
    changes = [k for k in range(1, len(runs)) if runs[k] != runs[k - 1]]
    assert len(changes) == len(threads) - 1, runs  # one run each, in the workers' order
    assert [runs[0]] + [runs[k] for k in changes] == sorted(threads)
    total = sum(weights)
    for name, n in threads.items():
        got = sum(w for w, o in zip(weights, owners) if o == name)
        # each end of a run is off its share by at most half the task across it
        assert abs(got - total * n / sum(threads.values())) <= max(weights) + 1e-9, (name, got)


def test_the_task_across_a_cut_is_left_to_the_first_worker_free():
    points, weights = _grid(4, 5)
    cut = so.partition(points, weights, {"a": 1, "b": 1})
    owners = so.owners(points, weights, {"a": 1, "b": 1})
    runs = _runs(owners, points)
    free = [k for k, o in enumerate(runs) if o == so.FREE]
    assert len(free) == 1 and set(runs[:free[0]]) == {"a"} and set(runs[free[0] + 1:]) == {"b"}, runs
    order = sorted(range(len(points)), key=lambda k: (points[k][1], points[k][0]))
    before = sum(weights[k] for k in order[:free[0]])
    assert before < sum(weights) / 2 < before + weights[order[free[0]]]  # the half falls inside it
    assert all(o == c for o, c in zip(owners, cut) if o != so.FREE)
    # two tasks: the cut falls between them, none is free
    assert so.owners([(0, 0), (1, 0)], [1.0, 1.0], {"a": 1, "b": 1}) == ["a", "b"]


def test_the_runs_are_cut_across_the_longer_side():
    points = [(x, y) for y in range(2) for x in range(8)]  # a strip, 8 wide and 2 high
    owners = so.partition(points, [1.0] * len(points), {"a": 1, "b": 1})
    assert {o for (x, _), o in zip(points, owners) if x < 4} == {"a"}
    assert {o for (x, _), o in zip(points, owners) if x >= 4} == {"b"}


def test_only_a_distributed_client_of_two_workers_or_more_is_cut():
    class Client:  # what workers_of reads of a distributed client
        def __init__(self, workers):
            self.workers = workers

        def scheduler_info(self):
            return {"workers": {addr: {"nthreads": n} for addr, n in self.workers.items()}}

    assert so.workers_of("threads") is None and so.workers_of("sync") is None and so.workers_of(None) is None
    assert so.workers_of(Client({"tcp://a:1": 2})) is None
    assert so.workers_of(Client({"tcp://a:1": 2, "tcp://b:1": 1})) == {"tcp://a:1": 2, "tcp://b:1": 1}
    assert so.owners([(0, 0), (1, 0)], [1, 1], None) == [None, None]


def _arrays(path) -> dict[str, np.ndarray]:
    group = zarr.open_group(str(path), mode="r")
    return {f"{name}/{k}": group[name][k][...] for name in group.group_keys() if name != "OME"
            for k in group[name].array_keys()}


@pytest.mark.slow
def test_on_two_workers_each_task_runs_on_the_worker_it_is_meant_for(tmp_path, monkeypatch):
    """With work stealing off (an idle worker may otherwise take a loosely pinned task), every pair,
    gain and region task not left free runs where :func:`so.owners` put it, both workers get some,
    and the mosaic is the one the threads scheduler makes."""
    import dask

    from workers.runtime.cluster import client_for

    made = make_campaign(tmp_path / "tiles", 2, 4)
    opened, names, specs = open_tiles(made["paths"], None, mask_spheres=False)
    hints = [np.array(h) for h in made["hints"]]
    opts = StitchOptions(chunk=128)

    def stitch(out, scheduler):
        stitch_tiles(specs, str(out), hints=hints, opts=opts, names=names, base_attrs=opened[0].attrs,
                     scheduler=scheduler)

    stitch(tmp_path / "ref.zarr", "threads")
    meant: list[list] = []  # each call's owners: the pair batches, the gain batches, the regions
    real = so.owners
    monkeypatch.setattr(so, "owners", lambda *a: meant.append(real(*a)) or meant[-1])
    with dask.config.set({"distributed.scheduler.work-stealing": False}):
        with client_for(None, n_workers=2, memory_limit="2GiB", set_as_default=False) as client:
            client.get_task_stream()
            stitch(tmp_path / "m.zarr", client)
            ran = {str(t["key"]): t["worker"] for t in client.get_task_stream()}
    assert len(meant) == 3
    for prefix, owners in zip(("pair_batch_task", "gain_batch_task", "region_task"), meant):
        mine = sorted((k, w) for k, w in ran.items() if k.startswith(prefix))
        assert len(mine) == len(owners) > 1, prefix
        # keys count up in the order the tasks are made; a free task may run on either worker
        assert [w for (_, w), o in zip(mine, owners) if o != so.FREE] == [o for o in owners if o != so.FREE], prefix
        assert len(set(owners) - {so.FREE}) == 2, prefix
    want, got = _arrays(tmp_path / "ref.zarr"), _arrays(tmp_path / "m.zarr")
    assert got.keys() == want.keys()
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
