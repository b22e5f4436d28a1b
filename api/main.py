"""The app factory: ``create_app(settings)`` builds engine, migrations, storage and the job runner.

Run it with ``tessera serve`` (or ``uvicorn --factory api.main:create_app``).
"""

from __future__ import annotations

import logging
import os
import secrets
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from uvicorn.middleware.proxy_headers import ProxyHeadersMiddleware

from api.db import make_engine, make_sessionmaker, migrate
from api.errors import add_error_handlers
from api.iiif import RendererCache
from api.limits import BodyLimit, Lockout, RateLimit, SecurityHeaders, Slots
from api.routes import campaigns, files, health, institutions, jobs, results, uploads
from api.settings import Settings, load_settings
from api.storage import Storage
from pipeline.io.atomic import read_or_create_secret

logger = logging.getLogger(__name__)


def _secret(settings: Settings) -> bytes:
    """The key that signs viewer links: TESSERA_SECRET_KEY, else one kept in data_dir (made once)."""
    if settings.secret_key is not None:
        return settings.secret_key.get_secret_value().encode()
    return read_or_create_secret(settings.data_dir / "secret-key", lambda: secrets.token_hex(32)).encode()


def private_database_files(engine) -> None:
    """A SQLite database and its journal files readable by the service's user only (0600)."""
    if engine.url.get_backend_name() != "sqlite" or not engine.url.database:
        return
    for suffix in ("", "-wal", "-shm", "-journal"):
        path = Path(engine.url.database + suffix)
        if path.exists():
            os.chmod(path, 0o600)


def _lifespan(settings: Settings):
    """The service's start and stop: the database (migrated), storage, the signing key and the job
    runner made when it starts, the runner stopped and the engine closed when it stops."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        data_dir = settings.data_dir
        data_dir.mkdir(parents=True, exist_ok=True)
        engine = make_engine(settings.sqlalchemy_url)
        migrate(engine)
        private_database_files(engine)
        app.state.engine = engine
        app.state.sessionmaker = make_sessionmaker(engine)
        app.state.storage = Storage(settings.data_dir, settings.storage_url, settings.fsspec_options,
                                    settings.scratch_dir)
        app.state.secret = _secret(settings)
        app.state.renderers = RendererCache()
        app.state.runner = None
        if settings.run_jobs:
            from api.jobs.runner import JobRunner  # lazy: api.jobs.runner (and dask), loaded when lifespan() runs

            app.state.runner = JobRunner(settings, app.state.sessionmaker, app.state.storage, app.state.secret)
            app.state.runner.start()
        logger.info("tessera service up: data %s, database %s", settings.data_dir, engine.url.render_as_string())
        try:
            yield
        finally:
            if app.state.runner is not None:
                app.state.runner.stop()
            engine.dispose()

    return lifespan


def _add_middleware(app: FastAPI, settings: Settings) -> None:
    """Body limit, security headers, the trusted proxies' client address and CORS."""
    app.add_middleware(BodyLimit, settings=settings)
    app.add_middleware(SecurityHeaders)
    if settings.trusted_proxies:  # outermost: the client's address is known before anything counts it
        app.add_middleware(ProxyHeadersMiddleware, trusted_hosts=settings.trusted_proxies)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["*"],
            allow_headers=["*"],
            expose_headers=["Location", "Upload-Offset", "Upload-Length", "Tus-Resumable", "Tus-Version",
                            "Tus-Extension", "Tus-Max-Size"],
        )


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the service. ``settings`` defaults to the environment (:func:`api.settings.load_settings`)."""
    settings = settings or load_settings()

    app = FastAPI(
        title="tessera",
        summary="Batch eRTI processing of mosaics and glossy surfaces: upload capture sets, run, fetch results.",
        version="0.1.0",
        lifespan=_lifespan(settings),
        openapi_url=f"{settings.api_prefix}/openapi.json",
        docs_url="/docs",
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.rate = RateLimit(settings.requests_per_minute)
    app.state.lockout = Lockout(settings.auth_failures, settings.auth_lockout_seconds)
    app.state.image_slots = Slots(settings.iiif_concurrency, "IIIF image requests (iiif_concurrency)")
    _add_middleware(app, settings)

    add_error_handlers(app)
    for module in (health, institutions, campaigns, files, uploads, jobs, results):
        app.include_router(module.router, prefix=settings.api_prefix)
    return app
