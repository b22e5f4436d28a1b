"""Calls to an object store (fsspec) from the workers: retried while the store does not answer.

A call that fails with a connection-level error is retried with back-off for
:data:`STORE_RETRY_SECONDS` in all (the workers' environment may set
``TESSERA_STORE_RETRY_SECONDS``); after that it fails with one :class:`StoreUnavailable` line. A
missing key or a refused request is not retried.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from distributed import get_worker
from distributed.core import Status
from fsspec.core import url_to_fs

from api.storage import fetch_tree
from pipeline.errors import TesseraError
from pipeline.io.checksum import crc32

logger = logging.getLogger(__name__)

__all__ = ["STORE_RETRY_SECONDS", "StoreUnavailable", "with_retries", "store_fs", "fetch", "file_crc",
           "current_worker", "worker_closing"]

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
    fs, _ = url_to_fs(store["url"], **dict(store.get("options") or {}))
    return fs


def fetch(fs, source: str, local: Path, seconds: float | None = None) -> list[Path]:
    """Every file under the store path ``source`` copied into the local folder ``local`` (retried)."""
    return with_retries(lambda: fetch_tree(fs, source, local), f"fetching {fs.unstrip_protocol(source)}",
                        seconds=seconds)


def file_crc(path: Path) -> int:
    """CRC-32 of a file's bytes."""

    return crc32(np.fromfile(path, dtype=np.uint8))


def current_worker():
    """The dask worker running this task, or None (not on a dask worker)."""
    try:
        return get_worker()
    except ValueError:
        return None


def worker_closing() -> bool:
    """Is this task's dask worker closing (its scheduler gone, or told to stop)?

    A closing worker deletes its local directory, where a tile task's scratch is, while the task's
    thread may still run: what the task reads there from then on is not its result."""
    worker = current_worker()
    return worker is not None and worker.status in (Status.closing, Status.closing_gracefully, Status.closed,
                                                     Status.failed)
