"""``tessera bench stitch``: registration error, stitch time and peak memory, growth with tile count.

The campaign: a known mosaic (PTM coefficients of a textured, tilted, anisotropic surface in input
units, colour, normals) cut into a grid of tiles with 25 % overlap, each tile placed with a random
sub-pixel offset (up to 3 px from its nominal position, which is the hint), its own exposure and
luminance scale, and one tile in four turned by 90 degrees (its light frame turned with it). Each
grid is written once as fitted tile results; each stitch runs in a fresh process so its peak
resident memory (``VmHWM``) is its own. Optionally (``--sim``) a campaign rendered by the
simulator is fitted and stitched end to end (``run_campaign``).
"""

from __future__ import annotations

import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import typer

from workers.bench.common import machine_line, markdown_table, write_section

TILE = 256
OVERLAP = 0.25
LIGHTS = np.array([[0, 0, 1.0], [0.6, 0.3, 0.7416], [-0.5, -0.55, 0.6690]])


def _texture(shape, seed, sigma):
    from scipy import ndimage

    img = ndimage.gaussian_filter(np.random.default_rng(seed).standard_normal(shape), sigma)
    return ((img - img.mean()) / img.std()).astype(np.float32)


def _truth(shape, seed=11):
    albedo = 0.55 + 0.12 * _texture(shape, seed, 3.0)
    tu, tv = 0.25 * _texture(shape, seed + 1, 12.0), 0.25 * _texture(shape, seed + 2, 12.0)
    coef = np.stack([-0.35 * albedo, -0.15 * albedo, 0.1 * albedo, tu * albedo, tv * albedo, 0.9 * albedo])
    n = np.stack([tu, tv, np.ones(shape, np.float32)])
    n /= np.linalg.norm(n, axis=0, keepdims=True)
    rgb = np.stack([np.full(shape, 1.1, np.float32), np.full(shape, 0.95, np.float32), np.full(shape, 0.95, np.float32)])
    return {"coefficients": coef.astype(np.float32), "normals": n.astype(np.float32), "rgb": rgb}


def _cut(big, transform, shape):
    import cv2

    planes = big if big.ndim == 3 else big[None]
    out = np.stack([cv2.warpAffine(np.ascontiguousarray(p), transform[:2], (shape[1], shape[0]),
                                   flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT)
                    for p in planes])
    return out if big.ndim == 3 else out[0]


def make_campaign(folder: Path, rows: int, cols: int, *, seed: int = 3) -> dict:
    """Write ``rows x cols`` fitted tiles; returns the truth transforms, hints and paths."""
    from pipeline.io.result import write_result
    from stitching.harmonise import relight_luminance, rotate_coefficients, rotate_normals
    from stitching.registration import similarity

    step = round(TILE * (1 - OVERLAP))
    margin = 8
    shape = (margin * 2 + step * (rows - 1) + TILE, margin * 2 + step * (cols - 1) + TILE)
    truth = _truth(shape)
    rng = np.random.default_rng(seed)
    centre = np.array([(TILE - 1) / 2.0] * 2)
    transforms, hints, paths = [], [], []
    for r in range(rows):
        for c in range(cols):
            k = r * cols + c
            angle = 90.0 if k % 4 == 3 else 0.0
            nominal = np.array([margin + c * step, margin + r * step], float) + centre
            true_c = nominal + rng.uniform(-3, 3, 2)
            t, h = similarity(angle=angle), similarity(angle=angle)
            t[:2, 2] = true_c - t[:2, :2] @ centre
            h[:2, 2] = nominal - h[:2, :2] @ centre
            exposure, scale = rng.uniform(0.85, 1.15), rng.uniform(0.7, 1.0)
            coef = rotate_coefficients(_cut(truth["coefficients"], t, (TILE, TILE)), -angle) * (exposure / scale)
            normals = rotate_normals(_cut(truth["normals"], t, (TILE, TILE)), -angle)
            mean = relight_luminance(coef, [[0, 0, 1.0]])[0].astype(np.float32)
            layers = {"coefficients": coef.astype(np.float32), "rgb": _cut(truth["rgb"], t, (TILE, TILE)),
                      "normals": (normals / np.linalg.norm(normals, axis=0, keepdims=True)).astype(np.float32),
                      "mean": mean, "g2": np.full((TILE, TILE), 1e-3, np.float32),
                      "flags": np.zeros((TILE, TILE), np.uint16)}
            attrs = {"basis": "ptm", "terms": ["lu^2", "lv^2", "lu*lv", "lu", "lv", "1"], "luminance_scale": scale,
                     "flag_bits": {"shadow": 0}, "lights": [[0, 0, 1.0]], "encoding": "linear", "bit_depth": 16}
            paths.append(str(write_result(folder / f"t{k:03d}.zarr", layers, attrs)))
            transforms.append(t.tolist())
            hints.append(h.tolist())
    return {"paths": paths, "transforms": transforms, "hints": hints}


