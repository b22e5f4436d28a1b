"""The relight / OpenLIME layout of a PTM as tile pyramids, made unit by unit through ``put(rel, data)``.

A result too large for whole-plane images (more than :data:`RTI_MAX_PIXELS`) gets ``relight/`` in the
tiled form relight builds and OpenLIME's RTI layer opens with ``layout: 'deepzoom'``::

    relight/info.json                      as the image layout's (pipeline.io.export_relight): type ptm,
                                           colorspace rgb, 18 planes, materials[0].scale / .bias; under
                                           ``tessera`` also ``layout: "deepzoom"`` and ``tile_size``
    relight/plane_k.dzi                    Deep Zoom descriptor: Format jpg, Overlap 0, TileSize T, Size W x H
    relight/plane_k_files/<d>/<x>_<y>.jpg  planes 3k..3k+2 of tile (x, y) of level d, JPEG 4:4:4

OpenLIME's ``deepzoom`` layout numbers the levels from the one tile that holds the whole image: level
``d`` of ``n = len(scale_factors(W, H, T))`` is the image reduced by ``s = 2^(n - 1 - d)``, of
``ceil(W / s) x ceil(H / s)`` pixels (the IIIF sizes), cut into ``T x T`` tiles (the last row and
column smaller). It is not the 1-pixel root of standard Deep Zoom (OpenLIME's ``deepzoom1px``).

The planes are those of the image layout, pixel by pixel (display-referred: the PTM times the colour,
or for a linear fit the per-pixel sRGB refit of :func:`pipeline.io.export_common.display_planes`), so
a window of any level is made on its own: from the result's own level of the coefficients and colour
where it stores it at its IIIF size (a stitched mosaic stores every level), else as 2 x 2 averages of
the 8-bit level below. Each plane's 8-bit scale and bias come from a first pass over level 0 in blocks
(:func:`relight_ranges`, merged by :func:`merge_relight_ranges`): level 0 is quantised exactly as the
image layout quantises the whole plane, and its tiles, cut on 8-pixel boundaries, decode to the image
layout's texels (an sRGB fit's exactly; a linear fit's refit, a matrix product whose last bits depend on
the block's width, may round one texel in ten thousand the other way). A coarser level's values outside
that range are clipped.

Units (:func:`relight_units`), each written by :func:`write_relight_unit` on its own, in any order;
they are keyed like :func:`pipeline.io.export_tiles.layer_units` (``level`` is the pyramid level, 0 the
full resolution), so a region's task can make it with the IIIF layers of the same region:

* ``("region", level, ty0, ty1, tx0, tx1)``: tiles of rows ``ty0..ty1``, columns ``tx0..tx1`` of a
  stored level, from that level's window (memory: the window's coefficients and colour, its planes
  a row block at a time);
* ``("tail", t)``: level ``t`` (the first of at most :data:`TAIL_SIDE` pixels a side, or the last the
  result stores at its IIIF size) and every level above it; level ``t`` strip by strip, each further
  level from the result's own level or from the 8-bit level below (memory: at most a quarter of
  level ``t`` in 8 bit, 18 bytes a pixel).

``rti.ptm`` (RTIViewer's single file) has no tiled form: it stays a whole-image export, limited to
:data:`RTI_MAX_PIXELS`.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import FormatError, ParameterError
from pipeline.io.export_common import RELIGHT_ORDER, display_planes, encode_image, finite, full_range, ptm_term_index
from pipeline.io.export_tiles import (
    MAX_FULL,
    REGION_TILES,
    downsample,
    folder_writer,
    level_size,
    region_window,
    scale_factors,
    strips,
)
from pipeline.quantize import quantize8

__all__ = ["RTI_MAX_PIXELS", "TAIL_SIDE", "LAYOUT", "RelightTiles", "relight_tiles_wanted", "relight_inputs",
           "relight_ranges", "merge_relight_ranges", "relight_plan", "relight_units", "level_planes", "write_relight_unit",
           "write_relight_metadata", "write_relight_tiles", "write_rti_tiled"]

RTI_MAX_PIXELS = 8 * 2**20
"""The largest result (pixels) whose ``relight/`` is whole planes (``plane_k.jpg``, made in one
process's memory: about 250 bytes a pixel) and which gets ``rti.ptm``; a larger one's ``relight/``
is tiled and it has no ``rti.ptm``."""

TAIL_SIDE = 1024
"""Levels of at most this many pixels a side are made by the tail unit, whole."""

LAYOUT = "deepzoom"
"""OpenLIME's name of the layout (``new OpenLIME.Layer({type: 'rti', layout: 'deepzoom', url})``)."""

#: pixels of a window whose planes (18 float64 a pixel) are computed at a time
ROW_PIXELS = 1 << 18

Put = Callable[[str, bytes], None]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class RelightTiles:
    """What every unit of a tiled ``relight/`` needs: the size, the tiles, the PTM's inputs and the 8-bit
    numbers of the 18 planes (from the whole of level 0)."""

    width: int
    height: int
    tile: int
    quality: int
    index: tuple[int, ...]  # the result's coefficient planes in relight's order 1, lu, lv, lu^2, lu lv, lv^2
    gain: float  # luminance_scale / full_range
    encoding: str
    lights: tuple[float, ...]  # (N x 3) flat
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    meta: dict[str, Any] = field(default_factory=dict, compare=False)  # info.json's ``tessera`` entries

    name = "relight"  # the folder, and the units' marker folder

    @property
    def levels(self) -> int:
        return len(scale_factors(self.width, self.height, self.tile))

    def identity(self) -> dict[str, Any]:
        """What the images depend on besides the result (a unit's marker names it)."""
        return {"relight": [self.width, self.height, self.tile, self.quality, list(self.index), self.gain,
                            self.encoding, list(self.lights), list(self.lo), list(self.hi)]}


def relight_tiles_wanted(result) -> bool:
    """Is the result over :data:`RTI_MAX_PIXELS`, the limit of whole-plane images (its ``relight/`` then tiled)?"""
    return int(result.attrs["width"]) * int(result.attrs["height"]) > RTI_MAX_PIXELS


def relight_inputs(result) -> dict[str, Any]:
    """The PTM's inputs of a result (coefficient order, gain, encoding, lights); a basis the tiled
    layout cannot hold is a ParameterError / FormatError naming it."""
    attrs = result.attrs
    if attrs.get("basis_model"):
        raise ParameterError("basis: a learnt (rbf) basis's relight layout holds PCA planes of the whole image; "
                             "its tiled form is not made (export a crop of at most "
                             f"{RTI_MAX_PIXELS} pixels for OpenLIME)")
    if not {"coefficients", "rgb"} <= set(result.layers):
        raise FormatError(f"{result.path}: no coefficients or rgb layer; refit it with `tessera fit`")
    coef_attrs = dict(result.array("coefficients").attrs)
    index = ptm_term_index(coef_attrs.get("terms", attrs.get("terms")), coef_attrs.get("basis", attrs.get("basis")),
                           RELIGHT_ORDER)
    gain = float(attrs.get("luminance_scale") or full_range(attrs)) / full_range(attrs)
    return {"index": tuple(int(i) for i in index), "gain": gain, "encoding": attrs.get("encoding") or "srgb",
            "lights": tuple(float(x) for x in np.asarray(result.lights, np.float64).reshape(-1))}


def _window(result, level: int, r0: int, r1: int, c0: int, c1: int) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients and colour of a window of a stored level (non-finite values as 0)."""
    out = []
    for name in ("coefficients", "rgb"):
        out.append(finite(np.asarray(result.array(name, level)[..., r0:r1, c0:c1])))
    return out[0], out[1]


def _plane_rows(inputs, coef: np.ndarray, rgb: np.ndarray) -> Iterable[tuple[slice, np.ndarray, dict]]:
    """Per block of rows of a window: (rows, the 18 planes (18, rows, col) float64, the conversion's info)."""
    lights = np.asarray(inputs["lights"], np.float64).reshape(-1, 3)
    rows = max(1, ROW_PIXELS // max(1, coef.shape[-1]))
    coef = coef[list(inputs["index"])]
    for r0 in range(0, coef.shape[1], rows):
        sl = slice(r0, min(coef.shape[1], r0 + rows))
        planes, info = display_planes(coef[:, sl], rgb[:, sl], lights, gain=inputs["gain"],
                                      encoding=inputs["encoding"], order=RELIGHT_ORDER)
        yield sl, planes.reshape(18, *planes.shape[2:]), info


def relight_ranges(result, inputs: dict, r0: int, r1: int, c0: int = 0, c1: int | None = None) -> dict:
    """Per-plane ``lo`` / ``hi`` of the 18 planes over rows r0..r1, columns c0..c1 of level 0, with the
    conversion's error there (``rms`` and ``max`` codes over ``pixels``; None for an sRGB fit)."""
    coef, rgb = _window(result, 0, r0, r1, c0, c1)
    out: dict[str, Any] = {"lo": np.full(18, np.inf), "hi": np.full(18, -np.inf), "pixels": 0, "rms": None,
                           "max": None, "conversion": None}
    for sl, planes, info in _plane_rows(inputs, coef, rgb):
        block = {"lo": planes.min(axis=(1, 2)), "hi": planes.max(axis=(1, 2)), "pixels": planes[0].size,
                 "rms": info.get("conversion_rms_codes"), "max": info.get("conversion_max_codes"), "conversion": info}
        out = merge_relight_ranges(out, block)
    return out


def merge_relight_ranges(a: dict | None, b: dict) -> dict:
    """The ranges of two blocks together (``a`` None: none yet)."""
    if a is None or not a["pixels"]:
        return b
    if not b["pixels"]:
        return a
    out = {"lo": np.minimum(a["lo"], b["lo"]), "hi": np.maximum(a["hi"], b["hi"]), "pixels": a["pixels"] + b["pixels"],
           "conversion": a["conversion"], "rms": None, "max": None}
    if a["rms"] is not None:
        out["rms"] = math.sqrt((a["rms"] ** 2 * a["pixels"] + b["rms"] ** 2 * b["pixels"]) / out["pixels"])
        out["max"] = max(a["max"], b["max"])
    return out


def relight_plan(result, inputs: dict, ranges: dict, *, tile: int, quality: int = 95) -> RelightTiles:
    """The tiled layout's numbers from the ranges of the whole of level 0."""
    conversion = dict(ranges["conversion"] or {})
    if ranges["rms"] is not None:
        conversion.update(conversion_rms_codes=round(ranges["rms"], 3), conversion_max_codes=round(ranges["max"], 3))
    width, height = int(result.attrs["width"]), int(result.attrs["height"])
    meta = {"source": str(result.path), "basis": result.attrs.get("basis"), **conversion, "layout": LAYOUT,
            "tile_size": int(tile), "levels": len(scale_factors(width, height, tile))}
    return RelightTiles(width, height, int(tile), int(quality),
                        inputs["index"], inputs["gain"], inputs["encoding"], inputs["lights"],
                        tuple(float(v) for v in ranges["lo"]), tuple(float(v) for v in ranges["hi"]), meta)


def _stored(result, plan: RelightTiles) -> int:
    """How many levels from 0 on the result stores at their IIIF size for the coefficients and colour."""
    k = 1
    while k < plan.levels and all(result.levels(s) > k and tuple(result.array(s, k).shape[-2:]) ==
                                  level_size(plan.width, plan.height, 2 ** k)[::-1] for s in ("coefficients", "rgb")):
        k += 1
    return k


def _tail_level(result, plan: RelightTiles, tail_side: int) -> int:
    first = next(i for i in range(plan.levels)
                 if i == plan.levels - 1 or max(level_size(plan.width, plan.height, 2 ** i)) <= tail_side)
    return min(first, _stored(result, plan) - 1)


def relight_units(result, plan: RelightTiles, *, max_full: int = MAX_FULL,
                  region_tiles: int = REGION_TILES) -> list[tuple]:
    """The units of the tiled layout (see the module's docstring), the tail last: its level the first of
    at most ``min(max_full, TAIL_SIDE)`` pixels a side (``max_full`` the IIIF layers' tail's, so that the
    regions below are theirs)."""
    t = _tail_level(result, plan, min(max_full, TAIL_SIDE))
    units: list[tuple] = []
    for level in range(t):
        lw, lh = level_size(plan.width, plan.height, 2 ** level)
        nty, ntx = math.ceil(lh / plan.tile), math.ceil(lw / plan.tile)
        for ty in range(0, nty, region_tiles):
            for tx in range(0, ntx, region_tiles):
                units.append(("region", level, ty, min(nty, ty + region_tiles), tx, min(ntx, tx + region_tiles)))
    units.append(("tail", t))
    return units


def level_planes(result, plan: RelightTiles, level: int, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
    """The 18 planes in 8 bit, (row, col, 18) uint8, of rows r0..r1, columns c0..c1 of a stored level."""
    return _encode(plan, *_window(result, level, r0, r1, c0, c1))


def _encode(plan: RelightTiles, coef: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """The 18 planes of a window in 8 bit, (row, col, 18) uint8."""
    inputs = {"index": plan.index, "gain": plan.gain, "encoding": plan.encoding, "lights": plan.lights}
    out = np.zeros(coef.shape[1:] + (18,), np.uint8)
    lo, hi = np.asarray(plan.lo), np.asarray(plan.hi)
    for sl, planes, _ in _plane_rows(inputs, coef, rgb):
        out[sl] = np.moveaxis(quantize8(planes, lo=lo, hi=hi).values, 0, -1)
    return out


def _put_tiles(put: Put, plan: RelightTiles, level: int, image: np.ndarray, y0: int, x0: int) -> None:
    """Every tile of ``level`` whose origin is in ``image`` (level pixels from row y0, column x0, multiples
    of the tile), each of the six planes' JPEG."""
    t, d = plan.tile, plan.levels - 1 - level
    for py in range(0, image.shape[0], t):
        for px in range(0, image.shape[1], t):
            block = image[py : py + t, px : px + t]
            for k in range(6):
                put(f"plane_{k}_files/{d}/{(x0 + px) // t}_{(y0 + py) // t}.jpg",
                    encode_image(np.ascontiguousarray(block[..., 3 * k : 3 * k + 3]), "jpg", quality=plan.quality))


def write_relight_unit(result, plan: RelightTiles, unit: tuple, put: Put, *, strip: int = 512,
                       nodata=None) -> None:
    """Write one unit of :func:`relight_units` through ``put`` (``rel`` under ``relight/``). With the
    result's ``nodata`` (:class:`pipeline.io.export_layers.NoData`) a region reads the window the IIIF
    layers' same region reads (:func:`pipeline.io.export_tiles.region_window`), which a task making
    both keeps; the planes, made pixel by pixel, are the same either way."""
    if unit[0] == "region":
        level, ty0, ty1, tx0, tx1 = (int(v) for v in unit[1:])
        lw, lh = level_size(plan.width, plan.height, 2 ** level)
        y0, y1, x0, x1 = ty0 * plan.tile, min(lh, ty1 * plan.tile), tx0 * plan.tile, min(lw, tx1 * plan.tile)
        (r0, r1, c0, c1), _ = region_window(nodata, level, (y0, y1, x0, x1), (lw, lh))
        coef, rgb = _window(result, level, r0, r1, c0, c1)
        crop = (slice(None), slice(y0 - r0, y1 - r0), slice(x0 - c0, x1 - c0))
        _put_tiles(put, plan, level, _encode(plan, coef[crop], rgb[crop]), y0, x0)
    elif unit[0] == "tail":
        _write_tail(result, plan, int(unit[1]), put, strip)
    else:
        raise ParameterError(f"unit {unit!r}: not a region or a tail of the tiled relight layout")


def _write_tail(result, plan: RelightTiles, t: int, put: Put, strip: int) -> None:
    """Level ``t`` strip by strip and every level above it (from the result's own level, or from the 8-bit
    level below, kept whole)."""
    stored = _stored(result, plan)
    strip = max(2 * plan.tile, (strip // (2 * plan.tile)) * 2 * plan.tile)  # even: 2 x 2 blocks stay inside
    below = None
    for level in range(t, plan.levels):
        lw, lh = level_size(plan.width, plan.height, 2 ** level)
        if level >= stored:
            _put_tiles(put, plan, level, below, 0, 0)
            below = downsample(below, level_size(plan.width, plan.height, 2 ** (level + 1)), False)
            continue
        nw, nh = level_size(plan.width, plan.height, 2 ** (level + 1))
        below = np.zeros((nh, nw, 18), np.uint8) if stored <= level + 1 < plan.levels else None
        for r0, r1 in strips(lh, strip):
            image = level_planes(result, plan, level, r0, r1, 0, lw)
            _put_tiles(put, plan, level, image, r0, 0)
            if below is not None:
                half = downsample(image, (nw, math.ceil((r1 - r0) / 2)), False)
                below[r0 // 2 : r0 // 2 + half.shape[0]] = half


def write_relight_metadata(plan: RelightTiles, put: Put, info_hook: Callable[[dict], dict] | None = None) -> None:
    """``info.json`` (``info_hook(info)`` when given) and every plane's ``.dzi``, through ``put``
    (written once, after the tiles)."""
    scale, bias = quantize8(np.zeros((18, 1, 1)), lo=np.asarray(plan.lo), hi=np.asarray(plan.hi))[1:]
    info = {"width": plan.width, "height": plan.height, "format": "jpg", "type": "ptm", "colorspace": "rgb",
            "lights": list(plan.lights), "nplanes": 18,
            "materials": [{"scale": [float(s) for s in scale], "bias": [float(b) for b in bias]}],
            "encoding": "srgb", "tessera": dict(plan.meta)}
    dzi = ('<?xml version="1.0" encoding="UTF-8"?>\n<Image xmlns="http://schemas.microsoft.com/deepzoom/2008" '
           f'Format="jpg" Overlap="0" TileSize="{plan.tile}"><Size Width="{plan.width}" Height="{plan.height}"/>'
           '</Image>\n').encode()
    for k in range(6):
        put(f"plane_{k}.dzi", dzi)
    put("info.json", json.dumps(info_hook(info) if info_hook else info, indent=1).encode())


def write_relight_tiles(result, out: str | Path, *, tile: int = 256, quality: int = 95, strip: int = 512,
                        max_full: int = MAX_FULL, info_hook: Callable[[dict], dict] | None = None) -> Path:
    """The tiled ``relight/`` of a result in the folder ``out`` (made if needed): a pass over level 0 in
    strips for the 8-bit numbers, then every unit. The store export runs the same units as tasks."""
    inputs = relight_inputs(result)
    ranges = None
    for r0, r1 in strips(int(result.attrs["height"]), strip):
        ranges = merge_relight_ranges(ranges, relight_ranges(result, inputs, r0, r1))
    plan = relight_plan(result, inputs, ranges, tile=tile, quality=quality)
    put = folder_writer(Path(out))
    for unit in relight_units(result, plan, max_full=max_full):
        write_relight_unit(result, plan, unit, put, strip=strip)
    write_relight_metadata(plan, put, info_hook)
    return Path(out)


def write_rti_tiled(result, folder: Path, *, tile: int = 256, max_full: int = MAX_FULL,
                    relight_hook: Callable[[dict], dict] | None = None) -> str | None:
    """The tiled ``relight/`` of a result over :data:`RTI_MAX_PIXELS` in ``folder`` (its ``info.json``
    through ``relight_hook``), and no ``rti.ptm`` (both logged); its link in the export (None: a basis
    it cannot hold, logged)."""
    logger.warning("%s: %d x %d pixels: relight/ is tiled (OpenLIME layout '%s'); no rti.ptm (RTIViewer's single "
                   "file is made for at most %d pixels)", folder, result.attrs["width"], result.attrs["height"],
                   LAYOUT, RTI_MAX_PIXELS)
    try:
        write_relight_tiles(result, Path(folder) / "relight", tile=tile, max_full=max_full, info_hook=relight_hook)
    except (ParameterError, FormatError) as exc:
        logger.warning("%s: no relight/ in the export: %s", folder, exc)
        return None
    return "relight/info.json"
