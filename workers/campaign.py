"""Campaigns: many tiles (capture sets) of one surface -> one stitched, multi-resolution result.

:func:`run_campaign` (what ``tessera run`` and the service call) reads like the algorithm:

<<<<<<< HEAD
1. registration layers (the MV layer, high-passed) read tile by tile;
2. alignment (:func:`stitching.align.align_tiles`): candidates from the campaign's approximate
   positions, statistical threshold, pairwise registration, global placement, unplaced tiles;
3. harmonisation: per-tile gains from the overlaps (relit luminance of the rotated coefficients at
   the lights both tiles sampled, on their matte pixels, or the MV layer), one luminance scale, rotation of the directional layers; the
   classes are cut again on the stitched MV with the root tile's thresholds in the mosaic's scale;
4. blending per output chunk with dask and an OME-Zarr 0.5 pyramid per layer
   (:mod:`stitching.blend`, :mod:`stitching.pyramid`), written to a temporary sibling and renamed;
5. a layout picture and a report beside the result, outside its zarr hierarchy (:func:`side_files`:
   ``mosaic.layout.png`` and ``mosaic.stitch.json`` for ``mosaic.zarr``); the result's root is an
   OME-Zarr collection of its layers (:func:`stitching.pyramid.write_collection`), in millimetres
   when the captures' ``pixel_size_mm`` is known.

The result is a tessera result group (:func:`pipeline.io.result.open_result` reads it) whose layers
are multiscale groups, plus the group attr ``stitch`` describing tiles, transforms, gains and pairs.
=======
1. read ``campaign.json`` (:func:`pipeline.io.campaign.load_campaign`);
2. start one local cluster for every tile's fit (unless a scheduler is given);
3. per tile: calibrate its lights where it has a sphere (:func:`workers.lights.run_lights`), then
   fit it (:func:`workers.fit.run_fit`) into ``<out>.tiles/<name>.zarr``; a finished tile fit is
   reused, so an interrupted run resumes;
4. the position hints of ``campaign.json`` as transforms (:func:`stitching.align.tile_hint`);
5. stitch the tile fits (:func:`workers.stitch.stitch_results`).
>>>>>>> main
"""

from __future__ import annotations

import contextlib
import logging
import shutil
from collections.abc import Callable
from pathlib import Path

<<<<<<< HEAD
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from pipeline.errors import FormatError, ParameterError, StitchError
from pipeline.io.result import LAYERS, RESULT_FORMAT, finish_attrs, open_result
from stitching.align import Alignment, align_tiles
from stitching.blend import TileSource, blend_layer, mosaic_extent
from stitching.harmonise import (estimate_gains, harmonise_layer, light_rotation, matte_pixels, overlap_ratio,
                                relight_luminance, rotate_coefficients, shared_lights)
from stitching.layout import plot_layout
from stitching.pyramid import DOWNSAMPLE, write_collection, write_multiscale
from stitching.registration import registration_layer, similarity
=======
from pipeline.errors import FormatError, OutputExists
from pipeline.io.campaign import Campaign, load_campaign
from pipeline.io.capture import open_capture
from pipeline.io.result import RESULT_FORMAT, open_result
from pipeline.options import CampaignOptions
from stitching.align import tile_hint
from workers.cluster import client_for
from workers.fit import run_fit
from workers.lights import run_lights
from workers.stitch import stitch_results
>>>>>>> main

logger = logging.getLogger(__name__)

__all__ = ["run_campaign"]


<<<<<<< HEAD
class CampaignTile(BaseModel):
    """One tile of ``campaign.json``."""

    model_config = ConfigDict(extra="allow")
    name: str
    path: str
    position: list[float] | None = Field(default=None, min_length=2, max_length=2)
    rotation: float | None = None


class Campaign(BaseModel):
    """``campaign.json`` (docs/ARCHITECTURE.md): name, capture type, tiles with optional hints."""

    model_config = ConfigDict(extra="allow")
    name: str
    capture_type: str = "free-hand"
    tiles: list[CampaignTile] = Field(min_length=1)


