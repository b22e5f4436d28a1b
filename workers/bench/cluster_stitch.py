"""``tessera bench cluster``'s stitch part: the stitch's steps (registration, gains, blend, pyramid)
as tasks on 1 and 2 workers, from the tiles in the store to the mosaic in the store, then the
static export of that mosaic by tasks (:mod:`workers.store.export`: ranges, images) from the store
to the store, and the capacity of a 1.2-gigapixel ceiling and a 10-gigapixel nave from the
measured per-step rates (the export's rate is stated beside them).

Each run's stitch writes its report beside the mosaic in the store (``timings``: per step its wall
time, the seconds its tasks computed, the store bytes its tasks read and wrote). The job's peak
resident memory over the run and its scratch disk at the end are measured by the benchmark.
"""

from __future__ import annotations

import json
import math
import os
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

import typer

from pipeline.options import StitchOptions
from workers.bench.capacity import CORES, SURFACES
from workers.bench.common import machine_line, markdown_table, write_section
from workers.bench.stitch import make_campaign

def peak_rss() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    return 0


def cpu_seconds(proc=None) -> float:
    """CPU seconds (user + system) a process (a :class:`psutil.Process`; default this one) has used."""
    import psutil  # lazy: psutil, loaded when cpu_seconds() runs, not at every command's start

    t = (proc or psutil.Process()).cpu_times()
    return t.user + t.system


class RssPeak:
    """The peak resident memory of this process (the job) over a span, sampled every 50 ms."""

    def __init__(self):
        import psutil  # lazy: psutil, loaded when __init__() runs, not at every command's start

        self.proc, self.start, self.peak = psutil.Process(), 0, 0
        self._stop = threading.Event()

    def __enter__(self):
        self.start = self.peak = self.proc.memory_info().rss
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self):
        while not self._stop.wait(0.05):
            self.peak = max(self.peak, self.proc.memory_info().rss)

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


def stitch_steps(fs, mosaic: str) -> dict:
    """The stitch's per-step timings and bytes from its report beside the mosaic in the store."""
    timings = json.loads(fs.cat_file(f"{mosaic}.stitch.json"))["timings"]
    out = {}
    for step in ("thresholds", "registration", "gains", "blend", "pyramid", "blend+pyramid"):
        t = timings.get(step, {})
        for k in ("wall", "task_seconds", "read", "written", "tasks"):
            if k in t:
                out[f"{step}:{k}"] = t[k]
    return out


def mosaic_px(fs, mosaic: str) -> int:
    attrs = json.loads(fs.cat_file(f"{mosaic}.zarr/zarr.json"))["attributes"]
    return int(attrs["height"]) * int(attrs["width"])


#: the per-step columns of a run (report step -> label)
STEPS = (("registration", "registration"), ("gains", "gains"), ("blend", "blend"), ("pyramid", "pyramid"))


def _med(runs: list[dict], key: str) -> float:
    values = [r[key] for r in runs if key in r and not math.isnan(r[key])]
    return statistics.median(values) if values else float("nan")


def _zero_nan(v: float) -> float:
    """0 for a step's wall time not measured apart (the thresholds run in the registration's graph)."""
    return 0.0 if math.isnan(v) else v


def stitch_rows(runs: list[dict]) -> tuple[list[str], list[list]]:
    """The stitch table: per worker count, medians of the stitch's wall, its steps and its bytes."""
    header = ["workers", "runs", "mosaic (Mpx)", "stitch wall (s)", "s / Mpx", "speed-up", "worker CPU (core-s)",
              "registration + thresholds wall (s)", "gains wall (s)", "blend + pyramid wall (s)",
              "task core-s: registration / gains / blend / pyramid", "store read / written (MB)",
              "job RSS: start / peak (MiB)", "job scratch (kB)", "peak RSS per worker: stitch / export (MiB)",
              "export wall (s): ranges / images", "export worker CPU (core-s)", "export written (MB)"]
    counts = sorted({r["workers"] for r in runs})
    base = None
    rows = []
    for n in counts:
        rs = [r for r in runs if r["workers"] == n]
        wall = _med(rs, "stitch")
        base = base or wall
        mpx = _med(rs, "mosaic_px") / 1e6
        core = [_med(rs, f"{s}:task_seconds") + (_med(rs, "thresholds:task_seconds") if s == "registration" else 0)
                for s, _ in STEPS]
        read = sum(_med(rs, f"{s}:read") for s in ("thresholds", "registration", "gains", "blend", "pyramid"))
        written = sum(_med(rs, f"{s}:written") for s in ("blend", "pyramid"))
        rows.append([n, len(rs), round(mpx, 2), round(wall, 1), round(wall / mpx, 2), round(base / wall, 2),
                     round(_med(rs, "stitch_cpu"), 1),
                     round(_med(rs, "registration:wall") + _zero_nan(_med(rs, "thresholds:wall")), 1),
                     round(_med(rs, "gains:wall"), 1), round(_med(rs, "blend+pyramid:wall"), 1),
                     " / ".join(f"{c:.1f}" for c in core), f"{read / 1e6:.0f} / {written / 1e6:.0f}",
                     f"{_med(rs, 'job_rss_start') / 2**20:.0f} / {_med(rs, 'job_rss_peak') / 2**20:.0f}",
                     round(_med(rs, "job_disk") / 1e3, 1),
                     f"{_med(rs, 'peak_worker') / 2**20:.0f} / {_med(rs, 'export_peak_worker') / 2**20:.0f}",
                     f"{_med(rs, 'export-ranges:wall'):.1f} / {_med(rs, 'export-images:wall'):.1f}",
                     round(_med(rs, "export_cpu"), 1), round(_med(rs, "export-images:written") / 1e6, 1)])
    return header, rows


