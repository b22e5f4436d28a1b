"""The stitch of tiles in a store into a mosaic in the store, as tasks on the dask scheduler it is
given (a distributed client's workers, or the threads of this process), read like the algorithm:

1. open the tiles' metadata (attrs, layers, shapes: no pixels) and check they fit together;
2. align: one task per size of overlap for its acceptance threshold, one task per few candidate
   pairs (:data:`PAIRS_PER_TASK`) reading the two tiles' windows around each overlap
   (:mod:`workers.campaign.stitch_tasks`); the global placement is one small solve here
   (:func:`stitching.align.judge_and_place`);
3. harmonise: one task per few placed pairs for their luminance ratios; the gains are one small solve here;
4. the plan (placement, gains, mosaic extent, chunks and the tiles reaching each) is written to
   ``<out>.stitch/plan.json``; a re-run with the same tiles reuses it;
5. one task per region of 2 x 2 output chunks blends level 0 of every layer there and reduces them
   to their chunk of level 1 in memory; one task per chunk of each level above reduces the 2 x 2
   chunks below it (it runs once those are written), every chunk written straight to the store
   with its marker (resumable: :func:`workers.campaign.stitch_tasks.marker_ok`);
6. the OME-Zarr metadata of every layer, the collection, then the root's attrs (the result's
   ``format``, so a mosaic is a result only once whole), and the layout picture and report beside it.

The job holds the tiles' metadata and the pairs, never a tile's pixels: its memory and disk stay
flat with the number of tiles.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import dask
import numpy as np

from pipeline.errors import StitchError
from pipeline.io.result import LAYERS, RESULT_CODEC, finish_attrs
from pipeline.options import StitchOptions
from stitching.align import AlignParams, Alignment, Thresholds, candidate_pairs, footprint_overlap, judge_and_place
from stitching.blend import TileSource, mosaic_extent, tile_bbox
from stitching.harmonise import estimate_gains
from stitching.pyramid import multiscale_attrs, n_levels
from workers.campaign import stitch_owners as so
from workers.campaign import stitch_pairs as sp
from workers.campaign import stitch_tasks as st
from workers.campaign.pyramid import write_collection

logger = logging.getLogger(__name__)

__all__ = ["OUTSIDE_FLAG", "SPHERE_FLAG", "stitch_report", "stitch_tiles"]

OUTSIDE_FLAG = "outside_mosaic"
#: flag bit of the mosaic pixels in a tile's calibration-sphere region (no-data) that no other tile covers
SPHERE_FLAG = "calibration_sphere"


def _read_json(url: str, options) -> dict | None:
    fs, path = st.url_fs(url, options)
    try:
        return json.loads(fs.cat_file(path))
    except (FileNotFoundError, ValueError):
        return None


def _write_bytes(url: str, options, data: bytes) -> None:
    fs, path = st.url_fs(url, options)
    fs.pipe_file(path, data)


def stitch_tiles(tiles, out_url: str, *, options: Mapping | None = None, hints=None,
                 opts: StitchOptions | None = None, names: Sequence[str] | None = None,
                 extra_attrs: Mapping[str, Any] | None = None, pixel_size_mm: float | None = None,
                 base_attrs: Mapping[str, Any] | None = None, progress: Callable[[float, str], None] | None = None,
                 side: Callable[[Any, dict], None] | None = None, scheduler=None) -> dict:
    """Stitch ``tiles`` (:func:`workers.campaign.stitch_tasks.tile_spec` dicts) into the mosaic at ``out_url``.

    ``options``: the store's fsspec options; ``hints``: approximate tile -> mosaic transforms (None
    where unknown); ``base_attrs``: the first tile's attrs the mosaic keeps; ``side(alignment,
    report)``: writes the layout picture and the report (once, when the alignment is made);
    ``scheduler``: what every ``dask.compute`` of the stitch runs on (a distributed ``Client``, a
    scheduler name such as ``"threads"`` or ``"sync"``, or a ``get`` function), given to each call
    and never set in dask's config, so stitches on different clients in one process do not cross;
    None: dask's default scheduler.
    Returns the stitch report with ``timings`` (seconds, bytes read and written per step).
    """
    opts = opts if opts is not None else StitchOptions()
    report = progress or (lambda f, s: None)
    names = list(names) if names is not None else [Path(t["url"]).name.removesuffix(".zarr") for t in tiles]
    timings: dict[str, dict] = {}
    identity = hashlib.sha1(json.dumps([[t["url"], t["token"]] for t in tiles] + [opts.to_dict()],
                                       sort_keys=True, default=str).encode()).hexdigest()[:16]
    state = f"{out_url.rstrip('/')}.stitch"
    plan = _read_json(f"{state}/plan.json", options)
    if plan is None or plan.get("identity") != identity:
        plan = _make_plan(tiles, names, hints, opts, options, identity, state, out_url, timings, report, side,
                          scheduler)
        _write_bytes(f"{state}/plan.json", options, json.dumps(plan).encode())
    else:
        logger.info("resuming the stitch of %s from its plan", out_url)
    _run_chunks(plan, timings, report, scheduler)
    _finish(plan, tiles, opts, base_attrs, extra_attrs, pixel_size_mm)
    fs, path = st.url_fs(state, options)
    fs.rm(path, recursive=True)
    info = plan["report"]
    info["timings"] = timings
    info["mosaic_px"] = int(plan["shape"][0]) * int(plan["shape"][1])
    report(1.0, "stitched")
    return info


#: candidate or placed pairs registered (or harmonised) by one task: the pairs of neighbouring tiles,
#: their windows decoded once by the process, and an eighth of the tasks for the scheduler
PAIRS_PER_TASK = 8


def _compute(steps: dict[str, list], timings: dict, scheduler, wall: str) -> dict[str, list]:
    """Run every step's ``tasks`` (dask delayed) in one ``dask.compute`` on ``scheduler`` (a step's
    tasks may depend on an earlier step's); record each step's tasks, their seconds and bytes, and
    the wall time of the whole under ``wall``. Returns each step's results."""
    t0 = time.perf_counter()
    tasks = [t for ts in steps.values() for t in ts]
    results = list(dask.compute(*tasks, scheduler=scheduler)) if tasks else []
    out, start = {}, 0
    for step, ts in steps.items():
        out[step] = results[start:start + len(ts)]
        start += len(ts)
        infos = [r[1] if isinstance(r, tuple) else r for r in out[step]]
        timings[step] = {"tasks": len(ts), "task_seconds": sum(i["seconds"] for i in infos),
                         "read": sum(i["read"] for i in infos), "written": sum(i["written"] for i in infos)}
    timings[wall]["wall"] = time.perf_counter() - t0
    return out


