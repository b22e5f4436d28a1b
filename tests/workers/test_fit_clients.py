"""The fit's dask client is its own: passed to every step, never dask's default.

Two fits in two threads of one process (a service's job runner, a campaign's tile tasks) each run
on the scheduler they were given, and neither changes what the process's other code sees: no
default client while they run or after, dask's configuration as it was.
"""

from __future__ import annotations

import copy
import threading

import dask
import numpy as np
import pytest
from distributed import LocalCluster
from distributed.client import _get_global_client

from pipeline.io.result import open_result
from workers.fit.run import run_fit

try:
    from tests.workers import chunk_data as cd
except ImportError:  # tests/workers is not a package: pytest put its folder on sys.path
    import chunk_data as cd


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    root = tmp_path_factory.mktemp("clients")
    return cd.write_set(root / "a", 40, 36, 12, seed=1)[0], cd.write_set(root / "b", 36, 40, 12, seed=2)[0]


def _in_process_cluster() -> LocalCluster:
    return LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0")


def _ran_blocks(cluster: LocalCluster) -> bool:
    """Whether the cluster's scheduler has run block-write tasks (the fit's last step)."""
    prefix = cluster.scheduler.task_prefixes.get("write-block")
    return prefix is not None and prefix.all_durations.get("compute", 0) > 0


def test_a_fit_makes_no_default_client_and_leaves_the_config(captures, tmp_path):
    seen = []

    def progress(fraction, step):  # called by the fit's own thread while its client is up
        seen.append((_get_global_client(), dask.config.get("scheduler", None)))

    with _in_process_cluster() as cluster:
        before = copy.deepcopy(dask.config.config)  # as the cluster's start left it
        run_fit(captures[0], tmp_path / "r.zarr", scheduler=cluster.scheduler_address, chunk=16, progress=progress)
    assert seen, "the fit reported no progress"
    assert all(client is None and scheduler is None for client, scheduler in seen), seen[-1]
    assert _get_global_client() is None
    assert dask.config.config == before


def test_two_fits_in_two_threads_run_on_their_own_schedulers(captures, tmp_path):
    refs = {}
    with _in_process_cluster() as cluster:  # each capture alone, for the reference
        for k, cap in enumerate(captures):
            refs[k] = open_result(run_fit(cap, tmp_path / f"ref{k}.zarr", scheduler=cluster.scheduler_address,
                                          chunk=16))
    clusters = [_in_process_cluster(), _in_process_cluster()]
    before = copy.deepcopy(dask.config.config)
    errors: list[BaseException] = []
    start = threading.Barrier(2)

    def fit(k):
        try:
            start.wait()
            run_fit(captures[k], tmp_path / f"r{k}.zarr", scheduler=clusters[k].scheduler_address, chunk=16)
        except BaseException as exc:  # noqa: BLE001 - raised in the test's thread below
            errors.append(exc)

    try:
        threads = [threading.Thread(target=fit, args=(k,)) for k in (0, 1)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=300)
        assert not errors, errors
        ran = [_ran_blocks(c) for c in clusters]
    finally:
        for c in clusters:
            c.close()
    assert ran == [True, True]
    for k in (0, 1):
        got, ref = open_result(tmp_path / f"r{k}.zarr"), refs[k]
        for name in ("coefficients", "normals", "flags", "classes"):
            np.testing.assert_array_equal(got.read(name), ref.read(name), err_msg=name)
    assert _get_global_client() is None
    assert dask.config.config == before
