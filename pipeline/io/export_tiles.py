"""The IIIF level-0 images of one exported layer, written unit by unit through ``put(rel, data)``.

A layer's images are cut into units (:func:`layer_units`), each written by :func:`write_unit` on
its own, in any order:

* ``("region", level, ty0, ty1, tx0, tx1)``: the tiles of rows ``ty0..ty1`` and columns
  ``tx0..tx1`` of one level below the tail, read from the result's own pyramid level there (a
  stitched mosaic stores every level at its IIIF size), with a margin of :data:`MARGIN` pixels
  around the region when that holds pixels without data, so that their fill sees past its edges
  (else just the region: its reads stay on the stored chunks when a region is a whole number of
  them);
* ``("tail", t)``: level ``t`` whole and every level above it, with the ``full`` images. ``t`` is
  the level of ``full/max`` (the largest of at most ``max_full`` pixels a side) or the last level
  the result stores at its IIIF size, whichever comes first; a result without a pyramid has only
  the tail ``t = 0``. Level 0 is then read, encoded and tiled one strip of rows at a time, averaged
  2 x 2 into level 1 on the way, each further level taken from the result's own levels where they
  exist or averaged from the one below.

Every image goes through ``put(rel, data)`` (``rel`` under the layer's folder, e.g.
``colour/0,0,256,256/256,256/0/default.jpg``): :func:`folder_writer` writes a local folder
(:func:`pipeline.io.export_iiif.export_iiif`); the store export (:mod:`workers.store.export`) runs
the same units as tasks that put their images into an object store, so both write the same bytes.
A region's memory is its window of the source layer; the tail's is level ``t`` in 8 bit (at most
``max_full`` pixels a side) plus one strip of the source.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.errors import ParameterError
from pipeline.io.export_common import encode_image
from pipeline.pyramid import downsample_block

__all__ = ["IMAGE_CONTEXT", "MAX_FULL", "REGION_TILES", "MARGIN", "folder_writer", "scale_factors", "level_size",
           "tile_regions", "strips", "layer_units", "unit_name", "write_unit", "write_layer", "layer_info",
           "downsample", "region_window"]

IMAGE_CONTEXT = "http://iiif.io/api/image/3/context.json"

MAX_FULL = 4096
"""Largest side of the ``full/max`` image; a bigger layer's ``max`` is its first level that fits
(``maxWidth`` / ``maxHeight`` in ``info.json``)."""

REGION_TILES = 4
"""A region unit is at most this many tiles a side."""

MARGIN = 16
"""Pixels read around a region (when the result has no-data pixels) for the fill of its holes."""

Put = Callable[[str, bytes], None]


def folder_writer(root: Path) -> Put:
    """``put(rel, data)`` writing ``root / rel`` (its folders made as needed)."""
    root = Path(root)

    def put(rel: str, data: bytes) -> None:
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)

    return put


def scale_factors(width: int, height: int, tile: int) -> list[int]:
    """Powers of two from 1 until the whole image fits in one tile.

    Parameters
    ----------
    width, height : int
        Full-resolution size in pixels.
    tile : int
        Tile size.

    Returns
    -------
    list of int
    """
    if tile < 16:
        raise ParameterError(f"tile_size: {tile} is too small; use 256 or 512")
    out = [1]
    while math.ceil(width / out[-1]) > tile or math.ceil(height / out[-1]) > tile:
        out.append(out[-1] * 2)
    return out


def level_size(width: int, height: int, s: int) -> tuple[int, int]:
    """IIIF size of the full image at scale factor ``s``: ``(ceil(w / s), ceil(h / s))``."""
    return math.ceil(width / s), math.ceil(height / s)


def tile_regions(width: int, height: int, tile: int, s: int) -> Iterable[tuple[int, int, int, int, int, int]]:
    """Tiles of one scale factor: ``(x, y, w, h, ws, hs)`` in full-resolution / level pixels."""
    step = tile * s
    for y in range(0, height, step):
        for x in range(0, width, step):
            w, h = min(step, width - x), min(step, height - y)
            yield x, y, w, h, math.ceil(w / s), math.ceil(h / s)


def strips(height: int, strip: int) -> Iterable[tuple[int, int]]:
    """Rows ``(r0, r1)`` of ``strip`` rows covering ``height``."""
    for r0 in range(0, height, strip):
        yield r0, min(height, r0 + strip)


def _size(result) -> tuple[int, int]:
    return int(result.attrs["width"]), int(result.attrs["height"])


def _top(width: int, height: int, tile: int, max_full: int) -> int:
    """The level of ``full/max``: the first of at most ``max_full`` pixels a side (else the last)."""
    factors = scale_factors(width, height, tile)
    return next((i for i, s in enumerate(factors) if max(level_size(width, height, s)) <= max_full), len(factors) - 1)


def _stored_levels(result, enc, nodata) -> int:
    """How many levels from 0 on the result stores at their IIIF size for this layer (and its no-data)."""
    width, height = _size(result)
    sources = ["coefficients", "rgb"] if enc.kind == "relit" else [enc.source]
    if nodata is not None and nodata.bits:
        sources.append("flags")
    n = len(scale_factors(width, height, 16))
    k = 1
    while k < n and all(result.levels(s) > k and tuple(result.array(s, k).shape[-2:]) ==
                        level_size(width, height, 2 ** k)[::-1] for s in sources):
        k += 1
    return k


def layer_units(result, enc, *, tile: int, max_full: int = MAX_FULL, nodata=None,
                region_tiles: int = REGION_TILES) -> list[tuple]:
    """The units of one layer's images (see the module's docstring), the tail last."""
    width, height = _size(result)
    t = min(_top(width, height, tile, max_full), _stored_levels(result, enc, nodata) - 1)
    units: list[tuple] = []
    for level in range(t):
        lw, lh = level_size(width, height, 2 ** level)
        nty, ntx = math.ceil(lh / tile), math.ceil(lw / tile)
        for ty in range(0, nty, region_tiles):
            for tx in range(0, ntx, region_tiles):
                units.append(("region", level, ty, min(nty, ty + region_tiles), tx, min(ntx, tx + region_tiles)))
    units.append(("tail", t))
    return units


def unit_name(unit: tuple) -> str:
    """A unit as a file name (``region-0-0-4-4-8``, ``tail-2``)."""
    return "-".join(str(u) for u in unit)


def write_unit(result, enc, unit: tuple, put: Put, *, tile: int, quality: int = 90, strip: int = 512,
               nodata=None, max_full: int = MAX_FULL) -> None:
    """Write one unit of :func:`layer_units` through ``put``."""
    if unit[0] == "region":
        _write_region(result, enc, unit[1:], put, tile, quality, nodata)
    elif unit[0] == "tail":
        _write_tail(result, enc, int(unit[1]), put, tile=tile, quality=quality, strip=strip, nodata=nodata,
                    max_full=max_full)
    else:
        raise ParameterError(f"unit {unit!r}: not a region or a tail of a layer's images")


def write_layer(result, enc, root: Path, *, tile: int, base_url: str, quality: int = 90, strip: int = 512,
                nodata=None, max_full: int = MAX_FULL) -> dict[str, Any]:
    """Write one layer's tiles of every scale factor and its ``info.json`` under ``root / enc.name``.

    Every image is written as JPEG (Image API level 0) and, for the layers in ``enc.formats``, as PNG
    too. ``full/max`` is the largest level of at most ``max_full`` pixels a side; when that is not
    level 0, ``info.json`` says so with ``maxWidth`` / ``maxHeight``. Where ``nodata`` says a pixel has
    no data, PNG images are transparent there (alpha 0) and JPEG ones hold the surroundings filled in
    (inpainted), never black.

    Returns
    -------
    dict
        The ``info.json`` content.
    """
    put = folder_writer(root)
    for unit in layer_units(result, enc, tile=tile, max_full=max_full, nodata=nodata):
        write_unit(result, enc, unit, put, tile=tile, quality=quality, strip=strip, nodata=nodata, max_full=max_full)
    info = layer_info(result, enc, tile=tile, base_url=base_url, max_full=max_full)
    put(f"{enc.name}/info.json", json.dumps(info, indent=1).encode())
    return info


def layer_info(result, enc, *, tile: int, base_url: str, max_full: int = MAX_FULL) -> dict[str, Any]:
    """The layer's ``info.json`` (Image API 3.0, level 0): what :func:`write_unit` writes for it."""
    width, height = _size(result)
    factors = scale_factors(width, height, tile)
    top = _top(width, height, tile, max_full)
    sizes = []
    for i, s in enumerate(factors):
        lw, lh = level_size(width, height, s)
        if i == top or (i > 0 and lw <= tile and lh <= tile):
            sizes.append({"width": lw, "height": lh})
    info: dict[str, Any] = {
        "@context": IMAGE_CONTEXT,
        "id": f"{base_url}iiif/{enc.name}",
        "type": "ImageService3",
        "protocol": "http://iiif.io/api/image",
        "profile": "level0",
        "width": width,
        "height": height,
        "sizes": sorted(sizes, key=lambda d: d["width"]),
        "tiles": [{"width": tile, "height": tile, "scaleFactors": factors}],
    }
    if top > 0:
        info["maxWidth"], info["maxHeight"] = level_size(width, height, factors[top])
    extra = [e for e in enc.formats if e != "jpg"]
    if extra:
        info["preferredFormats"] = extra + ["jpg"]
        info["extraFormats"] = extra
    return info


