"""The chunked fit: a capture set (or an ingested store) -> a result group, on dask.

The run reads like the method:

1. **setup**: open the input lazily as a ``(light, row, col, channel)`` dask array chunked over
   space with the whole light axis (TIFF regions read by the tasks themselves, or the ingested
   zarr store's chunks); start or connect to the cluster.
2. **luminance scale** (cheap first pass): the largest mean-channel value over every pixel and
   light (after gains; from the ingest record when the input is an ingested store), read by this
   process while the local cluster starts and by the workers once it is up.
3. **fit**: :func:`pipeline.blockwise.fit_blocks_packed` (FIT's ``fit_block`` on every block);
   one task per block writes all of its layers into the result with region writes aligned to the
   result's chunks (a block *is* a chunk, so no two tasks write one chunk), records the block as
   done (a marker with the block's MV histogram, flag counts and the CRC-32 of what it wrote).
4. **classes**: MV thresholds (given, or automatic from the summed block histograms, exactly the
   histogram :func:`pipeline.fit.fit_stack` uses), then the classes blockwise from the ``mean``
   layer. When the colour depends on the class (``gloss_classes`` set, no thresholds given) the
   histogram is made before the fit instead, from :func:`pipeline.fit.mean_value` per block, as
   ``fit_stack`` does.
5. **finish**: the group attributes, then the temporary sibling ``OUT.partial`` is renamed to
   ``OUT``.

Re-running an interrupted fit with the same input and options resumes from ``OUT.partial``:
blocks whose marker exists and whose data read back matches the marker's CRC are not fitted
again. A worker lost during the fit does not fail it: dask reruns its tasks elsewhere and the
writes are idempotent (same block, same bytes).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import dask
import dask.array as da
import numpy as np
import zarr

from pipeline import blockwise
from pipeline.errors import FitError, ParameterError
from pipeline.io.checksum import crc32
from workers.progress import Phases, ProgressCallback

logger = logging.getLogger(__name__)

__all__ = ["run_fit", "open_input", "FitInput"]

MARKERS = "_tessera_blocks"
STATE_ATTR = "tessera_fit_state"
DEFAULT_CHUNK = 512


# --------------------------------------------------------------------------------------------
# input


class FitInput:
    """The input of a fit: a lazy stack plus what the result records about it."""

    def __init__(self, *, stack: da.Array, lights: np.ndarray, names: list[str], meta: dict,
                 encoding: str, bit_depth: int, source: str, fingerprint: list, max_m: float | None,
                 images=None):
        self.stack = stack
        self.images = images  # the CaptureStack of a capture folder (None for an ingested store)
        self.lights = lights
        self.names = names
        self.meta = meta
        self.encoding = encoding
        self.bit_depth = bit_depth
        self.source = source
        self.fingerprint = fingerprint
        self.max_m = max_m

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(int(s) for s in self.stack.shape[1:3])

    @property
    def near(self) -> dict | None:
        pos = self.meta.get("light_positions")
        if not pos:
            return None
        return {"positions": np.asarray(pos, dtype=np.float64), "vignetting_focal": None}


def open_input(path: str | Path, *, chunk: int = DEFAULT_CHUNK) -> FitInput:
    """Open a capture folder or an ingested store as a lazy stack chunked ``(N, chunk, chunk, C)``."""
    from workers.ingest import CaptureStack, is_ingested, open_ingested

    path = Path(path)
    if chunk < 1:
        raise ParameterError(f"--chunk {chunk}: must be a positive number of pixels (e.g. 512)")
    if is_ingested(path):
        info = open_ingested(path)
        arr = info.array
        n, h, w, c = arr.shape
        stack = da.from_zarr(arr, chunks=(n, min(chunk, h), min(chunk, w), c))
        attrs = info.attrs
        return FitInput(stack=stack, lights=info.lights, names=list(attrs["names"]), meta=dict(attrs["meta"]),
                        encoding=attrs["encoding"], bit_depth=int(attrs["bit_depth"]), source=str(path.resolve()),
                        fingerprint=attrs["fingerprint"], max_m=info.max_m)
    from pipeline.io.capture import open_capture
    from workers.ingest import _fingerprint

    cs = open_capture(path, decode=False)
    n, h, w, c = len(cs), cs.height, cs.width, cs.channels
    images = CaptureStack(cs)
    stack = da.from_array(images, chunks=(n, min(chunk, h), min(chunk, w), c), asarray=False,
                          lock=False, meta=np.empty((0, 0, 0, 0), dtype=cs.dtype))
    return FitInput(stack=stack, lights=cs.lights, names=list(cs.names), meta=json.loads(cs.meta.model_dump_json()),
                    encoding=cs.encoding, bit_depth=cs.bit_depth, source=str(path.resolve()),
                    fingerprint=_fingerprint(cs), max_m=None, images=images)


def _scale_pass(client_future, inp: FitInput, near: dict | None, phases: Phases) -> float:
    """The global luminance scale: from the ingest record; else image by image (each image read
    once, sequentially, in bands: the cheapest read of every format); with near lights from the
    falloff-corrected blocks on the workers, as the fit corrects them.

    While the local cluster is still starting, this process reads the images itself: its own
    set-up is done by then, and the workers' server is still importing on the other core. The
    workers take the images left once they are up (the maximum is exact in any order)."""
    if inp.max_m is not None and near is None:
        return float(inp.max_m)  # no pass over the data
    phases.report("scale", 0.0, "luminance scale")
    if near is None and inp.images is not None:
        from distributed import as_completed

        n = len(inp.images)
        top, k = 0.0, 0
        while k < n and not client_future.done():
            top = max(top, inp.images.max_mean(k, compiled=False))  # numba is not loaded here
            k += 1
            phases.report("scale", 0.5 * k / n, f"image {k}/{n}")
        futures = client_future.result().map(inp.images.max_mean, range(k, n), pure=False)
        for k, fut in enumerate(as_completed(futures), k + 1):
            top = max(top, float(fut.result()))
            phases.report("scale", 0.5 * k / n, f"image {k}/{n}")
        return top
    client = client_future.result()
    return float(client.compute(blockwise.block_max_luminance(inp.stack, near=near).max()).result())


# --------------------------------------------------------------------------------------------
# the per-block writer (runs on the workers)


def _write_block(packed: np.ndarray, group_path: str, layout: blockwise.Layout, ij: tuple[int, int],
                 region: tuple[slice, slice]) -> dict:
    """Write one fitted block into every layer, then its marker; return its histogram and counts."""
    t0 = time.perf_counter()
    group = zarr.open_group(group_path, mode="r+")
    layers = blockwise.unpack(packed, layout)
    crcs = {}
    rows, cols = region
    for name, value in layers.items():
        if name not in group:
            continue
        # every chunk is written: zarr's default first scans a chunk for "all fill value" to skip
        # storing it (one more pass over the block: its write 67 -> 45 ms, median of 16 blocks)
        arr = group[name].with_config({"write_empty_chunks": True})
        value = np.asarray(value, dtype=arr.dtype)
        if value.ndim == 3:
            arr[:, rows, cols] = value
        else:
            arr[rows, cols] = value
        crcs[name] = crc32(value)
    hist = blockwise.mean_histogram(layers["mean"])
    flags = np.asarray(layers["flags"]).astype(np.uint16)
    from pipeline.fit import FLAG_BITS

    record = {"ij": [int(ij[0]), int(ij[1])], "crc32": crcs, "hist": hist.tolist(),
              "flagged": int(np.count_nonzero(flags)),
              "bits": {name: int(np.count_nonzero(flags >> bit & 1)) for name, bit in FLAG_BITS.items()},
              "pixels": int(packed.shape[1] * packed.shape[2])}
    marker = Path(group_path) / MARKERS / f"{ij[0]}_{ij[1]}.json"
    tmp = marker.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(record))
    tmp.replace(marker)  # the block counts as done only once everything above is written
    record["write_s"] = time.perf_counter() - t0
    return record


def _verify_block(group: zarr.Group, record: dict, region: tuple[slice, slice]) -> bool:
    rows, cols = region
    for name, crc in record.get("crc32", {}).items():
        arr = group[name]
        data = arr[:, rows, cols] if arr.ndim == 3 else arr[rows, cols]
        if crc32(data) != crc:
            return False
    return True


# --------------------------------------------------------------------------------------------
# helpers on the driver


def _identity(inp: FitInput, options, chunk: int, extra: dict) -> dict:
    return json.loads(json.dumps({
        "source": inp.source, "fingerprint": inp.fingerprint, "shape": list(inp.stack.shape),
        "dtype": str(inp.stack.dtype), "options": options.to_dict(), "chunk": int(chunk), **extra,
    }, default=str))


def _blocks(chunks: tuple[tuple[int, ...], tuple[int, ...]]):
    ys = np.cumsum((0,) + chunks[0])
    xs = np.cumsum((0,) + chunks[1])
    for i in range(len(chunks[0])):
        for j in range(len(chunks[1])):
            yield (i, j), (slice(int(ys[i]), int(ys[i + 1])), slice(int(xs[j]), int(xs[j + 1])))


def _task_times(stream: list[dict]) -> dict[str, float]:
    """Compute seconds per kind of task (read, scale, fit, write, classes) from a task stream."""
    kinds = (("array", "read"), ("original", "read"), ("from-zarr", "read"), ("block-max", "scale"),
             ("fit-block", "fit"), ("write-block", "write"), ("classify", "classes"), ("store", "classes"))
    out: dict[str, float] = defaultdict(float)
    for rec in stream:
        key = rec.get("key")
        name = str(key[0] if isinstance(key, tuple) else key).strip("('\"")
        kind = next((v for k, v in kinds if name.startswith(k)), "other")
        for ss in rec.get("startstops", ()):
            if ss.get("action") == "compute":
                out[kind] += ss["stop"] - ss["start"]
    return dict(out)


def _thresholds(hist: np.ndarray, options) -> tuple[float, ...]:
    from pipeline import cuts

    if options.thresholds is not None:
        return tuple(options.thresholds)
    if options.n_classes <= 1:
        return ()
    edges = np.linspace(0.0, 1.0, len(hist) + 1)
    return tuple(float(v) for v in cuts.auto_thresholds((hist, edges), options.n_classes,
                                                         method=options.threshold_method))


def _read_state(partial: Path) -> dict | None:
    try:
        attrs = json.loads((partial / "zarr.json").read_text()).get("attributes", {})
    except (OSError, ValueError):
        return None
    return attrs.get(STATE_ATTR)


def _load_markers(group: zarr.Group, partial: Path, blocks) -> dict:
    done = {}
    for ij, region in blocks:
        marker = partial / MARKERS / f"{ij[0]}_{ij[1]}.json"
        if not marker.exists():
            continue
        try:
            record = json.loads(marker.read_text())
        except ValueError:
            continue
        if _verify_block(group, record, region):
            done[ij] = record
        else:
            logger.warning("block %s of %s does not match its record; fitting it again", ij, partial)
    return done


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
) -> Path:
    """Fit a capture set (or an ingested store) block by block on dask and write the result group.

    Parameters
    ----------
    capture : str or Path
        A capture folder, or a store written by :func:`workers.ingest.ingest`.
    out : str or Path
        The result group to write (``docs/ARCHITECTURE.md``). Written under ``OUT.partial``,
        renamed at the end; an interrupted run resumes from ``OUT.partial``.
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
    from pipeline.fit import FitOptions
    from workers.cluster import client_started

    out = Path(out)
    t_start = time.perf_counter()
    if out.exists() and not overwrite:
        raise ParameterError(f"{out} exists; choose another --out or pass --overwrite")
    options = options if options is not None else FitOptions()
    with client_started(scheduler) as client_future:  # the cluster starts while the input is opened
        return _run_fit(capture, out, client_future, options=options, progress=progress, chunk=chunk, kernel=kernel,
                        t_start=t_start)


