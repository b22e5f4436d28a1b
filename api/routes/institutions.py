from __future__ import annotations

from datetime import datetime, timezone

from fastapi import APIRouter, HTTPException, Request
from sqlalchemy import func, select

from api import crud, models
from api.callbacks import institution_secret
from api.deps import AdminDep, CurrentInstitution, SessionDep, SettingsDep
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


def _active_keys(session, institution_id: str) -> int:
    return session.scalar(select(func.count()).select_from(models.ApiKey).where(
        models.ApiKey.institution_id == institution_id, models.ApiKey.revoked_at.is_(None)))


@router.post("/me/keys", status_code=201, response_model=ApiKeyCreated)
def create_key(body: ApiKeyCreate, institution: CurrentInstitution, session: SessionDep,
               settings: SettingsDep) -> ApiKeyCreated:
    """A new key of the institution (at most ``max_keys`` active ones: 403 beyond)."""
    crud.lock_institution(session, institution.id)
    if _active_keys(session, institution.id) >= settings.max_keys:
        raise HTTPException(403, detail=f"quota: the institution has {settings.max_keys} active keys (max_keys): "
                                        "revoke one first")
    key = _issue_key(session, institution, body.name)
    session.commit()
    return key


@router.delete("/me/keys/{key_id}", status_code=204)
def revoke_key(key_id: str, institution: CurrentInstitution, session: SessionDep) -> None:
    """Revoke a key (its viewer links die with it). The last active key cannot be revoked (409)."""
    row = session.scalar(select(models.ApiKey).where(models.ApiKey.id == key_id).with_for_update())
    if row is None or row.institution_id != institution.id:
        raise HTTPException(404, detail=f"API key {key_id} not found")
    if row.revoked_at is not None:
        return
    active = session.scalars(select(models.ApiKey.id).where(
        models.ApiKey.institution_id == institution.id, models.ApiKey.revoked_at.is_(None)).with_for_update()).all()
    if len(active) <= 1:
        raise HTTPException(409, detail=f"API key {key_id} is the institution's last active key: create another "
                                        "one first (the operator can issue one: POST /institutions/{id}/keys)")
    row.revoked_at = datetime.now(timezone.utc)
    session.commit()


@router.get("/me/callback-secret")
def callback_secret(institution: CurrentInstitution, request: Request) -> dict:
    """The secret of the callbacks' signature: ``X-Tessera-Signature: sha256=HMAC-SHA256(secret, body)``."""
    return {"secret": institution_secret(request.app.state.secret, institution.id).decode(),
            "header": "X-Tessera-Signature", "algorithm": "sha256=hex(HMAC-SHA256(secret, raw body))"}


@router.post("/{institution_id}/keys", status_code=201, response_model=ApiKeyCreated)
def admin_issue_key(institution_id: str, body: ApiKeyCreate, session: SessionDep, _admin: AdminDep) -> ApiKeyCreated:
    """Issue a key to an existing institution (operator only: X-Admin-Key), e.g. after it lost all its keys."""
    institution = session.get(models.Institution, institution_id)
    if institution is None:
        raise HTTPException(404, detail=f"institution {institution_id} not found")
    key = _issue_key(session, institution, body.name)
    session.commit()
    return key