def region_window(nodata, level: int, region: tuple[int, int, int, int],
                  size: tuple[int, int]) -> tuple[tuple[int, int, int, int], np.ndarray | None]:
    """The window ``(r0, r1, c0, c1)`` a region ``(y0, y1, x0, x1)`` of a level of ``size`` (w, h) is read
    from, and the no-data mask over it (None: the result has none): the region with a margin of
    :data:`MARGIN` pixels when that holds pixels without data, so that their fill sees past its edges,
    else just the region (its reads stay on the stored chunks when it is a whole number of them)."""
    y0, y1, x0, x1 = region
    m = MARGIN if nodata is not None else 0
    r0, r1, c0, c1 = max(0, y0 - m), min(size[1], y1 + m), max(0, x0 - m), min(size[0], x1 + m)
    mask = nodata.region(level, r0, r1, c0, c1) if nodata is not None else None
    if mask is not None and not mask.any():  # no hole to fill: the region's own pixels are read, no margin
        return region, mask[y0 - r0 : y1 - r0, x0 - c0 : x1 - c0]
    return (r0, r1, c0, c1), mask


def _write_region(result, enc, box: Sequence[int], put: Put, tile: int, quality: int, nodata) -> None:
    """The tiles of rows ty0..ty1, columns tx0..tx1 of ``level``, from the result's own level."""
    level, ty0, ty1, tx0, tx1 = (int(v) for v in box)
    width, height = _size(result)
    s = 2 ** level
    lw, lh = level_size(width, height, s)
    y0, y1, x0, x1 = ty0 * tile, min(lh, ty1 * tile), tx0 * tile, min(lw, tx1 * tile)
    (r0, r1, c0, c1), mask = region_window(nodata, level, (y0, y1, x0, x1), (lw, lh))
    image = enc.encode(enc.region(result, level, r0, r1, c0, c1))
    if mask is not None:
        image = _with_alpha(image, mask, enc)
    image = image[y0 - r0 : y1 - r0, x0 - c0 : x1 - c0]
    _write_band(put, enc.name, image, y0 * s, x0 * s, width, height, tile, s, enc.formats, quality)


