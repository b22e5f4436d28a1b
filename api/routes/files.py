"""Files of a tile: many files in one multipart request, or one zip / tar archive.

Large files go through the resumable uploads (:mod:`api.routes.uploads`, tus 1.0). Every name is
checked before anything is written; a refused request leaves nothing stored.
"""

from __future__ import annotations

import contextlib
import json

from fastapi import APIRouter, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse
from sqlalchemy import func, select
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException

from api import crud, models
from api.deps import CurrentInstitution, SessionDep, SettingsDep, StorageDep
from api.limits import BodyTooSlow, decimal
from api.schemas.campaigns import FilePublic, FilesPublic
from api.archives import Limits, stage_archive
from api.storage import StoredFile, UploadRefused, check_file_name, discard, file_chunks

router = APIRouter(prefix="/campaigns/{campaign_id}/tiles/{tile}", tags=["files"])

_MULTIPART = {
    "requestBody": {
        "required": True,
        "content": {"multipart/form-data": {"schema": {
            "type": "object",
            "properties": {
                "files": {"type": "array", "items": {"type": "string", "format": "binary"}},
                "checksums": {"type": "string", "description": 'JSON {"name": "sha256 hex"} to verify'},
            },
            "required": ["files"],
        }}},
    }
}
_ARCHIVE = {
    "requestBody": {
        "required": True,
        "content": {"multipart/form-data": {"schema": {
            "type": "object",
            "properties": {"archive": {"type": "string", "format": "binary"}},
            "required": ["archive"],
        }}},
    }
}


@contextlib.asynccontextmanager
async def _closing(form):
    try:
        yield form
    finally:
        await form.close()


def _check_length(request: Request, limit: int) -> None:
    length = request.headers.get("content-length")
    if length is not None and (decimal(length) or 0) > limit:
        raise HTTPException(413, detail=f"request of {length} bytes is larger than the limit of {limit} bytes: "
                                        "send fewer files per request or use the resumable uploads (/uploads)")


def stored_bytes(session, institution_id: str, *, except_upload: str | None = None) -> int:
    """Bytes the institution stores: its files and the announced length of its incomplete uploads."""
    files = session.scalar(select(func.coalesce(func.sum(models.File.size), 0))
                           .join(models.Tile, models.File.tile_id == models.Tile.id)
                           .join(models.Campaign, models.Tile.campaign_id == models.Campaign.id)
                           .where(models.Campaign.institution_id == institution_id))
    q = select(func.coalesce(func.sum(models.Upload.length), 0)).where(
        models.Upload.institution_id == institution_id, models.Upload.completed_at.is_(None))
    if except_upload is not None:
        q = q.where(models.Upload.id != except_upload)
    return int(files) + int(session.scalar(q))


def check_stored_bytes(session, settings, institution, adding: int, *, except_upload: str | None = None) -> None:
    """403 when ``adding`` more bytes would take the institution past ``max_stored_bytes``."""
    have = stored_bytes(session, institution.id, except_upload=except_upload)
    if have + adding > settings.max_stored_bytes:
        raise HTTPException(403, detail=f"quota: the institution stores {have} bytes; {adding} more would pass "
                                        f"the limit of {settings.max_stored_bytes} (max_stored_bytes): delete "
                                        "campaigns or files first")


