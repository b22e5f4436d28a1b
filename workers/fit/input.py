"""The input of a fit, and its first look at the data: every image decoded exactly once.

- :func:`open_input`: a capture folder or an ingested store as a lazy ``(light, row, col,
  channel)`` stack chunked over space with the whole light axis (:class:`FitInput`).
- :func:`decoded_once`: uncompressed TIFFs stay as they are (the fit's tasks map the rows of their
  blocks from the files, no decode); any other format (JPEG, PNG, compressed TIFF, raw) is
  ingested image by image on the workers into a scratch stack of tiles of the fit's blocks
  (:func:`workers.capture.ingest.ingest_capture`: one decode per file, its largest mean-channel value from
  the same decoded array), and the blocks read from that stack, one tile per image.
- :func:`luminance_scale`: the global scale from the ingest record, or (TIFFs) one banded read
  per image, or (near lights) from the falloff-corrected blocks.
"""

from __future__ import annotations

import functools
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import dask.array as da
import numpy as np
import zarr
from distributed import as_completed

from pipeline import blockwise
from pipeline.errors import ParameterError
from pipeline.io.capture import CaptureSet, open_capture
from pipeline.io.raw import DEFAULT_DEMOSAIC
from pipeline.luminance import max_mean_channel
from workers.capture.ingest import TileStack, ingest_capture, is_ingested, open_ingested
from workers.runtime.progress import Phases

logger = logging.getLogger(__name__)

__all__ = ["FitInput", "open_input", "decoded_once", "luminance_scale", "image_max_mean", "DEFAULT_CHUNK"]

DEFAULT_CHUNK = 512
SCALE_BAND = 256
"""Rows per read of the luminance scale pass over a row-mapped TIFF."""


@dataclass(frozen=True)
class FitInput:
    """The input of a fit: a lazy stack plus what the result records about it.

    ``capture`` is the capture set for a folder (None for an ingested store); ``max_m`` the largest
    mean-channel value when an ingest record gives it. A scratch stack's input has ``release``
    (``release(ij)`` frees block ``ij``'s samples once the fit has written it) and ``released``
    (the blocks freed by an earlier run), and ``sample`` (``sample()``: the images' strided sample
    ``stack[:, ::step, ::step]`` taken when they were decoded, :func:`workers.capture.ingest.sample_step`;
    None if missing). ``array`` is the array-like ``stack`` reads from (``array[:, rows, cols, :]``
    a block's samples), for the fit's tasks, which read their blocks themselves.
    """

    stack: da.Array
    lights: np.ndarray
    names: list[str]
    meta: dict
    encoding: str
    bit_depth: int
    source: str
    fingerprint: list
    max_m: float | None = None
    capture: CaptureSet | None = None
    release: Callable[[tuple[int, int]], None] | None = None
    released: frozenset = frozenset()
    sample: Callable[[], np.ndarray | None] | None = None
    array: Any = None

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(int(s) for s in self.stack.shape[1:3])

    @property
    def near(self) -> dict | None:
        pos = self.meta.get("light_positions")
        if not pos:
            return None
        return {"positions": np.asarray(pos, dtype=np.float64), "vignetting_focal": self.meta.get("focal_length_px")}

    @property
    def row_mapped(self) -> bool:
        """Whether the fit's tasks read this input's blocks straight from uncompressed TIFFs."""
        return self.capture is not None and self.capture.row_mapped


def _store_stack(arr: zarr.Array, chunk: int) -> da.Array:
    n, h, w, c = arr.shape
    return da.from_zarr(arr, chunks=(n, min(chunk, h), min(chunk, w), c))


def _capture_stack(cs: CaptureSet, chunk: int, source=None) -> da.Array:
    """``cs``'s images as a lazy stack chunked ``(N, chunk, chunk, C)``, read from ``source`` (an
    array-like of their samples; default :meth:`CaptureSet.stack`, the files' rows)."""
    n, h, w, c = len(cs), cs.height, cs.width, cs.channels
    return da.from_array(cs.stack() if source is None else source, chunks=(n, min(chunk, h), min(chunk, w), c),
                         asarray=False, lock=False, meta=np.empty((0, 0, 0, 0), dtype=cs.dtype))


