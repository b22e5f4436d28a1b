"""Campaigns: many tiles (capture sets) of one surface -> one stitched, multi-resolution result.

:func:`run_campaign` (what ``tessera run`` and the service call) reads like the algorithm:

1. read ``campaign.json`` (:func:`pipeline.io.campaign.load_campaign`);
2. start one local cluster for every tile's fit (unless a scheduler is given);
3. per tile: calibrate its lights where it has a sphere (:func:`workers.lights.run.run_lights`), then
   fit it (:func:`workers.fit.run.run_fit`) into ``<out>.tiles/<name>.zarr``; a finished tile fit is
   reused, so an interrupted run resumes;
4. the position hints of ``campaign.json`` as transforms (:func:`stitching.align.tile_hint`);
5. stitch the tile fits (:func:`workers.campaign.stitch.stitch_results`).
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
from workers.fit.basis import MODEL_PIXELS, campaign_basis, load_basis, save_basis, tile_sample
from workers.runtime.cluster import client_for, client_started
from workers.fit.run import run_fit
from workers.lights.run import run_lights
from workers.campaign.stitch import stitch_results

logger = logging.getLogger(__name__)

__all__ = ["BASIS_JSON", "run_campaign"]

#: The campaign's learnt basis, beside the tile fits (``<out>.tiles/basis.json``).
BASIS_JSON = "basis.json"
#: In-plane rotation (degrees) a tile of a learnt-basis campaign may have (the lights are not turned).
ROTATION_TOLERANCE = 1.0


def _check_basis(opts, campaign) -> None:
    """A learnt basis is one for the whole campaign, in the mosaic's light frame: tiles turned in
    the plane (a rotation hint) would need their own."""
    if not get_basis(opts.fit.basis).learned:
        return
    for t in campaign.tiles:
        if t.rotation is not None and abs((float(t.rotation) + 180.0) % 360.0 - 180.0) > ROTATION_TOLERANCE:
            raise ParameterError(f"tile {t.name!r}: rotation {t.rotation} degrees, but the learnt basis "
                                 f"{opts.fit.basis!r} is one for the campaign in the mosaic's light frame; "
                                 "use --basis ptm or hsh3 for rotated tiles")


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
    """Step 3: lights and fit of every tile not fitted yet; the tile fits' paths, in campaign order.

    With a learnt basis, the campaign's (:mod:`workers.fit.basis`) is loaded from ``basis.json`` or
    learnt from a sample of every tile's pixels first (and every tile is then fitted onto it); a
    tile fitted with another basis is fitted again."""
    n = len(campaign.tiles)
    fitted = [work / f"{t.name}.zarr" for t in campaign.tiles]
    learned = get_basis(opts.fit.basis).learned
    model = _stored_basis(work, opts) if learned else None
    if learned and model is None:  # a basis to learn: every tile is projected onto it
        todo = list(range(n))
    else:
        todo = [k for k, done in enumerate(fitted) if not tile_result_complete(done) or not _same_basis(done, model)]
    for k in sorted(set(range(n)) - set(todo)):
        logger.info("tile %s: reusing %s", campaign.tiles[k].name, fitted[k])
    captures = {}
    for k in todo:
        tile = campaign.tiles[k]
        if fitted[k].exists():
            shutil.rmtree(fitted[k])
        captures[k] = root / tile.path
        if opts.calibrate_lights:
            report(0.7 * k / n, f"lights {tile.name}")
            captures[k] = calibrated_capture(captures[k], work / tile.name)
    if learned and model is None:
        report(0.0, "learning the campaign's basis")
        model = _learn_basis(campaign, captures, fitted, opts, scheduler)
    for k in todo:
        base = 0.7 * k / n
        name = campaign.tiles[k].name
        run_fit(captures[k], fitted[k], options=opts.fit, scheduler=scheduler, chunk=opts.fit_chunk, model=model,
                progress=lambda f, s, base=base, name=name: report(base + 0.7 / n * float(f), f"fit {name}: {s}"))
    return fitted


def _stored_basis(work: Path, opts: CampaignOptions):
    """The campaign's stored basis, unless it is to be learnt again (or there is none yet)."""
    path = work / BASIS_JSON
    if opts.relearn_basis or not path.exists():
        return None
    logger.info("projecting onto the campaign's stored basis %s", path)
    return load_basis(path)


def _same_basis(result: Path, model) -> bool:
    """Whether a finished tile fit was projected onto ``model`` (True without a learnt basis)."""
    if model is None:
        return True
    return (open_result(result).attrs.get("basis_model") or {}).get("mean") == model.to_dict()["mean"]


def _learn_basis(campaign: Campaign, captures: dict, fitted: list[Path], opts: CampaignOptions, scheduler):
    """Learn the campaign's basis from every tile to fit (each sampled from its fit's scratch stack,
    which its fit then reuses), store it in ``basis.json`` beside the tile fits."""
    from workers.fit.run import prepared_input  # lazy: as run_fit

    work = fitted[0].parent
    with client_started(scheduler) as client_future:
        samples = []
        for k, capture in captures.items():
            inp, scale, options = prepared_input(capture, fitted[k], client_future, opts.fit, opts.fit_chunk)
            samples.append(tile_sample(client_future.result(), inp, scale, options,
                                       pixels=max(2000, MODEL_PIXELS // max(len(captures), 1))))
    model = campaign_basis(samples, planes=get_basis(opts.fit.basis).size)
    save_basis(work / BASIS_JSON, model)
    logger.info("campaign basis: %d nodes from %d tiles, %d pixels", model.info.get("nodes"), len(samples),
                model.info.get("pixels"))
    return model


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
    links = open_capture(target, decode=False, require_lights=False)  # the images as the calibration sees them
    res = run_lights(links, target / "lights.lp")
    names = [n for n, k in zip(res.names, res.kept) if k]
    lights, notes = checked_lights(names, res.directions[res.kept], source=f"the light calibration of {tile_dir}")
    for note in notes:
        logger.warning(note)
    by_name = dict(zip(links.names, links.files))
    return dataclasses.replace(links, lp_path=res.lp, names=names, files=[by_name[n] for n in names], lights=lights,
                               meta=res.meta, warnings=links.warnings + notes)


def _campaign_hints(campaign: Campaign, fitted: list[Path]):
    """Step 4: the approximate tile -> mosaic transforms of ``campaign.json``'s hints."""
    shapes = [(res.height, res.width) for res in map(open_result, fitted)]
    return [tile_hint(t.position, t.rotation, shape) for t, shape in zip(campaign.tiles, shapes)]