@dataclass
class StitchOptions:
    """Options of the stitch (every one is recorded in the result's ``stitch`` attr).

    Attributes
    ----------
    chunk : int
        Output chunk and IIIF tile size (pixels).
    sigma : float
        High-pass sigma (pixels) of the registration layer.
    min_overlap : int
        Smallest overlap (pixels both ways) of a joined pair.
    max_residual : float
        Pairs with a larger residual (pixels) in the global solve are dropped.
    feather : float or None
        Cap of the feather weight (pixels); None: a ramp from each border to the tile's centre.
    gains : bool
        Estimate per-tile gains from the overlaps (else 1).
    max_levels : int or None
        Cap on the pyramid levels.
    cache_tiles : int
        Registration layers kept in memory at once.
    mask_spheres : bool
        Leave each tile's calibration spheres (from its capture's ``capture.json``) out of the
        registration and the gains, and let other tiles cover them in the blend.
    max_shift : float or None
        How far (pixels) a true shift may be from the campaign's hint (default: from the overlap).
    """

    chunk: int = 512
    sigma: float = 8.0
    min_overlap: int = 16
    max_residual: float = 1.0
    feather: float | None = None
    gains: bool = True
    max_levels: int | None = None
    cache_tiles: int = 4
    mask_spheres: bool = True
    max_shift: float | None = None
    overwrite: bool = False


@dataclass
class CampaignOptions:
    """Options of :func:`run_campaign`: the fit's (passed to ``run_fit``) and the stitch's."""

    fit: Any = None
    stitch: StitchOptions = field(default_factory=StitchOptions)
    calibrate_lights: bool = True
    keep_tiles: bool = True
    fit_chunk: int = 512


def _stitch_options(options) -> StitchOptions:
    if options is None:
        return StitchOptions()
    if isinstance(options, StitchOptions):
        return options
    if isinstance(options, Mapping):
        known = StitchOptions.__dataclass_fields__
        bad = sorted(set(options) - set(known))
        if bad:
            raise ParameterError(f"unknown stitch option(s) {bad}; known: {sorted(known)}")
        return StitchOptions(**options)
    raise ParameterError(f"stitch options must be StitchOptions or a mapping, got {type(options).__name__}")


def load_campaign(campaign_dir: str | Path) -> tuple[Path, Campaign]:
    """Read and validate ``campaign.json``; every tile folder must exist.

    Raises
    ------
    FormatError
        Naming the file and the field (or the missing tile folder) and what to do.
    """
    root = Path(campaign_dir)
    path = root / CAMPAIGN_JSON if root.is_dir() else root
    if path.name != CAMPAIGN_JSON or not path.is_file():
        raise FormatError(f"{root}: no {CAMPAIGN_JSON} there; give a campaign folder (see docs/ARCHITECTURE.md)")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        line = getattr(exc, "lineno", None)
        where = f"{path}:{line}" if line else f"{path}"
        raise FormatError(f"{where}: not valid JSON ({exc}); fix the file") from None
    try:
        campaign = Campaign.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(p) for p in err["loc"])
        raise FormatError(f"{path}: field {loc!r}: {err['msg']}; fix campaign.json") from None
    names = [t.name for t in campaign.tiles]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise FormatError(f"{path}: tile names {dup} appear more than once; give each tile its own name")
    for t in campaign.tiles:
        if not (path.parent / t.path).is_dir():
            raise FormatError(f"{path}: tile {t.name!r}: folder {t.path!r} does not exist; fix its 'path'")
    return path.parent, campaign


def tile_hint(position: Sequence[float] | None, rotation: float | None, shape: tuple[int, int]) -> np.ndarray | None:
    """Approximate tile -> mosaic transform from ``campaign.json``'s hints (None without a position).

    As the simulator writes them: ``position`` = (x, y) of the *unrotated* tile's origin in the mosaic,
    ``rotation`` = degrees by which the tile's image shows the surface turned counter-clockwise (as
    displayed) about the tile's centre. The tile's axes are then turned clockwise in the mosaic, so
    the transform is ``similarity(angle=-rotation)`` about the centre.
    """
    if position is None:
        return None
    h, w = int(shape[0]), int(shape[1])
    t = similarity(angle=-float(rotation or 0.0))
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    t[:2, 2] = np.array([float(position[0]), float(position[1])]) + centre - t[:2, :2] @ centre
    return t


