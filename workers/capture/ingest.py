"""Ingest a capture set into a chunked zarr v3 stack, image by image on the dask workers, resumably.

Layout of an ingested store (a zarr v3 group)::

    stack     (light, y, x, channel)  input dtype, chunks (1, c, c, C): one image per chunk row,
              so each image is written by one task; a fit block (the whole light axis) reads its
              ``N`` chunks. With ``shard=True`` each image is one shard (one file).
    attrs     "tessera_ingest": source, fingerprint, lights, names, meta, codec, chunk and the
              per-image record {image: {"crc32", "max_m"}} (max_m: the image's largest
              mean-channel value, so the fit's luminance scale needs no pass over the data);
              "complete": true at the end.

Each image is decoded exactly once (:meth:`pipeline.io.capture.CaptureSet.read`), by a task on
a worker, which writes it and returns its CRC-32 and largest mean-channel value from the same
decoded array: one image per task into a store (memory: one decoded image per worker), several
into the fit's scratch stack (:class:`TileStack`), each written while the next is decoded
(memory: two decoded images per worker). The store is written under
``OUT.partial`` and renamed to ``OUT`` at the end. An interrupted ingest resumes: an image counts
as done only if it is in the record *and* its data read back from the store has the recorded
CRC-32 (``verify=True``); the record is only accepted if the source files (names, sizes,
modification times), the lights and the options are the ones it was made from.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from distributed import as_completed
from zarr.codecs import BloscCodec, BloscShuffle

from pipeline.errors import FormatError, ParameterError
from pipeline.io.capture import CaptureSet, open_capture
from pipeline.io.checksum import crc32
from pipeline.io.raw import DEFAULT_DEMOSAIC
from pipeline.io.tiles import TiledStack, TileGrid, read_tiled, release_tile, write_tiles
from workers.capture.tasks import ingest_images, task_images
from workers.runtime.cluster import client_for
from workers.runtime.progress import ProgressCallback

logger = logging.getLogger(__name__)

__all__ = ["IngestInfo", "ingest", "ingest_capture", "open_ingested", "is_ingested", "ZarrStack", "TileStack",
           "CODECS", "SAMPLE_PIXELS", "sample_step"]

INGEST_FORMAT = "tessera-ingest/2"
CODECS = ("lz4", "zstd", "none")
DEFAULT_CHUNK = 512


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
        return max(float(b["max_m"]) for b in self.attrs["images"].values())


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


def _codecs(codec: str, clevel: int | None, itemsize: int) -> list:
    if codec == "none":
        return []
    if codec not in CODECS:
        raise ParameterError(f"--codec {codec!r}: choose one of {', '.join(CODECS)}")
    level = clevel if clevel is not None else (1 if codec == "zstd" else 5)
    return [BloscCodec(cname=codec, clevel=level, shuffle=BloscShuffle.shuffle, typesize=itemsize)]


def identity_of(cs: CaptureSet, capture: str | Path, params: dict) -> dict:
    """What an ingest is made from: a partial store is resumed only if it matches."""
    return json.loads(json.dumps({
        "format": INGEST_FORMAT,
        "source": str(Path(capture).resolve()),
        "fingerprint": cs.fingerprint(),
        "raw": cs.development,
        "lights": cs.lights.tolist(),
        "names": list(cs.names),
        "meta": json.loads(cs.meta.model_dump_json()),
        "encoding": cs.encoding,
        "bit_depth": cs.bit_depth,
        "shape": [len(cs), cs.height, cs.width, cs.channels],
        "dtype": np.dtype(cs.dtype).name,
        "params": params,
    }))


# --------------------------------------------------------------------------------------------
# the two layouts an image-major ingest writes


class ZarrStack:
    """The ingested store: a zarr v3 group with the array ``stack`` and the record in its attrs."""

    def __init__(self, path: Path):
        self.path = Path(path)

    def create(self, cs: CaptureSet, identity: dict, *, chunk: int, codec: str, clevel: int | None,
               shard: bool) -> None:
        n, h, w, c = len(cs), cs.height, cs.width, cs.channels
        group = zarr.open_group(str(self.path), mode="w", zarr_format=3)
        cy, cx = min(chunk, h), min(chunk, w)
        kwargs: dict[str, Any] = {"chunks": (1, cy, cx, c)}
        if shard:
            kwargs["shards"] = (1, -(-h // cy) * cy, -(-w // cx) * cx, c)
        group.create_array("stack", shape=(n, h, w, c), dtype=cs.dtype, fill_value=0,
                           compressors=_codecs(codec, clevel, cs.dtype.itemsize),
                           dimension_names=("light", "y", "x", "channel"), **kwargs)
        self.save({**identity, "images": {}, "complete": False})

    def record(self) -> dict | None:
        return _read_group_attrs(self.path).get("tessera_ingest")

    def save(self, record: dict) -> None:
        zarr.open_group(str(self.path), mode="r+").attrs["tessera_ingest"] = record

    def write(self, i: int, img: np.ndarray) -> None:
        arr = zarr.open_array(str(self.path), path="stack", mode="r+").with_config({"write_empty_chunks": True})
        arr[i] = img  # every chunk is written: no scan for all-fill-value chunks first

    def read(self, i: int) -> np.ndarray:
        return zarr.open_array(str(self.path), path="stack", mode="r")[i]


#: Pixels of the sample a learnt basis is learnt from (at most: a strided sample of the image).
SAMPLE_PIXELS = 20000


def sample_step(height: int, width: int, pixels: int = SAMPLE_PIXELS) -> int:
    """The stride of the learnt basis's sample of an image: every ``step``-th row and column
    keeps at most about ``pixels`` pixels."""
    return max(1, int(np.ceil(np.sqrt(height * width / pixels))))


class TileStack:
    """The fit's scratch stack: each decoded image as one file of the fit's ``chunk x chunk``
    blocks (``NNNNN.tiles``, :mod:`pipeline.io.tiles`), written and read around the page cache,
    its strided sample for a learnt basis (``NNNNN.sample.npy``), and the record in
    ``ingest.json`` (with the tile grid). A block of the fit reads one tile per
    image: :meth:`array`. Once the fit has written a block it releases the block's tiles
    (:meth:`release`), each noted in ``released/`` before its bytes are freed."""

    RECORD = "ingest.json"
    RELEASED = "released"

    def __init__(self, path: Path, grid: TileGrid):
        self.path = Path(path)
        self.grid = grid

    @classmethod
    def of(cls, path: Path, cs: CaptureSet, chunk: int) -> TileStack:
        return cls(path, TileGrid.of((cs.height, cs.width, cs.channels), cs.dtype, chunk))

    def create(self, cs: CaptureSet, identity: dict, **_) -> None:
        self.path.mkdir(parents=True)
        self.save({**identity, "images": {}, "complete": False})

    def record(self) -> dict | None:
        try:
            return json.loads((self.path / self.RECORD).read_text())
        except (OSError, ValueError):
            return None

    def save(self, record: dict) -> None:
        tmp = self.path / (self.RECORD + ".tmp")
        tmp.write_text(json.dumps(record))
        tmp.replace(self.path / self.RECORD)

    def file(self, i: int) -> Path:
        return self.path / f"{i:05d}.tiles"

    def write(self, i: int, img: np.ndarray) -> None:
        """Write image ``i``'s tiles, and its strided sample (:meth:`sample`) from the same array."""
        step = sample_step(self.grid.height, self.grid.width)
        tmp = self.path / f".{i:05d}.sample.npy"
        np.save(tmp, np.ascontiguousarray(img[::step, ::step]))
        tmp.replace(self.path / f"{i:05d}.sample.npy")
        tmp = self.path / f".{i:05d}.tiles.tmp"
        write_tiles(tmp, img, self.grid.chunk)
        tmp.replace(self.file(i))

    def sample(self, n: int) -> np.ndarray | None:
        """``stack[:, ::step, ::step]`` of the ``n`` images (``step`` :func:`sample_step`), as written
        with their tiles; None when a file is missing (a stack from an older tessera)."""
        try:
            return np.stack([np.load(self.path / f"{i:05d}.sample.npy") for i in range(n)])
        except (OSError, ValueError):
            return None

    def read(self, i: int) -> np.ndarray:
        return read_tiled(self.file(i), self.grid)

    def array(self, n: int) -> TiledStack:
        """The stack of the ``n`` images in this stack's files, for :func:`dask.array.from_array`."""
        return TiledStack([self.file(i) for i in range(n)], self.grid)

    def release(self, n: int, ij: tuple[int, int]) -> None:
        """Free block ``ij``'s tile of the ``n`` images (the fit has written the block)."""
        (self.path / self.RELEASED).mkdir(exist_ok=True)
        (self.path / self.RELEASED / f"{ij[0]}_{ij[1]}").touch()  # noted first: a block half-freed is freed
        release_tile([self.file(i) for i in range(n)], self.grid, *ij)

    def released(self) -> frozenset[tuple[int, int]]:
        """The blocks whose tiles have been released."""
        try:
            names = os.listdir(self.path / self.RELEASED)
        except OSError:
            return frozenset()
        return frozenset(tuple(int(v) for v in name.split("_")) for name in names)


