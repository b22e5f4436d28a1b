"""The stitch's tasks, as they run on the dask workers: each reads only the windows of the tiles it
needs straight from the store and writes its part of the mosaic straight to the store.

* :func:`threshold_task`: the acceptance threshold of one size of overlap (random strips of a few
  tiles, :func:`stitching.align.threshold_for`);
* :func:`pair_task`: one candidate pair registered on the windows of the two tiles around their
  expected overlap (the whole tiles only when the pair has no hint, or its hint fails and feature
  matching is tried);
* :func:`gain_task`: one placed pair's luminance ratio over its overlap (:func:`stitching.harmonise.pair_ratio`);
* :func:`blend_task`: one output chunk of level 0, every layer at once (each tile's footprint on the
  chunk is made once, :func:`stitching.blend.footprint`);
* :func:`pyramid_task`: one chunk of level ``k`` of every layer from the 2 x 2 chunks of level ``k - 1``
  read back from the store.

A chunk task writes, after its chunks, a marker (:func:`write_marker`) holding the CRC-32 of every
chunk object it wrote; a task finding its marker with every chunk matching it (:func:`marker_ok`)
does nothing, so a stitch re-run resumes from the chunks already written and checked, and a chunk
cut short (its bytes do not match) is made again. Tasks return small dicts (seconds, bytes read and
written), never arrays.

A tile or mosaic is named by a URL (``s3://...``; a local path or ``file://`` for a folder every
worker sees) with the store's fsspec options; every zarr read and write goes through a
:class:`CountingStore`, which counts the bytes and serves the (unchanging) metadata documents of
the tiles from a cache of its process.
"""

from __future__ import annotations

import hashlib
import json
import threading
import time
import zlib
from collections import OrderedDict
from functools import partial

import cv2
import numpy as np
import zarr
from zarr.abc.store import ByteRequest
from zarr.core.buffer import Buffer, BufferPrototype
from zarr.storage import FsspecStore, LocalStore, WrapperStore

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
from workers.store.worker import current_worker

__all__ = ["CountingStore", "open_group", "threshold_task", "pair_task", "gain_task", "blend_task",
           "pyramid_task", "marker_ok", "write_marker", "chunk_key", "tile_spec", "url_fs", "on_worker"]

_META_CACHE: OrderedDict[tuple[str, str], bytes] = OrderedDict()
_META_LOCK = threading.Lock()


class CountingStore(WrapperStore):
    """A zarr store that counts the bytes read and written through it and records the CRC-32 of
    every object written; read-only stores serve ``zarr.json`` documents from a per-process cache."""

    def __init__(self, store, *, name: str = "", cache_meta: bool = False) -> None:
        super().__init__(store)
        self.name, self.cache_meta = name, cache_meta
        self.read = 0
        self.written = 0
        self.crcs: dict[str, int] = {}

    def _with_store(self, store):
        return type(self)(store, name=self.name, cache_meta=self.cache_meta)

    async def get(self, key: str, prototype: BufferPrototype, byte_range: ByteRequest | None = None) -> Buffer | None:
        cached = self.cache_meta and byte_range is None and key.endswith("zarr.json")
        if cached:
            with _META_LOCK:
                hit = _META_CACHE.get((self.name, key))
            if hit is not None:
                return prototype.buffer.from_bytes(hit)
        buf = await self._store.get(key, prototype, byte_range)
        if buf is not None:
            self.read += len(buf)
            if cached:
                with _META_LOCK:
                    _META_CACHE[(self.name, key)] = buf.to_bytes()
                    while len(_META_CACHE) > 4096:
                        _META_CACHE.popitem(last=False)
        return buf

    async def set(self, key: str, value: Buffer) -> None:
        raw = value.to_bytes()
        self.written += len(raw)
        self.crcs[key] = zlib.crc32(raw)
        await self._store.set(key, value)


def on_worker() -> None:
    """On a dask worker, OpenCV keeps to the task's thread: the worker's threads are its share of the cores."""
    if current_worker() is not None and cv2.getNumThreads() != 1:
        cv2.setNumThreads(1)


def _local(url: str) -> str | None:
    if url.startswith("file://"):
        return url[len("file://"):]
    return None if "://" in url else url


