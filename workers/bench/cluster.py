"""``tessera bench cluster``: a campaign's fit on 1 and on 2 worker processes, and the capacity of
a real ceiling projected from it.

The campaign (the simulator's ``mosaic`` scene, ``--tiles`` tiles of ``--tile-size`` px with
``--lights`` images each) is put into an S3 server on loopback (moto, in a process of its own so
that its CPU time is measured apart) and run the way the service runs a job whose files are in a
store (:func:`workers.store.campaign.run_campaign_in_store`, in this process): one task per tile, on
a local cluster of 1 or 2 worker processes (one thread each), each task staging its tile from the
store, fitting it and putting its result back. Measured, for each worker count (the counts
alternate between repeats, medians reported):

* the fit's wall time (the job's start to the last tile's manifest in the store) and the tiles per
  second, hence the speed-up of 2 workers over 1, also per pair of runs next to each other;
* the time per tile inside its task (staging in, fit, upload) from the tiles' manifests;
* the CPU seconds, over the fit's wall time, of the worker processes, of the S3 server and of this
  process (the job's orchestration and its client), so what the store costs the cores is shown;
* the scheduler's overhead per task: on each worker, the gap between one tile task's end and the
  next one's start while tiles were waiting (dask's task stream);
* the bytes moved between the workers and the store (capture files in, tile results out);
* each worker's peak resident memory (VmHWM).

Then the campaign's stitch (unless ``--no-stitch``, which stops each job once its tiles are
fitted), the stitch's peak memory as tiles grow (``workers.bench.stitch.bench_grid``, each stitch
in a fresh process, for every ``--stitch-grids`` entry) and the capacity table for a
1.2-gigapixel ceiling.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import typer

from pipeline.errors import ParameterError
from pipeline.options import CampaignOptions
from workers.bench.common import machine_line, markdown_table, write_section
from workers.bench.cluster_stitch import RssPeak, cpu_seconds, mosaic_px, pair_speedups, peak_rss, stitch_steps
from workers.bench.cluster_stitch import render as render_stitch
from workers.bench.stitch import bench_grid
from workers.runtime.children import end_with_parent

#: the ceiling the capacity table is for (San Zeno: 3.5 x 3.5 m at 0.1 mm/px)
CEILING_TILES, CEILING_TILE_PX, CEILING_IMAGES = 100, 24e6, 50


class _FitDone(Exception):
    """Raised from the job's progress once every tile is fitted, to skip the stitch (--no-stitch)."""


@contextlib.contextmanager
def s3_server():
    """moto's S3 server in a process of its own on a free loopback port: (endpoint, its psutil.Process)."""
    import psutil  # lazy: psutil, loaded when s3_server() runs, not at every command's start

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, preexec_fn=end_with_parent)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"moto's S3 server did not start on port {port}") from None
                time.sleep(0.1)
        yield f"http://127.0.0.1:{port}", psutil.Process(proc.pid)
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


#: where the benchmark's campaign files live (``--stores``)
STORES = ("s3", "files")


@contextlib.contextmanager
def _store(kind: str, tmp: Path):
    """The store of one kind: ``(store mapping, the campaign's root in it, the S3 server's process
    or None)``. ``s3``: a bucket of an S3 server on loopback; ``files``: a folder every worker sees (a
    shared file system), through the same fsspec calls."""
    if kind == "files":
        folder = tmp / "store"
        folder.mkdir()
        yield {"url": f"file://{folder}", "options": {"auto_mkdir": True}}, f"{folder}/campaign", None
        return
    import boto3  # lazy: boto3, loaded when _store() runs, not at every command's start

    with s3_server() as (endpoint, server):
        options = {"key": "bench", "secret": "bench", "client_kwargs": {"endpoint_url": endpoint,
                                                                         "region_name": "us-east-1"}}
        boto3.client("s3", endpoint_url=endpoint, aws_access_key_id="bench", aws_secret_access_key="bench",
                     region_name="us-east-1").create_bucket(Bucket="tessera-bench")
        yield {"url": "s3://tessera-bench", "options": options}, "tessera-bench/campaign", server


