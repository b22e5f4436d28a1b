"""Resumable uploads: the tus protocol 1.0.0, core + creation + termination + checksum extensions.

A client creates an upload with ``POST /uploads`` (headers ``Upload-Length`` and ``Upload-Metadata``
with base64 values of ``campaign`` (id), ``tile`` (name), ``filename`` and optionally ``sha256`` (hex
of the whole file) and ``archive`` (``1``: the file is a zip / tar of the tile's capture set, checked
and unpacked into the tile when complete)), then sends the bytes with ``PATCH`` (``Upload-Offset``, content type
``application/offset+octet-stream``, optional ``Upload-Checksum: sha1|sha256|md5 <base64>`` of the
chunk). After a cut connection, ``HEAD`` gives the offset the server has, and the client continues
from there: bytes that arrived before the cut are kept (unless the chunk carried a checksum, then
the chunk is dropped whole). When the last byte arrives the whole-file SHA-256 is checked and the
file moves into its tile. One PATCH at a time holds an upload, across every server process on the
database (:class:`Lease`: a compare-and-set on the upload's row); another gets 409. See
https://tus.io/protocols/resumable-upload.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import os
import secrets
import time
from datetime import datetime, timedelta, timezone
from functools import partial

from fastapi import APIRouter, HTTPException, Request, Response
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import func, or_, select, update
from starlette.requests import ClientDisconnect

from api import crud, models
from api.deps import CurrentInstitution, SessionDep, SettingsDep, StorageDep, public_base
from api.limits import BodyTooSlow, decimal
from api.routes.files import check_stored_bytes, commit_files
from api.archives import Limits, stage_archive
from api.storage import StoredFile, UploadRefused, check_file_name
from api.uploads import upload_expires

router = APIRouter(prefix="/uploads", tags=["uploads"])

TUS_VERSION = "1.0.0"
ALGORITHMS = {"sha1": hashlib.sha1, "sha256": hashlib.sha256, "md5": hashlib.md5}
def _tus_headers(**extra: str) -> dict[str, str]:
    return {"Tus-Resumable": TUS_VERSION, "Cache-Control": "no-store", **extra}


def _check_version(request: Request) -> None:
    if request.headers.get("tus-resumable") != TUS_VERSION:
        raise HTTPException(412, detail=f"send header Tus-Resumable: {TUS_VERSION}",
                            headers={"Tus-Version": TUS_VERSION})


def parse_metadata(header: str) -> dict[str, str]:
    """Parse ``Upload-Metadata`` (``key base64,key base64``)."""
    out: dict[str, str] = {}
    for item in filter(None, (p.strip() for p in header.split(","))):
        key, _, value = item.partition(" ")
        try:
            out[key] = base64.b64decode(value, validate=True).decode() if value else ""
        except (binascii.Error, UnicodeDecodeError):
            raise HTTPException(400, detail=f"Upload-Metadata {key!r}: value is not base64 of UTF-8 text") from None
    return out


@router.options("", status_code=204)
def tus_options(_institution: CurrentInstitution, settings: SettingsDep) -> Response:
    return Response(status_code=204, headers=_tus_headers(
        **{"Tus-Version": TUS_VERSION, "Tus-Extension": "creation,termination,checksum,expiration",
           "Tus-Max-Size": str(settings.max_file_bytes), "Tus-Checksum-Algorithm": ",".join(ALGORITHMS)}))


@router.post("", status_code=201)
def create_upload(request: Request, institution: CurrentInstitution, session: SessionDep, storage: StorageDep,
                  settings: SettingsDep) -> Response:
    _check_version(request)
    length = decimal(request.headers.get("upload-length"))
    if length is None:
        raise HTTPException(400, detail="send header Upload-Length with the file's size in bytes "
                                        "(deferred lengths are not supported)")
    meta = parse_metadata(request.headers.get("upload-metadata", ""))
    archive = meta.get("archive", "").lower() in ("1", "true", "yes")
    limit = settings.max_request_bytes if archive else settings.max_file_bytes
    if length > limit:
        raise HTTPException(413, detail=f"Upload-Length {length} is larger than the limit of {limit} bytes")
    missing = [k for k in ("campaign", "tile", "filename") if not meta.get(k)]
    if missing:
        raise HTTPException(400, detail=f"Upload-Metadata lacks {', '.join(missing)} (base64 values)")
    campaign = crud.get_campaign(session, institution, meta["campaign"])
    crud.refuse_if_busy(session, campaign)
    tile = crud.get_tile(session, campaign, meta["tile"])
    name = check_file_name(meta["filename"])  # a refused name: its status by the one table (api.errors)
    sha = meta.get("sha256", "").lower() or None
    if sha is not None and (len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha)):
        raise HTTPException(400, detail="Upload-Metadata sha256 must be 64 hex digits")
    key_id = request.state.api_key_id
    crud.lock_institution(session, institution.id)  # the key's count and the stored bytes exact across servers
    check_stored_bytes(session, settings, institution, length)
    open_uploads = session.scalar(select(func.count()).select_from(models.Upload).where(
        models.Upload.api_key_id == key_id, models.Upload.completed_at.is_(None)))
    if open_uploads >= settings.max_open_uploads:
        raise HTTPException(403, detail=f"quota: this API key has {open_uploads} incomplete uploads, the limit is "
                                        f"{settings.max_open_uploads} (max_open_uploads): finish or delete some "
                                        f"(idle ones are deleted after {settings.upload_idle_seconds:g} s)")
    upload = models.Upload(institution_id=institution.id, api_key_id=key_id, tile_id=tile.id, filename=name,
                           length=length, sha256=sha, archive=int(archive))
    session.add(upload)
    session.flush()
    storage.upload_part(upload.id).touch()
    session.commit()
    location = f"{public_base(request)}{settings.api_prefix}/uploads/{upload.id}"
    return Response(status_code=201, headers=_tus_headers(Location=location, **{
        "Upload-Offset": "0", "Upload-Expires": upload_expires(upload, settings)}))


@router.head("/{upload_id}")
def upload_offset(upload_id: str, request: Request, institution: CurrentInstitution,
                  session: SessionDep, settings: SettingsDep) -> Response:
    upload = crud.get_upload(session, institution, upload_id)
    extra = {} if upload.completed_at else {"Upload-Expires": upload_expires(upload, settings)}
    return Response(status_code=200, headers=_tus_headers(**{
        "Upload-Offset": str(upload.offset), "Upload-Length": str(upload.length), **extra}))


def _parse_checksum(header: str | None):
    if not header:
        return None
    algo, _, value = header.strip().partition(" ")
    if algo not in ALGORITHMS:
        raise HTTPException(400, detail=f"Upload-Checksum algorithm {algo!r} not supported: use "
                                        f"{', '.join(ALGORITHMS)}")
    try:
        return algo, base64.b64decode(value, validate=True)
    except binascii.Error:
        raise HTTPException(400, detail="Upload-Checksum value must be base64") from None


@router.patch("/{upload_id}", status_code=204)
async def upload_chunk(upload_id: str, request: Request, institution: CurrentInstitution, session: SessionDep,
                       storage: StorageDep, settings: SettingsDep) -> Response:
    _check_version(request)
    if request.headers.get("content-type", "").split(";")[0].strip() != "application/offset+octet-stream":
        raise HTTPException(415, detail="send the bytes with Content-Type: application/offset+octet-stream")
    checksum = _parse_checksum(request.headers.get("upload-checksum"))
    upload = await run_in_threadpool(crud.get_upload, session, institution, upload_id)
    tile = await run_in_threadpool(session.get, models.Tile, upload.tile_id)
    await run_in_threadpool(crud.refuse_if_busy, session, tile.campaign)
    if upload.completed_at is not None:
        raise HTTPException(409, detail=f"upload {upload_id} is complete already")
    offset = decimal(request.headers.get("upload-offset"))
    if offset is None:
        raise HTTPException(400, detail="send header Upload-Offset with the server's offset in ASCII digits (HEAD "
                                        "the upload to learn it)", headers=_tus_headers(**{"Upload-Offset": str(upload.offset)}))
    if offset != upload.offset:
        raise HTTPException(409, detail=f"Upload-Offset {offset} is not the server's offset "
                                        f"{upload.offset}: HEAD the upload and continue from there",
                            headers=_tus_headers(**{"Upload-Offset": str(upload.offset)}))
    start = offset
    await run_in_threadpool(session.commit)  # no connection held while the bytes arrive
    lease = Lease(session, upload_id, settings.upload_lease_seconds)
    if not await run_in_threadpool(lease.claim, start):
        have = await run_in_threadpool(session.scalar, select(models.Upload.offset).where(models.Upload.id == upload_id))
        if have is None:  # deleted meanwhile (expired, or by a DELETE)
            raise HTTPException(404, detail=f"upload {upload_id} not found")
        if have != start:
            raise HTTPException(409, detail=f"Upload-Offset {start} is not the server's offset {have}: "
                                            "HEAD the upload and continue from there",
                                headers=_tus_headers(**{"Upload-Offset": str(have)}))
        raise HTTPException(409, detail=f"upload {upload_id} is receiving another PATCH: wait, HEAD it and "
                                        "continue from its offset")
    chunk_file = storage.upload_part(upload.id).with_suffix(f".{lease.token}.chunk")
    try:
        received, slow = await _receive(request, chunk_file, upload, start, checksum, lease, settings)
        # the bytes land under the row lock of the compare-and-set that moves the offset: a PATCH that
        # lost its hold (stalled past upload_lease_seconds) writes nothing into the upload's file
        land = partial(_land, chunk_file, storage.upload_part(upload.id), start)
        if not await run_in_threadpool(lease.advance, start + received, land):
            raise HTTPException(409, detail=f"upload {upload_id}: this PATCH lost its hold on the upload (too "
                                            "slow): HEAD it and continue")
        await run_in_threadpool(session.refresh, upload)
        if slow is not None:  # the bytes that came are kept, as after a cut connection
            raise HTTPException(408, detail=slow.detail, headers=_tus_headers(
                **{"Upload-Offset": str(upload.offset), "Connection": "close"}))
        if upload.offset == upload.length:
            await run_in_threadpool(_finish, session, storage, settings, institution, upload)
        return Response(status_code=204, headers=_tus_headers(**{"Upload-Offset": str(upload.offset)}))
    finally:
        chunk_file.unlink(missing_ok=True)
        await run_in_threadpool(lease.release)


async def _receive(request: Request, chunk_file, upload: models.Upload, start: int, checksum, lease,
                   settings) -> tuple[int, BodyTooSlow | None]:
    """Write a PATCH's body to this PATCH's own ``chunk_file``: the bytes to keep (0 when a checksummed
    chunk was cut), and the 408 to answer when the body stopped or came too slowly (:mod:`api.limits`;
    the bytes received are kept, as when the connection is cut). Renews the lease while bytes arrive;
    409 when it was lost, 413 past Upload-Length, 460 on a checksum mismatch."""
    digest = ALGORITHMS[checksum[0]]() if checksum else None
    received = 0
    cut = False
    slow = None
    renew_at = time.monotonic() + settings.upload_lease_seconds / 3
    with open(chunk_file, "wb") as fh:
        try:
            async for chunk in request.stream():
                if start + received + len(chunk) > upload.length:
                    raise HTTPException(413, detail=f"more bytes than Upload-Length {upload.length}")
                fh.write(chunk)
                received += len(chunk)
                if digest:
                    digest.update(chunk)
                if time.monotonic() > renew_at:
                    renew_at = time.monotonic() + settings.upload_lease_seconds / 3
                    if not await run_in_threadpool(lease.renew):
                        raise HTTPException(409, detail=f"upload {upload.id}: this PATCH lost its hold on "
                                                        "the upload (too slow): HEAD it and continue")
        except ClientDisconnect:
            cut = True
        except BodyTooSlow as exc:
            cut, slow = True, exc
        await run_in_threadpool(_sync, fh)
    if digest is not None and (cut or digest.digest() != checksum[1]):
        if not cut:
            raise HTTPException(460, detail="Upload-Checksum does not match the chunk: chunk dropped, "
                                            "send it again", headers=_tus_headers(**{"Upload-Offset": str(start)}))
        return 0, slow
    return received, slow


def _land(chunk_file, part, start: int) -> None:
    """Put a received chunk at ``start`` of the upload's file (truncated there), durably (kernel copy)."""
    with open(chunk_file, "rb") as src, open(part, "r+b") as dst:
        dst.truncate(start)
        size = os.fstat(src.fileno()).st_size
        done = 0
        while done < size:
            n = os.copy_file_range(src.fileno(), dst.fileno(), size - done, done, start + done)
            if n == 0:
                break
            done += n
        _sync(dst)


