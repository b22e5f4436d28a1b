"""The chunked fit: a capture set (or an ingested store) -> a result group, on dask.

:func:`run_fit` reads like the method (``_run_fit``):

1. **input**: the capture folder (or ingested store) opened and checked, headers only
   (:mod:`workers.fit.input`).
2. **resume**: a partial fit made from the same input and options is picked up (``OUT.partial``).
3. **decode once**: uncompressed TIFFs are read by the fit's tasks straight from the files (the
   rows of each block mapped, no decode). Every other format (JPEG, PNG, compressed TIFF, raw) is
   first ingested image by image on the workers into a scratch stack ``OUT.stack`` (each file
   decoded once), and the blocks read their pixels from it; an interrupted ingest resumes. Each
   block's samples are freed from the stack once the block is written; the stack is removed at
   the end.
4. **luminance scale**: the largest mean-channel value over every pixel and light (from the ingest
   record, or one read per TIFF). When the colour depends on the class (``gloss_classes`` set, no
   thresholds given) the MV histogram follows, as :func:`pipeline.fit.fit_stack` makes it.
5. **fit**: FIT's ``fit_block`` on every block (:func:`pipeline.blockwise.block_fit`); each task
   fits a run of blocks, reading the next block and writing the last one's layers and marker
   beside its arithmetic (:mod:`workers.fit.blocks`, :mod:`workers.fit.results`).
6. **classes**: MV thresholds (given, or automatic from the summed block histograms), then the
   classes blockwise from the ``mean`` layer.
7. **finish**: the group attributes, then ``OUT.partial`` is renamed to ``OUT``.

A worker lost during the fit does not fail it: dask reruns its tasks elsewhere and the writes are
idempotent (same block, same bytes).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import json
import logging
import shutil
import time
from pathlib import Path
from typing import Any

import dask
import numpy as np
import zarr

from pipeline import blockwise, cuts
from pipeline.bases import get_basis
from pipeline.errors import FitError, OutputExists
from pipeline.fit import FLAG_BITS, FitOptions, condition_info, lights_needed
from pipeline.io.result import LAYERS, create_result, finish_attrs
from pipeline.rbf import RBFModel
from workers.fit import blocks, results
from workers.runtime.cluster import client_started
from workers.fit.input import DEFAULT_CHUNK, FitInput, decoded_once, luminance_scale, open_input
from workers.runtime.progress import Phases, ProgressCallback

logger = logging.getLogger(__name__)

__all__ = ["run_fit", "open_input", "FitInput", "MARKERS"]

MARKERS = results.MARKERS


# --------------------------------------------------------------------------------------------
# the steps


def _checked_options(inp: FitInput, options, capture) -> Any:
    """The options as they apply to this input (its encoding), refused when the basis needs more
    images than there are."""

    n = int(inp.stack.shape[0])
    if options.encoding != inp.encoding:  # the option describes the input: the capture knows best
        logger.info("%s is %s-encoded: fitting with encoding=%r", capture, inp.encoding, inp.encoding)
        options = options.replace(encoding=inp.encoding)

    terms = lights_needed(options)
    if n < terms:
        what = (f"needs {terms} lights (its eRTI layers are a PTM)" if get_basis(options.basis).learned
                else f"has {terms} terms")
        raise FitError(f"{capture}: {n} images but basis {options.basis!r} {what}; give more images "
                       "(30 or more make the fit stable)")
    return options


def _resume_state(partial: Path, identity: dict) -> dict | None:
    """The state of a partial fit made from the same input and options, else None (and the
    stale partial removed)."""
    state = results.read_state(partial)
    if state is not None and state.get("identity") != identity:
        logger.warning("%s was made from another input or options; starting again", partial)
        state = None
    if state is None and partial.exists():
        shutil.rmtree(partial)
    if state is not None:  # a copy made before its first block was written has no markers' folder
        (partial / results.MARKERS).mkdir(exist_ok=True)
    return state


def _class_cuts_first(client, inp: FitInput, scale: float, options, phases: Phases):
    """The options with MV thresholds fixed before the fit when the colour depends on the class."""
    if options.thresholds is not None or options.gloss_classes is None:
        return options
    phases.report("scale", 0.5, "MV histogram")
    hist = client.compute(blockwise.mean_value_histogram(inp.stack, scale=scale, options=options,
                                                         near=inp.near)).result()
    return options.replace(thresholds=_thresholds(np.asarray(hist), options))


def _create_group(partial: Path, inp: FitInput, layout: blockwise.Layout, *, identity: dict, scale: float,
                  options, chunk: int, model=None) -> None:

    h, w = inp.shape
    names = layout.names()
    k = dict((nm, p) for nm, p, _ in layout.entries).get("coefficients", 0)
    create_result(partial, height=h, width=w, n_coefficients=k,
                  attrs={"basis": options.basis, "terms": list(get_basis(options.basis).terms),
                         "normals_method": options.normals_method},
                  chunk=chunk, layers=tuple(nm for nm in LAYERS if nm in names or nm == "classes"), overwrite=True)
    (partial / MARKERS).mkdir()
    group = zarr.open_group(str(partial), mode="r+")
    group.attrs[results.STATE_ATTR] = {"identity": identity, "scale": scale, "options": options.to_dict(),
                                        "basis_model": model.to_dict() if model is not None else None}


class _ScratchReleased(Exception):
    """A block to fit again whose samples an earlier run freed from the scratch stack."""


def _fit_blocks(client, fit, source: blocks.BlockSource, layout, partial: Path, regions: list, identity: dict,
                phases: Phases, profile: dict, inp: FitInput):
    """Fit and write every block of ``regions`` not already done, in runs of blocks
    (:mod:`workers.fit.blocks`); return the records of all blocks in order.

    A block is reported done once its marker is written (this process looks every
    :data:`workers.fit.blocks.POLL_S`), and its samples are then freed from the scratch stack
    (``inp.release``, in a thread of this process, which waits for the workers meanwhile): a run
    fitted again after a lost worker skips the blocks with markers. Each run's future is released
    once its records are in."""

    group = zarr.open_group(str(partial), mode="r+")
    done = results.load_markers(group, partial, regions)
    if done:
        logger.info("resuming %s: %d of %d blocks already fitted and verified", partial, len(done), len(regions))
    todo = [(ij, region) for ij, region in regions if ij not in done]
    if any(ij in inp.released for ij, _ in todo):
        raise _ScratchReleased()
    for ij, _ in todo:  # a marker left by a block that failed its check: the block is fitted again
        results.marker_path(partial, ij).unlink(missing_ok=True)
    token = dask.base.tokenize(str(partial), identity, time.time())
    futures = [client.submit(blocks.fit_and_write, source, fit, str(partial), layout, run, pure=False,
                             key=f"write-block-{run[0][0][0]}-{run[0][0][1]}-{token}")
               for run in blocks.runs(todo, _slots(client))]
    releasing = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="tessera-release")
    fitted, reported, runs = [], set(done), blocks.Ending(futures)
    try:
        while runs.remaining:
            ended = runs.ended()
            for ij in sorted(results.written_blocks(partial) - reported):  # before a failed run's error: its blocks written
                reported.add(ij)
                if inp.release is not None:
                    releasing.submit(inp.release, ij)
                phases.report("fit", len(reported) / len(regions), f"block {len(reported)}/{len(regions)}")
            for fut in ended:
                fitted += fut.result()
                fut.release()
    finally:
        client.cancel(futures)
        releasing.shutdown(wait=True)
    done.update((tuple(r["ij"]), r) for r in fitted)
    profile.update({f"task_{kind}": sum(r.get(f"{kind}_s", 0.0) for r in fitted) for kind in ("read", "fit", "write")})
    profile["blocks_fitted"] = len(todo)
    profile["blocks_resumed"] = len(regions) - len(todo)
    return [done[ij] for ij, _ in regions]


def _classes(client, partial: Path, regions: list, records: list[dict], options) -> tuple[np.ndarray, Any]:
    """The MV histogram of all blocks, the options with their thresholds, the classes written (one
    task per run of blocks)."""
    hist = np.sum([np.asarray(r["hist"], dtype=np.int64) for r in records], axis=0)
    options = options.replace(thresholds=_thresholds(hist, options))
    runs = blocks.runs(regions, _slots(client))
    thresholds = [list(options.thresholds)] * len(runs)
    client.gather(client.map(results.write_classes, [str(partial)] * len(runs), thresholds, runs, pure=False))
    return hist, options


def _slots(client) -> int:
    """The threads of the cluster's workers."""
    return sum(w.get("nthreads", 1) for w in client.scheduler_info(n_workers=-1).get("workers", {}).values())