def _verify_image(store, i: int, crc: int) -> bool:
    try:
        return crc32(np.ascontiguousarray(store.read(i))) == crc
    except Exception:  # a damaged file: the image is written again
        return False


# --------------------------------------------------------------------------------------------
# the run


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
    scheduler: str | None = None,
    progress: ProgressCallback | None = None,
    stop_after_images: int | None = None,
    demosaic: str = DEFAULT_DEMOSAIC,
) -> Path:
    """Write a capture set into a zarr v3 stack, one task per image on the dask workers.

    Parameters
    ----------
    capture : str or Path
        The capture folder (images, one ``.lp``, optional ``capture.json``).
    out : str or Path
        The store to write (a folder). Written under ``OUT.partial``, renamed at the end.
    chunk : int
        Spatial chunk size (pixels); chunks are ``(1, chunk, chunk, C)``.
    codec : {"lz4", "zstd", "none"}
        Blosc compressor with byte shuffle, or no compression.
    clevel : int, optional
        Compression level (default 5 for lz4, 1 for zstd).
    shard : bool
        Store each image as one shard of ``chunk x chunk`` inner chunks: one file per image
        instead of one per chunk.
    verify : bool
        On resume, read back each image recorded as done and check its CRC-32.
    overwrite : bool
        Replace an existing ``OUT``.
    scheduler : str, optional
        Address of a dask scheduler; ``None`` starts a local cluster (one worker per core).
    progress : callable, optional
        ``progress(fraction, step)``.
    stop_after_images : int, optional
        Stop (leaving the partial store) once this many images are written: for tests of resuming.
    demosaic : str
        How raw files are demosaiced (:data:`pipeline.io.raw.DEMOSAICS`).

    Returns
    -------
    Path
        ``out``, the ingested stack (a zarr v3 group).

    Raises
    ------
    CaptureError
        The capture set is invalid or an image cannot be read.
    ParameterError
        Bad option, or ``out`` exists and ``overwrite`` is false.
    """

    out = Path(out)
    if out.exists() and not overwrite:
        raise ParameterError(f"{out} exists; choose another --out or pass --overwrite")
    cs = open_capture(capture, decode=False, demosaic=demosaic)
    _codecs(codec, clevel, 1)  # refuse a bad codec before the cluster starts
    if chunk < 1:
        raise ParameterError(f"--chunk {chunk}: must be a positive number of pixels (e.g. 512)")
    with client_for(scheduler) as client:
        return ingest_capture(cs, capture, out, client, chunk=chunk, codec=codec, clevel=clevel, shard=shard,
                              verify=verify, progress=progress, stop_after_images=stop_after_images)


