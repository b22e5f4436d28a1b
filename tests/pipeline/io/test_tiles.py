"""The fit's scratch tiles: every key reads back the samples written, with edge tiles, padded
tile strides, 16-bit and one-channel images, and on file systems that refuse O_DIRECT."""

from __future__ import annotations

import os
from pathlib import Path

import dask.array as da
import numpy as np
import pytest

from pipeline.io import tiles


def _images(n, h, w, c, dtype, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, np.iinfo(dtype).max, size=(n, h, w, c), dtype=dtype, endpoint=True)


def _stack(tmp_path: Path, imgs: np.ndarray, chunk: int) -> tiles.TiledStack:
    files = []
    for i, img in enumerate(imgs):
        files.append(tmp_path / f"{i}.tiles")
        grid = tiles.write_tiles(files[-1], img, chunk)
    return tiles.TiledStack(files, grid)


@pytest.mark.parametrize("shape,chunk,dtype", [
    ((37, 50, 3), 16, np.uint8),    # edge tiles on both axes; 16*16*3 B padded to 4096
    ((64, 32, 1), 32, np.uint16),   # exact tiles, one channel, 2 kB tiles padded
    ((20, 20, 3), 64, np.uint8),    # one tile larger than the image
])
def test_blocks_and_any_key_read_back_what_was_written(tmp_path, shape, chunk, dtype):
    imgs = _images(5, *shape, dtype)
    ts = _stack(tmp_path, imgs, chunk)
    assert ts.shape == imgs.shape and ts.dtype == imgs.dtype
    g = ts.grid
    assert g.stride % tiles.ALIGN == 0 and g.stride >= g.tile_bytes
    assert os.path.getsize(tmp_path / "0.tiles") == g.file_bytes
    # the fit's blocks, through dask as the fit reads them
    got = da.from_array(ts, chunks=(5, min(chunk, shape[0]), min(chunk, shape[1]), shape[2]), asarray=False,
                        lock=False, meta=np.empty((0, 0, 0, 0), dtype)).compute(scheduler="sync")
    np.testing.assert_array_equal(got, imgs)
    # keys that straddle tiles, a step over the lights, a channel subset
    for key in [(slice(None), slice(3, 30), slice(5, 49)), (slice(1, 5, 2), slice(0, 1), slice(None), slice(0, 1)),
                (slice(None), slice(shape[0] - 1, shape[0]), slice(shape[1] - 3, shape[1]))]:
        np.testing.assert_array_equal(ts[key], imgs[key], err_msg=str(key))
    np.testing.assert_array_equal(tiles.read_tiled(tmp_path / "3.tiles", g), imgs[3])



def test_a_block_read_into_a_reused_buffer_is_the_block_and_a_view_of_it(tmp_path):
    imgs = _images(3, 37, 50, 3, np.uint8)
    ts = _stack(tmp_path, imgs, 16)
    raw = ts.buffer()
    for rows, cols in [(slice(0, 16), slice(16, 32)), (slice(32, 37), slice(48, 50))]:  # a whole and an edge tile
        block = ts.block(rows, cols, raw)
        np.testing.assert_array_equal(block, imgs[:, rows, cols])
        assert np.shares_memory(block, raw)  # read into the buffer, not a new array
    with pytest.raises(ValueError, match="not within one tile"):
        ts.block(slice(8, 24), slice(0, 16), raw)

def test_strided_keys_read_every_step_th_sample(tmp_path):
    # the learnt basis samples the stack with a stride; dask hands the step down to the tiles
    # (a block's key with a step), which once returned the whole block: the image in one process
    imgs = _images(4, 37, 50, 3, np.uint8)
    ts = _stack(tmp_path, imgs, 16)
    for key in [(slice(None), slice(None, None, 5), slice(None, None, 7)),
                (slice(None), slice(2, 30, 3), slice(16, 32, 2)), (slice(1, 3), slice(0, 16, 4), slice(0, 16))]:
        np.testing.assert_array_equal(ts[key], imgs[key], err_msg=str(key))
    stack = da.from_array(ts, chunks=(4, 16, 16, 3), asarray=False, lock=False, meta=np.empty((0, 0, 0, 0), np.uint8))
    np.testing.assert_array_equal(stack[:, ::6, ::9].compute(scheduler="sync"), imgs[:, ::6, ::9])


