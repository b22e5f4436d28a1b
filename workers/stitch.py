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
   (:func:`workers.pyramid.write_collection`), rename the temporary sibling into place, and put a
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
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import dask
import dask.array as da
import numpy as np
import zarr
from scipy.ndimage import map_coordinates

from pipeline.cuts import classify
from pipeline.errors import OutputExists, ParameterError, StitchError
from pipeline.io.campaign import capture_spheres
from pipeline.io.export_common import source_capture_meta
from pipeline.io.result import LAYERS, finish_attrs, open_result
from pipeline.normals import renormalise
from pipeline.rbf import model_of
from pipeline.options import StitchOptions
from stitching.align import AlignParams, Alignment, align_tiles
from stitching.blend import TileSource, blend_layer, mosaic_extent
from stitching.harmonise import estimate_gains, harmonise_layer, overlap_points, pair_ratio, tile_directions
from stitching.layout import plot_layout
from stitching.pyramid import DOWNSAMPLE
from stitching.registration import registration_layer
from workers.cluster import get_client
from workers.pyramid import write_collection, write_multiscale

logger = logging.getLogger(__name__)

__all__ = ["OUTSIDE_FLAG", "SPHERE_FLAG", "side_files", "stitch_results", "tile_lights", "tile_spheres"]

OUTSIDE_FLAG = "outside_mosaic"
#: flag bit of the mosaic pixels in a tile's calibration-sphere region (no-data) that no other tile covers
SPHERE_FLAG = "calibration_sphere"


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


@dataclass
class _Tiles:
    """The opened tile results of a stitch and what the steps need of them."""

    paths: list
    names: list[str]
    opened: list
    basis: str
    layers: list[str]
    excludes: list
    model: Any = None  # the tiles' learnt basis (one for all), None for a closed-form basis

    @property
    def shapes(self) -> list[tuple[int, int]]:
        return [(res.height, res.width) for res in self.opened]

    @property
    def scales(self) -> np.ndarray:
        return np.array([float(res.attrs.get("luminance_scale", 1.0) or 1.0) for res in self.opened])


class _Layers:
    """Registration layers of the tiles, read on demand with a small LRU cache (bounded memory)."""

    def __init__(self, results, sigma: float, cache: int, exclude=None):
        self._results = results
        self._exclude = exclude or [()] * len(results)
        self._sigma = sigma
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._size = max(2, int(cache))

    def __len__(self) -> int:
        return len(self._results)

    def __getitem__(self, k: int) -> np.ndarray:
        k = int(k)
        if k in self._cache:
            self._cache.move_to_end(k)
            return self._cache[k]
        res = self._results[k]
        source = "mean" if "mean" in res.group else "rgb"
        layer = registration_layer(np.asarray(res.read(source)), sigma=self._sigma, exclude=self._exclude[k])
        self._cache[k] = layer
        if len(self._cache) > self._size:
            self._cache.popitem(last=False)
        return layer


def _sample(array, pts: np.ndarray) -> np.ndarray:
    """Bilinear samples of a (C, Y, X) or (Y, X) array at points ``pts`` (2, n) = (x, y), reading one
    window: (C, n) or (n,)."""
    xs, ys = pts
    h, w = array.shape[-2:]
    x0, x1 = max(0, int(np.floor(xs.min()))), min(w, int(np.ceil(xs.max())) + 2)
    y0, y1 = max(0, int(np.floor(ys.min()))), min(h, int(np.ceil(ys.max())) + 2)
    win = np.asarray(array[..., y0:y1, x0:x1], dtype=np.float64)
    planes = win.reshape((-1,) + win.shape[-2:])
    out = np.stack([map_coordinates(p, [ys - y0, xs - x0], order=1, mode="nearest") for p in planes])
    return out if win.ndim == 3 else out[0]


def _samples(res, pts: np.ndarray, names: Sequence[str]) -> dict[str, np.ndarray]:
    return {name: _sample(res.array(name), pts) for name in names if name in res.layers}


