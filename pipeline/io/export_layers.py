"""The layers of an export as 8-bit images: which result layer each is made from, the global
numbers (scale and bias) it is encoded with, and the pixels without data.

The 8-bit scale and bias come from a first pass over the whole image (:func:`block_ranges` of its
strips, merged by :func:`merge_ranges`, then :func:`encoders_of`; :func:`plan_layers` does the
three in memory), so any region or pyramid level is encoded with the same numbers and the tiles
agree at their seams. The IIIF export (:mod:`pipeline.io.export_iiif`) and the store export
(:mod:`workers.store.export`) both encode through the :class:`LayerEncoder` made here.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.errors import ParameterError
from pipeline.io.campaign import capture_spheres
from pipeline.io.export_common import finite
from pipeline.io.export_tiles import level_size, strips
from pipeline.quantize import quantize8

__all__ = [
    "CLASS_PALETTE",
    "LAYERS",
    "NODATA_FLAGS",
    "LayerEncoder",
    "NoData",
    "block_ranges",
    "encoders_of",
    "merge_ranges",
    "nodata_of",
    "plan_layers",
    "present_layers",
]

NODATA_FLAGS = ("outside_mosaic", "calibration_sphere")
"""Flag bits of pixels without data: exported transparent (PNG alpha 0; filled in on JPEG)."""

LAYERS = ("colour", "normals", "g2", "g3", "mean", "classes", "coefficients")
"""Layers exported by default (``coefficients`` becomes ``coeff_0``, ``coeff_1``...)."""

CLASS_PALETTE = np.array(
    [[40, 40, 40], [230, 190, 40], [40, 110, 220], [200, 60, 50], [70, 170, 90], [170, 90, 190],
     [240, 240, 240], [250, 140, 30], [60, 200, 200], [140, 100, 60]], dtype=np.uint8)
"""Colours of material classes 0, 1, 2, ... (repeating)."""


@dataclass
class LayerEncoder:
    """How one exported layer is made from a result layer: 8-bit encoding with global numbers.

    The scale and bias come from the whole image (a first pass), so any block, strip or stored
    pyramid level is encoded with the same numbers and the tiles agree at their seams.
    """

    name: str
    kind: str  # colour | normals | gloss | mean | classes | coefficients
    source: str  # the result layer it is made from
    fmt: str
    meta: dict[str, Any] = field(default_factory=dict)
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None
    planes: tuple[int, ...] = ()
    formats: tuple[str, ...] = ("jpg", "png")  # written for every image; jpg always (IIIF level 0)
    #: a layer computed from the result (``relit``): ``render(r0, r1)`` -> channel-first block of rows
    render: Callable[[int, int], np.ndarray] | None = None

    def block(self, result, r0: int, r1: int) -> np.ndarray:
        """Rows ``r0..r1`` of level 0 of the source (or of the rendering), channel-first."""
        return self.region(result, 0, r0, r1, 0, None)

    def region(self, result, level: int, r0: int, r1: int, c0: int, c1: int | None) -> np.ndarray:
        """Rows ``r0..r1``, columns ``c0..c1`` of a stored level of the source (or of the rendering from
        that level), channel-first."""
        if self.render is not None:
            return self.render(r0, r1, level=level, c0=c0, c1=c1)
        return np.asarray(result.array(self.source, level)[..., r0:r1, c0:c1])

    @property
    def nearest(self) -> bool:
        """Class labels are picked, not averaged, when a level is made."""
        return self.kind == "classes"

    def encode(self, block: np.ndarray) -> np.ndarray:
        """Encode a channel-first block of the source layer as a (row, col) or (row, col, 3) uint8 image."""
        block = finite(np.asarray(block))
        if self.kind == "normals":
            image = np.clip(np.rint((np.clip(block, -1, 1) + 1) * 127.5), 0, 255).astype(np.uint8)
            return np.moveaxis(image, 0, -1)
        if self.kind == "classes":
            return CLASS_PALETTE[block.astype(np.intp) % len(CLASS_PALETTE)]
        if self.kind == "relit":  # display values already: 0..1 is 0..255, no rescaling
            return np.moveaxis(np.clip(np.rint(255.0 * block), 0, 255).astype(np.uint8), 0, -1)
        if self.kind == "coefficients":
            idx = list(self.planes)
            q = quantize8(block[idx], lo=self.lo[idx], hi=self.hi[idx]).values
            planes = np.zeros((3,) + block.shape[1:], np.uint8)
            planes[: len(idx)] = q
            return np.moveaxis(planes, 0, -1)
        q = quantize8(np.clip(block, 0, None), lo=0.0, hi=self.hi).values
        return np.moveaxis(q, 0, -1) if self.kind == "colour" else q[0]


@dataclass
class NoData:
    """The pixels of a result that have no data, at any pyramid level.

    From the result's ``flags`` (any of ``bits``: outside the mosaic, a calibration sphere no tile
    covers) and from ``discs`` (``(cx, cy, r)`` in level-0 pixels: a single capture's spheres when
    the export masks them).
    """

    result: Any
    bits: int = 0
    discs: tuple[tuple[float, float, float], ...] = ()

    def _discs(self, rows: np.ndarray, cols: np.ndarray, s: int) -> np.ndarray:
        width = cols.size
        cols = (cols + 0.5) * s - 0.5
        yy = ((rows + 0.5) * s - 0.5)[:, None]
        out = np.zeros((rows.size, width), bool)
        for cx, cy, r in self.discs:
            out |= (cols[None, :] - cx) ** 2 + (yy - cy) ** 2 <= r * r
        return out

    def rows(self, r0: int, r1: int) -> np.ndarray:
        """(r1 - r0, width) bool: no data at level 0, rows r0..r1."""
        return self.region(0, r0, r1, 0, int(self.result.attrs["width"]))

    def region(self, level: int, r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
        """(r1 - r0, c1 - c0) bool: no data at a stored level, rows r0..r1, columns c0..c1."""
        out = self._discs(np.arange(r0, r1), np.arange(c0, c1), 2 ** level)
        if self.bits:
            out |= (np.asarray(self.result.array("flags", level)[r0:r1, c0:c1]) & self.bits) != 0
        return out

    def has_level(self, level: int) -> bool:
        return not self.bits or self.result.levels("flags") > level

    def level(self, level: int) -> np.ndarray:
        """No data at a stored pyramid level (flags OR-reduced: a pixel with any no-data below)."""
        flags = np.asarray(self.result.read("flags", level)) if self.bits else None
        if flags is not None:
            height, width = flags.shape
        else:
            width, height = level_size(int(self.result.attrs["width"]), int(self.result.attrs["height"]), 2 ** level)
        out = self._discs(np.arange(height), np.arange(width), 2 ** level)
        return out | ((flags & self.bits) != 0) if flags is not None else out


def nodata_of(result, *, mask_spheres: bool = False) -> NoData | None:
    """What of ``result`` has no data (None: every pixel has data).

    Parameters
    ----------
    result : pipeline.io.result.Result
    mask_spheres : bool
        Also treat the calibration spheres of a single capture (its ``capture.json``, with the
        margin the stitching uses) as no data; a stitched mosaic has them as no data already.
    """
    bit_of = result.attrs.get("flag_bits") or {}
    bits = 0
    if "flags" in result.layers:
        for name in NODATA_FLAGS:
            if name in bit_of:
                bits |= 1 << int(bit_of[name])
    if bits:
        coarse = np.asarray(result.read("flags", result.levels("flags") - 1))
        if not (coarse & bits).any():
            bits = 0

    discs = tuple(capture_spheres(result.attrs.get("source"))) if mask_spheres else ()
    if not bits and not discs:
        return None
    return NoData(result, bits, discs)


def _plain(values) -> list[float]:
    return [float(v) for v in np.asarray(values).reshape(-1)]


def _codes(lo, hi) -> tuple[list[float], list[float]]:
    """Scale and bias :func:`pipeline.quantize.quantize8` uses for the range [lo, hi]."""
    lo = np.atleast_1d(np.asarray(lo, dtype=np.float64))
    hi = np.atleast_1d(np.asarray(hi, dtype=np.float64))
    q = quantize8(np.zeros((lo.size, 1, 1)), lo=lo, hi=hi)
    return _plain(q.scale), _plain(q.bias)


def plan_layers(result, names: Sequence[str] = LAYERS, *, colour_format: str = "jpg",
                strip: int = 512, transparent: bool = False) -> list[LayerEncoder]:
    """Decide the exported layers and their 8-bit numbers from one pass over the result.

    Parameters
    ----------
    result : pipeline.io.result.Result
    names : sequence of str, optional
        Layers to export, from :data:`LAYERS`; those the result lacks are skipped.
    colour_format : {'jpg', 'png'}, optional
        The viewer's format of the colour layer (the other layers are PNG: they are data); every
        layer is written as JPEG too (IIIF level 0), with PNG as its extra format.
    strip : int, optional
        Rows read at a time (memory stays bounded by a strip of every layer).
    transparent : bool, optional
        The result has no-data pixels: the colour is written as PNG too (its alpha shows them).

    Returns
    -------
    list of LayerEncoder
    """
    present = present_layers(result, names, colour_format)
    height = int(result.attrs.get("height") or result.array(SOURCE_OF.get(present[0], present[0])).shape[-2]) \
        if present else 0
    ranges: tuple[dict, dict] = ({}, {})
    for r0, r1 in strips(height, strip):
        ranges = merge_ranges(ranges, block_ranges(result, present, r0, r1))
    return encoders_of(result, present, ranges, colour_format=colour_format, transparent=transparent)


SOURCE_OF = {"colour": "rgb"}
"""The result layer an exported layer is made from, where the names differ."""


def present_layers(result, names: Sequence[str] = LAYERS, colour_format: str = "jpg") -> list[str]:
    """The layers of ``names`` (from :data:`LAYERS`) that the result has; bad names are one error."""
    unknown = set(names) - set(LAYERS)
    if unknown:
        raise ParameterError(f"layers: unknown {sorted(unknown)}; choose from {', '.join(LAYERS)}")
    if colour_format not in ("jpg", "png"):
        raise ParameterError(f"colour_format: {colour_format!r}; use 'jpg' or 'png'")
    return [n for n in names if SOURCE_OF.get(n, n) in result.layers]


def block_ranges(result, present: Sequence[str], r0: int, r1: int, c0: int = 0,
                 c1: int | None = None) -> tuple[dict, dict]:
    """``(lo, hi)`` by source layer over rows r0..r1, columns c0..c1 of level 0 (what the 8-bit
    numbers come from): per plane for the coefficients, 0 and the maximum for the others."""
    lo: dict[str, np.ndarray] = {}
    hi: dict[str, np.ndarray] = {}
    for name in present:
        src = SOURCE_OF.get(name, name)
        if src == "normals":
            continue
        block = finite(np.asarray(result.array(src, 0)[..., r0:r1, c0:c1]))
        if src == "coefficients":
            lo[src], hi[src] = block.min(axis=(1, 2)), block.max(axis=(1, 2))
        else:
            lo[src], hi[src] = np.zeros(1), np.atleast_1d(np.clip(block, 0, None).max()).astype(np.float64)
    return lo, hi


def merge_ranges(a: tuple[dict, dict], b: tuple[dict, dict]) -> tuple[dict, dict]:
    """The ranges of two blocks together."""
    lo, hi = dict(a[0]), dict(a[1])
    for src in b[0]:
        lo[src] = b[0][src] if src not in lo else np.minimum(lo[src], b[0][src])
        hi[src] = b[1][src] if src not in hi else np.maximum(hi[src], b[1][src])
    return lo, hi


def encoders_of(result, present: Sequence[str], ranges: tuple[dict, dict], *, colour_format: str = "jpg",
                transparent: bool = False) -> list[LayerEncoder]:
    """The encoders of the ``present`` layers from their ranges over the whole image (:func:`plan_layers`)."""
    lo, hi = ranges
    out: list[LayerEncoder] = []
    for name in present:
        if name == "colour":
            top = float(hi["rgb"][0]) or 1.0
            scale, bias = _codes(0.0, top)
            fmt = "png" if transparent else colour_format
            out.append(LayerEncoder("colour", "colour", "rgb", fmt,
                                    {"scale": scale * 3, "bias": bias * 3, "max": top}, hi=np.float64(top),
                                    formats=("jpg", "png") if fmt == "png" else ("jpg",)))
        elif name == "normals":
            out.append(LayerEncoder("normals", "normals", "normals", "png",
                                    {"decode": "n = 2 * texel / 255 - 1 (x right, y up, z to the camera)"}))
        elif name in ("g2", "g3", "mean"):
            top = float(hi[name][0]) or 1.0
            scale, bias = _codes(0.0, top)
            out.append(LayerEncoder(name, "gloss" if name != "mean" else "mean", name, "png",
                                    {"scale": scale, "bias": bias, "max": top}, hi=np.float64(top)))
        elif name == "classes":
            n_classes = int(hi["classes"][0]) + 1
            out.append(LayerEncoder("classes", "classes", "classes", "png",
                                    {"palette": CLASS_PALETTE[: max(n_classes, 1)].tolist(),
                                     "thresholds": result.attrs.get("thresholds")}))
        elif name == "coefficients":
            c_lo, c_hi = lo["coefficients"], hi["coefficients"]
            for j in range(0, c_lo.size, 3):
                planes = tuple(range(j, min(j + 3, c_lo.size)))
                scale, bias = _codes(c_lo[list(planes)], c_hi[list(planes)])
                out.append(LayerEncoder(f"coeff_{j // 3}", "coefficients", "coefficients", "png",
                                        {"planes": list(planes), "scale": scale, "bias": bias},
                                        lo=c_lo, hi=c_hi, planes=planes))
    return out
