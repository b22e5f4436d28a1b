"""The stitch's tasks, as they run on the dask workers: each reads only the windows of the tiles it
needs straight from the store and writes its part of the mosaic straight to the store.

* :func:`threshold_task`: the acceptance threshold of one size of overlap (random strips of a few
  tiles, :func:`stitching.align.threshold_for`);
* :func:`pair_task`: one candidate pair registered on the windows of the two tiles around their
  expected overlap (the whole tiles only when the pair has no hint, or its hint fails and feature
  matching is tried);
* :func:`gain_task`: one placed pair's luminance ratio over its overlap (:func:`stitching.harmonise.pair_ratio`);
* :func:`pair_batch_task`, :func:`gain_batch_task`: a few of those pairs in one task (the pairs of
  neighbouring tiles: their windows decoded once by the process, fewer tasks for the scheduler);
* :func:`region_task`: the 2 x 2 output chunks of level 0 under one chunk of level 1, every layer
  at once (each tile's footprint on a chunk made once, :func:`stitching.blend.footprint`), and that
  chunk of level 1 reduced from them in memory;
* :func:`pyramid_task`: one chunk of level ``k`` (2 or more) of every layer from the 2 x 2 chunks of
  level ``k - 1`` read back from the store.

A chunk task writes, after its chunks, a marker (:func:`write_marker`) holding the CRC-32 of every
chunk object it wrote; a task finding its marker with every chunk matching it (:func:`marker_ok`)
does nothing, so a stitch re-run resumes from the chunks already written and checked, and a chunk
cut short (its bytes do not match) is made again. Tasks return small dicts (seconds, bytes read and
written), never arrays.

A tile or mosaic is named by a URL (``s3://...``; a local path or ``file://`` for a folder every
worker sees) with the store's fsspec options; a task reads all the windows it needs, and writes all
the chunks it makes, in one round trip through :mod:`workers.campaign.stitch_store`, which counts the bytes.
"""

from __future__ import annotations

import hashlib
import json
import time
import zlib
from collections import OrderedDict
from functools import partial

import numpy as np

from pipeline.cuts import classify
from pipeline.io.result import LAYERS, Result
from pipeline.normals import renormalise
from pipeline.rbf import model_of
from stitching.align import AlignParams, Features, Thresholds, footprint_overlap, register_candidate, threshold_for
from stitching.blend import TileSource, blend_block, footprint
from stitching.harmonise import harmonise_layer, overlap_points, pair_ratio, tile_directions
from pipeline.pyramid import downsample_block
from stitching.pyramid import DOWNSAMPLE
from stitching.registration import registration_layer
from workers.campaign.stitch_store import CountingStore, on_worker, open_group, read_windows, url_fs, write_regions

__all__ = ["CountingStore", "open_group", "threshold_task", "pair_task", "gain_task", "pair_batch_task",
           "gain_batch_task", "region_task", "region_cells", "pyramid_task", "marker_ok", "write_marker",
           "chunk_key", "tile_spec", "url_fs", "on_worker"]

# ---------------------------------------------------------------------------------- registration

class _StoreLayers:
    """Registration layers of whole tiles read from the store on demand (a few kept: bounded memory)."""

    def __init__(self, tiles: list[dict], options, sigma: float, cache: int = 3):
        self.tiles, self.options, self.sigma, self.size = tiles, options, sigma, cache
        self.cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self.read = 0

    def __len__(self) -> int:
        return len(self.tiles)

    def window(self, k: int, box=None) -> np.ndarray:
        """Tile ``k``'s registration layer over ``box`` (r0, r1, c0, c1; default the whole tile)."""
        return self.windows([(k, box)])[0]

    def windows(self, wanted) -> list[np.ndarray]:
        """The registration layers of tiles ``k`` over their ``box`` for each ``(k, box)``, read at once."""
        boxes = [(self.tiles[k], box or (0, self.tiles[k]["shape"][0], 0, self.tiles[k]["shape"][1]))
                 for k, box in wanted]
        images, read = read_windows([(t["url"], t["token"], t["reg"], (Ellipsis, slice(r0, r1), slice(c0, c1)))
                                     for t, (r0, r1, c0, c1) in boxes], self.options)
        self.read += read
        return [registration_layer(image, sigma=self.sigma, exclude=[(cx - c0, cy - r0, r) for cx, cy, r in t["exclude"]])
                for image, (t, (r0, _, c0, _)) in zip(images, boxes)]

    def __getitem__(self, k: int) -> np.ndarray:
        k = int(k)
        if k not in self.cache:
            self.cache[k] = self.window(k)
            while len(self.cache) > self.size:
                self.cache.popitem(last=False)
        self.cache.move_to_end(k)
        return self.cache[k]


