"""A campaign on a real SLURM cluster (issue 19): slurmctld + slurmd on this machine (started by
deploy/setup-slurm.sh from `make services`), the dask workers submitted as SLURM jobs by
dask-jobqueue's SLURMCluster through `tessera run --cluster slurm --cluster-config FILE`; the
mosaic equals the local run's."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

try:
    from tests.workers import cluster_sim as sim
except ImportError:  # tests/workers is not a package: pytest put its folder on sys.path
    import cluster_sim as sim

pytestmark = pytest.mark.slow
DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def _slurm_conf() -> str:
    conf = os.environ.get("TESSERA_TEST_SLURM_CONF")
    if not conf and (DEPLOY / ".slurm-conf").is_file():
        conf = (DEPLOY / ".slurm-conf").read_text().strip()
    if not conf or not Path(conf).is_file():
        pytest.skip("no test SLURM cluster: run deploy/setup-slurm.sh (make services) as root")
    pytest.importorskip("dask_jobqueue")
    return conf


def _squeue(env) -> str:
    return subprocess.run(["squeue", "-h", "-o", "%i %j %T"], env=env, capture_output=True, text=True,
                          timeout=30).stdout


def test_a_campaign_runs_on_dask_jobqueue_slurm_jobs(tmp_path):
    conf = _slurm_conf()
    env = {**os.environ, "SLURM_CONF": conf}
    ping = subprocess.run(["srun", "-N1", "-t", "1", "hostname"], env=env, capture_output=True, text=True, timeout=60)
    assert ping.returncode == 0, ping.stderr  # the daemons answer and run a job step
    campaign = sim.write_campaign(tmp_path / "campaign")
    logs = tmp_path / "slurm-logs"
    config = tmp_path / "cluster.yaml"
    config.write_text(
        "slurm:\n"
        "  cores: 1\n  processes: 1\n  memory: 2GiB\n  walltime: '00:15:00'\n"
        f"  log_directory: {logs}\n"
        f"  local_directory: {tmp_path / 'worker-space'}\n"
        "  interface: lo\n"  # scheduler and workers on loopback
        f"  python: {sys.executable}\n"
        "  job_name: tessera-test\n"
        "  workers: 2\n")
    cmd = [sys.executable, "-m", "workers.cli", "run", str(campaign), "--out", str(tmp_path / "slurm.zarr"),
           "--cluster", "slurm", "--cluster-config", str(config), "--no-lights", "--chunk", "64"]
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert run.returncode == 0, run.stdout + run.stderr
    # the workers were SLURM jobs: dask-jobqueue's job scripts' logs name their SLURM job ids
    outs = sorted(logs.glob("*.err")) + sorted(logs.glob("*.out"))
    assert outs, f"no SLURM job logs in {logs}"
    text = "".join(p.read_text(errors="replace") for p in outs)
    assert "Starting Worker" in text or "Start worker" in text, text[-2000:]
    for _ in range(100):  # the jobs were cancelled when the command ended (COMPLETING for a moment)
        live = [line for line in _squeue(env).splitlines() if "tessera-test" in line and
                ("RUNNING" in line or "PENDING" in line)]
        if not live:
            break
        time.sleep(0.2)
    assert not live, live
    local = subprocess.run([sys.executable, "-m", "workers.cli", "run", str(campaign), "--out",
                            str(tmp_path / "local.zarr"), "--no-lights", "--chunk", "64"],
                           env=env, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert local.returncode == 0, local.stdout + local.stderr
    sim.assert_same_mosaic(tmp_path / "slurm.zarr", tmp_path / "local.zarr")
