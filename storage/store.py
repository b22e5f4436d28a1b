"""The storage floor: every byte tessera moves to or from a store, below the service and the workers.

A store is an fsspec file system (a shared folder, S3, memory) named by a URL. This module opens
it (:func:`open_store`, :func:`store_fs`), turns URLs into its paths (:func:`store_path`), copies
folder trees in and out (:func:`fetch_tree`, :func:`push_tree`), and retries calls while the store
does not answer: a call that fails with a connection-level error is retried with back-off for
:data:`STORE_RETRY_SECONDS` in all (``TESSERA_STORE_RETRY_SECONDS`` in the environment may set
it); after that it fails with one :class:`StoreUnavailable` line. A missing key or a refused
request is not retried. Only fsspec's public API is used.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Mapping
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from pipeline.errors import ParameterError, TesseraError
from pipeline.io.checksum import crc32

logger = logging.getLogger(__name__)

__all__ = ["STORE_RETRY_SECONDS", "StoreUnavailable", "with_retries", "open_store", "store_fs", "store_path", "is_url",
           "fetch_tree", "push_tree", "fetch", "file_crc"]

#: how long store calls are retried after connection errors before the task gives up
STORE_RETRY_SECONDS = 60.0


class StoreUnavailable(TesseraError):
    """The object store did not answer for :data:`STORE_RETRY_SECONDS`."""


def _transient(exc: BaseException) -> bool:
    """A connection-level failure (worth retrying), not a missing key or a refused request."""
    if isinstance(exc, (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError)):
        return False
    names = {c.__name__ for c in type(exc).__mro__}
    return bool(names & {"ConnectionError", "TimeoutError", "EndpointConnectionError", "ConnectTimeoutError",
                         "ReadTimeoutError", "ClientConnectorError", "ServerDisconnectedError",
                         "ClientOSError", "ConnectionClosedError"}) or (
        isinstance(exc, OSError) and exc.errno is None and "connect" in str(exc).lower())


def with_retries(call: Callable[[], Any], what: str, *, seconds: float | None = None) -> Any:
    """``call()``, retried with back-off (0.5 s doubling to 8 s) while it fails with a connection error."""
    limit = seconds if seconds is not None else float(os.environ.get("TESSERA_STORE_RETRY_SECONDS",
                                                                      STORE_RETRY_SECONDS))
    start = time.monotonic()
    delay = 0.5
    tries = 0
    while True:
        tries += 1
        try:
            return call()
        except Exception as exc:
            if not _transient(exc):
                raise
            waited = time.monotonic() - start
            if waited + delay > limit:
                raise StoreUnavailable(
                    f"{what}: the object store did not answer ({type(exc).__name__}: {str(exc)[:200]}) for "
                    f"{waited:.0f} s over {tries} attempts; check the store, then re-run the job "
                    "(finished tiles are kept)") from None
            logger.warning("%s: %s; retrying in %.1f s", what, type(exc).__name__, delay)
            time.sleep(delay)
            delay = min(delay * 2, 8.0)


def store_fs(store: Mapping[str, Any]):
    """The fsspec file system of a job's store mapping (url, options)."""
    from fsspec.core import url_to_fs  # lazy: fsspec, for the commands and jobs that use a store

    fs, _ = url_to_fs(store["url"], **dict(store.get("options") or {}))
    return fs


def store_path(url: str | os.PathLike) -> str:
    """The path inside its file system of a store URL (``s3://bucket/x`` -> ``bucket/x``); a path is kept."""
    from fsspec.core import strip_protocol  # lazy: fsspec, for the commands and jobs that use a store

    return strip_protocol(str(url)) if is_url(url) else str(url)



def open_store(url: str, options: dict | None = None):
    """The fsspec file system and root path of ``storage_url``; a bad URL is one clear ParameterError."""
    from fsspec.core import url_to_fs  # lazy: fsspec.core, loaded when open_store() runs

    try:
        return url_to_fs(url, **dict(options or {}))
    except (ValueError, ImportError, TypeError) as exc:
        raise ParameterError(f"TESSERA_STORAGE_URL {url!r}: {exc}: give an fsspec URL such as "
                             "s3://bucket/prefix (pip install s3fs), memory://name or file:///path") from None


def is_url(path: str | os.PathLike) -> bool:
    """True for an fsspec URL (``s3://...``), as jobs record their results in a store."""
    return "://" in str(path)


def fetch_tree(fs, source: str, local: Path) -> list[Path]:
    """Copy every file under ``source`` (an fsspec path) into the local folder ``local``."""
    source = source.rstrip("/")
    fs.invalidate_cache(source)  # another process may have written there since this instance listed it
    got = []
    try:
        found = fs.find(source)
    except FileNotFoundError:
        found = []
    for path in found:
        rel = path[len(source):].lstrip("/") if path.startswith(source) else PurePosixPath(path).name
        target = local.joinpath(*PurePosixPath(rel).parts)
        target.parent.mkdir(parents=True, exist_ok=True)
        got.append(target)
    if found:  # one call: an object store's requests go concurrently (fsspec's async file systems)
        fs.get(found, [str(t) for t in got])
    return got


def push_tree(fs, local: Path, target: str, *, last: tuple[str, ...] = ()) -> int:
    """Put every file of the local folder ``local`` under ``target``; the relative paths in ``last`` go last.

    A zarr group is readable once its root ``zarr.json`` exists, so uploading that last means a
    reader (or a re-run looking for a finished result) never opens a half-uploaded result.
    """
    target = target.rstrip("/")
    files = sorted(p for p in Path(local).rglob("*") if p.is_file())
    rel = [p.relative_to(local).as_posix() for p in files]
    for batch in ([i for i in range(len(files)) if rel[i] not in last], [i for i in range(len(files)) if rel[i] in last]):
        if batch:  # one call per batch: an object store's requests go concurrently
            fs.put([str(files[i]) for i in batch], [f"{target}/{rel[i]}" for i in batch])
    return len(files)


def fetch(fs, source: str, local: Path, seconds: float | None = None) -> list[Path]:
    """Every file under the store path ``source`` copied into the local folder ``local`` (retried)."""
    return with_retries(lambda: fetch_tree(fs, source, local), f"fetching {fs.unstrip_protocol(source)}",
                        seconds=seconds)


def file_crc(path: Path) -> int:
    """CRC-32 of a file's bytes."""
    return crc32(np.fromfile(path, dtype=np.uint8))
