"""Lookups scoped to one institution: another institution's resources are simply not found (404)."""

from __future__ import annotations

from fastapi import HTTPException
from sqlalchemy import select, update
from sqlalchemy.orm import Session

from api import models

ACTIVE = ("queued", "running")


def _owned(session: Session, model, institution: models.Institution, ident: str, what: str):
    """The ``model`` row ``ident`` if ``institution`` owns it; else 404 (another's is not found)."""
    row = session.get(model, ident)
    if row is None or row.institution_id != institution.id:
        raise HTTPException(404, detail=f"{what} {ident} not found")
    return row


def get_campaign(session: Session, institution: models.Institution, campaign_id: str) -> models.Campaign:
    return _owned(session, models.Campaign, institution, campaign_id, "campaign")


def get_tile(session: Session, campaign: models.Campaign, name: str) -> models.Tile:
    tile = session.scalar(
        select(models.Tile).where(models.Tile.campaign_id == campaign.id, models.Tile.name == name)
    )
    if tile is None:
        raise HTTPException(404, detail=f"tile {name!r} not found in campaign {campaign.id}")
    return tile


def get_job(session: Session, institution: models.Institution, job_id: str) -> models.Job:
    return _owned(session, models.Job, institution, job_id, "job")


def get_upload(session: Session, institution: models.Institution, upload_id: str) -> models.Upload:
    return _owned(session, models.Upload, institution, upload_id, "upload")


def active_job(session: Session, campaign_id: str) -> models.Job | None:
    return session.scalar(
        select(models.Job).where(models.Job.campaign_id == campaign_id, models.Job.status.in_(ACTIVE))
    )


def lock_institution(session: Session, institution_id: str) -> None:
    """Serialise what changes an institution's quotas (campaigns, keys, stored bytes, active jobs) across
    every server: a no-op ``UPDATE`` of its row takes the row's lock on PostgreSQL and the database's
    write lock on SQLite, held until the session commits or rolls back; counts read after it are exact."""
    session.commit()  # a fresh transaction: its reads come after the lock
    session.execute(update(models.Institution).where(models.Institution.id == institution_id)
                    .values(name=models.Institution.name).execution_options(synchronize_session=False))


def refuse_if_busy(session: Session, campaign: models.Campaign) -> None:
    """Campaign contents are frozen while a job runs on them (409)."""
    job = active_job(session, campaign.id)
    if job is not None:
        raise HTTPException(
            409, detail=f"campaign {campaign.id} has job {job.id} {job.status}: wait for it or cancel it first"
        )