def _run_fit(capture, out: Path, client_future, *, options, progress, chunk: int, kernel, t_start: float) -> Path:
    from pipeline.fit import FLAG_BITS, FitOptions, condition_info
    from pipeline.io.result import LAYERS, create_result, finish_attrs

    inp = open_input(capture, chunk=chunk)
    n, h, w, c = inp.stack.shape
    if options.encoding != inp.encoding:  # the option describes the input: the capture knows best
        logger.info("%s is %s-encoded: fitting with encoding=%r", capture, inp.encoding, inp.encoding)
        options = options.replace(encoding=inp.encoding)
    from pipeline.bases import get_basis
    from pipeline.fit import lights_needed

    if n < lights_needed(options):
        k = lights_needed(options)
        what = f"needs {k} lights (its eRTI layers are a PTM)" if get_basis(options.basis).learned else f"has {k} terms"
        raise FitError(f"{capture}: {n} images but basis {options.basis!r} {what}; give more images "
                       "(30 or more make the fit stable)")
    phases = Phases(progress, {"setup": 1, "scale": 2, "fit": 20, "classes": 1})
    phases.report("setup", 0.0, "opening the input")
    near = inp.near
    if near is not None:
        try:
            from pipeline.lights import near_light_field  # noqa: F401
        except ImportError:
            raise FitError(f"{capture}: capture.json gives light_positions (near lights), but this tessera has no "
                           "pipeline.lights.near_light_field yet; remove light_positions to fit with the "
                           ".lp directions") from None
        near["vignetting_focal"] = inp.meta.get("focal_length_px")
    partial = out.with_name(out.name + ".partial")
    identity = _identity(inp, options, chunk, {})
    profile: dict[str, Any] = {}

    state = _read_state(partial)
    if state is not None and state.get("identity") != identity:
        logger.warning("%s was made from another input or options; starting again", partial)
        state = None
    if state is None and partial.exists():
        shutil.rmtree(partial)
    phases.report("setup", 1.0)

    # ---- pass 1: the global luminance scale (and, if the colour needs classes, the MV cuts)
    t0 = time.perf_counter()
    profile["setup"] = t0 - t_start  # the cluster may still be starting: the scale pass overlaps it
    if state is not None:
        scale = float(state["scale"])
        opts = FitOptions.from_dict(state["options"])
    else:
        scale = _scale_pass(client_future, inp, near, phases)
        if not np.isfinite(scale) or scale <= 0:
            raise FitError(f"{capture}: every image is black (largest mean channel value {scale}); "
                           "check the exposure and the files")
        opts = options
        if options.thresholds is None and options.gloss_classes is not None:
            phases.report("scale", 0.5, "MV histogram")
            hist = client_future.result().compute(
                blockwise.mean_value_histogram(inp.stack, scale=scale, options=options, near=near)).result()
            opts = options.replace(thresholds=_thresholds(np.asarray(hist), options))
    client = client_future.result()
    profile["scale"] = time.perf_counter() - t0
    phases.report("scale", 1.0, f"scale {scale:g}")

    t0 = time.perf_counter()
    opts, model, basis_fallback = _learnt_basis(client, inp, near, scale, opts, state)
    profile["basis_model"] = time.perf_counter() - t0
    packed, layout = blockwise.fit_blocks_packed(inp.stack, inp.lights, scale=scale, options=opts, near=near,
                                                 kernel=kernel, model=model)
    names = layout.names()
    k = dict((nm, p) for nm, p, _ in layout.entries).get("coefficients", 0)
    if state is None:
        basis = get_basis(opts.basis)
        create_result(partial, height=h, width=w, n_coefficients=k,
                      attrs={"basis": opts.basis, "terms": list(basis.terms),
                             "normals_method": opts.normals_method},
                      chunk=chunk, layers=tuple(nm for nm in LAYERS if nm in names or nm == "classes"),
                      overwrite=True)
        (partial / MARKERS).mkdir()
        group = zarr.open_group(str(partial), mode="r+")
        group.attrs[STATE_ATTR] = {"identity": identity, "scale": scale, "options": opts.to_dict(),
                                   "basis_model": model.to_dict() if model is not None else None}
    group = zarr.open_group(str(partial), mode="r+")

    # ---- pass 2: the fit, one task per block, each writing its own chunks
    t0 = time.perf_counter()
    blocks = list(_blocks(packed.chunks[1:]))
    done = _load_markers(group, partial, blocks)
    if done:
        logger.info("resuming %s: %d of %d blocks already fitted and verified", partial, len(done), len(blocks))
    todo = [(ij, region) for ij, region in blocks if ij not in done]
    token = dask.base.tokenize(str(partial), identity, time.time())
    pieces = packed.to_delayed(optimize_graph=False)  # (1, nby, nbx) per-block Delayed
    tasks = [dask.delayed(_write_block, pure=False)(pieces[(0,) + ij], str(partial), layout, ij, region,
                                                    dask_key_name=f"write-block-{ij[0]}-{ij[1]}-{token}")
             for ij, region in todo]
    from distributed import as_completed, get_task_stream

    with get_task_stream(client) as stream:
        futures = client.compute(tasks)
        try:
            for fut in as_completed(futures):
                record = fut.result()
                done[tuple(record["ij"])] = record
                phases.report("fit", len(done) / len(blocks), f"block {len(done)}/{len(blocks)}")
        finally:
            client.cancel(futures)
    task_times = _task_times(stream.data)
    profile["fit"] = time.perf_counter() - t0
    profile["blocks_fitted"] = len(todo)
    profile["blocks_resumed"] = len(blocks) - len(todo)

    # ---- pass 3: MV thresholds and classes
    t0 = time.perf_counter()
    records = [done[ij] for ij, _ in blocks]
    hist = np.sum([np.asarray(r["hist"], dtype=np.int64) for r in records], axis=0)
    thresholds = _thresholds(hist, opts)
    opts = opts.replace(thresholds=thresholds)
    mean = da.from_zarr(group["mean"])
    classes = blockwise.classify_blocks(mean, thresholds)
    client.compute(da.store(classes, group["classes"], lock=False, compute=False)).result()
    profile["classes"] = time.perf_counter() - t0
    phases.report("classes", 1.0, "classes")

    pixels = float(h * w)
    per_bit = {name: sum(r["bits"].get(name, 0) for r in records) / pixels for name in FLAG_BITS}
    condition = condition_info(inp.lights, options=opts)
    condition["flagged_fraction"] = sum(r["flagged"] for r in records) / pixels
    condition["flagged"] = per_bit
    profile.update({"task_read": task_times.get("read", 0.0), "task_fit": task_times.get("fit", 0.0),
                    "task_write": task_times.get("write", 0.0), "task_times": task_times,
                    "total": time.perf_counter() - t_start})
    attrs = {
        "lights": inp.lights.tolist(),
        "light_positions": inp.meta.get("light_positions"),
        "basis": opts.basis,
        "terms": list(get_basis(opts.basis).terms),
        "solver": opts.solver,
        "luminance_scale": float(scale),
        "bit_depth": inp.bit_depth,
        "encoding": opts.encoding,
        "params": {**opts.to_dict(), "chunk": int(chunk)},
        "thresholds": list(thresholds),
        "gloss_classes": list(opts.gloss_classes) if opts.gloss_classes is not None else None,
        "flag_bits": dict(FLAG_BITS),
        "condition": condition,
        "source": inp.source,
        "names": inp.names,
        "mv_histogram": {"range": [0.0, 1.0], "counts": hist.tolist()},
        "profile": profile,
        "basis_model": model.to_dict() if model is not None else None,
        "basis_fallback": basis_fallback,
    }
    finish_attrs(group, attrs, height=h, width=w)
    _finalise(group, partial, out)
    logger.info("fit %s -> %s: %d blocks (%d resumed), %.1f s", capture, out, len(blocks),
                profile["blocks_resumed"], profile["total"])
    return out