def open_group(url: str, options: dict | None = None, *, mode: str = "r", token: str | None = None
               ) -> tuple[zarr.Group, CountingStore]:
    """The zarr group at ``url`` (a local folder, ``file://`` or any fsspec URL) and its counting
    store; a ``token`` (a tile's version) lets its metadata come from the process's cache."""
    path = _local(url)
    read_only = mode == "r"
    inner = LocalStore(path, read_only=read_only) if path is not None else \
        FsspecStore.from_url(url, storage_options=dict(options or {}) or None, read_only=read_only)
    store = CountingStore(inner, name=f"{url}#{token}", cache_meta=read_only and token is not None)
    return zarr.open_group(store, mode=mode, zarr_format=3), store


def url_fs(url: str, options: dict | None):
    """The fsspec file system of ``url`` and the path in it (a local folder: the local file system)."""
    from fsspec.core import url_to_fs  # lazy: only the marker checks need a file system

    path = _local(url)
    if path is not None:
        from fsspec.implementations.local import LocalFileSystem  # lazy: as above

        return LocalFileSystem(auto_mkdir=True), path
    fs, root = url_to_fs(url, **dict(options or {}))
    return fs, root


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
        t = self.tiles[k]
        group, store = open_group(t["url"], self.options, token=t["token"])
        r0, r1, c0, c1 = box or (0, t["shape"][0], 0, t["shape"][1])
        image = np.asarray(group[t["reg"]][..., r0:r1, c0:c1])
        self.read += store.read
        discs = [(cx - c0, cy - r0, r) for cx, cy, r in t["exclude"]]
        return registration_layer(image, sigma=self.sigma, exclude=discs)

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
        windows = (layers.window(index[i], box_i), layers.window(index[j], box_j), _shift(box_i), _shift(box_j))
    match = register_candidate(whole, shapes, i, j, seed_t, thresholds, Features(whole, 2), p, windows=windows)
    return match, {"seconds": time.perf_counter() - t0, "read": layers.read, "written": 0}


def _sample(array, pts: np.ndarray) -> tuple[np.ndarray, int]:
    """Bilinear samples of a (C, Y, X) or (Y, X) array at points ``pts`` (2, n) = (x, y), reading one
    window: (C, n) or (n,)."""
    from scipy.ndimage import map_coordinates  # lazy: scipy.ndimage, loaded when _sample() runs

    xs, ys = pts
    h, w = array.shape[-2:]
    x0, x1 = max(0, int(np.floor(xs.min()))), min(w, int(np.ceil(xs.max())) + 2)
    y0, y1 = max(0, int(np.floor(ys.min()))), min(h, int(np.ceil(ys.max())) + 2)
    win = np.asarray(array[..., y0:y1, x0:x1], dtype=np.float64)
    planes = win.reshape((-1,) + win.shape[-2:])
    out = np.stack([map_coordinates(p, [ys - y0, xs - x0], order=1, mode="nearest") for p in planes])
    return out if win.ndim == 3 else out[0]


def gain_task(tile_i: dict, tile_j: dict, options, transform_ij, angle_i: float, angle_j: float, basis: str) -> dict:
    """The luminance ratio of tiles i and j over their overlap (the pair's ``transform_ij``: j -> i)."""
    on_worker()
    t0 = time.perf_counter()
    opened = [open_group(t["url"], options, token=t["token"]) for t in (tile_i, tile_j)]
    pts = overlap_points(tuple(tile_i["shape"]), tuple(tile_j["shape"]), np.asarray(transform_ij, float),
                         exclude_i=tile_i["exclude"], exclude_j=tile_j["exclude"])
    ratio, count, n_lights = float("nan"), 0, 0
    if pts is not None:
        names = ("coefficients", "rgb", "g2", "mean")
        samples = [{n: _sample(g[n], pt) for n in names if n in t["layers"]}
                   for (g, _), t, pt in zip(opened, (tile_i, tile_j), pts)]
        ratio, count, n_lights = pair_ratio(
            samples[0], samples[1], lights_i=tile_directions(tile_i["lights"], tile_i["positions"], angle_i),
            lights_j=tile_directions(tile_j["lights"], tile_j["positions"], angle_j), angle_i=angle_i,
            angle_j=angle_j, basis=basis, scale_i=tile_i["scale"], scale_j=tile_j["scale"],
            model=model_of({"basis": basis, "basis_model": tile_i.get("model")}))
    return {"ratio": ratio, "pixels": count, "lights": n_lights, "seconds": time.perf_counter() - t0,
            "read": sum(s.read for _, s in opened), "written": 0}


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


