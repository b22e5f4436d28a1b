"""`tessera bench peer`: tessera fit against relight-cli on camera-size captures (issue 15).

Sets, made once from the simulator (the ``coins`` scene under the 48-light broncolor dome, sRGB,
with the simulator's noise) and kept in ``--workdir``:

- 48 JPEGs at quality 95 at 2048^2, 4096^2 and 6000x4000 (``--sizes``). The first size is rendered;
  the larger ones are its decoded images mirror-tiled to the size and encoded again at quality 95
  (rendering 48 x 24 Mpx took over half an hour on the shared machine; the decoder and the fit see
  camera-size JPEGs of the same content statistics);
- the same pixels as uncompressed 8-bit TIFFs (decoded from the JPEGs), for the fit without the
  decode: "JPEG fit <= 1.5 x (decode-only + TIFF fit)" shows the decode is paid once;
- at ``--other-size``: 48 zlib-compressed 16-bit linear TIFFs, and 48 DNGs mosaicked from them
  (:func:`pipeline.io.dng.write_dng`).

Each round runs, in turn, in its own process: relight-cli (``-b ptm -p 18``, the field's C++ RTI
builder, ``../shared/peers``; skipped with a note when absent), the decode-only floor (every image
decoded once by :func:`pipeline.io.images.read_image` on two processes, and nothing else; the time
inside the command, its pool already started) and ``tessera fit`` (the whole command), then the
TIFF fit of the same pixels. Reported: medians over the rounds, the medians of the per-round
ratios (the machine is shared: a ratio is measured within one round), seconds per Mpx per image,
peak resident memory of the process tree, its CPU seconds, and where the fit's time goes.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import tifffile
import typer

from pipeline.io.capture import open_capture
from pipeline.io.images import write_image
from pipeline.io.lp import write_lp
from workers.bench.common import TESSERA, median, run_measured, write_section

logger = logging.getLogger(__name__)

SECTION = "peer"
SHARED = Path(os.environ.get("TESSERA_SHARED", Path(__file__).resolve().parents[3] / "shared"))
PEER = SHARED / "peers" / "relight-cli" / "relight-cli"
N_LIGHTS = 48


# --------------------------------------------------------------------------------------------
# sets


def _simulate(path: Path, height: int, width: int, *, fmt: str, bit_depth: int, encoding: str) -> Path:
    from pipeline.simulate import load_scene, render, write_simulation  # lazy: ~0.3 s at the command line's start

    if (path / "lights.lp").exists():
        return path
    scene = load_scene("coins", {"size": [height, width], "encoding": encoding, "bit_depth": bit_depth,
                                 "format": fmt, "lights": {"kind": "dome", "dome": "broncolor-48"}, "seed": 5})
    t0 = time.perf_counter()
    write_simulation(render(scene, lazy=True), path, overwrite=True)
    shutil.rmtree(path / "truth", ignore_errors=True)  # not needed here; relight-cli reads the folder
    logger.info("simulated %s (%dx%d %s) in %.0f s", path, width, height, fmt, time.perf_counter() - t0)
    return path


def _converted(src: Path, dst: Path, write) -> Path:
    """``dst``: every image of ``src`` decoded once and written by ``write(path_stem, image)``."""

    if (dst / "lights.lp").exists():
        return dst
    cs = open_capture(src, decode=False)
    tmp = dst.with_name(dst.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    names = [write(tmp / Path(f).stem, cs.read(i)) for i, f in enumerate(cs.files)]
    write_lp(tmp / "lights.lp", names, cs.lights)
    if (src / "capture.json").exists():
        shutil.copy(src / "capture.json", tmp / "capture.json")
    tmp.rename(dst)
    return dst


def _write_tiff(stem: Path, img: np.ndarray) -> str:
    tifffile.imwrite(stem.with_suffix(".tif"), img, photometric="rgb")  # uncompressed: row-mapped
    return stem.name + ".tif"


def _mirror_tiled_jpeg(h: int, w: int):
    def write(stem: Path, img: np.ndarray) -> str:
        reps = (-(-h // img.shape[0]), -(-w // img.shape[1]))
        tiled = np.pad(img, ((0, reps[0] * img.shape[0] - img.shape[0]), (0, reps[1] * img.shape[1] - img.shape[1]),
                             (0, 0)), mode="symmetric")[:h, :w]
        write_image(stem.with_suffix(".jpg"), np.ascontiguousarray(tiled), quality=95)
        return stem.name + ".jpg"

    return write


def _write_dng(stem: Path, img: np.ndarray) -> str:
    from pipeline.io.dng import WHITE_LEVEL, write_dng  # lazy: +5 ms at the command line's start; the raw set only

    h, w = img.shape[0] // 2 * 2, img.shape[1] // 2 * 2
    levels = (img[:h, :w].astype(np.uint32) * WHITE_LEVEL // 65535).astype(np.uint16)
    write_dng(stem.with_suffix(".dng"), levels)
    return stem.name + ".dng"


def make_sets(workdir: Path, sizes: list[tuple[int, int]], other: int, twins: bool = True) -> list[dict]:
    """The benchmark's sets (made once): JPEG at each size with its TIFF twin, 16-bit TIFF and raw."""
    sets = []
    first = None
    for h, w in sizes:
        if first is None:
            jpeg = first = _simulate(workdir / f"jpeg-{w}x{h}", h, w, fmt="jpeg", bit_depth=8, encoding="srgb")
        else:
            jpeg = _converted(first, workdir / f"jpeg-{w}x{h}", _mirror_tiled_jpeg(h, w))
        twin = _converted(jpeg, workdir / f"jpeg-{w}x{h}-as-tiff", _write_tiff) if jpeg is first or twins else None
        sets.append({"name": f"JPEG q95 {w}x{h}", "path": jpeg, "twin": twin, "h": h, "w": w, "kind": "jpeg"})
    t16 = _simulate(workdir / f"tiff16-{other}", other, other, fmt="tiff", bit_depth=16, encoding="linear")
    sets.append({"name": f"TIFF 16-bit zlib {other}x{other}", "path": t16, "h": other, "w": other, "kind": "tiff16"})
    raw = _converted(t16, workdir / f"dng-{other}", _write_dng)
    sets.append({"name": f"raw (DNG) {other}x{other}", "path": raw, "h": other // 2 * 2, "w": other // 2 * 2,
                 "kind": "raw"})
    return sets


