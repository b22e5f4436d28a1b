"""``tessera bench accuracy --raw``: what each raw demosaic costs in decode time and gives in relit
accuracy (issue 28).

The scene: the simulated ``coins`` under the 48-light broncolor dome plus 8 held-out lights (those
of ``tessera bench accuracy``), linear 16-bit, with sensor noise (the effect raw files carry).
Its images go through a Bayer mosaic into DNGs (:func:`pipeline.io.dng.write_dng`), once per CFA
layout (RGGB, BGGR), with camera RGB = linear sRGB and an as-shot white of (0.5, 1, 0.7): the red
and blue sites hold half and 0.7 of their light, as a camera's do under a warm lamp, and the set's
one white balance (the first file's) gives them back.

Per layout and demosaic (:data:`pipeline.io.raw.DEMOSAICS`; ``ahd`` is LibRaw's own development,
the path before issue 28): the developed images' PSNR against the rendered ones, and the fit of the 48 (the
command's default basis, ``rbf``, and ``ptm``) relit at the held-out lights against their renders,
with the difference to AHD. Decode time: every image of a 2048^2 set (the scene's images
mirror-tiled) read by :func:`pipeline.io.images.read_image` in this process, the demosaics in turn
within each round; medians of the rounds, and the median of the rounds' ratios to AHD.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from pipeline.fit import FitOptions, fit_stack
from pipeline.io.dng import SRGB_CAMERA, WHITE_LEVEL, write_dng
from pipeline.io.images import read_image
from pipeline.io.raw import DEMOSAICS, RawSettings, camera_white_balance
from pipeline.quality import psnr
from pipeline.render import RenderParams, relight
from workers.bench.common import held_out_lights, machine_line, markdown_table, median

log = logging.getLogger(__name__)

LAYOUTS = ("RGGB", "BGGR")
BASES = ("rbf", "ptm")
AS_SHOT = (0.5, 1.0, 0.7)
TOLERANCE_DB = 0.1  # issue 28: relit within 0.1 dB of the AHD path


def render_scene(size: int, seed: int):
    """The dome scene at ``size``^2: 48 dome lights then 8 held-out ones."""
    from pipeline.simulate import load_scene, render  # lazy: pipeline.simulate, loaded when render_scene() runs, not at every command's start
    from pipeline.simulate.lights import dome_lights  # lazy: as above

    dirs = np.concatenate([dome_lights("broncolor-48"), held_out_lights()])
    scene = load_scene("coins", {"size": [size, size], "seed": seed, "encoding": "linear", "bit_depth": 16,
                                 "lights": {"kind": "list", "directions": dirs.tolist()}, "effects": {"noise": {}}})
    return render(scene)


def write_raw_set(folder: Path, images: np.ndarray, layout: str) -> list[Path]:
    """``images`` (light, row, col, 3) uint16 as DNGs of ``layout``: 14-bit levels, the as-shot white."""
    folder.mkdir(parents=True, exist_ok=True)
    gains = np.asarray(AS_SHOT) * WHITE_LEVEL / 65535.0
    paths = []
    for i, img in enumerate(images):
        levels = np.rint(img.astype(np.float64) * gains).astype(np.uint16)
        paths.append(write_dng(folder / f"img{i:03d}.dng", levels, layout=layout, as_shot_neutral=AS_SHOT,
                               color_matrix=SRGB_CAMERA))
    return paths


def _decode(paths: list[Path], demosaic: str) -> np.ndarray:
    settings = RawSettings(white_balance=camera_white_balance(paths[0]), demosaic=demosaic)
    return np.stack([read_image(p, raw=settings) for p in paths])


def _psnr16(a: np.ndarray, b: np.ndarray) -> float:
    return psnr(float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)), 65535.0)


def relit(stack: np.ndarray, lights: np.ndarray, held: np.ndarray, basis: str) -> np.ndarray:
    """``stack`` fitted in ``basis`` and relit at each ``held`` light: (light, row, col, 3) uint16."""
    from pipeline import rbf  # lazy: pipeline.rbf, loaded when relit() runs, not at every command's start

    layers, info = fit_stack(stack, lights, options=FitOptions(basis=basis, encoding="linear"), return_info=True)
    model = rbf.RBFModel.from_dict(info["basis_model"]) if info.get("basis_model") else None
    params = RenderParams(mode="ptm", basis=basis)
    out = [np.moveaxis(relight(layers, light, params, model=model), 0, -1) * info["scale"] for light in held]
    return np.clip(np.rint(np.stack(out)), 0, 65535).astype(np.uint16)


def accuracy_rows(sim, workdir: Path) -> list[dict]:
    """Per layout and demosaic: the developed and the relit PSNR against the renders."""
    n_fit = 48
    fit_imgs, held_imgs = sim.images[:n_fit], sim.images[n_fit:]
    lights, held = sim.lights[:n_fit], sim.lights[n_fit:]
    rows = []
    for layout in LAYOUTS:
        paths = write_raw_set(workdir / f"accuracy-{layout}", fit_imgs, layout)
        relit_ahd: dict[str, np.ndarray] = {}
        for demosaic in ("ahd",) + tuple(d for d in DEMOSAICS if d != "ahd"):
            stack = _decode(paths, demosaic)
            row = {"layout": layout, "demosaic": demosaic,
                   "developed_psnr": float(np.median([_psnr16(s, t) for s, t in zip(stack, fit_imgs)]))}
            for basis in BASES:
                ren = relit(stack, lights, held, basis)
                row[f"relit_{basis}"] = float(np.mean([_psnr16(r, t) for r, t in zip(ren, held_imgs)]))
                if demosaic == "ahd":
                    relit_ahd[basis] = ren
                row[f"vs_ahd_{basis}"] = float(np.mean([_psnr16(r, a) for r, a in zip(ren, relit_ahd[basis])]))
            log.info("raw %s %s: %s", layout, demosaic, row)
            rows.append(row)
    return rows


def _tiled(img: np.ndarray, size: int) -> np.ndarray:
    reps = -(-size // img.shape[0])
    pad = ((0, reps * img.shape[0] - img.shape[0]), (0, reps * img.shape[1] - img.shape[1]), (0, 0))
    return np.ascontiguousarray(np.pad(img, pad, mode="symmetric")[:size, :size])


def timing_rows(sim, workdir: Path, size: int, images: int, rounds: int) -> dict[str, dict]:
    """Decode seconds per image of a ``size``^2 RGGB set of ``images`` DNGs, per demosaic."""
    big = np.stack([_tiled(img, size) for img in sim.images[:images]])
    paths = write_raw_set(workdir / f"timing-{size}", big, "RGGB")
    del big
    for demosaic in DEMOSAICS:  # compiled (menon) and warm before the clock starts
        read_image(paths[0], raw=RawSettings(demosaic=demosaic))
    wall: dict[str, list[float]] = {d: [] for d in DEMOSAICS}
    cpu: dict[str, list[float]] = {d: [] for d in DEMOSAICS}
    for r in range(rounds):
        for demosaic in DEMOSAICS:
            settings = RawSettings(white_balance=camera_white_balance(paths[0]), demosaic=demosaic)
            t0, c0 = time.perf_counter(), time.process_time()
            for p in paths:
                read_image(p, raw=settings)
            wall[demosaic].append((time.perf_counter() - t0) / len(paths))
            cpu[demosaic].append((time.process_time() - c0) / len(paths))
        log.info("raw timing round %d: %s", r + 1, {d: round(v[-1], 3) for d, v in wall.items()})
    return {d: {"s_per_image": median(wall[d]), "cpu_per_image": median(cpu[d]), "runs": wall[d], "cpu_runs": cpu[d],
                "ahd_over": median([a / b for a, b in zip(wall["ahd"], wall[d])]),
                "ahd_over_cpu": median([a / b for a, b in zip(cpu["ahd"], cpu[d])])} for d in DEMOSAICS}


def run(size: int, seed: int, rounds: int, time_size: int, time_images: int, workdir: Path,
        out: Path) -> tuple[dict, str]:
    import os  # lazy: only for the load average of this benchmark's report

    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    sim = render_scene(size, seed)
    rows = accuracy_rows(sim, workdir)
    timing = timing_rows(sim, workdir, time_size, time_images, rounds)
    results = {"rows": rows, "timing": timing, "size": size, "time_size": time_size, "load": [load, os.getloadavg()[0]],
               "seconds": time.perf_counter() - t0}
    out.mkdir(parents=True, exist_ok=True)
    (out / "raw.json").write_text(json.dumps(results, indent=1))
    return results, render_markdown(results, size, seed, rounds, time_size, time_images)


def _verdicts(results: dict) -> list[str]:
    timing, rows = results["timing"], results["rows"]
    ahd = {(r["layout"], b): r[f"relit_{b}"] for r in rows if r["demosaic"] == "ahd" for b in BASES}
    out = []
    for d in (d for d in DEMOSAICS if d != "ahd"):
        gaps = [r[f"relit_{b}"] - ahd[(r["layout"], b)] for r in rows if r["demosaic"] == d for b in BASES]
        fast, close = timing[d]["ahd_over"] >= 4.0, min(gaps) >= -TOLERANCE_DB
        out.append(f"- `{d}`: decodes **{timing[d]['ahd_over']:.1f}x** faster than `ahd` (wall; CPU seconds "
                   f"{timing[d]['ahd_over_cpu']:.1f}x); relit PSNR "
                   f"{min(gaps):+.3f} to {max(gaps):+.3f} dB from `ahd`'s over both layouts and bases: "
                   f"{'**both targets met**' if fast and close else 'not both met'} "
                   f"(>= 4x; no more than {TOLERANCE_DB} dB below).")
    return out


def render_markdown(results: dict, size: int, seed: int, rounds: int, time_size: int, time_images: int) -> str:
    timing = results["timing"]
    header = ["layout", "demosaic", "decode s / image", "ahd / this", "CPU s / image", "ahd / this, CPU",
              "developed PSNR dB"]
    header += [h for b in BASES for h in (f"relit PSNR {b} dB", f"{b}: this - ahd's dB", f"{b}: PSNR vs ahd's relit dB")]
    ahd = {(r["layout"], b): r[f"relit_{b}"] for r in results["rows"] if r["demosaic"] == "ahd" for b in BASES}
    table = []
    for r in results["rows"]:
        t = timing[r["demosaic"]]
        cells = [r["layout"], r["demosaic"], f"{t['s_per_image']:.3f}", f"{t['ahd_over']:.2f}x",
                 f"{t['cpu_per_image']:.3f}", f"{t['ahd_over_cpu']:.2f}x", f"{r['developed_psnr']:.2f}"]
        for b in BASES:
            same = r["demosaic"] == "ahd"
            cells += [f"{r[f'relit_{b}']:.2f}", "-" if same else f"{r[f'relit_{b}'] - ahd[(r['layout'], b)]:+.3f}",
                      "-" if same else f"{r[f'vs_ahd_{b}']:.1f}"]
        table.append(cells)
    load = results["load"]
    return f"""Command: `tessera bench accuracy --raw --size {size} --repeats {rounds} --seed {seed}` ({machine_line()};
load average {load[0]:.1f} at the start, {load[1]:.1f} at the end; {results['seconds']:.0f} s). Scene: the simulated
`coins` under the 48-light broncolor dome at {size}x{size}, linear 16-bit with sensor noise, through a Bayer
mosaic into DNGs (as-shot white {AS_SHOT}, camera RGB = linear sRGB), fitted on the 48 and relit at 8
held-out lights against their renders. Decode: {time_images} DNGs of {time_size}x{time_size} (RGGB), every
image read once per round in this process, the demosaics in turn; {rounds} rounds, medians; a ratio is the
median of the rounds' ratios. Wall time lets each method use the cores (LibRaw's AHD runs on OpenMP threads,
`menon` on a thread per core, OpenCV's on its own); CPU seconds (this process's, all threads) is what two
fit workers on two cores see. `ahd` is LibRaw's own development (rawpy `postprocess`, the path before
issue 28); the others read rawpy's Bayer samples and demosaic with OpenCV (`bilinear`, `ea`, `vng`) or
`menon` (`pipeline/io/raw.py`, `pipeline/demosaic.py`).
Raw numbers: `docs/bench/raw.json`.

Targets (issue 28), from this run:

""" + "\n".join(_verdicts(results)) + f"""

{markdown_table(header, table)}
"""