def _thresholds(hist: np.ndarray, options) -> tuple[float, ...]:
    if options.thresholds is not None:
        return tuple(options.thresholds)
    if options.n_classes <= 1:
        return ()
    edges = np.linspace(0.0, 1.0, len(hist) + 1)
    return tuple(float(v) for v in cuts.auto_thresholds((hist, edges), options.n_classes,
                                                         method=options.threshold_method))


def _result_attrs(inp: FitInput, records: list[dict], hist: np.ndarray, *, scale: float, options, chunk: int,
                  profile: dict, model=None, basis_fallback: str | None = None) -> dict:

    pixels = float(inp.shape[0] * inp.shape[1])
    condition = condition_info(inp.lights, options=options)
    condition["flagged_fraction"] = sum(r["flagged"] for r in records) / pixels
    condition["flagged"] = {name: sum(r["bits"].get(name, 0) for r in records) / pixels for name in FLAG_BITS}
    return {
        "lights": inp.lights.tolist(), "light_positions": inp.meta.get("light_positions"),
        "basis": options.basis, "terms": list(get_basis(options.basis).terms), "solver": options.solver,
        "luminance_scale": float(scale), "bit_depth": inp.bit_depth, "encoding": options.encoding,
        "params": {**options.to_dict(), "chunk": int(chunk)}, "thresholds": list(options.thresholds),
        "gloss_classes": list(options.gloss_classes) if options.gloss_classes is not None else None,
        "flag_bits": dict(FLAG_BITS), "condition": condition, "source": inp.source, "names": inp.names,
        "mv_histogram": {"range": [0.0, 1.0], "counts": hist.tolist()}, "profile": profile,
        "basis_model": model.to_dict() if model is not None else None, "basis_fallback": basis_fallback,
    }


