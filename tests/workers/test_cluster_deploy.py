"""The recipes in deploy/ (issue 19), checked offline: the Kubernetes manifests against the
Kubernetes schemas (kubernetes-validate, strict: an unknown field fails), the DaskCluster against
the dask-kubernetes operator's own CRD schema, the secrets and settings they name; the compose
file's and the cluster configuration's settings against what the service and the backends take."""

from __future__ import annotations

import copy
import re
from pathlib import Path

import pytest
import yaml

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
K8S = DEPLOY / "kubernetes"
VERSIONS = ("1.30.0", "1.37.0")


def _docs() -> list[dict]:
    docs = []
    for name in yaml.safe_load((K8S / "kustomization.yaml").read_text())["resources"]:
        docs += [d for d in yaml.safe_load_all((K8S / name).read_text()) if d]
    return docs


def _containers(doc: dict) -> list[dict]:
    if doc["kind"] == "DaskCluster":
        return doc["spec"]["scheduler"]["spec"]["containers"] + doc["spec"]["worker"]["spec"]["containers"]
    spec = doc.get("spec", {}).get("template", {}).get("spec", {})
    return spec.get("containers", [])


def _validate(doc: dict, version: str) -> None:
    import kubernetes_validate

    kubernetes_validate.validate(doc, version, strict=True)


def test_every_manifest_is_listed_and_validates_against_the_kubernetes_schemas():
    pytest.importorskip("kubernetes_validate")
    listed = set(yaml.safe_load((K8S / "kustomization.yaml").read_text())["resources"])
    assert listed == {p.name for p in K8S.glob("*.yaml")} - {"kustomization.yaml"}
    docs = _docs()
    kinds = sorted({d["kind"] for d in docs})
    assert {"Deployment", "StatefulSet", "Service", "Secret", "PersistentVolumeClaim", "DaskCluster"} <= set(kinds)
    for version in VERSIONS:
        for doc in docs:
            if doc["kind"] == "DaskCluster":  # a custom resource: its pods and service are checked below
                continue
            _validate(doc, version)


def test_the_validation_is_strict():
    """The check can fail: a misspelt field, a wrong type, a missing required field."""
    pytest.importorskip("kubernetes_validate")
    from kubernetes_validate.utils import ValidationError

    service = next(d for d in _docs() if d["kind"] == "Deployment" and d["metadata"]["name"] == "tessera")
    typo = copy.deepcopy(service)
    typo["spec"]["template"]["spec"]["containers"][0]["port"] = typo["spec"]["template"]["spec"]["containers"][0].pop("ports")
    wrong = copy.deepcopy(service)
    wrong["spec"]["replicas"] = "one"
    missing = copy.deepcopy(service)
    del missing["spec"]["selector"]
    for bad in (typo, wrong, missing):
        with pytest.raises(ValidationError):
            _validate(bad, VERSIONS[-1])


def test_the_daskcluster_matches_the_operators_crd_and_its_pods_validate():
    pytest.importorskip("kubernetes_validate")
    dk = pytest.importorskip("dask_kubernetes")
    import jsonschema

    crd_file = (Path(dk.__file__).parent / "operator" / "deployment" / "helm" / "dask-kubernetes-operator" / "crds"
                / "daskcluster.yaml")  # the expanded CRD, as installed
    crd = yaml.safe_load(crd_file.read_text())
    schema = crd["spec"]["versions"][0]["schema"]["openAPIV3Schema"]
    cluster = next(d for d in _docs() if d["kind"] == "DaskCluster")
    assert cluster["apiVersion"] == f"{crd['spec']['group']}/{crd['spec']['versions'][0]['name']}"
    jsonschema.validate(cluster, schema)
    for role in ("scheduler", "worker"):
        pod = {"apiVersion": "v1", "kind": "Pod", "metadata": {"name": f"tessera-{role}"},
               "spec": cluster["spec"][role]["spec"]}
        for version in VERSIONS:
            _validate(pod, version)
    service = {"apiVersion": "v1", "kind": "Service", "metadata": {"name": "tessera-scheduler"},
               "spec": cluster["spec"]["scheduler"]["service"]}
    _validate(service, VERSIONS[-1])
    bad = copy.deepcopy(cluster)
    bad["spec"]["worker"]["replicas"] = "four"
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema)