# --------------------------------------------------------------------------------------------
# the commands


def _decode_all(folder: str) -> dict:
    """Decode every image of a capture once on two processes; only the decoding is timed."""
    import multiprocessing  # lazy: +5 ms at the command line's start; the decode-only floor only


    cs = open_capture(folder, decode=False)
    with multiprocessing.get_context("fork").Pool(2) as pool:
        pool.map(_touch, range(2))  # the pool is up before the clock starts
        t0 = time.perf_counter()
        pixels = sum(pool.map(_decode_one, [(cs, i) for i in range(len(cs))], chunksize=1))
        seconds = time.perf_counter() - t0
    return {"decode_s": seconds, "pixels": pixels}


def _touch(_):
    return 0


def _decode_one(args) -> int:
    cs, i = args
    return int(np.prod(cs.read(i).shape[:2]))


def _relight(capture: Path, out: Path) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    return run_measured([str(PEER), "-b", "ptm", "-p", "18", str(capture), str(out)])


def _tessera_fit(capture: Path, out: Path) -> dict:
    import zarr  # lazy: ~0.17 s at the command line's start

    res = run_measured([*TESSERA, "fit", str(capture), "--out", str(out), "--overwrite",
                        "--basis", "ptm"])  # the peer's basis
    res["profile"] = dict(zarr.open_group(str(out), mode="r").attrs["profile"])
    return res


def _floor(capture: Path) -> dict:
    res = run_measured([sys.executable, "-m", "workers.bench.peer", "decode", str(capture)])
    res.update(json.loads(res["stdout"].strip().splitlines()[-1]))
    return res


def bench_set(spec: dict, workdir: Path, rounds: int, peer: bool) -> dict:
    """Alternate the commands on one set for ``rounds`` rounds; return every measurement."""
    runs: dict[str, list[dict]] = {"relight": [], "floor": [], "fit": [], "twin": []}
    for r in range(rounds):
        if peer and spec["kind"] == "jpeg":  # relight-cli reads neither 16-bit TIFFs nor camera raw
            runs["relight"].append(_relight(spec["path"], workdir / "out-relight"))
        runs["floor"].append(_floor(spec["path"]))
        runs["fit"].append(_tessera_fit(spec["path"], workdir / "out-fit.zarr"))
        if spec.get("twin") is not None:
            runs["twin"].append(_tessera_fit(spec["twin"], workdir / "out-twin.zarr"))
        for k, v in runs.items():
            if v:
                logger.info("%s round %d %s: %.2f s", spec["name"], r + 1, k,
                            v[-1].get("wall") if k != "floor" else v[-1]["decode_s"])
        for v in runs.values():
            for rec in v:
                rec.pop("stdout", None)
    return runs


# --------------------------------------------------------------------------------------------
# the report


