"""Where the work runs: a dask ``LocalCluster`` by default, or an existing scheduler.

Every size of job takes the same path: :func:`get_client` returns a :class:`distributed.Client`;
the caller submits the same graph whether it talks to two local processes or to a cluster.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import os
from collections.abc import Iterator
from pathlib import Path

import dask
import psutil
from distributed import Client, LocalCluster
from distributed.utils import get_mp_context

from pipeline.errors import ParameterError
from workers.runtime import forkserver
from workers.runtime.backends import BACKENDS, CLUSTER_CHOICES, is_address, load_cluster_config, resolve_cluster, start_cluster
from workers.runtime.lineage import client_name

logger = logging.getLogger(__name__)

__all__ = ["get_client", "client_for", "client_started", "default_workers", "scheduler_for", "WORKER_ENVIRON"]

#: dask configuration of the local cluster's worker processes (measurements: BENCHMARKS.md, scale):
#: glibc's malloc defaults (the nanny's ``MALLOC_TRIM_THRESHOLD_`` turns off glibc's dynamic mmap
#: threshold, and every temporary above 128 kB is then page-faulted in afresh: set it on your own
#: workers too, ``deploy/dask.yaml``); one BLAS / OpenMP thread per worker process (the cluster has
#: one worker per core); ``workers.runtime.preload`` loads the fit's modules and compiled kernel while a
#: worker starts; no statistical profiler (it samples every thread every 10 ms for a dashboard
#: page a local cluster has no server for).
_PRE_SPAWN = "distributed.nanny.pre-spawn-environ."
WORKER_ENVIRON = {_PRE_SPAWN + "MALLOC_TRIM_THRESHOLD_": None,
                  **{_PRE_SPAWN + k: v for k, v in forkserver.THREAD_ENVIRON.items()},
                  "distributed.worker.preload": ["workers.runtime.preload"],
                  "distributed.worker.profile.enabled": False}


def _use_forkserver() -> None:
    """Local workers (and those a nanny restarts) are forked from multiprocessing's forkserver,
    which imports :data:`workers.runtime.forkserver.PRELOAD` once, in the workers' environment
    (:func:`workers.runtime.forkserver.ensure_started`; the ``tessera`` script may have started it already).
    Ours replaces the list distributed sets on its first :func:`distributed.utils.get_mp_context`
    call. Set for the process, so that restarts take the same path; where there is no forkserver
    (Windows) workers are spawned."""
    if not forkserver.available():  # pragma: no cover - not POSIX
        return
    dask.config.set({"distributed.worker.multiprocessing-method": "forkserver"})
    get_mp_context()  # distributed's own preload list, set once, before ours replaces it
    forkserver.ensure_started()


def default_workers() -> int:
    """Number of worker processes of a local cluster: the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def get_client(
    scheduler: str | None = None,
    *,
    n_workers: int | None = None,
    threads_per_worker: int = 1,
    memory_limit: str | int | None = None,
    timeout: str = "10s",
    processes: bool = True,
    config: dict | None = None,
    set_as_default: bool = False,
    name: str | None = None,
):
    """Connect to a dask scheduler, or start a cluster: the one place tessera makes a dask client
    (the command line's ``--cluster`` / ``--scheduler`` and the service's job runner alike).

    Parameters
    ----------
    scheduler : str or None
        ``None`` or ``"local"`` starts a :class:`distributed.LocalCluster` of worker *processes*
        on this machine; the address of a running dask scheduler (``tcp://host:8786``) connects
        to it; ``"slurm"`` or ``"kubernetes"`` starts that cluster (:mod:`workers.runtime.backends`) with
        its section of ``config``.
    n_workers : int, optional
        Worker processes of the local cluster; default one per core (:func:`default_workers`).
        Ignored with a scheduler address.
    threads_per_worker : int
        Threads per local worker. One keeps the BLAS of each worker from fighting the others.
    memory_limit : str or int, optional
        Per-worker memory limit of the local cluster; default the machine's memory divided
        between the workers.
    timeout : str
        How long to try to reach ``scheduler``.
    processes : bool
        Local cluster of worker processes (default) or of threads in this process.
    config : mapping, optional
        The cluster configuration file's contents (:func:`workers.runtime.backends.load_cluster_config`).
    set_as_default : bool
        Make the client dask's default for the whole process (``dask.compute`` without a
        scheduler then runs on it). Off by default: tessera passes its client to every step, so
        that two jobs in one process (threads of a service, tasks of a worker) keep their own.
    name : str, optional
        The client's name; default, inside a dask task, one after that task
        (:func:`workers.runtime.lineage.client_name`), so that stopping the task finds what it submitted.

    Returns
    -------
    distributed.Client
        Close it when done; a local cluster is closed with it (``client.close()`` then
        ``client.cluster.close()``), or use :func:`client_for`.

    Raises
    ------
    ParameterError
        The scheduler address cannot be reached, the cluster cannot start, or a bad ``scheduler``.
    """
    _quiet_distributed()
    client_kw = {"set_as_default": set_as_default, "name": name or client_name()}
    if scheduler == "local":
        scheduler = None
    if scheduler in BACKENDS:
        return Client(start_cluster(scheduler, config or {}), **client_kw)
    if scheduler and not is_address(scheduler):
        raise ParameterError(f"--cluster {scheduler!r}: not one of {CLUSTER_CHOICES}")
    if scheduler:
        return _connect(scheduler, timeout, client_kw)
    cluster = _local_cluster(n_workers, threads_per_worker, memory_limit, processes)
    return Client(cluster, **client_kw)


