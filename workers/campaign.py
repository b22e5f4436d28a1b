"""Campaigns: many tiles (capture sets) of one surface -> one stitched, multi-resolution result.

:func:`run_campaign` (what ``tessera run`` and the service call) reads like the algorithm:

1. read ``campaign.json`` (:func:`pipeline.io.campaign.load_campaign`);
2. start one local cluster for every tile's fit (unless a scheduler is given);
3. per tile: calibrate its lights where it has a sphere (:func:`workers.lights.run_lights`), then
   fit it (:func:`workers.fit.run_fit`) into ``<out>.tiles/<name>.zarr``; a finished tile fit is
   reused, so an interrupted run resumes;
4. the position hints of ``campaign.json`` as transforms (:func:`stitching.align.tile_hint`);
5. stitch the tile fits (:func:`workers.stitch.stitch_results`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import shutil
from collections.abc import Callable
from pathlib import Path

from pipeline.bases import get_basis
from pipeline.errors import FormatError, OutputExists, ParameterError
from pipeline.io.campaign import Campaign, load_campaign
from pipeline.io.capture import CAPTURE_JSON, CaptureSet, open_capture
from pipeline.io.lp import checked_lights
from pipeline.io.result import RESULT_FORMAT, open_result
from pipeline.options import CampaignOptions
from stitching.align import tile_hint
from workers.cluster import client_for
from workers.fit import run_fit
from workers.lights import run_lights
from workers.stitch import stitch_results

logger = logging.getLogger(__name__)

__all__ = ["run_campaign"]


def _check_basis(opts, campaign) -> None:
    """A learnt basis (rbf) is learnt per capture: tiles fitted with it have different bases, whose
    coefficients cannot be blended into one mosaic."""
    if get_basis(opts.fit.basis).learned and len(campaign.tiles) > 1:
        raise ParameterError(f"--basis {opts.fit.basis}: a learnt basis is learnt per capture, and the "
                             f"{len(campaign.tiles)} tiles of this campaign are stitched in one basis; "
                             "use --basis ptm or hsh3 (or fit each tile with `tessera fit`)")


def run_campaign(campaign_dir: str | Path, out: str | Path, *, options: CampaignOptions | None = None,
                 scheduler: str | None = None, progress: Callable[[float, str], None] | None = None,
                 overwrite: bool = False) -> Path:
    """Process a campaign end to end: lights (tiles with a sphere), fit every tile, stitch.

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
    _check_basis(opts, campaign)
    out = Path(out)
    if out.exists() and not overwrite:
        raise OutputExists(out)
    work = out.parent / f"{out.name}.tiles"
    work.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as stack:
        fit_scheduler = scheduler
        if scheduler is None and any(not tile_result_complete(work / f"{t.name}.zarr") for t in campaign.tiles):
            # one local cluster for every tile's fit (starting one per tile costs seconds each)
            fit_scheduler = stack.enter_context(client_for(None)).scheduler.address
        fitted = _fit_tiles(campaign, root, work, opts, fit_scheduler, report)
    hints = _campaign_hints(campaign, fitted)
    result = stitch_results(fitted, out, names=[t.name for t in campaign.tiles], hints=hints, options=opts.stitch,
                            scheduler=scheduler, progress=lambda f, s: report(0.7 + 0.3 * f, s),
                            extra_attrs={"campaign": {"name": campaign.name, "capture_type": campaign.capture_type,
                                                      "path": str(root)},
                                         "publication": campaign.iiif.model_dump(exclude_none=True) if campaign.iiif
                                         else None}, overwrite=overwrite)
    if not opts.keep_tiles:
        shutil.rmtree(work, ignore_errors=True)
    return result


def tile_result_complete(path: Path) -> bool:
    """Is ``path`` a finished tile result (so an interrupted campaign resumes without refitting it)?"""
    if not path.exists():
        return False
    try:
        return open_result(path).attrs.get("format") == RESULT_FORMAT
    except FormatError:
        return False


def _fit_tiles(campaign: Campaign, root: Path, work: Path, opts: CampaignOptions, scheduler, report) -> list[Path]:
    """Step 3: lights and fit of every tile not fitted yet; the tile fits' paths, in campaign order."""
    n = len(campaign.tiles)
    fitted = []
    for k, tile in enumerate(campaign.tiles):
        done = work / f"{tile.name}.zarr"
        base = 0.7 * k / n
        fitted.append(done)
        if tile_result_complete(done):
            logger.info("tile %s: reusing %s", tile.name, done)
            continue
        if done.exists():
            shutil.rmtree(done)
        capture = root / tile.path
        if opts.calibrate_lights:
            report(base, f"lights {tile.name}")
            capture = calibrated_capture(capture, work / tile.name)
        run_fit(capture, done, options=opts.fit, scheduler=scheduler, chunk=opts.fit_chunk,
                progress=lambda f, s, base=base, name=tile.name: report(base + 0.7 / n * float(f), f"fit {name}: {s}"))
    return fitted


def calibrated_capture(tile_dir: Path, work: Path) -> CaptureSet:
    """The tile's capture set, with the lights of its sphere(s) when it has any, for the fit.

    ``work/capture`` gets links to the images, the calibration's ``lights.lp``, its report and the
    merged ``capture.json``: a capture set for people and other tools. The fit is handed the set
    returned, whose lights are the calibration's arrays (checked as a ``.lp``'s rows are), so it
    never reads them back from the ``.lp``.
    """
    cs = open_capture(tile_dir, decode=False, require_lights=False)
    if not cs.meta.spheres:  # its own lights (a tile without a .lp: open_capture's error naming it)
        return cs if cs.lights is not None else open_capture(tile_dir, decode=False)
    target = work / "capture"
    if target.exists():
        shutil.rmtree(target)
    target.mkdir(parents=True)
    for f in cs.files:
        (target / f.name).symlink_to(Path(f).resolve())
    capture_json = tile_dir / CAPTURE_JSON
    if capture_json.exists():
        shutil.copy(capture_json, target / CAPTURE_JSON)
    res = run_lights(target, target / "lights.lp")
    names = [n for n, k in zip(res.names, res.kept) if k]
    lights, notes = checked_lights(names, res.directions[res.kept], source=f"the light calibration of {tile_dir}")
    for note in notes:
        logger.warning(note)
    links = open_capture(target, decode=False, require_lights=False)  # the images as the calibration saw them
    by_name = dict(zip(links.names, links.files))
    return dataclasses.replace(links, lp_path=res.lp, names=names, files=[by_name[n] for n in names], lights=lights,
                               meta=res.meta, warnings=links.warnings + notes)


def _campaign_hints(campaign: Campaign, fitted: list[Path]):
    """Step 4: the approximate tile -> mosaic transforms of ``campaign.json``'s hints."""
    shapes = [(res.height, res.width) for res in map(open_result, fitted)]
    return [tile_hint(t.position, t.rotation, shape) for t, shape in zip(campaign.tiles, shapes)]
