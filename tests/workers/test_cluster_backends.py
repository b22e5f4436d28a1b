"""One way to get a cluster (issue 19): ``workers.runtime.cluster.get_client`` takes local, an address,
slurm or kubernetes; the cluster configuration file; the command line's ``--cluster``; the
service's job runner on a configured external scheduler."""

from __future__ import annotations

import os

import pytest

from pipeline.errors import ParameterError
from workers.runtime.backends import is_address, load_cluster_config, resolve_cluster
from workers.runtime.cluster import scheduler_for
from workers.runtime.cluster import client_for, get_client

try:
    from tests.workers import chunk_data as cd
except ImportError:  # tests/workers is not a package: pytest put its folder on sys.path
    import chunk_data as cd


def test_cluster_specs_resolve_to_local_an_address_or_a_backend():
    assert resolve_cluster(None) is None and resolve_cluster("local") is None
    assert resolve_cluster(None, "tcp://10.0.0.1:8786") == "tcp://10.0.0.1:8786"  # --scheduler, the old spelling
    assert resolve_cluster("slurm") == "slurm"
    assert is_address("tcp://h:8786") and is_address("node7:8786") and not is_address("slurm")
    with pytest.raises(ParameterError, match="give one of them"):
        resolve_cluster("slurm", "tcp://h:8786")
    with pytest.raises(ParameterError, match=r"--cluster 'sge': not one of local, a scheduler address"):
        get_client("sge")
    with pytest.raises(ParameterError, match=r"--cluster 'sge': not one of"):
        with scheduler_for("sge"):
            pass


def test_cluster_config_errors_name_the_file_line_and_key(tmp_path):
    assert load_cluster_config(None) == {}
    good = tmp_path / "cluster.yaml"
    good.write_text("slurm:\n  cores: 1\n  memory: 1GiB\n  workers: 2\n")
    assert load_cluster_config(good) == {"slurm": {"cores": 1, "memory": "1GiB", "workers": 2}}
    bad = tmp_path / "bad.yaml"
    bad.write_text("slurm:\n  cores: 1\n  memory: [1GiB\n")
    with pytest.raises(ParameterError, match=rf"--cluster-config {bad} line \d+: not valid YAML"):
        load_cluster_config(bad)
    bad.write_text("pbs:\n  cores: 1\n")
    with pytest.raises(ParameterError, match=r"unknown section\(s\) \['pbs'\]; known: slurm, kubernetes"):
        load_cluster_config(bad)
    with pytest.raises(ParameterError, match="cannot read it"):
        load_cluster_config(tmp_path / "missing.yaml")
    pytest.importorskip("dask_jobqueue")
    with pytest.raises(ParameterError, match=r"slurm: unknown parameter\(s\) \['coresx'\]"):
        get_client("slurm", config={"slurm": {"coresx": 1, "memory": "1GiB"}})


def test_kubernetes_without_an_api_is_one_clear_error(monkeypatch, tmp_path):
    pytest.importorskip("dask_kubernetes")
    monkeypatch.setenv("KUBECONFIG", str(tmp_path / "none"))
    monkeypatch.delenv("KUBERNETES_SERVICE_HOST", raising=False)
    with pytest.raises(ParameterError, match=r"--cluster kubernetes: cannot start the cluster \(.*\); "
                                             "see deploy/README.md"):
        get_client("kubernetes", config={"kubernetes": {"name": "t", "n_workers": 1}})
    from dask_kubernetes.operator import KubeCluster

    assert not list(KubeCluster._instances)  # nothing half-made left for its exit hook


def test_an_address_through_scheduler_for_is_used_and_left_running():
    with cd.local_cluster(1) as cluster:
        with scheduler_for(cluster.scheduler_address) as address:
            assert address == cluster.scheduler_address
        with client_for(address) as client:
            assert client.cluster is None and client.submit(os.getpid).result() != os.getpid()
        assert cluster.status.name == "running"


def test_the_service_runner_gets_its_client_from_workers_cluster(tmp_path, monkeypatch):
    """TESSERA_CLUSTER=ADDRESS: the runner's client is workers.runtime.cluster's, on that scheduler, and the
    runner does not own (close) it; the default is the local cluster workers.runtime.cluster starts."""
    import api.jobs.runner
    import workers.runtime.cluster
    from api.jobs.runner import JobRunner
    from api.settings import Settings

    assert api.jobs.runner.get_client is workers.runtime.cluster.get_client  # the runner's is workers.runtime.cluster's
    made = []
    real = workers.runtime.cluster.get_client

    def spy(*args, **kwargs):
        made.append((args, kwargs))
        return real(*args, **kwargs)

    monkeypatch.setattr(api.jobs.runner, "get_client", spy)
    with cd.local_cluster(1) as cluster:
        monkeypatch.setenv("TESSERA_CLUSTER", cluster.scheduler_address)
        settings = Settings(data_dir=tmp_path)
        assert settings.cluster == cluster.scheduler_address
        runner = JobRunner(settings, None, None)
        runner._connect()
        try:
            assert made[-1][0] == (cluster.scheduler_address,) and made[-1][1]["set_as_default"] is False
            assert runner.address == cluster.scheduler_address and runner.cluster is None
            assert runner.client.submit(pow, 2, 5).result() == 32
        finally:
            runner.stop()
        assert cluster.status.name == "running"
    runner = JobRunner(Settings(data_dir=tmp_path, cluster="local", cluster_processes=False, cluster_workers=1),
                       None, None)
    runner._connect()
    try:
        assert made[-1][0] == (None,) and runner.cluster is not None and runner.address.startswith("inproc://")
    finally:
        runner.stop()
    assert runner.cluster.status.name == "closed"
