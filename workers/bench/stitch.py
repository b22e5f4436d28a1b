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

import cv2
import numpy as np
import typer

from pipeline.errors import ParameterError
from pipeline.options import CampaignOptions, StitchOptions
from workers.bench.common import machine_line, markdown_table, write_section

TILE = 256
OVERLAP = 0.25
LIGHTS = np.array([[0, 0, 1.0], [0.6, 0.3, 0.7416], [-0.5, -0.55, 0.6690]])


def _texture(shape, seed, sigma):
    from scipy import ndimage  # lazy: scipy.ndimage, loaded when the bench makes its images, not at every command's start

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
    planes = big if big.ndim == 3 else big[None]
    out = np.stack([cv2.warpAffine(np.ascontiguousarray(p), transform[:2], (shape[1], shape[0]),
                                   flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT)
                    for p in planes])
    return out if big.ndim == 3 else out[0]


def make_campaign(folder: Path, rows: int, cols: int, *, seed: int = 3, tile: int = TILE) -> dict:
    """Write ``rows x cols`` fitted tiles of ``tile`` x ``tile`` px; returns the truth transforms,
    hints and paths."""
    from pipeline.io.result import write_result  # lazy: pipeline.io.result, loaded when make_campaign() runs, not at every command's start
    from stitching.harmonise import relight_luminance, rotate_coefficients, rotate_normals  # lazy: stitching.harmonise, loaded when make_campaign() runs, not at every command's start
    from stitching.registration import similarity  # lazy: stitching.registration, loaded when make_campaign() runs, not at every command's start

    step = round(tile * (1 - OVERLAP))
    margin = 8
    shape = (margin * 2 + step * (rows - 1) + tile, margin * 2 + step * (cols - 1) + tile)
    truth = _truth(shape)
    rng = np.random.default_rng(seed)
    centre = np.array([(tile - 1) / 2.0] * 2)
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
            coef = rotate_coefficients(_cut(truth["coefficients"], t, (tile, tile)), -angle) * (exposure / scale)
            normals = rotate_normals(_cut(truth["normals"], t, (tile, tile)), -angle)
            mean = relight_luminance(coef, [[0, 0, 1.0]])[0].astype(np.float32)
            layers = {"coefficients": coef.astype(np.float32), "rgb": _cut(truth["rgb"], t, (tile, tile)),
                      "normals": (normals / np.linalg.norm(normals, axis=0, keepdims=True)).astype(np.float32),
                      "mean": mean, "g2": np.full((tile, tile), 1e-3, np.float32),
                      "flags": np.zeros((tile, tile), np.uint16)}
            attrs = {"basis": "ptm", "terms": ["lu^2", "lv^2", "lu*lv", "lu", "lv", "1"], "luminance_scale": scale,
                     "flag_bits": {"shadow": 0}, "lights": [[0, 0, 1.0]], "encoding": "linear", "bit_depth": 16}
            paths.append(str(write_result(folder / f"t{k:03d}.zarr", layers, attrs)))
            transforms.append(t.tolist())
            hints.append(h.tolist())
    return {"paths": paths, "transforms": transforms, "hints": hints}


def _errors(result: Path, truth_transforms, lights=LIGHTS) -> dict:
    """Registration error (largest tile-corner displacement, rotation) vs the truth, and how well
    the harmonised overlaps agree (largest |median ratio - 1| over pairs and the given lights)."""
    from pipeline.io.result import open_result  # lazy: pipeline.io.result, loaded when _errors() runs, not at every command's start
    from stitching.registration import transform_angle  # lazy: stitching.registration, loaded when _errors() runs, not at every command's start

    res = open_result(result)
    info = res.attrs["stitch"]
    tiles = info["tiles"]
    found = {k: np.array(t["transform"]) for k, t in enumerate(tiles) if t["placed"]}
    truth = [np.array(t) for t in truth_transforms]
    k0 = min(found)
    align = truth[k0] @ np.linalg.inv(found[k0])
    h, w = tiles[k0]["height"], tiles[k0]["width"]
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float).T
    px, deg = 0.0, 0.0
    for k, f in found.items():
        g = align @ f
        px = max(px, float(np.hypot(*((g @ corners)[:2] - (truth[k] @ corners)[:2])).max()))
        deg = max(deg, abs((transform_angle(g) - transform_angle(truth[k]) + 180) % 360 - 180))
    agreement = overlap_agreement(res, lights=lights)
    return {"px": px, "deg": deg, "overlap": agreement["worst_light"], "placed": len(found),
            "unplaced": len(info["unplaced"])}