def threshold_task(tiles: list[dict], options, key, params: dict, sigma: float) -> dict:
    """The null threshold of overlaps of ``key`` (rows, cols) px from a few of ``tiles``."""
    on_worker()
    t0 = time.perf_counter()
    layers = _StoreLayers(tiles, options, sigma)
    threshold, scores = threshold_for(layers, tuple(key), AlignParams(**params))
    return {"key": tuple(key), "threshold": threshold, "scores": scores, "seconds": time.perf_counter() - t0,
            "read": layers.read, "written": 0}


def _window_around(shape_a, shape_b, t_ab, margin: int) -> tuple[int, int, int, int]:
    """The box (r0, r1, c0, c1) of tile a holding tile b's footprint (``t_ab``: b -> a) and ``margin``."""
    h, w = shape_b
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float).T
    xy = (np.asarray(t_ab, float) @ corners)[:2]
    c0 = max(0, int(np.floor(xy[0].min())) - margin)
    c1 = min(shape_a[1], int(np.ceil(xy[0].max())) + 1 + margin)
    r0 = max(0, int(np.floor(xy[1].min())) - margin)
    r1 = min(shape_a[0], int(np.ceil(xy[1].max())) + 1 + margin)
    return r0, r1, c0, c1


def _shift(box) -> np.ndarray:
    return np.array([[1.0, 0, -box[2]], [0, 1.0, -box[0]], [0, 0, 1.0]])


def pair_task(tiles: dict, options, i: int, j: int, seed_t, known: dict, params: dict, sigma: float):
    """Register tile ``j`` onto tile ``i`` (``tiles``: index -> tile spec); returns
    ``(PairMatch or None, info)``. ``known``: the thresholds already measured, by size."""
    on_worker()
    t0 = time.perf_counter()
    p = AlignParams(**params)
    order = sorted(tiles)
    layers = _StoreLayers([tiles[k] for k in order], options, sigma, cache=2)
    index = {k: n for n, k in enumerate(order)}
    shapes = {k: tuple(tiles[k]["shape"]) for k in tiles}

    class _ByIndex:  # the pair's whole layers, by tile index (read only if feature matching is tried)
        def __getitem__(self, k):
            return layers[index[k]]

    whole = _ByIndex()
    thresholds = Thresholds(None, p, known=known, compute=lambda key: threshold_for(
        _StoreLayers([tiles[k] for k in order], options, sigma), key, p))
    windows = None
    if seed_t is not None:
        seed_t = np.asarray(seed_t, float)
        size = footprint_overlap(shapes[i], shapes[j], seed_t)
        # the high-pass (4 sigma each side) and the search reach this far outside the overlap
        margin = int(np.ceil(4 * sigma + p.search(size))) + 8
        box_i = _window_around(shapes[i], shapes[j], seed_t, margin)
        box_j = _window_around(shapes[j], shapes[i], np.linalg.inv(seed_t), margin)
        windows = (*layers.windows([(index[i], box_i), (index[j], box_j)]), _shift(box_i), _shift(box_j))
    match = register_candidate(whole, shapes, i, j, seed_t, thresholds, Features(whole, 2), p, windows=windows)
    return match, {"seconds": time.perf_counter() - t0, "read": layers.read, "written": 0}


def _sample_box(shape, pts: np.ndarray) -> tuple:
    """The selection of a (C, Y, X) or (Y, X) array of tile ``shape`` (rows, cols) that holds the
    points ``pts`` (2, n) = (x, y) and their bilinear neighbours."""
    xs, ys = pts
    h, w = shape
    x0, x1 = max(0, int(np.floor(xs.min()))), min(w, int(np.ceil(xs.max())) + 2)
    y0, y1 = max(0, int(np.floor(ys.min()))), min(h, int(np.ceil(ys.max())) + 2)
    return (Ellipsis, slice(y0, y1), slice(x0, x1))


