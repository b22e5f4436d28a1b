"""A small simulated campaign for the cluster tests (issue 19): 1 x 2 tiles of 64 x 64, 12 lights,
no spheres (so no light calibration), fitted in blocks of 32 so that one tile is several tasks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

SCENE = {"campaign": {"tiles": [1, 2], "tile_size": [64, 64], "overlap": 0.3, "sphere_radius": 0,
                      "position_error": 1.0},
         "lights": {"count": 12},
         "surface": {"mix": {"stone": 1.0, "glass": 0.0, "gold": 0.0}}}
OPTIONS = {"fit_chunk": 32, "calibrate_lights": False, "stitch": {"chunk": 128}}  # the service takes >= 128


def write_campaign(folder: Path, scene: dict | None = None) -> Path:
    from pipeline.simulate import load_scene, render, write_simulation

    return write_simulation(render(load_scene("mosaic", json.loads(json.dumps(scene or SCENE)))), folder)


def layers(result) -> dict[str, np.ndarray]:
    """Every full-resolution layer of a result (a path or an opened result), as arrays."""
    from pipeline.io.result import open_result

    res = open_result(result) if isinstance(result, (str, Path)) else result
    return {name: np.asarray(res.array(name)[...]) for name in res.layers}


def assert_same_mosaic(a, b) -> None:
    la, lb = layers(a), layers(b)
    assert sorted(la) == sorted(lb)
    for name in la:
        assert la[name].shape == lb[name].shape, name
        assert np.array_equal(la[name], lb[name]), f"layer {name} differs"


# ------------------------------------------------------------------ processes on loopback

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time

from tests.api.helpers import free_port, wait_for  # noqa: E402  (helpers shared with the API tests)
from workers.runtime.children import end_with_parent

KEY, SECRET, REGION = "testing-key", "testing-secret", "us-east-1"


def wait_until(predicate, timeout: float, what: str, interval: float = 0.2):
    """``predicate()``'s first true value, polled every ``interval`` s (tests.api.helpers.wait_for)."""
    return wait_for(predicate, timeout, interval, what)


@contextlib.contextmanager
def s3_server():
    """moto's S3 server on a free loopback port with one bucket: (endpoint, bucket, storage options)."""
    import boto3
    from moto.server import ThreadedMotoServer

    port = free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    endpoint = f"http://127.0.0.1:{port}"
    bucket = f"tessera-{os.urandom(4).hex()}"
    try:
        boto3.client("s3", endpoint_url=endpoint, aws_access_key_id=KEY, aws_secret_access_key=SECRET,
                     region_name=REGION).create_bucket(Bucket=bucket)
        yield endpoint, bucket
    finally:
        server.stop()


class Versioned:
    """A bucket of the S3 server with versioning on, so that every PUT of a key is kept as a version
    of its own: what the bucket holds now, and every write it saw, under a key prefix."""

    def __init__(self, endpoint: str, bucket: str):
        import boto3

        self.bucket = bucket
        self.s3 = boto3.client("s3", endpoint_url=endpoint, aws_access_key_id=KEY, aws_secret_access_key=SECRET,
                               region_name=REGION)
        self.s3.put_bucket_versioning(Bucket=bucket, VersioningConfiguration={"Status": "Enabled"})

    def writes(self, prefix: str) -> list[str]:
        """One key per write (PUT) under ``prefix``, deleted objects' included."""
        pages = self.s3.get_paginator("list_object_versions").paginate(Bucket=self.bucket, Prefix=prefix)
        return sorted(v["Key"] for page in pages for v in page.get("Versions", []))

    def objects(self, prefix: str) -> list[str]:
        """The keys under ``prefix`` now."""
        pages = self.s3.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=prefix)
        return sorted(o["Key"] for page in pages for o in page.get("Contents", []))


def store_options(endpoint: str) -> dict:
    return {"key": KEY, "secret": SECRET, "client_kwargs": {"endpoint_url": endpoint, "region_name": REGION},
            "skip_instance_cache": True}


def push_tiles(fs, bucket: str, paths) -> list[str]:
    """Copy fitted tile groups into ``bucket/tiles/`` (each group's ``zarr.json`` last); their URLs."""
    from storage.store import push_tree  # lazy: the storage floor, loaded when a test pushes tiles

    urls = []
    for p in map(Path, paths):
        push_tree(fs, p, f"{bucket}/tiles/{p.name}", last=("zarr.json",))
        urls.append(f"s3://{bucket}/tiles/{p.name}")
    return urls