def summarise(spec: dict, runs: dict) -> dict:
    fit = [r["wall"] for r in runs["fit"]]
    floor = [r["decode_s"] for r in runs["floor"]]
    relight = [r["wall"] for r in runs["relight"]]
    twin = [r["wall"] for r in runs["twin"]]
    mpx = spec["h"] * spec["w"] / 1e6
    fit_s = median(fit)
    out = {"set": spec["name"], "mpx": mpx, "fit_s": fit_s, "floor_s": median(floor),
           "relight_s": median(relight), "twin_s": median(twin), "s_per_mpx_image": fit_s / (mpx * N_LIGHTS),
           "fit_peak_gb": max(r["peak"] for r in runs["fit"]) / 1e9,
           "relight_peak_gb": max(r["peak"] for r in runs["relight"]) / 1e9 if relight else None,
           "fit_cpu": median([r["cpu"] for r in runs["fit"]]),
           "relight_cpu": median([r["cpu"] for r in runs["relight"]]),
           "rounds": len(fit)}
    if relight:
        out["speedup"] = median([a / b for a, b in zip(relight, fit)])
        out["speedup_cpu"] = median([a["cpu"] / b["cpu"] for a, b in zip(runs["relight"], runs["fit"])])
        out["pairs"] = [f"{a:.1f} / {b:.1f}" for a, b in zip(relight, fit)]
    if twin:
        out["fit_over_floor_twin"] = median([f / (d + t) for f, d, t in zip(fit, floor, twin)])
    prof = [r["profile"] for r in runs["fit"]]
    out["profile"] = {k: median([p.get(k) for p in prof]) for k in
                      ("setup", "cluster_wait", "ingest", "task_decode", "task_stack_write", "scale", "fit", "task_read", "task_fit",
                       "task_write", "classes", "total")}
    return out


def _fmt(v, spec=".3g") -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return format(v, spec) if isinstance(v, float) else str(v)


def targets(rows: list[dict]) -> list[str]:
    """Issue 15's targets, each stated as met or not from this run's rows."""
    jpeg = {(round(r["mpx"], 1)): r for r in rows if r["set"].startswith("JPEG")}
    out = []

    def line(text: str, value, goal: float, above: bool) -> None:
        if value is None or not np.isfinite(value):
            out.append(f"- {text}: not measured in this run.")
            return
        met = value >= goal if above else value <= goal
        out.append(f"- {text}: **{value:.2f}x** ({'met' if met else 'not met'}; target {'>=' if above else '<='} "
                   f"{goal:g}x).")

    for r in jpeg.values():
        goal = 2.0 if r["mpx"] < 8 else 3.0
        line(f"relight-cli / tessera fit, {r['set']} (wall; CPU-s {_fmt(r.get('speedup_cpu'), '.2f')}x)",
             r.get("speedup"), goal, True)
    if len(jpeg) > 1:
        small, big = jpeg[min(jpeg)], jpeg[max(jpeg)]
        line(f"time per pixel, {big['set']} / {small['set']}", big["s_per_mpx_image"] / small["s_per_mpx_image"],
             1.2, False)
        line(f"peak memory, {big['set']} / {small['set']}", big["fit_peak_gb"] / small["fit_peak_gb"], 1.5, False)
    for r in jpeg.values():
        if r.get("fit_over_floor_twin") is not None:
            line(f"JPEG fit / (decode-only + TIFF fit of the same pixels), {r['set']}", r["fit_over_floor_twin"],
                 1.5, False)
    return out