@contextlib.contextmanager
def _scheduler(scheduler: str | None):
    """Use a dask distributed client when an address is given, else dask's threaded scheduler."""
    if scheduler:
        client = get_client(scheduler)
        try:
            yield
        finally:
            client.close()
    else:
        with dask.config.set(scheduler="threads"):
            yield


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
    tiles = _open_tiles(results, names, mask_spheres=opts.mask_spheres)
    alignment = _align(tiles, hints, opts, lambda f, s: report(0.4 * f, s))
    pl = alignment.placement
    gains, ratios = _gains(tiles, alignment, opts)
    out_scale = float(max(gains[k] * tiles.scales[k] for k in pl.placed))
    factors = {k: float(gains[k] * tiles.scales[k] / out_scale) for k in pl.placed}
    report(0.45, "gains")

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_root = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))  # a sibling: rename is atomic
    try:
        target = tmp_root / "r.zarr"
        group = zarr.open_group(str(target), mode="w", zarr_format=3)
        pixel_mm = _pixel_size_mm(tiles.opened[k] for k in pl.placed)
        with _scheduler(scheduler):
            mosaic = _blend_layers(group, tiles, pl, factors, opts, lambda f, s: report(0.45 + 0.5 * f, s),
                                   pixel_size_mm=pixel_mm)
        write_collection(group, tiles.layers)
        layout_path, report_path = side_files(out)
        stitch_info = _stitch_report(alignment, tiles, mosaic["transforms"], gains, factors, ratios, opts,
                                     mosaic["shift"])
        stitch_info.update(layout=layout_path.name, pixel_size_mm=pixel_mm)
        first = tiles.opened[0]
        attrs = {k: v for k, v in first.attrs.items() if k not in ("format", "tessera_version", "height", "width")}
        attrs.update({"luminance_scale": out_scale, "thresholds": mosaic["thresholds"],
                      "flag_bits": mosaic["flag_bits"], "source": [str(p) for p in results], "stitch": stitch_info,
                      **dict(extra_attrs or {})})
        finish_attrs(group, attrs, height=mosaic["shape"][0], width=mosaic["shape"][1])
        plot_layout(alignment, tiles.shapes, tmp_root / layout_path.name, names=tiles.names, hints=hints)
        (tmp_root / report_path.name).write_text(json.dumps(stitch_info, indent=2), encoding="utf-8")
        if out.exists():
            shutil.rmtree(out)
        target.rename(out)
        for path in (layout_path, report_path):
            (tmp_root / path.name).replace(path)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    if pl.unplaced:
        logger.warning("tiles not placed (no accepted overlap): %s", ", ".join(tiles.names[k] for k in pl.unplaced))
    report(1.0, "stitched")
    return out


def _open_tiles(results, names, *, mask_spheres: bool) -> _Tiles:
    """Step 1: open every tile result; they must share the basis and the layers."""
    opened = [open_result(p) for p in results]
    names = list(names) if names is not None else [Path(p).name.removesuffix(".zarr") for p in results]
    first = opened[0]
    basis = first.attrs.get("basis", "ptm") or "ptm"
    layers = [name for name in LAYERS if name in first.layers]
    for p, res in zip(results, opened):
        if (res.attrs.get("basis", "ptm") or "ptm") != basis:
            raise StitchError(f"{p}: basis {res.attrs.get('basis')!r} differs from {results[0]}'s {basis!r}; "
                              "fit every tile with the same basis")
        if [n for n in LAYERS if n in res.layers] != layers:
            raise StitchError(f"{p}: layers {res.layers} differ from {results[0]}'s {layers}; fit every tile the same way")
    model = _shared_model(results, opened)
    if "mean" not in layers and "rgb" not in layers:
        raise StitchError(f"{results[0]}: no 'mean' or 'rgb' layer to register on")
    excludes = [tile_spheres(res) if mask_spheres else [] for res in opened]
    return _Tiles(list(results), names, opened, basis, layers, excludes, model)


