"""Images stored as tiles of the fit's blocks, written and read around the page cache.

The fit's scratch stack holds every decoded image of a capture for the one pass of the fit over
its blocks. Each image is one file of ``chunk x chunk`` tiles in row-major order (edge tiles
padded with zeros), each tile padded to a multiple of :data:`ALIGN` bytes: a block of the fit is
then one aligned read per image. Files are opened with ``O_DIRECT`` where the file system takes
it (not tmpfs, say; then the same reads and writes go through the page cache): the stack is read
once, by the fit's tasks, so caching it buys nothing and costs the page cache's allocation of
every byte written.

Once the fit has written a block, that block's tiles are released (:func:`release_tile`: their
bytes are freed, the files keep their size), so that the device frees the stack while the fit runs
instead of all at once when the stack is removed.
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import errno
import os
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["ALIGN", "TileGrid", "aligned_empty", "write_tiles", "read_tiled", "release_tile", "TiledStack", "kept_pool"]

#: Alignment of every buffer, file offset and transfer size (the page size; a multiple of every
#: device's logical block size).
ALIGN = 4096

#: Reads in flight per block: a direct read waits for the device, so a block's tiles are read by
#: a few threads at once (``preadv`` releases the GIL).
READERS = 8

_DIRECT = getattr(os, "O_DIRECT", 0)
_local = threading.local()
_pools: dict[str, concurrent.futures.ThreadPoolExecutor] = {}
_pools_lock = threading.Lock()


def kept_pool(name: str, threads: int) -> concurrent.futures.ThreadPoolExecutor:
    """This process's pool ``name`` of ``threads`` threads, made on first use and kept (each
    thread's buffer, :func:`_buffer`, is reused by the next task)."""
    with _pools_lock:
        pool = _pools.get(name)
        if pool is None:
            pool = _pools[name] = concurrent.futures.ThreadPoolExecutor(threads, thread_name_prefix=name)
        return pool


def _readers() -> concurrent.futures.ThreadPoolExecutor:
    return kept_pool("tessera-tiles", READERS)


