"""Where the service keeps files, and the checks every name and archive passes before it is stored.

Layout under ``data_dir``::

    institutions/<institution>/campaigns/<campaign>/capture/campaign.json
    institutions/<institution>/campaigns/<campaign>/capture/<tile>/<file>      (a capture set)
    institutions/<institution>/campaigns/<campaign>/jobs/<job>/result          (run_campaign's out)
    uploads/<upload>.part                                                      (tus uploads in flight)
    tmp/                                                                       (staging, same file system)

Files are written to a temporary sibling and renamed into place, so nothing half-written is ever
at a final path; a refused request leaves nothing behind.

With ``storage_url`` (``TESSERA_STORAGE_URL``, an fsspec URL such as ``s3://bucket/prefix``,
``memory://x`` or ``file:///shared``) the same layout (``institutions/...``) lives under that URL
instead: files are staged on local disk (``tmp/``, tus ``uploads/*.part``, which need appends) and
then put into the store as whole objects, so a reader never sees half an object. The routes keep
computing the paths under ``data_dir``; :class:`Storage` maps them to the store (:meth:`Storage.url_of`).
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from urllib.parse import quote

from pipeline.errors import TesseraError
from pipeline.io.atomic import write_text_atomic
from storage.store import fetch_tree, open_store

CHUNK = 1024 * 1024
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+()\- ]{0,254}$")
_TILE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


class UploadRefused(TesseraError):
    """An upload breaks a rule (name, size, archive content); ``status`` is the HTTP code to send."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.status = status


def check_file_name(name: str | None) -> str:
    """Return ``name`` if it is a plain file name (no directory part, no traversal); raise otherwise."""
    if not name:
        raise UploadRefused("file name is empty: give every file a plain name such as img_000.tif")
    if "\x00" in name or "/" in name or "\\" in name or name in (".", ".."):
        raise UploadRefused(
            f"file name {name!r} has a directory part or traversal: send plain names without '/', '\\' or '..'"
        )
    if not _NAME.match(name) or name.endswith((" ", ".")):
        raise UploadRefused(
            f"file name {name!r} is not allowed: use letters, digits and . _ - + ( ) (not starting with '.')"
        )
    return name


def check_tile_name(name: str) -> str:
    if not _TILE.match(name or ""):
        raise UploadRefused(
            f"tile name {name!r} is not allowed: use 1-64 letters, digits, '.', '_' or '-' (not starting with '.')",
            status=422,
        )
    return name


@dataclass(frozen=True)
class StoredFile:
    """A file staged in the temp area: its final name, size and SHA-256."""

    name: str
    temp: Path
    size: int
    sha256: str


