"""A campaign whose files live in an object store (S3 through fsspec), on workers that share no
file system.

:func:`run_campaign_in_store` is what a service job runs when its files are in a store
(``TESSERA_STORAGE_URL``). Each tile is fitted by a task of its own, :func:`fit_tile_to_store`,
on whichever worker is free: it copies the tile's capture files from the store into that worker's
own scratch folder, fits them there (the tile's blocks on an in-process cluster of that worker),
copying each finished block into the store as it goes (:mod:`workers.store.blocks`), and puts the
tile result back into the store (a folder of that fit's own), then a manifest ``<tile>.zarr.json``
naming that folder, with the size and CRC-32 of every file, last. The job then fetches the tile
results (each checked against its manifest) into its own scratch folder and stitches them with
:func:`workers.campaign.run.run_campaign`, which finds every tile fitted.

So a campaign interrupted anywhere (a worker killed, the scheduler restarted, the job re-run)
resumes from the tiles whose result and manifest are in the store and, within a tile, from the
blocks whose data and marker are; a tile whose upload was cut short (no manifest, or a file that
does not match it) is fitted again, and a task whose worker closed under it (a scheduler gone)
writes no manifest. Store calls that fail with a connection error are retried with back-off
(:mod:`workers.store.worker`); after that the task fails with one :class:`StoreUnavailable` line.

The tile tasks run on the cluster as :mod:`workers.store.tile_tasks` submits them: never beside a
task of an earlier run for the same tile (one its client cancelled runs on until it ends).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from pipeline.bases import get_basis
from pipeline.errors import ParameterError, TesseraError
from pipeline.io.result import open_result
from pipeline.options import CampaignOptions, FitOptions
from pipeline.rbf import RBFModel
from storage.store import StoreUnavailable, fetch, file_crc, push_tree, store_fs, store_path, with_retries
from workers.runtime.cluster import client_for, client_started
from workers.store.tile_tasks import RESUBMIT_WAIT, TilesLost, fit_tiles
from workers.store.worker import current_worker, worker_closing

logger = logging.getLogger(__name__)

__all__ = ["StoreUnavailable", "TilesLost", "WorkerClosing", "fit_tile_to_store", "run_campaign_in_store",
           "tile_manifest_ok"]

MANIFEST_FORMAT = "tessera-tile-manifest-1"


class WorkerClosing(TesseraError):
    """The tile task's worker closed under it (its scratch is gone): the tile is fitted elsewhere."""


def _scratch_root(store: Mapping[str, Any]) -> Path:
    """This worker's own scratch: its dask local directory (never a path other workers see)."""
    worker = current_worker()
    return Path(worker.local_directory) / "tessera-scratch" if worker is not None else \
        Path(store.get("scratch") or tempfile.gettempdir())


def tile_manifest_ok(local: Path, manifest: Mapping[str, Any]) -> bool:
    """Does the local copy of a tile result hold exactly the manifest's files, sizes and CRC-32s
    (and is it a result: a manifest without the group's ``zarr.json`` is none)?"""
    files = manifest.get("files") or {}
    present = {p.relative_to(local).as_posix(): p for p in local.rglob("*") if p.is_file()}
    if manifest.get("format") != MANIFEST_FORMAT or "zarr.json" not in files or set(present) != set(files):
        return False
    return all(present[rel].stat().st_size == f["size"] and file_crc(present[rel]) == f["crc32"]
               for rel, f in files.items())


def _read_manifest(fs, path: str, seconds: float | None = None) -> dict | None:
    def read():
        try:
            return json.loads(fs.cat_file(path))
        except FileNotFoundError:
            return None

    fs.invalidate_cache(path.rsplit("/", 1)[0])
    try:
        return with_retries(read, f"reading {fs.unstrip_protocol(path)}", seconds=seconds)
    except ValueError:  # not JSON: a manifest cut short is no manifest
        return None


