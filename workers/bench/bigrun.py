"""``tessera bench bigrun``: one large campaign end to end, as ``tessera demo`` runs it, measured per step.

The steps are the demo's (:func:`workers.cli.demo.run_demo`), run one after the other in this
process on the demo's scene made larger (``--tiles``, ``--tile-size``, ``--lights``, ``--overlap``):

1. ``simulate``: render the campaign and write its capture sets (:func:`pipeline.simulate.write_simulation`);
2. ``campaign``: lights, fit and stitch (:func:`workers.campaign.run.run_campaign`, its local cluster),
   shared out into ``start`` (the campaign read, the local cluster started), ``lights``, ``basis``,
   ``fit`` and ``stitch`` by the step its progress names;
3. ``export``: the IIIF pyramid and the viewer (:func:`pipeline.io.export_iiif.export_iiif`).

While a step runs, every process of this one's tree (the job, the local cluster's nanny and worker
processes) is sampled every 0.2 s: its resident memory (the peak per process is kept), its CPU
seconds and the bytes it read and wrote (``/proc/<pid>/io`` ``rchar`` / ``wchar``: files, pipes and
sockets). The bytes each step left on disk are the sizes of its outputs. Every step's record is saved
in ``OUT/bigrun.json`` when it ends, also when it is cut short (an error, Ctrl-C, SIGTERM: marked
``completed: false``); ``--steps`` names the steps to run, each again from its start.
"""

from __future__ import annotations

import gc
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import typer

from workers.bench.common import machine_line, markdown_table, write_section

STEPS = ("simulate", "campaign", "export")
SECTION = "bigrun record (issue 29)"


def folder_bytes(path: Path) -> int:
    """Bytes of the files under ``path`` (0 when it does not exist)."""
    total = 0
    for root, _dirs, files in os.walk(path):
        for f in files:
            try:
                total += os.lstat(os.path.join(root, f)).st_size
            except OSError:
                pass
    return total


class TreeSampler:
    """Per-phase peaks of a process tree: resident memory per process, CPU and bytes read / written.

    ``phase`` (settable while it runs) names what the samples count towards."""

    def __init__(self, phase: str, interval: float = 0.2):
        import psutil  # lazy: psutil, loaded when the benchmark runs

        self._psutil = psutil
        self._me = psutil.Process()
        self.phase = phase
        self.phases: dict[str, dict] = {}
        self._last: dict[int, tuple] = {}
        self._interval = interval
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _record(self, phase: str) -> dict:
        return self.phases.setdefault(phase, {"t0": time.perf_counter(), "t1": time.perf_counter(), "peaks": {},
                                              "cpu": {}, "read": {}, "written": {}})

    def sample(self) -> None:
        """One sample of every process of the tree, counted towards the current phase."""
        psutil = self._psutil
        rec = self._record(self.phase)
        rec["t1"] = time.perf_counter()
        try:
            procs = [self._me] + self._me.children(recursive=True)
        except psutil.Error:
            return
        for p in procs:
            try:
                with p.oneshot():
                    rss, t, io = p.memory_info().rss, p.cpu_times(), p.io_counters()
            except (psutil.Error, OSError):
                continue
            key = "job" if p.pid == self._me.pid else str(p.pid)
            now = (t.user + t.system, io.read_chars, io.write_chars)
            before = self._last.get(p.pid, now if key == "job" or p.pid in self._last else (0.0, 0, 0))
            self._last[p.pid] = now
            rec["peaks"][key] = max(rec["peaks"].get(key, 0), rss)
            for field, k in (("cpu", 0), ("read", 1), ("written", 2)):
                rec[field][key] = rec[field].get(key, 0) + (now[k] - before[k])

    def _run(self) -> None:
        while not self._stop.wait(self._interval):
            self.sample()

    def __enter__(self):
        self.sample()
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.sample()


def summarise(phase: str, rec: dict) -> dict:
    """A phase's record as stored: wall, CPU and bytes of the job and of its children, peaks in MiB."""
    peaks = rec["peaks"]
    workers = sorted((v for k, v in peaks.items() if k != "job"), reverse=True)
    return {"step": phase, "wall_s": round(rec["t1"] - rec["t0"], 1),
            "job_cpu_s": round(rec["cpu"].get("job", 0.0), 1),
            "workers_cpu_s": round(sum(v for k, v in rec["cpu"].items() if k != "job"), 1),
            "job_peak_mib": round(peaks.get("job", 0) / 2**20),
            "worker_peaks_mib": [round(v / 2**20) for v in workers if v > 64 * 2**20],
            "read_mb": round(sum(rec["read"].values()) / 1e6, 1),
            "written_mb": round(sum(rec["written"].values()) / 1e6, 1)}