def _connect(address: str, timeout: str, client_kw: dict):
    """A client of the running scheduler at ``address``."""
    try:
        client = Client(address, timeout=timeout, **client_kw)
    except (OSError, TimeoutError) as exc:
        raise ParameterError(
            f"--scheduler {address}: cannot reach a dask scheduler there ({exc}); "
            "start one with `dask scheduler` or omit --scheduler to run locally"
        ) from None
    logger.info("connected to dask scheduler %s (%d workers)", address,
                len(client.scheduler_info().get("workers", {})))
    return client


def _local_cluster(n_workers: int | None, threads_per_worker: int, memory_limit, processes: bool) -> LocalCluster:
    """A :class:`distributed.LocalCluster` on this machine (:func:`get_client`'s parameters); its
    worker processes forked from the forkserver, with :data:`WORKER_ENVIRON`."""
    n = default_workers() if n_workers is None else int(n_workers)
    if n < 1:
        raise ParameterError(f"n_workers={n_workers}: need at least one worker process")
    if memory_limit is None:
        memory_limit = int(psutil.virtual_memory().total * 0.8 / n)
    if processes:
        _use_forkserver()
    with dask.config.set(WORKER_ENVIRON if processes else {}):
        cluster = LocalCluster(
            n_workers=n,
            threads_per_worker=threads_per_worker,
            processes=processes,
            memory_limit=memory_limit,
            dashboard_address="127.0.0.1:0",
            silence_logs=logging.ERROR if logging.getLogger().getEffectiveLevel() > logging.DEBUG else False,
            **({"host": "127.0.0.1"} if processes else {}),  # scheduler on loopback (inproc without)
        )
    logger.info("started a local dask cluster: %d worker processes x %d threads", n, threads_per_worker)
    return cluster


def _quiet_distributed() -> None:
    """Keep dask's own INFO chatter out of the command line's output unless --debug."""
    level = logging.getLogger().getEffectiveLevel()
    if level > logging.DEBUG:
        for name in ("distributed", "distributed.scheduler", "distributed.nanny", "distributed.worker",
                     "distributed.core", "distributed.http.proxy", "distributed.batched"):
            logging.getLogger(name).setLevel(logging.ERROR)


@contextlib.contextmanager
def client_started(scheduler: str | None = None, **kwargs) -> Iterator:
    """Like :func:`client_for`, but the cluster starts in a background thread while the caller
    goes on (opening its input, say); the context yields a :class:`concurrent.futures.Future` of
    the client (``.done()``: is it up yet; ``.result()``: wait for it).

    Errors of :func:`get_client` (an unreachable scheduler) are raised by ``.result()``.
    """
    pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="tessera-cluster")
    kwargs.setdefault("name", client_name())  # named after this thread's task, not the pool's
    future = pool.submit(get_client, scheduler, **kwargs)
    pool.shutdown(wait=False)
    try:
        yield future
    finally:
        try:
            client = future.result()
        except Exception:  # already raised to the caller (or the caller failed first)
            client = None
        if client is not None:
            _close(client, scheduler)


@contextlib.contextmanager
def client_for(scheduler: str | None = None, **kwargs) -> Iterator:
    """Context manager around :func:`get_client` that closes what it started."""
    client = get_client(scheduler, **kwargs)
    try:
        yield client
    finally:
        _close(client, scheduler)


def _close(client, scheduler: str | None) -> None:
    """Close a client, and the cluster it started (never an existing scheduler)."""
    cluster = client.cluster  # None for a client of an existing scheduler
    client.close()
    if cluster is not None:
        cluster.close()


@contextlib.contextmanager
def scheduler_for(cluster: str | None, config_file: str | Path | None = None) -> Iterator[str | None]:
    """A command's cluster for its whole run: yields the scheduler address its steps submit to.

    ``None`` (local) yields ``None``: each step then uses the local cluster it starts itself as
    before. An address is yielded as it is. ``slurm`` / ``kubernetes`` start that cluster once
    (through :func:`workers.runtime.cluster.get_client`), yield its scheduler's address and close it at
    the end, so a campaign's tiles and its stitch share one cluster.
    """
    spec = resolve_cluster(cluster)
    config = load_cluster_config(config_file)
    if spec is None or spec not in BACKENDS:
        if spec is not None and not is_address(spec):
            raise ParameterError(f"--cluster {spec!r}: not one of {CLUSTER_CHOICES}")
        yield spec
        return
    with client_for(spec, config=config) as client:
        yield client.scheduler.address