def _sample(window: np.ndarray, selection: tuple, pts: np.ndarray) -> np.ndarray:
    """Bilinear samples (float64) at points ``pts`` (2, n) = (x, y) of the tile's window read at
    ``selection`` (:func:`_sample_box`): (C, n) or (n,). Every plane at once, with the arithmetic of
    ``scipy.ndimage.map_coordinates(order=1, mode="nearest")`` (its weights and the order of its
    sums), so the samples are equal to its, bit for bit."""
    xs, ys = pts[0] - selection[2].start, pts[1] - selection[1].start
    win = np.asarray(window)
    planes = win.reshape((-1,) + win.shape[-2:])
    h, w = planes.shape[-2:]
    x0, y0 = np.floor(xs), np.floor(ys)
    wx0, wy0 = 1.0 - (xs - x0), 1.0 - (ys - y0)
    wx1, wy1 = 1.0 - wx0, 1.0 - wy0
    x0, y0 = x0.astype(np.intp), y0.astype(np.intp)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)

    def at(yy, xx):
        return planes[:, yy, xx].astype(np.float64)

    out = at(y0, x0) * wy0 * wx0 + at(y0, x1) * wy0 * wx1 + at(y1, x0) * wy1 * wx0 + at(y1, x1) * wy1 * wx1
    return out if win.ndim == 3 else out[0]


def gain_task(tile_i: dict, tile_j: dict, options, transform_ij, angle_i: float, angle_j: float, basis: str) -> dict:
    """The luminance ratio of tiles i and j over their overlap (the pair's ``transform_ij``: j -> i)."""
    on_worker()
    t0 = time.perf_counter()
    pts = overlap_points(tuple(tile_i["shape"]), tuple(tile_j["shape"]), np.asarray(transform_ij, float),
                         exclude_i=tile_i["exclude"], exclude_j=tile_j["exclude"])
    ratio, count, n_lights, read = float("nan"), 0, 0, 0
    if pts is not None:
        pairs = (tile_i, tile_j)
        model = model_of({"basis": basis, "basis_model": tile_i.get("model")})
        names = ("coefficients", "rgb", "g2", "mean") if model is not None else ("coefficients", "g2", "mean")
        wanted = [(t, n, pt, _sample_box(t["shape"], pt)) for t, pt in zip(pairs, pts) for n in names if n in t["layers"]]
        windows, read = read_windows([(t["url"], t["token"], n, box) for t, n, _, box in wanted], options)
        samples = [{n: _sample(w, box, pt) for (t, n, pt, box), w in zip(wanted, windows) if t is tile} for tile in pairs]
        ratio, count, n_lights = pair_ratio(
            samples[0], samples[1], lights_i=tile_directions(tile_i["lights"], tile_i["positions"], angle_i),
            lights_j=tile_directions(tile_j["lights"], tile_j["positions"], angle_j), angle_i=angle_i,
            angle_j=angle_j, basis=basis, scale_i=tile_i["scale"], scale_j=tile_j["scale"], model=model)
    return {"ratio": ratio, "pixels": count, "lights": n_lights, "seconds": time.perf_counter() - t0,
            "read": read, "written": 0}


def _summed(infos) -> dict:
    return {k: sum(i[k] for i in infos) for k in ("seconds", "read", "written")}


def pair_batch_task(tiles: dict, options, pairs: list, params: dict, sigma: float, *found) -> tuple[list, dict]:
    """Register each ``(i, j, seed_t)`` of ``pairs`` (:func:`pair_task`; ``tiles``: index -> spec of
    the tiles they name), one task for a few pairs sharing tiles; ``found``: the :func:`threshold_task`
    results of the sizes of overlap they need. Returns ``([PairMatch or None], info)``."""
    known = {tuple(r["key"]): (r["threshold"], r["scores"]) for r in found}
    done = [pair_task({i: tiles[i], j: tiles[j]}, options, i, j, seed_t, known, params, sigma)
            for i, j, seed_t in pairs]
    return [m for m, _ in done], _summed([info for _, info in done])