def _errors(result: Path, truth_transforms, lights=LIGHTS) -> dict:
    """Registration error (largest tile-corner displacement, rotation) vs the truth, and how well
    the harmonised overlaps agree (largest |median ratio - 1| over pairs, at three lights)."""
    from pipeline.io.result import open_result
    from stitching.harmonise import relight_luminance, rotate_coefficients
    from stitching.registration import transform_angle
    from scipy import ndimage

    res = open_result(result)
    info = res.attrs["stitch"]
    tiles = info["tiles"]
    found = {k: np.array(t["transform"]) for k, t in enumerate(tiles) if t["placed"]}
    truth = [np.array(t) for t in truth_transforms]
    k0 = min(found)
    align = truth[k0] @ np.linalg.inv(found[k0])
    corners = np.array([[0, 0, 1], [TILE - 1, 0, 1], [0, TILE - 1, 1], [TILE - 1, TILE - 1, 1]], float).T
    px, deg = 0.0, 0.0
    for k, f in found.items():
        g = align @ f
        px = max(px, float(np.hypot(*((g @ corners)[:2] - (truth[k] @ corners)[:2])).max()))
        deg = max(deg, abs((transform_angle(g) - transform_angle(truth[k]) + 180) % 360 - 180))
    from workers.campaign import _outside, tile_spheres

    spheres = [tile_spheres(open_result(t["result"])) for t in tiles]
    worst = 0.0
    for p in info["pairs"]:
        if not p["accepted"]:
            continue
        ti, tj = tiles[p["i"]], tiles[p["j"]]
        gy, gx = np.mgrid[3:TILE - 3:4, 3:TILE - 3:4].astype(float)
        pts = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)])
        pj = np.linalg.inv(np.array(tj["transform"])) @ np.array(ti["transform"]) @ pts
        inside = (pj[0] > 3) & (pj[0] < TILE - 4) & (pj[1] > 3) & (pj[1] < TILE - 4)
        inside &= _outside(pts[0], pts[1], spheres[p["i"]]) & _outside(pj[0], pj[1], spheres[p["j"]])
        if inside.sum() < 16:
            continue
        vals = []
        for t, q in ((ti, pts[:, inside]), (tj, pj[:, inside])):
            coef = open_result(t["result"]).array("coefficients")
            x0, y0 = int(q[0].min()), int(q[1].min())
            win = coef[:, y0:int(q[1].max()) + 2, x0:int(q[0].max()) + 2]
            c = np.stack([ndimage.map_coordinates(pl, [q[1] - y0, q[0] - x0], order=1) for pl in win])
            vals.append(relight_luminance(rotate_coefficients(c[:, None], t["angle"])[:, 0] * t["factor"], lights))
        worst = max(worst, float(np.abs(np.median(vals[0] / vals[1], axis=1) - 1).max()))
    return {"px": px, "deg": deg, "overlap": worst, "placed": len(found), "unplaced": len(info["unplaced"])}