def commit_files(session, storage, settings, institution, campaign, tile, staged: list[StoredFile], *,
                 upload_id: str | None = None) -> list:
    """Move staged files into the tile and record them; refuse (discarding them) past the tile's file
    limit or the institution's stored bytes (``upload_id``: the upload they come from, not counted)."""
    try:
        crud.lock_institution(session, institution.id)  # quota and frozen-tile checks exact across servers
        crud.refuse_if_busy(session, campaign)  # a job submitted while these bytes arrived froze the tile
        session.refresh(tile)
        existing = {f.name: f for f in tile.files}
        count = len(set(existing) | {s.name for s in staged})
        if count > settings.max_files_per_tile:
            raise HTTPException(413, detail=f"tile {tile.name!r} would hold {count} files, more than the "
                                            f"limit of {settings.max_files_per_tile}")
        replaced = sum(existing[s.name].size for s in staged if s.name in existing)
        check_stored_bytes(session, settings, institution, sum(s.size for s in staged) - replaced,
                           except_upload=upload_id)
        directory = storage.tile_dir(institution.id, campaign.id, tile.name)
        rows = []
        for s in staged:
            storage.place(s, directory)
            row = existing.get(s.name)
            if row is None:
                row = models.File(tile_id=tile.id, name=s.name, size=s.size, sha256=s.sha256)
                session.add(row)
            else:
                row.size, row.sha256 = s.size, s.sha256
            rows.append(row)
        session.commit()
        return [FilePublic.model_validate(r) for r in rows]
    finally:
        discard(staged)


def _lookup(session, institution, campaign_id, tile):
    campaign = crud.get_campaign(session, institution, campaign_id)
    crud.refuse_if_busy(session, campaign)
    return campaign, crud.get_tile(session, campaign, tile)


async def _upload_form(request: Request, settings, session, institution, campaign_id: str, tile: str, *,
                       max_files: int, max_fields: int):
    """``(campaign, tile row, multipart form)`` of an upload request: a body over the request limit
    or more files than ``max_files`` is a 413 (starlette refuses too many files with a 400), another
    malformed form a 400, a body sent too slowly its 408."""
    _check_length(request, settings.max_request_bytes)
    campaign, row = await run_in_threadpool(_lookup, session, institution, campaign_id, tile)
    try:
        form = await request.form(max_files=max_files, max_fields=max_fields)
    except BodyTooSlow:  # the client's pace (408), as it is
        raise
    except StarletteHTTPException as exc:
        status = exc.status_code if exc.status_code == 413 else 413 if "files" in str(exc.detail).lower() else 400
        raise HTTPException(status, detail=str(exc.detail)) from None
    return campaign, row, form


async def _staged(stage) -> list[StoredFile]:
    """``stage()`` in a worker thread (a refused upload is said by the service's error table)."""
    return await run_in_threadpool(stage)


async def _committed(session, storage, settings, institution, campaign, row, staged) -> FilesPublic:
    """The staged files moved into the tile and recorded (:func:`commit_files`), as the response."""
    data = await run_in_threadpool(commit_files, session, storage, settings, institution, campaign, row, staged)
    return FilesPublic(data=data, count=len(data))


@router.post("/files", status_code=201, response_model=FilesPublic, openapi_extra=_MULTIPART)
async def upload_files(campaign_id: str, tile: str, request: Request, institution: CurrentInstitution,
                       session: SessionDep, storage: StorageDep, settings: SettingsDep) -> FilesPublic:
    """Upload many files into a tile (form field ``files``, repeated); optional ``checksums`` to verify."""
    campaign, row, form = await _upload_form(request, settings, session, institution, campaign_id, tile,
                                             max_files=settings.max_files_per_request, max_fields=20)
    async with _closing(form):
        uploads = [f for f in form.getlist("files") if isinstance(f, UploadFile)]
        if not uploads:
            raise HTTPException(422, detail="no files: send them as repeated multipart field 'files'")
        try:
            checksums = json.loads(form.get("checksums") or "{}")
            if not isinstance(checksums, dict):
                raise ValueError("not an object")
        except ValueError as exc:
            raise HTTPException(422, detail=f"field 'checksums' must be a JSON object name -> sha256 ({exc})") from None
        names = [check_file_name(f.filename) for f in uploads]
        if len(set(names)) != len(names):
            raise HTTPException(400, detail="the same file name is sent twice in one request")
        unknown = set(checksums) - set(names)
        if unknown:
            raise HTTPException(422, detail=f"checksums given for files not sent: {sorted(unknown)}")

        def stage() -> list[StoredFile]:
            staged: list[StoredFile] = []
            try:
                total = 0
                for f in uploads:
                    f.file.seek(0)
                    s = storage.stage_stream(f.filename, file_chunks(f.file), max_bytes=settings.max_file_bytes)
                    staged.append(s)
                    total += s.size
                    if total > settings.max_request_bytes:
                        raise UploadRefused(f"request is larger than the limit of {settings.max_request_bytes} "
                                            "bytes: use the resumable uploads (/uploads)", status=413)
                    want = checksums.get(s.name)
                    if want is not None and str(want).lower() != s.sha256:
                        raise UploadRefused(f"file {s.name!r}: SHA-256 is {s.sha256}, not {want}: "
                                            "the file was damaged in transit, upload it again", status=460)
            except BaseException:
                discard(staged)
                raise
            return staged

        staged = await _staged(stage)
    return await _committed(session, storage, settings, institution, campaign, row, staged)