def _named(fn, run: str):
    """``fn`` as a maker of dask tasks keyed ``<fn>-<run>-<n>``, ``n`` counting up in the order they
    are made (neighbouring pairs and regions one after the other): dask orders tasks that depend on
    nothing by their keys (the highest first), so a worker takes neighbours one after the other and
    finds the tiles it decoded for the last one still in its cache."""
    task, count = dask.delayed(fn, pure=False), itertools.count()
    return lambda *args: task(*args, dask_key_name=f"{fn.__name__}-{run}-{next(count):06d}")


def _batches(pairs: list) -> list[list]:
    """``pairs`` ((i, j, ...), neighbours next to each other) cut into runs of :data:`PAIRS_PER_TASK`."""
    return [pairs[k:k + PAIRS_PER_TASK] for k in range(0, len(pairs), PAIRS_PER_TASK)]


def _their_tiles(batch: list, tiles: list) -> dict:
    """The tiles ``batch``'s pairs name (index -> tile spec)."""
    return {k: tiles[k] for k in sorted({k for pair in batch for k in pair[:2]})}


def _align(tiles, hints, p: AlignParams, opts: StitchOptions, options, timings, report, scheduler, run: str):
    """Step 2: thresholds and pairs as tasks of one graph (a batch of pairs waits only for the
    thresholds of its sizes of overlap), the placement here."""
    shapes = [tuple(t["shape"]) for t in tiles]
    hints = list(hints) if hints is not None else [None] * len(tiles)
    candidates = candidate_pairs(shapes, hints, p.min_overlap)
    params = {k: getattr(p, k) for k in AlignParams.__dataclass_fields__}
    size_key = {pair: Thresholds.key(footprint_overlap(shapes[pair[0]], shapes[pair[1]], t))
                for pair, t in candidates.items() if t is not None}
    thr_task = _named(sp.threshold_task, run)
    thr = {key: thr_task(tiles, options, key, params, opts.sigma) for key in sorted(set(size_key.values()))}
    pair = _named(sp.pair_batch_task, run)
    # the pairs of one size of overlap together (a batch then waits for one threshold), in tile order
    order = sorted(candidates, key=lambda ij: (ij not in size_key, size_key.get(ij, (0, 0)), ij))
    batches = _batches([(i, j, None if candidates[(i, j)] is None else candidates[(i, j)].tolist()) for i, j in order])
    centres = None if any(h is None for h in hints) else [so.tile_centre(s, h) for s, h in zip(shapes, hints)]
    tasks = []
    for b, owner in zip(batches, so.batch_owners(batches, centres, so.workers_of(scheduler))):
        with so.pinned(owner):
            tasks.append(pair(_their_tiles(b, tiles), options, b, params, opts.sigma,
                              *[thr[k] for k in sorted({size_key[(i, j)] for i, j, _ in b if (i, j) in size_key})]))
    found = _compute({"thresholds": list(thr.values()), "registration": tasks}, timings, scheduler,
                     wall="registration")
    known = {tuple(r["key"]): (r["threshold"], r["scores"]) for r in found["thresholds"]}
    report(0.1, "thresholds")
    thresholds = Thresholds(None, p, known=known,
                            compute=lambda key: _threshold_here(tiles, options, key, params, opts.sigma))
    by_pair = dict(zip(order, [m for ms, _ in found["registration"] for m in ms]))
    matches = [by_pair[ij] for ij in candidates]
    alignment = judge_and_place(matches, candidates, shapes, hints, thresholds, p)
    if not alignment.placement.placed:
        raise StitchError("no tile could be placed; check the campaign's positions and overlaps")
    report(0.35, "placement")
    return alignment