def gain_batch_task(tiles: dict, options, pairs: list, basis: str) -> tuple[list, dict]:
    """The ratio of each ``(i, j, transform_ij, angle_i, angle_j)`` of ``pairs`` (:func:`gain_task`),
    one task for a few pairs sharing tiles. Returns ``([gain_task's dict], info)``."""
    done = [gain_task(tiles[i], tiles[j], options, t, a_i, a_j, basis) for i, j, t, a_i, a_j in pairs]
    return done, _summed(done)


# ---------------------------------------------------------------------------------- chunks

def chunk_key(layer: str, level: int, ndim: int, cy: int, cx: int) -> str:
    """The store key of chunk (cy, cx) of a layer's level (zarr v3's default chunk key encoding)."""
    return f"{layer}/{level}/c/" + ("0/" if ndim == 3 else "") + f"{cy}/{cx}"


def _marker_path(plan: dict, level: int, cy: int, cx: int) -> str:
    return f"{plan['markers']}/{level}/{cy}.{cx}.json"


def marker_ok(plan: dict, level: int, cy: int, cx: int) -> dict | None:
    """The chunk's marker when it is there and every chunk object it names matches its CRC-32
    (an object the marker says is absent, a chunk of fill values, must be absent); else None."""
    fs, root = url_fs(plan["out"], plan["options"])
    try:
        marker = json.loads(fs.cat_file(url_fs(_marker_path(plan, level, cy, cx), plan["options"])[1]))
    except (FileNotFoundError, ValueError):
        return None
    if marker.get("plan") != plan["id"]:
        return None
    root = root.rstrip("/")
    for key, crc in marker.get("chunks", {}).items():
        try:
            data = fs.cat_file(f"{root}/{key}")
        except FileNotFoundError:
            data = None
        if (data is None) != (crc is None) or (data is not None and zlib.crc32(data) != crc):
            return None
    return marker


def write_marker(plan: dict, level: int, cy: int, cx: int, store: CountingStore, keys: list[str]) -> dict:
    """Write the marker of a chunk whose objects ``keys`` were just written through ``store``."""
    fs, path = url_fs(_marker_path(plan, level, cy, cx), plan["options"])
    marker = {"plan": plan["id"], "chunks": {k: store.crcs.get(k) for k in keys}}
    fs.pipe_file(path, json.dumps(marker).encode())
    return marker


def _harmonised(name: str, tile: dict, basis: str):
    return partial(harmonise_layer, name, factor=tile["factor"], angle=tile["angle"], basis=basis)


class _ReadAhead:
    """A window of a tile's layer read ahead, sliced in the tile's own pixels as
    :func:`stitching.blend.blend_block` slices its sources (``[..., rows, cols]``)."""

    def __init__(self, data: np.ndarray, tile_shape, origin: tuple[int, int]):
        self.data, self.origin = data, origin
        self.shape = tuple(data.shape[:-2]) + tuple(tile_shape)

    def __getitem__(self, key):
        _, rows, cols = key
        y0, x0 = self.origin
        return self.data[..., rows.start - y0:rows.stop - y0, cols.start - x0:cols.stop - x0]


