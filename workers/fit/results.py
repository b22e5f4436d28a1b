"""The fit's result store: block writes with their markers, resume checks, and the finish.

A fit writes under ``OUT.partial``. Each block's layers are written together, by one write of the
task that fitted it (:mod:`workers.fit.blocks`; a block is a chunk of the result, so no two writes
fill one chunk), then the block's marker
(``_tessera_blocks/I_J.json``: the block's MV histogram, flag counts and the CRC-32 of each layer
it wrote). A block counts as done only once its marker exists and the data read back match it.
The group attribute ``tessera_fit_state`` holds what the partial fit was made from (input,
options, chunk), its luminance scale and resolved options, until the finish renames
``OUT.partial`` to ``OUT``.
"""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import os
import shutil
import time
from pathlib import Path

import numpy as np
import zarr
from zarr.core.sync import sync

from pipeline import blockwise
from pipeline.cuts import classify
from pipeline.fit import FLAG_BITS
from pipeline.io.checksum import crc32

logger = logging.getLogger(__name__)

__all__ = ["MARKERS", "STATE_ATTR", "write_block", "write_classes", "marker_path", "written_blocks", "read_state", "load_markers", "block_regions", "finalise"]

MARKERS = "_tessera_blocks"
STATE_ATTR = "tessera_fit_state"


def write_block(packed: np.ndarray, group_path: str, layout: blockwise.Layout, ij: tuple[int, int],
                region: tuple[slice, slice]) -> dict:
    """Write one fitted block into every layer, then its marker; return its histogram and counts
    (runs on the workers)."""
    t0 = time.perf_counter()
    layers = blockwise.unpack(packed, layout)
    arrays = _layer_arrays(group_path, tuple(layers))
    crcs = {}
    rows, cols = region
    writes = []
    for name, value in layers.items():
        if name not in arrays:
            continue
        arr = arrays[name]
        value = np.asarray(value, dtype=arr.dtype)
        writes.append(arr.async_array.setitem((slice(None), rows, cols) if value.ndim == 3 else (rows, cols), value))
        crcs[name] = crc32(value)
    sync(_every(writes))  # the layers' chunks encoded and stored together: one wait for zarr's I/O loop
    hist = blockwise.mean_histogram(layers["mean"])
    flags = np.asarray(layers["flags"]).astype(np.uint16)
    record = {"ij": [int(ij[0]), int(ij[1])], "crc32": crcs, "hist": hist.tolist(),
              "flagged": int(np.count_nonzero(flags)),
              "bits": {name: int(np.count_nonzero(flags >> bit & 1)) for name, bit in FLAG_BITS.items()},
              "pixels": int(packed.shape[1] * packed.shape[2])}
    marker = marker_path(Path(group_path), ij)
    tmp = marker.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(record))
    tmp.replace(marker)  # the block counts as done only once everything above is written
    record["write_s"] = time.perf_counter() - t0
    return record


def write_classes(group_path: str, thresholds: list[float], blocks: list) -> int:
    """Write the ``classes`` of ``blocks`` (``[(ij, (rows, cols)), ...]``) from their ``mean`` layer
    (:func:`pipeline.cuts.classify`); returns how many (runs on the workers)."""
    group = zarr.open_group(group_path, mode="r+")
    mean, classes = group["mean"], group["classes"]
    for _, (rows, cols) in blocks:
        classes[rows, cols] = np.asarray(classify(mean[rows, cols], thresholds), dtype=np.uint8)
    return len(blocks)


def marker_path(partial: Path, ij) -> Path:
    """The marker of block ``ij`` of the partial fit ``partial``."""
    return partial / MARKERS / f"{ij[0]}_{ij[1]}.json"


def written_blocks(partial: Path) -> set[tuple[int, int]]:
    """The blocks of the partial fit ``partial`` whose markers (:func:`marker_path`) are written."""
    try:
        names = os.listdir(partial / MARKERS)
    except FileNotFoundError:
        return set()
    return {tuple(int(v) for v in name.removesuffix(".json").split("_")) for name in names if name.endswith(".json")}


async def _every(coroutines: list) -> None:
    await asyncio.gather(*coroutines)


def _layer_arrays(group_path: str, names: tuple[str, ...]) -> dict[str, zarr.Array]:
    """The result group's arrays of ``names`` it has, opened once per worker process for all the
    blocks it writes (a group made again at the same path, whose ``zarr.json`` is another file,
    is opened afresh)."""
    st = os.stat(Path(group_path) / "zarr.json")
    return _open_layers(group_path, names, st.st_ino, st.st_mtime_ns)


@functools.lru_cache(maxsize=4)
def _open_layers(group_path: str, names: tuple[str, ...], _ino: int, _mtime_ns: int) -> dict[str, zarr.Array]:
    group = zarr.open_group(group_path, mode="r+")
    # every chunk is written: zarr's default first scans a chunk for "all fill value" to skip
    # storing it (one more pass over the block)
    return {name: group[name].with_config({"write_empty_chunks": True}) for name in names if name in group}


def _verify_block(group: zarr.Group, record: dict, region: tuple[slice, slice]) -> bool:
    rows, cols = region
    for name, crc in record.get("crc32", {}).items():
        arr = group[name]
        data = arr[:, rows, cols] if arr.ndim == 3 else arr[rows, cols]
        if crc32(data) != crc:
            return False
    return True


def block_regions(chunks: tuple[tuple[int, ...], tuple[int, ...]]):
    """``((i, j), (rows, cols))`` of every block of a ``(row chunks, col chunks)`` grid."""
    ys = np.cumsum((0,) + tuple(chunks[0]))
    xs = np.cumsum((0,) + tuple(chunks[1]))
    for i in range(len(chunks[0])):
        for j in range(len(chunks[1])):
            yield (i, j), (slice(int(ys[i]), int(ys[i + 1])), slice(int(xs[j]), int(xs[j + 1])))


def read_state(partial: Path) -> dict | None:
    """The ``tessera_fit_state`` of a partial fit, or None."""
    try:
        attrs = json.loads((partial / "zarr.json").read_text()).get("attributes", {})
    except (OSError, ValueError):
        return None
    return attrs.get(STATE_ATTR)


def load_markers(group: zarr.Group, partial: Path, blocks) -> dict:
    """The records of the blocks already written whose data match their marker."""
    done = {}
    for ij, region in blocks:
        marker = marker_path(partial, ij)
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


def finalise(group: zarr.Group, partial: Path, out: Path) -> None:
    """Drop the resume state and markers, then rename ``OUT.partial`` to ``OUT``."""
    if STATE_ATTR in group.attrs:
        del group.attrs[STATE_ATTR]
    shutil.rmtree(partial / MARKERS, ignore_errors=True)
    if out.exists():
        shutil.rmtree(out)
    partial.rename(out)