def _blend_chunk(plan: dict, tiles: list[dict], box) -> tuple[dict[str, np.ndarray], int]:
    """Every layer of the mosaic over ``box``, from the tiles that reach it; and the bytes read."""
    opened = [open_group(t["url"], plan["options"], token=t["token"]) for t in tiles]
    feather = plan["feather"]
    fps = [footprint(tuple(t["shape"]), np.asarray(t["transform"], float), box, feather=feather, exclude=t["exclude"])
           for t in tiles]
    out = {}
    for name in plan["layers"]:
        if name == "classes" and plan["classify"]:
            continue
        sources = [TileSource(g[name], np.asarray(t["transform"], float), _harmonised(name, t, plan["basis"]),
                              exclude=t["exclude"], exclude_value=plan["sphere_value"] if name == "flags" else 0)
                   for (g, _), t in zip(opened, tiles)]
        nearest = name in ("classes", "flags")
        values, _ = blend_block(sources, box, mode="nearest" if nearest else "feather", feather=feather,
                                dtype=np.dtype(LAYERS[name][1]), fill=plan["outside_value"] if name == "flags" else 0,
                                footprints=fps)
        out[name] = renormalise(values) if name == "normals" else values
    if "classes" in plan["layers"] and plan["classify"]:
        out["classes"] = classify(out["mean"], plan["thresholds"])
    return out, sum(s.read for _, s in opened)


def _write_chunk(plan: dict, level: int, cy: int, cx: int, values: dict[str, np.ndarray]) -> tuple[CountingStore, list]:
    group, store = open_group(plan["out"], plan["options"], mode="r+")
    c = plan["chunk"]
    keys = []
    for name, v in values.items():
        arr = group[f"{name}/{level}"]
        arr[..., cy * c:cy * c + v.shape[-2], cx * c:cx * c + v.shape[-1]] = v
        keys.append(chunk_key(name, level, v.ndim, cy, cx))
    return store, keys


def blend_task(plan: dict, tiles: list[dict], cy: int, cx: int) -> dict:
    """Blend chunk (cy, cx) of level 0 of every layer from ``tiles`` (those reaching it) and write it."""
    on_worker()
    t0 = time.perf_counter()
    if marker_ok(plan, 0, cy, cx) is not None:
        return {"level": 0, "skipped": True, "seconds": time.perf_counter() - t0, "read": 0, "written": 0}
    c = plan["chunk"]
    rows, cols = plan["shape"]
    box = (cy * c, min(rows, (cy + 1) * c), cx * c, min(cols, (cx + 1) * c))
    values, read = _blend_chunk(plan, tiles, box)
    store, keys = _write_chunk(plan, 0, cy, cx, values)
    write_marker(plan, 0, cy, cx, store, keys)
    return {"level": 0, "skipped": False, "seconds": time.perf_counter() - t0, "read": read,
            "written": store.written}


def pyramid_task(plan: dict, level: int, cy: int, cx: int, *below) -> dict:
    """Chunk (cy, cx) of ``level`` of every layer, from the 2 x 2 chunks of ``level - 1`` in the store
    (``below``: those chunks' tasks, so this one runs after them)."""
    on_worker()
    t0 = time.perf_counter()
    if marker_ok(plan, level, cy, cx) is not None:
        return {"level": level, "skipped": True, "seconds": time.perf_counter() - t0, "read": 0, "written": 0}
    group, store = open_group(plan["out"], plan["options"])
    c = plan["chunk"]
    values = {}
    for name in plan["layers"]:
        src = group[f"{name}/{level - 1}"]
        block = np.asarray(src[..., 2 * cy * c:2 * (cy + 1) * c, 2 * cx * c:2 * (cx + 1) * c])
        values[name] = downsample_block(block, DOWNSAMPLE.get(name, "mean"))
    out_store, keys = _write_chunk(plan, level, cy, cx, values)
    write_marker(plan, level, cy, cx, out_store, keys)
    return {"level": level, "skipped": False, "seconds": time.perf_counter() - t0, "read": store.read,
            "written": out_store.written}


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