def test_edge_tiles_are_padded_with_zeros_not_with_the_previous_image(tmp_path):
    # the write buffer is reused from image to image: a partial tile must not keep the last
    # image's samples in its padding (they would be read back by a key past the edge otherwise)
    a, b = np.full((10, 10, 1), 200, np.uint8), np.full((9, 9, 1), 7, np.uint8)
    tiles.write_tiles(tmp_path / "a.tiles", a, 8)
    grid = tiles.write_tiles(tmp_path / "b.tiles", b, 8)
    raw = np.fromfile(tmp_path / "b.tiles", np.uint8).reshape(grid.rows * grid.cols, grid.stride)
    last = grid.tile_view(raw)[-1]
    assert last[0, 0, 0] == 7 and np.count_nonzero(last) == 1


def test_without_o_direct_the_same_bytes(tmp_path, monkeypatch):
    # tmpfs and some network file systems refuse O_DIRECT (EINVAL at open): buffered I/O then
    imgs = _images(3, 33, 17, 3, np.uint8, seed=1)
    (tmp_path / "d").mkdir()
    direct = _stack(tmp_path / "d", imgs, 16)
    calls = []
    real_open = os.open

    def refuse_direct(path, flags, mode=0o777):
        calls.append(bool(flags & getattr(os, "O_DIRECT", 0)))
        if flags & getattr(os, "O_DIRECT", 0):
            raise OSError(22, "Invalid argument")
        return real_open(path, flags, mode)

    monkeypatch.setattr(tiles.os, "open", refuse_direct)
    (tmp_path / "b").mkdir()
    buffered = _stack(tmp_path / "b", imgs, 16)
    np.testing.assert_array_equal(buffered[:], imgs)
    assert calls and (not tiles._DIRECT or all(calls[::2]))  # each open tried O_DIRECT first, then without
    monkeypatch.undo()
    for i in range(3):
        assert (tmp_path / "b" / f"{i}.tiles").read_bytes() == (tmp_path / "d" / f"{i}.tiles").read_bytes()
    np.testing.assert_array_equal(direct[:], imgs)


def test_a_truncated_file_is_an_error_naming_it(tmp_path):
    imgs = _images(2, 32, 32, 1, np.uint8)
    ts = _stack(tmp_path, imgs, 16)
    with open(tmp_path / "1.tiles", "r+b") as f:
        f.truncate(ts.grid.stride)  # one tile of four left
    with pytest.raises(OSError, match="1.tiles"):
        ts[:, 16:32, 16:32]


def test_a_released_tile_is_freed_from_every_file_and_the_rest_stays(tmp_path):
    imgs = _images(3, 256, 256, 3, np.uint8, seed=2)  # 2 x 2 tiles of 128^2 x 3 B = 48 kB each
    ts = _stack(tmp_path, imgs, 128)
    files = [tmp_path / f"{i}.tiles" for i in range(3)]
    before = [os.stat(f).st_blocks for f in files]
    assert tiles.release_tile(files, ts.grid, 0, 1)
    after = [os.stat(f) for f in files]
    # the tile's bytes are given back to the file system (512-byte st_blocks), the size is kept
    assert all(b - a.st_blocks >= ts.grid.tile_bytes // 512 for b, a in zip(before, after))
    assert all(a.st_size == ts.grid.file_bytes for a in after)
    assert not ts[:, 0:128, 128:256].any()
    for key in [(slice(None), slice(0, 128), slice(0, 128)), (slice(None), slice(128, 256), slice(None))]:
        np.testing.assert_array_equal(ts[key], imgs[key], err_msg=str(key))
