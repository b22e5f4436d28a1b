"""A job's row and its log: the states, the time, the words of a job stopped at its time limit."""

from __future__ import annotations

from datetime import datetime, timezone

from sqlalchemy.orm import Session

from api import models

__all__ = ["TERMINAL", "TIME_LIMIT", "add_log", "over_time", "utcnow"]

#: the states a job ends in
TERMINAL = ("succeeded", "failed", "cancelled")
#: the reason an attempt stops when it runs past ``job_time_limit_seconds``
TIME_LIMIT = "time limit"


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


def add_log(session: Session, job_id: str, message: str, level: str = "info") -> None:
    session.add(models.JobLog(job_id=job_id, message=message[:20000], level=level))


def over_time(limit: float, step: str) -> str:
    """A failed job's error when it ran past ``limit`` seconds."""
    return (f"stopped at step {step or 'start'}: ran longer than the job time limit of {limit:g} s "
            "(job_time_limit_seconds): use fewer or smaller tiles, or ask the operator to raise it")