def render_markdown(rows: list[dict], machine: dict, command: str, peer_note: str | None) -> str:
    lines = [f"## {SECTION}", "",
             f"Command: `{command}` (finished {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}).", "",
             f"Machine (same run): {machine['cores']} cores, load average {machine['load_start'][0]:.1f} at the "
             f"start and {machine['load_end'][0]:.1f} at the end (the machine is shared with other sessions). "
             f"{rows[0]['rounds'] if rows else 0} round(s); in each, the commands run in turn: relight-cli, "
             "decode-only, tessera fit, tessera fit of the same pixels as uncompressed TIFFs. Times are medians; "
             "a ratio is the median of the rounds' ratios. Peak memory: the resident set of the command's "
             "process tree (max over rounds); CPU: its user + system seconds (median).", ""]
    if peer_note:
        lines += [peer_note, ""]
    lines += ["Targets (issue 15), from this run:", ""] + targets(rows) + [""]
    lines += ["| set | Mpx | relight-cli s | decode-only s | tessera fit s | relight / tessera | same, CPU-s "
              "| fit / (decode + TIFF fit) | TIFF fit s | s per Mpx per image | fit peak GB | relight peak GB "
              "| fit CPU-s | relight CPU-s |",
              "|" + "---|" * 14]
    for r in rows:
        lines.append("| " + " | ".join([
            r["set"], _fmt(r["mpx"], ".1f"), _fmt(r["relight_s"]), _fmt(r["floor_s"]), _fmt(r["fit_s"]),
            _fmt(r.get("speedup"), ".2f") + ("x" if r.get("speedup") else ""),
            _fmt(r.get("speedup_cpu"), ".2f") + ("x" if r.get("speedup_cpu") else ""),
            _fmt(r.get("fit_over_floor_twin"), ".2f"), _fmt(r["twin_s"]), _fmt(r["s_per_mpx_image"], ".4f"),
            _fmt(r["fit_peak_gb"], ".2f"), _fmt(r["relight_peak_gb"], ".2f"), _fmt(r["fit_cpu"], ".1f"),
            _fmt(r["relight_cpu"], ".1f")]) + " |")
    lines += ["", "Where the fit's time goes (seconds, medians; task sums are seconds inside the tasks, "
                  "summed over both workers):", "",
              "| set | total | setup | waiting for the cluster | decode into the scratch stack (wall, with the wait) "
              "| tasks: decode | tasks: stack write | fit pass (wall) | tasks: read | tasks: fit | tasks: write "
              "| classes |", "|" + "---|" * 12]
    for r in rows:
        p = r["profile"]
        lines.append("| " + " | ".join([r["set"]] + [_fmt(p.get(k), ".2f") for k in (
            "total", "setup", "cluster_wait", "ingest", "task_decode", "task_stack_write", "fit", "task_read", "task_fit",
            "task_write", "classes")]) + " |")
    lines += ["", "relight / tessera per round (s / s): " + "; ".join(
        f"{r['set']}: " + ", ".join(r.get("pairs", [])) for r in rows if r.get("pairs"))]
    return "\n".join(lines) + "\n"


def register(bench_app) -> None:
    """Add this benchmark to the bench group."""

    @bench_app.command("peer")
    def peer_cmd(
        sizes: str = typer.Option("2048x2048,4096x4096,6000x4000", help="JPEG set sizes WxH, comma separated."),
        other_size: int = typer.Option(2048, help="Size of the 16-bit TIFF and raw sets (square)."),
        rounds: int = typer.Option(3, help="Rounds of alternating commands per set; medians reported."),
        workdir: Path = typer.Option(Path("/tmp/tessera-bench-peer"), help="Where the sets and outputs go."),
        write: bool = typer.Option(True, "--write/--no-write", help="Write the table into BENCHMARKS.md."),
        twins: bool = typer.Option(True, "--twins/--no-twins", help="TIFF-twin fits at every JPEG size (else the "
                                                                    "first only)."),
    ) -> None:
        """tessera fit against relight-cli and the decode-only floor on JPEG, 16-bit TIFF and raw sets."""
        logging.getLogger().setLevel(logging.INFO)
        workdir.mkdir(parents=True, exist_ok=True)
        dims = [tuple(int(v) for v in s.lower().split("x"))[::-1] for s in sizes.split(",") if s.strip()]
        peer = PEER.exists() and os.access(PEER, os.X_OK)
        note = None if peer else (f"relight-cli is absent ({PEER}): its columns are skipped. Set it up with "
                                  "`bash ../shared/peers/relight-cli/setup.sh`.")
        note = (note + " " if note else "") + ("relight-cli reads neither 16-bit TIFFs nor camera raw (it finds "
                                               "no image in those sets): they have no peer column.")
        from workers.cluster import default_workers  # lazy: distributed: ~0.3 s at the command line's start

        machine = {"cores": default_workers(), "load_start": os.getloadavg()}
        rows, raw = [], {}
        for spec in make_sets(workdir, dims, other_size, twins):
            runs = bench_set(spec, workdir, rounds, peer)
            raw[spec["name"]] = runs
            rows.append(summarise(spec, runs))
            (workdir / "results.json").write_text(json.dumps({"rows": rows, "runs": raw}, indent=1, default=str))
        machine["load_end"] = os.getloadavg()
        command = "tessera bench peer " + " ".join(sys.argv[3:]) if len(sys.argv) > 3 else "tessera bench peer"
        md = render_markdown(rows, machine, command.strip(), note)
        typer.echo(md)
        if write:

            write_section(SECTION, md.split("\n", 1)[1])


if __name__ == "__main__":  # the decode-only floor, in its own process
    if len(sys.argv) == 3 and sys.argv[1] == "decode":
        print(json.dumps(_decode_all(sys.argv[2])))
    else:
        sys.exit("usage: python -m workers.bench.peer decode CAPTURE_DIR")