def open_input(path: str | Path | CaptureSet, *, chunk: int = DEFAULT_CHUNK,
               demosaic: str = DEFAULT_DEMOSAIC) -> FitInput:
    """Open a capture folder or an ingested store as a lazy stack chunked ``(N, chunk, chunk, C)``,
    a folder's raw files demosaiced by ``demosaic`` (an ingested store holds developed images).

    A folder's stack reads blocks through :meth:`CaptureSet.read_rows`: what the fit uses for
    row-mapped TIFFs; other folders are ingested first (:func:`run_fit`). A capture set already
    opened (a campaign tile with its calibrated lights) is taken as it is."""
    opened = path if isinstance(path, CaptureSet) else None
    path = opened.root if opened is not None else Path(path)
    if chunk < 1:
        raise ParameterError(f"--chunk {chunk}: must be a positive number of pixels (e.g. 512)")
    if opened is None and is_ingested(path):
        info = open_ingested(path)
        attrs = info.attrs
        return FitInput(stack=_store_stack(info.array, chunk), array=info.array, lights=info.lights,
                        names=list(attrs["names"]), meta=dict(attrs["meta"]), encoding=attrs["encoding"], bit_depth=int(attrs["bit_depth"]),
                        source=str(path.resolve()), fingerprint=attrs["fingerprint"], max_m=info.max_m)
    cs = opened.with_demosaic(demosaic) if opened is not None else open_capture(path, decode=False, demosaic=demosaic)
    rows = cs.stack()
    return FitInput(stack=_capture_stack(cs, chunk, rows), array=rows, lights=cs.lights, names=list(cs.names),
                    meta=json.loads(cs.meta.model_dump_json()), encoding=cs.encoding, bit_depth=cs.bit_depth, source=str(path.resolve()),
                    fingerprint=cs.fingerprint(), capture=cs)


def image_max_mean(capture: CaptureSet, i: int, *, compiled: bool = True) -> float:
    """Largest mean-channel value of image ``i`` of a row-mapped set, read in bands of rows."""
    h, w = capture.shape
    return max((max_mean_channel(capture.read_rows(i, slice(r, min(r + SCALE_BAND, h)), slice(0, w)),
                                 compiled=compiled) for r in range(0, h, SCALE_BAND)), default=0.0)



def decoded_once(inp: FitInput, scratch: Path, client_future, phases: Phases, chunk: int,
                  profile: dict) -> FitInput:
    """The input with every image decoded exactly once: row-mapped TIFFs as they are; any other
    format ingested image by image on the workers into the scratch stack (tiles of the fit's
    blocks, :class:`workers.capture.ingest.TileStack`; resumed if interrupted), with the scale from the
    ingest's record."""
    if inp.capture is None or inp.row_mapped:
        return inp
    t0 = time.perf_counter()
    stack = TileStack.of(scratch, inp.capture, chunk)
    record = stack.record() if scratch.exists() else None
    if not (record and record.get("complete") and record.get("fingerprint") == inp.fingerprint
            and record.get("source") == inp.source and record.get("raw") == inp.capture.development
            and record.get("params", {}).get("chunk") == chunk and record.get("params", {}).get("layout") == "tiles"):
        phases.report("ingest", 0.0, "decoding the images")
        client = client_future.result()
        profile["cluster_wait"] = time.perf_counter() - t0  # the local cluster may still be starting
        ingest_capture(inp.capture, inp.source, scratch, client, chunk=chunk, layout="tiles",
                       codec="none", progress=lambda f, step: phases.report("ingest", f, step))
        record = stack.record()
    images = record["images"].values()
    profile.update({"ingest": time.perf_counter() - t0, "task_decode": sum(r.get("decode_s", 0.0) for r in images),
                    "task_stack_write": sum(r.get("write_s", 0.0) for r in images)})
    n = len(inp.capture)
    array = stack.array(n)
    return replace(inp, stack=_capture_stack(inp.capture, chunk, array), array=array, capture=None,
                   max_m=max(float(r["max_m"]) for r in images), release=functools.partial(stack.release, n), released=stack.released(),
                   sample=functools.partial(stack.sample, n))


def luminance_scale(client_future, inp: FitInput, phases: Phases) -> float:
    """The global luminance scale: from the ingest record; else image by image (row-mapped TIFFs,
    each read once in bands of rows); with near lights from the falloff-corrected blocks, as the
    fit corrects them.

    While the local cluster is still starting, this process reads the images itself (its own set-up
    is done by then and the workers' server is still importing on the other core); the workers take
    the images left once they are up (the maximum is exact in any order)."""
    near = inp.near
    if inp.max_m is not None and near is None:
        return float(inp.max_m)  # no pass over the data
    phases.report("scale", 0.0, "luminance scale")
    if near is None and inp.row_mapped:

        n = len(inp.capture)
        top, k = 0.0, 0
        while k < n and not client_future.done():
            top = max(top, image_max_mean(inp.capture, k, compiled=False))  # numba is not loaded here
            k += 1
            phases.report("scale", 0.5 * k / n, f"image {k}/{n}")
        client = client_future.result()
        futures = client.map(image_max_mean, [inp.capture] * (n - k), range(k, n), pure=False)
        for k, fut in enumerate(as_completed(futures, loop=client.loop), k + 1):
            top = max(top, float(fut.result()))
            phases.report("scale", 0.5 * k / n, f"image {k}/{n}")
        return top
    client = client_future.result()
    return float(client.compute(blockwise.block_max_luminance(inp.stack, near=near).max()).result())
