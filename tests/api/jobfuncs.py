"""Stand-ins with run_campaign's signature, for the job-machinery tests only.

They exercise what the service does around a job (progress, dask from inside the job, cancel,
failure, restart); the end-to-end tests run the real ``workers.campaign.run_campaign``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from pipeline.errors import FitError


def quick(campaign_dir: Path, out: Path, *, options: dict, scheduler=None, progress=None) -> Path:
    doc = json.loads((Path(campaign_dir) / "campaign.json").read_text())
    steps = int(options.get("steps", 3))
    delay = float(options.get("delay", 0.02))
    marks = Path(out).parent / "attempts.txt"
    with open(marks, "a") as fh:
        fh.write("start\n")
    for i in range(steps):
        progress(i / steps, f"step {i}")
        time.sleep(delay)
    if options.get("fail"):
        raise FitError("tile t00: 2 lights, a PTM needs at least 6: capture more images")
    # dask from inside the job, on the service's cluster
    import dask.array as da

    from workers.cluster import get_client

    client = get_client(scheduler)
    try:
        total = float(client.compute(da.ones((64, 64), chunks=16).sum()).result())
    finally:
        client.close()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "done.json").write_text(json.dumps({"tiles": [t["name"] for t in doc["tiles"]], "total": total}))
    progress(1.0, "done")
    return out


def explode(campaign_dir: Path, out: Path, *, options: dict, scheduler=None, progress=None) -> Path:
    """A server-side failure (not the input's): its message names a server path."""
    progress(0.1, "step 0")
    raise RuntimeError(f"internal trouble writing {Path(out).resolve() / 'x.zarr'}")