def fit_tile_to_store(tile_url: str, result_url: str, store: Mapping[str, Any], *, fit_options: dict | None,
                      chunk: int, calibrate_lights: bool, model: dict | None = None) -> dict:
    """Fit one tile whose capture files are at ``tile_url`` and put its result at ``result_url``.

    Runs as a task on a dask worker, in that worker's own scratch folder (removed at the end); the
    tile's blocks run on an in-process cluster of one thread (the task holds its worker's slot).
    The fit's finished blocks are copied to ``<result_url>.partial`` as it goes, and a task that
    finds such a copy resumes from it (:mod:`workers.store.blocks`). Returns the manifest it wrote
    beside the result (``<result_url>.json``). ``model``: the campaign's learnt basis
    (:func:`sample_tile_from_store`), which the tile is projected onto.
    """
    from workers.campaign.run import calibrated_capture  # lazy: workers.job (the service's jobs) imports this module; dask and the fit load where a job runs
    from workers.fit.run import run_fit  # lazy: workers.job (the service's jobs) imports this module; dask and the fit load where a job runs
    from workers.store.blocks import StoredPartial, input_identity  # lazy: workers.job (the service's jobs) imports this module; dask and the fit load where a job runs

    fs = store_fs(store)
    wait = store.get("retry_seconds")
    result = store_path(result_url).rstrip("/")
    root = _scratch_root(store)
    root.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix="tile-", dir=root))
    t0 = time.perf_counter()
    try:
        done = _read_manifest(fs, result + ".json", wait)
        if done is not None:  # another task (of an earlier attempt) finished this tile
            return done
        capture = scratch / "capture"
        if not fetch(fs, store_path(tile_url), capture, wait):
            raise FileNotFoundError(f"no capture files at {tile_url}")
        identity = input_identity(tile_url, capture)
        out = scratch / "result.zarr"
        blocks = StoredPartial(fs, result + ".partial", out.with_name(out.name + ".partial"), seconds=wait)
        blocks.restore()
        t_fetch = time.perf_counter() - t0
        if calibrate_lights:
            capture = calibrated_capture(capture, scratch / "lights")
        options = FitOptions.from_dict(dict(fit_options)) if fit_options else None
        with client_for(None, processes=False, n_workers=1, memory_limit=0, set_as_default=False) as client:
            run_fit(capture, out, options=options, scheduler=client.scheduler.address, chunk=chunk,
                    progress=blocks.progress, input_id=identity,
                    model=RBFModel.from_dict(model) if model is not None else None)
        t_fit = time.perf_counter() - t0 - t_fetch
        manifest = _manifest(out, result, scratch, {"fetch": t_fetch, "fit": t_fit})
        profile = open_result(out).attrs["profile"]
        manifest["blocks"] = {"fitted": profile["blocks_fitted"], "resumed": profile["blocks_resumed"],
                              "restored": blocks.restored, "copied": blocks.blocks_copied}
        t1 = time.perf_counter()
        uploaded = _upload(fs, out, result, manifest, wait)
        blocks.remove()  # the tile's result is in the store (this task's, or another's that was first)
        if not uploaded:
            return _read_manifest(fs, result + ".json", wait)
        manifest["seconds"]["upload"] = time.perf_counter() - t1
        manifest["bytes"] = {"in": sum(size for _, size, _ in identity["fingerprint"]),
                             "out": sum(f["size"] for f in manifest["files"].values())}
        return manifest
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def sample_tile_from_store(tile_url: str, store: Mapping[str, Any], *, fit_options: dict, chunk: int,
                           calibrate_lights: bool, pixels: int):
    """A tile's pixel sample for the campaign's learnt basis (:func:`workers.fit.basis.tile_sample`),
    read on a dask worker from the tile's files fetched into a scratch folder (removed at the end)."""
    from workers.fit.basis import tile_sample  # lazy: workers.job (the service's jobs) imports this module; dask and the fit load where a job runs
    from workers.campaign.run import calibrated_capture  # lazy: as above
    from workers.fit.run import prepared_input  # lazy: as above

    fs = store_fs(store)
    root = _scratch_root(store)
    root.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix="sample-", dir=root))
    try:
        capture = scratch / "capture"
        if not fetch(fs, store_path(tile_url), capture, store.get("retry_seconds")):
            raise FileNotFoundError(f"no capture files at {tile_url}")
        if calibrate_lights:
            capture = calibrated_capture(capture, scratch / "lights")
        with client_for(None, processes=False, n_workers=1, memory_limit=0, set_as_default=False) as client:
            with client_started(client.scheduler.address) as future:
                inp, scale, options = prepared_input(capture, scratch / "result.zarr", future,
                                                     FitOptions.from_dict(dict(fit_options)), chunk)
                return tile_sample(future.result(), inp, scale, options, pixels=pixels)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _campaign_model(todo, doc, campaign: str, tiles_at: str, store, opts: CampaignOptions, scheduler,
                    work: Path) -> dict | None:
    """The campaign's learnt basis for the tiles to fit: stored at ``<tiles>/basis.json`` in the
    store, else learnt from a sample of every tile to fit (one task per tile) and stored there; a
    copy goes beside the local tile results. None for a closed-form basis."""
    from workers.fit.basis import MODEL_PIXELS, campaign_basis, save_basis  # lazy: as above
    from workers.campaign.run import BASIS_JSON  # lazy: as above

    if not get_basis(opts.fit.basis).learned:
        return None
    fs = store_fs(store)
    wait = store.get("retry_seconds")
    at = f"{tiles_at}/{BASIS_JSON}"
    if fs.exists(at):
        data = json.loads(with_retries(lambda: fs.cat_file(at), f"reading {at}", seconds=wait))
    elif not todo:  # every tile fitted before the campaign had a stored basis
        return None
    else:
        tiles = todo
        with client_for(scheduler, set_as_default=False, timeout=RESUBMIT_WAIT) as client:
            futures = [client.submit(sample_tile_from_store, f"{campaign}/{t.path}", dict(store),
                                     fit_options=opts.fit.to_dict(), chunk=opts.fit_chunk,
                                     calibrate_lights=opts.calibrate_lights,
                                     pixels=max(2000, MODEL_PIXELS // max(len(tiles), 1)), pure=False) for t in tiles]
            samples = client.gather(futures)
        data = campaign_basis(samples, planes=get_basis(opts.fit.basis).size).to_dict()
        with_retries(lambda: fs.pipe_file(at, json.dumps(data).encode()), f"writing {at}", seconds=wait)
    save_basis(work / BASIS_JSON, RBFModel.from_dict(data))
    return data


def _manifest(out: Path, result: str, scratch: Path, seconds: dict) -> dict:
    """The manifest of the tile result ``out``: every file's size and CRC-32.

    A worker that closes deletes its local directory (this task's scratch) while the task may
    still run: its worker still running after every file was read means they were read whole."""
    files = sorted(p for p in out.rglob("*") if p.is_file())
    manifest = {"format": MANIFEST_FORMAT, "tile": Path(result).name.removesuffix(".zarr"),
                "files": {p.relative_to(out).as_posix(): {"size": p.stat().st_size, "crc32": file_crc(p)}
                          for p in files},
                "worker": _worker_address(), "scratch": str(scratch), "seconds": seconds}
    if worker_closing():
        raise WorkerClosing(f"{result}: the worker closed during the tile's fit; its result is not trusted "
                            "(the tile is fitted again)")
    return manifest


def _upload(fs, out: Path, result: str, manifest: dict, wait: float | None) -> bool:
    """Put the tile result, then its manifest, into the store; False if another task's was there first.

    The files go to a folder of this fit's own, the manifest (one object, written last) names it:
    a second fit of the same tile (a task that outlived its scheduler) never mixes its files with
    these, and the first manifest written stands."""

    data = f"{Path(result).name}.{os.urandom(4).hex()}"
    manifest["data"] = data
    parent = result.rsplit("/", 1)[0]

    def upload():
        if _read_manifest(fs, result + ".json", wait) is not None:
            return False  # finished by another task meanwhile
        push_tree(fs, out, f"{parent}/{data}", last=("zarr.json",))
        # a worker closing (its scheduler gone) has lost this task: the tile is given to another
        # task, and nothing from here lands in the store after the worker closed
        closing = worker_closing()
        if closing or _read_manifest(fs, result + ".json", wait) is not None:
            fs.rm(f"{parent}/{data}", recursive=True)
            if closing:
                raise WorkerClosing(f"{result}: the worker closed during the tile's upload (the tile is fitted again)")
            return False
        fs.pipe_file(result + ".json", json.dumps(manifest).encode())  # last: the tile is done
        return True

    return with_retries(upload, f"uploading {fs.unstrip_protocol(result)}", seconds=wait)


def _worker_address() -> str | None:
    worker = current_worker()
    return worker.address if worker is not None else None


def run_campaign_in_store(campaign_url: str, out: str | Path, *, store: Mapping[str, Any],
                          options: CampaignOptions | Mapping | None = None, scheduler: str | None = None,
                          progress: Callable[[float, str], None] | None = None,
                          result_url: str | None = None, mosaic_url: str | None = None) -> Path | str:
    """Process a campaign whose capture files are under ``campaign_url`` in ``store``; the mosaic is
    written to the local folder ``out`` (the caller uploads it), the tile results to
    ``<result_url>.tiles/<tile>.zarr`` in the store (``result_url`` defaults to ``out``'s name
    under the campaign).

    ``store`` is :meth:`api.storage.Storage.job_store`'s mapping (url, options, scratch);
    ``options`` are :func:`workers.campaign.run.run_campaign`'s (a mapping is validated as those); ``scheduler`` is the address the tile
    tasks are submitted to (``None``: a local cluster for the run).

    With ``mosaic_url`` (a URL in the store) the tiles are not fetched: the stitch runs as tasks on
    the cluster that read the tiles straight from the store and write the mosaic there
    (:func:`workers.campaign.stitch.stitch_in_store`), and that URL is returned.
    """
    from workers.campaign.run import Campaign, run_campaign  # lazy: workers.job (the service's jobs) imports this module; dask and the fit load where a job runs

    report = progress or (lambda f, s: None)
    opts = options if isinstance(options, CampaignOptions) else CampaignOptions.model_validate(dict(options or {}))
    fs = store_fs(store)
    campaign = store_path(campaign_url).rstrip("/")
    out = Path(out)
    base = store_path(result_url).rstrip("/") if result_url else f"{campaign}.results/{out.name}"
    tiles_at = f"{base}.tiles"
    # the campaign folder as run_campaign reads it: campaign.json and an (empty) folder per tile
    local = out.parent / f"{out.name}.campaign"
    local.mkdir(parents=True, exist_ok=True)
    wait = store.get("retry_seconds")
    text = with_retries(lambda: fs.cat_file(f"{campaign}/campaign.json"), f"reading {campaign_url}/campaign.json",
                        seconds=wait)
    (local / "campaign.json").write_bytes(text)
    doc = Campaign.model_validate(json.loads(text))
    for t in doc.tiles:
        (local / t.path).mkdir(parents=True, exist_ok=True)
    work = out.parent / f"{out.name}.tiles"
    work.mkdir(parents=True, exist_ok=True)

    def fetched(name: str) -> bool:
        """The tile's finished result, fetched and checked against its manifest (False: fit it)."""
        manifest = _read_manifest(fs, f"{tiles_at}/{name}.zarr.json", wait)
        target = work / f"{name}.zarr"
        if target.exists():
            shutil.rmtree(target)
        if manifest is None:
            return False
        fetch(fs, f"{tiles_at}/{manifest.get('data', name + '.zarr')}", target, wait)
        if tile_manifest_ok(target, manifest):
            return True
        logger.warning("tile %s: the result in the store does not match its manifest; fitting it again", name)
        shutil.rmtree(target, ignore_errors=True)
        return False

    if opts.relearn_basis:
        raise ParameterError(f"{campaign_url}: relearn_basis with the files in a store: remove the tile results "
                             f"under {tiles_at} (basis.json included) and run the job again")
    check = (lambda name: _stored_tile(fs, tiles_at, name, wait) is not None) if mosaic_url else fetched
    todo = [t for t in doc.tiles if not check(t.name)]
    model = _campaign_model(todo, doc, campaign, tiles_at, store, opts, scheduler, work)
    if todo:
        _fit_on_cluster(todo, doc, campaign, tiles_at, base, store, opts, scheduler, report, model=model)
        missing = [t.name for t in todo if not check(t.name)]
        if missing:
            raise TilesLost(f"tiles {missing}: fitted, but their results in the store do not match "
                                   "their manifests; re-run the job")
    if mosaic_url:
        return _stitch_stored(fs, tiles_at, doc, store, opts, scheduler, mosaic_url, report)
    from workers.campaign.run import tile_result_complete  # lazy: workers.job (the service's jobs) imports this module; dask and the fit load where a job runs

    incomplete = [t.name for t in doc.tiles if not tile_result_complete(work / f"{t.name}.zarr")]
    if incomplete:  # run_campaign would fit them here, on a cluster of its own inside this worker
        raise TilesLost(f"tiles {incomplete}: no finished result in the store after their fits; re-run the job")
    result = run_campaign(local, out, options=opts, scheduler=None,
                          progress=lambda f, s: report(max(0.7, float(f)), s))
    return result


def _stitch_stored(fs, tiles_at: str, doc, store, opts: CampaignOptions, scheduler, mosaic_url: str, report) -> str:
    """The tiles' results in the store stitched by tasks on the cluster into ``mosaic_url``."""
    from workers.campaign.stitch import stitch_in_store  # lazy: workers.job (the service's jobs) imports this module; dask and the fit load where a job runs

    wait = store.get("retry_seconds")
    proto = store["url"].split("://", 1)[0]
    urls = [f"{proto}://{tiles_at}/{_stored_tile(fs, tiles_at, t.name, wait)}" for t in doc.tiles]
    with client_for(scheduler, set_as_default=False, timeout=RESUBMIT_WAIT) as client:
        return stitch_in_store(urls, mosaic_url, doc, store, opts.stitch,
                               progress=lambda f, s: report(0.7 + 0.3 * float(f), s), scheduler=client)


def _stored_tile(fs, tiles_at: str, name: str, wait) -> str | None:
    """The folder (under ``tiles_at``) of the tile's finished result when its manifest is there and
    every file it lists is in the store with its size (read from the store's listing: no copy)."""
    manifest = _read_manifest(fs, f"{tiles_at}/{name}.zarr.json", wait)
    if manifest is None:
        return None
    data = manifest.get("data", name + ".zarr")
    root = f"{tiles_at}/{data}"
    listing = with_retries(lambda: fs.find(root, detail=True), f"listing {fs.unstrip_protocol(root)}", seconds=wait)
    sizes = {p[len(root) + 1:]: info.get("size") for p, info in listing.items()}
    files = manifest.get("files") or {}
    if manifest.get("format") != MANIFEST_FORMAT or "zarr.json" not in files or \
            any(sizes.get(rel) != f["size"] for rel, f in files.items()):
        logger.warning("tile %s: the result in the store does not match its manifest; fitting it again", name)
        return None
    return data


def _fit_on_cluster(todo, doc, campaign: str, tiles_at: str, base: str, store, opts: CampaignOptions, scheduler,
                    report, model: dict | None = None) -> None:
    """One :func:`fit_tile_to_store` task per tile of ``todo`` on the cluster, waited for
    (:func:`workers.store.tile_tasks.fit_tiles`); a tile is finished once its manifest is in the store."""
    fs = store_fs(store)

    def unfinished(tiles):
        return [t for t in tiles if _read_manifest(fs, f"{tiles_at}/{t.name}.zarr.json") is None]

    # a long timeout: it is also how long the client waits for a restarted scheduler (10 s by default)
    with client_for(scheduler, set_as_default=False, timeout=RESUBMIT_WAIT) as client:
        def submit(tile, key):
            return client.submit(fit_tile_to_store, f"{campaign}/{tile.path}", f"{tiles_at}/{tile.name}.zarr",
                                 dict(store), fit_options=opts.fit.to_dict(), chunk=opts.fit_chunk,
                                 calibrate_lights=opts.calibrate_lights, model=model, key=key, pure=False)

        fit_tiles(client, todo, base, submit, unfinished, report)
