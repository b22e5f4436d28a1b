"""Where the work runs (issue 5): a LocalCluster of worker processes, or an existing scheduler;
and the progress a job reports (a fraction the service reads, a bar on a terminal)."""

from __future__ import annotations

import logging
import os
import threading

import pytest

from pipeline.errors import ParameterError
from workers.runtime.cluster import client_for, default_workers, get_client
from workers.runtime.progress import FractionRecorder, Phases, terminal_progress

try:
    from tests.workers import chunk_data as cd
except ImportError:  # tests/workers is not a package: pytest put its folder on sys.path
    import chunk_data as cd


def _square(x):
    return x * x


def test_local_cluster_has_one_worker_process_per_core():
    assert default_workers() == len(os.sched_getaffinity(0))
    with client_for(None, memory_limit="1GiB") as client:
        pids = client.run(os.getpid)
        assert len(pids) == default_workers()
        assert os.getpid() not in pids.values() and len(set(pids.values())) == len(pids)  # processes
        threads = {w["nthreads"] for w in client.scheduler_info()["workers"].values()}
        assert threads == {1}
        assert client.submit(_square, 7).result() == 49
        cluster = client.cluster
    assert cluster.status.name == "closed"  # client_for closes the cluster it started


def test_existing_scheduler_is_used_and_left_running():
    with cd.local_cluster(2) as cluster:
        with client_for(cluster.scheduler_address) as client:
            assert len(client.scheduler_info()["workers"]) == 2
            assert client.scheduler.address == cluster.scheduler_address
            assert sum(client.gather(client.map(_square, range(5)))) == 30
        assert cluster.status.name == "running"  # not ours to close
        client = get_client(cluster.scheduler_address)
        try:
            assert client.submit(_square, 3).result() == 9
        finally:
            client.close()


def test_unreachable_scheduler_is_a_clear_error():
    with pytest.raises(ParameterError, match=r"--scheduler tcp://127.0.0.1:9: cannot reach a dask scheduler"):
        get_client("tcp://127.0.0.1:9", timeout="1s")
    with pytest.raises(ParameterError, match="n_workers=0: need at least one worker process"):
        get_client(None, n_workers=0)


def test_phases_give_one_monotone_fraction():
    rec = FractionRecorder()
    ph = Phases(rec, {"scale": 1, "fit": 3})
    ph.report("scale", 0.5)
    ph.report("scale", 1.0)
    ph.report("fit", 0.5, "block 2/4")
    ph.report("scale", 0.0)  # a phase re-entered must not move the fraction back
    ph.report("fit", 2.0)  # clipped
    fractions = [f for f, _ in rec.history]
    assert fractions == pytest.approx([0.125, 0.25, 0.625, 0.625, 1.0])  # weights 1:3
    assert rec.step == "fit" and rec.history[2][1] == "fit: block 2/4"
    assert all(b >= a for a, b in zip(fractions, fractions[1:]))


def test_fraction_recorder_is_read_from_another_thread():
    rec = FractionRecorder()
    seen = []

    def work():
        for i in range(1, 201):
            rec(i / 200, f"step {i}")

    t = threading.Thread(target=work)
    t.start()
    while t.is_alive():
        seen.append(rec.fraction)
    t.join()
    assert rec.fraction == 1.0 and rec.step == "step 200"
    assert all(b >= a for a, b in zip(seen, seen[1:]))


def test_terminal_progress_logs_when_not_a_terminal(caplog):
    with caplog.at_level(logging.INFO, logger="workers.runtime.progress"):
        with terminal_progress("fit", enabled=False) as progress:
            for i in range(11):
                progress(i / 10, f"block {i}")
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0].startswith("fit:   0%") and lines[-1].startswith("fit: 100%")
    assert len(lines) == 11


def test_terminal_progress_draws_a_bar(capsys):
    with terminal_progress("fit", enabled=True) as progress:
        progress(0.5, "half")
    err = capsys.readouterr().err
    assert "fit" in err and "100.0%" in err


def _worker_state():
    import sys

    return os.environ.get("MALLOC_TRIM_THRESHOLD_"), "pipeline.fastfit" in sys.modules, os.environ.get("OPENBLAS_NUM_THREADS")


def _worker_profiles(dask_worker):
    """Whether this worker runs distributed's statistical profiler (its periodic callbacks)."""
    import dask

    return dask.config.get("distributed.worker.profile.enabled"), sorted(
        name for name in dask_worker.periodic_callbacks if "profile" in name)


