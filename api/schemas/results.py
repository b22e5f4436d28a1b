from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel


class LayerPublic(BaseModel):
    id: str
    array: str
    channels: list[int]
    width: int
    height: int
    levels: int
    dtype: str
    info_url: str


class ResultPublic(BaseModel):
    id: str
    job_id: str
    campaign_id: str
    created_at: datetime | None
    width: int
    height: int
    layers: list[LayerPublic]
    attrs: dict[str, Any]
    manifest_url: str
    viewer_url: str
    export_url: str


class ResultsPublic(BaseModel):
    data: list[ResultPublic]
    count: int
