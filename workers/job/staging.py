"""A job's files in a store: local scratch copies in, the result and its export out.

A job whose ``function`` is not the campaign's (or a test's stand-in) runs on local files: its
capture files are staged from the store into a scratch folder (:meth:`StagedJob.fetch`), and its
result and export are put back (:meth:`StagedJob.push`, the result's root ``zarr.json`` last, so
a reader never takes a half-copied result for a finished one). A campaign job in a store stages
only the campaign's description (:meth:`StagedJob.fetch` with ``capture=False``).
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

from pipeline.errors import CaptureError, FormatError, Problem
from pipeline.io.result import open_result, open_store_result
from storage.store import fetch_tree, push_tree, store_fs, store_path
from workers.job.spec import JobStore

__all__ = ["StagedJob", "finished_in_store", "finished_result"]


class StagedJob:
    """The scratch folder of one job whose files live in ``store``, and the copies in and out of it."""

    def __init__(self, store: JobStore, campaign_url: str, out_url: str, label: str):
        self.store = store.mapping()
        self.fs = store_fs(self.store)
        self.campaign = store_path(campaign_url).rstrip("/")
        self.out = store_path(out_url).rstrip("/")
        self.parent = self.out.rsplit("/", 1)[0]
        root = Path(store.scratch or tempfile.gettempdir())
        root.mkdir(parents=True, exist_ok=True)
        self.scratch = Path(tempfile.mkdtemp(prefix=f"{label}-", dir=root))
        self.local_out = self.scratch / "job" / Path(self.out).name

    def fetch(self, *, capture: bool = True) -> tuple[str, str]:
        """Local (capture folder, result path); ``capture=False``: the capture files and the result stay in
        the store (the folder is then where the job writes the campaign's local description)."""
        if not capture:
            self.local_out.parent.mkdir(parents=True)
            return str(self.local_out.parent / f"{self.local_out.name}.campaign"), str(self.local_out)
        folder = self.scratch / "capture"
        folder.mkdir()
        if not fetch_tree(self.fs, self.campaign, folder):
            raise FileNotFoundError(f"no capture files at {self.fs.unstrip_protocol(self.campaign)}")
        self.local_out.parent.mkdir(parents=True)
        if self.fs.exists(f"{self.out}/zarr.json"):  # finished by an earlier attempt (root zarr.json last)
            fetch_tree(self.fs, self.out, self.local_out)
        return str(folder), str(self.local_out)

    def campaign_name(self) -> str:
        """The campaign's name (its ``campaign.json`` in the store), else its folder's."""
        try:
            return str(json.loads(self.fs.cat_file(f"{self.campaign}/campaign.json"))["name"])
        except (OSError, ValueError, KeyError):
            return self.campaign.rsplit("/", 2)[-2]

    def push(self, result: Path) -> str:
        """Put the result and the export beside it into the store; returns the result's URL."""
        export, zipped = result.parent / "export", result.parent / "export.zip"
        if export.is_dir():
            push_tree(self.fs, export, f"{self.parent}/export")
        if zipped.is_file():
            self.fs.put_file(str(zipped), f"{self.parent}/export.zip")
        push_tree(self.fs, result, self.out, last=("zarr.json",))
        return self.fs.unstrip_protocol(self.out)

    def in_store(self, exc: CaptureError, folder: str | Path) -> CaptureError:
        """``exc`` with the paths of the staged capture ``folder`` as the store's URLs (the copies go away)."""
        base = self.fs.unstrip_protocol(self.campaign)

        def url(path) -> str:
            try:
                return f"{base}/{Path(path).relative_to(folder).as_posix()}"
            except ValueError:  # not a staged file
                return str(path)

        return CaptureError([Problem(url(p.path), p.message, p.line) for p in exc.problems])

    def cleanup(self) -> None:
        shutil.rmtree(self.scratch, ignore_errors=True)


def finished_result(path: Path) -> bool:
    """Is there a readable result at ``path`` (an earlier attempt's, to reuse)?"""
    if not path.exists():
        return False
    try:
        open_result(path)
        return True
    except Exception:  # not (yet) a readable result: run the job
        return False


def finished_in_store(url: str, store: JobStore) -> bool:
    """Is the mosaic at ``url`` whole (its root attrs, written last, say it is a result)?"""
    try:
        open_store_result(url, store.options)
        return True
    except FormatError:
        return False