def pair_speedups(runs: list[dict], key: str = "stitch") -> list[tuple[float, float]]:
    """(1-worker wall, 2-worker wall) of ``key`` for each pair of runs next to each other."""
    pairs = []
    for a, b in zip(runs[::2], runs[1::2]):
        by = {a["workers"]: a[key], b["workers"]: b[key]}
        if set(by) == {1, 2}:
            pairs.append((by[1], by[2]))
    return pairs


def rates(runs: list[dict]) -> dict:
    """Core-seconds per mosaic megapixel of each step (1-worker runs), the fixed threshold cost and
    the store bytes per megapixel. With the workers' CPU time measured (``stitch_cpu``), the steps'
    core-seconds are that CPU time shared out in proportion to their tasks' wall time (on a loaded
    machine a task's wall time counts the waits for a core too)."""
    one = [r for r in runs if r["workers"] == min(r["workers"] for r in runs)]
    mpx = _med(one, "mosaic_px") / 1e6
    steps = [s for s, _ in STEPS] + ["thresholds"]
    walls = {s: _med(one, f"{s}:task_seconds") for s in steps}
    cpu = _med(one, "stitch_cpu")
    share = cpu / sum(walls.values()) if cpu > 0 and sum(walls.values()) > 0 else 1.0
    per = {s: walls[s] * share / mpx for s, _ in STEPS}
    return {"per_mpx": per, "fixed": walls["thresholds"] * share, "mpx": mpx, "cpu_share": share,
            "export_per_mpx": _med(one, "export_cpu") / mpx,
            "bytes_per_mpx": sum(_med(one, f"{s}:read") + _med(one, f"{s}:written")
                                 for s in ("registration", "gains", "blend", "pyramid")) / mpx}


def capacity_rows(fit_core_s_per_tile: float, measured: dict, efficiency: float) -> list[list]:
    """Wall hours of each :data:`workers.bench.capacity.SURFACES` entry on its :data:`~workers.bench.capacity.CORES`
    from the measured rates."""
    rows = []
    stitch_core_s = sum(measured["per_mpx"].values())
    for name, mpx, tiles in SURFACES:
        for cores in CORES:
            waves = math.ceil(tiles / cores) if cores <= tiles else tiles / cores
            fit_h = waves * fit_core_s_per_tile / 3600
            stitch_h = (measured["fixed"] + stitch_core_s * mpx / (cores * efficiency)) / 3600
            rows.append([name, cores, round(fit_h, 3), round(stitch_h, 3), round(60 * (fit_h + stitch_h), 1),
                         round(measured["bytes_per_mpx"] * mpx / (stitch_h * 3600) / 1e9, 2)])
    return rows