def test_local_workers_keep_glibc_malloc_defaults_and_preload_the_fit(monkeypatch):
    """distributed's MALLOC_TRIM_THRESHOLD_=65536 slows the fit kernel ~1.9x (BENCHMARKS.md,
    scale): the local cluster unsets it and preloads the fit, as deploy/dask.yaml does for a
    cluster of one's own."""
    import yaml

    from workers.runtime.cluster import WORKER_ENVIRON

    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    with client_for(None, n_workers=1, memory_limit="1GiB") as client:
        (state,) = client.run(_worker_state).values()
        (profiles,) = client.run(_worker_profiles).values()
    assert state == (None, True, "1")
    assert profiles == (False, [])  # no stack sampling every 10 ms in the local workers (0.965x the time)
    cfg = yaml.safe_load(open(os.path.join(os.path.dirname(__file__), "..", "..", "deploy", "dask.yaml")))
    d = cfg["distributed"]
    assert d["nanny"]["pre-spawn-environ"] == {"MALLOC_TRIM_THRESHOLD_": None}  # the rest: distributed's defaults
    assert d["worker"]["preload"] == WORKER_ENVIRON["distributed.worker.preload"]
    assert WORKER_ENVIRON["distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_"] is None


def test_local_workers_are_forked_from_a_server_that_imported_the_fit():
    """Spawned workers import everything afresh (~1.5 s of CPU each, and again on every restart):
    the local cluster's workers come from a forkserver that has imported the fit once, so their
    parent is that server, not this process, and they start with the kernel loaded."""
    import dask

    with client_for(None, n_workers=1, memory_limit="1GiB") as client:
        (ppid,) = client.run(os.getppid).values()
        (state,) = client.run(_worker_state).values()
    assert dask.config.get("distributed.worker.multiprocessing-method") == "forkserver"
    assert ppid != os.getpid()
    assert state[1:] == (True, "1")


def _blas_threads():
    """Threads of the OpenBLAS that numpy loaded in this process (None: no OpenBLAS found)."""
    import ctypes

    import numpy  # noqa: F401  (loads the library)

    for path in sorted({line.split()[-1] for line in open("/proc/self/maps") if "openblas" in line.lower()}):
        lib = ctypes.CDLL(path)
        for name in ("scipy_openblas_get_num_threads64_", "openblas_get_num_threads64_", "openblas_get_num_threads"):
            if hasattr(lib, name):
                return int(getattr(lib, name)())
    return None


def _worker_view():
    """What a worker process sees of its start: its parent's command line, its root log handlers."""
    import logging

    with open(f"/proc/{os.getppid()}/cmdline", "rb") as f:
        parent = f.read().decode().split("\0")
    return parent, len(logging.getLogger().handlers)


def test_local_workers_get_their_environment_and_leave_ours():
    """The local workers have one BLAS thread each (a pool per worker made the fit 2-3x slower),
    glibc's malloc defaults and no log handler of the command's, and this process's BLAS stays as it
    was. In a fresh interpreter, with the command line's logging: the forkserver is per process."""
    import json
    import subprocess
    import sys

    code = (
        "import os, json, sys, logging\n"
        "logging.basicConfig(level=logging.INFO)  # as the command line does\n"
        "from workers.runtime.cluster import client_for\n"
        "from tests.workers.test_cluster import _blas_threads, _worker_view\n"
        "blas = _blas_threads()\n"
        "with client_for(None, n_workers=1, memory_limit='1GiB') as c:\n"
        "    (w,) = c.run(_blas_threads).values()\n"
        "    (env,) = c.run(lambda: os.environ.get('MALLOC_TRIM_THRESHOLD_', 'unset')).values()\n"
        "    (view,) = c.run(_worker_view).values()\n"
        "    total = c.submit(sum, range(10)).result()\n"
        "print(json.dumps([blas == _blas_threads(), w, env, view[1], total]))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "MALLOC_TRIM_THRESHOLD_")}
    root = os.path.join(os.path.dirname(__file__), "..", "..")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120,
                         cwd=root)
    assert out.returncode == 0, out.stderr[-2000:]
    blas_kept, w, malloc, handlers, total = json.loads(out.stdout.strip().splitlines()[-1])
    # the worker's OpenBLAS runs one thread (measured through the library, not the variable)
    assert (blas_kept, w, malloc, total) == (True, 1, "unset", 45)
    assert handlers == 0  # the command's log handler stays in the command (else every worker INFO line prints)
    assert "INFO distributed.worker" not in out.stderr


def test_client_started_starts_the_cluster_in_the_background_and_closes_it():
    from workers.runtime.cluster import client_started

    with client_started(None, n_workers=1, memory_limit="1GiB") as future:
        client = future.result()
        assert future.done()
        assert client.submit(_square, 7).result() == 49
        cluster = client.cluster
    assert client.status == "closed" and cluster.status.name == "closed"
    with pytest.raises(ParameterError, match="--scheduler tcp://127.0.0.1:1"):
        with client_started("tcp://127.0.0.1:1", timeout="1s") as future:
            future.result()
