from __future__ import annotations

import uuid

import pytest
from fastapi.testclient import TestClient

from api.main import create_app
from api.settings import Settings
from tests.api.helpers import ADMIN, capture_files, lambert_capture, postgres_url, serve_two, stop

MiB = 1024**2


@pytest.fixture
def capture(tmp_path) -> dict[str, bytes]:
    """A small Lambertian capture's files (8 images and its .lp) by name."""
    return capture_files(lambert_capture(tmp_path / "cap", n=8))


@pytest.fixture
def settings(tmp_path) -> Settings:
    """SQLite in a temp data dir, no job runner (tests that need one turn it on)."""
    return Settings(data_dir=tmp_path / "data", run_jobs=False, admin_key=ADMIN, max_file_bytes=200_000,
                    max_request_bytes=1_000_000, max_files_per_request=50, max_archive_bytes=600_000,
                    max_archive_ratio=20.0, auth_failures=100_000)


@pytest.fixture
def client(settings):
    with TestClient(create_app(settings)) as c:
        yield c


@pytest.fixture
def pg_database():
    """A fresh database on the project's test PostgreSQL (deploy/setup-postgres.sh), dropped after."""
    url = postgres_url()
    if not url:
        pytest.skip("no PostgreSQL: run deploy/setup-postgres.sh or set TESSERA_TEST_POSTGRES_URL")
    import sqlalchemy as sa

    admin = sa.create_engine(url, isolation_level="AUTOCOMMIT")
    name = f"tessera_test_{uuid.uuid4().hex[:10]}"
    try:
        with admin.connect() as conn:
            conn.execute(sa.text(f'CREATE DATABASE "{name}"'))
    except sa.exc.OperationalError as exc:
        pytest.skip(f"PostgreSQL at {url} not reachable: {exc.orig}")
    test_url = sa.engine.make_url(url).set(database=name).render_as_string(hide_password=False)
    yield test_url
    with admin.connect() as conn:
        conn.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def database_url(request):
    return None if request.param == "sqlite" else request.getfixturevalue("pg_database")


@pytest.fixture
def make_settings(tmp_path, database_url):
    def make(**overrides) -> Settings:
        base = dict(data_dir=tmp_path / "data", database_url=database_url, run_jobs=False, admin_key=ADMIN,
                    max_file_bytes=200_000, max_request_bytes=MiB, max_files_per_request=50,
                    max_archive_bytes=600_000, max_archive_ratio=20.0)
        return Settings(**{**base, **overrides})
    return make


@pytest.fixture
def make_client(make_settings):
    clients = []

    def make(**overrides) -> TestClient:
        c = TestClient(create_app(make_settings(**overrides)))
        c.__enter__()
        clients.append(c)
        return c

    yield make
    for c in clients:
        c.__exit__(None, None, None)


@pytest.fixture
def two_servers(tmp_path, database_url):
    data = tmp_path / "data"
    data.mkdir()
    procs = []
    try:
        yield serve_two(data, database_url, procs)
    finally:
        stop(procs)
