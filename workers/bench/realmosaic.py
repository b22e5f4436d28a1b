"""``tessera bench realmosaic``: does a stitched campaign relight as well as one fit of the whole capture?

A real hand-held capture (``shared/data/icon-handheld``, 72 JPEGs of 402 x 395 px) is cut into a
campaign as free-hand sessions make one: 2 x 2 tiles overlapping by a quarter, each with its own
exposure (0.8-1.0, applied to the 8-bit values) and without its own tenth of the lights. Images
0, 6 and 12 are held out in turn from every tile. The campaign is run with ``run_campaign`` (what
``tessera run`` calls: fits, the campaign's basis, stitch), the mosaic relit under the held-out
light (plain RTI rendering, as ``tessera relight --render ptm``) and compared with the photo in
its sRGB values after one global gain (the mosaic's level is its root tile's exposure). The same
for one fit of the whole capture (``run_fit``) with the held-out image left out.

Rows: each basis through the campaign and through the single fit; the campaign's default options
(``CampaignOptions()``) and ``tessera fit``'s default basis are marked. Fit time per Mpx is the
wall time of the whole run (cluster start, fits, basis, stitch) over the pixels fitted.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import typer

from pipeline.io.capture import open_capture
from pipeline.io.lp import write_lp
from pipeline.options import CAMPAIGN_BASIS, CampaignOptions, FitOptions
from pipeline.quality import psnr
from pipeline.render import RenderParams
from workers.bench.common import machine_line, markdown_table, write_section
from workers.bench.realdata import DATA, HELD

log = logging.getLogger(__name__)

BASES = ("rbf", "ptm")
#: tiles per side, and the overlap of neighbours (fraction of a tile)
GRID, OVERLAP = 2, 0.25
EXPOSURE = (0.8, 1.0)
MISSING = 0.1


def _write_capture(folder: Path, images: np.ndarray, lights: np.ndarray) -> Path:
    import tifffile  # lazy: tifffile, loaded when _write_capture() runs, not at every command's start

    folder.mkdir(parents=True, exist_ok=True)
    names = [f"image{i:03d}.tif" for i in range(len(images))]
    for name, img in zip(names, images):
        tifffile.imwrite(folder / name, img, photometric="rgb")  # uncompressed 8-bit: as the JPEGs decode
    write_lp(folder / "lights.lp", names, lights)
    return folder


def make_campaign(folder: Path, stack: np.ndarray, lights: np.ndarray, held: int, seed: int) -> dict:
    """Write the 2 x 2 campaign without image ``held``; returns the tiles' boxes and exposures."""
    rng = np.random.default_rng(seed)
    N, H, W, _ = stack.shape
    th, tw = int(H / (GRID - OVERLAP)), int(W / (GRID - OVERLAP))
    keep = np.setdiff1d(np.arange(N), [held])
    tiles, boxes = [], []
    for r in (0, H - th):
        for c in (0, W - tw):
            k = len(tiles)
            own = np.sort(np.setdiff1d(keep, rng.choice(keep, int(round(MISSING * keep.size)), replace=False)))
            expo = float(rng.uniform(*EXPOSURE))
            imgs = np.clip(np.rint(stack[own, r:r + th, c:c + tw].astype(np.float64) * expo), 0, 255).astype(np.uint8)
            _write_capture(folder / f"t{k}", imgs, lights[own])
            tiles.append({"name": f"t{k}", "path": f"t{k}", "position": [float(c), float(r)]})
            boxes.append({"row": r, "col": c, "exposure": expo, "lights": int(own.size)})
    (folder / "campaign.json").write_text(json.dumps({"name": "icon-handheld-2x2", "tiles": tiles}))
    return {"boxes": boxes, "shape": (th, tw)}


def _relit(result: Path, light) -> tuple[np.ndarray, dict]:
    from pipeline.io.result import open_result  # lazy: pipeline.io.result (zarr), loaded when _relit() runs, not at every command's start
    from workers.fit.relight import relight_result  # lazy: workers.fit.relight, loaded when _relit() runs

    res = open_result(result)
    return relight_result(res, light, RenderParams(mode="ptm", basis=res.attrs.get("basis") or "ptm")), res.attrs


def _gain_psnr(img: np.ndarray, photo: np.ndarray) -> float:
    a, b = img.astype(np.float64), photo.astype(np.float64)
    g = float((a * b).sum() / max((a * a).sum(), 1e-12))
    return psnr(float(((np.clip(np.rint(a * g), 0, 255) - b) ** 2).mean()), 255.0)


def _mosaic_crop(img: np.ndarray, attrs: dict, shape: tuple[int, int]) -> np.ndarray:
    """The mosaic's pixels at the original capture's pixels (tile t0 sits at the capture's origin)."""
    t0 = next(t for t in attrs["stitch"]["tiles"] if t["name"] == "t0")
    dx, dy = (int(round(v)) for v in np.asarray(t0["transform"])[:2, 2])
    H, W = shape
    out = img[dy:dy + H, dx:dx + W]
    if out.shape[:2] != (H, W):
        raise RuntimeError(f"the mosaic {img.shape[:2]} does not cover the capture {shape} at ({dx}, {dy})")
    return out


