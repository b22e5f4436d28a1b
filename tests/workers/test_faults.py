"""Faults (issue 5): a worker killed during a fit, and an interrupted fit run again.

Both must give exactly the result of an undisturbed run (the same blocks are fitted from the
same bytes with the same scale; writes are whole aligned chunks), so layers are compared for
equality, not within a tolerance.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import time

import numpy as np
import pytest
import zarr

from pipeline.io.result import open_result
from workers.fit.run import MARKERS, run_fit

try:
    from tests.workers import chunk_data as cd
except ImportError:  # tests/workers is not a package: pytest put its folder on sys.path
    import chunk_data as cd

CHUNK = 16


@pytest.fixture(scope="module")
def cluster():
    with cd.local_cluster(2) as c:
        yield c


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return cd.write_set(tmp_path_factory.mktemp("faults") / "cap", 64, 60, 12)  # 4 x 4 = 16 blocks


@pytest.fixture(scope="module")
def reference(cluster, capture, tmp_path_factory):
    cap, _, _ = capture
    return open_result(run_fit(cap, tmp_path_factory.mktemp("ref") / "ref.zarr",
                               scheduler=cluster.scheduler_address, chunk=CHUNK))


def _same(result, reference):
    assert result.layers == reference.layers
    for name in reference.layers:
        np.testing.assert_array_equal(result.read(name), reference.read(name), err_msg=name)
    for key in ("luminance_scale", "thresholds", "condition"):
        assert result.attrs[key] == reference.attrs[key], key


class Interrupt(Exception):
    pass


def _settled_markers(partial, timeout=30.0):
    """Marker files once tasks still running when the fit was interrupted have finished."""
    last, since = -1, time.monotonic()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        now = sorted((partial / MARKERS).glob("*.json"))
        if len(now) != last:
            last, since = len(now), time.monotonic()
        elif time.monotonic() - since > 1.5:
            return now
        time.sleep(0.2)
    return sorted((partial / MARKERS).glob("*.json"))


def test_interrupted_fit_resumes_without_refitting_finished_blocks(cluster, capture, reference, tmp_path, caplog):
    cap, _, _ = capture
    out = tmp_path / "r.zarr"

    def stop_after_some(fraction, step):
        if step.startswith("fit: block 5/"):
            raise Interrupt("stopped by the test")

    with pytest.raises(Interrupt, match="stopped by the test"):
        run_fit(cap, out, scheduler=cluster.scheduler_address, chunk=CHUNK, progress=stop_after_some)
    partial = tmp_path / "r.zarr.partial"
    assert not out.exists() and partial.exists()
    markers = _settled_markers(partial)
    assert 5 <= len(markers) < 16
    # damage one finished block: its marker must not be trusted (checked, not assumed). The block
    # is one whose samples were freed from the scratch stack once it was written
    released = sorted((tmp_path / "r.zarr.stack" / "released").iterdir())
    assert released
    i, j = (int(v) for v in released[0].name.split("_"))
    zarr.open_group(str(partial), mode="r+")["g2"][i * CHUNK:(i + 1) * CHUNK, j * CHUNK:(j + 1) * CHUNK] = 7.0
    with caplog.at_level(logging.INFO, logger="workers.fit.run"):
        res = open_result(run_fit(cap, out, scheduler=cluster.scheduler_address, chunk=CHUNK))
    assert f"block ({i}, {j}) of" in caplog.text and "fitting it again" in caplog.text
    # the images are decoded again for the damaged block (from its freed tiles it would be
    # fitted to zeros)
    assert "blocks to fit again were freed from the scratch stack" in caplog.text
    resumed = len(markers) - 1
    assert f"{resumed} of 16 blocks already fitted and verified" in caplog.text
    assert res.attrs["profile"]["blocks_resumed"] == resumed
    assert res.attrs["profile"]["blocks_fitted"] == 16 - resumed
    assert not partial.exists()
    _same(res, reference)


def test_changed_options_do_not_reuse_a_partial_fit(cluster, tmp_path, caplog):
    from pipeline.fit import FitOptions

    cap, _, _ = cd.write_set(tmp_path / "cap", 32, 32, 8)  # 2 x 2 blocks
    out = tmp_path / "r.zarr"

    def stop(fraction, step):
        if step.startswith("fit: block 1/"):
            raise Interrupt("stopped")

    with pytest.raises(Interrupt, match="stopped"):
        run_fit(cap, out, options=FitOptions(solver="svd"), scheduler=cluster.scheduler_address, chunk=CHUNK,
                progress=stop)
    assert _settled_markers(tmp_path / "r.zarr.partial")
    with caplog.at_level(logging.WARNING, logger="workers.fit.run"):
        res = open_result(run_fit(cap, out, scheduler=cluster.scheduler_address, chunk=CHUNK))
    assert "was made from another input or options; starting again" in caplog.text
    assert res.attrs["profile"]["blocks_resumed"] == 0 and res.attrs["solver"] == "qr"


def test_killed_worker_during_fit_gives_the_identical_result(cluster, capture, reference, tmp_path):
    from distributed import Client

    cap, _, _ = capture
    with Client(cluster.scheduler_address) as client:
        before = client.run(os.getpid)  # worker address -> pid
    killed = []

    def kill_one_worker(fraction, step):
        if step.startswith("fit: block") and not killed:
            pid = sorted(before.values())[0]
            os.kill(pid, signal.SIGKILL)  # no clean shutdown: the worker and its data vanish
            killed.append(pid)

    res = open_result(run_fit(cap, tmp_path / "k.zarr", scheduler=cluster.scheduler_address, chunk=CHUNK,
                              progress=kill_one_worker))
    assert killed, "the worker was never killed: the fit reported no block"
    assert res.attrs["profile"]["blocks_fitted"] == 16
    _same(res, reference)
    with Client(cluster.scheduler_address) as client:  # the scheduler saw the worker go
        after = client.run(os.getpid)
    assert killed[0] not in after.values()


def test_interrupted_ingest_of_a_fit_resumes_from_its_verified_images(cluster, capture, reference, tmp_path, caplog):
    """A capture that is not uncompressed TIFF is decoded into OUT.stack first; a fit stopped
    there resumes the decoding (a damaged image written again) and gives the undisturbed result."""
    cap, _, _ = capture
    out = tmp_path / "r.zarr"

    def stop_in_the_ingest(fraction, step):
        if step.startswith("ingest: ingest image 4/"):
            raise Interrupt("stopped in the ingest")

    with pytest.raises(Interrupt, match="stopped in the ingest"):
        run_fit(cap, out, scheduler=cluster.scheduler_address, chunk=CHUNK, progress=stop_in_the_ingest)
    scratch = tmp_path / "r.zarr.stack.partial"
    record = json.loads((scratch / "ingest.json").read_text())
    assert len(record["images"]) == 4 and not record["complete"]
    first = sorted(record["images"], key=int)[0]
    (scratch / f"{int(first):05d}.tiles").write_bytes(b"\0" * 100)  # damaged: its record must not be trusted
    with caplog.at_level(logging.INFO, logger="workers.capture.ingest"):
        res = open_result(run_fit(cap, out, scheduler=cluster.scheduler_address, chunk=CHUNK))
    assert f"image {first} of" in caplog.text and "writing it again" in caplog.text
    assert "3 of 12 images already written and verified" in caplog.text
    assert not scratch.exists() and not (tmp_path / "r.zarr.stack").exists()
    _same(res, reference)