def _grid(n: int) -> tuple[int, int]:
    rows = int(math.floor(math.sqrt(n)))
    while n % rows:
        rows -= 1
    return rows, n // rows


def make_campaign(folder: Path, tiles: int, size: int, lights: int) -> Path:
    from pipeline.simulate import load_scene, render, write_simulation  # lazy: pipeline.simulate, loaded when make_campaign() runs, not at every command's start

    rows, cols = _grid(tiles)
    scene = {"campaign": {"tiles": [rows, cols], "tile_size": [size, size], "overlap": 0.25, "sphere_radius": 0,
                          "position_error": 1.0},
             "lights": {"count": lights}}
    return write_simulation(render(load_scene("mosaic", scene)), folder)


def _task_spans(stream: list[dict], prefix: str = "tessera-tile-") -> list[float]:
    """Seconds each tile task computed (dask's task stream)."""
    spans = []
    for rec in stream:
        if str(rec.get("key", "")).startswith(prefix):
            times = [s for s in rec.get("startstops", ()) if s.get("action") == "compute"]
            if times:
                spans.append(times[-1]["stop"] - times[0]["start"])
    return spans


def _gaps(stream: list[dict], prefix: str = "tessera-tile-") -> list[float]:
    """Per worker, the idle time between one tile task's end and the next's start."""
    by_worker: dict[str, list[tuple[float, float]]] = {}
    for rec in stream:
        if not str(rec.get("key", "")).startswith(prefix):
            continue
        spans = [s for s in rec.get("startstops", ()) if s.get("action") == "compute"]
        if spans:
            by_worker.setdefault(rec["worker"], []).append((spans[0]["start"], spans[-1]["stop"]))
    gaps = []
    for spans in by_worker.values():
        spans.sort()
        gaps += [b[0] - a[1] for a, b in zip(spans, spans[1:])]
    return gaps