def _blend_chunk(plan: dict, tiles: list[dict], box) -> tuple[dict[str, np.ndarray], int]:
    """Every layer of the mosaic over ``box``, from the tiles that reach it; and the bytes read."""
    feather = plan["feather"]
    fps = [footprint(tuple(t["shape"]), np.asarray(t["transform"], float), box, feather=feather, exclude=t["exclude"])
           for t in tiles]
    reach = [(t, fp) for t, fp in zip(tiles, fps) if fp is not None]
    names = [n for n in plan["layers"] if not (n == "classes" and plan["classify"])]
    wanted = [(t, fp, n) for t, fp in reach for n in names]
    windows, read = read_windows([(t["url"], t["token"], n, (Ellipsis, slice(*fp.window[:2]), slice(*fp.window[2:])))
                                  for t, fp, n in wanted], plan["options"])
    ahead = {(id(t), n): _ReadAhead(w, t["shape"], (fp.window[0], fp.window[2])) for (t, fp, n), w in zip(wanted, windows)}
    out = {}
    for name in names:
        sources = [TileSource(ahead[(id(t), name)], np.asarray(t["transform"], float), _harmonised(name, t, plan["basis"]),
                              exclude=t["exclude"], exclude_value=plan["sphere_value"] if name == "flags" else 0)
                   for t, _ in reach]
        nearest = name in ("classes", "flags")
        values, _ = blend_block(sources, box, mode="nearest" if nearest else "feather", feather=feather,
                                dtype=np.dtype(LAYERS[name][1]), fill=plan["outside_value"] if name == "flags" else 0,
                                footprints=[fp for _, fp in reach])
        if not reach:  # nothing reaches the chunk: every channel is the fill
            values = np.broadcast_to(values, tuple(plan["lead"][name]) + values.shape).copy()
        out[name] = renormalise(values) if name == "normals" else values
    if "classes" in plan["layers"] and plan["classify"]:
        out["classes"] = classify(out["mean"], plan["thresholds"])
    return out, read


def _write_chunk(plan: dict, level: int, cy: int, cx: int, values: dict[str, np.ndarray], *,
                 keep: bool = True) -> tuple[CountingStore, list]:
    """Write chunk (cy, cx) of ``level`` of every layer (``keep``: kept decoded in the process for the
    level above, :func:`workers.campaign.stitch_store.write_regions`)."""
    c = plan["chunk"]
    writes = [(f"{name}/{level}", (Ellipsis, slice(cy * c, cy * c + v.shape[-2]), slice(cx * c, cx * c + v.shape[-1])), v)
              for name, v in values.items()]
    store = write_regions(plan["out"], plan["options"], writes, token=plan["id"], keep=keep)
    return store, [chunk_key(name, level, v.ndim, cy, cx) for name, v in values.items()]


def _skipped(level: int, t0: float) -> dict:
    return {"level": level, "skipped": True, "seconds": time.perf_counter() - t0, "read": 0, "written": 0}


def _blend_one(plan: dict, tiles: list[dict], cy: int, cx: int) -> tuple[dict, dict | None]:
    """Chunk (cy, cx) of level 0 of every layer blended from ``tiles`` (those reaching it) and written:
    its info and its values (None when its marker checks and it is left as it is)."""
    t0 = time.perf_counter()
    if marker_ok(plan, 0, cy, cx) is not None:
        return _skipped(0, t0), None
    c = plan["chunk"]
    rows, cols = plan["shape"]
    box = (cy * c, min(rows, (cy + 1) * c), cx * c, min(cols, (cx + 1) * c))
    values, read = _blend_chunk(plan, tiles, box)
    store, keys = _write_chunk(plan, 0, cy, cx, values, keep=False)
    write_marker(plan, 0, cy, cx, store, keys)
    return {"level": 0, "skipped": False, "seconds": time.perf_counter() - t0, "read": read,
            "written": store.written}, values


def region_cells(plan: dict, ry: int, rx: int) -> list[tuple[int, int]]:
    """The chunks (cy, cx) of level 0 under chunk (ry, rx) of level 1 (2 x 2, fewer at the edges)."""
    c = plan["chunk"]
    rows, cols = plan["shape"]
    return [(cy, cx) for cy in (2 * ry, 2 * ry + 1) for cx in (2 * rx, 2 * rx + 1) if cy * c < rows and cx * c < cols]


def region_task(plan: dict, tiles: list[dict], reach: dict[str, list[int]], ry: int, rx: int) -> list[dict]:
    """The chunks of level 0 under chunk (ry, rx) of level 1 (:func:`region_cells`), each blended from
    the tiles reaching it (``reach``: chunk key ``"cy.cx"`` -> indices into ``tiles``) and written,
    then, when the mosaic has a level 1, its chunk (ry, rx) reduced from them in memory and written:
    the tiles' windows read once for the four, level 0 never read back. The chunks' infos."""
    on_worker()
    cells = region_cells(plan, ry, rx)
    infos, made = [], []
    for cy, cx in cells:
        info, values = _blend_one(plan, [tiles[n] for n in reach[f"{cy}.{cx}"]], cy, cx)
        infos.append(info)
        made.append(values)
    if plan["levels"] > 1:
        infos.append(_level_up(plan, 1, ry, rx, dict(zip(cells, made))))
    return infos


