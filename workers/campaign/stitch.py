"""Stitch fitted tiles into one stitched, multi-resolution result (``tessera stitch``, the end of a campaign).

:func:`stitch_results` reads like the algorithm:

1. open the tiles and check they fit together (one basis, the same layers);
2. align them (:func:`stitching.align.align_tiles`) on their registration layers (the MV layer,
   high-passed), read tile by tile: candidates from the campaign's approximate positions,
   statistical threshold, pairwise registration, global placement, unplaced tiles;
3. harmonise: per-tile gains from the overlaps (:func:`stitching.harmonise.pair_ratio` of the
   relit luminance at the lights both tiles sampled, on their matte pixels), one luminance scale;
4. blend every layer per output chunk with dask and write an OME-Zarr 0.5 pyramid per layer
   (:mod:`stitching.blend`, :mod:`stitching.pyramid`), the classes cut again on the stitched MV with
   the root tile's thresholds in the mosaic's scale;
5. write the attrs, mark the root an OME-Zarr collection of the layers
   (:func:`workers.campaign.pyramid.write_collection`), rename the temporary sibling into place, and put a
   layout picture and a report beside it, outside the zarr hierarchy (:func:`side_files`:
   ``mosaic.layout.png`` and ``mosaic.stitch.json`` for ``mosaic.zarr``). The pyramids' axes are in
   millimetres when the tiles' captures give one ``pixel_size_mm``, with no unit otherwise.

The result is a tessera result group (:func:`pipeline.io.result.open_result` reads it) whose layers
are multiscale groups, plus the group attr ``stitch`` describing tiles, transforms, gains and pairs.
"""

from __future__ import annotations

import contextlib
import json
import logging
import shutil
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import OutputExists, ParameterError, StitchError
from pipeline.io.campaign import capture_spheres
from pipeline.io.result import LAYERS, open_result, open_store_result, source_capture_meta
from pipeline.rbf import model_of
from pipeline.options import StitchOptions
from stitching.align import tile_hint
from stitching.harmonise import tile_directions
from stitching.layout import plot_layout
from storage.store import store_fs, store_path
from workers.runtime.cluster import client_for
from workers.campaign.stitch_job import OUTSIDE_FLAG, SPHERE_FLAG, stitch_tiles
from workers.campaign.stitch_tasks import tile_spec

logger = logging.getLogger(__name__)

__all__ = ["OUTSIDE_FLAG", "SPHERE_FLAG", "open_tiles", "side_files", "stitch_results", "tile_lights", "tile_spheres"]



def tile_spheres(result, *, margin: float = 1.2, pad: float = 3.0) -> list[tuple[float, float, float]]:
    """Discs (cx, cy, r) of a tile result's calibration spheres (from its source capture's
    ``capture.json``, enlarged by ``margin`` and ``pad`` pixels); [] if none."""
    return capture_spheres(result.attrs.get("source"), margin=margin, pad=pad)


def side_files(out: str | Path) -> tuple[Path, Path]:
    """The layout picture and the report of a stitched result ``out``, beside it (not inside its zarr
    hierarchy, where only zarr nodes belong): ``M.layout.png`` and ``M.stitch.json`` for ``M.zarr``."""
    out = Path(out)
    stem = out.name.removesuffix(".zarr")
    return out.parent / f"{stem}.layout.png", out.parent / f"{stem}.stitch.json"


def _pixel_size_mm(results) -> float | None:
    """The tiles' ``pixel_size_mm`` (their captures' ``capture.json``) when every tile gives the same."""
    sizes = {source_capture_meta(res).get("pixel_size_mm") for res in results}
    if len(sizes) != 1:
        return None
    size = sizes.pop()
    return float(size) if isinstance(size, (int, float)) and size > 0 else None


def tile_lights(result, angle: float = 0.0) -> np.ndarray:
    """The directions (N, 3) a tile result sampled, in the mosaic frame (its ``angle``)."""
    return tile_directions(result.attrs.get("lights"), result.attrs.get("light_positions"), angle)


def _one_learnt_basis(results, opened) -> None:
    """Tiles of a learnt basis blend in one basis (a campaign's): else :class:`StitchError`."""
    if model_of(opened[0].attrs) is None:
        return
    first = opened[0].attrs["basis_model"]
    for p, res in zip(results[1:], opened[1:]):
        d = res.attrs["basis_model"]
        if d["lights"] != first["lights"] or d["mean"] != first["mean"] or d["components"] != first["components"]:
            raise StitchError(f"{p}: its learnt basis differs from {results[0]}'s; tiles blend in one basis: run "
                              "them as one campaign (`tessera run`), or fit them with --basis ptm")


def open_tiles(results, names, *, mask_spheres: bool, options=None) -> tuple[list, list[str], list[dict]]:
    """Step 1: open every tile result's metadata (a local folder or a store URL); they must share
    the basis and the layers. Returns the results, their names and the tasks' tile specs."""
    results = [p[len("file://"):] if isinstance(p, str) and p.startswith("file://") else p for p in results]
    remote = [isinstance(p, str) and "://" in p for p in results]
    opened = [open_store_result(p, options) if r else open_result(p) for p, r in zip(results, remote)]
    names = list(names) if names is not None else [str(p).rstrip("/").rsplit("/", 1)[-1].removesuffix(".zarr")
                                                   for p in results]
    first = opened[0]
    basis = first.attrs.get("basis", "ptm") or "ptm"
    layers = [name for name in LAYERS if name in first.layers]
    for p, res in zip(results, opened):
        if (res.attrs.get("basis", "ptm") or "ptm") != basis:
            raise StitchError(f"{p}: basis {res.attrs.get('basis')!r} differs from {results[0]}'s {basis!r}; "
                              "fit every tile with the same basis")
        if res.layers != layers:
            raise StitchError(f"{p}: layers {res.layers} differ from {results[0]}'s {layers}; fit every tile the same way")
    _one_learnt_basis(results, opened)
    if "mean" not in layers and "rgb" not in layers:
        raise StitchError(f"{results[0]}: no 'mean' or 'rgb' layer to register on")
    specs = [tile_spec(p if r else str(Path(p).absolute()), res, tile_spheres(res) if mask_spheres else [],
                       first=k == 0) for k, (p, r, res) in enumerate(zip(results, remote, opened))]
    return opened, names, specs