def _threshold_here(tiles, options, key, params, sigma):
    """A threshold no task measured (the overlap a pair without a hint was found to have), here."""
    r = sp.threshold_task(tiles, options, key, params, sigma)
    return r["threshold"], r["scores"]


def _gains(tiles, alignment, opts: StitchOptions, basis: str, options, timings, scheduler, run: str
           ) -> tuple[np.ndarray, list]:
    """Step 3: tasks of a few placed pairs each (neighbours together) for their ratios; the gains
    solved here."""
    pl = alignment.placement
    if not opts.gains:
        return np.ones(len(tiles)), []
    gain = _named(sp.gain_batch_task, run)
    order = sorted(range(len(pl.used)), key=lambda k: (pl.used[k].i, pl.used[k].j))
    batches = _batches([(m.i, m.j, m.transform.tolist(), pl.angle(m.i), pl.angle(m.j))
                        for m in (pl.used[k] for k in order)])
    centres = {k: so.tile_centre(tiles[k]["shape"], pl.transforms[k]) for k in pl.placed}
    tasks = []
    for b, owner in zip(batches, so.batch_owners(batches, centres, so.workers_of(scheduler))):
        with so.pinned(owner):
            tasks.append(gain(_their_tiles(b, tiles), options, b, basis))
    found = _compute({"gains": tasks}, timings, scheduler, wall="gains")["gains"]
    by_pair = dict(zip(order, [r for rs, _ in found for r in rs]))
    ratios = [(m.i, m.j, by_pair[k]["ratio"], by_pair[k]["pixels"], by_pair[k]["lights"])
              for k, m in enumerate(pl.used)]
    return estimate_gains(len(tiles), [r[:4] for r in ratios], root=pl.root), ratios


