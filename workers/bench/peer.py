"""`tessera bench peer`: tessera fit against relight-cli on camera-size captures (issues 15, 28).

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

Each round runs, in turn and each in its own process, for every basis of ``--bases`` (:data:`workers.bench.peer_report.PAIRS`):
relight-cli in the same basis (the field's C++ RTI builder, ``../shared/peers``; skipped with a
note when absent), then ``tessera fit`` in that basis (the whole command; ``default`` is the
command as users run it, no ``--basis``); then the floor (every image decoded once by
:func:`pipeline.io.images.read_image` on two processes, then each basis's matrix products over the
image's pixels: :mod:`workers.bench.peer_report`), then the TIFF fit of the same pixels (default
basis). Reported (:mod:`workers.bench.peer_report`): medians over the rounds, the medians of the
per-round ratios (the machine is shared: a ratio is measured within one round), wall, CPU seconds
and peak resident memory of each command's whole process tree, and where the default fit's time
goes.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import tifffile
import typer

from pipeline.io.capture import open_capture
from pipeline.io.images import write_image
from pipeline.io.lp import write_lp
from pipeline.io.atomic import atomic_dir
from workers.bench import peer_report
from workers.bench.common import TESSERA, run_measured, write_section
from workers.bench.peer_report import PAIRS, SECTION, default_basis, fit_basis

logger = logging.getLogger(__name__)

SHARED = Path(os.environ.get("TESSERA_SHARED", Path(__file__).resolve().parents[3] / "shared"))
PEER = SHARED / "peers" / "relight-cli" / "relight-cli"


# --------------------------------------------------------------------------------------------
# sets


def _simulate(path: Path, height: int, width: int, *, fmt: str, bit_depth: int, encoding: str) -> Path:
    from pipeline.simulate import load_scene, render, write_simulation  # lazy: pipeline.simulate, loaded when _simulate() runs, not at every command's start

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
    with atomic_dir(dst) as tmp:
        names = [write(tmp / Path(f).stem, cs.read(i)) for i, f in enumerate(cs.files)]
        write_lp(tmp / "lights.lp", names, cs.lights)
        if (src / "capture.json").exists():
            shutil.copy(src / "capture.json", tmp / "capture.json")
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
    from pipeline.io.dng import WHITE_LEVEL, write_dng  # lazy: pipeline.io.dng, loaded when _write_dng() runs, not at every command's start

    h, w = img.shape[0] // 2 * 2, img.shape[1] // 2 * 2
    levels = (img[:h, :w].astype(np.uint32) * WHITE_LEVEL // 65535).astype(np.uint16)
    write_dng(stem.with_suffix(".dng"), levels)
    return stem.name + ".dng"


def make_sets(workdir: Path, sizes: list[tuple[int, int]], other: int, twins: str = "all") -> list[dict]:
    """The benchmark's sets (made once): JPEG at each size with its TIFF twin (``twins``: at every
    size, the first only, or none), 16-bit TIFF and raw at ``other`` (none when 0)."""
    sets = []
    first = None
    for h, w in sizes:
        if first is None:
            jpeg = first = _simulate(workdir / f"jpeg-{w}x{h}", h, w, fmt="jpeg", bit_depth=8, encoding="srgb")
        else:
            jpeg = _converted(first, workdir / f"jpeg-{w}x{h}", _mirror_tiled_jpeg(h, w))
        with_twin = twins == "all" or (twins == "first" and jpeg is first)
        twin = _converted(jpeg, workdir / f"jpeg-{w}x{h}-as-tiff", _write_tiff) if with_twin else None
        sets.append({"name": f"JPEG q95 {w}x{h}", "path": jpeg, "twin": twin, "h": h, "w": w, "kind": "jpeg"})
    if not other:
        return sets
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
    import multiprocessing  # lazy: multiprocessing, loaded when _decode_all() runs, not at every command's start

    cs = open_capture(folder, decode=False)
    with multiprocessing.get_context("fork").Pool(2) as pool:
        pool.map(_touch, range(2))  # the pool is up before the clock starts
        t0 = time.perf_counter()
        pixels = sum(pool.map(_decode_one, [(cs, i) for i in range(len(cs))], chunksize=1))
        seconds = time.perf_counter() - t0
    return {"decode_s": seconds, "pixels": pixels, "lights": len(cs), "channels": cs.channels}


def _touch(_):
    return 0


def _decode_one(args) -> int:
    cs, i = args
    return int(np.prod(cs.read(i).shape[:2]))


def peer_missing(peer: Path | None = None) -> str | None:
    """Why relight-cli cannot be run (absent, not executable, its libraries missing), or None."""
    peer = peer or PEER
    if not (peer.exists() and os.access(peer, os.X_OK)):
        return "is absent"
    try:  # with no argument it prints its usage and exits 0
        done = subprocess.run([str(peer)], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"does not start ({exc})"
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or [f"exit status {done.returncode}"])[-1]
        return f"does not start ({last[:200]})"
    return None


def _relight(capture: Path, out: Path, basis: str, planes: str) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    return run_measured([str(PEER), "-b", basis, "-p", planes, str(capture), str(out)])


def _tessera_fit(capture: Path, out: Path, args=()) -> dict:
    import zarr  # lazy: zarr, loaded when _tessera_fit() runs, not at every command's start

    res = run_measured([*TESSERA, "fit", str(capture), "--out", str(out), "--overwrite", *args])
    res["profile"] = dict(zarr.open_group(str(out), mode="r").attrs["profile"])
    return res


def _floor(capture: Path, bases: list[str]) -> dict:
    res = run_measured([sys.executable, "-m", "workers.bench.peer", "decode", str(capture), ",".join(bases)])
    res.update(json.loads(res["stdout"].strip().splitlines()[-1]))
    return res


def bench_set(spec: dict, workdir: Path, rounds: int, peer: bool, bases: list[str]) -> dict:
    """Alternate the commands on one set for ``rounds`` rounds; return every measurement."""
    bases = bases if spec["kind"] == "jpeg" else ["default"]  # the other sets: what users run
    runs: dict[str, list[dict]] = {"floor": [], "twin": []}
    for r in range(rounds):
        for name in bases:
            args, (pb, pp) = PAIRS[name]
            if peer and spec["kind"] == "jpeg":  # relight-cli reads neither 16-bit TIFFs nor camera raw
                runs.setdefault(f"relight:{name}", []).append(_relight(spec["path"], workdir / "out-relight", pb, pp))
            runs.setdefault(f"fit:{name}", []).append(_tessera_fit(spec["path"], workdir / "out-fit.zarr", args))
        runs["floor"].append(_floor(spec["path"], [fit_basis(b) for b in bases]))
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


def register(bench_app) -> None:
    """Add this benchmark to the bench group."""

    @bench_app.command("peer")
    def peer_cmd(
        sizes: str = typer.Option("2048x2048,4096x4096,6000x4000", help="JPEG set sizes WxH, comma separated."),
        bases: str = typer.Option("default,ptm,hsh3", help=f"Bases fitted against relight-cli's same basis, comma "
                                  f"separated, of {', '.join(PAIRS)} (default: `tessera fit` with no --basis)."),
        other_size: int = typer.Option(2048, help="Size of the 16-bit TIFF and raw sets (square); 0: none."),
        rounds: int = typer.Option(3, help="Rounds of alternating commands per set; medians reported."),
        workdir: Path = typer.Option(Path("/tmp/tessera-bench-peer"), help="Where the sets and outputs go."),
        write: bool = typer.Option(True, "--write/--no-write", help="Write the table into BENCHMARKS.md."),
        twins: str = typer.Option("all", help="TIFF-twin fits: at every JPEG size (all), the first only (first), "
                                   "or none."),
    ) -> None:
        """tessera fit against relight-cli and the floor on JPEG, 16-bit TIFF and raw sets."""
        from workers.runtime.cluster import default_workers  # lazy: workers.runtime.cluster, loaded when peer_cmd() runs, not at every command's start

        logging.getLogger().setLevel(logging.INFO)
        names = [b.strip() for b in bases.split(",") if b.strip()]
        unknown = [b for b in names if b not in PAIRS]
        if unknown or not names:
            raise typer.BadParameter(f"{','.join(unknown) or bases!r}: choose among {', '.join(PAIRS)}",
                                     param_hint="--bases")
        if twins not in ("all", "first", "none"):
            raise typer.BadParameter(f"{twins!r}: choose all, first or none", param_hint="--twins")
        workdir.mkdir(parents=True, exist_ok=True)
        dims = [tuple(int(v) for v in s.lower().split("x"))[::-1] for s in sizes.split(",") if s.strip()]
        why = peer_missing()
        peer = why is None
        note = None if peer else (f"relight-cli {why} ({PEER}): its columns are skipped. Set it up with "
                                  "`bash ../shared/peers/relight-cli/setup.sh`.")
        if note:
            logger.warning(note)
        if other_size:
            note = (note + " " if note else "") + ("relight-cli reads neither 16-bit TIFFs nor camera raw (it "
                                                   "finds no image in those sets): they have no peer column.")
        machine = {"cores": default_workers(), "load_start": os.getloadavg()}
        rows, raw = [], {}
        for spec in make_sets(workdir, dims, other_size, twins):
            runs = bench_set(spec, workdir, rounds, peer, names)
            raw[spec["name"]] = runs
            rows += peer_report.summarise(spec, runs)
            (workdir / "results.json").write_text(json.dumps({"rows": rows, "runs": raw}, indent=1, default=str))
        machine["load_end"] = os.getloadavg()
        command = "tessera bench peer " + " ".join(sys.argv[3:]) if len(sys.argv) > 3 else "tessera bench peer"
        md = peer_report.render_markdown(rows, machine, command.strip(), note, default_basis())
        typer.echo(md)
        if write:
            write_section(SECTION, md.split("\n", 1)[1])


if __name__ == "__main__":  # the floor, in its own process
    if len(sys.argv) == 4 and sys.argv[1] == "decode":
        done = _decode_all(sys.argv[2])
        done["arith_s"] = {b: peer_report.arithmetic_floor(b, done["lights"], done["channels"], done["pixels"] // done["lights"])
                           for b in sys.argv[3].split(",")}
        print(json.dumps(done))
    else:
        sys.exit("usage: python -m workers.bench.peer decode CAPTURE_DIR BASIS[,BASIS...]")
