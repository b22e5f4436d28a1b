"""One campaign tile's fit as ``tessera run`` fits it, timed in CPU seconds (BENCHMARKS.md, bigrun).

``python -m workers.bench.tilefit CAMPAIGN BASIS_JSON TILE [TILE ...]``: a local cluster as the
campaign starts it; per tile, its lights calibrated and its input ingested (the campaign's lights
and basis steps, not timed), then :func:`workers.fit.run.run_fit` onto the campaign's stored basis
(``BASIS_JSON``, a campaign's ``<out>.tiles/basis.json``), timed: the CPU seconds of this process
(the job) and of the worker processes. The first tile warms the workers up (numba's compiled
kernels loaded); its line is marked ``warm-up``. The fits go to a scratch folder, removed at the
end; nothing is written into the campaign's folder.
"""

from __future__ import annotations

import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import psutil

from pipeline.options import CampaignOptions
from workers.campaign.run import calibrated_capture
from workers.fit.basis import load_basis
from workers.fit.run import prepared_input, run_fit
from workers.runtime.cluster import client_for, client_started


def _job_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main(argv: list[str]) -> None:
    if len(argv) < 3:
        raise SystemExit("usage: python -m workers.bench.tilefit CAMPAIGN BASIS_JSON TILE [TILE ...]")
    campaign, basis, tiles = Path(argv[0]), Path(argv[1]), argv[2:]
    opts = CampaignOptions()
    model = load_basis(basis)
    work = Path(tempfile.mkdtemp(prefix="tessera-tilefit-"))
    try:
        with client_for(None) as client:
            addr = client.scheduler.address
            procs = [psutil.Process(pid) for pid in client.run(os.getpid).values()]

            def workers_cpu() -> float:
                return sum(sum(p.cpu_times()[:2]) for p in procs)

            for k, tile in enumerate(tiles):
                capture = calibrated_capture(campaign / tile, work / tile)
                out = work / f"{tile}.zarr"
                with client_started(addr) as started:
                    prepared_input(capture, out, started, opts.fit, opts.fit_chunk)
                j0, w0, t0 = _job_cpu(), workers_cpu(), time.perf_counter()
                run_fit(capture, out, options=opts.fit, scheduler=addr, chunk=opts.fit_chunk, model=model)
                job, wrk, wall = _job_cpu() - j0, workers_cpu() - w0, time.perf_counter() - t0
                print(f"{'warm-up' if k == 0 else 'timed'} {tile}: job {job:.2f} + workers {wrk:.2f} = "
                      f"{job + wrk:.2f} core-s, wall {wall:.1f} s", flush=True)
                shutil.rmtree(out)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main(sys.argv[1:])