# --------------------------------------------------------------------------------------------
# the run


def run_fit(
    capture: str | Path,
    out: str | Path,
    *,
    options=None,
    scheduler: str | None = None,
    progress: ProgressCallback | None = None,
    chunk: int = DEFAULT_CHUNK,
    overwrite: bool = False,
    kernel=None,
    client_future=None,
    input_id: dict | None = None,
    model=None,
) -> Path:
    """Fit a capture set (or an ingested store) block by block on dask and write the result group.

    Parameters
    ----------
    capture : str or Path
        A capture folder, or a store written by :func:`workers.capture.ingest.ingest`.
    out : str or Path
        The result group to write (``docs/ARCHITECTURE.md``). Written under ``OUT.partial``,
        renamed at the end; an interrupted run resumes from ``OUT.partial`` (and ``OUT.stack``).
    options : pipeline.fit.FitOptions, optional
        Basis, solver, gamma, classes, thresholds, ... (defaults when omitted).
    scheduler : str, optional
        Address of a dask scheduler; ``None`` starts a local cluster (one worker per core).
    progress : callable, optional
        ``progress(fraction, step)``.
    chunk : int
        Spatial block = result chunk size (pixels).
    overwrite : bool
        Replace an existing ``out``.
    kernel : callable, optional
        For benchmarks: a function with :func:`pipeline.fit.fit_block`'s signature mapped instead
        (it must return at least ``mean`` and ``flags``).
    client_future : concurrent.futures.Future, optional
        A client already being started (:func:`workers.runtime.cluster.client_started`; its caller closes
        it), used instead of ``scheduler``: the command line starts the cluster before it imports
        this module.
    input_id : dict, optional
        What the input is, for resuming ``OUT.partial``, when its own path and file times say
        nothing (a copy staged from a store, :mod:`workers.store.campaign`): replaces the capture's
        resolved path and ``[name, size, mtime]`` fingerprint in the partial fit's identity.

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    CaptureError
        The capture set is invalid or an image cannot be read.
    ParameterError
        An option is unusable, or ``out`` exists and ``overwrite`` is false.
    FitError
        The set cannot be fitted (every image black, fewer lights than terms).
    """

    out = Path(out)
    t_start = time.perf_counter()
    if out.exists() and not overwrite:
        raise OutputExists(out)
    options = options if options is not None else FitOptions()
    # the cluster starts while the input is opened (unless the caller started it)
    starting = contextlib.nullcontext(client_future) if client_future is not None else client_started(scheduler)
    with starting as started:
        run = functools.partial(_run_fit, capture, out, started, options=options, progress=progress, chunk=chunk,
                                kernel=kernel, t_start=t_start, input_id=input_id, given=model)
        try:
            return run()
        except _ScratchReleased:  # the stack lacks blocks to fit again: decode it anew, resume the rest
            logger.warning("%s: blocks to fit again were freed from the scratch stack; decoding the images again",
                           out)
            shutil.rmtree(_work_paths(out)[1], ignore_errors=True)
            return run()


