from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, ConfigDict, Field, field_validator

from api.schemas.common import RowPublic
from pipeline.io.campaign import Publication

RESERVED_TILE_NAMES = frozenset({"campaign.json"})
"""Names of the files beside the tiles' folders in a campaign's capture folder."""


class TileCreate(BaseModel):
    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
    position: tuple[float, float] | None = Field(None, description="Approximate (x, y) in mosaic pixels.")
    rotation: float | None = Field(None, description="Approximate rotation in degrees.")

    @field_validator("name")
    @classmethod
    def _not_reserved(cls, v: str) -> str:
        if v.lower() in RESERVED_TILE_NAMES:
            raise ValueError(f"{v!r} is reserved (the campaign's own file): choose another tile name")
        return v


class FilePublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    name: str
    size: int
    sha256: str
    created_at: datetime


class FilesPublic(BaseModel):
    data: list[FilePublic]
    count: int


class TilePublic(RowPublic):
    position: list[float] | None = None
    rotation: float | None = None
    created_at: datetime
    file_count: int = 0
    total_bytes: int = 0


class TilesPublic(BaseModel):
    data: list[TilePublic]
    count: int


class CampaignCreate(BaseModel):
    name: str = Field(min_length=1, max_length=200)
    capture_type: str = Field("free-hand", max_length=64)
    tiles: list[TileCreate] = Field(default_factory=list)
    iiif: Publication | None = Field(None, description="rights, required statement and provider, stated by the "
                                                         "IIIF manifest of the campaign's exports (docs/EXPORT.md)")


class CampaignUpdate(BaseModel):
    """What a campaign's owner may change after creating it: its publication metadata."""

    model_config = ConfigDict(extra="forbid")
    iiif: Publication | None


class CampaignPublic(RowPublic):
    capture_type: str
    created_at: datetime
    iiif: Publication | None = None
    tiles: list[TilePublic] = Field(default_factory=list)


class CampaignsPublic(BaseModel):
    data: list[CampaignPublic]
    count: int
