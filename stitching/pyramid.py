"""OME-Zarr 0.5 multiscale images, one per result layer, written level by level.

Layout of one layer ``name`` inside a zarr v3 result group (as ome-zarr-py writes a multiscale image):

* ``name/0``, ``name/1``, ... arrays, each level half the size of the previous one, **made from the
  previous level read back** (so memory stays bounded however large the mosaic);
* chunks ``(C, 512, 512)`` (channel axis whole): the 512-pixel tiles of the IIIF export fall on
  chunk boundaries at every level; dask blocks equal zarr chunks so no two tasks write one chunk;
* axes ``c, y, x`` for (C, Y, X) layers and ``y, x`` for (Y, X) layers, each level with its
  ``scale`` transform, written once at the end in the group attr ``ome`` (OME-NGFF 0.5): in
  millimetres (``unit: millimeter``, scale ``pixel_size_mm * 2^k``) when the capture's pixel size is
  known, else in pixels with no unit (OME-NGFF units are UDUNITS-2 lengths; "pixel" is none).

The result group holding the layers is a collection of multiscale images: :func:`workers.campaign.pyramid.write_collection`
gives its root the transitional ``bioformats2raw.layout`` (the OME-NGFF 0.5 way to hold several
images in one hierarchy) and an ``OME`` group whose ``series`` lists the layers, so OME-Zarr
readers find every layer. Files that are not zarr nodes do not belong inside the hierarchy.

Downsampling by 2 per level, by :func:`pipeline.pyramid.downsample_block` (the export's 8-bit levels
use the same rule): the mean of each 2 x 2 block for real-valued layers (``mean``), renormalised for
unit vectors (``normals``), the top-left pixel for labels (``nearest``: classes), and the bitwise OR
for bit fields (``or``: flags, so a flagged pixel stays visible).
"""

from __future__ import annotations

from typing import Any

__all__ = ["OME_VERSION", "DOWNSAMPLE", "n_levels", "multiscale_attrs"]

OME_VERSION = "0.5"
#: how each result layer is reduced from one level to the next (a method of
#: :func:`pipeline.pyramid.downsample_block`; the others: ``mean``)
DOWNSAMPLE = {"normals": "normals", "classes": "nearest", "flags": "or"}


def n_levels(shape: tuple[int, int], tile: int = 512) -> int:
    """Number of levels: halve until the whole image fits in one ``tile`` (at least 1)."""
    rows, cols = int(shape[0]), int(shape[1])
    levels = 1
    while max(rows, cols) > tile:
        rows, cols = (rows + 1) // 2, (cols + 1) // 2
        levels += 1
    return levels


def multiscale_attrs(name: str, ndim: int, levels: int, *, pixel_size_mm: float | None = None) -> dict[str, Any]:
    """The ``ome`` attribute (OME-NGFF 0.5) of a multiscale image with ``levels`` levels.

    ``pixel_size_mm`` (the capture's, when known) gives the spatial axes the unit ``millimeter`` and
    level ``k`` the scale ``pixel_size_mm * 2^k``; without it the axes have no unit (pixels).
    """
    unit = {"unit": "millimeter"} if pixel_size_mm else {}
    size = float(pixel_size_mm) if pixel_size_mm else 1.0
    axes = ([{"name": "c", "type": "channel"}] if ndim == 3 else []) + [
        {"name": "y", "type": "space", **unit}, {"name": "x", "type": "space", **unit}]
    lead = [1.0] if ndim == 3 else []
    datasets = [{"path": str(k), "coordinateTransformations": [
        {"type": "scale", "scale": lead + [size * 2 ** k, size * 2 ** k]}]} for k in range(levels)]
    return {"version": OME_VERSION, "multiscales": [{"name": name, "axes": axes, "datasets": datasets,
                                                     "type": "2x2 block reduction"}]}
