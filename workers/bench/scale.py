"""`tessera bench scale`: how the chunked fit scales with the image, against the machine's limits.

For each size (default 1024^2, 2048^2, 4096^2) a set of 48 uncompressed 16-bit RGB TIFFs is made
(a smooth Lambertian relief with a little gloss and noise), then, in the same run:

- machine limits: memory bandwidth (a large numpy copy), the disk read rate of the set with the
  page cache dropped for its files (``posix_fadvise(DONTNEED)``), and the time to just read the TIFFs;
- the plain in-memory numpy reference, in its own process: read all images, luminance, one
  pseudo-inverse product for the PTM, G2;
- ``tessera ingest`` and ``tessera fit`` (on the TIFFs, and on the ingested store), each in its own
  process; wall time and peak memory (resident set of the process tree, sampled every 50 ms);
- where the time goes: the fit's own per-phase and per-task (read / fit / write) timings.

Every measured command is run ``--repeats`` times and the median is reported.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import sys
import time
from pathlib import Path

import typer

from workers.bench.common import TESSERA, disk_read_rate, median, memory_bandwidth, run_measured, write_section
from workers.bench.scale_reference import make_set, tiff_read_time

logger = logging.getLogger(__name__)

SECTION = "## scale (issue 5)"


# --------------------------------------------------------------------------------------------
# the benchmark


def paired_ratio(fits: list[dict], refs: list[dict]) -> float:
    """The median over alternating (reference, fit) pairs of fit wall / reference wall: each pair
    saw the same spell of the shared machine (not the ratio of the medians)."""
    return median(f["wall"] / r["wall"] for f, r in zip(fits, refs))


def bench_size(size: int, workdir: Path, *, n_lights: int, repeats: int, chunk: int, out_json: dict,
               fit_repeats: int = 1, extras: bool = True) -> dict:
    cap = make_set(workdir / f"set{size}", size, n_lights)
    files = sorted(cap.glob("*.tif"))
    nbytes = sum(f.stat().st_size for f in files)
    row: dict = {"size": size, "lights": n_lights, "bytes": nbytes}
    row["disk_MBps"] = disk_read_rate(files)
    row["tiff_read_s"] = median(tiff_read_time(files) for _ in range(max(1, repeats)))
    py = sys.executable
    tessera = TESSERA

    need = nbytes * (1 + 2 * 4 / 6) * 1.2
    import psutil  # lazy: psutil, loaded when bench_size() runs

    fit_out = workdir / f"fit{size}.zarr"
    fit_cmd = tessera + ["fit", str(cap), "--out", str(fit_out), "--chunk", str(chunk), "--overwrite"]
    ref_cmd = [py, "-m", "workers.bench.scale_reference", "reference", str(cap)]
    with_ref = psutil.virtual_memory().available > need + 4e9
    refs, fits = [], []
    # the reference and the fit alternate, so that both see the same slow and fast spells of
    # the shared machine; the ratio reported is the median of the pairs' ratios
    for _ in range(max(repeats, fit_repeats) if with_ref else fit_repeats):
        if with_ref:
            refs.append(run_measured(ref_cmd))
        shutil.rmtree(fit_out, ignore_errors=True)
        fits.append(run_measured(fit_cmd))
    if with_ref:
        row["ref_s"] = median(r["wall"] for r in refs)
        row["ref_peak"] = median(r["peak"] for r in refs)
        row["ref_steps"] = json.loads(refs[-1]["stdout"].strip().splitlines()[-1])
        row["fit_ref_ratio"] = paired_ratio(fits, refs)
        row["pairs"] = [[round(r["wall"], 3), round(f["wall"], 3)] for r, f in zip(refs, fits)]
    else:
        row["ref_s"] = None
        row["ref_note"] = f"skipped: needs ~{need / 1e9:.1f} GB free"
    row["fit_s"] = median(r["wall"] for r in fits)
    row["fit_peak"] = median(r["peak"] for r in fits)
    mach_out = workdir / f"mach{size}.zarr"
    if extras:
        runs = [run_measured([py, "-m", "workers.bench.scale_reference", "machinery", str(cap), str(mach_out), str(chunk)])
                for _ in range(fit_repeats)]
        row["mach_s"] = median(r["wall"] for r in runs)
        row["mach_peak"] = median(r["peak"] for r in runs)
    try:
        import zarr  # lazy: zarr, loaded when bench_size() runs

        row["fit_profile"] = dict(zarr.open_group(str(fit_out), mode="r").attrs.get("profile", {}))
    except Exception as exc:  # the profile is a nice-to-have
        row["fit_profile"] = {"error": str(exc)}
    ing_out = workdir / f"ingest{size}.zarr"
    runs = []
    for _ in range(fit_repeats):
        shutil.rmtree(ing_out, ignore_errors=True)
        shutil.rmtree(ing_out.with_name(ing_out.name + ".partial"), ignore_errors=True)
        runs.append(run_measured(tessera + ["ingest", str(cap), "--out", str(ing_out), "--chunk", str(chunk)]))
    row["ingest_s"] = median(r["wall"] for r in runs)
    row["ingest_peak"] = median(r["peak"] for r in runs)
    row["ingest_bytes"] = sum(p.stat().st_size for p in ing_out.rglob("*") if p.is_file())
    fit2 = workdir / f"fitz{size}.zarr"
    if extras:  # once: the fit itself is measured above
        shutil.rmtree(fit2, ignore_errors=True)
        r = run_measured(tessera + ["fit", str(ing_out), "--out", str(fit2), "--overwrite"])
        row["fitz_s"], row["fitz_peak"] = r["wall"], r["peak"]
    for p in (fit2, ing_out, mach_out):  # keep the disk free for the next size
        shutil.rmtree(p, ignore_errors=True)
    out_json[str(size)] = row
    logger.info("size %d: %s", size, {k: v for k, v in row.items() if k not in ("fit_profile", "ref_steps")})
    return row


def bench_codecs(size: int, workdir: Path, chunk: int) -> list[dict]:
    """Ingest wall time and stored size per codec (same set, same run)."""
    cap = workdir / f"set{size}"
    tessera = TESSERA
    rows = []
    for codec in ("none", "lz4", "zstd"):
        for shard in (False, True):
            out = workdir / f"codec-{codec}-{int(shard)}.zarr"
            shutil.rmtree(out, ignore_errors=True)
            r = run_measured(tessera + ["ingest", str(cap), "--out", str(out), "--chunk", str(chunk), "--codec", codec]
                             + (["--shard"] if shard else []))
            files = [p for p in out.rglob("*") if p.is_file()]
            rows.append({"codec": codec, "shard": shard, "wall": r["wall"], "peak": r["peak"],
                         "bytes": sum(p.stat().st_size for p in files), "files": len(files)})
            shutil.rmtree(out, ignore_errors=True)
    return rows


def _fmt_s(v) -> str:
    return "-" if v is None else f"{v:.2f}"


def _fmt_gb(v) -> str:
    return "-" if not v else f"{v / 1e9:.2f}"


def render_markdown(results: dict, codecs: list[dict], machine: dict, command: str) -> str:
    cores = machine["cores"]
    lines = [SECTION, "", f"Command: `{command}` (finished {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}).",
             "", f"Machine (same run): {cores} cores, memory copy bandwidth {machine['mem_GBps']:.1f} GB/s "
             f"(read + write), {machine['mem_total'] / 1e9:.0f} GB RAM, load average "
             f"{machine.get('load_avg_start', (0,))[0]:.1f} at the start and {machine.get('load_avg_end', (0,))[0]:.1f} "
             "at the end (the machine is shared). Sets: 48 uncompressed 16-bit RGB TIFFs "
             f"(synthetic relief); the reference and `tessera fit` alternate, "
             f"{max(machine.get('repeats', 1), machine.get('fit_repeats', 1))} pairs (medians; fit / ref is the median "
             f"of the pairs' ratios); TIFF read: median of {machine.get('repeats', 1)} runs; the rest "
             f"{machine.get('fit_repeats', 1)} run(s) each. The reference is the plain in-memory numpy fit "
             "(read all images, luminance, one pseudo-inverse product, G2) in its own process; "
             "`tessera fit` is the whole command (interpreter start, local dask cluster of "
             f"{cores} worker processes, luminance pass, blockwise fit, result write, classes).", "",
             "| size | set GB | disk read (cold) MB/s | read TIFFs s | reference s | fit s | fit / ref | "
             "fit MP/s/core | fit peak GB | ref peak GB | chunked ref-kernel s | chunked / ref | "
             "chunked peak GB | ingest s | ingest peak GB | fit from store s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for key in sorted(results, key=int):
        r = results[key]
        mp = r["size"] ** 2 / 1e6
        ratio = (f"{r.get('fit_ref_ratio', r['fit_s'] / (r['ref_s'] or 1)):.2f}" if r.get("ref_s")
                 else r.get("ref_note", "-"))
        mratio = f"{r['mach_s'] / r['ref_s']:.2f}" if r.get("ref_s") and r.get("mach_s") else "-"
        lines.append(
            f"| {r['size']}^2 | {r['bytes'] / 1e9:.2f} | {r['disk_MBps']:.0f} | {r['tiff_read_s']:.2f} | "
            f"{_fmt_s(r.get('ref_s'))} | {r['fit_s']:.2f} | {ratio} | {mp / r['fit_s'] / cores:.3g} | "
            f"{r['fit_peak'] / 1e9:.2f} | {_fmt_gb(r.get('ref_peak'))} | {_fmt_s(r.get('mach_s'))} | {mratio} | "
            f"{_fmt_gb(r.get('mach_peak'))} | {r['ingest_s']:.2f} | "
            f"{r['ingest_peak'] / 1e9:.2f} | {_fmt_s(r.get('fitz_s'))} |")
    sizes = sorted(results, key=int)
    if len(sizes) >= 2:
        lo, hi = results[sizes[0]], results[sizes[-1]]
        lines += ["", f"Peak memory of `tessera fit`, {hi['size']}^2 / {lo['size']}^2: "
                      f"**{hi['fit_peak'] / lo['fit_peak']:.2f}x** (target <= 1.5x)."]
    if "2048" in results and results["2048"].get("ref_s"):
        r = results["2048"]
        ratio = r.get("fit_ref_ratio", r["fit_s"] / r["ref_s"])
        pairs = ", ".join(f"{a:.2f} / {b:.2f}" for a, b in r.get("pairs", []))
        lines += [f"`tessera fit` / reference at 2048^2: **{ratio:.2f}x** (target <= 2x; median of the pairs' "
                  f"ratios; reference / fit seconds of each pair: {pairs})."]
        if r.get("mach_s"):
            lines += [f"The same chunked run with the reference's arithmetic as the block kernel: "
                      f"**{r['mach_s'] / r['ref_s']:.2f}x**."]
    lines += ["", "Where the time goes (`tessera fit`, seconds; per-task sums are CPU-seconds over all workers):", "",
              "| size | open input | cluster start + luminance pass (overlapped) | fit pass | classes | tasks: read | "
              "tasks: fit | tasks: write | "
              "reference: read / luminance / pinv / G2 |", "|---|---|---|---|---|---|---|---|---|"]
    for key in sizes:
        r = results[key]
        p = r.get("fit_profile", {})
        ref = r.get("ref_steps") or {}
        refs = " / ".join(f"{ref.get(k, 0):.2f}" for k in ("read", "luminance", "pinv_product", "g2")) if ref else "-"
        lines.append(f"| {r['size']}^2 | {p.get('setup', 0):.2f} | {p.get('scale', 0):.2f} | {p.get('fit', 0):.2f} | "
                     f"{p.get('classes', 0):.2f} | {p.get('task_read', 0):.2f} | {p.get('task_fit', 0):.2f} | "
                     f"{p.get('task_write', 0):.2f} | {refs} |")
    if codecs:
        lines += ["", f"Ingest codecs ({codecs[0].get('size', '')}^2 set, blosc with byte shuffle; one run each):", "",
                  "| codec | shard per band | wall s | stored GB | ratio | files |", "|---|---|---|---|---|---|"]
        raw = next(c["bytes"] for c in codecs if c["codec"] == "none")
        for c in codecs:
            lines.append(f"| {c['codec']} | {'yes' if c['shard'] else 'no'} | {c['wall']:.2f} | {c['bytes'] / 1e9:.2f} | "
                         f"{raw / c['bytes']:.2f} | {c['files']} |")
    return "\n".join(lines) + "\n"


def register(bench_app) -> None:
    """Add this benchmark to the bench group."""
    @bench_app.command("scale")
    def scale_cmd(
        sizes: str = typer.Option("1024,2048,4096", help="Image sizes (pixels, square), comma separated."),
        lights: int = typer.Option(48, help="Images per set."),
        repeats: int = typer.Option(3, help="Runs of the reference (each followed by a tessera fit) and of the "
                                                "TIFF read; medians reported."),
        fit_repeats: int = typer.Option(1, help="Runs of tessera fit / ingest and the chunked reference-kernel run."),
        extras_max: int = typer.Option(2048, help="Largest size that also gets the chunked reference-kernel run "
                                                  "and the fit from the ingested store."),
        codec_size: int = typer.Option(1024, help="Size of the set the ingest codecs are compared on."),
        chunk: int = typer.Option(512, help="Spatial chunk of the fit and the ingest."),
        workdir: Path = typer.Option(Path("/tmp/tessera-bench-scale"), help="Where the sets and outputs go."),
        codecs: bool = typer.Option(True, "--codecs/--no-codecs", help="Also compare ingest codecs (2048^2)."),
        write: bool = typer.Option(True, "--write/--no-write", help="Write the table into BENCHMARKS.md."),
    ) -> None:
        """Wall time and peak memory of ingest and fit for growing images, against a numpy reference."""
        import psutil  # lazy: psutil, loaded when scale_cmd() runs

        logging.getLogger().setLevel(logging.INFO)
        workdir.mkdir(parents=True, exist_ok=True)
        size_list = [int(s) for s in sizes.split(",") if s.strip()]
        from workers.runtime.cluster import default_workers  # lazy: workers.runtime.cluster, loaded when scale_cmd() runs

        machine = {"cores": default_workers(), "mem_GBps": memory_bandwidth(),
                   "mem_total": psutil.virtual_memory().total, "repeats": repeats, "fit_repeats": fit_repeats,
                   "load_avg_start": os.getloadavg()}
        results: dict = {}
        for size in size_list:
            bench_size(size, workdir, n_lights=lights, repeats=repeats, chunk=chunk, out_json=results,
                       fit_repeats=fit_repeats, extras=size <= extras_max)
            (workdir / "results.json").write_text(json.dumps({"machine": machine, "results": results}, indent=1))
        codec_rows = []
        if codecs:
            csize = codec_size if codec_size in size_list else size_list[0]
            codec_rows = [{**c, "size": csize} for c in bench_codecs(csize, workdir, chunk)]
        machine["load_avg_end"] = os.getloadavg()
        command = "tessera bench scale " + " ".join(sys.argv[3:]) if len(sys.argv) > 3 else "tessera bench scale"
        md = render_markdown(results, codec_rows, machine, command.strip())
        (workdir / "results.json").write_text(json.dumps({"machine": machine, "results": results,
                                                          "codecs": codec_rows}, indent=1))
        typer.echo(md)
        if write:
            write_section("scale", md.split("\n", 1)[1] if md.startswith(SECTION) else md)