def _write_tail(result, enc, t: int, put: Put, *, tile: int, quality: int, strip: int, nodata,
                max_full: int) -> None:
    """Level ``t`` whole and every level above it, with the ``full`` images."""
    width, height = _size(result)
    factors = scale_factors(width, height, tile)
    top = _top(width, height, tile, max_full)
    strip = max(2 * tile, (strip // (2 * tile)) * 2 * tile)  # whole tile rows, even: 2 x 2 blocks stay inside
    if t == 0:
        image = _write_level0(result, enc, put, tile=tile, quality=quality, strip=strip, nodata=nodata,
                              full=top == 0)
        first = 1
    else:
        lw, lh = level_size(width, height, factors[t])
        image = _level_image(result, enc, t, (lh, lw), nodata, strip)
        first = t
    previous = None
    for i in range(first, len(factors)):
        s = factors[i]
        lw, lh = level_size(width, height, s)
        if i > first:
            image = _stored_level(result, enc, i, (lw, lh), nodata, strip)
            image = downsample(previous, (lw, lh), enc.nearest) if image is None else image
        _write_band(put, enc.name, image, 0, 0, width, height, tile, s, enc.formats, quality)
        if (lw <= tile and lh <= tile) or i == top:
            _write_full(put, enc.name, image, enc.formats, quality, full=i == top)
        previous = image


def _write_level0(result, enc, put: Put, *, tile: int, quality: int, strip: int, nodata, full: bool):
    """Level 0 strip by strip (its ``full`` images when ``full``); returns level 1 in 8 bit (None
    when the result stores its own level 1, or there is none)."""
    width, height = _size(result)
    factors = scale_factors(width, height, tile)
    level1, fill1, w1 = None, False, 0
    if len(factors) > 1:
        w1, h1 = level_size(width, height, 2)
        level1 = _stored_level(result, enc, 1, (w1, h1), nodata, strip)
        fill1 = level1 is None
    image0 = [] if full else None
    for r0, r1 in strips(height, strip):
        block = enc.encode(enc.block(result, r0, r1))
        if nodata is not None:
            block = _with_alpha(block, nodata.rows(r0, r1), enc)
        _write_band(put, enc.name, block, r0, 0, width, height, tile, 1, enc.formats, quality)
        if image0 is not None:
            image0.append(block)
        if fill1:
            half = downsample(block, (w1, math.ceil((r1 - r0) / 2)), enc.nearest)
            if level1 is None:
                level1 = np.zeros((h1,) + half.shape[1:], np.uint8)
            level1[r0 // 2 : r0 // 2 + half.shape[0]] = half
    if image0 is not None:
        _write_full(put, enc.name, np.concatenate(image0, axis=0), enc.formats, quality, full=True)
    return level1


def _level_image(result, enc, level: int, shape: tuple[int, int], nodata, strip: int) -> np.ndarray:
    """A stored level (``shape`` rows, cols) encoded strip by strip, with its no-data alpha."""
    rows, cols = shape
    image = np.concatenate([enc.encode(enc.region(result, level, r0, r1, 0, cols)) for r0, r1 in strips(rows, strip)])
    return _with_alpha(image, nodata.level(level), enc) if nodata is not None else image


def _stored_level(result, enc, level: int, size: tuple[int, int], nodata, strip: int) -> np.ndarray | None:
    """A multiscale layer's own level, encoded like level 0 and brought to the IIIF size."""
    if enc.render is not None or enc.kind == "relit" or result.levels(enc.source) <= level or \
            (nodata is not None and not nodata.has_level(level)):
        return None
    image = _level_image(result, enc, level, tuple(result.array(enc.source, level).shape[-2:]), nodata, strip)
    if image.shape[:2] != (size[1], size[0]):  # a pyramid rounded down where IIIF rounds up
        interp = cv2.INTER_NEAREST if enc.nearest else cv2.INTER_AREA
        image = cv2.resize(image, size, interpolation=interp)
    return image


def _write_band(put: Put, name: str, image: np.ndarray, y0: int, x0: int, width: int, height: int, tile: int,
                s: int, exts: Sequence[str], quality: int) -> None:
    """Write the tiles of scale factor ``s`` whose region starts in a block of a level image.

    ``image`` holds level pixels from ``(y0 / s, x0 / s)`` on (``y0``, ``x0`` in full-resolution
    pixels, multiples of ``tile * s``); every tile starting in the block must be complete in it.
    """
    step = tile * s
    for y in range(y0, min(height, y0 + image.shape[0] * s), step):
        h = min(step, height - y)
        hs = math.ceil(h / s)
        py = (y - y0) // s
        for x in range(x0, min(width, x0 + image.shape[1] * s), step):
            w = min(step, width - x)
            ws = math.ceil(w / s)
            px = (x - x0) // s
            _write_image(put, f"{name}/{x},{y},{w},{h}/{ws},{hs}/0/default", image[py : py + hs, px : px + ws],
                         exts, quality)


def _write_image(put: Put, rel: str, image: np.ndarray, exts: Sequence[str], quality: int) -> None:
    """``rel.<ext>`` for each format; JPEG drops an alpha channel (its no-data pixels are filled in)."""
    for ext in exts:
        data = image
        if ext == "jpg" and image.ndim == 3 and image.shape[2] in (2, 4):
            data = image[..., :-1] if image.shape[2] == 4 else image[..., 0]
        put(f"{rel}.{ext}", encode_image(np.ascontiguousarray(data), ext, quality=quality))


def _write_full(put: Put, name: str, image: np.ndarray, exts: Sequence[str], quality: int, *, full: bool) -> None:
    names = [f"{image.shape[1]},{image.shape[0]}"] + (["max"] if full else [])
    for size_name in names:
        _write_image(put, f"{name}/full/{size_name}/0/default", image, exts, quality)


def _with_alpha(image: np.ndarray, mask: np.ndarray | None, enc) -> np.ndarray:
    """``image`` with an alpha channel (0 where ``mask`` says no data) and those pixels filled in from
    their surroundings (so a JPEG, which has no alpha, shows no hole either). Class labels are kept."""
    if mask is None:
        mask = np.zeros(image.shape[:2], bool)
    mask = np.asarray(mask, bool)
    if mask.any() and not enc.nearest and not mask.all():
        image = cv2.inpaint(np.ascontiguousarray(image), mask.astype(np.uint8), 3, cv2.INPAINT_TELEA)
    alpha = np.where(mask, 0, 255).astype(np.uint8)
    if image.ndim == 2:
        return np.stack([image, alpha], axis=-1)
    return np.concatenate([image, alpha[..., None]], axis=-1)


def downsample(image: np.ndarray, size: tuple[int, int], nearest: bool) -> np.ndarray:
    """The next level of a (row, col[, channel]) 8-bit image of ``size`` (w, h): the pyramid's 2 x 2
    rule (:func:`pipeline.pyramid.downsample_block`); class labels: the top-left label of each block,
    the same for a strip or the whole image."""
    w, h = size
    if image.shape[1] == w and image.shape[0] == h:
        return image
    planes = image if image.ndim == 2 else np.moveaxis(image, -1, 0)
    half = downsample_block(planes, "nearest" if nearest else "mean")
    return np.ascontiguousarray(half if image.ndim == 2 else np.moveaxis(half, 0, -1))
