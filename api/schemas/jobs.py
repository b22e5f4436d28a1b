from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, HttpUrl

from pipeline.options import CampaignOptions

JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class JobCreate(BaseModel):
    params: CampaignOptions = Field(default_factory=CampaignOptions,
                                    description="Options of the run (validated here: a bad one is a 422 naming it).")
    callback_url: HttpUrl | None = Field(None, description="POSTed the job's status when it ends.")
    export: bool = Field(True, description="Also write the static IIIF + viewer export (download).")


class JobPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    id: str
    campaign_id: str
    status: JobStatus
    params: dict[str, Any]
    export: bool
    progress: float = Field(description="Fraction done, 0..1.")
    step: str = Field(description="The step running now (or the last one).")
    steps_done: list[str]
    attempts: int
    cancel_requested: bool
    callback_url: str | None = None
    callback_state: str | None = None
    error: str | None = None
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None


class JobsPublic(BaseModel):
    data: list[JobPublic]
    count: int


class JobLogPublic(BaseModel):
    model_config = ConfigDict(from_attributes=True)
    at: datetime
    level: str
    message: str


class JobLogsPublic(BaseModel):
    data: list[JobLogPublic]
    count: int


def job_public(job) -> JobPublic:
    """The public view of an ``api.models.Job`` row."""
    return JobPublic(
        id=job.id, campaign_id=job.campaign_id, status=job.status, params=job.params or {}, export=bool(job.export),
        progress=float(job.progress or 0.0), step=job.step or "", steps_done=list(job.steps_done or []),
        attempts=job.attempts, cancel_requested=bool(job.cancel_requested), callback_url=job.callback_url,
        callback_state=job.callback_state, error=job.error, created_at=job.created_at,
        started_at=job.started_at, finished_at=job.finished_at,
    )
