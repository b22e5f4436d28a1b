"""The stitch's chunk tasks, as they run on the dask workers: each reads only the windows of the tiles it
needs straight from the store and writes its part of the mosaic straight to the store.

(The registration and harmonisation tasks are in :mod:`workers.campaign.stitch_pairs`.)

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
from functools import partial

import numpy as np

from pipeline.cuts import classify
from pipeline.io.result import LAYERS, Result
from pipeline.normals import renormalise
from stitching.blend import TileSource, blend_block, footprint
from stitching.harmonise import harmonise_layer
from pipeline.pyramid import downsample_block
from stitching.pyramid import DOWNSAMPLE
from workers.campaign.stitch_store import CountingStore, on_worker, open_group, read_windows, url_fs, write_regions

__all__ = ["CountingStore", "open_group", "region_task", "region_cells", "pyramid_task", "marker_ok", "write_marker",
           "chunk_key", "tile_spec", "url_fs", "on_worker"]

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
