"""Where the work runs: a dask ``LocalCluster`` by default, or an existing scheduler.

Every size of job takes the same path: :func:`get_client` returns a :class:`distributed.Client`;
the caller submits the same graph whether it talks to two local processes or to a cluster.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator

import psutil

from pipeline.errors import ParameterError

logger = logging.getLogger(__name__)

__all__ = ["get_client", "client_for", "client_started", "default_workers", "start_forkserver", "WORKER_ENVIRON"]

#: dask configuration of the local cluster's worker processes. distributed's nanny sets
#: ``MALLOC_TRIM_THRESHOLD_=65536`` in every worker by default, and an explicit trim threshold
#: switches off glibc's dynamic mmap threshold: every array above 128 kB is then mmapped and
#: page-faulted in afresh, which made the fit kernel ~1.9x slower (a 512^2 x 48 block in bands:
#: 0.67 s with glibc's defaults, 1.25 s with the nanny's setting, same machine, same run).
#: The fit's temporaries are bounded by its bands, so glibc's dynamic thresholds (at most 32 MB
#: per mmap threshold, 64 MB trim) keep memory bounded as well. Set it on your own dask workers
#: (``deploy/dask.yaml``) when you pass ``--scheduler``.
#: ``workers.preload`` loads the fit's modules and compiled kernel while the workers start.
#: One BLAS / OpenMP thread per worker process (distributed's defaults too, stated here because
#: :func:`start_forkserver` applies them to the server the workers are forked from: a worker with
#: a BLAS thread pool of its own on a machine already given one worker per core ran 2-3x slower).
#: No statistical profiler in the workers: it samples every thread's stack every 10 ms for the
#: dashboard's profile page, which a local cluster here has no server for (the task stream, from
#: which a fit's profile comes, is the scheduler's). 2048^2 fit: 0.965x the time without it
#: (median of 10 alternating pairs).
_PRE_SPAWN = "distributed.nanny.pre-spawn-environ."
WORKER_ENVIRON = {_PRE_SPAWN + "MALLOC_TRIM_THRESHOLD_": None,
                  _PRE_SPAWN + "OMP_NUM_THREADS": 1, _PRE_SPAWN + "MKL_NUM_THREADS": 1,
                  _PRE_SPAWN + "OPENBLAS_NUM_THREADS": 1,
                  "distributed.worker.preload": ["workers.preload"],
                  "distributed.worker.profile.enabled": False}


#: what the server the local workers are forked from imports once (see :func:`_use_forkserver`).
#: ``workers.cli`` too: multiprocessing makes every child import the parent's main module (the
#: ``tessera`` script, which imports ``workers.cli``, 0.45 s alone), and it is then imported once.
#: (End to end at 1024^2 the difference is below this machine's noise: 7.5-8.5 s either way.)
#: ``workers.fastexit`` last: the server then ends without the teardown of all these modules
#: (0.4-0.5 s) once the process that started it has ended; until it has, whoever reads that
#: process's stdout or stderr to their end waits, since the server holds them too.
FORKSERVER_PRELOAD = ["distributed", "numpy", "dask.array", "zarr", "workers.preload", "workers.cli",
                      "workers.fastexit"]


def _use_forkserver() -> None:
    """Local workers are forked from a server process that has imported the fit once.

    distributed spawns its worker processes by default: each imports python's and tessera's
    modules afresh (about 1.5 s of CPU, while on two cores the client is starting too), and a
    nanny restarting a killed worker pays it again. A forkserver pays it once; its children
    start with the modules and the compiled kernel in memory. The method is set for the process
    (not only while the cluster starts) so that restarts take the same path. Where there is no
    forkserver (Windows), distributed's default stays.
    """
    import multiprocessing

    import dask

    if "forkserver" not in multiprocessing.get_all_start_methods():  # pragma: no cover - not POSIX
        return
    dask.config.set({"distributed.worker.multiprocessing-method": "forkserver"})
    from distributed.utils import get_mp_context

    get_mp_context()  # distributed sets its own preload list (pandas...) on the first call
    # ours replaces it, and the server starts now with the workers' environment: started by the
    # first nanny it would take that nanny's (and whatever an earlier cluster of other settings
    # left in this process's environment, e.g. distributed's MALLOC_TRIM_THRESHOLD_)
    start_forkserver()


def start_forkserver(*, fork: bool = False) -> str | None:
    """Start the server the local workers will be forked from, now and without waiting for it: its
    imports (:data:`FORKSERVER_PRELOAD`, about 1.5 s) then overlap the caller's own imports.

    The server gets the workers' pre-spawn environment (:data:`WORKER_ENVIRON`), as it would if
    the first worker's nanny started it; this process's environment is changed only for the
    moment of the spawn (as the nanny itself does from its event loop's thread), best while this
    process has one thread (a command's first step). A no-op once the server runs, and where there
    is no forkserver.

    ``fork=True`` (``tessera fit``'s first step): the server is a fork of this process, which has
    then started python and imported numpy and the command line already; a new interpreter would
    do that again while, on two cores, this process is busy starting the cluster (the server's CPU
    2.23 -> 1.81 s, its workers up 0.45 s earlier, in one measured run); see
    :func:`_fork_forkserver`. It falls back to a new interpreter where a fork is not safe.

    Returns how the server was started: ``"forked"``, ``"spawned"``, or ``None`` (running already,
    or no forkserver here).
    """
    import multiprocessing

    if "forkserver" not in multiprocessing.get_all_start_methods():  # pragma: no cover - not POSIX
        return None
    from multiprocessing import forkserver

    multiprocessing.get_context("forkserver").set_forkserver_preload(FORKSERVER_PRELOAD)
    if getattr(forkserver._forkserver, "_forkserver_pid", None) is not None:
        forkserver.ensure_running()  # up already (restarted if it died)
        return None
    spawn_env = {k[len(_PRE_SPAWN):]: v for k, v in WORKER_ENVIRON.items() if k.startswith(_PRE_SPAWN)}
    if fork and _fork_forkserver(forkserver._forkserver, spawn_env):
        return "forked"
    saved = {k: os.environ.get(k) for k in spawn_env}
    try:
        _set_environ(spawn_env)  # None: unset (glibc's defaults for MALLOC_TRIM_THRESHOLD_)
        forkserver.ensure_running()  # spawns the server with this environment and returns
    finally:
        _set_environ(saved)
    return "spawned"


def _fork_forkserver(server, environ: dict) -> bool:
    """Start multiprocessing's forkserver ``server`` as a fork of this process: what
    ``ForkServer.ensure_running`` does, with ``os.fork()`` in place of a new interpreter.

    Done on Linux only (macOS's system libraries, which numpy may use, do not survive a fork, and
    python spawns there by default for that reason), and only while this process has one thread:
    one python thread, and neither numba (its thread pools) nor zarr (its event loop's thread)
    loaded yet; numpy's and scipy's OpenBLAS stop their threads around a fork themselves.
    Otherwise, or if this python's forkserver lacks what is used here, it returns False and the
    caller spawns the server as usual. A server that dies is restarted by ``ensure_running``, as a
    new interpreter.

    The child becomes the server: it takes the workers' environment and one BLAS thread (the
    environment alone does not reach a BLAS loaded already), imports :data:`FORKSERVER_PRELOAD`
    (what this process has imported is there already) and serves until every process holding the
    server's pipe has ended. It then ends by ``os._exit``: none of this process's ``atexit``
    callbacks (its temporary folders...) may run there.
    """
    import socket
    import sys
    import threading
    from multiprocessing import connection, forkserver, resource_tracker, util

    if (not sys.platform.startswith("linux")  # macOS: a fork after its system libraries is unsafe
            or threading.active_count() != 1 or "numba" in sys.modules or "zarr" in sys.modules
            or not all(hasattr(server, a) for a in ("_lock", "_forkserver_address", "_forkserver_alive_fd",
                                                     "_forkserver_pid", "_preload_modules"))):
        return False
    with server._lock:
        resource_tracker.ensure_running()  # as ensure_running does: the workers share its tracker
        with socket.socket(socket.AF_UNIX) as listener:
            address = connection.arbitrary_address("AF_UNIX")
            listener.bind(address)
            if not util.is_abstract_socket_namespace(address):
                os.chmod(address, 0o600)
            listener.listen()
            alive_r, alive_w = os.pipe()
            preload = list(server._preload_modules)
            pid = os.fork()
            if pid == 0:  # the server
                code = 1
                try:
                    os.close(alive_w)
                    _as_a_new_interpreter(environ)
                    forkserver.main(listener.fileno(), alive_r, preload)
                except SystemExit:  # every process holding the pipe has ended
                    code = 0
                except BaseException:  # pragma: no cover - the server failed
                    import traceback

                    traceback.print_exc()
                finally:
                    from workers.fastexit import flush_stdio

                    flush_stdio()
                    os._exit(code)
            os.close(alive_r)
        server._forkserver_address = address
        server._forkserver_alive_fd = alive_w
        server._forkserver_pid = pid
    logger.debug("forked the local workers' server (pid %d)", pid)
    return True


def _as_a_new_interpreter(environ: dict) -> None:
    """In the forked server: what its workers would find in a new interpreter, not this command's
    settings (its log handler, which would print every worker's INFO lines; its one-line
    warnings), and the workers' environment and BLAS threads."""
    import logging
    import warnings

    from threadpoolctl import threadpool_limits

    root = logging.getLogger()
    for handler in list(root.handlers):
        root.removeHandler(handler)
    root.setLevel(logging.WARNING)
    warnings.showwarning = getattr(warnings, "_showwarning_orig", warnings.showwarning)
    _set_environ(environ)
    threadpool_limits(1)


def _set_environ(values: dict) -> None:
    """Set these environment variables (``None``: unset)."""
    for k, v in values.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = str(v)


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
    set_as_default: bool = True,
):
    """Connect to a dask scheduler, or start a cluster: the one place tessera makes a dask client
    (the command line's ``--cluster`` / ``--scheduler`` and the service's job runner alike).

    Parameters
    ----------
    scheduler : str or None
        ``None`` or ``"local"`` starts a :class:`distributed.LocalCluster` of worker *processes*
        on this machine; the address of a running dask scheduler (``tcp://host:8786``) connects
        to it; ``"slurm"`` or ``"kubernetes"`` starts that cluster (:mod:`workers.backends`) with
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
        The cluster configuration file's contents (:func:`workers.backends.load_cluster_config`).
    set_as_default : bool
        Make the client dask's default (a service running other work beside it says False).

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
    from distributed import Client, LocalCluster

    from workers.backends import BACKENDS, CLUSTER_CHOICES, is_address, start_cluster

    _quiet_distributed()
    if scheduler == "local":
        scheduler = None
    if scheduler in BACKENDS:
        cluster = start_cluster(scheduler, config or {})
        return Client(cluster, set_as_default=set_as_default)
    if scheduler and not is_address(scheduler):
        raise ParameterError(f"--cluster {scheduler!r}: not one of {CLUSTER_CHOICES}")
    if scheduler:
        try:
            client = Client(scheduler, timeout=timeout, set_as_default=set_as_default)
        except (OSError, TimeoutError) as exc:
            raise ParameterError(
                f"--scheduler {scheduler}: cannot reach a dask scheduler there ({exc}); "
                "start one with `dask scheduler` or omit --scheduler to run locally"
            ) from None
        logger.info("connected to dask scheduler %s (%d workers)", scheduler,
                    len(client.scheduler_info().get("workers", {})))
        return client
    n = default_workers() if n_workers is None else int(n_workers)
    if n < 1:
        raise ParameterError(f"n_workers={n_workers}: need at least one worker process")
    if memory_limit is None:
        memory_limit = int(psutil.virtual_memory().total * 0.8 / n)
    import dask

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
    client = Client(cluster, set_as_default=set_as_default)
    logger.info("started a local dask cluster: %d worker processes x %d threads", n, threads_per_worker)
    return client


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
    import concurrent.futures

    pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="tessera-cluster")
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