def ingest_capture(cs: CaptureSet, capture: str | Path, out: Path, client, *, chunk: int = DEFAULT_CHUNK,
                   codec: str = "lz4", clevel: int | None = None, shard: bool = False, layout: str = "zarr",
                   verify: bool = True, progress: ProgressCallback | None = None,
                   stop_after_images: int | None = None) -> Path:
    """:func:`ingest` of an opened capture set on a connected ``client``; ``out`` is replaced.

    ``layout="tiles"`` writes the fit's scratch stack (:class:`TileStack`) instead of the zarr store.
    """

    if chunk < 1:
        raise ParameterError(f"--chunk {chunk}: must be a positive number of pixels (e.g. 512)")
    n = len(cs)
    params = {"chunk": int(chunk), "codec": codec, "clevel": clevel, "shard": bool(shard), "layout": layout}
    identity = identity_of(cs, capture, params)
    partial = out.with_name(out.name + ".partial")
    store = TileStack.of(partial, cs, chunk) if layout == "tiles" else ZarrStack(partial)
    record = _resumable(store, identity, client, verify=verify)
    if record is None:
        if partial.exists():
            shutil.rmtree(partial)
        store.create(cs, identity, chunk=chunk, codec=codec, clevel=clevel, shard=shard)
        record = {}
    if record:
        logger.info("resuming ingest into %s: %d of %d images already written and verified", partial, len(record), n)
    todo = [i for i in range(n) if str(i) not in record]
    t0 = time.perf_counter()
    groups = task_images(todo, layout)
    futures = client.map(ingest_images, [cs] * len(groups), groups, [store] * len(groups), pure=False)
    written = 0
    try:
        for fut in as_completed(futures, loop=client.loop):
            recs = fut.result()
            if stop_after_images is not None:
                recs = recs[:max(0, stop_after_images - written)]
            for rec in recs:
                record[str(rec.pop("i"))] = rec
            store.save({**identity, "images": record, "complete": False})  # once per task, after its images' data
            for k in range(len(record) - len(recs), len(record)):
                written += 1
                if progress is not None:
                    progress((k + 1) / n, f"ingest image {k + 1}/{n}")
            if stop_after_images is not None and written >= stop_after_images and len(record) < n:
                logger.info("stopping after %d images as asked; run again to resume", written)
                return out
    finally:
        client.cancel(futures)
    store.save({**identity, "images": record, "complete": True})
    if out.exists():
        shutil.rmtree(out)
    partial.rename(out)
    logger.info("ingested %s -> %s (%d images written now, %.1f s)", capture, out, written, time.perf_counter() - t0)
    return out


def _resumable(store, identity: dict, client, *, verify: bool) -> dict | None:
    """The verified images of a partial ingest made from the same inputs, or None (start again)."""
    if not store.path.exists():
        return None
    attrs = store.record()
    if not attrs:
        logger.warning("%s holds no ingest record; starting again", store.path)
        return None
    if {k: attrs.get(k) for k in identity} != identity:
        logger.warning("%s was made from other inputs or options; starting again", store.path)
        return None
    recorded = attrs.get("images", {})
    keys = sorted(recorded, key=int)
    if verify and keys:
        ok = client.gather(client.map(_verify_image, [store] * len(keys), [int(k) for k in keys],
                                      [recorded[k]["crc32"] for k in keys], pure=False))
    else:
        ok = [True] * len(keys)
    verified = {}
    for key, good in zip(keys, ok):
        if good:
            verified[key] = recorded[key]
        else:
            logger.warning("image %s of %s does not match its record; writing it again", key, store.path)
    return verified
