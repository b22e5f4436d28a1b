"""Stand-ins with run_campaign's signature, for the job-machinery tests only.

They exercise what the service does around a job (progress, dask from inside the job, cancel,
failure, restart); the end-to-end tests run the real ``workers.campaign.run.run_campaign``.
A job's options are the real :class:`pipeline.options.CampaignOptions` (validated at submit), so the
stand-in's own knobs (``steps``, ``delay``, ``fail``) come from the environment variable
:data:`KNOBS` as JSON, which a test sets (``monkeypatch.setenv``) before it submits.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from pipeline.errors import FitError
from pipeline.options import CampaignOptions

KNOBS = "TESSERA_TEST_JOB"


def quick(campaign_dir: Path, out: Path, *, options: CampaignOptions, scheduler=None, progress=None) -> Path:
    assert isinstance(options, CampaignOptions)
    knobs = json.loads(os.environ.get(KNOBS) or "{}")
    doc = json.loads((Path(campaign_dir) / "campaign.json").read_text())
    steps = int(knobs.get("steps", 3))
    delay = float(knobs.get("delay", 0.02))
    marks = Path(out).parent / "attempts.txt"
    with open(marks, "a") as fh:
        fh.write("start\n")
    for i in range(steps):
        progress(i / steps, f"step {i}")
        time.sleep(delay)
    if knobs.get("fail"):
        raise FitError("tile t00: 2 lights, a PTM needs at least 6: capture more images")
    # dask from inside the job, on the service's cluster
    import dask.array as da

    from workers.runtime.cluster import get_client

    # not dask's default: concurrent jobs in one process (thread workers) would set and restore
    # dask's global scheduler setting out of order, leaving it on a closed client
    client = get_client(scheduler, set_as_default=False)
    try:
        total = float(client.compute(da.ones((64, 64), chunks=16).sum()).result())
    finally:
        client.close()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "done.json").write_text(json.dumps({"tiles": [t["name"] for t in doc["tiles"]], "total": total}))
    progress(1.0, "done")
    return out


def explode(campaign_dir: Path, out: Path, *, options: CampaignOptions, scheduler=None, progress=None) -> Path:
    """A server-side failure (not the input's): its message names a server path."""
    progress(0.1, "step 0")
    raise RuntimeError(f"internal trouble writing {Path(out).resolve() / 'x.zarr'}")


def lose_worker(campaign_dir: Path, out: Path, *, options: CampaignOptions, scheduler=None, progress=None) -> Path:
    """The first time: the job's dask worker closes under it (as when its scheduler goes away), then
    the job's next call to the cluster fails. Run again (dask reruns the task elsewhere): ``quick``."""
    from distributed import get_worker

    lost = Path(out).parent / "lost-worker.txt"
    if not lost.exists():
        lost.write_text("closed\n")
        progress(0.1, "step 0")
        worker = get_worker()
        worker.loop.add_callback(worker.close, executor_wait=False, reason="test: the scheduler went away")
        deadline = time.monotonic() + 30
        while worker.status.name == "running" and time.monotonic() < deadline:
            time.sleep(0.05)
        raise OSError("the connection to the scheduler closed")
    return quick(campaign_dir, out, options=options, scheduler=scheduler, progress=progress)


def forever(campaign_dir: Path, out: Path, *, options: CampaignOptions, scheduler=None, progress=None) -> Path:
    """Works and reports progress until it is stopped."""
    i = 0
    while True:
        progress(min(i / 1000, 0.99), f"step {i}")
        time.sleep(0.05)
        i += 1


def stuck(campaign_dir: Path, out: Path, *, options: CampaignOptions, scheduler=None, progress=None) -> Path:
    """One long computation without progress calls (as one huge fit block), 15 s."""
    progress(0.1, "fit t00")
    time.sleep(15)
    progress(0.5, "fit t00: after the block")
    return Path(out)


def spin(campaign_dir: Path, out: Path, *, options: CampaignOptions, scheduler=None, progress=None) -> Path:
    """By the campaign's name (worker processes forked from the forkserver do not see a test's
    environment, so the knobs are in the name):

    - ``spin-<n>``: keeps cores busy with no progress call (as fit blocks at the largest accepted lts
      values): submits a task that submits another, ``n`` tasks in all, each burning a core forever and
      writing its worker's pid to ``spin-<depth>.pid`` beside ``out``; the job waits for them;
    - ``steps-<n>``: ``n`` progress steps of 0.2 s (each attempt appends ``start`` to ``attempts.txt``
      beside ``out``), then done.
    """
    kind, _, n = json.loads((Path(campaign_dir) / "campaign.json").read_text())["name"].partition("-")
    if kind == "steps":
        with open(Path(out).parent / "attempts.txt", "a") as fh:
            fh.write("start\n")
        for i in range(int(n)):
            progress(i / int(n), f"step {i}")
            time.sleep(0.2)
        Path(out).mkdir(parents=True, exist_ok=True)
        return Path(out)
    from workers.runtime.cluster import get_client

    progress(0.1, "fit t00")
    client = get_client(scheduler, set_as_default=False)
    client.submit(burn, str(Path(out).parent), scheduler, 1, int(n), pure=False).result()
    return Path(out)


def burn(folder: str, scheduler: str, depth: int, last: int) -> None:
    """Submit the next task (up to ``last``), write this worker's pid to ``folder/spin-<depth>.pid``, burn."""
    from workers.runtime.cluster import get_client

    if depth < last:  # the future stays referenced (wanted) while this task burns
        client = get_client(scheduler, set_as_default=False)
        inner = client.submit(burn, folder, scheduler, depth + 1, last, pure=False)  # noqa: F841
    (Path(folder) / f"spin-{depth}.pid").write_text(str(os.getpid()))
    while True:
        sum(range(10_000))