def tile_spheres(result, *, margin: float = 1.2, pad: float = 3.0) -> list[tuple[float, float, float]]:
    """Discs (cx, cy, r) of a tile's calibration spheres, from the ``capture.json`` of the result's
    source capture (enlarged by ``margin`` and ``pad`` pixels for the shadow and the rim); [] if none."""
    from pipeline.io.export_common import sphere_discs

    return sphere_discs(result, margin=margin, pad=pad)


def side_files(out: str | Path) -> tuple[Path, Path]:
    """The layout picture and the report of a stitched result ``out``, beside it (not inside its zarr
    hierarchy, where only zarr nodes belong): ``M.layout.png`` and ``M.stitch.json`` for ``M.zarr``."""
    out = Path(out)
    stem = out.name.removesuffix(".zarr")
    return out.parent / f"{stem}.layout.png", out.parent / f"{stem}.stitch.json"


def _pixel_size_mm(results) -> float | None:
    """The tiles' ``pixel_size_mm`` (their captures' ``capture.json``) when every tile gives the same."""
    from pipeline.io.export_common import source_capture_meta

    sizes = {source_capture_meta(res).get("pixel_size_mm") for res in results}
    if len(sizes) != 1:
        return None
    size = sizes.pop()
    return float(size) if isinstance(size, (int, float)) and size > 0 else None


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


def _sample(array, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Bilinear samples (C, n) of a (C, Y, X) or (Y, X) zarr/ndarray at points (xs, ys), reading one window."""
    from scipy.ndimage import map_coordinates

    h, w = array.shape[-2:]
    x0, x1 = max(0, int(np.floor(xs.min()))), min(w, int(np.ceil(xs.max())) + 2)
    y0, y1 = max(0, int(np.floor(ys.min()))), min(h, int(np.ceil(ys.max())) + 2)
    win = np.asarray(array[..., y0:y1, x0:x1], dtype=np.float64)
    win = win.reshape((-1,) + win.shape[-2:])
    return np.stack([map_coordinates(p, [ys - y0, xs - x0], order=1, mode="nearest") for p in win])


def _outside(xs, ys, discs) -> np.ndarray:
    keep = np.ones(xs.shape, bool)
    for cx, cy, r in discs:
        keep &= (xs - cx) ** 2 + (ys - cy) ** 2 > r * r
    return keep


def tile_lights(result, angle: float = 0.0) -> np.ndarray:
    """The directions (N, 3) a tile sampled, seen from its centre (from ``light_positions`` for near
    lights, else ``lights``), turned into the mosaic frame by the tile's ``angle``; (0, 3) if none."""
    pos = result.attrs.get("light_positions")
    lights = np.asarray(pos if pos else (result.attrs.get("lights") or []), float).reshape(-1, 3)
    norm = np.linalg.norm(lights, axis=1, keepdims=True)
    lights = lights[norm[:, 0] > 0] / norm[norm[:, 0] > 0]
    return lights @ light_rotation(angle).T


def _pair_ratio(res_i, res_j, t_ij, angle_i, angle_j, basis, step: int = 2, exclude_i=(),
                exclude_j=()) -> tuple[float, int, int]:
    """Ratio (value_i / value_j, input units) over the overlap of tiles i and j, the pixels and lights used.

    Relit luminance at the lights both tiles sampled (:func:`stitching.harmonise.shared_lights`;
    :data:`GAIN_LIGHTS` if fewer than 3), on the pixels both fits call matte; the MV layer for
    results without coefficients.
    """
    hi, wi = res_i.height, res_i.width
    hj, wj = res_j.height, res_j.width
    gy, gx = np.mgrid[1:hi - 1:step, 1:wi - 1:step]
    pts = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)]).astype(float)
    pj = np.linalg.inv(t_ij) @ pts
    inside = (pj[0] >= 1) & (pj[0] <= wj - 2) & (pj[1] >= 1) & (pj[1] <= hj - 2)
    inside &= _outside(pts[0], pts[1], exclude_i) & _outside(pj[0], pj[1], exclude_j)
    if inside.sum() < 16:
        return float("nan"), 0, 0
    xi, yi = pts[0, inside], pts[1, inside]
    xj, yj = pj[0, inside], pj[1, inside]
    si = float(res_i.attrs.get("luminance_scale", 1.0) or 1.0)
    sj = float(res_j.attrs.get("luminance_scale", 1.0) or 1.0)
    n_lights = 0
    if "coefficients" in res_i.layers and "coefficients" in res_j.layers:
        lights = shared_lights(tile_lights(res_i, angle_i), tile_lights(res_j, angle_j))
        if len(lights) < 3:
            lights = GAIN_LIGHTS
        n_lights = len(lights)
        ci = rotate_coefficients(_sample(res_i.array("coefficients"), xi, yi)[:, None, :], angle_i, basis)[:, 0]
        cj = rotate_coefficients(_sample(res_j.array("coefficients"), xj, yj)[:, None, :], angle_j, basis)[:, 0]
        vi = si * relight_luminance(ci, lights, basis)
        vj = sj * relight_luminance(cj, lights, basis)
    else:
        vi = si * _sample(res_i.array("mean"), xi, yi)
        vj = sj * _sample(res_j.array("mean"), xj, yj)
    if all(name in res.layers for res in (res_i, res_j) for name in ("g2", "mean")):
        matte = (matte_pixels(_sample(res_i.array("g2"), xi, yi)[0], _sample(res_i.array("mean"), xi, yi)[0])
                 & matte_pixels(_sample(res_j.array("g2"), xj, yj)[0], _sample(res_j.array("mean"), xj, yj)[0]))
        if matte.sum() >= 16:
            vi, vj = vi[:, matte], vj[:, matte]
    ratio, count = overlap_ratio(vi, vj)
    return ratio, count, n_lights


