"""The static export of a result in a store (a stitched mosaic), made by tasks on the current dask
scheduler that read the stored pyramid and write the export straight into the store:

1. the 8-bit numbers: one task per block of :data:`RANGE_SIDE` pixels a side of level 0 for its
   ranges (:func:`pipeline.io.export_layers.block_ranges`, and for a tiled ``relight/`` its planes'
   :func:`pipeline.io.export_relight_tiles.relight_ranges` from the same windows), merged here into
   the encoders;
2. the images: one task per region of tiles of one level (:func:`pipeline.io.export_tiles.layer_units`)
   for every layer, reading each source's window of the stored level once, and one task per layer's
   tail; a layer's images go into ``<export>/iiif/<layer>/`` and then its marker
   ``<export>.units/<layer>/<unit>.json`` (the size of every image it wrote). A re-run skips a unit
   whose marker is there, for the same export, with every image at its size; a unit cut short has
   no marker and is made again;
3. ``relight/`` of a result over :data:`pipeline.io.export_relight_tiles.RTI_MAX_PIXELS`: tile
   pyramids (OpenLIME's ``deepzoom`` layout), in units keyed like the layers' (a region's tiles made
   in the task of the layers' same region, from the windows it reads; the tail a task of its own),
   with markers under ``<export>.units/relight/``; such a result has no ``rti.ptm`` (RTIViewer's
   single file: logged). A smaller one's ``relight/`` (whole planes) and ``rti.ptm``
   (:func:`pipeline.io.export_iiif.write_rti`): one task on the worker's own scratch;
4. every layer's ``info.json``, the tiled ``relight/info.json`` and ``.dzi`` descriptors, ``erti.json``
   and ``manifest.json`` (last) written here once;
5. ``export.zip`` (with ``zip_url``): one task streams every file of the export from the store into
   one object.

The job reads the result's metadata and its coarsest level of flags, never a pyramid level: its
memory and disk stay flat with the size of the mosaic. The images are those of the local export
(:func:`pipeline.io.export_iiif.export_iiif`) of the same result, byte for byte: both run the same
units.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import tempfile
import time
import zipfile
from collections import OrderedDict
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import dask
from distributed import as_completed

from pipeline.errors import FormatError, ParameterError
from pipeline.io.export_iiif import base_url_of, relit_encoder, write_metadata, write_rti
from pipeline.io.export_layers import (
    LAYERS,
    NoData,
    block_ranges,
    encoders_of,
    merge_ranges,
    nodata_of,
    present_layers,
)
from pipeline.io.export_manifest import mean_light_renderer
from pipeline.io import export_relight_tiles as relight_tiles
from pipeline.io.export_relight_tiles import (
    RelightTiles,
    merge_relight_ranges,
    relight_inputs,
    relight_plan,
    relight_ranges,
    relight_units,
    write_relight_metadata,
    write_relight_unit,
)
from pipeline.io.export_tiles import MAX_FULL, layer_info, layer_units, unit_name, write_unit
from pipeline.io.result import Result, open_store_result
from pipeline.rbf import model_of
from storage.store import push_tree, store_fs, store_path, with_retries
from workers.campaign.stitch_store import on_worker, open_group

logger = logging.getLogger(__name__)

__all__ = ["RANGE_SIDE", "export_in_store", "range_task", "unit_task", "rti_task", "zip_task"]

#: side of the level-0 blocks whose ranges one task reads
RANGE_SIDE = 1024
#: bytes of images a unit task holds before it puts them into the store
PUT_BYTES = 32 * 1024 * 1024
#: source windows a region's task keeps (coefficients, colour, flags and one more)
KEEP_WINDOWS = 4
#: source windows a range task keeps (every layer's block: the relight planes' read them again)
RANGE_WINDOWS = 8


def _open(url: str, options: Mapping | None, token: str):
    """The result at ``url`` through a counting store (its metadata cached in this process by ``token``)."""
    group, counting = open_group(url, dict(options or {}), token=token)
    return Result(url, group), counting


class _StorePut:
    """``put(rel, data)`` into the store under ``root``: batched (one concurrent call per batch),
    retried, the size of every object kept for the unit's marker."""

    def __init__(self, fs, root: str, wait: float | None):
        self.fs, self.root, self.wait = fs, root.rstrip("/"), wait
        self.sizes: dict[str, int] = {}
        self._batch: dict[str, bytes] = {}
        self._bytes = 0

    def __call__(self, rel: str, data: bytes) -> None:
        self._batch[f"{self.root}/{rel}"] = data
        self.sizes[rel] = len(data)
        self._bytes += len(data)
        if self._bytes >= PUT_BYTES:
            self.flush()

    def flush(self) -> None:
        batch, self._batch, self._bytes = self._batch, {}, 0
        if batch:
            with_retries(lambda: self.fs.pipe(batch), f"writing {len(batch)} export images under {self.root}",
                         seconds=self.wait)