def campaign_phase(fraction: float, step: str) -> str:
    """The sub-step of the campaign a progress report belongs to."""
    word = str(step).split(" ", 1)[0]
    if word in ("lights", "fit"):
        return word
    if word == "learning":
        return "basis"
    return "stitch" if fraction >= 0.7 else "start"


class Run:
    """The run's folder, its scene and its record (``bigrun.json``)."""

    def __init__(self, out: Path, tiles: str, tile_size: int, lights: int, overlap: float):
        from workers.cli.demo import demo_scene  # lazy: the demo's scene, loaded when the benchmark runs

        self.out = Path(out)
        self.scene, self.fit_chunk = demo_scene(tiles, tile_size)
        self.scene["lights"]["count"] = lights
        self.scene["campaign"]["overlap"] = overlap
        self.record_path = self.out / "bigrun.json"
        self.record = json.loads(self.record_path.read_text()) if self.record_path.exists() else {"steps": {}}
        self.record.update(scene=self.scene, fit_chunk=self.fit_chunk, machine=machine_line())

    def save(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        self.record_path.write_text(json.dumps(self.record, indent=1))

    def step(self, name: str, fn) -> None:
        """Run one step under a sampler; its phases' summaries and its output bytes into the record."""
        t0, load0 = time.perf_counter(), os.getloadavg()[0]
        started = time.strftime("%H:%M:%S", time.gmtime())
        written, done, sampler = 0, False, TreeSampler(name)
        try:
            with sampler:
                written = fn(sampler)
            done = True
        finally:  # a step cut short (an error, Ctrl-C, SIGTERM) keeps what it measured, marked so
            phases = [summarise(p, r) for p, r in sampler.phases.items() if r["peaks"]]
            self.record["steps"][name] = {"started_utc": started, "wall_s": round(time.perf_counter() - t0, 1),
                                          "load_start": round(load0, 1), "load_end": round(os.getloadavg()[0], 1),
                                          "disk_mb": round(written / 1e6, 1), "phases": phases, "completed": done}
            self.save()
        for p in phases:
            typer.echo(f"  {name}/{p['step']}: {p['wall_s']} s, job CPU {p['job_cpu_s']} s, workers CPU "
                       f"{p['workers_cpu_s']} s, job peak {p['job_peak_mib']} MiB, workers {p['worker_peaks_mib']} MiB, "
                       f"read {p['read_mb']} MB, written {p['written_mb']} MB")

    def simulate(self, sampler) -> int:
        from pipeline.simulate import load_scene, render, write_simulation  # lazy: as run_demo

        write_simulation(render(load_scene("ceiling", self.scene)), self.out / "campaign", overwrite=True)
        gc.collect()
        return folder_bytes(self.out / "campaign")

    def campaign(self, sampler) -> int:
        from pipeline.options import CampaignOptions  # lazy: as run_demo
        from workers.campaign.run import run_campaign  # lazy: as run_demo

        def progress(fraction, step):
            sampler.phase = campaign_phase(fraction, step)

        sampler.phase = "start"  # reading the campaign, starting the local cluster
        mosaic = self.out / "mosaic.zarr"
        run_campaign(self.out / "campaign", mosaic, options=CampaignOptions(fit_chunk=self.fit_chunk),
                     progress=progress, overwrite=True)
        self.record["mosaic"] = mosaic_info(mosaic)
        return folder_bytes(mosaic)

    def export(self, sampler, rti: bool = True) -> int:
        from pipeline.io.export_iiif import export_iiif  # lazy: as run_demo
        from pipeline.io.result import open_result  # lazy: as run_demo

        export_iiif(open_result(self.out / "mosaic.zarr"), self.out / "iiif", viewer=True, rti=rti, overwrite=True)
        self.record["export_rti"] = rti
        return folder_bytes(self.out / "iiif")


def mosaic_info(path: Path) -> dict:
    """The stitched result's size: width, height, megapixels, levels, layers."""
    from pipeline.io.result import open_result  # lazy: loaded when the benchmark runs

    res = open_result(path)
    height, width = res.array("mean").shape[-2:]
    return {"width": int(width), "height": int(height), "mpx": round(width * height / 1e6, 2),
            "levels": int(res.levels("mean")), "layers": list(res.layers)}


def render(record: dict, command: str) -> str:
    """The BENCHMARKS.md section of a run's record."""
    scene = record["scene"]["campaign"]
    rows, cols = scene["tiles"]
    size = scene["tile_size"][0]
    m = record.get("mosaic")
    lines = [f"Command: `{command}` ({record['machine']}). Scene: the demo's `ceiling` campaign, {rows} x {cols} tiles "
             f"of {size}^2 px ({rows * cols * size * size / 1e6:.0f} Mpx of tiles), "
             f"{record['scene']['lights']['count']} lights per tile, {scene['overlap']:.0%} overlap; fit block "
             f"{record['fit_chunk']} px.",
             ""]
    if m:
        lines += [f"Mosaic: {m['width']} x {m['height']} px = **{m['mpx']} Mpx**, {m['levels']} levels, layers "
                  f"{', '.join(m['layers'])}.", ""]
    rows_out = []
    for name in STEPS:
        s = record["steps"].get(name)
        if s is None:
            continue
        for p in s["phases"]:
            rows_out.append([f"{name} / {p['step']}" if p["step"] != name else name, p["wall_s"], p["job_cpu_s"],
                             p["workers_cpu_s"], p["job_peak_mib"], " / ".join(map(str, p["worker_peaks_mib"])) or "-",
                             p["read_mb"], p["written_mb"]])
        cut = "" if s.get("completed", True) else ", **cut short**"
        rows_out.append([f"**{name}** (started {s['started_utc']} UTC, load {s['load_start']} -> {s['load_end']}{cut})",
                         s["wall_s"], "", "", "", "", "", f"on disk: {s['disk_mb']}"])
    lines.append(markdown_table(["step", "wall (s)", "job CPU (s)", "workers CPU (s)", "job peak RSS (MiB)",
                                 "peak RSS per worker process (MiB)", "read (MB)", "written (MB)"], rows_out))
    total = sum(s["wall_s"] for s in record["steps"].values())
    lines += ["", f"Total wall: {total:.0f} s over the steps run. Read / written: every process of the tree's "
              "`rchar` / `wchar` (files, pipes and sockets); on disk: the step's output folder."]
    return "\n".join(lines)


def register(bench_app) -> None:
    @bench_app.command("bigrun")
    def bigrun_cmd(
        out: Path = typer.Option(..., "--out", "-o", help="Folder of the run (campaign, mosaic, export, bigrun.json)."),
        tiles: str = typer.Option("11x12", "--tiles", help="Tile grid, ROWSxCOLS."),
        tile_size: int = typer.Option(1024, "--tile-size", min=32, help="Tile side (px)."),
        lights: int = typer.Option(16, "--lights", min=9, help="Lights (images) per tile."),
        overlap: float = typer.Option(0.15, "--overlap", min=0.05, max=0.5, help="Tile overlap (fraction)."),
        steps: str = typer.Option(",".join(STEPS), "--steps", help="Steps to run, in order, each from its start (the "
                                                                    "campaign reuses the tile fits already done)."),
        rti: bool = typer.Option(True, "--rti/--no-rti", help="Export relight/ and rti.ptm too, as the demo does."),
        write: bool = typer.Option(False, "--write/--no-write", help="Write the section into BENCHMARKS.md."),
    ) -> None:
        """One large demo campaign end to end (simulate, lights + fit + stitch, export), per step measured."""
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # a step stopped by `kill` is still recorded
        names = [s.strip() for s in steps.split(",") if s.strip()]
        unknown = [n for n in names if n not in STEPS]
        if unknown or not names:
            raise typer.BadParameter(f"--steps: {', '.join(map(repr, unknown)) or 'none'} given; name steps of "
                                     f"{', '.join(STEPS)}")
        run = Run(out, tiles, tile_size, lights, overlap)
        for name in names:
            typer.echo(f"{time.strftime('%H:%M:%S', time.gmtime())} {name}")
            fn = getattr(run, name)
            run.step(name, (lambda s: fn(s, rti=rti)) if name == "export" else fn)
        command = (f"tessera bench bigrun --out {out} --tiles {tiles} --tile-size {tile_size} --lights {lights} "
                   f"--overlap {overlap:g}" + ("" if rti else " --no-rti"))
        text = render(run.record, command)
        typer.echo(text)
        if write:
            write_section(SECTION, text)