def test_containers_request_resources_and_name_only_secrets_that_exist():
    docs = _docs()
    secret = next(d for d in docs if d["kind"] == "Secret")
    keys = set(secret["stringData"])
    for doc in docs:
        for c in _containers(doc):
            where = f"{doc['kind']}/{doc['metadata']['name']}/{c['name']}"
            assert {"cpu", "memory"} <= set(c.get("resources", {}).get("requests", {})), where
            assert "memory" in c["resources"].get("limits", {}), where
            for env in c.get("env", []):
                ref = env.get("valueFrom", {}).get("secretKeyRef")
                if ref:
                    assert ref["name"] == secret["metadata"]["name"] and ref["key"] in keys, (where, ref)


def _tessera_env(text: str) -> set[str]:
    return set(re.findall(r"\b(TESSERA_[A-Z_]+)\b", text))


def test_the_recipes_set_only_settings_the_service_has():
    from api.settings import Settings

    known = {f"TESSERA_{name.upper()}" for name in Settings.model_fields}
    service = next(d for d in _docs() if d["kind"] == "Deployment" and d["metadata"]["name"] == "tessera")
    env = {e["name"] for e in service["spec"]["template"]["spec"]["containers"][0]["env"]}
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    compose_env = set(compose["services"]["tessera"]["environment"])
    for names in (env, compose_env):
        used = {n for n in names if n.startswith("TESSERA_")}
        assert used and used <= known, sorted(used - known)
    assert "TESSERA_CLUSTER" in env and "TESSERA_CLUSTER" in compose_env  # the external scheduler
    # the service's scheduler address is the DaskCluster's Service / the compose scheduler
    cluster = next(d for d in _docs() if d["kind"] == "DaskCluster")
    address = next(e["value"] for e in service["spec"]["template"]["spec"]["containers"][0]["env"]
                   if e["name"] == "TESSERA_CLUSTER")
    assert address == f"tcp://{cluster['metadata']['name']}-scheduler:8786"
    assert compose["services"]["tessera"]["environment"]["TESSERA_CLUSTER"] == "tcp://scheduler:8786"
    assert "scheduler" in compose["services"] and "worker" in compose["services"]
    for name in ("README.md", "compose.yaml", "slurm/tessera-workers.sbatch"):
        assert _tessera_env((DEPLOY / name).read_text()) - {"TESSERA_VENV", "TESSERA_SCHEDULER_FILE"} <= known | {
            "TESSERA_SLURM_DIR", "TESSERA_SLURMCTLD_PORT", "TESSERA_SLURMD_PORT", "TESSERA_TEST_SLURM_CONF",
        "TESSERA_STORE_RETRY_SECONDS"}, name  # the test set-up's and the workers' own variables


def test_the_example_cluster_configuration_is_accepted_by_the_backends():
    pytest.importorskip("dask_jobqueue")
    from workers.runtime.backends import _check_keys, load_cluster_config

    config = load_cluster_config(DEPLOY / "cluster.yaml")
    assert set(config) == {"slurm", "kubernetes"}
    from dask_jobqueue import SLURMCluster

    params = {k: v for k, v in config["slurm"].items() if k not in ("workers", "adapt")}
    _check_keys(SLURMCluster, params, "slurm", "deploy/cluster.yaml")  # raises on an unknown key
    job = SLURMCluster(**params).job_script()  # the job script it would submit, no sbatch
    assert "#SBATCH -p compute" in job and "--nthreads 1" in job and "module load python/3.11" in job