def range_task(url: str, store: Mapping, token: str, present: list[str], box: tuple[int, int, int, int],
               relight: dict | None = None):
    """The ranges (:func:`pipeline.io.export_layers.block_ranges`) of one block of level 0 and, given the
    PTM's inputs ``relight``, those of the relight planes there (else None), each window read once."""
    t0 = time.perf_counter()
    opened, counting = _open(url, store.get("options"), token)
    result = _Windows(opened, keep=RANGE_WINDOWS)
    ranges = block_ranges(result, present, *box)
    planes = relight_ranges(result, relight, *box) if relight is not None else None
    return (ranges, planes), {"seconds": time.perf_counter() - t0, "read": counting.read, "written": 0, "skipped": 0}


class _Windows:
    """A result whose array windows, once read by a task, are kept (the last :data:`KEEP_WINDOWS`):
    the layers of one region (the coefficient planes' layers, the relit one, the colour) read each
    source window from the store once."""

    def __init__(self, result, keep: int = KEEP_WINDOWS):
        self._result, self._keep = result, keep
        self._kept: OrderedDict[tuple, Any] = OrderedDict()

    def __getattr__(self, name: str):
        return getattr(self._result, name)

    def array(self, name: str, level: int = 0):
        return _Window(self, name, level)

    def window(self, name: str, level: int, key) -> Any:
        tag = (name, level, repr(key))
        if tag in self._kept:
            self._kept.move_to_end(tag)
        else:
            self._kept[tag] = self._result.array(name, level)[key]
            while len(self._kept) > self._keep:
                self._kept.popitem(last=False)
        return self._kept[tag]


class _Window:
    """One stored array of a :class:`_Windows` result: its windows come from that result's keep."""

    def __init__(self, owner: _Windows, name: str, level: int):
        self._owner, self._name, self._level = owner, name, level

    def __getattr__(self, attr: str):
        return getattr(self._owner._result.array(self._name, self._level), attr)

    def __getitem__(self, key):
        return self._owner.window(self._name, self._level, key)


def _reading_order(enc) -> int:
    """Layers of one region in the order that keeps their shared source windows in the keep (the
    relight planes, from the coefficients and colour, beside the relit layer)."""
    if isinstance(enc, RelightTiles):
        return 0
    return {"relit": 0}.get(enc.kind, {"coefficients": 1, "rgb": 2}.get(enc.source, 3))


def _folder(enc) -> str:
    """Where a layer's images go in the export."""
    return enc.name if isinstance(enc, RelightTiles) else "iiif"