def _renormalise(block: np.ndarray) -> np.ndarray:
    norm = np.sqrt((block.astype(np.float64) ** 2).sum(axis=0))
    out = np.where(norm > 1e-6, block / np.where(norm > 1e-6, norm, 1.0), 0.0)
    out[2] = np.where(norm > 1e-6, out[2], 1.0)
    return out.astype(np.float32)


@contextlib.contextmanager
def _scheduler(scheduler: str | None):
    """Use a dask distributed client when an address is given, else dask's threaded scheduler."""
    if scheduler:
        from workers.cluster import get_client

        client = get_client(scheduler)
        try:
            yield
        finally:
            client.close()
    else:
        import dask

        with dask.config.set(scheduler="threads"):
            yield


def stitch_results(results: Sequence[str | Path], out: str | Path, *, names: Sequence[str] | None = None,
                   hints: Sequence[np.ndarray | None] | None = None, options: StitchOptions | Mapping | None = None,
                   scheduler: str | None = None, progress: Callable[[float, str], None] | None = None,
                   extra_attrs: Mapping[str, Any] | None = None) -> Path:
    """Stitch fitted tiles into one multi-resolution result at ``out``.
=======
def run_campaign(campaign_dir: str | Path, out: str | Path, *, options: CampaignOptions | None = None,
                 scheduler: str | None = None, progress: Callable[[float, str], None] | None = None,
                 overwrite: bool = False) -> Path:
    """Process a campaign end to end: lights (tiles with a sphere), fit every tile, stitch.
