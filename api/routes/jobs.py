"""Jobs: submit a campaign with parameters, follow progress, cancel, read the log.

Submitting checks every tile's capture set without decoding a pixel (:mod:`api.checks`; 422 listing
every problem; the checks that need pixels run in the job), writes the
campaign's ``campaign.json`` and queues the job; the work itself runs on dask (:mod:`api.jobs`).
"""

from __future__ import annotations

import json
import shutil
import tempfile
from datetime import datetime, timezone
from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import JSONResponse
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from api import crud, models
from api.callbacks import CallbackRefused, resolve
from api.checks import LocalTile, StoreTile, check_tile
from api.deps import CurrentInstitution, Limit, LogLimit, SessionDep, SettingsDep, Skip, StorageDep
from api.jobs.records import add_log
from api.schemas.jobs import JobCreate, JobLogPublic, JobLogsPublic, JobPublic, JobsPublic, job_public
from api.uploads import expire_uploads

router = APIRouter(tags=["jobs"])


def validate_campaign(session, storage, settings, institution, campaign) -> list[dict]:
    """Every problem found without decoding a pixel (:mod:`api.checks`), paths relative to the campaign.

    With an object store only the tiles' small text files are fetched, and of each image the bytes
    of its header."""
    if not storage.remote:
        return _problems(session, settings, campaign, lambda tile: LocalTile(
            storage.tile_dir(institution.id, campaign.id, tile)))
    storage.scratch.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix="check-", dir=storage.scratch))
    try:
        return _problems(session, settings, campaign, lambda tile: StoreTile(
            storage.fs, storage.store_path(storage.tile_dir(institution.id, campaign.id, tile)), scratch / tile))
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _problems(session, settings, campaign, tile_files) -> list[dict]:
    problems: list[dict] = []
    if not campaign.tiles:
        problems.append({"tile": None, "path": "", "line": None,
                         "message": "the campaign has no tiles: create one and upload its capture set"})
    for tile in campaign.tiles:
        pending = session.scalars(select(models.Upload).where(models.Upload.tile_id == tile.id,
                                                              models.Upload.completed_at.is_(None))).all()
        for up in pending:
            problems.append({"tile": tile.name, "path": f"{tile.name}/{up.filename}", "line": None,
                             "message": f"resumable upload {up.id} is incomplete ({up.offset} of {up.length} "
                                        "bytes): finish it (HEAD, then PATCH) or delete it"})
        if not tile.files:
            problems.append({"tile": tile.name, "path": tile.name, "line": None,
                             "message": "no files uploaded for this tile"})
            continue
        problems += check_tile(tile_files(tile.name), tile.name, [f.name for f in tile.files],
                               max_image_pixels=settings.max_image_pixels,
                               max_capture_json_bytes=settings.max_capture_json_bytes)
    return problems


def _contents(session, campaign_id: str) -> list[tuple]:
    """What a submit checked: every file of the campaign (tile, name, size, SHA-256) and its open uploads."""
    files = session.execute(select(models.Tile.name, models.File.name, models.File.size, models.File.sha256)
                            .join(models.File, models.File.tile_id == models.Tile.id)
                            .where(models.Tile.campaign_id == campaign_id).order_by(models.Tile.name, models.File.name))
    uploads = session.execute(select(models.Upload.id).join(models.Tile, models.Upload.tile_id == models.Tile.id)
                              .where(models.Tile.campaign_id == campaign_id, models.Upload.completed_at.is_(None)))
    return [tuple(r) for r in files] + [tuple(r) for r in uploads]


def check_params(params: dict, settings) -> None:
    """The service's own bounds on job parameters (``CampaignOptions.to_dict()``), beyond the options' own."""
    raw = params
    if len(json.dumps(raw)) > settings.max_params_bytes:
        raise HTTPException(413, detail=f"params are larger than {settings.max_params_bytes} bytes of JSON")
    stitch = raw.get("stitch") if isinstance(raw, dict) else None
    chunk = stitch.get("chunk") if isinstance(stitch, dict) else None
    if chunk is not None and (not isinstance(chunk, int) or isinstance(chunk, bool)
                              or not settings.min_stitch_chunk <= chunk <= settings.max_stitch_chunk):
        raise HTTPException(422, detail=f"params.stitch.chunk {chunk!r}: give an integer from "
                                        f"{settings.min_stitch_chunk} to {settings.max_stitch_chunk} "
                                        "(min_stitch_chunk, max_stitch_chunk)")


def check_callback(url, settings) -> None:
    if url is None:
        return
    try:
        resolve(str(url), settings.callback_allow_hosts)
    except CallbackRefused as exc:
        raise HTTPException(422, detail=str(exc)) from None