def run_once(campaign: Path, n_workers: int, store_root: str, store: dict, *, kind: str, size: int, scratch: Path,
             server=None, stitch: bool = True, run: str | None = None, basis: str | None = None) -> dict:
    """One run of the campaign on ``n_workers`` local worker processes; what it measured.

    ``store`` is the job's store mapping (``url`` of the store's root, fsspec ``options``) of the
    kind ``kind`` (:data:`STORES`) and ``store_root`` the campaign's path in it; ``server`` is the S3 server's process (its CPU time
    over the fit is measured); ``stitch=False`` stops the job once every tile is fitted; ``run``: the
    run's folder in the store (one whose tiles are fitted already: the run is the stitch alone);
    ``basis``: the tiles' fit basis (``None``: the campaign's default). The stitch runs as tasks reading the tiles from the store and writing the mosaic there."""
    from distributed import get_task_stream  # lazy: distributed, loaded when run_once() runs, not at every command's start

    from workers.runtime.cluster import client_for  # lazy: workers.runtime.cluster, loaded when run_once() runs, not at every command's start
    from workers.store.campaign import run_campaign_in_store  # lazy: as workers.runtime.cluster
    from storage.store import store_fs  # lazy: as workers.runtime.cluster

    fs = store_fs({**store, "options": {**store.get("options", {}), "skip_instance_cache": True}})
    proto = store["url"].split("://", 1)[0]
    opts = CampaignOptions.model_validate({"calibrate_lights": False, "fit_chunk": max(16, size),
                                           "stitch": {"chunk": 512}, **({"fit": {"basis": basis}} if basis else {})})
    run = run or f"{store_root}/run-{n_workers}-{os.urandom(3).hex()}"
    mosaic = f"{run}/result-{n_workers}-{os.urandom(3).hex()}"
    marks: dict[str, float] = {}

    with client_for(None, n_workers=n_workers, memory_limit="6GiB") as client:
        client.run(lambda: None)

        def cpus() -> dict:
            return {"server_cpu": cpu_seconds(server) if server is not None else 0.0, "job_cpu": cpu_seconds(),
                    "worker_cpu": sum(client.run(cpu_seconds).values())}

        def progress(fraction, step):
            if "done (" in step:
                done, total = step.rsplit("(", 1)[1].rstrip(")").split("/")
                if done == total and "fit_done" not in marks:
                    marks.update(fit_done=time.perf_counter(), **cpus())
                    if not stitch:
                        raise _FitDone()

        local = scratch / f"out-{n_workers}-{os.urandom(3).hex()}"
        with get_task_stream(client) as ts, RssPeak() as job_rss:
            cpu0 = cpus()
            t0 = time.perf_counter()
            try:
                run_campaign_in_store(f"{proto}://{store_root}/capture", local / "result", store=store,
                                      options=opts, scheduler=client.scheduler.address,
                                      result_url=f"{proto}://{run}/result", progress=progress,
                                      mosaic_url=f"{proto}://{mosaic}.zarr" if stitch else None)
            except _FitDone:
                pass
            total = time.perf_counter() - t0
            end = cpus()
        peaks = client.run(peak_rss)
        job_disk = sum(p.stat().st_size for p in local.rglob("*") if p.is_file())
    fitted = "fit_done" in marks
    if not fitted:
        marks.update(fit_done=t0, **cpu0)
    fit_wall = marks["fit_done"] - t0
    fs.invalidate_cache()
    manifests = [json.loads(fs.cat_file(p)) for p in fs.ls(f"{run}/result.tiles") if p.endswith(".zarr.json")]
    bytes_in = sum(fs.du(f"{store_root}/capture/{t['path']}") for t in
                   json.loads((campaign / "campaign.json").read_text())["tiles"])
    bytes_out = sum(sum(f["size"] for f in m["files"].values()) for m in manifests)
    gaps = _gaps(ts.data)
    spans = _task_spans(ts.data)
    nan = float("nan")
    steps = stitch_steps(fs, mosaic) if stitch else {}
    return {"store": kind, "workers": n_workers, "tiles": len(manifests), "fit_wall": fit_wall if fitted else nan,
            "stitch": total - fit_wall if stitch else nan, "stitch_cpu": end["worker_cpu"] - marks["worker_cpu"],
            "mosaic_px": mosaic_px(fs, mosaic) if stitch else 0, "job_rss_start": job_rss.start,
            "job_rss_peak": job_rss.peak, "job_disk": job_disk, **steps,
            "tile_fetch": statistics.median(m["seconds"]["fetch"] for m in manifests),
            "tile_fit": statistics.median(m["seconds"]["fit"] for m in manifests),
            "tile_task": statistics.median(spans) if spans else nan,
            **{k: marks[k] - cpu0[k] for k in cpu0},
            "overhead": statistics.median(gaps) if gaps else float("nan"),
            "bytes_in": bytes_in, "bytes_out": bytes_out,
            "peak_worker": max(peaks.values()), "workers_used": len({m["worker"] for m in manifests})}


def capacity(per_tile_core_s: float, bytes_per_tile: float, stitch_s_per_mpx: float, tile_px: int,
             lights: int) -> tuple[list[list[object]], dict]:
    """Wall time of the 1.2-gigapixel ceiling on 2/16/64/256 cores from the measured costs."""
    scale = (CEILING_TILE_PX / tile_px) * (CEILING_IMAGES / lights)
    tile_s = per_tile_core_s * scale  # one core, one 24 Mpx x 50-image tile
    stitch_h = stitch_s_per_mpx * CEILING_TILES * CEILING_TILE_PX / 1e6 / 3600
    input_gb = bytes_per_tile * scale * CEILING_TILES / 1e9
    rows = []
    for cores in (2, 16, 64, 256):
        if cores <= CEILING_TILES:
            fit_h = math.ceil(CEILING_TILES / cores) * tile_s / 3600  # whole tiles per core, in waves
        else:  # more cores than tiles: a tile's blocks are shared out (fit_chunk 512: ~92 blocks per tile)
            fit_h = CEILING_TILES * tile_s / cores / 3600
        rows.append([cores, round(fit_h, 2), round(stitch_h, 2), round(fit_h + stitch_h, 2),
                     round(input_gb / cores, 1)])
    return rows, {"tile_s": tile_s, "stitch_h": stitch_h, "input_gb": input_gb, "scale": scale}