def render(runs: list[dict], *, fit_core_s_per_tile: float, scale_note: str) -> list[str]:
    """The stitch section's lines: the table, the pair speed-ups, the capacity table and its assumptions."""
    header, rows = stitch_rows(runs)
    lines = ["The stitch by tasks (tiles read from the store, the mosaic written to it), 1 vs 2 workers, the "
             "counts alternating:", "", markdown_table(header, rows), ""]
    pairs = pair_speedups(runs)
    eff = 1.0
    if pairs:
        ratios = [a / b for a, b in pairs]
        eff = min(1.0, statistics.median(ratios) / 2)
        lines += ["Speed-up of the stitch, 2 workers over 1, per pair of runs next to each other (s): "
                  + "; ".join(f"{a:.1f} / {b:.1f} = {a / b:.2f}x" for a, b in pairs)
                  + f" (median {statistics.median(ratios):.2f}x).", ""]
    m = rates(runs)
    lines += [f"Measured rates (1-worker runs, {m['mpx']:.1f} Mpx mosaic; the worker's CPU time, x{m['cpu_share']:.2f} "
              "its tasks' wall time): core-s per mosaic Mpx "
              + ", ".join(f"{s} {v:.2f}" for s, v in m["per_mpx"].items())
              + f"; thresholds {m['fixed']:.1f} core-s once; store traffic {m['bytes_per_mpx'] / 1e6:.0f} MB per Mpx; "
              f"the export (not in the capacity table) {m['export_per_mpx']:.2f} core-s per Mpx. "
              f"Fit: {fit_core_s_per_tile / 60:.1f} core-min per 24 Mpx x 50 tile ({scale_note}).", ""]
    lines += [markdown_table(["surface", "cores", "fit (h)", "stitch + pyramid (h)", "total (min)",
                              "store bandwidth in the stitch (GB/s)"],
                             capacity_rows(fit_core_s_per_tile, m, eff)), ""]
    lines += [f"Assumptions: every stitch step is tasks over chunks or pairs (a 1.2-gigapixel mosaic has ~4600 "
              f"output chunks of 512^2, so 256 cores stay busy) and scales with cores at the 2-worker efficiency "
              f"measured here ({eff:.2f}); the per-Mpx rates are those of this campaign's tiles (their overlap, "
              f"layers and chunking), linear in the mosaic's area; the thresholds are a fixed cost; the fit is "
              f"whole tiles per core in waves, a tile's blocks shared out past one core per tile; the store "
              f"delivers the bandwidth in the last column (its bytes per Mpx measured here); the job's own solve "
              f"(placement, gains) is milliseconds and is left out.", ""]
    return lines


def _worker_cpu(client) -> float:
    return sum(client.run(cpu_seconds).values())


def stitch_grid(folder, rows: int, cols: int, counts: list[int], repeats: int, chunk: int, *, tile: int = 256,
                export: bool = True) -> list[dict]:
    """Synthetic fitted ``tile`` x ``tile`` px tiles (``workers.bench.stitch.make_campaign``) in a shared
    folder, stitched by tasks into that folder on N local worker processes (one thread each), the N
    alternating; then (``export``) the mosaic exported by tasks."""
    import dask  # lazy: dask, loaded when stitch_grid() runs, not at every command's start

    from workers.runtime.cluster import client_for  # lazy: workers.runtime.cluster, loaded when stitch_grid() runs, not at every command's start
    from workers.campaign.stitch import open_tiles  # lazy: workers.campaign.stitch, loaded when stitch_grid() runs, not at every command's start
    from workers.campaign.stitch_job import stitch_tiles  # lazy: as workers.campaign.stitch

    made = make_campaign(folder / f"tiles-{rows}x{cols}-{tile}", rows, cols, tile=tile)
    opened, names, specs = open_tiles(made["paths"], None, mask_spheres=False)
    hints = [np.array(h) for h in made["hints"]]
    runs = []
    for rep in range(repeats):
        for n in (counts if rep % 2 == 0 else counts[::-1]):
            out = folder / f"mosaic-{rows}x{cols}-{n}-{rep}.zarr"
            with client_for(None, n_workers=n, memory_limit="4GiB", set_as_default=False) as client:
                client.run(lambda: None)
                cpu0 = _worker_cpu(client)
                with RssPeak() as rss:
                    t0 = time.perf_counter()
                    info = stitch_tiles(specs, str(out), hints=hints, opts=StitchOptions(chunk=chunk), names=names,
                                        base_attrs=opened[0].attrs, scheduler=client)
                    wall = time.perf_counter() - t0
                cpu = _worker_cpu(client) - cpu0
                peaks = client.run(peak_rss)  # the stitch's, before the export's
                exported = {}
                if export:
                    with dask.config.set(scheduler=client.get):  # the export runs on dask's current scheduler
                        exported = export_run(out, folder / f"export-{rows}x{cols}-{n}-{rep}")
                    exported["export_cpu"] = _worker_cpu(client) - cpu0 - cpu
                    exported["export_peak_worker"] = max(client.run(peak_rss).values())
            run = {"workers": n, "tiles": rows * cols, "stitch": wall, "stitch_cpu": cpu,
                   "mosaic_px": info["mosaic_px"], "job_rss_start": rss.start, "job_rss_peak": rss.peak,
                   "job_disk": 0, "peak_worker": max(peaks.values())}
            for step, t in info["timings"].items():
                run.update({f"{step}:{k}": v for k, v in t.items()})
            runs.append({**run, **exported})
    return runs


