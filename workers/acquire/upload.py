"""Hand-over: a finished capture set goes to the service as one resumable (tus) upload.

The set is packed into a zip (the images named in its ``.lp``, the ``.lp`` and ``capture.json``;
members stored, not compressed, and dated 1980-01-01 so the same set always gives the same bytes)
and sent with the tus client ``tuspy`` to the service's ``/uploads`` route with the metadata
``campaign``, ``tile``, ``filename``, ``archive=1`` and the zip's ``sha256``
(``api/routes/uploads.py``). A cut connection is resumed from the offset the server reports
(``HEAD``), up to ``retries`` times per chunk, and a failed run resumes the same upload when run
again: the upload's address is kept in ``<set>.upload/`` beside the set until it completes.

The target is the tile's URL, ``http(s)://HOST/api/v1/campaigns/<campaign id>/tiles/<tile name>``,
and the key an institution key (``X-API-Key``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import unquote, urlsplit, urlunsplit

from tusclient.exceptions import TusCommunicationError

from pipeline.errors import ParameterError, TesseraError
from pipeline.io.capture import CAPTURE_JSON, open_capture

log = logging.getLogger(__name__)

CHUNK = 4 * 1024 * 1024


class UploadError(TesseraError):
    """The service refused the set, or could not be reached after every retry."""


@dataclass(frozen=True)
class Target:
    """Where a set goes: the service's uploads URL, the campaign id and the tile name."""

    uploads: str
    campaign: str
    tile: str


def parse_target(url: str) -> Target:
    """``.../api/v1/campaigns/<id>/tiles/<name>`` -> :class:`Target` (``ParameterError`` if not)."""
    parts = urlsplit(url)
    segs = [unquote(s) for s in parts.path.rstrip("/").split("/")]
    if parts.scheme not in ("http", "https") or len(segs) < 4 or segs[-4] != "campaigns" or segs[-2] != "tiles":
        raise ParameterError(f"--upload {url}: give the tile's URL, "
                             "http(s)://HOST/api/v1/campaigns/CAMPAIGN_ID/tiles/TILE")
    base = "/".join(parts.path.rstrip("/").split("/")[:-4])
    uploads = urlunsplit((parts.scheme, parts.netloc, base + "/uploads", "", ""))
    return Target(uploads=uploads, campaign=segs[-3], tile=segs[-1])


def pack_set(capture: Path, archive: Path) -> Path:
    """Zip the capture set's own files (validated first by ``open_capture``), reproducibly."""
    cs = open_capture(capture, decode=False)
    members = [Path(f) for f in cs.files] + sorted(Path(capture).glob("*.lp"))
    if (Path(capture) / CAPTURE_JSON).exists():
        members.append(Path(capture) / CAPTURE_JSON)
    tmp = archive.with_name(f".{archive.name}.tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
        for m in members:
            info = zipfile.ZipInfo(m.name, date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            zf.writestr(info, m.read_bytes())
    tmp.replace(archive)
    return archive


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


@dataclass
class UploadReport:
    url: str
    bytes: int
    attempts: int


def upload_set(capture: str | Path, url: str, *, api_key: str, retries: int = 5, retry_delay: float = 2.0,
               chunk_size: int = CHUNK, progress=None) -> UploadReport:
    """Send the set ``capture`` to the tile at ``url`` as one resumable upload.

    Parameters
    ----------
    capture : path
        A capture set (validated before anything is sent).
    url : str
        The tile's URL (:func:`parse_target`).
    api_key : str
        An institution key of the service.
    retries : int
        Attempts after a failure, each resuming from the server's offset.
    retry_delay : float
        Seconds between attempts.
    chunk_size : int
        Bytes per PATCH.
    """
    import requests  # lazy: requests, loaded when upload_set() runs
    from tusclient import client as tus  # lazy: tusclient, loaded when upload_set() runs
    from tusclient.storage.filestorage import FileStorage  # lazy: tusclient.storage.filestorage, loaded when upload_set() runs

    if not api_key:
        raise ParameterError("--api-key is missing (or set TESSERA_API_KEY): the service needs an institution key")
    target = parse_target(url)
    capture = Path(capture)
    work = capture.with_name(capture.name + ".upload")
    work.mkdir(exist_ok=True)
    archive = pack_set(capture, work / f"{capture.name}.zip")
    size = archive.stat().st_size
    meta = {"campaign": target.campaign, "tile": target.tile, "filename": archive.name, "archive": "1",
            "sha256": _sha256(archive)}
    storage = FileStorage(str(work / "tus.json"))
    client = tus.TusClient(target.uploads, headers={"X-API-Key": api_key})
    attempt = 0
    try:
        while True:
            attempt += 1
            try:
                uploader = client.uploader(str(archive), chunk_size=chunk_size, metadata=meta, retries=retries,
                                           retry_delay=retry_delay, store_url=True, url_storage=storage)
                if uploader.url is None:
                    uploader.set_url(uploader.create_url())
                    uploader.offset = 0
                while uploader.offset < size:
                    uploader.upload_chunk()
                    if progress:
                        progress(uploader.offset / size, f"uploaded {uploader.offset} of {size} bytes")
                break
            except (TusCommunicationError, requests.RequestException) as exc:
                status = getattr(exc, "status_code", None)
                detail = _detail(exc)
                if status is not None and 400 <= status < 500 and status not in (409, 423, 429, 460):
                    raise UploadError(f"--upload {url}: the service refused the set ({status}: {detail})") from None
                if attempt > retries:
                    raise UploadError(f"--upload {url}: failed after {attempt} attempts ({detail}); run the same "
                                      "command again to resume the upload") from None
                log.warning("upload interrupted (%s); resuming in %.0f s", detail, retry_delay)
                time.sleep(retry_delay)
    finally:
        storage._db.close()
    shutil.rmtree(work, ignore_errors=True)
    return UploadReport(url=uploader.url, bytes=size, attempts=attempt)


def _detail(exc) -> str:
    content = getattr(exc, "response_content", None)
    if content:
        try:
            return json.loads(content).get("detail", str(content))
        except Exception:  # not JSON: show it as it is
            return str(content)[:200]
    return str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