#: how each store is described in the report
_STORE_TEXT = {
    "s3": "files in an S3 server on loopback (moto, a process of its own, on the same two cores)",
    "files": "files in a folder every worker reads and writes (a shared file system), through the same fsspec calls",
}


def _medians(runs: list[dict]) -> dict[int, dict]:
    by = {n: [r for r in runs if r["workers"] == n] for n in sorted({r["workers"] for r in runs})}
    return {n: {k: statistics.median(r[k] for r in rs) for k in rs[0] if isinstance(rs[0][k], (int, float))}
            for n, rs in by.items()}


def _store_table(kind: str, runs: list[dict]) -> list[str]:
    """One store's runs: the table of medians per worker count and the speed-up per pair of runs."""
    med = _medians(runs)
    lines = [f"**Store: {kind}** ({_STORE_TEXT.get(kind, kind)}). Medians of {len(runs) // max(1, len(med))} runs "
             "per N, the N alternating.", ""]
    header = ["workers", "fit wall (s)", "tiles / s", "speed-up", "per tile in its task: stage in / fit / whole task (s)",
              "CPU in the fit: workers / S3 / job (core-s)", "workers busy (% of N cores)",
              "scheduler gap per task (ms)", "store -> workers (MB)", "workers -> store (MB)",
              "peak RSS per worker (MiB)", "stitch (s)"]
    base = med[min(med)]["fit_wall"]
    rows = []
    for n, m in med.items():
        stitched = "-" if math.isnan(m["stitch"]) else round(m["stitch"], 1)
        rows.append([n, round(m["fit_wall"], 1), round(m["tiles"] / m["fit_wall"], 3), round(base / m["fit_wall"], 2),
                     f"{m['tile_fetch']:.2f} / {m['tile_fit']:.2f} / {m['tile_task']:.2f}",
                     f"{m['worker_cpu']:.1f} / {m['server_cpu']:.1f} / {m['job_cpu']:.1f}",
                     round(100 * m["worker_cpu"] / (n * m["fit_wall"])), round(1000 * m["overhead"], 1),
                     round(m["bytes_in"] / 1e6, 1), round(m["bytes_out"] / 1e6, 1),
                     round(m["peak_worker"] / 2**20), stitched])
    lines += [markdown_table(header, rows), ""]
    pairs = pair_speedups(runs, "fit_wall")
    if pairs:
        lines.append("Speed-up of the fit, 2 workers over 1, per pair of runs next to each other (fit walls, s): "
                     + "; ".join(f"{a:.1f} / {b:.1f} = {a / b:.2f}x" for a, b in pairs)
                     + f" (median {statistics.median(a / b for a, b in pairs):.2f}x).")
        lines.append("")
    return lines