def _child(spec_json: str) -> None:
    """Run one stitch in this (fresh) process and print its time and memory as JSON."""
    import psutil

    from workers.campaign import stitch_results

    spec = json.loads(spec_json)
    base = psutil.Process().memory_info().rss
    t0 = time.perf_counter()
    stitch_results(spec["paths"], spec["out"], hints=[np.array(h) for h in spec["hints"]],
                   options={"chunk": 512})
    wall = time.perf_counter() - t0
    print(json.dumps({"wall": wall, "peak": _hwm(), "base": base}))


def _hwm() -> int:
    """Peak resident memory of this process (bytes): VmHWM, which exec resets. (ru_maxrss does not
    on Linux: a child started by the benchmark would report the parent's size at fork.)"""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def _run_child(spec: dict) -> dict:
    code = "import sys; from workers.bench.stitch import _child; _child(sys.argv[1])"
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(spec)], capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"stitch benchmark child failed: {proc.stderr.strip().splitlines()[-1:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def bench_grid(rows: int, cols: int, workdir: Path, repeats: int) -> dict:
    folder = workdir / f"grid{rows}x{cols}"
    folder.mkdir(parents=True)
    camp = make_campaign(folder, rows, cols)
    runs = []
    for rep in range(repeats):
        out = folder / f"mosaic{rep}.zarr"
        runs.append(_run_child({"paths": camp["paths"], "hints": camp["hints"], "out": str(out)}))
    errors = _errors(folder / "mosaic0.zarr", camp["transforms"])
    for rep in range(1, repeats):
        shutil.rmtree(folder / f"mosaic{rep}.zarr", ignore_errors=True)
    return {"tiles": rows * cols, "wall": statistics.median(r["wall"] for r in runs),
            "peak": statistics.median(r["peak"] for r in runs), "base": statistics.median(r["base"] for r in runs),
            **errors}