def unit_task(url: str, store: Mapping, token: str, encs: list, unit: tuple, export: str, *, tile: int,
              quality: int, nodata: tuple | None, max_full: int, identities: list[str]) -> tuple[None, dict]:
    """Write one unit of one or more layers' images (a :class:`RelightTiles` among them: the tiled
    relight planes) into the export at ``export``, each layer's marker after its images; a region's
    layers read each source window once."""
    t0 = time.perf_counter()
    on_worker()
    fs = store_fs(store)
    wait = store.get("retry_seconds")
    root = export.rstrip("/")
    todo = [(enc, ident) for enc, ident in zip(encs, identities)
            if not _unit_done(fs, f"{root}/{_folder(enc)}", f"{root}.units/{enc.name}/{unit_name(unit)}.json",
                              ident, wait)]
    info = {"seconds": 0.0, "read": 0, "written": 0, "skipped": len(encs) - len(todo), "units": len(encs)}
    if todo:
        opened, counting = _open(url, store.get("options"), token)
        result = _Windows(opened) if unit[0] == "region" else opened
        holes = NoData(result, *nodata) if nodata is not None else None
        for enc, ident in todo:
            put = _StorePut(fs, f"{root}/{_folder(enc)}", wait)
            if isinstance(enc, RelightTiles):
                write_relight_unit(result, enc, unit, put, nodata=holes)
            else:
                if enc.kind == "relit":
                    enc = dataclasses.replace(enc, render=mean_light_renderer(result, model_of(result.attrs)))
                write_unit(result, enc, unit, put, tile=tile, quality=quality, nodata=holes, max_full=max_full)
            put.flush()
            marker, doc = f"{root}.units/{enc.name}/{unit_name(unit)}.json", json.dumps({"identity": ident,
                                                                                        "files": put.sizes})
            with_retries(lambda: fs.pipe_file(marker, doc.encode()), f"writing {marker}", seconds=wait)  # last
            info["written"] += sum(put.sizes.values())
        info["read"] = counting.read
    info["seconds"] = time.perf_counter() - t0
    return None, info


def _unit_done(fs, root: str, marker: str, identity: str, wait) -> bool:
    """Is the unit's marker there, for this export, with every image it names (under ``root``) at its size?"""
    try:
        doc = json.loads(with_retries(lambda: fs.cat_file(marker), f"reading {marker}", seconds=wait))
    except (FileNotFoundError, ValueError):
        return False
    if doc.get("identity") != identity:
        return False
    fs.invalidate_cache(root)  # sizes as the store has them now, not as this process last listed them
    try:
        return all(fs.size(f"{root}/{rel}") == size for rel, size in doc.get("files", {}).items())
    except FileNotFoundError:
        return False


def rti_task(url: str, store: Mapping, export: str,
             relight_hook: Callable[[dict], dict] | None = None) -> tuple[tuple[str | None, str | None], dict]:
    """``relight/`` and ``rti.ptm`` made on this worker's scratch from the stored result, put into the
    export (``relight/info.json`` through ``relight_hook``); their links in the export (None: not made)."""
    t0 = time.perf_counter()
    fs = store_fs(store)
    result = open_store_result(url, store.get("options"))
    with tempfile.TemporaryDirectory(prefix="rti-") as tmp:
        links = write_rti(result, Path(tmp), relight_hook)
        written = sum(p.stat().st_size for p in Path(tmp).rglob("*") if p.is_file())
        with_retries(lambda: push_tree(fs, Path(tmp), export.rstrip("/")), f"writing relight/ under {export}",
                     seconds=store.get("retry_seconds"))
    return links, {"seconds": time.perf_counter() - t0, "read": 0, "written": written, "skipped": 0}


def zip_task(export: str, zip_path: str, store: Mapping, folder: str = "export") -> tuple[None, dict]:
    """Every file of the export, streamed from the store into one zip object at ``zip_path``
    (under ``folder/`` in the archive); written to a temporary object and moved into place."""
    t0 = time.perf_counter()
    fs = store_fs(store)
    root = export.rstrip("/")
    fs.invalidate_cache(root)
    files = sorted(fs.find(root))
    tmp = f"{zip_path}.tmp"
    read = 0
    with fs.open(tmp, "wb") as fh, zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for path in files:
            data = with_retries(lambda p=path: fs.cat_file(p), f"reading {path}", seconds=store.get("retry_seconds"))
            read += len(data)
            zf.writestr(f"{folder}/{path[len(root) + 1:]}", data)
    fs.mv(tmp, zip_path)
    return None, {"seconds": time.perf_counter() - t0, "read": read, "written": fs.size(zip_path), "skipped": 0}