def overlap_agreement(res, *, lights=LIGHTS, pairs=None, keep=None, step: int = 4) -> dict:
    """How well the harmonised tiles of a stitched result agree in relit luminance over their overlaps.

    For each pair, at each light: the median over the overlap (spheres left out) of
    ``factor_i relit_i / factor_j relit_j`` (coefficients turned into the mosaic frame).

    Parameters
    ----------
    res : Result
        A stitched result (its ``stitch`` attr names the tiles and their factors).
    lights : (N, 3) array or "shared"
        Where to relight; "shared": the lights both tiles of the pair sampled
        (:func:`stitching.harmonise.shared_lights`; a pair sharing fewer than 3 is left out and counted).
    pairs : list of (i, j), optional
        The pairs to measure (default: every accepted pair of the registration).
    keep : callable(k, xs, ys) -> bool array, optional
        Which overlap points of tile ``k`` (its pixels) to use, e.g. the matte ones by the truth.

    Returns
    -------
    dict: ``worst`` (largest over pairs of |median over lights of the per-light medians - 1|),
    ``worst_light`` (largest over pairs and lights of |per-light median - 1|), ``pairs`` (per pair:
    tiles, level, worst light, lights, points), ``skipped`` (pairs without enough shared lights or points).
    """
    from pipeline.io.result import open_result  # lazy: pipeline.io.result, loaded when overlap_agreement() runs, not at every command's start
    from scipy import ndimage  # lazy: scipy.ndimage, loaded when overlap_agreement() runs, not at every command's start
    from stitching.harmonise import relight_luminance, rotate_coefficients, shared_lights  # lazy: stitching.harmonise, loaded when overlap_agreement() runs, not at every command's start
    from stitching.harmonise import outside_discs  # lazy: stitching.harmonise, loaded when overlap_agreement() runs, not at every command's start
    from workers.campaign.stitch import tile_lights, tile_spheres  # lazy: workers.campaign.stitch, loaded when overlap_agreement() runs, not at every command's start

    info = res.attrs["stitch"]
    tiles = info["tiles"]
    if pairs is None:
        pairs = [(p["i"], p["j"]) for p in info["pairs"] if p["accepted"]]
    opened = {}

    def tile(k):
        if k not in opened:
            opened[k] = open_result(tiles[k]["result"])
        return opened[k]

    out, skipped = [], 0
    for i, j in pairs:
        ti, tj = tiles[i], tiles[j]
        if not (ti["placed"] and tj["placed"]):
            skipped += 1
            continue
        gy, gx = np.mgrid[3:ti["height"] - 3:step, 3:ti["width"] - 3:step].astype(float)
        pts = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)])
        pj = np.linalg.inv(np.array(tj["transform"])) @ np.array(ti["transform"]) @ pts
        inside = (pj[0] > 3) & (pj[0] < tj["width"] - 4) & (pj[1] > 3) & (pj[1] < tj["height"] - 4)
        inside &= (outside_discs(pts[0], pts[1], tile_spheres(tile(i)))
                   & outside_discs(pj[0], pj[1], tile_spheres(tile(j))))
        if keep is not None:
            inside[inside] &= keep(i, pts[0, inside], pts[1, inside]) & keep(j, pj[0, inside], pj[1, inside])
        use = shared_lights(tile_lights(tile(i), ti["angle"]), tile_lights(tile(j), tj["angle"])) \
            if isinstance(lights, str) else np.asarray(lights, float)
        if inside.sum() < 16 or len(use) < (3 if isinstance(lights, str) else 1):
            skipped += 1
            continue
        vals = []
        for k, t, q in ((i, ti, pts[:, inside]), (j, tj, pj[:, inside])):
            coef = tile(k).array("coefficients")
            x0, y0 = int(q[0].min()), int(q[1].min())
            win = coef[:, y0:int(q[1].max()) + 2, x0:int(q[0].max()) + 2]
            c = np.stack([ndimage.map_coordinates(pl, [q[1] - y0, q[0] - x0], order=1) for pl in win])
            vals.append(relight_luminance(rotate_coefficients(c[:, None], t["angle"])[:, 0] * t["factor"], use))
        per_light = np.median(vals[0] / vals[1], axis=1)
        out.append({"tiles": [ti["name"], tj["name"]], "level": float(abs(np.median(per_light) - 1)),
                    "worst_light": float(np.abs(per_light - 1).max()), "lights": len(use), "points": int(inside.sum())})
    return {"worst": max((p["level"] for p in out), default=0.0),
            "worst_light": max((p["worst_light"] for p in out), default=0.0), "pairs": out, "skipped": skipped}