def _work_paths(out: Path) -> tuple[Path, Path]:
    """The partial result ``OUT.partial`` and the scratch stack ``OUT.stack`` of a fit into ``out``."""
    return out.with_name(out.name + ".partial"), out.with_name(out.name + ".stack")


def _run_fit(capture, out: Path, client_future, *, options, progress, chunk: int, kernel, t_start: float,
             input_id: dict | None = None, given=None) -> Path:
    phases = Phases(progress, {"setup": 1, "ingest": 4, "scale": 2, "fit": 20, "classes": 1})
    partial, scratch = _work_paths(out)
    profile: dict[str, Any] = {}

    phases.report("setup", 0.0, "opening the input")
    inp = open_input(capture, chunk=chunk, demosaic=options.demosaic)  # 1. input
    options = _checked_options(inp, options, capture)
    if inp.near is not None:
        _check_near_lights(capture)
    identity = json.loads(json.dumps({
        "source": inp.source, "fingerprint": inp.fingerprint, **(input_id or {}), "shape": list(inp.stack.shape),
        "dtype": str(inp.stack.dtype), "options": options.to_dict(), "chunk": int(chunk),
        "model": given.to_dict() if given is not None else None}, default=str))
    state = _resume_state(partial, identity)  # 2. resume
    phases.report("setup", 1.0)
    profile["setup"] = time.perf_counter() - t_start

    inp = decoded_once(inp, scratch, client_future, phases, chunk, profile)  # 3. decode once
    t0 = time.perf_counter()
    if state is not None:  # 4. luminance scale (and MV cuts when the colour needs classes)
        scale, opts = float(state["scale"]), type(options).from_dict(state["options"])
    else:
        scale = luminance_scale(client_future, inp, phases)
        if not np.isfinite(scale) or scale <= 0:
            shutil.rmtree(scratch, ignore_errors=True)
            raise FitError(f"{capture}: every image is black (largest mean channel value {scale}); "
                           "check the exposure and the files")
        opts = _class_cuts_first(client_future.result(), inp, scale, options, phases)
    client = client_future.result()
    profile["scale"] = time.perf_counter() - t0
    phases.report("scale", 1.0, f"scale {scale:g}")

    t0 = time.perf_counter()  # 5. a learnt basis's model (rbf), from a sample of the pixels
    opts, model, basis_fallback = _learnt_basis(client, inp, scale, opts, state, given, profile)
    profile["basis_model"] = time.perf_counter() - t0
    t0 = time.perf_counter()  # 6. fit
    fit, layout = blockwise.block_fit(inp.stack, inp.lights, scale=scale, options=opts, near=inp.near,
                                      kernel=kernel, model=model)
    if state is None:
        _create_group(partial, inp, layout, identity=identity, scale=scale, options=opts, chunk=chunk, model=model)
    regions = list(results.block_regions(inp.stack.chunks[1:3]))  # ((i, j), (rows, cols)) of every block
    records = _fit_blocks(client, fit, blocks.BlockSource(inp.array), layout, partial, regions, identity, phases,
                          profile, inp)
    profile["fit"] = time.perf_counter() - t0

    t0 = time.perf_counter()  # 7. classes
    hist, opts = _classes(client, partial, regions, records, opts)
    group = zarr.open_group(str(partial), mode="r+")
    profile["classes"] = time.perf_counter() - t0
    phases.report("classes", 1.0, "classes")

    profile["total"] = time.perf_counter() - t_start  # 8. finish

    finish_attrs(group, _result_attrs(inp, records, hist, scale=scale, options=opts, chunk=chunk, profile=profile,
                                      model=model, basis_fallback=basis_fallback),
                 height=inp.shape[0], width=inp.shape[1])
    results.finalise(group, partial, out)
    shutil.rmtree(scratch, ignore_errors=True)
    logger.info("fit %s -> %s: %d blocks (%d resumed), %.1f s", capture, out, len(records),
                profile["blocks_resumed"], profile["total"])
    return out