@contextlib.contextmanager
def _scheduler(scheduler: str | None):
    """The scheduler the stitch's tasks run on (given to every ``dask.compute`` of
    :func:`workers.campaign.stitch_job.stitch_tiles`; dask's config is left alone): a client of
    ``scheduler`` when an address is given (not made dask's default client), else dask's threaded
    scheduler."""
    if scheduler:
        with client_for(scheduler, set_as_default=False) as client:
            yield client
    else:
        yield "threads"


def stitch_results(results: Sequence[str | Path], out: str | Path, *, names: Sequence[str] | None = None,
                   hints: Sequence[np.ndarray | None] | None = None, options: StitchOptions | None = None,
                   scheduler: str | None = None, progress: Callable[[float, str], None] | None = None,
                   extra_attrs: Mapping[str, Any] | None = None, overwrite: bool = False) -> Path:
    """Stitch fitted tiles into one multi-resolution result at ``out``.

    Parameters
    ----------
    results : sequence of paths
        Tile results (``tessera fit`` output), all with the same basis and layers.
    out : path
        The stitched result group to write (a temporary sibling is renamed at the end).
    names : tile names (default: the result folder names)
    hints : approximate tile -> mosaic transforms (:func:`stitching.align.tile_hint`), None where unknown
    options : StitchOptions (default: its defaults)
    scheduler : dask scheduler address, or None for the local threaded scheduler
    progress : callable(fraction, step)
    extra_attrs : more group attrs of the result
    overwrite : replace an existing ``out``

    Returns
    -------
    Path of the result. Unplaced tiles are listed in its ``stitch`` attr (and logged).

    Raises
    ------
    StitchError
        Tiles that do not fit together (different bases or layers), or none can be placed.
    """
    opts = options if options is not None else StitchOptions()
    report = progress or (lambda f, s: None)
    out = Path(out)
    if len(results) < 1:
        raise ParameterError("give at least one tile result to stitch")
    if out.exists() and not overwrite:
        raise OutputExists(out)
    opened, names, specs = open_tiles(results, names, mask_spheres=opts.mask_spheres)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_root = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))  # a sibling: rename is atomic
    layout_path, report_path = side_files(out)

    def side(alignment, info):
        info["layout"] = layout_path.name
        plot_layout(alignment, [tuple(t["shape"]) for t in specs], tmp_root / layout_path.name, names=names,
                    hints=hints)

    try:
        target = tmp_root / "r.zarr"
        with _scheduler(scheduler) as tasks_on:
            info = stitch_tiles(specs, str(target), hints=hints, opts=opts, names=names, extra_attrs=extra_attrs,
                                pixel_size_mm=_pixel_size_mm(opened), base_attrs=opened[0].attrs,
                                progress=report, side=side, scheduler=tasks_on)
        info.pop("timings", None)
        (tmp_root / report_path.name).write_text(json.dumps(info, indent=2), encoding="utf-8")
        if out.exists():
            shutil.rmtree(out)
        target.rename(out)
        for path in (layout_path, report_path):
            (tmp_root / path.name).replace(path)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    unplaced = info["unplaced"]
    if unplaced:
        logger.warning("tiles not placed (no accepted overlap): %s", ", ".join(unplaced))
    return out


def stitch_in_store(urls: list[str], mosaic_url: str, doc, store: Mapping[str, Any], options,
                    progress: Callable[[float, str], None] | None = None, scheduler=None) -> str:
    """Stitch the tile results at ``urls`` (in the store) into ``mosaic_url`` by tasks on ``scheduler``
    (a distributed client; None: dask's default); the layout picture and report go beside it.
    Returns ``mosaic_url``."""
    fs = store_fs(store)
    opened, names, specs = open_tiles(urls, [t.name for t in doc.tiles], mask_spheres=options.mask_spheres,
                                       options=store.get("options"))
    hints = [tile_hint(t.position, t.rotation, tuple(s["shape"])) for t, s in zip(doc.tiles, specs)]
    layout, report_path = (store_path(str(p)) for p in side_files(mosaic_url.split("://", 1)[-1]))

    def side(alignment, info):
        info["layout"] = layout.rsplit("/", 1)[-1]
        with tempfile.TemporaryDirectory() as tmp:
            png = plot_layout(alignment, [tuple(s["shape"]) for s in specs], Path(tmp) / "layout.png", names=names,
                              hints=hints)
            fs.put_file(str(png), layout)

    info = stitch_tiles(specs, mosaic_url, options=store.get("options"), hints=hints, opts=options, names=names,
                        base_attrs=opened[0].attrs, progress=progress, side=side, scheduler=scheduler,
                        extra_attrs={"campaign": {"name": doc.name, "capture_type": doc.capture_type},
                                     "publication": doc.iiif.model_dump(exclude_none=True) if doc.iiif else None})
    fs.pipe_file(report_path, json.dumps(info, indent=2, default=str).encode())
    return mosaic_url