class Lease:
    """One PATCH at a time per upload, across server processes: a compare-and-set on the upload's row.

    :meth:`claim` takes the upload only while its offset is the one the client sent and nobody else
    holds it (or their hold expired: a server that died mid-PATCH); the hold lasts
    ``upload_lease_seconds`` and is renewed while bytes arrive; :meth:`advance` moves the offset only
    if this PATCH still holds it, and the PATCH's bytes (received into its own chunk file) are copied
    into the upload's file under that update's lock. Each is one atomic ``UPDATE ... WHERE`` (SQLite
    and PostgreSQL).
    """

    def __init__(self, session, upload_id: str, seconds: float):
        self.session = session
        self.upload_id = upload_id
        self.seconds = seconds
        self.token = secrets.token_hex(16)

    def _update(self, *where, then=None, **values) -> bool:
        """One ``UPDATE ... WHERE``, committed at once (the session's connection goes back to the pool);
        ``then()`` runs before the commit when it matched, while the update holds the row's lock (the
        database's write lock on SQLite), so nobody can claim the upload meanwhile."""
        n = self.session.execute(update(models.Upload).where(models.Upload.id == self.upload_id, *where)
                                 .values(**values).execution_options(synchronize_session=False)).rowcount
        try:
            if n and then is not None:
                then()
        except BaseException:
            self.session.rollback()
            raise
        self.session.commit()
        return bool(n)

    def _until(self) -> datetime:
        return datetime.now(timezone.utc) + timedelta(seconds=self.seconds)

    def claim(self, offset: int) -> bool:
        U = models.Upload
        return self._update(U.offset == offset, U.completed_at.is_(None), or_(U.offset < U.length, U.length == 0),
                            or_(U.writer.is_(None), U.writer_until < datetime.now(timezone.utc)),
                            writer=self.token, writer_until=self._until())

    def renew(self) -> bool:
        return self._update(models.Upload.writer == self.token, writer_until=self._until())

    def advance(self, offset: int, then=None) -> bool:
        """Move the offset if this PATCH still holds the upload, running ``then()`` (landing the bytes)
        under the same lock."""
        return self._update(models.Upload.writer == self.token, then=then, offset=offset, writer_until=self._until(),
                            active_at=datetime.now(timezone.utc))

    def release(self) -> None:
        self.session.rollback()  # whatever the PATCH left unfinished (it committed all it keeps)
        self._update(models.Upload.writer == self.token, writer=None, writer_until=None)


