"""Feathered blending of placed tiles, one output chunk at a time.

Every output pixel ``x`` of the mosaic is a weighted mean over the tiles ``k`` that cover it:

.. math::

    v(x) = \\frac{\\sum_k w_k(x)\\, h_k(v_k(S_k^{-1} x))}{\\sum_k w_k(x)}, \\qquad
    w_k(x) = \\min(d_k(S_k^{-1} x), \\text{feather})

with ``S_k`` the tile's transform, ``v_k`` its layer resampled (bicubic by default), ``h_k`` the
harmonisation of its values (gain, rotation of directional layers: :mod:`stitching.harmonise`) and
``d_k`` the distance (pixels) to the tile's border, so the weights fall to 0 at every border and no
step is left at a seam. Integer layers (classes, flags) take the value of the tile with the largest
weight, sampled at the nearest pixel.

A tile's excluded discs (its calibration spheres with a margin, :attr:`TileSource.exclude`) are
no-data: its weight is 0 inside them, rising to the full weight over a ramp outside, so the
neighbours fill the disc without an edge. Where no other tile covers a disc the blend has no data
(weight 0: ``fill`` in real-valued layers); integer layers there take the tile's own value OR-ed with
its ``exclude_value`` (the flag bit that says why the pixel has no data).

:func:`blend_block` is the kernel (numpy; it reads only the window of each tile that the block
needs, from any array supporting slicing such as a zarr array). :func:`blend_layer` is the thin dask
wrapper: one task per output chunk, so the whole mosaic is never in memory.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.errors import ParameterError

__all__ = ["Footprint", "TileSource", "blend_block", "blend_layer", "footprint", "mosaic_extent", "tile_bbox"]

_INTERP = {"cubic": cv2.INTER_CUBIC, "linear": cv2.INTER_LINEAR}


@dataclass
class TileSource:
    """One tile's layer as a blending source.

    Attributes
    ----------
    array : array-like, (C, row, col) or (row, col)
        The tile's layer (a zarr array or an ndarray); only the windows needed are read.
    transform : (3, 3) ndarray
        Tile pixel ``(col, row, 1)`` -> mosaic pixel.
    value_map : callable, optional
        ``value_map(window) -> window``: harmonisation applied to each window read (same shape).
    exclude : sequence of (cx, cy, r), optional
        Discs of the tile (pixels: col, row, radius) that are no-data for the blend, such as the
        calibration spheres: weight 0 inside (rising to the normal weight over ``max(4, r / 2)``
        pixels outside the disc), so the other tiles fill them without an edge and the tile's own
        pixels there never show.
    exclude_value : int
        In ``nearest`` mode (integer layers such as flags), OR-ed into the value taken from this
        tile inside an ``exclude`` disc that no other tile covers: the mosaic says why it has no data.
    """

    array: object
    transform: np.ndarray
    value_map: Callable[[np.ndarray], np.ndarray] | None = None
    exclude: Sequence[tuple[float, float, float]] = ()
    exclude_value: int = 0

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(int(s) for s in self.array.shape[-2:])

    def bbox(self) -> tuple[float, float, float, float]:
        """Mosaic bounding box (x0, x1, y0, y1) of the tile's pixel footprint."""
        return tile_bbox(self.shape, self.transform)


def tile_bbox(shape: tuple[int, int], transform: np.ndarray) -> tuple[float, float, float, float]:
    """Mosaic bounding box (x0, x1, y0, y1) of the pixel footprint of a tile of ``shape`` (rows, cols)."""
    h, w = int(shape[0]), int(shape[1])
    corners = np.array([[-0.5, -0.5, 1], [w - 0.5, -0.5, 1], [-0.5, h - 0.5, 1], [w - 0.5, h - 0.5, 1]]).T
    xy = (np.asarray(transform, float) @ corners)[:2]
    return xy[0].min(), xy[0].max(), xy[1].min(), xy[1].max()