def render_markdown(runs: list[dict], grids: list[dict], args: dict, command: str) -> str:
    kinds = list(dict.fromkeys(r["store"] for r in runs))
    lines = [f"`{command}` ({machine_line()}; {args['load']})", ""]
    lines.append(f"{args['tiles']} tiles of {args['size']} x {args['size']} px x {args['lights']} images (the "
                 "simulator's mosaic scene) in a store, one task per tile on a local cluster of N worker processes x 1 "
                 "thread, each task staging its tile into its worker's own scratch, fitting it (one block a tile) and "
                 "putting its result and manifest back (`run_campaign_in_store`, as a service job on a store, run by "
                 "the benchmark's process). Fit wall: the job's start to the last tile's manifest. CPU: core-seconds "
                 "over that wall, of the worker processes (`workers`), the S3 server (`S3`) and the benchmark's "
                 "process (`job`: the job's orchestration and its dask client).")
    lines.append("")
    fits = [r for r in runs if not math.isnan(r["fit_wall"])]
    for kind in kinds:
        mine = [r for r in fits if r["store"] == kind]
        if mine:
            lines += _store_table(kind, mine)
        stitched = [r for r in runs if r["store"] == kind and not math.isnan(r["stitch"])]
        if stitched:
            lines.append(f"**Stitch, store: {kind}.**")
            lines.append("")
            one = _medians(fits)[min(_medians(fits))] if fits else None
            scale = (CEILING_TILE_PX / args["size"] ** 2) * (CEILING_IMAGES / args["lights"])
            per_tile = one["fit_wall"] / one["tiles"] * scale if one else float("nan")
            lines += render_stitch(stitched, fit_core_s_per_tile=per_tile,
                                   scale_note=f"the 1-worker fit's wall per tile x{scale:.0f} for pixels x images")
    if grids:
        lines.append("Stitch memory as tiles grow (synthetic fitted tiles of 256 x 256 px, `workers.bench.stitch."
                     "bench_grid`, each stitch in a fresh process):")
        lines.append("")
        g0 = grids[0]
        lines.append(markdown_table(["tiles", "stitch (s)", "s / tile", "peak RSS (MiB)", "peak vs first"],
                                    [[g["tiles"], round(g["wall"], 1), round(g["wall"] / g["tiles"], 2),
                                      round(g["peak"] / 2**20), round(g["peak"] / g0["peak"], 2)] for g in grids]))
        lines.append("")
    if any(not math.isnan(r["stitch"]) for r in runs) or not fits:
        return "\n".join(lines)  # the capacity from the measured stitch is in the stitch's section
    first = _medians([r for r in fits if r["store"] == kinds[0]])
    one = first[min(first)]
    per_tile = one["fit_wall"] / one["tiles"]  # one worker: core-seconds per tile, staging included
    stitch_s_per_mpx = (grids[-1]["wall"] / (grids[-1]["tiles"] * 256 * 256 / 1e6)) if grids else 0.0
    table, model = capacity(per_tile, one["bytes_in"] / one["tiles"], stitch_s_per_mpx, args["size"] ** 2,
                            args["lights"])
    lines.append(f"Capacity of a 1.2-gigapixel ceiling ({CEILING_TILES} tiles x 24 Mpx x {CEILING_IMAGES} images), "
                 f"projected from the 1-worker runs on {kinds[0]}: {per_tile:.2f} core-s per {args['size']}^2 x {args['lights']} tile "
                 f"-> {model['tile_s'] / 60:.0f} core-min per 24 Mpx x 50 tile (x{model['scale']:.0f}); "
                 f"{model['input_gb']:.0f} GB of input in this simulation's encoding:")
    lines.append("")
    lines.append(markdown_table(["cores (1 worker each)", "fit (h)", "stitch + pyramid (h)", "total (h)",
                                 "input per core (GB)"], table))
    lines.append("")
    lines.append("Assumptions: the fit's cost is linear in pixels x images (a per-pixel least-squares solve over "
                 "the images; measured, not assumed, by `tessera bench scale`); tiles are independent tasks, so up "
                 "to 100 cores the fit runs in ceil(100 / cores) waves of whole tiles, and past 100 cores a tile's "
                 "512-px blocks are shared out (the local path's `fit_chunk`; ~92 blocks a tile); staging scales "
                 "with the input bytes and is taken to keep pace (the store's bandwidth divided by the workers; "
                 "~1 GB/s shared by 256 workers would be ~4 MB/s each, which then bounds it). The stitch and the "
                 "pyramid run in one process on its threads (not across the cluster): their time is the measured "
                 "seconds per megapixel of mosaic, linear in the mosaic's area (the stitch's s / tile above stays "
                 "flat), and do not shrink with cores: past ~16 cores they dominate. Memory: the fit holds a "
                 "block's images per task (bounded by the block, not the tile); the stitch's peak grows slowly "
                 "with tiles (above).")
    lines.append("")
    return "\n".join(lines)