def export_run(out: Path, target: Path) -> dict:
    """The export by tasks (on the current dask scheduler) of the mosaic ``out`` in a shared folder
    into ``target`` there: its wall time and its steps' timings (``export-<step>:<key>``)."""
    from workers.store.export import export_in_store  # lazy: workers.store.export, loaded when export_run() runs, not at every command's start

    store = {"url": f"file://{out.parent}", "options": {"auto_mkdir": True}}
    t0 = time.perf_counter()
    timings = export_in_store(f"file://{out}", f"file://{target}", store)
    wall = time.perf_counter() - t0
    return {"export": wall, **{f"export-{step}:{k}": v for step, t in timings.items() for k, v in t.items()}}


def register(bench_app) -> None:
    @bench_app.command("cluster-stitch")
    def cluster_stitch_cmd(
        grids: str = typer.Option("4x4,8x8", "--grids", help="Tile grids (synthetic fitted tiles)."),
        tile_size: int = typer.Option(256, "--tile-size", min=64, help="Side of a synthetic tile (px)."),
        workers: str = typer.Option("1,2", "--workers", help="Worker counts to compare."),
        repeats: int = typer.Option(2, "--repeats", min=1, help="Runs per worker count (alternating)."),
        chunk: int = typer.Option(256, "--chunk", min=64, help="Output chunk (px)."),
        fit_core_s: float = typer.Option(123.0, "--fit-core-s", help="Core-seconds to fit one 24 Mpx x 50 tile, "
                                         "for the capacity table (default: `tessera bench cluster`'s 1-worker "
                                         "S3 run of issue 19, 2.56 core-s per 1024^2 x 24 tile x 48)."),
        export: bool = typer.Option(True, "--export/--no-export", help="Also export each mosaic by tasks."),
        write: bool = typer.Option(True, "--write/--no-write", help="Write the section into BENCHMARKS.md."),
    ) -> None:
        """The stitch and export by tasks on 1 vs 2 workers, from tiles in a shared folder.

        Steps timed: registration, gains, blend, pyramid, then the export of the mosaic."""
        counts = [int(n) for n in workers.split(",") if n.strip()]
        load0, t_start = os.getloadavg()[0], time.strftime("%H:%M", time.gmtime())
        lines = []
        with tempfile.TemporaryDirectory(prefix="tessera-bench-stitch-") as tmp:
            for g in [g for g in grids.split(",") if g.strip()]:
                rows, cols = (int(v) for v in g.split("x"))
                runs = stitch_grid(Path(tmp), rows, cols, counts, repeats, chunk, tile=tile_size, export=export)
                Path(f"bench-cluster-stitch-{g}.json").write_text(json.dumps(runs))  # the raw runs, for the record
                for r in runs:
                    typer.echo(f"  {g}, {r['workers']} worker(s): stitch {r['stitch']:.1f} s, "
                               f"worker CPU {r['stitch_cpu']:.1f} s, job RSS +{(r['job_rss_peak'] - r['job_rss_start']) / 2**20:.0f} MiB"
                               + (f", export {r['export']:.1f} s" if export else ""))
                lines += [f"**{rows} x {cols} tiles** (synthetic fitted {tile_size}^2 tiles, 25 % overlap, chunks of "
                          f"{chunk} px):", ""]
                lines += render(runs, fit_core_s_per_tile=fit_core_s, scale_note="given by --fit-core-s")
        command = (f"tessera bench cluster-stitch --grids {grids} --tile-size {tile_size} --workers {workers} "
                   f"--repeats {repeats} --chunk {chunk} --fit-core-s {fit_core_s:g}" + ("" if export else " --no-export"))
        text = "\n".join([f"`{command}` ({machine_line()}; runs {t_start}-{time.strftime('%H:%M', time.gmtime())} "
                          f"UTC, load average {load0:.1f} at the start, {os.getloadavg()[0]:.1f} at the end)", ""] + lines)
        typer.echo(text)
        if write:
            write_section("stitch on the cluster (issue 29)", text)
