"""Dependencies as ``Annotated`` aliases (FastAPI full-stack template style)."""

from __future__ import annotations

import hmac
from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, HTTPException, Query, Request, Security
from fastapi.security import APIKeyHeader
from sqlalchemy import select
from sqlalchemy.orm import Session, joinedload

from api import models
from api.security import key_matches, split_prefix
from api.settings import Settings
from api.storage import Storage

api_key_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="An institution's API key.")
admin_key_header = APIKeyHeader(name="X-Admin-Key", auto_error=False, description="The operator's admin key.")


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_db(request: Request) -> Iterator[Session]:
    with request.app.state.sessionmaker() as session:
        yield session


def get_storage(request: Request) -> Storage:
    return request.app.state.storage


SettingsDep = Annotated[Settings, Depends(get_settings)]
SessionDep = Annotated[Session, Depends(get_db)]
StorageDep = Annotated[Storage, Depends(get_storage)]

_UNAUTHORIZED = {"WWW-Authenticate": "APIKey"}


def client_address(request: Request) -> str:
    """The peer's address (a configured proxy's X-Forwarded-For already applied: :mod:`api.main`)."""
    return request.client.host if request.client else "unknown"


def public_base(request: Request) -> str:
    """The service's public base URL: ``public_url`` from the settings, else the address the server
    listens on (never the request's ``Host`` header, which the client chooses)."""
    settings = request.app.state.settings
    if settings.public_url:
        return settings.public_url.rstrip("/")
    scheme = request.scope.get("scheme", "http")
    host, port = request.scope.get("server") or ("localhost", None)
    host = "localhost" if host in ("0.0.0.0", "::") else f"[{host}]" if ":" in host else host  # all interfaces
    default = {"http": 80, "https": 443}.get(scheme)
    return f"{scheme}://{host}" + (f":{port}" if port and port != default else "")


def get_current_institution(session: SessionDep, request: Request,
                            key: Annotated[str | None, Security(api_key_header)]) -> models.Institution:
    """The institution whose key is in ``X-API-Key`` (or ``Authorization: Bearer``); 401 otherwise.

    An address that sent ``auth_failures`` bad keys is locked out (429) for ``auth_lockout_seconds``;
    an institution over ``requests_per_minute`` gets 429 with ``Retry-After``.
    """
    if not key:
        auth = request.headers.get("authorization", "")
        if auth.lower().startswith("bearer "):
            key = auth[7:].strip()
    if not key:
        raise HTTPException(401, detail="missing API key: send it in the X-API-Key header",
                            headers=_UNAUTHORIZED)
    lockout, engine = request.app.state.lockout, request.app.state.engine
    address = client_address(request)
    lockout.check(engine, address)
    prefix = split_prefix(key)
    row = None
    if prefix is not None:
        row = session.scalar(select(models.ApiKey).options(joinedload(models.ApiKey.institution))
                             .where(models.ApiKey.prefix == prefix))
    if row is None or row.revoked_at is not None or not key_matches(key, row.key_hash):
        lockout.fail(engine, address)
        raise HTTPException(401, detail="invalid API key", headers=_UNAUTHORIZED)
    request.state.api_key_id = row.id
    request.app.state.rate.hit(engine, row.institution_id)
    return row.institution


CurrentInstitution = Annotated[models.Institution, Depends(get_current_institution)]


def require_admin(settings: SettingsDep, request: Request, key: Annotated[str | None, Security(admin_key_header)]) -> None:
    """Only the operator (``X-Admin-Key`` equal to TESSERA_ADMIN_KEY) may create institutions."""
    if not key:
        raise HTTPException(401, detail="missing admin key: send it in the X-Admin-Key header",
                            headers=_UNAUTHORIZED)
    lockout, engine = request.app.state.lockout, request.app.state.engine
    lockout.check(engine, client_address(request))
    if settings.admin_key is None or not hmac.compare_digest(
            key.encode("utf-8", "surrogateescape"), settings.admin_key.get_secret_value().encode()):
        lockout.fail(engine, client_address(request))
        raise HTTPException(401, detail="invalid admin key", headers=_UNAUTHORIZED)


AdminDep = Annotated[None, Depends(require_admin)]

Skip = Annotated[int, Query(ge=0, le=2**31 - 1, description="Rows to skip.")]
Limit = Annotated[int, Query(ge=1, le=1000, description="Rows to return (at most 1000).")]
LogLimit = Annotated[int, Query(ge=1, le=10000, description="Rows to return (at most 10000).")]