def _child(spec_json: str) -> None:
    """Run one stitch in this (fresh) process and print its time and memory as JSON."""
    import psutil  # lazy: psutil, loaded when _child() runs, not at every command's start

    from workers.campaign.stitch import stitch_results  # lazy: workers.campaign.stitch, loaded when _child() runs, not at every command's start

    spec = json.loads(spec_json)
    base = psutil.Process().memory_info().rss
    t0 = time.perf_counter()
    stitch_results(spec["paths"], spec["out"], hints=[np.array(h) for h in spec["hints"]],
                   options=StitchOptions(chunk=512))
    wall = time.perf_counter() - t0
    print(json.dumps({"wall": wall, "peak": _hwm(), "base": base}))


def _hwm() -> int:
    """Peak resident memory of this process (bytes): VmHWM, which exec resets. (ru_maxrss does not
    on Linux: a child started by the benchmark would report the parent's size at fork.)"""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    import resource  # lazy: resource, loaded when _hwm() runs, not at every command's start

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


#: simulated ceiling campaign of the benchmark (the preset's 36 lights per tile, all around it)
SIM_SCENE = {"campaign": {"tiles": [4, 4], "tile_size": [128, 128], "position_error": 2.0, "exposure_spread": 0.1,
                          "sphere_radius": 10.0}}
#: materials of the simulator that are Lambertian (no specular lobe): where a per-tile gain can be judged
MATTE = ("stone", "grout")


def sim_agreement(result, folder) -> dict:
    """Registration, gain and overlap numbers of a simulated campaign stitched by ``run_campaign``.

    Neighbours are the edge-sharing pairs of the simulator's tile grid (a corner overlap is a few
    tesserae). Relit luminance is compared (:func:`overlap_agreement`) at the zenith and at the lights
    both tiles of a pair sampled (``shared``), on every pixel and on the matte ones (the truth's
    :data:`MATTE` materials); ``level`` is the median over those lights, ``worst light`` the largest
    single one. Gains are compared with the simulator's tile exposures, relative to the root tile.
    """
    from pipeline.io.result import open_result  # lazy: pipeline.io.result, loaded when sim_agreement() runs, not at every command's start

    res = open_result(result) if not hasattr(result, "attrs") else result
    folder = Path(folder)
    truth = json.loads((folder / "truth" / "tiles.json").read_text())
    names = json.loads((folder / "truth" / "truth.json").read_text())["materials"]
    matte_ids = [int(k) for k, v in names.items() if v in MATTE]
    materials = np.load(folder / "truth" / "materials.npy")
    affines = [np.vstack([np.array(t["affine"]), [0, 0, 1.0]]) for t in truth]
    exposures = [json.loads((folder / t["path"] / "truth" / "truth.json").read_text())["exposure"] for t in truth]

    def matte(k, xs, ys):
        big = affines[k] @ np.stack([xs, ys, np.ones_like(xs)])
        r = np.clip(np.rint(big[1]).astype(int), 0, materials.shape[0] - 1)
        c = np.clip(np.rint(big[0]).astype(int), 0, materials.shape[1] - 1)
        return np.isin(materials[r, c], matte_ids)

    grid = [t["grid"] for t in truth]
    info = res.attrs["stitch"]
    edges = [(p["i"], p["j"]) for p in info["pairs"] if p["accepted"]
             and abs(grid[p["i"]][0] - grid[p["j"]][0]) + abs(grid[p["i"]][1] - grid[p["j"]][1]) == 1]
    zenith = overlap_agreement(res, lights=LIGHTS[:1], pairs=edges, step=2)
    shared = overlap_agreement(res, lights="shared", pairs=edges, step=2)
    shared_matte = overlap_agreement(res, lights="shared", pairs=edges, keep=matte, step=2)
    root = [t["name"] for t in info["tiles"]].index(info["root"])
    gain_err = max(abs(t["gain"] * exposures[k] / exposures[root] - 1)
                   for k, t in enumerate(info["tiles"]) if t["placed"])
    gains = [t["gain"] for t in info["tiles"]]
    after = [abs(r["ratio"] * gains[r["i"]] / gains[r["j"]] - 1) for r in info["gain_ratios"]
             if np.isfinite(r["ratio"])]
    transforms = [a.tolist() for a in affines]
    reg = _errors(res.path, transforms, lights=LIGHTS[:1])
    zenith_truth = [_zenith_vs_truth(open_result(t["result"]), folder / truth[k]["path"], matte_ids)
                    for k, t in enumerate(info["tiles"])]
    return {"tiles": len(truth), "placed": reg["placed"], "px": reg["px"], "deg": reg["deg"],
            "neighbours": len(edges), "zenith": zenith["worst"], "shared": shared["worst"],
            "shared_light": shared["worst_light"], "matte": shared_matte["worst"],
            "matte_light": shared_matte["worst_light"], "skipped": shared_matte["skipped"],
            "gain": gain_err, "pair_after": max(after) if after else 0.0,
            "zenith_truth": [min(zenith_truth), max(zenith_truth)]}