def _shared_model(results, opened):
    """The tiles' learnt basis: one model for every tile (a campaign's), else :class:`StitchError`;
    None for a closed-form basis."""
    models = [model_of(res.attrs) for res in opened]
    if models[0] is None:
        return None
    first = opened[0].attrs["basis_model"]
    for p, res in zip(results[1:], opened[1:]):
        d = res.attrs["basis_model"]
        if d["lights"] != first["lights"] or d["mean"] != first["mean"] or d["components"] != first["components"]:
            raise StitchError(f"{p}: its learnt basis differs from {results[0]}'s; tiles blend in one basis: run "
                              "them as one campaign (`tessera run`), or fit them with --basis ptm")
    return models[0]


def _align(tiles: _Tiles, hints, opts: StitchOptions, report) -> Alignment:
    """Step 2: register the tiles pairwise and place them."""
    reg_layers = _Layers(tiles.opened, opts.sigma, opts.cache_tiles, tiles.excludes)
    params = AlignParams(min_overlap=opts.min_overlap, max_residual=opts.max_residual, max_shift=opts.max_shift)
    alignment = align_tiles(reg_layers, hints=hints, params=params, progress=report)
    if not alignment.placement.placed:
        raise StitchError("no tile could be placed; check the campaign's positions and overlaps")
    return alignment


def _gains(tiles: _Tiles, alignment: Alignment, opts: StitchOptions) -> tuple[np.ndarray, list]:
    """Step 3: per-tile gains from the ratios over the overlaps of the placed pairs."""
    pl = alignment.placement
    n = len(tiles.opened)
    if not opts.gains:
        return np.ones(n), []
    ratios = []
    for m in pl.used:
        ri, rj = tiles.opened[m.i], tiles.opened[m.j]
        pts = overlap_points(tiles.shapes[m.i], tiles.shapes[m.j], m.transform, exclude_i=tiles.excludes[m.i],
                             exclude_j=tiles.excludes[m.j])
        if pts is None:
            r, count, n_lights = float("nan"), 0, 0
        else:
            names = ("coefficients", "rgb", "g2", "mean")
            r, count, n_lights = pair_ratio(
                _samples(ri, pts[0], names), _samples(rj, pts[1], names),
                lights_i=tile_lights(ri, pl.angle(m.i)), lights_j=tile_lights(rj, pl.angle(m.j)),
                angle_i=pl.angle(m.i), angle_j=pl.angle(m.j), basis=tiles.basis, scale_i=tiles.scales[m.i],
                scale_j=tiles.scales[m.j], model=tiles.model)
        ratios.append((m.i, m.j, r, count, n_lights))
    return estimate_gains(n, [r[:4] for r in ratios], root=pl.root), ratios


def _flag_bits(first, any_spheres: bool) -> dict[str, int]:
    """The tiles' flag bits plus :data:`OUTSIDE_FLAG` (and :data:`SPHERE_FLAG` when spheres are masked)."""
    flag_bits = dict(first.attrs.get("flag_bits") or {})
    if OUTSIDE_FLAG not in flag_bits:
        flag_bits[OUTSIDE_FLAG] = (max(flag_bits.values()) + 1) if flag_bits else 0
    if any_spheres and SPHERE_FLAG not in flag_bits:
        flag_bits[SPHERE_FLAG] = max(flag_bits.values()) + 1
    return flag_bits


def _root_thresholds(tiles: _Tiles, root: int) -> list[float] | None:
    thresholds = tiles.opened[root].attrs.get("thresholds")
    if thresholds is None:
        return None
    try:
        return [float(t) for t in thresholds]
    except (TypeError, ValueError):
        return None