def register(bench_app) -> None:
    @bench_app.command("cluster")
    def cluster_cmd(
        tiles: int = typer.Option(16, "--tiles", min=2, help="Tiles of the campaign."),
        size: int = typer.Option(512, "--tile-size", min=32, help="Tile side (px)."),
        lights: int = typer.Option(24, "--lights", min=8, help="Images per tile."),
        workers: str = typer.Option("1,2", "--workers", help="Worker counts to compare."),
        repeats: int = typer.Option(2, "--repeats", min=1, help="Runs per worker count (alternating)."),
        grids: str = typer.Option("4x4,8x8", "--stitch-grids", help="Stitch memory check grids ('' to skip)."),
        stitch: bool = typer.Option(True, "--stitch/--no-stitch", help="Stitch each run's mosaic after its fit."),
        fit_once: bool = typer.Option(False, "--fit-once", help="Fit the tiles in the first run only; the other "
                                      "runs are the stitch alone, from the same tiles in the store."),
        stores: str = typer.Option("s3,files", "--stores",
                                   help="Where the files are: s3 (an S3 server on loopback), files (a shared folder)."),
        basis: str = typer.Option("", "--basis", help="The tiles' fit basis (default: the campaign's, the learnt rbf)."),
        load: str = typer.Option("", "--load-note", help="What else ran on the machine (for the record)."),
        write: bool = typer.Option(True, "--write/--no-write", help="Write the section into BENCHMARKS.md."),
    ) -> None:
        """A campaign's fit on 1 vs 2 worker processes (files on S3 on loopback) and a ceiling's capacity."""
        from storage.store import push_tree, store_fs  # lazy: fsspec, only for this benchmark's stores

        counts = [int(n) for n in workers.split(",") if n.strip()]
        kinds = [k.strip() for k in stores.split(",") if k.strip()]
        bad = [k for k in kinds if k not in STORES]
        if bad or not kinds:
            raise ParameterError(f"--stores {stores!r}: give one or more of {', '.join(STORES)}, separated by commas")
        grid_list = [tuple(int(v) for v in g.split("x")) for g in grids.split(",") if g.strip()]
        load_start = os.getloadavg()
        runs = []
        with tempfile.TemporaryDirectory(prefix="tessera-bench-cluster-") as tmp:
            tmp = Path(tmp)
            typer.echo(f"simulating {tiles} tiles of {size}^2 x {lights} images ...")
            campaign = make_campaign(tmp / "campaign", tiles, size, lights)
            t_start = time.strftime("%H:%M", time.gmtime())
            for kind in kinds:
                with _store(kind, tmp) as (store, root, server):
                    fs = store_fs(store)
                    for p in campaign.iterdir():
                        if p.is_dir() and p.name != "truth":
                            push_tree(fs, p, f"{root}/capture/{p.name}")
                    fs.pipe_file(f"{root}/capture/campaign.json", (campaign / "campaign.json").read_bytes())
                    shared = f"{root}/run-shared" if fit_once else None
                    for rep in range(repeats):
                        for n in (counts if rep % 2 == 0 else counts[::-1]):
                            r = run_once(campaign, n, root, store, kind=kind, size=size, scratch=tmp, server=server,
                                         stitch=stitch, run=shared, basis=basis or None)
                            typer.echo(f"  {kind}, {n} worker(s): fit {r['fit_wall']:.1f} s (CPU: workers "
                                       f"{r['worker_cpu']:.1f}, S3 {r['server_cpu']:.1f}, job {r['job_cpu']:.1f} s), "
                                       f"stitch {r['stitch']:.1f} s, {r['workers_used']} workers used")
                            runs.append(r)
            t_end = time.strftime("%H:%M", time.gmtime())
            load_end = os.getloadavg()
            stitched = []
            for rows, cols in grid_list:
                stitched.append(bench_grid(rows, cols, tmp / "grids", 1))
                typer.echo(f"  stitch {rows}x{cols}: peak {stitched[-1]['peak'] / 2**20:.0f} MiB")
        load_note = load or (f"runs {t_start}-{t_end} UTC; load average (1 min) {load_start[0]:.2f} at the start, "
                             f"{load_end[0]:.2f} at the end of the runs")
        command = (f"tessera bench cluster --tiles {tiles} --tile-size {size} --lights {lights} --workers {workers} "
                   f"--repeats {repeats} --stores {stores} --stitch-grids {grids or chr(39) * 2}"
                   f"{'' if stitch else ' --no-stitch'}{' --fit-once' if fit_once else ''}"
                   f"{f' --basis {basis}' if basis else ''}")
        text = render_markdown(runs, stitched, {"tiles": tiles, "size": size, "lights": lights, "load": load_note},
                               command)
        typer.echo(text)
        if write:
            write_section("cluster (issue 19)", text)