def run(data: Path = DATA, held=HELD, seed: int = 0, bases=BASES, work: Path | None = None) -> dict:
    """``{row label: {"psnr": [...], "s_per_mp": [...]}}`` for every basis, campaign and single fit."""
    from workers.campaign.run import run_campaign  # lazy: workers.campaign.run, loaded when run() runs
    from workers.fit.run import run_fit  # lazy: workers.fit.run, loaded when run() runs

    cs = open_capture(data)
    stack, lights = cs.load(), cs.lights
    N, H, W, _ = stack.shape
    rows: dict[str, dict] = {}
    root = Path(work or tempfile.mkdtemp(prefix="tessera-bench-realmosaic-"))
    try:
        for h in held:
            camp = make_campaign(root / f"campaign{h}", stack, lights, h, seed + h)
            keep = np.setdiff1d(np.arange(N), [h])
            whole = _write_capture(root / f"whole{h}", stack[keep], lights[keep])
            tiles_mp = len(camp["boxes"]) * camp["shape"][0] * camp["shape"][1] / 1e6
            for basis in bases:
                opts = CampaignOptions.model_validate({"fit": {"basis": basis}, "calibrate_lights": False})
                t0 = time.perf_counter()
                out = run_campaign(root / f"campaign{h}", root / f"mosaic{h}-{basis}.zarr", options=opts)
                wall = time.perf_counter() - t0
                img, attrs = _relit(out, lights[h])
                label = f"campaign, {basis}" + (" (default)" if basis == CAMPAIGN_BASIS else "")
                m = rows.setdefault(label, {"psnr": [], "s_per_mp": [], "nodes": []})
                m["psnr"].append(_gain_psnr(_mosaic_crop(img, attrs, (H, W)), stack[h]))
                m["s_per_mp"].append(wall / tiles_mp)
                m["nodes"].append((attrs.get("basis_model") or {}).get("info", {}).get("nodes"))
                t0 = time.perf_counter()
                single = run_fit(whole, root / f"whole{h}-{basis}.zarr", options=FitOptions(basis=basis))
                wall = time.perf_counter() - t0
                img, _ = _relit(single, lights[h])
                label = f"one fit of the whole capture, {basis}" + (" (default)" if basis == "rbf" else "")
                m = rows.setdefault(label, {"psnr": [], "s_per_mp": [], "nodes": []})
                m["psnr"].append(_gain_psnr(img, stack[h]))
                m["s_per_mp"].append(wall / (H * W / 1e6))
                log.info("held-out %d, %s: done", h, basis)
    finally:
        if work is None:
            shutil.rmtree(root, ignore_errors=True)
    return rows


#: the simulated near-light campaign: the ceiling preset at 2 x 2 tiles of 128 px, 42 lights per tile
#: (every sixth held out), no spheres (the lights are the simulator's)
CEILING = {"campaign": {"tiles": [2, 2], "tile_size": [128, 128], "sphere_radius": 0.0}, "lights": {"count": 42}}
MATTE = {"surface": {"mix": {"stone": 1.0, "glass": 0.0, "gold": 0.0}}}
HOLD_EVERY = 6


def _hold_out(tile: Path) -> list[tuple[np.ndarray, Path]]:
    """Take every :data:`HOLD_EVERY`-th light out of a simulated tile (its .lp, positions, images);
    the held-out ``(position, image)`` pairs, the images moved to ``tile/../held-<tile>/``."""
    from pipeline.io.lp import read_lp  # lazy: pipeline.io.lp, loaded when _hold_out() runs

    lp = read_lp(tile / "lights.lp")
    meta = json.loads((tile / "capture.json").read_text())
    pos = np.asarray(meta["light_positions"], float)
    held = [i for i in range(len(lp.names)) if i % HOLD_EVERY == 2]
    keep = [i for i in range(len(lp.names)) if i % HOLD_EVERY != 2]
    store = tile.parent / f"held-{tile.name}"
    store.mkdir(exist_ok=True)
    out = []
    for i in held:
        (tile / lp.names[i]).rename(store / lp.names[i])
        out.append((pos[i], store / lp.names[i]))
    write_lp(tile / "lights.lp", [lp.names[i] for i in keep], lp.lights[keep])
    meta["light_positions"] = pos[keep].tolist()
    (tile / "capture.json").write_text(json.dumps(meta))
    return out


