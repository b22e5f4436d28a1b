"""Writes from many workers stay region-aligned (issue 19).

zarr writes a sharded chunk by reading the whole shard, changing its part and writing the shard
back: two processes writing different chunks of one shard at the same time can each write back a
shard without the other's chunk (zarr-python's documented hazard for unaligned concurrent
writes). The first test shows it happen (a store whose reads are slow enough that both writers
read before either writes); the second guards that tessera never gets there: a result's layers
are chunked by the fit's block and not sharded, and every block's region starts and ends on that
chunk grid, so each fit task writes whole chunks of its own.
"""

from __future__ import annotations

import asyncio
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import zarr
from zarr.storage import LocalStore


class SlowReads(LocalStore):
    """A local store whose shard reads take 0.3 s: concurrent writers of one shard all read it
    before any writes it back."""

    async def get(self, key, prototype, byte_range=None):
        if "/c/" in f"/{key}":
            await asyncio.sleep(0.3)
        return await super().get(key, prototype, byte_range)


def _write_concurrently(path, regions, *, shards):
    store = SlowReads(str(path))
    arr = zarr.create_array(store, shape=(64, 64), chunks=(32, 32), shards=shards, dtype="u1", fill_value=0)

    def write(k, region):
        zarr.open_array(SlowReads(str(path)), mode="r+")[region] = k + 1

    with ThreadPoolExecutor(len(regions)) as pool:
        list(pool.map(write, range(len(regions)), regions))
    return np.asarray(arr[...])


def test_concurrent_writes_of_chunks_of_one_shard_lose_data(tmp_path):
    regions = [np.s_[0:32, 0:32], np.s_[32:64, 32:64]]  # two chunks of the one 64 x 64 shard
    data = _write_concurrently(tmp_path / "sharded.zarr", regions, shards=(64, 64))
    kept = [bool((data[r] == k + 1).all()) for k, r in enumerate(regions)]
    assert kept.count(True) == 1, kept  # one writer's chunk is gone: the hazard is real
    data = _write_concurrently(tmp_path / "chunked.zarr", regions, shards=None)  # one chunk, one object
    assert all((data[r] == k + 1).all() for k, r in enumerate(regions))


@pytest.mark.parametrize("shape,chunk", [((100, 70), 32), ((64, 64), 64), ((513, 1030), 512)])
def test_fit_blocks_write_whole_unsharded_chunks_of_their_own(tmp_path, shape, chunk):
    from pipeline.io.result import create_result
    from workers.fit.results import block_regions

    h, w = shape
    create_result(tmp_path / "r.zarr", height=h, width=w, n_coefficients=6, chunk=chunk, attrs={}, overwrite=True)
    group = zarr.open_group(str(tmp_path / "r.zarr"), mode="r")
    for name in group.array_keys():
        arr = group[name]
        assert arr.shards is None, f"{name} is sharded: concurrent block writes would corrupt it"
        assert arr.chunks[-2:] == (chunk, chunk), name
    rows = tuple(min(chunk, h - i) for i in range(0, h, chunk))
    cols = tuple(min(chunk, w - j) for j in range(0, w, chunk))
    seen = np.zeros(shape, np.int32)
    for _, (rs, cs) in block_regions((rows, cols)):
        assert rs.start % chunk == 0 and cs.start % chunk == 0  # starts on the chunk grid
        assert rs.stop - rs.start == chunk or rs.stop == h  # ends on it (or at the edge)
        assert cs.stop - cs.start == chunk or cs.stop == w
        seen[rs, cs] += 1
    assert (seen == 1).all()  # the blocks tile the image, none overlaps another
