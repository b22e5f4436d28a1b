"""The stitch tasks' access to the store: zarr groups through a byte-counting store, and the windows
of many arrays read (or the chunks of many arrays written) in one round trip to zarr's event loop.

A stitch task reads a few windows of every layer of each tile it needs. Read one by one, each
window is a trip to zarr's I/O thread and back, and each array opened parses its metadata again;
:func:`read_windows` gathers them all into one coroutine (the reads run concurrently, which on S3
also overlaps their latencies) and keeps the parsed metadata of the arrays of a tile's version
(``token``: tiles do not change under a token) in a cache of the process. :func:`write_regions`
does the same for a chunk's layers.

A tile or mosaic is named by a URL (``s3://...``; a local path or ``file://`` for a folder every
worker sees) with the store's fsspec options; every zarr read and write goes through a
:class:`CountingStore`, which counts the bytes and records the CRC-32 of what it writes.
"""

from __future__ import annotations

import asyncio
import json
import threading
import zlib
from collections import OrderedDict
from collections.abc import Sequence

import cv2
import numpy as np
import zarr
from zarr.abc.store import ByteRequest
from zarr.core.array import AsyncArray
from zarr.codecs import BloscCodec, BytesCodec
from zarr.core.buffer import Buffer, BufferPrototype, default_buffer_prototype
from zarr.core.sync import sync
from zarr.storage import FsspecStore, LocalStore, StorePath, WrapperStore

from workers.store.worker import current_worker

__all__ = ["CountingStore", "open_group", "url_fs", "on_worker", "read_windows", "write_regions"]

_META_CACHE: OrderedDict[tuple[str, str], object] = OrderedDict()
_META_LOCK = threading.Lock()
#: metadata documents (and parsed array metadata) kept per process
_META_SIZE = 4096


def _cached(key: tuple[str, str]):
    with _META_LOCK:
        return _META_CACHE.get(key)


def _cache(key: tuple[str, str], value) -> None:
    with _META_LOCK:
        _META_CACHE[key] = value
        while len(_META_CACHE) > _META_SIZE:
            _META_CACHE.popitem(last=False)


class CountingStore(WrapperStore):
    """A zarr store that counts the bytes read and written through it and records the CRC-32 of
    every object written; read-only stores serve ``zarr.json`` documents from a per-process cache."""

    def __init__(self, store, *, name: str = "", cache_meta: bool = False) -> None:
        super().__init__(store)
        self.name, self.cache_meta = name, cache_meta
        self.read = 0
        self.written = 0
        self.crcs: dict[str, int] = {}

    def _with_store(self, store):
        return type(self)(store, name=self.name, cache_meta=self.cache_meta)

    async def get(self, key: str, prototype: BufferPrototype, byte_range: ByteRequest | None = None) -> Buffer | None:
        cached = self.cache_meta and byte_range is None and key.endswith("zarr.json")
        if cached:
            hit = _cached((self.name, key))
            if hit is not None:
                return prototype.buffer.from_bytes(hit)
        buf = await self._store.get(key, prototype, byte_range)
        if buf is not None:
            self.read += len(buf)
            if cached:
                _cache((self.name, key), buf.to_bytes())
        return buf

    async def set(self, key: str, value: Buffer) -> None:
        raw = value.to_bytes()
        self.written += len(raw)
        self.crcs[key] = zlib.crc32(raw)
        await self._store.set(key, value)


def on_worker() -> None:
    """On a dask worker, OpenCV keeps to the task's thread: the worker's threads are its share of the cores."""
    if current_worker() is not None and cv2.getNumThreads() != 1:
        cv2.setNumThreads(1)


def _local(url: str) -> str | None:
    if url.startswith("file://"):
        return url[len("file://"):]
    return None if "://" in url else url


_FILE_SYSTEMS: dict[str, object] = {}