#: Pixels a learnt basis (``rbf``) is learnt from: a strided sample of the image.
MODEL_PIXELS = 20000


def _learnt_basis(client, inp: FitInput, near, scale: float, opts, state: dict | None):
    """The model of a learnt basis (``rbf``), from a strided sample of the image's pixels read by the
    workers (or from the state of an interrupted run); ``(options, model, fallback reason)``.

    A near-light capture has no single direction per image, which the learnt basis needs: it is
    fitted with ``ptm`` instead, and the result's ``basis_fallback`` attr says why."""
    from pipeline.bases import get_basis
    from pipeline.fit import learn_model
    from pipeline.rbf import RBFModel

    if not get_basis(opts.basis).learned:
        return opts, None, None
    if near is not None:
        reason = (f"basis {opts.basis!r} needs distant lights; this capture has near lights "
                  "(light_positions): fitted with ptm")
        logger.warning("%s", reason)
        return opts.replace(basis="ptm"), None, reason
    if state is not None and state.get("basis_model"):
        return opts, RBFModel.from_dict(state["basis_model"]), None
    n, h, w, c = inp.stack.shape
    step = max(1, int(np.ceil(np.sqrt(h * w / MODEL_PIXELS))))
    sample = client.compute(inp.stack[:, ::step, ::step, :]).result()
    return opts, learn_model(sample, inp.lights, scale=scale, options=opts, max_pixels=MODEL_PIXELS), None


def _finalise(group: zarr.Group, partial: Path, out: Path) -> None:
    if STATE_ATTR in group.attrs:
        del group.attrs[STATE_ATTR]
    shutil.rmtree(partial / MARKERS, ignore_errors=True)
    if out.exists():
        shutil.rmtree(out)
    partial.rename(out)
