"""The server the local cluster's worker processes are forked from (multiprocessing's forkserver).

The server imports :data:`PRELOAD` once (dask, zarr, the fit and its compiled kernel, about a
second of CPU), and every local worker, and any a nanny restarts, is a fork of it that starts with
them loaded. Its environment is the workers': one BLAS / OpenMP thread each (the cluster has one
worker per core), and it must be set when the server starts, because the server loads the BLAS.

This module imports only the standard library, so that the ``tessera`` script can start the
server first thing (:func:`start_early`), before its own imports: the server's imports then run
on the other core while the command line loads.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.forkserver
import os

__all__ = ["PRELOAD", "THREAD_ENVIRON", "ensure_started", "start_early", "starts_local_cluster", "stop"]

#: what the server imports once. Not the command line: the ``tessera`` script, which
#: multiprocessing runs again in the server, imports only :mod:`workers.entry`.
PRELOAD = ["distributed", "numpy", "dask.array", "zarr", "workers.runtime.preload"]

#: the workers' thread settings (a variable already set in this process's environment wins, as it
#: does for a dask nanny's ``pre-spawn-environ``)
THREAD_ENVIRON = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}

#: the commands that start a local cluster
LOCAL_CLUSTER_COMMANDS = frozenset({"fit", "run", "job", "ingest", "demo"})


def available() -> bool:
    """Whether this platform has a forkserver (POSIX)."""
    return "forkserver" in multiprocessing.get_all_start_methods()


def ensure_started() -> None:
    """Start the server with :data:`PRELOAD` and the workers' environment, unless it runs already.

    The variables are set in this process only while the server is started."""
    if not available():  # pragma: no cover - not POSIX
        return
    multiprocessing.get_context("forkserver").set_forkserver_preload(PRELOAD)
    missing = {k: v for k, v in THREAD_ENVIRON.items() if k not in os.environ}
    os.environ.update(missing)
    try:
        multiprocessing.forkserver.ensure_running()
    finally:
        for key in missing:
            os.environ.pop(key, None)


def starts_local_cluster(argv: list[str], environ=os.environ) -> bool:
    """Whether the command line ``argv`` (without the program) will start a local cluster: one of
    :data:`LOCAL_CLUSTER_COMMANDS`, no ``--help``, and no other cluster named by ``--scheduler``,
    ``--cluster`` or ``TESSERA_CLUSTER``."""
    words = [a for a in argv if not a.startswith("-")]
    if not words or words[0] not in LOCAL_CLUSTER_COMMANDS:
        return False
    if any(a in ("--help", "-h") or a == "--scheduler" or a.startswith("--scheduler=") for a in argv):
        return False
    cluster = environ.get("TESSERA_CLUSTER", "local")
    for i, a in enumerate(argv):
        if a == "--cluster" and i + 1 < len(argv):
            cluster = argv[i + 1]
        elif a.startswith("--cluster="):
            cluster = a.split("=", 1)[1]
    return cluster in ("", "local")


def start_early(argv: list[str]) -> None:
    """Start the server now when the command will start a local cluster (the ``tessera`` script
    calls it before it imports the command line)."""
    if starts_local_cluster(argv):
        ensure_started()


def stop() -> None:
    """Stop the server this process started, if it runs: the ``tessera`` script calls it once its
    command is done (its local clusters closed). Left to itself, the server exits after this
    process, and only then tears down its interpreter (~0.4 s with the fit loaded), holding the
    command's stdout and stderr open all that time: a caller reading them to their end (a pipe,
    ``| tee log``) would wait for it. Its workers have exited with their cluster, and it holds no
    other state. It is not waited for: multiprocessing reaps it, and starts a new one should this
    process need one again (:func:`ensure_started`)."""
    import psutil  # lazy: the standard library only at this module's import (above)

    for child in psutil.Process().children():
        try:
            if any("multiprocessing.forkserver" in part for part in child.cmdline()):
                child.terminate()
        except psutil.Error:  # gone already, or not ours to inspect
            pass
