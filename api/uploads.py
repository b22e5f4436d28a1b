"""Incomplete resumable uploads: when each expires, and deleting those that have (with their bytes).

The tus routes (:mod:`api.routes.uploads`) tell a client when its upload expires; the job runner
(:mod:`api.jobs`) and the job submission delete the expired ones.
"""

from __future__ import annotations

from datetime import datetime, timedelta, timezone
from email.utils import format_datetime

from sqlalchemy import delete, func, or_, select

from api import models

__all__ = ["expire_uploads", "upload_expires"]


def upload_expires(upload: models.Upload, settings) -> str:
    """When the upload is deleted unless bytes arrive: the earlier of its age limit and its idle limit."""
    def aware(at: datetime) -> datetime:
        return at if at.tzinfo else at.replace(tzinfo=timezone.utc)

    old = aware(upload.created_at) + timedelta(hours=settings.upload_expire_hours)
    idle = aware(upload.active_at or upload.created_at) + timedelta(seconds=settings.upload_idle_seconds)
    return format_datetime(min(old, idle), usegmt=True)


def expire_uploads(session, storage, settings, *, campaign_id: str | None = None) -> int:
    """Delete the incomplete uploads (and their bytes) created more than ``upload_expire_hours`` ago or
    idle for ``upload_idle_seconds`` (no bytes landed; a never PATCHed one: since it was created), of
    one campaign or of all; returns how many. Each is one ``DELETE ... WHERE`` that also requires that
    no PATCH holds it, so a PATCH that claims it meanwhile keeps it."""
    U = models.Upload
    now = datetime.now(timezone.utc)
    due = (U.completed_at.is_(None), or_(U.writer.is_(None), U.writer_until < now),
           or_(U.created_at < now - timedelta(hours=settings.upload_expire_hours),
               func.coalesce(U.active_at, U.created_at) < now - timedelta(seconds=settings.upload_idle_seconds)))
    query = select(U.id).where(*due)
    if campaign_id is not None:
        query = query.join(models.Tile, U.tile_id == models.Tile.id).where(models.Tile.campaign_id == campaign_id)
    n = 0
    for upload_id in session.scalars(query.limit(10_000)).all():
        if session.execute(delete(U).where(U.id == upload_id, *due)
                           .execution_options(synchronize_session=False)).rowcount:
            session.commit()
            storage.upload_part(upload_id).unlink(missing_ok=True)
            n += 1
    session.commit()
    return n