def prepared_input(capture, out: Path, client_future, options, chunk: int = DEFAULT_CHUNK):
    """The input of a fit into ``out`` decoded once (into its scratch stack, which the fit reuses)
    and its luminance scale, for sampling it before the fit (a campaign's basis):
    ``(input, scale, options)``."""
    phases = Phases(None, {"setup": 1, "ingest": 4, "scale": 2})
    inp = open_input(capture, chunk=chunk)
    options = _checked_options(inp, options, capture)
    if inp.near is not None:
        _check_near_lights(capture)
    inp = decoded_once(inp, _work_paths(Path(out))[1], client_future, phases, chunk, {})
    scale = luminance_scale(client_future, inp, phases)
    if not np.isfinite(scale) or scale <= 0:
        raise FitError(f"{capture}: every image is black (largest mean channel value {scale}); "
                       "check the exposure and the files")
    return inp, float(scale), options


def _learnt_basis(client, inp: FitInput, scale: float, opts, state: dict | None, given=None,
                  profile: dict | None = None):
    """The model of a learnt basis (``rbf``): the one ``given`` (a campaign's), the one of an
    interrupted run, or one learnt from a strided sample of the image's pixels, taken when the
    images were decoded into the scratch stack, else read by the workers
    (:func:`workers.fit.basis.capture_basis`; near lights: on nodes, each pixel with its own
    directions); ``(options, model, fallback reason)``; the sample's and the learning's seconds go
    to ``profile``."""
    from workers.fit.basis import capture_basis  # lazy: learnt bases only

    if not get_basis(opts.basis).learned:
        return opts, None, None
    if given is not None:
        return opts, given, None
    if state is not None and state.get("basis_model"):
        return opts, RBFModel.from_dict(state["basis_model"]), None
    return opts, capture_basis(client, inp, scale, opts, profile=profile), None


def _check_near_lights(capture) -> None:
    try:
        from pipeline.lights import near_light_field  # noqa: F401  # lazy: the check that this tessera has near lights
    except ImportError:
        raise FitError(f"{capture}: capture.json gives light_positions (near lights), but this tessera has no "
                       "pipeline.lights.near_light_field yet; remove light_positions to fit with the "
                       ".lp directions") from None