def _zenith_vs_truth(tile, capture: Path, matte_ids) -> float:
    """Median over a tile's matte pixels of its own relit luminance at the zenith over the truth's
    (``exposure x albedo luminance x n_z``), minus 1: how far the tile's PTM extrapolates wrong there."""
    from stitching.harmonise import relight_luminance  # lazy: stitching.harmonise, loaded when _zenith_vs_truth() runs, not at every command's start

    info = json.loads((capture / "truth" / "truth.json").read_text())
    albedo = np.load(capture / "truth" / "albedo.npy").mean(axis=0)
    nz = np.load(capture / "truth" / "normals.npy")[2]
    keep = np.isin(np.load(capture / "truth" / "materials.npy"), matte_ids)
    relit = float(tile.attrs["luminance_scale"]) * relight_luminance(tile.read("coefficients"), LIGHTS[:1])[0]
    return float(np.median(relit[keep] / np.maximum(info["exposure"] * albedo[keep] * nz[keep], 1e-9)) - 1)


def bench_sim(workdir: Path, scene: dict | None = None) -> dict:
    """Simulated `ceiling` campaign (renderer, near lights, spheres), fitted and stitched end to end."""
    from pipeline.simulate import load_scene, render, write_simulation  # lazy: pipeline.simulate, loaded when bench_sim() runs, not at every command's start

    from workers.campaign.run import run_campaign  # lazy: workers.campaign.run, loaded when bench_sim() runs, not at every command's start

    spec = SIM_SCENE if scene is None else scene
    folder = write_simulation(render(load_scene("ceiling", spec)), workdir / "sim-campaign")
    tile = spec["campaign"]["tile_size"][0]
    t0 = time.perf_counter()
    out = run_campaign(folder, workdir / "sim-mosaic.zarr", options=CampaignOptions(fit_chunk=tile // 2))
    wall = time.perf_counter() - t0
    return {"wall": wall, **sim_agreement(out, folder)}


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
        text += [f"Simulated `ceiling` campaign (renderer: near lights at 1250 px with 8 % jitter, 36 free-hand lights per "
                 f"tile all around it at 25-70 degrees elevation, glossy gold and glass, a sphere per tile, 10 % exposure "
                 f"spread, hints 2 px off), {sim['tiles']} tiles fitted by `run_fit` and stitched by `run_campaign`: "
                 f"{sim['placed']}/{sim['tiles']} placed, max corner error {sim['px']:.3f} px, rotation {sim['deg']:.4f} deg; "
                 f"gains within {100 * sim['gain']:.2f} % of the simulator's exposures, worst gain-solve residual "
                 f"{100 * sim['pair_after']:.2f} %; {sim['wall']:.0f} s end to end (fits included).", "",
                 f"After harmonisation, over the {sim['neighbours']} edge-sharing neighbour pairs (median ratio of relit "
                 "luminance over each overlap, spheres left out):", "",
                 markdown_table(["relit at", "pixels", "worst pair, level (%)", "worst pair, single light (%)"], [
                     ["lights both tiles sampled", "matte (stone, grout)", f"{100 * sim['matte']:.2f}",
                      f"{100 * sim['matte_light']:.2f}"],
                     ["lights both tiles sampled", "all", f"{100 * sim['shared']:.2f}", f"{100 * sim['shared_light']:.2f}"],
                     ["zenith", "all", f"{100 * sim['zenith']:.2f}", f"{100 * sim['zenith']:.2f}"]]), "",
                 "Level: the median over the lights both tiles sampled (each tile's lights within 10 degrees of one of "
                 "the other's) of the per-light median ratio. The single-light figures are not a harmonisation error: a "
                 "PTM's misfit of a Lambertian cosine (sqrt(G2)/MV about 2 % on stone) depends on the tile's own light set "
                 "and grows towards grazing light, so two tiles' PTMs differ by a few % at single low lights whatever "
                 "their gains; the zenith is above every tile's highest light (70 degrees), where each PTM extrapolates "
                 f"(there the tiles' PTMs are {100 * sim['zenith_truth'][0]:+.1f} to {100 * sim['zenith_truth'][1]:+.1f} % off the "
                 "truth on matte pixels, each by its own amount); glossy pixels' PTMs differ with the "
                 "highlights each tile saw.", ""]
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