>>>>>>> main

    Parameters
    ----------
    campaign_dir : path
        Folder with ``campaign.json`` and one capture set per tile.
    out : path
        The stitched result to write. The tile fits go to ``<out>.tiles/<name>.zarr`` beside it
        (reused when already complete, so an interrupted run resumes).
    options : CampaignOptions (default: its defaults)
    scheduler : dask scheduler address, or None (local)
    progress : callable(fraction, step)
    overwrite : replace an existing ``out``

    Returns
    -------
    Path of the stitched result (``open_result`` reads it; ``tessera export`` / ``relight`` take it).
    """
    opts = options if options is not None else CampaignOptions()
    report = progress or (lambda f, s: None)
    root, campaign = load_campaign(campaign_dir)
    out = Path(out)
    if out.exists() and not overwrite:
        raise OutputExists(out)
    work = out.parent / f"{out.name}.tiles"
    work.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as stack:
        fit_scheduler = scheduler
        if scheduler is None and any(not _complete(work / f"{t.name}.zarr") for t in campaign.tiles):
            # one local cluster for every tile's fit (starting one per tile costs seconds each)
            fit_scheduler = stack.enter_context(client_for(None)).scheduler.address
        fitted = _fit_tiles(campaign, root, work, opts, fit_scheduler, report)
    hints = _campaign_hints(campaign, fitted)
    result = stitch_results(fitted, out, names=[t.name for t in campaign.tiles], hints=hints, options=opts.stitch,
                            scheduler=scheduler, progress=lambda f, s: report(0.7 + 0.3 * f, s),
                            extra_attrs={"campaign": {"name": campaign.name, "capture_type": campaign.capture_type,
                                                      "path": str(root)}}, overwrite=overwrite)
    if not opts.keep_tiles:
        shutil.rmtree(work, ignore_errors=True)
    return result


def _complete(path: Path) -> bool:
    """Is ``path`` a finished tile result (so an interrupted campaign resumes without refitting it)?"""
    if not path.exists():
        return False
    try:
<<<<<<< HEAD
        import zarr

        target = tmp_root / "r.zarr"
        group = zarr.open_group(str(target), mode="w", zarr_format=3)
        probe = [TileSource(opened[k].array(layers[0]), pl.transforms[k]) for k in pl.placed]
        shape, shift = mosaic_extent(probe)
        transforms = {k: shift @ pl.transforms[k] for k in pl.placed}
        flag_bits = dict(first.attrs.get("flag_bits") or {})
        if OUTSIDE_FLAG not in flag_bits:
            flag_bits[OUTSIDE_FLAG] = (max(flag_bits.values()) + 1) if flag_bits else 0
        outside_value = 1 << int(flag_bits[OUTSIDE_FLAG])
        if any(excludes[k] for k in pl.placed) and SPHERE_FLAG not in flag_bits:
            flag_bits[SPHERE_FLAG] = max(flag_bits.values()) + 1
        sphere_value = 1 << int(flag_bits[SPHERE_FLAG]) if SPHERE_FLAG in flag_bits else 0
        root_thresholds = opened[pl.root].attrs.get("thresholds")
        if root_thresholds is not None:
            try:
                root_thresholds = [float(t) for t in root_thresholds]
            except (TypeError, ValueError):
                root_thresholds = None
        mosaic_thresholds = ([t * factors[pl.root] for t in root_thresholds] if root_thresholds is not None
                             else first.attrs.get("thresholds"))
        pixel_mm = _pixel_size_mm(opened[k] for k in pl.placed)
        with _scheduler(scheduler):
            for step, name in enumerate(layers):
                dtype = np.dtype(LAYERS[name][1])
                sources = [TileSource(opened[k].array(name), transforms[k],
                                      partial(harmonise_layer, name, factor=factors[k], angle=angles[k], basis=basis),
                                      exclude=excludes[k], exclude_value=sphere_value if name == "flags" else 0)
                           for k in pl.placed]
                nearest = name in ("classes", "flags")
                if name == "classes" and "mean" in layers and root_thresholds is not None:
                    # one luminance scale, one set of MV cuts: the root tile's, in the mosaic's scale
                    import dask.array as da

                    from pipeline.cuts import classify

                    mean0 = da.from_zarr(group["mean"]["0"])
                    blended = mean0.map_blocks(classify, mosaic_thresholds, dtype=np.uint8,
                                               meta=np.empty((0, 0), np.uint8))
                    attrs = dict(opened[0].array(name).attrs)
                    write_multiscale(group, name, blended, chunk=opts.chunk, method=DOWNSAMPLE.get(name, "mean"),
                                     max_levels=opts.max_levels, attrs=attrs, pixel_size_mm=pixel_mm)
                    report(0.45 + 0.5 * (step + 1) / len(layers), f"blend {name}")
                    continue
                blended = blend_layer(sources, shape, chunk=opts.chunk, mode="nearest" if nearest else "feather",
                                      dtype=dtype, feather=opts.feather or 1e9,
                                      fill=outside_value if name == "flags" else 0,
                                      post=_renormalise if name == "normals" else None, name=f"blend-{name}")
                attrs = dict(opened[0].array(name).attrs)
                write_multiscale(group, name, blended, chunk=opts.chunk, method=DOWNSAMPLE.get(name, "mean"),
                                 max_levels=opts.max_levels, attrs=attrs, pixel_size_mm=pixel_mm)
                report(0.45 + 0.5 * (step + 1) / len(layers), f"blend {name}")
        write_collection(group, layers)
        layout_path, report_path = side_files(out)
        stitch_info = _stitch_report(alignment, names, results, shapes, transforms, angles, gains, factors,
                                     ratios, opts, shift)
        stitch_info.update(layout=layout_path.name, pixel_size_mm=pixel_mm)
        attrs = {k: v for k, v in first.attrs.items() if k not in ("format", "tessera_version", "height", "width")}
        attrs.update({
            "luminance_scale": out_scale,
            "thresholds": mosaic_thresholds,
            "flag_bits": flag_bits,
            "source": [str(p) for p in results],
            "stitch": stitch_info,
            **dict(extra_attrs or {}),
        })
        finish_attrs(group, attrs, height=shape[0], width=shape[1])
        plot_layout(alignment, shapes, tmp_root / layout_path.name, names=names, hints=hints)
        (tmp_root / report_path.name).write_text(json.dumps(stitch_info, indent=2), encoding="utf-8")
        if out.exists():
            shutil.rmtree(out)
        target.rename(out)
        for path in (layout_path, report_path):
            (tmp_root / path.name).replace(path)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    if pl.unplaced:
        logger.warning("tiles not placed (no accepted overlap): %s", ", ".join(names[k] for k in pl.unplaced))
    report(1.0, "stitched")
    return out
=======
        return open_result(path).attrs.get("format") == RESULT_FORMAT
    except FormatError:
        return False
>>>>>>> main


def _fit_tiles(campaign: Campaign, root: Path, work: Path, opts: CampaignOptions, scheduler, report) -> list[Path]:
    """Step 3: lights and fit of every tile not fitted yet; the tile fits' paths, in campaign order."""
    n = len(campaign.tiles)
    fitted = []
    for k, tile in enumerate(campaign.tiles):
        done = work / f"{tile.name}.zarr"
        base = 0.7 * k / n
        fitted.append(done)
        if _complete(done):
            logger.info("tile %s: reusing %s", tile.name, done)
            continue
        if done.exists():
            shutil.rmtree(done)
        capture = root / tile.path
        if opts.calibrate_lights:
            report(base, f"lights {tile.name}")
            capture = _calibrated_capture(capture, work / tile.name)
        run_fit(capture, done, options=opts.fit, scheduler=scheduler, chunk=opts.fit_chunk,
                progress=lambda f, s, base=base, name=tile.name: report(base + 0.7 / n * float(f), f"fit {name}: {s}"))
    return fitted


def _calibrated_capture(tile_dir: Path, work: Path) -> Path:
    """Tile folder with lights from its sphere(s): links to the images, a new .lp and capture.json."""
    cs = open_capture(tile_dir)
    if not cs.meta.spheres:
        return tile_dir
    target = work / "capture"
    if target.exists():
        shutil.rmtree(target)
    target.mkdir(parents=True)
    for f in cs.files:
        (target / f.name).symlink_to(Path(f).resolve())
    capture_json = tile_dir / "capture.json"
    if capture_json.exists():
        shutil.copy(capture_json, target / "capture.json")
    run_lights(target, target / "lights.lp")
    return target


def _campaign_hints(campaign: Campaign, fitted: list[Path]):
    """Step 4: the approximate tile -> mosaic transforms of ``campaign.json``'s hints."""
    shapes = [(res.height, res.width) for res in map(open_result, fitted)]
    return [tile_hint(t.position, t.rotation, shape) for t, shape in zip(campaign.tiles, shapes)]