def _blend_layers(group, tiles: _Tiles, pl, factors: dict, opts: StitchOptions, report, *,
                  pixel_size_mm: float | None = None) -> dict[str, Any]:
    """Step 4: blend every layer into the mosaic and write its pyramid into ``group``."""
    angles = {k: pl.angle(k) for k in pl.placed}
    probe = [TileSource(tiles.opened[k].array(tiles.layers[0]), pl.transforms[k]) for k in pl.placed]
    shape, shift = mosaic_extent(probe)
    transforms = {k: shift @ pl.transforms[k] for k in pl.placed}
    flag_bits = _flag_bits(tiles.opened[0], any(tiles.excludes[k] for k in pl.placed))
    outside_value = 1 << int(flag_bits[OUTSIDE_FLAG])
    sphere_value = 1 << int(flag_bits[SPHERE_FLAG]) if SPHERE_FLAG in flag_bits else 0
    root_thresholds = _root_thresholds(tiles, pl.root)
    mosaic_thresholds = ([t * factors[pl.root] for t in root_thresholds] if root_thresholds is not None
                         else tiles.opened[0].attrs.get("thresholds"))
    for step, name in enumerate(tiles.layers):
        attrs = dict(tiles.opened[0].array(name).attrs)
        if name == "classes" and "mean" in tiles.layers and root_thresholds is not None:
            # one luminance scale, one set of MV cuts: the root tile's, in the mosaic's scale
            blended = da.from_zarr(group["mean"]["0"]).map_blocks(classify, mosaic_thresholds, dtype=np.uint8,
                                                                  meta=np.empty((0, 0), np.uint8))
        else:
            sources = [TileSource(tiles.opened[k].array(name), transforms[k],
                                  partial(harmonise_layer, name, factor=factors[k], angle=angles[k], basis=tiles.basis),
                                  exclude=tiles.excludes[k], exclude_value=sphere_value if name == "flags" else 0)
                       for k in pl.placed]
            nearest = name in ("classes", "flags")
            blended = blend_layer(sources, shape, chunk=opts.chunk, mode="nearest" if nearest else "feather",
                                  dtype=np.dtype(LAYERS[name][1]), feather=opts.feather or 1e9,
                                  fill=outside_value if name == "flags" else 0,
                                  post=renormalise if name == "normals" else None, name=f"blend-{name}")
        write_multiscale(group, name, blended, chunk=opts.chunk, method=DOWNSAMPLE.get(name, "mean"),
                         max_levels=opts.max_levels, attrs=attrs, pixel_size_mm=pixel_size_mm)
        report((step + 1) / len(tiles.layers), f"blend {name}")
    return {"shape": shape, "shift": shift, "transforms": transforms, "flag_bits": flag_bits,
            "thresholds": mosaic_thresholds}


def _stitch_report(alignment: Alignment, tiles: _Tiles, transforms, gains, factors, ratios, opts: StitchOptions,
                   shift) -> dict[str, Any]:
    """Step 5: the ``stitch`` attr (and ``stitch.json``): tiles, pairs, gains, options."""
    pl = alignment.placement
    names = tiles.names
    entries = []
    for k, name in enumerate(names):
        h, w = tiles.shapes[k]
        entry = {"name": name, "result": str(tiles.paths[k]), "height": h, "width": w, "placed": k in transforms}
        if k in transforms:
            entry.update({"transform": np.round(transforms[k], 9).tolist(), "angle": pl.angle(k),
                          "gain": float(gains[k]), "factor": factors[k]})
        entries.append(entry)
    pairs = [{"i": m.i, "j": m.j, "tiles": [names[m.i], names[m.j]], "method": m.method, "score": m.score,
              "overlap": m.overlap, "accepted": m.accepted, "reason": m.reason,
              "residual": pl.residuals.get((m.i, m.j))} for m in alignment.matches]
    return {
        "tiles": entries,
        "unplaced": [names[k] for k in pl.unplaced],
        "root": names[pl.root],
        "threshold": alignment.threshold,
        "null_score_median": float(np.median(alignment.null_scores)) if alignment.null_scores.size else None,
        "pairs": pairs,
        "gain_ratios": [{"i": i, "j": j, "ratio": r, "pixels": c, "lights": nl} for i, j, r, c, nl in ratios],
        "mosaic_shift": np.round(shift, 9).tolist(),
        "options": opts.to_dict(),
        "layout": "layout.png",
    }