class Storage:
    """Paths of the service's files under one data directory."""

    def __init__(self, data_dir: Path, url: str | None = None, options: dict | None = None,
                 scratch: Path | None = None):
        self.root = Path(data_dir).resolve()
        self.tmp.mkdir(parents=True, exist_ok=True)
        self.uploads.mkdir(parents=True, exist_ok=True)
        self.url = url or None
        self.options = dict(options or {})
        if self.url and self.url.startswith(("file:", "local:")):
            self.options.setdefault("auto_mkdir", True)  # object stores have no folders; a file system has
        self.scratch = Path(scratch) if scratch else self.root / "scratch"
        self.fs = None
        if self.url:
            self.fs, base = open_store(self.url, self.options)
            self.base = base.rstrip("/")

    @property
    def remote(self) -> bool:
        """True when the files live in an fsspec store (``storage_url``), not under ``data_dir``."""
        return self.fs is not None

    def store_path(self, path: Path) -> str:
        """The fsspec path (no protocol) in the store of a path under ``data_dir``."""
        rel = Path(path).relative_to(self.root).as_posix()
        return f"{self.base}/{rel}" if rel != "." else self.base

    def url_of(self, path: Path) -> str:
        """The full URL in the store of a path under ``data_dir`` (what jobs and results record)."""
        return self.fs.unstrip_protocol(self.store_path(path))

    # ----------------------------------------------------------------- operations, local or in the store

    def place(self, staged: StoredFile, directory: Path) -> None:
        """Put a staged file at ``directory / name``: a rename on local disk, one whole object in a store."""
        if not self.remote:
            place(staged, directory)
            return
        self.fs.put_file(str(staged.temp), f"{self.store_path(directory)}/{staged.name}")
        staged.temp.unlink(missing_ok=True)

    def unlink(self, path: Path) -> None:
        if not self.remote:
            Path(path).unlink(missing_ok=True)
            return
        try:
            self.fs.rm_file(self.store_path(path))
        except FileNotFoundError:
            pass

    def remove_tree(self, path: Path) -> None:
        if not self.remote:
            remove_tree(path)
            return
        try:
            self.fs.rm(self.store_path(path), recursive=True)
        except FileNotFoundError:
            pass

    def write_text(self, path: Path, text: str) -> None:
        """Write a small text file atomically (temp sibling + rename; one object in a store)."""
        if self.remote:
            self.fs.pipe_file(self.store_path(path), text.encode())
            return
        write_text_atomic(path, text)

    @contextmanager
    def local_copy(self, path: Path) -> Iterator[Path]:
        """A folder under ``data_dir`` as a local folder: itself, or a scratch copy from the store (removed after)."""
        if not self.remote:
            yield Path(path)
            return
        self.scratch.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix="copy-", dir=self.scratch))
        try:
            local = tmp / Path(path).name
            local.mkdir()
            fetch_tree(self.fs, self.store_path(path), local)
            yield local
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def stream(self, path: Path | str, *, filename: str | None = None, media_type: str | None = None,
               headers: dict | None = None):
        """A streaming HTTP response of one file in the store.

        Raises
        ------
        FileNotFoundError
            It is not there (the route says 404 in its own words).
        """
        from fastapi.responses import StreamingResponse  # lazy: fastapi.responses, loaded when stream() runs

        where = self.store_path(path) if isinstance(path, Path) else path
        try:
            size = self.fs.size(where)
            fh = self.fs.open(where, "rb")
        except (FileNotFoundError, IsADirectoryError):
            raise FileNotFoundError(f"{PurePosixPath(where).name!r} not found") from None

        def body() -> Iterator[bytes]:
            with fh:
                yield from file_chunks(fh)

        extra = {"Content-Length": str(size), **(headers or {})}
        if filename:
            extra["Content-Disposition"] = f"attachment; filename*=utf-8''{quote(filename)}"
        return StreamingResponse(body(), media_type=media_type or "application/octet-stream", headers=extra)

    def job_store(self) -> dict | None:
        """What a job task needs to reach the store from another machine (None: local disk)."""
        if not self.remote:
            return None
        return {"url": self.url, "options": self.options, "scratch": str(self.scratch)}

    @property
    def tmp(self) -> Path:
        return self.root / "tmp"

    @property
    def uploads(self) -> Path:
        return self.root / "uploads"

    def campaign_dir(self, institution_id: str, campaign_id: str) -> Path:
        return self.root / "institutions" / institution_id / "campaigns" / campaign_id

    def capture_dir(self, institution_id: str, campaign_id: str) -> Path:
        return self.campaign_dir(institution_id, campaign_id) / "capture"

    def tile_dir(self, institution_id: str, campaign_id: str, tile: str) -> Path:
        return self.capture_dir(institution_id, campaign_id) / check_tile_name(tile)

    def job_dir(self, institution_id: str, campaign_id: str, job_id: str) -> Path:
        return self.campaign_dir(institution_id, campaign_id) / "jobs" / job_id

    def upload_part(self, upload_id: str) -> Path:
        return self.uploads / f"{upload_id}.part"

    def temp_path(self, suffix: str = "") -> Path:
        fd, name = tempfile.mkstemp(dir=self.tmp, suffix=suffix)
        os.close(fd)
        return Path(name)

    def stage_stream(self, name: str, chunks: Iterator[bytes], *, max_bytes: int) -> StoredFile:
        """Write ``chunks`` to a temp file, hashing; refuse (and delete) past ``max_bytes``."""
        temp = self.temp_path(".upload")
        digest = hashlib.sha256()
        size = 0
        try:
            with open(temp, "wb") as fh:
                for chunk in chunks:
                    size += len(chunk)
                    if size > max_bytes:
                        raise UploadRefused(
                            f"file {name!r} is larger than the limit of {max_bytes} bytes: split the upload "
                            "or ask the operator to raise TESSERA_MAX_FILE_BYTES",
                            status=413,
                        )
                    digest.update(chunk)
                    fh.write(chunk)
        except BaseException:
            temp.unlink(missing_ok=True)
            raise
        return StoredFile(name, temp, size, digest.hexdigest())


def file_chunks(fh, size: int = CHUNK) -> Iterator[bytes]:
    while chunk := fh.read(size):
        yield chunk


def place(staged: StoredFile, directory: Path) -> Path:
    """Move a staged file to ``directory / name`` atomically (same file system)."""
    directory.mkdir(parents=True, exist_ok=True)
    final = directory / staged.name
    os.replace(staged.temp, final)
    return final


def discard(staged: list[StoredFile]) -> None:
    for s in staged:
        s.temp.unlink(missing_ok=True)


def remove_tree(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)