@router.post("/archive", status_code=201, response_model=FilesPublic, openapi_extra=_ARCHIVE)
async def upload_archive(campaign_id: str, tile: str, request: Request, institution: CurrentInstitution,
                         session: SessionDep, storage: StorageDep, settings: SettingsDep) -> FilesPublic:
    """Upload one zip or tar(.gz/.bz2/.xz) archive of a capture set (flat, or in one top folder)."""
    campaign, row, form = await _upload_form(request, settings, session, institution, campaign_id, tile,
                                             max_files=1, max_fields=5)
    async with _closing(form):
        archive = form.get("archive")
        if not isinstance(archive, UploadFile):
            raise HTTPException(422, detail="no archive: send it as multipart field 'archive'")
        display = archive.filename or "archive"

        def stage() -> list[StoredFile]:
            archive.file.seek(0)
            packed = storage.stage_stream("archive", file_chunks(archive.file), max_bytes=settings.max_request_bytes)
            try:
                return stage_archive(storage, packed.temp, display, Limits.of(settings))
            finally:
                packed.temp.unlink(missing_ok=True)

        staged = await _staged(stage)
    return await _committed(session, storage, settings, institution, campaign, row, staged)


@router.get("/files", response_model=FilesPublic)
def list_files(campaign_id: str, tile: str, institution: CurrentInstitution, session: SessionDep) -> FilesPublic:
    campaign = crud.get_campaign(session, institution, campaign_id)
    row = crud.get_tile(session, campaign, tile)
    return FilesPublic(data=[FilePublic.model_validate(f) for f in row.files], count=len(row.files))


def _file(session, institution, campaign_id, tile, name) -> tuple[models.Campaign, models.Tile, models.File]:
    campaign = crud.get_campaign(session, institution, campaign_id)
    row = crud.get_tile(session, campaign, tile)
    f = session.scalar(select(models.File).where(models.File.tile_id == row.id, models.File.name == name))
    if f is None:
        raise HTTPException(404, detail=f"file {name!r} not found in tile {tile!r}")
    return campaign, row, f


@router.get("/files/{name}")
def download_file(campaign_id: str, tile: str, name: str, institution: CurrentInstitution, session: SessionDep,
                  storage: StorageDep) -> FileResponse:
    campaign, row, f = _file(session, institution, campaign_id, tile, name)
    path = storage.tile_dir(institution.id, campaign.id, row.name) / f.name
    if storage.remote:
        try:
            return storage.stream(path, filename=f.name, headers={"X-Checksum-SHA256": f.sha256})
        except FileNotFoundError as exc:
            raise HTTPException(404, detail=str(exc)) from None
    return FileResponse(path, filename=f.name, headers={"X-Checksum-SHA256": f.sha256})


@router.delete("/files/{name}", status_code=204)
def delete_file(campaign_id: str, tile: str, name: str, institution: CurrentInstitution, session: SessionDep,
                storage: StorageDep) -> None:
    campaign, row, f = _file(session, institution, campaign_id, tile, name)
    crud.refuse_if_busy(session, campaign)
    session.delete(f)
    session.commit()
    storage.unlink(storage.tile_dir(institution.id, campaign.id, row.name) / f.name)
