"""workers.runtime.lineage: the scheduler finds the workers computing a task and everything it spawned."""

from __future__ import annotations

import threading
import time

import dask
import pytest
from distributed import Client, LocalCluster

from workers.runtime.cluster import get_client
from workers.runtime.lineage import client_name, restart_workers, running_workers, task_tag

RELEASE = threading.Event()  # the thread cluster runs in this process: the tasks wait on it


def hold(name: str) -> str:
    RELEASE.wait(60)
    return name


def last(value: str) -> str:
    return value


def parent(scheduler: str) -> str:
    """Submits a graph (a holding task and a terminal task that needs it) from a client made here."""
    client = get_client(scheduler, set_as_default=False)
    try:
        graph = dask.delayed(last)(dask.delayed(hold, pure=False)("child"))
        return client.compute(graph).result()
    finally:
        client.close()


@pytest.fixture
def cluster():
    RELEASE.clear()
    with LocalCluster(n_workers=3, threads_per_worker=1, processes=False, dashboard_address="127.0.0.1:0") as c, \
            Client(c, set_as_default=False) as client:
        yield client
    RELEASE.set()


def _processing(client, key):
    def where():
        return {w for w, keys in client.processing().items() if key in keys}
    deadline = time.monotonic() + 30
    while not where() and time.monotonic() < deadline:
        time.sleep(0.05)
    return where()


def test_a_tasks_spawned_graph_and_its_dependencies_are_found_and_nothing_else(cluster):
    root = cluster.submit(parent, cluster.scheduler.address, key="root-task", pure=False)
    other = cluster.submit(hold, "unrelated", key="other-task", pure=False)
    root_on, other_on = _processing(cluster, "root-task"), _processing(cluster, "other-task")
    deadline = time.monotonic() + 30
    while len(running_workers(cluster, "root-task")) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    found = running_workers(cluster, "root-task")
    child_on = set(found) - root_on
    assert root_on <= set(found) and len(child_on) == 1, (found, root_on)  # the holding dependency, not the last
    assert not (other_on & set(found)), (found, other_on)
    assert set(running_workers(cluster, "root-task", spawned_only=True)) == child_on
    assert all(nanny is None for nanny in found.values())  # threads: nobody to restart them
    assert restart_workers(cluster, found) == {addr: "no nanny" for addr in found}
    RELEASE.set()
    assert root.result(timeout=30) == "child" and other.result(timeout=30) == "unrelated"


def test_clients_are_named_after_the_task_they_are_made_in(cluster):
    assert client_name() is None  # not in a task
    assert cluster.submit(client_name, key="naming", pure=False).result() == task_tag("naming")
