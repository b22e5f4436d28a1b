from __future__ import annotations

from fastapi import APIRouter, Request
from sqlalchemy import text

from api.deps import SessionDep

router = APIRouter(tags=["health"])


@router.get("/health")
def health(session: SessionDep, request: Request) -> dict:
    """Liveness and readiness: the database answers; whether the job runner is up. No key needed."""
    session.execute(text("SELECT 1"))
    runner = getattr(request.app.state, "runner", None)
    body = {
        "status": "ok",
        "database": "ok",
        "jobs": "running" if runner is not None and runner.running else "off",
    }
    if runner is not None and runner.error:
        body["jobs_error"] = runner.error
    return body