def _fsspec_store(url: str, options: dict | None, read_only: bool) -> FsspecStore:
    """The zarr store of ``url`` on an asynchronous fsspec file system made once per process for
    its protocol and options (a new one a call would open a new connection pool each time); its
    listings are not cached, so no task sees another's writes late."""
    from fsspec.core import split_protocol, url_to_fs  # lazy: only remote stores need it

    key = json.dumps([split_protocol(url)[0], options or {}], sort_keys=True, default=str)
    fs = _FILE_SYSTEMS.get(key)
    if fs is None:
        fs, path = url_to_fs(url, **{"asynchronous": True, **dict(options or {}), "use_listings_cache": False})
        if not fs.async_impl:
            return FsspecStore.from_url(url, storage_options=dict(options or {}) or None, read_only=read_only)
        _FILE_SYSTEMS[key] = fs
    else:
        path = fs._strip_protocol(url)
    return FsspecStore(fs=fs, path=path, read_only=read_only)


def _store(url: str, options: dict | None, *, read_only: bool, token: str | None) -> CountingStore:
    path = _local(url)
    inner = LocalStore(path, read_only=read_only) if path is not None else _fsspec_store(url, options, read_only)
    return CountingStore(inner, name=f"{url}#{token}", cache_meta=read_only and token is not None)


def open_group(url: str, options: dict | None = None, *, mode: str = "r", token: str | None = None
               ) -> tuple[zarr.Group, CountingStore]:
    """The zarr group at ``url`` (a local folder, ``file://`` or any fsspec URL) and its counting
    store; a ``token`` (a tile's version) lets its metadata come from the process's cache."""
    store = _store(url, options, read_only=mode == "r", token=token)
    return zarr.open_group(store, mode=mode, zarr_format=3), store


def url_fs(url: str, options: dict | None):
    """The fsspec file system of ``url`` and the path in it (a local folder: the local file system)."""
    from fsspec.core import url_to_fs  # lazy: only the marker checks need a file system

    path = _local(url)
    if path is not None:
        from fsspec.implementations.local import LocalFileSystem  # lazy: as above

        return LocalFileSystem(auto_mkdir=True), path
    fs, root = url_to_fs(url, **dict(options or {}))
    return fs, root


async def _array(store: CountingStore, path: str, cache_key: tuple[str, str] | None) -> AsyncArray:
    """The array at ``path`` of ``store``, its parsed metadata from the cache when ``cache_key`` is given."""
    meta = _cached(cache_key) if cache_key is not None else None
    if meta is not None:
        return AsyncArray(metadata=meta, store_path=StorePath(store, path))
    arr = await AsyncArray.open(StorePath(store, path), zarr_format=3)
    if cache_key is not None:
        _cache(cache_key, arr.metadata)
    return arr


class ChunkCache:
    """Decoded chunks of unchanging arrays (a tile's layers, under its version's token), least
    recently used first out past ``limit`` bytes: the neighbouring pairs and output chunks a worker
    runs read the same tile chunks, decoded once."""

    def __init__(self, limit: int):
        self.limit, self.size = int(limit), 0
        self.data: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self.lock = threading.Lock()

    def get(self, key: tuple) -> np.ndarray | None:
        with self.lock:
            hit = self.data.get(key)
            if hit is not None:
                self.data.move_to_end(key)
            return hit

    def put(self, key: tuple, value: np.ndarray) -> None:
        with self.lock:
            if key in self.data or value.nbytes > self.limit:
                return
            self.data[key] = value
            self.size += value.nbytes
            while self.size > self.limit:
                _, old = self.data.popitem(last=False)
                self.size -= old.nbytes


#: the decoded tile chunks a process keeps
CHUNKS = ChunkCache(256 * 2**20)
#: the mosaic chunks a process's tasks wrote, kept apart from :data:`CHUNKS` (they would push the
#: tiles' chunks out) until the task of the level above reads them, most often next
WRITTEN = ChunkCache(96 * 2**20)


