from __future__ import annotations

from datetime import datetime, timezone

from fastapi import APIRouter, HTTPException
from sqlalchemy import select

from api import models
from api.deps import AdminDep, CurrentInstitution, SessionDep
from api.schemas.institutions import (
    ApiKeyCreate,
    ApiKeyCreated,
    ApiKeyPublic,
    ApiKeysPublic,
    InstitutionCreate,
    InstitutionCreated,
    InstitutionPublic,
)
from api.security import new_key

router = APIRouter(prefix="/institutions", tags=["institutions"])


def _issue_key(session, institution: models.Institution, name: str) -> ApiKeyCreated:
    key, prefix, digest = new_key()
    row = models.ApiKey(institution_id=institution.id, name=name, prefix=prefix, key_hash=digest)
    session.add(row)
    session.flush()
    return ApiKeyCreated(**ApiKeyPublic.model_validate(row).model_dump(), key=key)


@router.post("", status_code=201, response_model=InstitutionCreated)
def create_institution(body: InstitutionCreate, session: SessionDep, _admin: AdminDep) -> InstitutionCreated:
    """Create an institution and its first API key (operator only: X-Admin-Key)."""
    if session.scalar(select(models.Institution).where(models.Institution.name == body.name)):
        raise HTTPException(409, detail=f"an institution named {body.name!r} exists already")
    institution = models.Institution(name=body.name)
    session.add(institution)
    session.flush()
    key = _issue_key(session, institution, "first key")
    session.commit()
    return InstitutionCreated(institution=InstitutionPublic.model_validate(institution), api_key=key)


@router.get("/me", response_model=InstitutionPublic)
def read_me(institution: CurrentInstitution) -> models.Institution:
    return institution


@router.get("/me/keys", response_model=ApiKeysPublic)
def list_keys(institution: CurrentInstitution, session: SessionDep) -> ApiKeysPublic:
    rows = session.scalars(
        select(models.ApiKey).where(models.ApiKey.institution_id == institution.id).order_by(models.ApiKey.created_at)
    ).all()
    return ApiKeysPublic(data=[ApiKeyPublic.model_validate(r) for r in rows], count=len(rows))


@router.post("/me/keys", status_code=201, response_model=ApiKeyCreated)
def create_key(body: ApiKeyCreate, institution: CurrentInstitution, session: SessionDep) -> ApiKeyCreated:
    key = _issue_key(session, institution, body.name)
    session.commit()
    return key


@router.delete("/me/keys/{key_id}", status_code=204)
def revoke_key(key_id: str, institution: CurrentInstitution, session: SessionDep) -> None:
    row = session.get(models.ApiKey, key_id)
    if row is None or row.institution_id != institution.id:
        raise HTTPException(404, detail=f"API key {key_id} not found")
    row.revoked_at = datetime.now(timezone.utc)
    session.commit()