@dataclass(frozen=True)
class TileGrid:
    """How one image of ``height x width x channels`` samples of ``dtype`` is cut into tiles."""

    height: int
    width: int
    channels: int
    dtype: str
    chunk: int

    @classmethod
    def of(cls, shape: tuple[int, ...], dtype, chunk: int) -> TileGrid:
        h, w, c = shape
        return cls(int(h), int(w), int(c), np.dtype(dtype).str, int(chunk))

    @property
    def rows(self) -> int:
        return -(-self.height // self.chunk)

    @property
    def cols(self) -> int:
        return -(-self.width // self.chunk)

    @property
    def tile_bytes(self) -> int:
        return self.chunk * self.chunk * self.channels * np.dtype(self.dtype).itemsize

    @property
    def stride(self) -> int:
        """Bytes from one tile to the next in a file."""
        return -(-self.tile_bytes // ALIGN) * ALIGN

    @property
    def file_bytes(self) -> int:
        return self.rows * self.cols * self.stride

    def offset(self, ti: int, tj: int) -> int:
        return (ti * self.cols + tj) * self.stride

    def tile_view(self, raw: np.ndarray) -> np.ndarray:
        """``(..., stride)`` bytes as ``(..., chunk, chunk, channels)`` samples (a view)."""
        lead = raw.shape[:-1]
        return raw[..., : self.tile_bytes].view(np.dtype(self.dtype)).reshape(
            lead + (self.chunk, self.chunk, self.channels))


def aligned_empty(nbytes: int) -> np.ndarray:
    """An uninitialised ``uint8`` array of ``nbytes`` whose data starts on an :data:`ALIGN` boundary."""
    base = np.empty(nbytes + ALIGN, dtype=np.uint8)
    start = -base.ctypes.data % ALIGN
    return base[start : start + nbytes]


def _buffer(nbytes: int) -> np.ndarray:
    """This thread's aligned buffer of at least ``nbytes`` (kept: the next image of the same size
    reuses its pages)."""
    buf = getattr(_local, "buf", None)
    if buf is None or buf.size < nbytes:
        buf = _local.buf = aligned_empty(nbytes)
    return buf[:nbytes]


def _open(path: Path, flags: int) -> int:
    if _DIRECT:
        try:
            return os.open(path, flags | _DIRECT, 0o644)
        except OSError as exc:
            if exc.errno != errno.EINVAL:  # EINVAL: this file system refuses O_DIRECT
                raise
    return os.open(path, flags, 0o644)


def _pread_into(fd: int, view: memoryview, offset: int, path: Path) -> None:
    done = 0
    while done < len(view):
        n = os.preadv(fd, [view[done:]], offset + done)
        if n <= 0:
            raise OSError(errno.EIO, f"{path}: file ends at byte {offset + done}; the scratch stack is damaged")
        done += n


def write_tiles(path: str | Path, img: np.ndarray, chunk: int) -> TileGrid:
    """Write ``img`` (row, col, channel) as one tile file; returns its grid."""
    path = Path(path)
    grid = TileGrid.of(img.shape, img.dtype, chunk)
    raw = _buffer(grid.file_bytes).reshape(grid.rows * grid.cols, grid.stride)
    tiles = grid.tile_view(raw)
    k, c = 0, grid.chunk
    for r0 in range(0, grid.height, c):
        for c0 in range(0, grid.width, c):
            part = img[r0 : r0 + c, c0 : c0 + c]
            if part.shape[:2] != (c, c):
                tiles[k].fill(0)
            tiles[k, : part.shape[0], : part.shape[1]] = part
            k += 1
    fd = _open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    try:
        view, done = memoryview(raw.reshape(-1)), 0
        while done < len(view):
            done += os.write(fd, view[done:])
    finally:
        os.close(fd)
    return grid


#: fallocate(2)'s FALLOC_FL_KEEP_SIZE | FALLOC_FL_PUNCH_HOLE: free a byte range, keep the file's size
_PUNCH_HOLE = 0x01 | 0x02
_fallocate = None


def _punch(fd: int, offset: int, length: int) -> bool:
    """Free ``length`` bytes at ``offset`` of ``fd`` (they read as zeros); False where the system or
    the file system cannot (the bytes stay: the stack's removal frees them)."""
    global _fallocate
    if _fallocate is None:
        try:
            libc = ctypes.CDLL(None, use_errno=True)  # this process's symbols: the C library's among them
            fn = libc.fallocate
            fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int64, ctypes.c_int64]
            fn.restype = ctypes.c_int
        except (OSError, AttributeError):  # pragma: no cover - not glibc / not Linux
            fn = False
        _fallocate = fn
    return bool(_fallocate) and _fallocate(fd, _PUNCH_HOLE, offset, length) == 0


def release_tile(files: list[str | Path], grid: TileGrid, ti: int, tj: int) -> bool:
    """Free tile ``(ti, tj)`` of every file: after it its samples read as zeros. Returns whether the
    file system freed them."""
    freed = True
    for path in files:
        fd = os.open(path, os.O_WRONLY)
        try:
            freed &= _punch(fd, grid.offset(ti, tj), grid.stride)
        finally:
            os.close(fd)
    return freed


def read_tiled(path: str | Path, grid: TileGrid) -> np.ndarray:
    """The whole image of one tile file, ``(row, col, channel)``."""
    path = Path(path)
    raw = aligned_empty(grid.file_bytes)
    fd = _open(path, os.O_RDONLY)
    try:
        _pread_into(fd, memoryview(raw), 0, path)
    finally:
        os.close(fd)
    tiles = grid.tile_view(raw.reshape(grid.rows * grid.cols, grid.stride)).reshape(
        grid.rows, grid.cols, grid.chunk, grid.chunk, grid.channels)
    img = tiles.transpose(0, 2, 1, 3, 4).reshape(grid.rows * grid.chunk, grid.cols * grid.chunk, grid.channels)
    return np.ascontiguousarray(img[: grid.height, : grid.width])


class TiledStack:
    """The tile files of a capture's images as one ``(light, row, col, channel)`` array-like for
    :func:`dask.array.from_array` (chunked ``(light, chunk, chunk, channel)``).

    A key that is one tile of every image (a block of the fit) reads one tile per file straight
    into the block's buffer; any other key is assembled from the tiles it overlaps.
    """

    def __init__(self, files: list[str | Path], grid: TileGrid):
        self.files = [str(f) for f in files]
        self.grid = grid
        self.shape = (len(self.files), grid.height, grid.width, grid.channels)
        self.dtype = np.dtype(grid.dtype)
        self.ndim = 4

    def __getitem__(self, key) -> np.ndarray:
        key = key if isinstance(key, tuple) else (key,)
        key = key + (slice(None),) * (4 - len(key))
        if not all(isinstance(k, slice) for k in key):
            raise TypeError(f"TiledStack takes slices only, got {key!r}")
        (l0, l1, ls), (r0, r1, rs), (c0, c1, cs), _ = (k.indices(s) for k, s in zip(key, self.shape))
        if rs < 1 or cs < 1:
            raise TypeError(f"TiledStack takes positive steps over rows and columns, got {key!r}")
        lights = range(l0, l1, ls)
        ch = key[3]
        if rs > 1 or cs > 1:  # every step-th row and column of the tiles read (a copy: the tiles are freed)
            return np.ascontiguousarray(self[key[0], r0:r1, c0:c1, ch][:, ::rs, ::cs])
        c = self.grid.chunk
        ti, tj = r0 // c, c0 // c
        if r0 % c == 0 and c0 % c == 0 and r1 - r0 <= c and c1 - c0 <= c and r1 > r0 and c1 > c0:
            block = self._tile(lights, ti, tj)[:, : r1 - r0, : c1 - c0]
            return block[..., ch]
        out = np.zeros((len(lights), max(r1 - r0, 0), max(c1 - c0, 0), self.grid.channels), self.dtype)
        for i in range(r0 // c, -(-r1 // c)):
            for j in range(c0 // c, -(-c1 // c)):
                tile = self._tile(lights, i, j)
                rr = slice(max(r0, i * c), min(r1, (i + 1) * c))
                cc = slice(max(c0, j * c), min(c1, (j + 1) * c))
                out[:, rr.start - r0 : rr.stop - r0, cc.start - c0 : cc.stop - c0] = \
                    tile[:, rr.start - i * c : rr.stop - i * c, cc.start - j * c : cc.stop - j * c]
        return out[..., ch]

    def buffer(self) -> np.ndarray:
        """An aligned buffer of one tile of every image, for :meth:`block`."""
        return aligned_empty(len(self.files) * self.grid.stride).reshape(len(self.files), self.grid.stride)

    def block(self, rows: slice, cols: slice, raw: np.ndarray) -> np.ndarray:
        """The block ``rows, cols`` of every image (one tile each: ``rows`` and ``cols`` start on a
        tile and end within it), ``(light, row, col, channel)``, read into ``raw`` (a :meth:`buffer`,
        which the block is a view of: the caller reuses it once it is done with the block)."""
        c = self.grid.chunk
        if rows.start % c or cols.start % c or rows.stop - rows.start > c or cols.stop - cols.start > c:
            raise ValueError(f"rows {rows}, cols {cols}: not within one tile of {c} x {c}")
        tile = self._tile(range(len(self.files)), rows.start // c, cols.start // c, raw)
        return tile[:, : rows.stop - rows.start, : cols.stop - cols.start]

    def _tile(self, lights: range, ti: int, tj: int, raw: np.ndarray | None = None) -> np.ndarray:
        """Tile ``(ti, tj)`` of each image in ``lights``: ``(light, chunk, chunk, channel)`` (read into
        ``raw``, ``(light, stride)`` bytes, when given)."""
        g = self.grid
        if raw is None:
            raw = aligned_empty(len(lights) * g.stride).reshape(len(lights), g.stride)
        offset = g.offset(ti, tj)

        def read(k: int) -> None:
            path = Path(self.files[lights[k]])
            fd = _open(path, os.O_RDONLY)
            try:
                _pread_into(fd, memoryview(raw[k]), offset, path)
            finally:
                os.close(fd)

        for fut in [_readers().submit(read, k) for k in range(len(lights))]:
            fut.result()
        return g.tile_view(raw)