def bench_sim(workdir: Path, rows: int = 4, cols: int = 4, tile: int = 128) -> dict:
    """Simulated `ceiling` campaign (renderer, near lights, spheres), fitted and stitched end to end."""
    from pipeline.io.result import open_result
    from pipeline.simulate import load_scene, render, write_simulation
    from workers.campaign import run_campaign

    scene = load_scene("ceiling", {"campaign": {"tiles": [rows, cols], "tile_size": [tile, tile],
                                                "position_error": 2.0, "exposure_spread": 0.1,
                                                "sphere_radius": 10.0}, "lights": {"count": 24}})
    folder = write_simulation(render(scene), workdir / "sim-campaign")
    t0 = time.perf_counter()
    out = run_campaign(folder, workdir / "sim-mosaic.zarr", options={"fit_chunk": tile // 2})
    wall = time.perf_counter() - t0
    res = open_result(out)
    truth = json.loads((folder / "truth" / "tiles.json").read_text())
    transforms = [np.vstack([np.array(t["affine"]), [0, 0, 1.0]]).tolist() for t in truth]
    global TILE
    saved, TILE = TILE, tile
    try:
        # at the zenith: each tile's one-sided light cluster leaves its PTM unconstrained far from it
        errors = _errors(out, transforms, lights=LIGHTS[:1])
    finally:
        TILE = saved
    info = res.attrs["stitch"]
    root = [t["name"] for t in info["tiles"]].index(info["root"])
    gain_err = max(abs(t["gain"] / (truth[root]["gain"] / s["gain"]) - 1)
                   for t, s in zip(info["tiles"], truth) if t["placed"])
    gains = [t["gain"] for t in info["tiles"]]
    after = [abs(r["ratio"] * gains[r["i"]] / gains[r["j"]] - 1) for r in info["gain_ratios"]]
    return {"tiles": rows * cols, "wall": wall, "gain": gain_err, "pair_after": max(after) if after else 0.0,
            **errors}


def render_markdown(grids: list[dict], sim: dict | None, command: str, repeats: int) -> str:
    rows = []
    ref = grids[0]
    for g in grids:
        rows.append([g["tiles"], f"{g['placed']}/{g['tiles']}", f"{g['px']:.3f}", f"{g['deg']:.4f}",
                     f"{100 * g['overlap']:.2f}", f"{g['wall']:.1f}", f"{g['wall'] / g['tiles']:.2f}",
                     f"{g['wall'] / ref['wall']:.2f}", f"{g['peak'] / 2**20:.0f}",
                     f"{(g['peak'] - g['base']) / 2**20:.0f}", f"{g['peak'] / ref['peak']:.2f}"])
    table = markdown_table(["tiles", "placed", "max corner error (px)", "max rotation error (deg)",
                            "worst overlap disagreement (%)", "stitch time (s)", "s / tile",
                            f"time vs {ref['tiles']}", "peak RSS (MiB)", "peak - start (MiB)",
                            f"peak vs {ref['tiles']}"], rows)
    text = [f"`{command}` ({machine_line()}; medians of {repeats} runs, each in a fresh process)", "",
            f"Synthetic fitted tiles ({TILE} x {TILE} px, 25 % overlap, 6 PTM planes + colour, normals, MV, G2, flags; "
            "true offsets up to 3 px from the hints, every fourth tile turned 90 degrees, per-tile exposure "
            "and luminance scale), stitched into 512-chunk OME-Zarr pyramids on the threaded scheduler.", "",
            table, ""]
    if sim is not None:
        text += [f"Simulated `ceiling` campaign (renderer: near lights, a sphere per tile, 24 lights, 10 % exposure "
                 f"spread, hints 2 px off), {sim['tiles']} tiles fitted by `run_fit` and stitched by `run_campaign`: "
                 f"{sim['placed']}/{sim['tiles']} placed, max corner error {sim['px']:.3f} px, rotation "
                 f"{sim['deg']:.4f} deg; after harmonisation the worst pair's overlap (median relit luminance "
                 f"at the zenith, spheres left out) disagrees by {100 * sim['overlap']:.2f} % and the worst gain-solve "
                 f"residual is {100 * sim['pair_after']:.2f} %; gains within {100 * sim['gain']:.2f} % of the "
                 f"simulator's exposures; {sim['wall']:.0f} s end to end (fits included).", ""]
    return "\n".join(text)


def register(bench_app) -> None:
    """Add this benchmark to the bench group."""

    @bench_app.command("stitch")
    def stitch_cmd(
        grids: str = typer.Option("4x4,4x8,8x8", "--grids", help="Grids to stitch (rows x cols), the first is the reference."),
        repeats: int = typer.Option(3, "--repeats", help="Runs per grid (median)."),
        sim: bool = typer.Option(False, "--sim/--no-sim", help="Also fit and stitch a simulated ceiling campaign."),
        write: bool = typer.Option(True, "--write/--no-write", help="Write the table into BENCHMARKS.md."),
        keep: Path = typer.Option(None, "--keep", help="Keep the campaigns in this folder."),
    ) -> None:
        """Stitch simulated campaigns of growing size; registration error, time and peak memory."""
        from pipeline.errors import ParameterError

        try:
            shapes = [tuple(int(v) for v in g.lower().split("x")) for g in grids.split(",")]
        except ValueError:
            raise ParameterError(f"--grids {grids!r}: give rows x cols, comma separated, e.g. 4x4,4x8") from None
        work = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="tessera-bench-stitch-"))
        work.mkdir(parents=True, exist_ok=True)
        try:
            results = []
            for r, c in shapes:
                results.append(bench_grid(r, c, work, repeats))
                typer.echo(json.dumps(results[-1]))
            sim_result = bench_sim(work) if sim else None
            if sim_result:
                typer.echo(json.dumps(sim_result))
            command = "tessera bench stitch" + (f" --grids {grids}" if grids != "4x4,4x8,8x8" else "") + \
                (f" --repeats {repeats}" if repeats != 3 else "") + (" --sim" if sim else "")
            md = render_markdown(results, sim_result, command, repeats)
            typer.echo(md)
            if write:
                write_section("stitch", md)
        finally:
            if not keep:
                shutil.rmtree(work, ignore_errors=True)
