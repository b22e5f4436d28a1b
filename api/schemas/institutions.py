from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, Field

from api.schemas.common import RowPublic


class InstitutionCreate(BaseModel):
    name: str = Field(min_length=1, max_length=200)


class InstitutionPublic(RowPublic):
    created_at: datetime


class ApiKeyCreate(BaseModel):
    name: str = Field("", max_length=200)


class ApiKeyPublic(RowPublic):
    prefix: str
    created_at: datetime
    revoked_at: datetime | None = None


class ApiKeyCreated(ApiKeyPublic):
    key: str = Field(description="The key itself: shown this once, stored only hashed.")


class ApiKeysPublic(BaseModel):
    data: list[ApiKeyPublic]
    count: int


class InstitutionCreated(BaseModel):
    institution: InstitutionPublic
    api_key: ApiKeyCreated
