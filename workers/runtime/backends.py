"""The clusters tessera can run on, besides its own local one: SLURM (dask-jobqueue) and Kubernetes
(the dask-kubernetes operator's ``KubeCluster``).

:func:`workers.runtime.cluster.get_client` is the one entry point; it calls :func:`start_cluster` here
for ``--cluster slurm`` and ``--cluster kubernetes``. A backend's parameters come from the
cluster configuration file (``--cluster-config FILE`` or ``TESSERA_CLUSTER_CONFIG``), a YAML
mapping with one section per backend (``deploy/cluster.yaml`` is a documented example)::

    slurm:                  # keyword arguments of dask_jobqueue.SLURMCluster
      cores: 1
      memory: 4GiB
      walltime: "02:00:00"
      workers: 2            # tessera's own key: jobs to start (or adapt: {minimum: 1, maximum: 20})
    kubernetes:             # keyword arguments of dask_kubernetes.operator.KubeCluster
      name: tessera
      image: ghcr.io/example/tessera:latest
      n_workers: 2

Keys the backend does not know are one clear error naming the file and the key.
"""

from __future__ import annotations

import inspect
import logging
from pathlib import Path
from typing import Any

from pipeline.errors import ParameterError

logger = logging.getLogger(__name__)

__all__ = ["BACKENDS", "CLUSTER_CHOICES", "is_address", "load_cluster_config", "resolve_cluster",
           "start_cluster"]

#: the named backends of ``--cluster`` (anything else with a ``:`` is a scheduler address)
BACKENDS = ("slurm", "kubernetes")
CLUSTER_CHOICES = "local, a scheduler address (tcp://host:8786), slurm or kubernetes"

#: tessera's own keys of a backend's section: how many workers to ask for once it is up
_SCALE_KEYS = ("workers", "adapt")


def is_address(spec: str) -> bool:
    """A dask scheduler address: ``tcp://host:port``, ``tls://...``, ``host:port``."""
    return "://" in spec or (":" in spec and spec.rsplit(":", 1)[1].isdigit())


def load_cluster_config(path: str | Path | None) -> dict[str, Any]:
    """The cluster configuration file as a mapping (empty without a file)."""
    if path is None:
        return {}
    import yaml  # lazy: only with a cluster configuration file

    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except OSError as exc:
        raise ParameterError(f"--cluster-config {path}: cannot read it ({exc.strerror or exc}); "
                             "give a YAML file with a slurm: or kubernetes: section") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise ParameterError(f"--cluster-config {path}{where}: not valid YAML; fix the file") from None
    if not isinstance(data, dict) or any(not isinstance(v, dict) for v in data.values()):
        raise ParameterError(f"--cluster-config {path}: expected a mapping of sections "
                             f"({', '.join(BACKENDS)}) each a mapping of parameters")
    bad = sorted(set(data) - set(BACKENDS))
    if bad:
        raise ParameterError(f"--cluster-config {path}: unknown section(s) {bad}; known: {', '.join(BACKENDS)}")
    return data


def start_cluster(backend: str, config: dict[str, Any], *, source: str = "--cluster-config"):
    """Start the ``backend`` cluster with its section of ``config`` and scale it; returns the cluster.

    ``source`` names where the parameters came from, for the error messages.
    """
    params = dict(config.get(backend) or {})
    scale = {k: params.pop(k) for k in _SCALE_KEYS if k in params}
    if backend == "slurm":
        try:
            from dask_jobqueue import SLURMCluster  # lazy: dask-jobqueue only for --cluster slurm
        except ImportError:
            raise ParameterError("--cluster slurm needs dask-jobqueue: pip install 'tessera[slurm]'") from None
        cls = SLURMCluster
        params.setdefault("silence_logs", "error")
    elif backend == "kubernetes":
        try:
            from dask_kubernetes.operator import KubeCluster  # lazy: dask-kubernetes only for --cluster kubernetes
        except ImportError:
            raise ParameterError("--cluster kubernetes needs dask-kubernetes: "
                                 "pip install 'tessera[kubernetes]'") from None
        cls = KubeCluster
    else:
        raise ParameterError(f"--cluster {backend!r}: not one of {CLUSTER_CHOICES}")
    _check_keys(cls, params, backend, source)
    try:
        cluster = cls(**params)
    except TypeError as exc:
        raise ParameterError(f"{source} {backend}: {exc}; fix the section's parameters") from None
    except Exception as exc:  # no SLURM commands, no Kubernetes API or credentials, ...
        _forget_failed(cls)
        raise ParameterError(f"--cluster {backend}: cannot start the cluster ({type(exc).__name__}: "
                             f"{_first_line(exc)}); see deploy/README.md") from None
    try:
        if "adapt" in scale:
            adapt = scale["adapt"]
            if not isinstance(adapt, dict):
                raise ParameterError(f"{source} {backend}.adapt: give a mapping such as {{minimum: 1, maximum: 8}}")
            cluster.adapt(**adapt)
        elif "workers" in scale:
            cluster.scale(int(scale["workers"]))
    except BaseException:
        cluster.close()
        raise
    logger.info("started a %s cluster (scheduler %s)", backend, cluster.scheduler_address)
    return cluster


def _check_keys(cls, params: dict, backend: str, source: str) -> None:
    """Unknown keys of the section, named before anything starts (SLURMCluster would pass them
    on to its job class and fail there, far from the file)."""
    if backend != "slurm":
        accepted = set(inspect.signature(cls.__init__).parameters) - {"self", "kwargs"}
        has_kwargs = any(p.kind is p.VAR_KEYWORD for p in inspect.signature(cls.__init__).parameters.values())
        if has_kwargs:
            return  # KubeCluster hands the rest to its spec: let it judge
    else:
        from dask_jobqueue.slurm import SLURMJob  # lazy: dask-jobqueue only for --cluster slurm

        accepted = (set(inspect.signature(cls.__init__).parameters)
                    | set(inspect.signature(SLURMJob.__init__).parameters)
                    | set(inspect.signature(SLURMJob.__mro__[1].__init__).parameters)) - {"self", "kwargs"}
    bad = sorted(set(params) - accepted)
    if bad:
        raise ParameterError(f"{source} {backend}: unknown parameter(s) {bad}; see the documentation of "
                             f"{cls.__module__}.{cls.__name__} (and workers/runtime/backends.py for workers/adapt)")


def _forget_failed(cls) -> None:
    """A cluster that failed half-way stays in its class's registry, and KubeCluster's exit hook
    would try to close it again (a traceback at exit): forget those that never ran."""
    instances = getattr(cls, "_instances", None)
    for cluster in list(instances or ()):
        if getattr(getattr(cluster, "status", None), "name", "") != "running":
            instances.discard(cluster)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:300] if text else type(exc).__name__


def resolve_cluster(cluster: str | None, scheduler: str | None = None) -> str | None:
    """The one cluster spec of a command's ``--cluster`` and ``--scheduler`` (the older spelling of
    ``--cluster ADDRESS``): ``None`` for the local cluster."""
    if cluster and scheduler and cluster != scheduler:
        raise ParameterError(f"--cluster {cluster} and --scheduler {scheduler}: give one of them")
    spec = cluster or scheduler
    return None if spec in (None, "", "local") else spec
