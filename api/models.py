"""Database tables (SQLAlchemy 2, typed mappings). The schema is created by Alembic (api/migrations)."""

from __future__ import annotations

import uuid
from datetime import datetime, timezone
from typing import Annotated, Any

from sqlalchemy import (
    JSON,
    BigInteger,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship


ACTIVE_SQL = "status IN ('queued', 'running')"


def new_id() -> str:
    """A random, unguessable identifier (32 hex digits)."""
    return uuid.uuid4().hex


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


#: a row's primary key: a random identifier (:func:`new_id`)
RowId = Annotated[str, mapped_column(String(32), primary_key=True, default=new_id)]
#: when a row was made (UTC)
CreatedAt = Annotated[datetime, mapped_column(DateTime(timezone=True), default=utcnow)]


def parent(table: str):
    """A column holding the id of the ``table`` row this one belongs to: indexed, deleted with it."""
    return mapped_column(ForeignKey(f"{table}.id", ondelete="CASCADE"), index=True)


def children(back: str, order_by: str | None = None):
    """The rows that belong to this one (through their :func:`parent` column ``back``), deleted with it."""
    return relationship(back_populates=back, cascade="all, delete-orphan", order_by=order_by)


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON}


class Institution(Base):
    __tablename__ = "institutions"

    id: Mapped[RowId]
    name: Mapped[str] = mapped_column(String(200), unique=True)
    created_at: Mapped[CreatedAt]

    keys: Mapped[list[ApiKey]] = children("institution")


class ApiKey(Base):
    """An API key: only its SHA-256 is stored; ``prefix`` (public) finds the row."""

    __tablename__ = "api_keys"

    id: Mapped[RowId]
    institution_id: Mapped[str] = parent("institutions")
    name: Mapped[str] = mapped_column(String(200), default="")
    prefix: Mapped[str] = mapped_column(String(16), unique=True)
    key_hash: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[CreatedAt]
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)

    institution: Mapped[Institution] = relationship(back_populates="keys")


class Campaign(Base):
    __tablename__ = "campaigns"

    id: Mapped[RowId]
    institution_id: Mapped[str] = parent("institutions")
    name: Mapped[str] = mapped_column(String(200))
    capture_type: Mapped[str] = mapped_column(String(64), default="free-hand")
    created_at: Mapped[CreatedAt]
    #: the IIIF publication metadata (pipeline.io.campaign.Publication) the export's manifest states
    iiif: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)

    tiles: Mapped[list[Tile]] = children("campaign", "Tile.name")


class Tile(Base):
    __tablename__ = "tiles"
    __table_args__ = (UniqueConstraint("campaign_id", "name"),)

    id: Mapped[RowId]
    campaign_id: Mapped[str] = parent("campaigns")
    name: Mapped[str] = mapped_column(String(64))
    position: Mapped[list[Any] | None] = mapped_column(JSON, nullable=True)
    rotation: Mapped[float | None] = mapped_column(Float, nullable=True)
    created_at: Mapped[CreatedAt]

    campaign: Mapped[Campaign] = relationship(back_populates="tiles")
    files: Mapped[list[File]] = children("tile", "File.name")


class File(Base):
    __tablename__ = "files"
    __table_args__ = (UniqueConstraint("tile_id", "name"),)

    id: Mapped[RowId]
    tile_id: Mapped[str] = parent("tiles")
    name: Mapped[str] = mapped_column(String(255))
    size: Mapped[int] = mapped_column(BigInteger)
    sha256: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[CreatedAt]

    tile: Mapped[Tile] = relationship(back_populates="files")


class Upload(Base):
    """A resumable (tus 1.0) upload of one file into a tile."""

    __tablename__ = "uploads"

    id: Mapped[RowId]
    institution_id: Mapped[str] = parent("institutions")
    tile_id: Mapped[str] = parent("tiles")
    filename: Mapped[str] = mapped_column(String(255))
    length: Mapped[int] = mapped_column(BigInteger)
    offset: Mapped[int] = mapped_column(BigInteger, default=0)
    sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    archive: Mapped[int] = mapped_column(Integer, default=0)
    completed_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    created_at: Mapped[CreatedAt]
    # the key that created it (max_open_uploads is per key) and when its bytes last landed (idle expiry)
    api_key_id: Mapped[str | None] = mapped_column(ForeignKey("api_keys.id", ondelete="SET NULL"), nullable=True,
                                                   index=True)
    active_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    # the PATCH (any server process) that holds the upload, until when (renewed while bytes arrive)
    writer: Mapped[str | None] = mapped_column(String(64), nullable=True)
    writer_until: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)


class Job(Base):
    """A processing job of a campaign. Its state lives here so a service restart loses nothing.
    At most one job of a campaign is queued or running (a partial unique index)."""

    __tablename__ = "jobs"
    __table_args__ = (Index("one_active_job_per_campaign", "campaign_id", unique=True,
                            sqlite_where=text(ACTIVE_SQL), postgresql_where=text(ACTIVE_SQL)),)

    id: Mapped[RowId]
    institution_id: Mapped[str] = parent("institutions")
    campaign_id: Mapped[str] = parent("campaigns")
    status: Mapped[str] = mapped_column(String(16), default="queued", index=True)
    params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    export: Mapped[int] = mapped_column(Integer, default=1)
    callback_url: Mapped[str | None] = mapped_column(String(2000), nullable=True)
    callback_state: Mapped[str | None] = mapped_column(String(200), nullable=True)
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    step: Mapped[str] = mapped_column(String(200), default="")
    steps_done: Mapped[list[Any]] = mapped_column(JSON, default=list)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    cancel_requested: Mapped[int] = mapped_column(Integer, default=0)
    owner: Mapped[str | None] = mapped_column(String(64), nullable=True)
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    result_path: Mapped[str | None] = mapped_column(String(2000), nullable=True)
    created_at: Mapped[CreatedAt]
    started_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)


class LimitCounter(Base):
    """Events of one key (an institution's requests, an address's bad keys) in the window that began
    at ``started`` (epoch seconds): the rate limit and the lockout, shared by every server."""

    __tablename__ = "limit_counters"

    key: Mapped[str] = mapped_column(String(200), primary_key=True)
    started: Mapped[float] = mapped_column(Float)
    count: Mapped[int] = mapped_column(Integer)


class JobLog(Base):
    __tablename__ = "job_logs"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = parent("jobs")
    at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    level: Mapped[str] = mapped_column(String(16), default="info")
    message: Mapped[str] = mapped_column(Text)