def _sync(fh) -> None:
    fh.flush()
    os.fsync(fh.fileno())


def _finish(session, storage, settings, institution, upload: models.Upload) -> None:
    """All bytes are in: verify the whole-file SHA-256 and move the file into its tile."""
    part = storage.upload_part(upload.id)
    digest = hashlib.sha256()
    with open(part, "rb") as fh:
        while chunk := fh.read(1 << 20):
            digest.update(chunk)
    sha = digest.hexdigest()
    if upload.sha256 and sha != upload.sha256:
        upload.offset = 0
        with open(part, "r+b") as fh:
            fh.truncate(0)
        session.commit()
        raise HTTPException(460, detail=f"file {upload.filename!r}: SHA-256 is {sha}, not {upload.sha256}: "
                                        "the upload was reset to offset 0, send it again")
    tile = session.get(models.Tile, upload.tile_id)
    campaign = session.get(models.Campaign, tile.campaign_id)
    if upload.archive:
        try:
            staged = stage_archive(storage, part, upload.filename, Limits.of(settings))
        except UploadRefused as exc:
            session.delete(upload)
            session.commit()
            part.unlink(missing_ok=True)
            raise UploadRefused(f"{exc} (the upload was deleted)", exc.status) from None
        part.unlink(missing_ok=True)
    else:
        staged = [StoredFile(upload.filename, part, upload.length, sha)]
    try:
        commit_files(session, storage, settings, institution, campaign, tile, staged, upload_id=upload.id)
    except HTTPException as exc:  # refused (a limit of the tile or the institution): no zombie left behind
        session.rollback()
        session.delete(session.get(models.Upload, upload.id))
        session.commit()
        part.unlink(missing_ok=True)
        raise HTTPException(exc.status_code, detail=f"{exc.detail} (the upload was deleted)") from None
    upload.completed_at = datetime.now(timezone.utc)
    session.commit()


@router.delete("/{upload_id}", status_code=204)
def delete_upload(upload_id: str, request: Request, institution: CurrentInstitution, session: SessionDep,
                  storage: StorageDep) -> Response:
    _check_version(request)
    upload = crud.get_upload(session, institution, upload_id)
    storage.upload_part(upload.id).unlink(missing_ok=True)
    session.delete(upload)
    session.commit()
    return Response(status_code=204, headers=_tus_headers())
