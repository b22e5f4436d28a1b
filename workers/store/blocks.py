"""A tile's partial fit copied into the object store block by block, so that a tile task lost with
its worker or its scheduler resumes from the blocks already written and checksummed.

:func:`workers.fit.run.run_fit` writes a tile's fit under ``OUT.partial`` in its worker's scratch: the
group, whose attribute ``tessera_fit_state`` says what the fit is made from, then for each block
every layer's chunk and, last, the block's marker with the CRC-32 of each layer
(:mod:`workers.fit.results`). :class:`StoredPartial` copies that into ``<result>.partial/`` in the
store as the fit goes, from the fit's progress calls: the group's metadata with the first block
copied, then each finished block's chunks and, last, its marker. A later task for the tile fetches
the copy into its own ``OUT.partial`` (:meth:`StoredPartial.restore`); ``run_fit`` then checks
every block against its marker and fits only the others. The input's identity in the state is the
tile's URL with its files' sizes and CRC-32s (:func:`input_identity`), not the staged copy's path.

The block that completes the fit is not copied (the tile's whole result follows at once); a worker
that is closing copies nothing more (its scratch is being deleted under the task). The copy is
removed once the tile's result and manifest are in the store.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import zarr

from workers.fit.results import MARKERS, read_state
from storage.store import fetch, file_crc, with_retries
from workers.store.worker import worker_closing

logger = logging.getLogger(__name__)

__all__ = ["StoredPartial", "input_identity"]


def input_identity(tile_url: str, capture: Path) -> dict:
    """What a staged tile capture is, the same on every worker: the tile's URL and each file's
    name, size and CRC-32 (in place of the local path and file times of ``run_fit``'s identity)."""
    files = sorted(p for p in capture.rglob("*") if p.is_file())
    return {"source": tile_url,
            "fingerprint": [[p.relative_to(capture).as_posix(), p.stat().st_size, file_crc(p)] for p in files]}


class StoredPartial:
    """The store's copy (``prefix``) of the partial fit a tile task writes locally at ``partial``."""

    def __init__(self, fs, prefix: str, partial: Path, *, seconds: float | None = None):
        self.fs, self.prefix, self.partial, self.seconds = fs, prefix.rstrip("/"), Path(partial), seconds
        self.copied: set[str] = set()  # marker names already in the store
        self.restored = 0  # blocks in the store's copy when the task began
        self.blocks_copied = 0  # blocks this task copied
        self._restored: dict | None = None  # the fit state of the copy fetched, until the fit goes on from it

    def restore(self) -> None:
        """Fetch the store's copy into ``partial`` (which must not exist); ``restored`` counts its blocks.

        A copy whose objects go while it is fetched (the task that wrote it finished the tile and
        removed it) is not taken up: the fit starts from nothing, and the tile's upload finds the
        other task's result."""
        try:
            found = fetch(self.fs, self.prefix, self.partial, self.seconds)
        except FileNotFoundError:
            logger.warning("%s went while it was fetched; fitting the tile from the start",
                           self.fs.unstrip_protocol(self.prefix))
            shutil.rmtree(self.partial, ignore_errors=True)
            return
        if not found:
            return
        self.copied = {p.name for p in (self.partial / MARKERS).glob("*.json")}
        self._restored = read_state(self.partial)
        self.restored = len(self.copied)

    def progress(self, fraction: float, step: str) -> None:
        """``run_fit``'s progress callback: copy the blocks finished since the last call."""
        if not step.startswith("fit: block ") or worker_closing():
            return
        done, total = step.removeprefix("fit: block ").split("/")
        if self._restored is not None:
            if read_state(self.partial) != self._restored:  # run_fit started again (other input, options)
                self.remove()
                self.copied = set()
            self._restored = None
        if int(done) >= int(total):
            return
        markers = sorted(p for p in (self.partial / MARKERS).glob("*.json") if p.name not in self.copied)
        for marker in markers:
            self._copy_block(marker)

    def _put(self, local: Path) -> None:
        rel = local.relative_to(self.partial).as_posix()
        with_retries(lambda: self.fs.put_file(str(local), f"{self.prefix}/{rel}"),
                     f"copying block data to {self.fs.unstrip_protocol(self.prefix)}", seconds=self.seconds)

    def _copy_block(self, marker: Path) -> None:
        if not self.copied:  # the metadata first: the arrays', then the group's (with the fit's state)
            root = self.partial / "zarr.json"
            for meta in [*sorted(p for p in self.partial.rglob("zarr.json") if p != root), root]:
                self._put(meta)
        record = json.loads(marker.read_text())
        i, j = record["ij"]
        group = zarr.open_group(str(self.partial), mode="r")
        for name in sorted(record["crc32"]):
            arr = group[name]
            key = arr.metadata.encode_chunk_key((0,) * (arr.ndim - 2) + (i, j))
            self._put(self.partial / name / key)
        self._put(marker)  # last: the block counts as written once its marker is in the store
        self.copied.add(marker.name)
        self.blocks_copied += 1

    def remove(self) -> None:
        """Delete the store's copy (the tile's result is in the store)."""
        try:
            with_retries(lambda: self.fs.rm(self.prefix, recursive=True),
                         f"removing {self.fs.unstrip_protocol(self.prefix)}", seconds=self.seconds)
        except FileNotFoundError:
            pass