class TcpProxy:
    """A TCP relay on a loopback port in front of ``target``; :meth:`down` makes the endpoint
    unreachable (connections refused, open ones cut) until :meth:`up`."""

    def __init__(self, target_port: int):
        self.target = ("127.0.0.1", target_port)
        self.port = free_port()
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        self._listener = None
        self.up()

    def up(self) -> None:
        listener = socket.socket()
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", self.port))
        listener.listen(64)
        self._listener = listener
        threading.Thread(target=self._accept, args=(listener,), daemon=True).start()

    def down(self) -> None:
        listener, self._listener = self._listener, None
        if listener is not None:
            with contextlib.suppress(OSError):
                listener.shutdown(socket.SHUT_RDWR)
            listener.close()
        with self._lock:
            for c in self._conns:
                with contextlib.suppress(OSError):
                    c.shutdown(socket.SHUT_RDWR)
                c.close()
            self._conns.clear()

    def _accept(self, listener) -> None:
        while True:
            try:
                client, _ = listener.accept()
            except OSError:
                return
            try:
                upstream = socket.create_connection(self.target)
            except OSError:
                client.close()
                continue
            with self._lock:
                self._conns += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(a, b) -> None:
        try:
            while data := a.recv(65536):
                b.sendall(data)
        except OSError:
            pass
        finally:
            for s in (a, b):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)


def private_tmp_possible() -> bool:
    """Can a worker get a mount namespace of its own (root, unshare)?"""
    if os.geteuid() != 0 or not shutil.which("unshare"):
        return False
    probe = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs tmpfs /mnt && umount /mnt"],
                           capture_output=True)
    return probe.returncode == 0


class LoopbackCluster:
    """``dask scheduler`` and ``dask worker`` processes on 127.0.0.1, started here.

    Each worker runs in a mount namespace of its own with a private tmpfs over ``hidden`` (the
    test's temporary root: the service's data folder, the campaign files, the other workers'
    folders), its local directory and TMPDIR inside it: it shares no local path with the service
    or the other worker. A worker process that exits (as ``dask worker`` does when its scheduler
    goes away) is started again, as a supervisor (systemd, Kubernetes) would.
    """

    def __init__(self, root: Path, hidden: Path, n_workers: int = 2, env: dict | None = None):
        self.root = Path(root)
        self.hidden = Path(hidden)
        self.port = free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.env = {**os.environ, **(env or {}), "DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED": "False"}
        self.scheduler: subprocess.Popen | None = None
        self.workers: list[subprocess.Popen | None] = [None] * n_workers
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.isolated = private_tmp_possible()
        self.start_scheduler()
        for i in range(n_workers):
            self._start_worker(i)
        self._supervisor = threading.Thread(target=self._supervise, daemon=True)
        self._supervisor.start()

    def _log(self, name: str):
        return open(self.root / f"{name}.log", "ab")

    def start_scheduler(self) -> None:
        self.scheduler = subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port",
             str(self.port), "--no-dashboard", "--no-show"],
            stdout=self._log("scheduler"), stderr=subprocess.STDOUT, env=self.env, start_new_session=True,
            preexec_fn=end_with_parent)

    def kill_scheduler(self) -> None:
        os.killpg(self.scheduler.pid, signal.SIGKILL)
        self.scheduler.wait(30)

    def _start_worker(self, i: int) -> None:
        local = self.hidden / f"worker-{i}"
        worker = [sys.executable, "-m", "distributed.cli.dask_worker", self.address, "--nthreads", "1",
                  "--nworkers", "1", "--host", "127.0.0.1", "--no-dashboard", "--memory-limit", "3GiB",
                  "--local-directory", str(local), "--name", f"w{i}", "--death-timeout", "60",
                  "--preload", "workers.runtime.preload"]
        if self.isolated:
            script = (f"mount -t tmpfs tmpfs {self.hidden} && mkdir -p {local} && "
                      f"export TMPDIR={local} && exec \"$@\"")
            cmd = ["unshare", "-m", "sh", "-c", script, "sh", *worker]
        else:
            local.mkdir(parents=True, exist_ok=True)
            cmd = worker
        self.workers[i] = subprocess.Popen(cmd, stdout=self._log(f"worker-{i}"), stderr=subprocess.STDOUT,
                                           env=self.env, start_new_session=True, preexec_fn=end_with_parent)

    def _supervise(self) -> None:
        while not self._stop.wait(0.5):
            with self._lock:
                for i, p in enumerate(self.workers):
                    if p is not None and p.poll() is not None:
                        self._start_worker(i)

    def client(self):
        from workers.runtime.cluster import get_client

        return get_client(self.address, timeout="30s", set_as_default=False)

    def wait_for_workers(self, n: int | None = None, timeout: float = 90) -> None:
        n = len(self.workers) if n is None else n
        client = wait_until(lambda: _try_client(self), timeout, "the scheduler")
        try:
            client.wait_for_workers(n, timeout=timeout)
        finally:
            client.close()

    def close(self) -> None:
        self._stop.set()
        self._supervisor.join(5)
        with self._lock:
            for p in [*self.workers, self.scheduler]:
                if p is not None and p.poll() is None:
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(p.pid, signal.SIGTERM)
            for p in [*self.workers, self.scheduler]:
                if p is None:
                    continue
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(p.pid, signal.SIGKILL)
                    p.wait(10)

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}" for p in sorted(self.root.glob("*.log")))


def _try_client(cluster: LoopbackCluster):
    try:
        return cluster.client()
    except Exception:
        return None