def write_campaign_json(storage, institution, campaign) -> Path:
    """Write ``campaign.json`` (docs/ARCHITECTURE.md) from the database's tiles, atomically."""
    root = storage.capture_dir(institution.id, campaign.id)
    doc = {"name": campaign.name, "capture_type": campaign.capture_type, "tiles": [
        {"name": t.name, "path": t.name, **({"position": t.position} if t.position else {}),
         **({"rotation": t.rotation} if t.rotation is not None else {})} for t in campaign.tiles]}
    if campaign.iiif:
        doc["iiif"] = campaign.iiif
    path = root / "campaign.json"
    storage.write_text(path, json.dumps(doc, indent=2))
    return path


@router.post("/campaigns/{campaign_id}/jobs", status_code=202, response_model=JobPublic)
def submit_job(campaign_id: str, body: JobCreate, institution: CurrentInstitution, session: SessionDep,
               storage: StorageDep, settings: SettingsDep) -> JSONResponse:
    """Validate the campaign's capture sets and queue a job (202; poll ``/jobs/{id}``)."""
    campaign = crud.get_campaign(session, institution, campaign_id)
    crud.refuse_if_busy(session, campaign)
    expire_uploads(session, storage, settings, campaign_id=campaign.id)  # idle ones block no job
    params = body.params.to_dict()
    check_params(params, settings)
    check_callback(body.callback_url, settings)
    checked = _contents(session, campaign.id)
    problems = validate_campaign(session, storage, settings, institution, campaign)
    if problems:
        return JSONResponse(status_code=422, content={
            "detail": f"the campaign cannot run: {len(problems)} problem(s) in its capture sets",
            "problems": problems})
    crud.lock_institution(session, institution.id)  # from here to the commit, no upload lands in the campaign
    crud.refuse_if_busy(session, campaign)
    if _contents(session, campaign.id) != checked:
        raise HTTPException(409, detail=f"campaign {campaign.id}: files changed while it was checked (an upload "
                                        "finished): submit again")
    write_campaign_json(storage, institution, campaign)
    job = models.Job(institution_id=institution.id, campaign_id=campaign.id, params=params, export=int(body.export),
                     callback_url=str(body.callback_url) if body.callback_url else None)
    session.add(job)
    try:
        session.flush()  # the unique index one_active_job_per_campaign holds even without the lock
    except IntegrityError:
        session.rollback()
        raise HTTPException(409, detail=f"campaign {campaign.id} has an active job already: wait for it or "
                                        "cancel it first") from None
    add_log(session, job.id, f"queued: campaign {campaign.name!r}, {len(campaign.tiles)} tile(s)")
    session.commit()
    return JSONResponse(status_code=202, content=job_public(job).model_dump(mode="json"),
                        headers={"Location": f"{settings.api_prefix}/jobs/{job.id}"})


@router.get("/jobs", response_model=JobsPublic)
def list_jobs(institution: CurrentInstitution, session: SessionDep, campaign_id: str | None = None,
              status: str | None = None, skip: Skip = 0, limit: Limit = 100) -> JobsPublic:
    q = select(models.Job).where(models.Job.institution_id == institution.id)
    if campaign_id:
        q = q.where(models.Job.campaign_id == campaign_id)
    if status:
        q = q.where(models.Job.status == status)
    rows = session.scalars(q.order_by(models.Job.created_at).offset(skip).limit(limit)).all()
    return JobsPublic(data=[job_public(j) for j in rows], count=len(rows))


@router.get("/jobs/{job_id}", response_model=JobPublic)
def read_job(job_id: str, institution: CurrentInstitution, session: SessionDep) -> JobPublic:
    return job_public(crud.get_job(session, institution, job_id))


@router.post("/jobs/{job_id}/cancel", status_code=202, response_model=JobPublic)
def cancel_job(job_id: str, institution: CurrentInstitution, session: SessionDep) -> JobPublic:
    """Ask a job to stop: a queued job is cancelled at once, a running one at its next progress step."""
    job = crud.get_job(session, institution, job_id)
    if job.status not in crud.ACTIVE:
        raise HTTPException(409, detail=f"job {job_id} is {job.status} already: nothing to cancel")
    job.cancel_requested = 1
    if job.status == "queued":
        job.status, job.finished_at = "cancelled", datetime.now(timezone.utc)
        add_log(session, job.id, "cancelled before it started")
    else:
        add_log(session, job.id, "cancel requested")
    session.commit()
    return job_public(job)


@router.get("/jobs/{job_id}/logs", response_model=JobLogsPublic)
def job_logs(job_id: str, institution: CurrentInstitution, session: SessionDep, skip: Skip = 0,
             limit: LogLimit = 1000) -> JobLogsPublic:
    job = crud.get_job(session, institution, job_id)
    rows = session.scalars(select(models.JobLog).where(models.JobLog.job_id == job.id)
                           .order_by(models.JobLog.id).offset(skip).limit(limit)).all()
    return JobLogsPublic(data=[JobLogPublic.model_validate(r) for r in rows], count=len(rows))
