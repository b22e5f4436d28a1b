"""Writing the OME-Zarr 0.5 pyramid of a stitched layer into a store (the stitch's last step).

The pure parts (the 2 x 2 reductions, the number of levels, the metadata) are :mod:`stitching.pyramid`;
here the levels are stored and read back, one after the other.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import dask.array as da
import numpy as np
import zarr

from pipeline.errors import ParameterError
from pipeline.pyramid import downsample_block
from stitching.pyramid import OME_VERSION, multiscale_attrs, n_levels

__all__ = ["write_collection", "write_multiscale"]


def write_multiscale(group: zarr.Group, name: str, level0, *, chunk: int = 512, method: str = "mean",
                     max_levels: int | None = None, attrs: Mapping[str, Any] | None = None,
                     pixel_size_mm: float | None = None) -> zarr.Group:
    """Write ``level0`` (a dask array (C, Y, X) or (Y, X)) and its downsampled levels under ``group[name]``.

    Each level is stored, then read back from the store to make the next one: the graph never
    holds more than a few chunks per worker. The levels are computed in order (with the current dask
    scheduler), so unlike ome-zarr-py there is no ``compute=False``. Metadata is written last.

    Parameters
    ----------
    group : zarr.Group
        The (result) group to write into; ``group[name]`` is created (it must not exist).
    level0 : dask.array.Array
    chunk : int
        Spatial chunk (and IIIF tile) size.
    method : str
        Downsampling method (:func:`downsample_block`).
    attrs : mapping, optional
        Extra attributes of the layer group (for example ``basis`` and ``terms``).
    pixel_size_mm : float, optional
        Size of a level-0 pixel on the surface, when known (:func:`multiscale_attrs`).

    Returns
    -------
    zarr.Group of the layer.
    """
    if level0.ndim not in (2, 3):
        raise ParameterError(f"a layer must be (C, Y, X) or (Y, X), got {level0.ndim} dimensions")
    levels = n_levels(level0.shape[-2:], chunk)
    if max_levels is not None:
        levels = max(1, min(levels, int(max_levels)))
    node = group.create_group(name)
    dims = (("c",) if level0.ndim == 3 else ()) + ("y", "x")
    current = level0
    for k in range(levels):
        shape = tuple(int(s) for s in current.shape)
        zchunks = shape[:-2] + (min(chunk, shape[-2]), min(chunk, shape[-1]))
        arr = node.create_array(str(k), shape=shape, chunks=zchunks, dtype=current.dtype, fill_value=0,
                                dimension_names=dims)
        current = current.rechunk(zchunks)
        da.store(current, arr, lock=False)
        if k + 1 < levels:
            src = da.from_zarr(arr, chunks=shape[:-2] + (2 * chunk, 2 * chunk))
            out_chunks = tuple((n,) for n in shape[:-2]) + tuple(
                tuple((c + 1) // 2 for c in ax) for ax in src.chunks[-2:])
            current = src.map_blocks(downsample_block, method, dtype=src.dtype, chunks=out_chunks,
                                     meta=np.empty((0,) * src.ndim, src.dtype))
    node.attrs.update({"ome": multiscale_attrs(name, level0.ndim, levels, pixel_size_mm=pixel_size_mm),
                       **dict(attrs or {})})
    return node


def write_collection(group: zarr.Group, names) -> None:
    """Mark ``group`` as a collection of the multiscale images ``names`` (OME-NGFF 0.5).

    The root gets ``ome: {"version", "bioformats2raw.layout": 3}`` and a group ``OME`` whose
    ``ome.series`` lists the images' paths, as the specification's transitional layout for several
    images in one hierarchy says; call it once every layer is written.
    """
    names = [str(n) for n in names]
    missing = [n for n in names if n not in group]
    if missing:
        raise ParameterError(f"write_collection: no layer group {missing} in {group.store_path}; write them first")
    ome = group.create_group("OME", overwrite=True)
    ome.attrs.update({"ome": {"version": OME_VERSION, "series": names}})
    group.attrs.update({"ome": {"version": OME_VERSION, "bioformats2raw.layout": 3}})
