"""The server the local workers are forked from: started first thing by the ``tessera`` script when
the command will start a local cluster, with the workers' environment."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from workers.runtime.forkserver import THREAD_ENVIRON, starts_local_cluster

ROOT = os.path.join(os.path.dirname(__file__), "..", "..")


@pytest.mark.parametrize("argv, expected", [
    (["fit", "cap", "--out", "r.zarr"], True),
    (["--debug", "run", "campaign", "--out", "m.zarr"], True),
    (["ingest", "cap", "--out", "s.zarr", "--cluster", "local"], True),
    (["demo"], True),
    (["fit", "cap", "--out", "r.zarr", "--scheduler", "tcp://10.0.0.1:8786"], False),
    (["fit", "cap", "--out", "r.zarr", "--cluster", "slurm"], False),
    (["fit", "cap", "--out", "r.zarr", "--cluster=tcp://h:8786"], False),
    (["fit", "--help"], False),
    (["check", "cap"], False),
    (["export", "r.zarr"], False),
    ([], False),
])
def test_which_commands_start_the_server_early(argv, expected):
    assert starts_local_cluster(argv, environ={}) is expected


def test_the_cluster_named_in_the_environment_is_not_local():
    assert not starts_local_cluster(["fit", "cap", "--out", "r.zarr"], environ={"TESSERA_CLUSTER": "kubernetes"})
    assert starts_local_cluster(["fit", "cap", "--out", "r.zarr"], environ={"TESSERA_CLUSTER": "local"})


_PROBE = r"""
import json, os, sys, time
import multiprocessing.forkserver as mf
from workers.runtime.forkserver import start_early
start_early(sys.argv[1:])
pid = mf._forkserver._forkserver_pid
env = {}
if pid is not None:
    for _ in range(200):  # the environment the server was started with (once it runs its own program)
        if b"forkserver" in open(f"/proc/{pid}/cmdline", "rb").read():
            break
        time.sleep(0.02)
    raw = open(f"/proc/{pid}/environ", "rb").read()
    env = dict(kv.split("=", 1) for kv in raw.decode().split("\0") if "=" in kv)
print(json.dumps({"pid": pid, "loaded": sorted(m for m in ("numpy", "workers.cli", "dask") if m in sys.modules),
                  "server_env": {k: env.get(k) for k in %r}, "own_env": {k: os.environ.get(k) for k in %r}}))
""" % (sorted(THREAD_ENVIRON), sorted(THREAD_ENVIRON))


def _probe(*argv: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in THREAD_ENVIRON and k != "TESSERA_CLUSTER"}
    out = subprocess.run([sys.executable, "-c", _PROBE, *argv], capture_output=True, text=True, env=env, cwd=ROOT,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_fit_starts_the_server_before_the_command_line_loads_with_the_workers_environment():
    got = _probe("fit", "cap", "--out", "r.zarr")
    assert got["pid"] is not None
    assert got["loaded"] == []  # nothing heavy imported in this process to start it
    assert got["server_env"] == {k: "1" for k in THREAD_ENVIRON}  # one BLAS thread per worker
    assert got["own_env"] == {k: None for k in THREAD_ENVIRON}  # this process's environment is left as it was


def test_a_command_with_another_cluster_starts_no_server():
    assert _probe("fit", "cap", "--out", "r.zarr", "--scheduler", "tcp://127.0.0.1:1")["pid"] is None


def test_the_script_starts_the_server_before_it_loads_the_command_line(monkeypatch):
    import workers.cli
    import workers.runtime.forkserver
    from workers import entry

    calls = []
    monkeypatch.setattr(workers.runtime.forkserver, "ensure_started", lambda: calls.append("server"))
    monkeypatch.setattr(workers.runtime.forkserver, "stop", lambda: calls.append("stop"))
    monkeypatch.setattr(workers.cli, "main", lambda: calls.append("command line") or 0)
    # the script's exit without teardown is not armed in this (pytest's) process: tests/workers/test_entry.py
    monkeypatch.setattr(entry, "_exit_after_atexit", lambda: lambda code: calls.append(f"exit {code}"))
    monkeypatch.setattr(sys, "argv", ["tessera", "fit", "cap", "--out", "r.zarr"])
    with pytest.raises(SystemExit) as exited:
        entry.run()
    assert exited.value.code == 0
    assert calls == ["server", "command line", "stop", "exit 0"]
    calls.clear()
    monkeypatch.setattr(sys, "argv", ["tessera", "check", "cap"])
    with pytest.raises(SystemExit):
        entry.run()
    assert calls == ["command line", "stop", "exit 0"]


_STOP = r"""
import json, os, sys, time
import multiprocessing.forkserver as mf
from workers.runtime.forkserver import ensure_started, stop
ensure_started()
first = mf._forkserver._forkserver_pid
stop()
for _ in range(100):  # terminated, not waited for: a zombie until reaped
    st = open(f"/proc/{first}/stat").read().split(")")[1].split()[0]
    if st == "Z":
        break
    time.sleep(0.02)
ensure_started()  # a later cluster of this process gets a new server
second = mf._forkserver._forkserver_pid
print(json.dumps([st, first != second, os.path.exists(f"/proc/{second}")]))
"""


def test_stop_ends_the_server_and_a_later_cluster_gets_a_new_one():
    out = subprocess.run([sys.executable, "-c", _STOP], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert json.loads(out.stdout.strip().splitlines()[-1]) == ["Z", True, True]
