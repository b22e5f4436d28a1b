"""Ingest a capture set into a chunked, compressed zarr v3 array, resumably.

Layout of an ingested store (a zarr v3 group)::

    stack     (light, y, x, channel)  input dtype, chunks (N, c, c, C): the whole light axis in
              every chunk, so one chunk is everything a spatial block of the fit needs.
    attrs     "tessera_ingest": source, fingerprint, lights, names, meta, codec, chunk and the
              per-band completion record {band: {"crc32", "max_m"}} (max_m: the band's largest
              mean-channel value, so the fit's luminance scale needs no pass over the data);
              "complete": true at the end.

The ingest reads one image at a time (only the rows of the current band: a TIFF strip/memory map
read, not the whole image) and writes one band of chunks (all the chunks of ``c`` rows) at a time,
so memory is one band: ``N * c * W * C`` samples. It writes under ``OUT.partial`` and renames to
``OUT`` at the end. An interrupted ingest resumes: a band counts as done only if it is in the
record *and* its data read back from the store has the recorded CRC-32 (``verify=True``); the
record is only accepted if the source files (names, sizes, modification times), the lights and the
options are the ones it was made from.

The same region reader (:class:`CaptureStack`) also serves the fit directly from the TIFFs, as a
lazy array for :func:`dask.array.from_array`.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import mmap
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from pipeline.errors import CaptureError, FormatError, ParameterError, Problem
from pipeline.io.capture import CaptureSet, open_capture
from pipeline.io.checksum import crc32
from pipeline.io.images import TIFF_SUFFIXES, ImageReadError, read_image
from workers.progress import ProgressCallback

logger = logging.getLogger(__name__)

__all__ = ["CaptureStack", "IngestInfo", "ingest", "open_ingested", "is_ingested", "max_luminance", "CODECS"]

INGEST_FORMAT = "tessera-ingest/1"
CODECS = ("lz4", "zstd", "none")
DEFAULT_CHUNK = 512


# --------------------------------------------------------------------------------------------
# reading regions of the capture's images


class CaptureStack:
    """The capture set as a lazy ``(light, row, col, channel)`` array that reads only regions.

    Picklable (it holds paths, not open files), so dask workers can read their own blocks:
    ``dask.array.from_array(CaptureStack(cs), chunks=..., asarray=False)``.

    Uncompressed TIFFs map just the region's rows of the file (their layout parsed once per file
    and process), compressed TIFFs decode only the strips/tiles that intersect the region
    (through tifffile's zarr view); other formats are decoded whole and cropped (cheap only for
    small images).
    """

    def __init__(self, capture: CaptureSet):
        self.files = [str(f) for f in capture.files]
        self.shape = (len(capture), capture.height, capture.width, capture.channels)
        self.dtype = np.dtype(capture.dtype)
        self.ndim = 4
        self.raw = capture.raw
        self._mtimes = [os.stat(f).st_mtime_ns for f in self.files]

    def __len__(self) -> int:
        return self.shape[0]

    def __dask_tokenize__(self):
        return ("CaptureStack", self.files, self.shape, self.dtype.str, self._mtimes)

    def read_region(self, i: int, rows: slice, cols: slice, out: np.ndarray | None = None) -> np.ndarray:
        """Rows ``rows`` and columns ``cols`` of image ``i`` as ``(row, col, channel)`` (into
        ``out`` if given)."""
        path = self.files[i]
        c = self.shape[3]
        try:
            if Path(path).suffix.lower() in TIFF_SUFFIXES:
                strip = _tiff_strip(path)
                r = range(*rows.indices(self.shape[1]))
                if strip is not None and r.step == 1:
                    if out is None:
                        out = np.empty((len(r), len(range(*cols.indices(self.shape[2]))), c), dtype=self.dtype)
                    _with_rows(path, strip, r, lambda v: out.__setitem__(Ellipsis, v[:, cols, :c]))
                    return out
                region = _tiff_region(path, rows, cols, c)
                if region is not None:
                    return _into(out, region)
            return _into(out, read_image(path, raw=self.raw)[rows, cols])
        except ImageReadError as exc:
            raise CaptureError(Problem(path, f"{exc}; replace or re-export it")) from None
        except (OSError, ValueError) as exc:
            raise CaptureError(Problem(path, f"cannot read the image ({exc}); replace or re-export it")) from None

    def max_mean(self, i: int, band: int = 256, *, compiled: bool = True) -> float:
        """Largest mean-over-channels value of image ``i`` (:func:`max_luminance` of it), read
        once, in bands of ``band`` rows (TIFFs: straight from the file's memory map or strips);
        ``compiled=False``: summed by numpy, not numba (same value)."""
        path = self.files[i]
        c, h = self.shape[3], self.shape[1]
        try:
            if Path(path).suffix.lower() in TIFF_SUFFIXES:
                strip = _tiff_strip(path)
                if strip is not None:
                    return max((_with_rows(path, strip, range(r, min(r + band, h)),
                                           lambda v: max_luminance(v[None, :, :, :c], compiled=compiled))
                                for r in range(0, h, band)), default=0.0)
                with _tiff_array(path) as arr:
                    if arr is not None:
                        return max((max_luminance(_as_hwc(np.asarray(arr[r : r + band]), c)[None], compiled=compiled)
                                    for r in range(0, h, band)), default=0.0)
            img = read_image(path, raw=self.raw)
        except ImageReadError as exc:
            raise CaptureError(Problem(path, f"{exc}; replace or re-export it")) from None
        except (OSError, ValueError) as exc:
            raise CaptureError(Problem(path, f"cannot read the image ({exc}); replace or re-export it")) from None
        return max((max_luminance(img[None, r : r + band], compiled=compiled) for r in range(0, h, band)),
                   default=0.0)

    def __getitem__(self, key) -> np.ndarray:
        key = key if isinstance(key, tuple) else (key,)
        key = key + (slice(None),) * (4 - len(key))
        lsel, rows, cols, chans = key
        lights = range(self.shape[0])[lsel] if isinstance(lsel, slice) else np.atleast_1d(lsel)
        rows = _as_slice(rows, self.shape[1])
        cols = _as_slice(cols, self.shape[2])
        h = len(range(*rows.indices(self.shape[1])))
        w = len(range(*cols.indices(self.shape[2])))
        out = np.empty((len(lights), h, w, self.shape[3]), dtype=self.dtype)
        for k, i in enumerate(lights):
            self.read_region(int(i), rows, cols, out=out[k])
        out = out[:, :, :, chans]
        return out[0] if np.isscalar(lsel) or isinstance(lsel, (int, np.integer)) else out


def _into(out: np.ndarray | None, region: np.ndarray) -> np.ndarray:
    if out is None:
        return region
    out[...] = region
    return out


def _as_slice(s, n: int) -> slice:
    if isinstance(s, slice):
        return s
    raise TypeError(f"CaptureStack supports slices over rows and columns only, got {s!r}")


@dataclass(frozen=True)
class _Strip:
    """Where an uncompressed TIFF stores its first page contiguously: ``shape`` (row, col,
    sample) of ``dtype`` (the file's byte order) from byte ``offset``."""

    offset: int
    shape: tuple[int, int, int]
    dtype: np.dtype

    @property
    def row_bytes(self) -> int:
        return self.shape[1] * self.shape[2] * self.dtype.itemsize


def _tiff_strip(path: str) -> _Strip | None:
    """The contiguous layout of a TIFF's first page, or None (compressed, tiled in pieces,
    separate planes...). Parsed once per file version in each process: a block reads 48 images,
    and parsing each file for every block cost as much as the reading (tifffile's own memory map
    of the whole file per region: 0.065 s per 512^2 x 48 block; a map of the rows: 0.040 s)."""
    st = os.stat(path)
    return _tiff_strip_cached(path, st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=4096)
def _tiff_strip_cached(path: str, mtime_ns: int, size: int) -> _Strip | None:
    import tifffile

    with tifffile.TiffFile(path) as tf:
        page = tf.pages[0]
        if not page.is_memmappable:
            return None
        planes, depth, length, width, samples = page.shaped
        if planes != 1 or depth != 1:
            return None
        dtype = np.dtype(tf.byteorder + page.dtype.char)
        strip = _Strip(int(page.dataoffsets[0]), (int(length), int(width), int(samples)), dtype)
    if strip.offset + strip.shape[0] * strip.row_bytes > size:
        return None  # truncated: the general path reports it
    return strip


def _with_rows(path: str, strip: _Strip, rows: range, fn):
    """``fn(view)`` on rows ``rows`` (step 1) of the image, a read-only ``(row, col, sample)`` view
    of just those rows of the file mapped into memory; the view must not outlive the call."""
    if len(rows) == 0:
        return fn(np.empty((0,) + strip.shape[1:], dtype=strip.dtype))
    start = strip.offset + rows.start * strip.row_bytes
    length = len(rows) * strip.row_bytes
    base = start - start % mmap.ALLOCATIONGRANULARITY
    with open(path, "rb") as fh:
        m = mmap.mmap(fh.fileno(), length + start - base, access=mmap.ACCESS_READ, offset=base)
    try:
        return fn(np.frombuffer(m, strip.dtype, count=length // strip.dtype.itemsize,
                                offset=start - base).reshape((len(rows),) + strip.shape[1:]))
    finally:
        try:
            m.close()
        except BufferError:  # a view kept by an exception's traceback: freed with it
            pass


@contextlib.contextmanager
def _tiff_array(path: str):
    """The first page of a TIFF as an array-like view (memory map, or tifffile's zarr view that
    decodes only the strips/tiles a slice touches); None for separate colour planes."""
    import tifffile

    with tifffile.TiffFile(path) as tf:
        page = tf.pages[0]
        if page.planarconfig != 1 and len(page.shape) == 3:  # separate planes: not worth a fast path
            yield None
        elif page.is_memmappable:
            yield tf.asarray(out="memmap")  # a read-only view of the file, no decode
        else:
            yield zarr.open(page.aszarr(), mode="r")


def _as_hwc(region: np.ndarray, channels: int) -> np.ndarray:
    if region.ndim == 2:
        region = region[:, :, None]
    if region.shape[2] != channels:  # alpha or grey+alpha: as images.read_image does
        region = region[:, :, :channels]
    return region


def _tiff_region(path: str, rows: slice, cols: slice, channels: int) -> np.ndarray | None:
    with _tiff_array(path) as arr:
        if arr is None:
            return None
        region = np.asarray(arr[rows, cols])
    return np.ascontiguousarray(_as_hwc(region, channels))


# --------------------------------------------------------------------------------------------
# luminance helpers shared with the fit's first pass


def max_luminance(block: np.ndarray, *, compiled: bool = True) -> float:
    """Largest mean-over-channels value of a ``(light, row, col, channel)`` block.

    The same number :func:`pipeline.luminance.global_scale` gives (exactly, for 8/16-bit input).
    Gains (``light_gains``) are not applied: the fit works on the values as stored, as
    :func:`pipeline.fit.fit_stack` does (``tessera calibrate apply`` corrects the images).
    """
    from pipeline.blockwise import _block_max

    return float(_block_max(block, near=None, image_shape=block.shape[1:3], compiled=compiled)[0, 0])


# --------------------------------------------------------------------------------------------
# the ingested store


@dataclass(frozen=True)
class IngestInfo:
    """An ingested store opened for reading."""

    path: Path
    array: zarr.Array
    attrs: dict

    @property
    def lights(self) -> np.ndarray:
        return np.asarray(self.attrs["lights"], dtype=np.float64)

    @property
    def max_m(self) -> float:
        """Largest mean channel value over all pixels and lights, from the record."""
        return max(float(b["max_m"]) for b in self.attrs["bands"].values())


def is_ingested(path: str | Path) -> bool:
    """Whether ``path`` is a (complete) ingested store rather than a capture folder."""
    p = Path(path)
    return (p / "zarr.json").exists() and _read_group_attrs(p).get("tessera_ingest", {}).get("complete", False)


def _read_group_attrs(path: Path) -> dict:
    try:
        return json.loads((path / "zarr.json").read_text()).get("attributes", {})
    except (OSError, ValueError):
        return {}


def open_ingested(path: str | Path) -> IngestInfo:
    """Open an ingested store; raises :class:`FormatError` if it is not a complete one."""
    path = Path(path)
    attrs = _read_group_attrs(path).get("tessera_ingest")
    if not attrs or attrs.get("format") != INGEST_FORMAT:
        raise FormatError(f"{path}: not an ingested capture (run `tessera ingest CAPTURE --out {path}`)")
    if not attrs.get("complete"):
        raise FormatError(f"{path}: the ingest is incomplete; run `tessera ingest` again to finish it")
    group = zarr.open_group(str(path), mode="r")
    return IngestInfo(path=path, array=group["stack"], attrs=attrs)


def _fingerprint(cs: CaptureSet) -> list:
    out = []
    for name, f in zip(cs.names, cs.files):
        st = os.stat(f)
        out.append([name, int(st.st_size), int(st.st_mtime_ns)])
    return out


def _codecs(codec: str, clevel: int | None, itemsize: int) -> list:
    from zarr.codecs import BloscCodec, BloscShuffle

    if codec == "none":
        return []
    if codec not in CODECS:
        raise ParameterError(f"--codec {codec!r}: choose one of {', '.join(CODECS)}")
    level = clevel if clevel is not None else (1 if codec == "zstd" else 5)
    return [BloscCodec(cname=codec, clevel=level, shuffle=BloscShuffle.shuffle, typesize=itemsize)]


def ingest(
    capture: str | Path,
    out: str | Path,
    *,
    chunk: int = DEFAULT_CHUNK,
    codec: str = "lz4",
    clevel: int | None = None,
    shard: bool = False,
    verify: bool = True,
    overwrite: bool = False,
    progress: ProgressCallback | None = None,
    stop_after_bands: int | None = None,
) -> Path:
    """Write a capture set into a zarr v3 store chunked over space with the whole light axis.

    Parameters
    ----------
    capture : str or Path
        The capture folder (images, one ``.lp``, optional ``capture.json``).
    out : str or Path
        The store to write (a folder). Written under ``OUT.partial``, renamed at the end.
    chunk : int
        Spatial chunk size (pixels); chunks are ``(N, chunk, chunk, C)``.
    codec : {"lz4", "zstd", "none"}
        Blosc compressor with byte shuffle, or no compression.
    clevel : int, optional
        Compression level (default 5 for lz4, 1 for zstd).
    shard : bool
        Store each band (``chunk`` rows, all columns) as one shard of ``chunk x chunk`` inner
        chunks: one file per band instead of one per chunk.
    verify : bool
        On resume, read back each band recorded as done and check its CRC-32.
    overwrite : bool
        Replace an existing ``OUT``.
    progress : callable, optional
        ``progress(fraction, step)``.
    stop_after_bands : int, optional
        Stop (leaving the partial store) after writing this many bands: for tests of resuming.

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    CaptureError
        The capture set is invalid or an image cannot be read.
    ParameterError
        Bad option, or ``out`` exists and ``overwrite`` is false.
    """
    out = Path(out)
    if chunk < 1:
        raise ParameterError(f"--chunk {chunk}: must be a positive number of pixels (e.g. 512)")
    if out.exists() and not overwrite:
        raise ParameterError(f"{out} exists; choose another --out or pass --overwrite")
    cs = open_capture(capture, decode=False)
    n, h, w, c = len(cs), cs.height, cs.width, cs.channels
    dtype = np.dtype(cs.dtype)
    codecs = _codecs(codec, clevel, dtype.itemsize)
    nbands = -(-h // chunk)
    params = {"chunk": int(chunk), "codec": codec, "clevel": clevel, "shard": bool(shard)}
    identity = {
        "format": INGEST_FORMAT,
        "source": str(Path(capture).resolve()),
        "fingerprint": _fingerprint(cs),
        "lights": cs.lights.tolist(),
        "names": list(cs.names),
        "meta": json.loads(cs.meta.model_dump_json()),
        "encoding": cs.encoding,
        "bit_depth": cs.bit_depth,
        "shape": [n, h, w, c],
        "dtype": dtype.name,
        "params": params,
    }
    partial = out.with_name(out.name + ".partial")
    group, done = _open_partial(partial, identity, verify=verify)
    if group is None:
        if partial.exists():
            shutil.rmtree(partial)
        group = zarr.open_group(str(partial), mode="w", zarr_format=3)
        cy, cx = min(chunk, h), min(chunk, w)
        kwargs: dict[str, Any] = {"chunks": (n, cy, cx, c)}
        if shard:
            kwargs = {"shards": (n, cy, -(-w // cx) * cx, c), "chunks": (n, cy, cx, c)}
        group.create_array("stack", shape=(n, h, w, c), dtype=dtype, fill_value=0,
                           compressors=codecs, dimension_names=("light", "y", "x", "channel"), **kwargs)
        group.attrs["tessera_ingest"] = {**identity, "bands": {}, "complete": False}
        done = {}
    arr = group["stack"].with_config({"write_empty_chunks": True})  # no scan for all-fill chunks first
    reader = CaptureStack(cs)
    record = dict(done)
    if done:
        logger.info("resuming ingest into %s: %d of %d bands already written and verified", partial,
                    len(done), nbands)
    written = 0
    t0 = time.perf_counter()
    for b in range(nbands):
        if str(b) in record:
            continue
        if stop_after_bands is not None and written >= stop_after_bands:
            logger.info("stopping after %d bands as asked; run again to resume", written)
            return out
        y0, y1 = b * chunk, min(h, (b + 1) * chunk)
        band = np.empty((n, y1 - y0, w, c), dtype=dtype)
        for i in range(n):  # one image at a time, only the rows of this band
            reader.read_region(i, slice(y0, y1), slice(0, w), out=band[i])  # decoded into the band
        arr[:, y0:y1] = band
        record[str(b)] = {"crc32": crc32(band), "max_m": max_luminance(band)}
        del band
        meta = dict(group.attrs["tessera_ingest"])
        meta["bands"] = record
        group.attrs["tessera_ingest"] = meta  # the record is written only after the band's data
        written += 1
        if progress is not None:
            progress(len(record) / nbands, f"ingest band {b + 1}/{nbands}")
    meta = dict(group.attrs["tessera_ingest"])
    meta["complete"] = True
    group.attrs["tessera_ingest"] = meta
    if out.exists():
        shutil.rmtree(out)
    partial.rename(out)
    logger.info("ingested %s -> %s (%d bands written now, %.1f s)", capture, out, written, time.perf_counter() - t0)
    return out


def _open_partial(partial: Path, identity: dict, *, verify: bool):
    """Open a partial ingest if it was made from the same inputs; return (group, verified bands)."""
    if not partial.exists():
        return None, {}
    attrs = _read_group_attrs(partial).get("tessera_ingest")
    if not attrs:
        logger.warning("%s holds no ingest record; starting again", partial)
        return None, {}
    same = {k: attrs.get(k) for k in identity} == json.loads(json.dumps(identity))
    if not same:
        logger.warning("%s was made from other inputs or options; starting again", partial)
        return None, {}
    try:
        group = zarr.open_group(str(partial), mode="r+")
        arr = group["stack"]
    except Exception as exc:  # a broken store: start again rather than trust it
        logger.warning("%s cannot be opened (%s); starting again", partial, exc)
        return None, {}
    chunk = identity["params"]["chunk"]
    h = identity["shape"][1]
    verified = {}
    for key, rec in attrs.get("bands", {}).items():
        b = int(key)
        if verify:
            y0, y1 = b * chunk, min(h, (b + 1) * chunk)
            try:
                data = arr[:, y0:y1]
            except Exception as exc:
                logger.warning("band %d of %s cannot be read back (%s); rewriting it", b, partial, exc)
                continue
            if crc32(data) != rec["crc32"]:
                logger.warning("band %d of %s does not match its record; rewriting it", b, partial)
                continue
        verified[key] = rec
    return group, verified