def _make_plan(tiles, names, hints, opts: StitchOptions, options, identity, state, out_url, timings, report,
               side, scheduler) -> dict:
    """Steps 2-4: align, harmonise and lay out the chunks; the plan every chunk task is given."""
    p = AlignParams(min_overlap=opts.min_overlap, max_residual=opts.max_residual, max_shift=opts.max_shift)
    run = uuid.uuid4().hex[:12]
    alignment = _align(tiles, hints, p, opts, options, timings, report, scheduler, run)
    pl = alignment.placement
    basis = tiles[0]["basis"]
    probe = [TileSource(np.empty((0,) + tuple(tiles[k]["shape"])), pl.transforms[k]) for k in pl.placed]
    shape, shift = mosaic_extent(probe)
    grid = _grid(out_url, options, shape, opts, tiles)
    with ThreadPoolExecutor(1) as pool:  # the output's empty arrays made here while the tasks harmonise
        made = pool.submit(_create_output, grid, tiles)
        gains, ratios = _gains(tiles, alignment, opts, basis, options, timings, scheduler, run)
        made.result()
    scales = np.array([t["scale"] for t in tiles])
    out_scale = float(max(gains[k] * scales[k] for k in pl.placed))
    factors = {k: float(gains[k] * scales[k] / out_scale) for k in pl.placed}
    report(0.45, "gains")
    transforms = {k: shift @ pl.transforms[k] for k in pl.placed}
    flag_bits = dict(tiles[0]["flag_bits"] or {})
    if OUTSIDE_FLAG not in flag_bits:
        flag_bits[OUTSIDE_FLAG] = (max(flag_bits.values()) + 1) if flag_bits else 0
    if any(tiles[k]["exclude"] for k in pl.placed) and SPHERE_FLAG not in flag_bits:
        flag_bits[SPHERE_FLAG] = max(flag_bits.values()) + 1
    root_thr = tiles[pl.root]["thresholds"]
    mosaic_thr = [t * factors[pl.root] for t in root_thr] if root_thr is not None else tiles[0]["thresholds"]
    info = stitch_report(alignment, names, [t["url"] for t in tiles], [tuple(t["shape"]) for t in tiles],
                         transforms, gains, factors, ratios, opts, shift)
    if side is not None:
        side(alignment, info)
    layers = grid["layers"]
    keep = ("url", "token", "shape", "exclude")  # what a chunk task needs of a tile (no lights: many chunks)
    placed = [{**{f: tiles[k][f] for f in keep}, "transform": transforms[k].tolist(), "factor": factors[k],
               "angle": pl.angle(k)} for k in pl.placed]
    return {**grid, "identity": identity, "id": identity, "markers": f"{state}/chunks", "basis": basis,
            "feather": float(opts.feather or 1e9), "tiles": placed,
            "chunks": _chunk_reach(placed, shape, grid["chunk"]),
            "lead": {name: list(tiles[0]["lead"][name]) for name in layers},
            "classify": "classes" in layers and "mean" in layers and root_thr is not None,
            "thresholds": mosaic_thr, "flag_bits": flag_bits, "outside_value": 1 << int(flag_bits[OUTSIDE_FLAG]),
            "sphere_value": 1 << int(flag_bits[SPHERE_FLAG]) if SPHERE_FLAG in flag_bits else 0,
            "luminance_scale": out_scale, "report": info}


def _grid(out_url: str, options, shape, opts: StitchOptions, tiles) -> dict:
    """The output's arrays: where, the mosaic's shape, its chunk, levels and layers."""
    c = int(opts.chunk)
    levels = n_levels(shape, c)
    if opts.max_levels is not None:
        levels = max(1, min(levels, int(opts.max_levels)))
    return {"out": out_url, "options": dict(options or {}), "shape": list(shape), "chunk": c, "levels": levels,
            "layers": list(tiles[0]["layers"])}