def near_rows(work: Path, bases=BASES) -> dict:
    """The simulated near-light campaign (glossy, and matte): each basis through ``run_campaign``,
    every tile relit at its held-out lamp positions (``relight --position``) against the renderer."""

    from pipeline.io.images import read_image  # lazy: pipeline.io.images, loaded when near_rows() runs
    from pipeline.simulate import load_scene, render, write_simulation  # lazy: pipeline.simulate, loaded when near_rows() runs
    from workers.campaign.run import run_campaign  # lazy: workers.campaign.run, loaded when near_rows() runs
    from pipeline.io.result import open_result  # lazy: pipeline.io.result (zarr), loaded when near_rows() runs, not at every command's start
    from workers.fit.relight import relight_result  # lazy: workers.fit.relight, loaded when near_rows() runs

    rows: dict[str, dict] = {}
    for scene_name, extra in (("ceiling", {}), ("ceiling, matte", MATTE)):
        folder = write_simulation(render(load_scene("ceiling", {**CEILING, **extra})), work / scene_name.replace(", ", "-"))
        tiles = [folder / t["path"] for t in json.loads((folder / "campaign.json").read_text())["tiles"]]
        held = {t.name: _hold_out(t) for t in tiles}
        for basis in bases:
            opts = CampaignOptions.model_validate({"fit": {"basis": basis}, "calibrate_lights": False,
                                                   "fit_chunk": 64})
            t0 = time.perf_counter()
            out = run_campaign(folder, work / f"{scene_name}-{basis}.zarr".replace(", ", "-"), options=opts)
            wall = time.perf_counter() - t0
            se, mp = [], 0.0
            for t in tiles:
                res = open_result(out.parent / f"{out.name}.tiles" / f"{t.name}.zarr")
                mp += res.height * res.width / 1e6
                params = RenderParams(mode="ptm", basis=res.attrs.get("basis") or "ptm")
                for pos, img in held[t.name]:
                    ren = relight_result(res, None, params, position=pos).astype(np.float64)
                    se.append(float(np.mean((ren - read_image(img).astype(np.float64)) ** 2)))
            label = f"{scene_name} (near lights), campaign, {basis}" + (" (default)" if basis == CAMPAIGN_BASIS else "")
            rows[label] = {"psnr": [psnr(float(np.mean(se)), 65535.0)], "s_per_mp": [wall / mp]}
    return rows


def table(rows: dict) -> str:
    body = [[label, f"{np.mean(m['psnr']):.2f}", " / ".join(f"{v:.2f}" for v in m["psnr"]) if len(m["psnr"]) > 1
             else "", f"{statistics.median(m['s_per_mp']):.0f}"] for label, m in rows.items()]
    return markdown_table(["path", "held-out PSNR (dB), mean", f"icon-handheld images {', '.join(map(str, HELD))}",
                           "wall per Mpx fitted (s)"], body)


def summary(rows: dict) -> str:
    camp = rows.get(f"campaign, {CAMPAIGN_BASIS} (default)")
    single = rows.get("one fit of the whole capture, rbf (default)")
    if not (camp and single):
        return ""
    d = [a - b for a, b in zip(camp["psnr"], single["psnr"])]
    lines = [f"- icon-handheld: the stitched campaign (default options) against one default fit of the whole capture: "
             f"{np.mean(d):+.2f} dB on the mean (per image {', '.join(f'{v:+.2f}' for v in d)})."]
    for scene in ("ceiling", "ceiling, matte"):
        r = rows.get(f"{scene} (near lights), campaign, rbf (default)")
        q = rows.get(f"{scene} (near lights), campaign, ptm")
        if r and q:
            lines.append(f"- {scene}: the learnt basis against ptm at the held-out near lights: "
                         f"{r['psnr'][0] - q['psnr'][0]:+.2f} dB.")
    return "\n".join(lines)


def register(bench_app: typer.Typer) -> None:
    @bench_app.command("realmosaic")
    def realmosaic(
        data: Path = typer.Option(DATA, help="The real capture (icon-handheld)."),
        seed: int = typer.Option(0, help="Seed of the tiles' exposures and missing lights."),
        write: bool = typer.Option(True, "--write/--no-write", help="Write the table into BENCHMARKS.md."),
    ) -> None:
        """A real capture cut into a free-hand campaign, stitched and relit, against one fit of the whole."""
        t0 = time.perf_counter()
        rows = run(data=data, seed=seed)
        with tempfile.TemporaryDirectory(prefix="tessera-bench-realmosaic-near-") as tmp:
            rows.update(near_rows(Path(tmp)))
        text = (f"Command: `tessera bench realmosaic --seed {seed}` ({machine_line()}, load average "
                f"{os.getloadavg()[0]:.1f} at the end; {time.perf_counter() - t0:.0f} s). icon-handheld cut into "
                f"{GRID} x {GRID} tiles overlapping by {OVERLAP:.0%}, per-tile exposure {EXPOSURE[0]}-{EXPOSURE[1]} "
                f"and {MISSING:.0%} of the lights missing per tile; images {', '.join(map(str, HELD))} held out in "
                "turn from every tile; `run_campaign` (lights kept) vs `run_fit` of the whole capture; plain RTI "
                "rendering at the held-out light, PSNR in sRGB after one global gain. Simulated `ceiling` campaign "
                f"(near lights at 1250 px, 2 x 2 tiles of 128 px, 42 free-hand lights per tile, every "
                f"{HOLD_EVERY}th held out): every tile relit at its held-out lamp positions (`relight --position`) "
                "against the renderer, PSNR over all tiles (16-bit linear).\n\n"
                + table(rows) + "\n\n" + summary(rows))
        typer.echo(text)
        if write:
            write_section("realmosaic", text)