def _identity(enc, unit_args: dict) -> str:
    """What a unit's images depend on besides the result: the encoder's numbers and the export's options."""
    doc = {"enc": enc.identity() if isinstance(enc, RelightTiles) else
           [enc.name, enc.kind, enc.fmt, list(enc.formats), enc.meta, list(enc.planes),
            None if enc.lo is None else enc.lo.tolist(), None if enc.hi is None else enc.hi.tolist()],
           **{k: v for k, v in unit_args.items() if k != "identity"}}
    return hashlib.sha1(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _compute(tasks: list, step: str, timings: dict, client=None, report=None) -> list:
    """Run ``tasks`` (dask delayed, each giving ``(value, info)``) on ``client`` (a distributed client:
    ``report(fraction)`` as they finish, and an exception from it cancels the step's tasks) or else on
    the current scheduler; record the step's wall time and its tasks' seconds, store bytes read and
    written, and units skipped."""
    t0 = time.perf_counter()
    if client is not None and tasks:
        futures = client.compute(tasks)
        try:
            for done, _ in enumerate(as_completed(futures, loop=client.loop), start=1):
                if report is not None:
                    report(done / len(futures))
        except BaseException:
            client.cancel(futures)
            raise
        results = client.gather(futures)
    else:
        results = list(dask.compute(*tasks)) if tasks else []
    infos = [r[1] for r in results]
    timings[step] = {"wall": time.perf_counter() - t0, "tasks": len(tasks),
                     **{k: sum(i.get(k, 0) for i in infos) for k in ("seconds", "read", "written", "skipped", "units")}}
    return results


def _ranges(url: str, store: Mapping, token: str, result, present: list[str], relight: dict | None, timings: dict,
            client, report):
    """Step 1: the ranges of every layer (and of the relight planes, given their inputs) over level 0,
    one task per block."""
    width, height = int(result.attrs["width"]), int(result.attrs["height"])
    task = dask.delayed(range_task, pure=False)
    boxes = [(r, min(height, r + RANGE_SIDE), c, min(width, c + RANGE_SIDE))
             for r in range(0, height, RANGE_SIDE) for c in range(0, width, RANGE_SIDE)]
    ranges: tuple[dict, dict] = ({}, {})
    planes = None
    tasks = [task(url, dict(store), token, present, box, relight) for box in boxes]
    for (block, block_planes), _ in _compute(tasks, "ranges", timings, client, report):
        ranges = merge_ranges(ranges, block)
        planes = merge_relight_ranges(planes, block_planes) if relight is not None else None
    return ranges, planes


def _tiled_relight_inputs(result) -> dict | None:
    """The PTM's inputs of a result over the limit of whole planes (its ``relight/`` tiled), None when its
    basis has no tiled form; either way it gets no ``rti.ptm`` (logged)."""
    size, limit = f"{result.width} x {result.height}", relight_tiles.RTI_MAX_PIXELS
    try:
        inputs = relight_inputs(result)
    except (ParameterError, FormatError) as exc:
        logger.warning("the mosaic is %s pixels: its export has no relight/ (%s) nor rti.ptm (RTIViewer's single "
                       "file is made for at most %d pixels)", size, exc, limit)
        return None
    logger.warning("the mosaic is %s pixels: its relight/ is tiled (OpenLIME layout '%s'); it has no rti.ptm "
                   "(RTIViewer's single file is made for at most %d pixels)", size, relight_tiles.LAYOUT, limit)
    return inputs


def export_in_store(result_url: str, export_url: str, store: Mapping[str, Any], *, title: str | None = None,
                    tile_size: int = 256, quality: int = 90, base_url: str | None = None, max_full: int = MAX_FULL,
                    zip_url: str | None = None, erti_hook: Callable[[dict], dict] | None = None,
                    relight_hook: Callable[[dict], dict] | None = None,
                    progress: Callable[[float, str], None] | None = None, client=None) -> dict:
    """Export the result at ``result_url`` (in ``store``: :meth:`api.storage.Storage.job_store`'s
    mapping) to the folder ``export_url`` in the store, by tasks on the current dask scheduler, as
    :func:`pipeline.io.export_iiif.export_iiif` would locally (every layer, the viewer's files);
    with ``zip_url`` also the export as one zip there. ``erti_hook(doc)`` may change ``erti.json``,
    ``relight_hook(doc)`` ``relight/info.json``.
    With ``client`` (a distributed client) the tasks run there and ``progress`` hears of each as it
    finishes (an exception from it stops the export: the tasks not yet run are cancelled).

    Returns the timings of the steps (wall seconds, task seconds, store bytes read and written).
    """
    report = progress or (lambda f, s: None)
    timings: dict[str, dict] = {}
    fs = store_fs(store)
    base = base_url_of(base_url)
    result = open_store_result(result_url, store.get("options"))
    if not {"width", "height"} <= set(result.attrs) or "coefficients" not in result.layers:
        raise FormatError(f"{result_url}: no width / height attrs or no coefficients layer; the store export "
                          "reads stitched mosaics (`tessera run`, or a service job)")
    token = hashlib.sha1(f"{result_url}#{json.dumps(result.attrs.get('stitch'), default=str)}".encode()).hexdigest()[:16]
    export = store_path(export_url).rstrip("/")
    nodata = nodata_of(result)
    present = present_layers(result, LAYERS)
    relit = relit_encoder(result)
    tiled = relit is not None and relight_tiles.relight_tiles_wanted(result)
    inputs = _tiled_relight_inputs(result) if tiled else None
    report(0.0, "export: ranges")
    ranges, plane_ranges = _ranges(result_url, store, token, result, present, inputs, timings, client,
                                   lambda f: report(0.1 * f, "export: ranges"))
    encoders = encoders_of(result, present, ranges, transparent=nodata is not None)
    plan = relight_plan(result, inputs, plane_ranges, tile=tile_size) if inputs is not None else None
    layers = ([dataclasses.replace(relit, render=None)] if relit else []) + encoders
    rti = dask.delayed(rti_task, pure=False)(result_url, dict(store), export, relight_hook) \
        if relit and not tiled else None
    report(0.1, "export: images")
    task = dask.delayed(unit_task, pure=False)
    args = {"tile": tile_size, "quality": quality, "max_full": max_full,
            "nodata": (nodata.bits, nodata.discs) if nodata is not None else None}
    groups: dict[tuple, list] = {}  # a region's layers in one task; each layer's tail a task of its own
    for enc in sorted(layers + ([plan] if plan else []), key=_reading_order):
        units = relight_units(result, enc, max_full=max_full) if isinstance(enc, RelightTiles) else \
            layer_units(result, enc, tile=tile_size, max_full=max_full, nodata=nodata)
        for unit in units:
            groups.setdefault(unit if unit[0] == "region" else (unit, enc.name), []).append(enc)
    tasks = [task(result_url, dict(store), token, encs, key if key[0] == "region" else key[0], export,
                  identities=[_identity(e, {**args, "unit": key if key[0] == "region" else key[0]}) for e in encs],
                  **args)
             for key, encs in groups.items()]
    done = _compute(tasks + ([rti] if rti is not None else []), "images", timings, client,
                    lambda f: report(0.1 + 0.8 * f, "export: images"))
    relight, ptm = done[-1][0] if rti is not None else (None, None)
    report(0.9, "export: metadata")
    put = _StorePut(fs, export, store.get("retry_seconds"))
    if plan is not None:
        write_relight_metadata(plan, lambda rel, data: put(f"relight/{rel}", data), relight_hook)
        relight = "relight/info.json"
    infos = {enc.name: layer_info(result, enc, tile=tile_size, base_url=base, max_full=max_full) for enc in layers}
    for name, info in infos.items():
        put(f"iiif/{name}/info.json", json.dumps(info, indent=1).encode())
    write_metadata(put, result, encoders, infos, base=base, title=title, relit=relit is not None, relight=relight,
                   ptm=ptm, tile_size=tile_size, erti_hook=erti_hook,
                   relight_layout=relight_tiles.LAYOUT if plan is not None else "image")
    put.flush()
    if zip_url:
        report(0.95, "export: zip")
        _compute([dask.delayed(zip_task, pure=False)(export, store_path(zip_url), dict(store))], "zip", timings,
                 client)
    return timings