def mosaic_extent(sources: Sequence[TileSource]) -> tuple[tuple[int, int], np.ndarray]:
    """Shape (rows, cols) of the mosaic covering all sources and the (3, 3) shift to apply first.

    The shift moves the top-left of the union of the footprints to pixel (0, 0).
    """
    boxes = np.array([s.bbox() for s in sources])
    x0, y0 = np.floor(boxes[:, 0].min() + 0.5), np.floor(boxes[:, 2].min() + 0.5)
    x1, y1 = np.ceil(boxes[:, 1].max() - 0.5), np.ceil(boxes[:, 3].max() - 0.5)
    shift = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]])
    return (int(y1 - y0) + 1, int(x1 - x0) + 1), shift


def _lead(array) -> tuple[int, ...]:
    return tuple(int(s) for s in array.shape[:-2])


def blend_block(sources: Sequence[TileSource], box: tuple[int, int, int, int], *, mode: str = "feather",
                feather: float = 1e9, dtype=np.float32, fill=0, interpolation: str = "cubic",
                footprints: Sequence[Footprint | None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Blend the sources over the mosaic window ``box = (row0, row1, col0, col1)``.

    Parameters
    ----------
    sources : sequence of TileSource
        All sharing the same leading (channel) shape.
    mode : {"feather", "nearest"}
        Weighted mean with bilinear sampling, or the value of the highest-weight tile at the
        nearest pixel (for integer layers).
    feather : float
        Weight cap in pixels (default: no cap, a linear ramp from every border).
    fill : number
        Value where no tile covers the pixel.
    interpolation : {"cubic", "linear"}
        Resampling of real-valued layers (cubic keeps a fine texture sharper).
    footprints : sequence of Footprint or None, optional
        Each source's :func:`footprint` over ``box`` (made here when not given): the layers of one
        tile share it, so a caller blending several layers makes it once.

    Returns
    -------
    values : (C, rows, cols) or (rows, cols) array of ``dtype``
    weight : (rows, cols) float32
        Sum of the weights (0 where nothing covers the pixel, or only a tile's excluded disc).
    """
    if mode not in ("feather", "nearest"):
        raise ParameterError(f"mode must be 'feather' or 'nearest', got {mode!r}")
    if interpolation not in _INTERP:
        raise ParameterError(f"interpolation must be one of {sorted(_INTERP)}, got {interpolation!r}")
    r0, r1, c0, c1 = (int(v) for v in box)
    lead = _lead(sources[0].array) if sources else ()
    if footprints is None:
        footprints = [footprint(src.shape, src.transform, box, feather=feather, exclude=src.exclude)
                      for src in sources]
    placed = [(src, fp) for src, fp in zip(sources, footprints) if fp is not None]
    size = (r1 - r0, c1 - c0)
    if mode == "feather":
        out, wsum = _feather(placed, size, lead, _INTERP[interpolation], fill)
    else:
        out, wsum = _nearest(placed, size, lead, dtype, fill)
    return out.astype(dtype).reshape(lead + size), wsum.astype(np.float32)


def _window(src: TileSource, fp: Footprint, nch: int) -> np.ndarray:
    """The window of ``src`` that ``fp`` samples, harmonised, as (channels, rows, cols)."""
    ys0, ys1, xs0, xs1 = fp.window
    window = np.asarray(src.array[..., ys0:ys1, xs0:xs1])
    if src.value_map is not None:
        window = np.asarray(src.value_map(window))
    return window.reshape((nch, ys1 - ys0, xs1 - xs0))


def _feather(placed, size: tuple[int, int], lead: tuple[int, ...], interp: int, fill) -> tuple[np.ndarray, np.ndarray]:
    """The weighted mean of the placed ``(source, footprint)`` over a block of ``size``: every
    channel resampled by ``interp``; ``fill`` where no weight. Returns (values (C, rows, cols), weight sum)."""
    nch = int(np.prod(lead)) if lead else 1
    acc = np.zeros((nch,) + size, np.float32)
    wsum = np.zeros(size, np.float64)
    for src, fp in placed:
        window = _window(src, fp, nch)
        w32 = fp.weight32
        for ch in range(nch):
            plane = np.ascontiguousarray(window[ch], dtype=np.float32)
            sampled = cv2.remap(plane, fp.mx, fp.my, interp, borderMode=cv2.BORDER_REPLICATE)
            acc[ch][fp.sub] += np.multiply(w32, sampled, out=sampled)
        wsum[fp.sub] += fp.weight
    covered = wsum > 0
    out = np.full((nch,) + size, fill, np.float32)
    np.divide(acc, wsum.astype(np.float32), out=out, where=covered[None])
    return np.where(np.isfinite(out), out, fill), wsum


def _nearest(placed, size: tuple[int, int], lead: tuple[int, ...], dtype, fill) -> tuple[np.ndarray, np.ndarray]:
    """The value of the highest-weight placed source at the nearest pixel over a block of ``size``;
    where only excluded discs cover a pixel, the disc's tile value OR-ed with its ``exclude_value``;
    ``fill`` where nothing does. Returns (values (C, rows, cols), weight sum)."""
    nch = int(np.prod(lead)) if lead else 1
    acc = np.zeros((nch,) + size, dtype)
    wsum = np.zeros(size, np.float64)
    best = np.zeros(size, np.float64)
    fallback = np.zeros((nch,) + size, dtype)
    has_fallback = np.zeros(size, bool)
    for src, fp in placed:
        sub, weight = fp.sub, fp.weight
        better = weight > best[sub]
        spare = fp.in_disc & ~has_fallback[sub]
        if better.any() or spare.any():
            window = _window(src, fp, nch)
            ix = np.clip(np.rint(fp.mx).astype(np.intp), 0, window.shape[2] - 1)
            iy = np.clip(np.rint(fp.my).astype(np.intp), 0, window.shape[1] - 1)
            for ch in range(nch):
                acc[ch][sub][better] = window[ch][iy[better], ix[better]]
                taken = window[ch][iy[spare], ix[spare]]
                fallback[ch][sub][spare] = taken | np.asarray(src.exclude_value, taken.dtype)
            best[sub] = np.where(better, weight, best[sub])
            has_fallback[sub] |= spare
        wsum[sub] += weight
    return np.where((wsum > 0)[None], acc, np.where(has_fallback[None], fallback, fill)), wsum


@dataclass
class Footprint:
    """Where one tile falls on an output block: the part of the block it reaches (``sub``), its
    blending weight and excluded discs there, the sampling maps (``mx``, ``my``, float32, in the
    window's pixels) and the window of the tile they sample (``ys0, ys1, xs0, xs1``)."""

    sub: tuple[slice, slice]
    weight: np.ndarray
    in_disc: np.ndarray
    mx: np.ndarray
    my: np.ndarray
    window: tuple[int, int, int, int]

    @property
    def weight32(self) -> np.ndarray:
        if getattr(self, "_w32", None) is None:
            self._w32 = self.weight.astype(np.float32)
        return self._w32


def footprint(shape: tuple[int, int], transform: np.ndarray, box: tuple[int, int, int, int], *,
              feather: float = 1e9, exclude: Sequence[tuple[float, float, float]] = ()) -> Footprint | None:
    """The :class:`Footprint` on the mosaic window ``box = (row0, row1, col0, col1)`` of a tile of
    ``shape`` (rows, cols) placed by ``transform``; None if the tile does not reach the window."""
    r0, r1, c0, c1 = (int(v) for v in box)
    th, tw = int(shape[0]), int(shape[1])
    bx0, bx1, by0, by1 = tile_bbox(shape, transform)
    # the part of the block the tile can reach: all the work below is on it only
    q0, q1 = max(r0, int(np.floor(by0)) - 1), min(r1, int(np.ceil(by1)) + 2)
    p0, p1 = max(c0, int(np.floor(bx0)) - 1), min(c1, int(np.ceil(bx1)) + 2)
    if q1 <= q0 or p1 <= p0:
        return None
    sub = (slice(q0 - r0, q1 - r0), slice(p0 - c0, p1 - c0))
    inv = np.linalg.inv(np.asarray(transform, float))
    gx = np.arange(p0, p1, dtype=np.float64)[None, :]
    gy = np.arange(q0, q1, dtype=np.float64)[:, None]
    xt = inv[0, 0] * gx + inv[0, 1] * gy + inv[0, 2]
    yt = inv[1, 0] * gx + inv[1, 1] * gy + inv[1, 2]
    dist = np.minimum(np.minimum(xt + 0.5, tw - 0.5 - xt), np.minimum(yt + 0.5, th - 0.5 - yt))
    inside = dist > 0
    if not inside.any():
        return None
    weight = np.where(inside, np.minimum(dist, feather), 0.0)
    weight, in_disc = _exclude_discs(weight, xt, yt, exclude)
    in_disc &= inside
    xin, yin = xt[inside], yt[inside]
    xs0 = max(0, int(np.floor(xin.min())) - 2)
    xs1 = min(tw, int(np.ceil(xin.max())) + 3)
    ys0 = max(0, int(np.floor(yin.min())) - 2)
    ys1 = min(th, int(np.ceil(yin.max())) + 3)
    mx = (xt - xs0).astype(np.float32)
    my = (yt - ys0).astype(np.float32)
    return Footprint(sub, weight, in_disc, mx, my, (ys0, ys1, xs0, xs1))


def _exclude_discs(weight: np.ndarray, xt: np.ndarray, yt: np.ndarray,
                   discs: Sequence[tuple[float, float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """Weights with the excluded discs made no-data, and where the discs are.

    Inside a disc of radius ``r`` the weight is 0; outside it rises linearly to the tile's own weight
    over ``max(4, r / 2)`` pixels, so a neighbour filling the disc meets the tile without an edge.
    ``xt, yt`` are the tile coordinates (col, row) of the output pixels.
    """
    in_disc = np.zeros(weight.shape, bool)
    for cx, cy, r in discs:
        ramp = max(4.0, 0.5 * r)
        d = np.sqrt((xt - cx) ** 2 + (yt - cy) ** 2)
        weight = weight * np.clip((d - r) / ramp, 0.0, 1.0)
        in_disc |= d <= r
    return weight, in_disc


def blend_layer(sources: Sequence[TileSource], shape: tuple[int, int], *, chunk: int = 512,
                mode: str = "feather", dtype=np.float32, feather: float = 1e9, fill=0,
                post: Callable[[np.ndarray], np.ndarray] | None = None, name: str = "blend"):
    """Dask array of the blended layer, one task per ``chunk x chunk`` output block.

    Parameters
    ----------
    sources : sequence of TileSource
    shape : (rows, cols)
        Mosaic shape (see :func:`mosaic_extent`; the transforms must already include its shift).
    post : callable, optional
        Applied to each blended block (for example renormalising normals).

    Returns
    -------
    dask.array.Array, shape ``lead + shape``, chunks ``lead`` whole and ``chunk`` in rows and cols.
    """
    import dask.array as da  # lazy: dask.array, loaded when blend_layer() runs

    if chunk < 1:
        raise ParameterError(f"chunk must be >= 1 pixel, got {chunk!r}")
    if not sources:
        raise ParameterError("no tiles to blend: every tile is unplaced")
    lead = _lead(sources[0].array)
    for s in sources:
        if _lead(s.array) != lead:
            raise ParameterError(f"tiles disagree on the layer's leading shape: {_lead(s.array)} vs {lead}")
    rows, cols = int(shape[0]), int(shape[1])
    full = lead + (rows, cols)
    chunks = tuple((n,) for n in lead) + (_split(rows, chunk), _split(cols, chunk))
    template = da.empty(full, chunks=chunks, dtype=np.uint8)

    def _block(_, block_info=None):
        loc = block_info[None]["array-location"]
        (r0, r1), (c0, c1) = loc[-2], loc[-1]
        values, _w = blend_block(sources, (r0, r1, c0, c1), mode=mode, feather=feather, dtype=dtype, fill=fill)
        if post is not None:
            values = post(values)
        return values

    return da.map_blocks(_block, template, dtype=dtype, chunks=chunks,
                         meta=np.empty((0,) * len(full), dtype=dtype),
                         name=f"{name}-{uuid.uuid4().hex[:12]}")


def _split(n: int, chunk: int) -> tuple[int, ...]:
    full, rest = divmod(n, chunk)
    return (chunk,) * full + ((rest,) if rest else ())