def _assembled(plan: dict, made: dict[tuple[int, int], dict]) -> dict[str, np.ndarray]:
    """Every layer over the chunks ``made`` ((cy, cx) -> values), as the store would give them back."""
    rows = sorted({cy for cy, _ in made})
    out = {}
    for name in plan["layers"]:
        dtype, lead = np.dtype(LAYERS[name][1]), tuple(plan["lead"][name])
        part = {cell: np.broadcast_to(np.asarray(v[name], dtype), lead + v[name].shape[-2:])
                for cell, v in made.items()}
        out[name] = np.concatenate([np.concatenate([part[cell] for cell in sorted(part) if cell[0] == cy], axis=-1)
                                    for cy in rows], axis=-2)
    return out


def _level_up(plan: dict, level: int, cy: int, cx: int, made: dict | None = None) -> dict:
    """Chunk (cy, cx) of ``level`` of every layer, the 2 x 2 reduction of the chunks of ``level - 1``
    under it: those ``made`` in memory when every one is there, else read back from the store."""
    t0 = time.perf_counter()
    if marker_ok(plan, level, cy, cx) is not None:
        return _skipped(level, t0)
    if made and all(v is not None for v in made.values()):
        blocks, read = _assembled(plan, made), 0
    else:
        c = plan["chunk"]
        box = (Ellipsis, slice(2 * cy * c, 2 * (cy + 1) * c), slice(2 * cx * c, 2 * (cx + 1) * c))
        found, read = read_windows([(plan["out"], plan["id"], f"{name}/{level - 1}", box) for name in plan["layers"]],
                                   plan["options"], cache="peek")
        blocks = dict(zip(plan["layers"], found))
    values = {name: downsample_block(block, DOWNSAMPLE.get(name, "mean")) for name, block in blocks.items()}
    out_store, keys = _write_chunk(plan, level, cy, cx, values)
    write_marker(plan, level, cy, cx, out_store, keys)
    return {"level": level, "skipped": False, "seconds": time.perf_counter() - t0, "read": read,
            "written": out_store.written}


def pyramid_task(plan: dict, level: int, cy: int, cx: int, *below) -> dict:
    """Chunk (cy, cx) of ``level`` (2 or more) of every layer, from the 2 x 2 chunks of ``level - 1`` in
    the store (``below``: those chunks' tasks, so this one runs after them)."""
    on_worker()
    return _level_up(plan, level, cy, cx)


def tile_spec(url: str, result: Result, exclude, *, first: bool = False) -> dict:
    """What the tasks need of one tile (picklable, small): URL, shape, layers, lights, scale, discs;
    ``token`` names this version of the tile (its attrs). The ``first`` tile's also holds each
    layer's leading shape and attrs, which the mosaic's layers take."""
    attrs = result.attrs
    layers = list(result.layers)
    spec = {"url": url, "token": hashlib.sha1(json.dumps(attrs, sort_keys=True, default=str).encode()).hexdigest()[:16],
            "shape": (result.height, result.width), "layers": layers, "reg": "mean" if "mean" in layers else "rgb",
            "exclude": [tuple(map(float, d)) for d in exclude], "lights": attrs.get("lights"),
            "positions": attrs.get("light_positions"), "scale": float(attrs.get("luminance_scale", 1.0) or 1.0),
            "basis": attrs.get("basis", "ptm") or "ptm", "flag_bits": attrs.get("flag_bits"),
            "model": attrs.get("basis_model"),
            "thresholds": _floats(attrs.get("thresholds"))}
    if first:
        arrays = {name: result.array(name) for name in layers}
        spec["lead"] = {name: tuple(int(v) for v in a.shape[:-2]) for name, a in arrays.items()}
        spec["layer_attrs"] = {name: dict(a.attrs) for name, a in arrays.items()}
    return spec


def _floats(values) -> list[float] | None:
    try:
        return None if values is None else [float(v) for v in values]
    except (TypeError, ValueError):
        return None