def _spans(start: int, stop: int, size: int):
    """The chunks (index, start, stop) of ``size`` that rows or columns ``start:stop`` cross."""
    for k in range(start // size, -(-stop // size)):
        yield k, max(start, k * size), min(stop, (k + 1) * size)


async def _cached_window(arr: AsyncArray, name: str, path: str, selection: tuple, cache: ChunkCache = CHUNKS,
                         keep: bool = True) -> np.ndarray:
    """The window ``(..., rows, cols)`` of ``arr`` assembled from its chunks, each decoded once per
    process (``cache``; a chunk decoded here is kept there only with ``keep``); arrays chunked
    along their leading axes are read as they are."""
    shape, chunks = arr.metadata.shape, arr.metadata.chunk_grid.chunk_shape
    if tuple(chunks[:-2]) != tuple(shape[:-2]):
        return np.asarray(await arr.getitem(selection))
    rows, cols = (sl.indices(n)[:2] for sl, n in zip(selection[-2:], shape[-2:]))
    ch, cw = chunks[-2:]
    parts = [(i, j, r0, r1, c0, c1) for i, r0, r1 in _spans(*rows, ch) for j, c0, c1 in _spans(*cols, cw)]

    async def chunk(i, j):
        key = (name, path, i, j)
        hit = cache.get(key)
        if hit is None:
            hit = np.asarray(await arr.getitem((Ellipsis, slice(i * ch, min(shape[-2], (i + 1) * ch)),
                                                 slice(j * cw, min(shape[-1], (j + 1) * cw)))))
            if keep:
                cache.put(key, hit)
        return hit

    decoded = await asyncio.gather(*(chunk(i, j) for i, j, *_ in parts))
    out = np.empty(tuple(shape[:-2]) + (rows[1] - rows[0], cols[1] - cols[0]), dtype=decoded[0].dtype)
    for (i, j, r0, r1, c0, c1), data in zip(parts, decoded):
        out[..., r0 - rows[0]:r1 - rows[0], c0 - cols[0]:c1 - cols[0]] = \
            data[..., r0 - i * ch:r1 - i * ch, c0 - j * cw:c1 - j * cw]
    return out


def read_windows(requests: Sequence[tuple[str, str | None, str, tuple]], options: dict | None = None, *,
                 cache: bool | str = True) -> tuple[list[np.ndarray], int]:
    """Read every ``(url, token, array path, selection)`` of ``requests`` at once: the windows (in
    order) and the bytes read from the store. A selection is ``(..., rows, cols)``, slices of step 1.
    Arrays of one URL share a store; a ``token`` (the version of an unchanging group) lets their
    metadata come from the process's cache and, with ``cache``, their decoded chunks (:data:`CHUNKS`;
    ``cache="peek"``: the chunks this process wrote that :data:`WRITTEN` still holds, the others read
    and not kept)."""
    stores = {(url, token): _store(url, options, read_only=True, token=token) for url, token, _, _ in requests}

    async def one(url, token, path, selection):
        store = stores[(url, token)]
        if token is None:
            return np.asarray(await (await _array(store, path, None)).getitem(selection))
        arr = await _array(store, path, (store.name, f"{path}#array"))
        if not cache:
            return np.asarray(await arr.getitem(selection))
        if cache == "peek":
            return await _cached_window(arr, store.name, path, selection, WRITTEN, keep=False)
        return await _cached_window(arr, store.name, path, selection)

    async def every():
        return await asyncio.gather(*(one(*r) for r in requests))

    windows = sync(every()) if requests else []
    return list(windows), sum(s.read for s in stores.values())


def write_regions(url: str, options: dict | None, writes: Sequence[tuple[str, tuple, np.ndarray]], *,
                  token: str | None = None, keep: bool = False) -> CountingStore:
    """Write every ``(array path, selection, values)`` of ``writes`` into the group at ``url`` at once
    (a selection ``(..., rows, cols)``; values broadcast to it, as zarr's own assignment does);
    the counting store they went through (its bytes written and CRC-32s). A ``token`` names a state
    of the group's arrays (their shapes and codecs), so their metadata may come from the cache;
    with ``keep``, each write that is one whole chunk is kept in :data:`WRITTEN` as decoded under
    that token, so a task of this process reading it back (``read_windows(..., cache="peek")``)
    does not decode it."""
    store = _store(url, options, read_only=False, token=None)

    async def one(path, selection, values):
        arr = await _array(store, path, (f"{url}#{token}", f"{path}#array") if token is not None else None)
        shape = tuple(len(range(*sl.indices(n))) for sl, n in zip(selection[-2:], arr.metadata.shape[-2:]))
        values = np.broadcast_to(values, tuple(arr.metadata.shape[:-2]) + shape)
        coords = _one_chunk(arr, selection, values)
        if not await _put_chunk(store, arr, path, coords, values):
            await arr.setitem(selection, values)
        if coords is not None and keep and token is not None:
            dtype = np.dtype(arr.metadata.dtype.to_native_dtype())
            WRITTEN.put((f"{url}#{token}", path, coords[-2], coords[-1]), np.array(values, dtype=dtype))

    async def every():
        await asyncio.gather(*(one(*w) for w in writes))

    if writes:
        sync(every())
    return store


def _one_chunk(arr: AsyncArray, selection: tuple, values: np.ndarray) -> tuple[int, ...] | None:
    """The chunk coordinates when ``selection`` (``(..., rows, cols)``) is exactly one whole chunk of
    ``arr`` (an edge chunk as the array's edge cuts it) and its leading axes are whole; else None."""
    meta = arr.metadata
    shape, chunks = tuple(meta.shape), tuple(meta.chunk_grid.chunk_shape)
    if tuple(chunks[:-2]) != shape[:-2] or values.shape[:-2] != shape[:-2]:
        return None
    coords = []
    for sl, n, c in zip(selection[-2:], shape[-2:], chunks[-2:]):
        start, stop, step = sl.indices(n)
        if step != 1 or start % c or stop != min(start + c, n):
            return None
        coords.append(start // c)
    return (0,) * (len(shape) - 2) + tuple(coords)


async def _put_chunk(store: CountingStore, arr: AsyncArray, path: str, coords: tuple[int, ...] | None,
                     values: np.ndarray) -> bool:
    """Write ``values`` as the one whole chunk at ``coords`` (:func:`_one_chunk` of the selection),
    encoded here: the bytes zarr's own write would store (the chunk padded with the fill value,
    little-endian bytes, the array's Blosc codec; a chunk whose bits are all the fill value's
    deleted, not stored, as zarr compares them), without the codec pipeline's per-chunk machinery.
    False (nothing written) when ``coords`` is None (not one whole chunk), for other codecs, or a
    fill value other than all-zero bits."""
    meta = arr.metadata
    codecs = getattr(meta, "codecs", ())
    if coords is None or len(codecs) != 2 or not isinstance(codecs[0], BytesCodec) or \
            not isinstance(codecs[1], BloscCodec) or codecs[0].endian is None or \
            codecs[0].endian.value != "little" or arr.config.write_empty_chunks:
        return False
    dtype = np.dtype(meta.dtype.to_native_dtype()).newbyteorder("<")
    if np.asarray(meta.fill_value, dtype).reshape(1).view(np.uint8).any():
        return False
    chunk = tuple(meta.chunk_grid.chunk_shape)
    if values.shape == chunk:
        full = np.ascontiguousarray(values, dtype=dtype)
    else:  # an edge chunk: padded with the fill value
        full = np.zeros(chunk, dtype=dtype)
        full[(Ellipsis,) + tuple(slice(0, n) for n in values.shape[-2:])] = values
    key = f"{path}/{meta.encode_chunk_key(coords)}"
    if not full.reshape(-1).view(np.uint8).any():
        await store.delete(key)
    else:
        data = codecs[1]._blosc_codec.encode(full.reshape(-1).view(np.uint8))
        await store.set(key, default_buffer_prototype().buffer.from_bytes(data))
    return True