def _chunk_reach(placed: list[dict], shape, c: int) -> dict[str, list[int]]:
    """Per output chunk ``"cy.cx"``, the placed tiles whose box (2 px wider) reaches it."""
    boxes = [tile_bbox(t["shape"], np.asarray(t["transform"])) for t in placed]
    chunks = {}
    for cy in range(-(-shape[0] // c)):
        for cx in range(-(-shape[1] // c)):
            chunks[f"{cy}.{cx}"] = [n for n, (x0, x1, y0, y1) in enumerate(boxes)
                                    if x0 - 2 < (cx + 1) * c and x1 + 2 > cx * c and y0 - 2 < (cy + 1) * c
                                    and y1 + 2 > cy * c]
    return chunks


def _level_shapes(plan: dict) -> list[tuple[int, int]]:
    rows, cols = plan["shape"]
    out = []
    for _ in range(plan["levels"]):
        out.append((rows, cols))
        rows, cols = (rows + 1) // 2, (cols + 1) // 2
    return out


def _create_output(plan: dict, tiles) -> None:
    """Every layer's levels as empty arrays (metadata only: the chunk tasks fill them); ``plan``:
    at least its :func:`_grid`."""
    group, _ = st.open_group(plan["out"], plan["options"], mode="w")
    c = plan["chunk"]
    lead = tiles[0]["lead"]
    for name in plan["layers"]:
        node = group.create_group(name)
        dims = (("c",) if lead[name] else ()) + ("y", "x")
        for k, (rows, cols) in enumerate(_level_shapes(plan)):
            shape = tuple(lead[name]) + (rows, cols)
            node.create_array(str(k), shape=shape, chunks=shape[:-2] + (min(c, rows), min(c, cols)),
                              dtype=LAYERS[name][1], fill_value=0, compressors=RESULT_CODEC, dimension_names=dims)


def _regions(plan: dict, slim: dict, run: str, workers) -> tuple[dict[tuple[int, int], Any], dict]:
    """The region tasks (:func:`workers.campaign.stitch_tasks.region_task`), by their chunk of level 1,
    and the worker each is meant for (:func:`workers.campaign.stitch_owners.region_owners`)."""
    region = _named(st.region_task, run)
    rows, cols = plan["shape"]
    span = 2 * plan["chunk"]
    # made from the last region back: dask takes them from the highest key, the first region, on,
    # and the edge's smaller regions come last
    cells = {(ry, rx): st.region_cells(plan, ry, rx)
             for ry in reversed(range(-(-rows // span))) for rx in reversed(range(-(-cols // span)))}
    owners = so.region_owners(plan, cells, workers)
    tasks = {}
    for (ry, rx), cs in cells.items():
        keys = [f"{cy}.{cx}" for cy, cx in cs]
        used = sorted({n for key in keys for n in plan["chunks"][key]})
        index = {n: m for m, n in enumerate(used)}
        reach = {key: [index[n] for n in plan["chunks"][key]] for key in keys}
        with so.pinned(owners[(ry, rx)]):
            tasks[(ry, rx)] = region(slim, [plan["tiles"][n] for n in used], reach, ry, rx)
    return tasks, owners


def _pyramid(plan: dict, slim: dict, run: str, below: dict, owners: dict) -> list:
    """The pyramid tasks of levels 2 and above (:func:`workers.campaign.stitch_tasks.pyramid_task`), each
    after the 2 x 2 tasks of the level below (``below``: the regions, by their chunk of level 1) and
    meant for the worker most of those are meant for (``owners``; free when they all are): it finds
    their chunks in that process's cache of written chunks."""
    pyramid = _named(st.pyramid_task, run)
    c, every = plan["chunk"], []
    for level, (rows, cols) in enumerate(_level_shapes(plan)[2:], start=2):
        here, pins = {}, {}
        for cy in range(-(-rows // c)):
            for cx in range(-(-cols // c)):
                under = [(y, x) for y in (2 * cy, 2 * cy + 1) for x in (2 * cx, 2 * cx + 1) if (y, x) in below]
                votes = [owners[u] for u in under]
                meant = [v for v in votes if v]  # not None, nor free
                pins[(cy, cx)] = max(meant, key=meant.count) if meant else (votes[0] if votes else None)
                with so.pinned(pins[(cy, cx)]):
                    here[(cy, cx)] = pyramid(slim, level, cy, cx, *[below[u] for u in under])
        every += list(here.values())
        below, owners = here, pins
    return every


def _run_chunks(plan: dict, timings: dict, report, scheduler) -> None:
    """Step 5: the region and pyramid tasks, as one graph (a level's chunk runs once its 4 are written).
    A task is given what it needs of the plan and the tiles as its own arguments, not as nodes of the
    graph: it depends on no other task's data, so the scheduler may run it on any worker."""
    run = uuid.uuid4().hex[:12]
    slim = {k: v for k, v in plan.items() if k not in ("tiles", "chunks", "report")}
    regions, owners = _regions(plan, slim, run, so.workers_of(scheduler))
    every = list(regions.values()) + _pyramid(plan, slim, run, regions, owners)
    report(0.5, "blend")
    t0 = time.perf_counter()
    results = list(dask.compute(*every, scheduler=scheduler))
    wall = time.perf_counter() - t0
    infos = [i for r in results for i in (r if isinstance(r, list) else [r])]
    n_regions = sum(isinstance(r, list) for r in results)
    for step, pick, tasks in (("blend", lambda i: i["level"] == 0, n_regions),
                              ("pyramid", lambda i: i["level"] > 0, len(results) - n_regions)):
        mine = [i for i in infos if pick(i)]
        timings[step] = {"tasks": tasks, "chunks": len(mine), "skipped": sum(i["skipped"] for i in mine),
                         "task_seconds": sum(i["seconds"] for i in mine), "read": sum(i["read"] for i in mine),
                         "written": sum(i["written"] for i in mine)}
    timings["blend+pyramid"] = {"wall": wall}
    report(0.95, "pyramid")


def _finish(plan: dict, tiles, opts: StitchOptions, base_attrs, extra_attrs, pixel_size_mm) -> None:
    """Step 6: the layers' OME-Zarr metadata, the collection, then the root's attrs (last)."""
    group, _ = st.open_group(plan["out"], plan["options"], mode="r+")
    for name in plan["layers"]:
        node = group[name]
        node.attrs.update({"ome": multiscale_attrs(name, 3 if tiles[0]["lead"][name] else 2, plan["levels"],
                                                   pixel_size_mm=pixel_size_mm), **tiles[0]["layer_attrs"][name]})
    write_collection(group, plan["layers"])
    attrs = {k: v for k, v in dict(base_attrs or {}).items() if k not in ("format", "tessera_version", "height", "width")}
    info = plan["report"]
    info.update(pixel_size_mm=pixel_size_mm)
    attrs.update({"luminance_scale": plan["luminance_scale"], "thresholds": plan["thresholds"],
                  "flag_bits": plan["flag_bits"], "source": [t["url"] for t in tiles], "stitch": info,
                  **dict(extra_attrs or {})})
    finish_attrs(group, attrs, height=plan["shape"][0], width=plan["shape"][1])


def stitch_report(alignment: Alignment, names, paths, shapes, transforms, gains, factors, ratios, opts: StitchOptions,
                  shift) -> dict[str, Any]:
    """The ``stitch`` attr (and ``stitch.json``): tiles, pairs, gains, options."""
    pl = alignment.placement
    entries = []
    for k, name in enumerate(names):
        h, w = shapes[k]
        entry = {"name": name, "result": str(paths[k]), "height": h, "width": w, "placed": k in transforms}
        if k in transforms:
            entry.update({"transform": np.round(transforms[k], 9).tolist(), "angle": pl.angle(k),
                          "gain": float(gains[k]), "factor": factors[k]})
        entries.append(entry)
    pairs = [{"i": m.i, "j": m.j, "tiles": [names[m.i], names[m.j]], "method": m.method, "score": m.score,
              "overlap": m.overlap, "accepted": m.accepted, "reason": m.reason,
              "residual": pl.residuals.get((m.i, m.j))} for m in alignment.matches]
    return {
        "tiles": entries,
        "unplaced": [names[k] for k in pl.unplaced],
        "root": names[pl.root],
        "threshold": alignment.threshold,
        "null_score_median": float(np.median(alignment.null_scores)) if alignment.null_scores.size else None,
        "pairs": pairs,
        "gain_ratios": [{"i": i, "j": j, "ratio": r, "pixels": c, "lights": nl} for i, j, r, c, nl in ratios],
        "mosaic_shift": np.round(shift, 9).tolist(),
        "options": opts.to_dict(),
        "layout": "layout.png",
    }
