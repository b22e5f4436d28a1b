"""``tessera serve``: the FastAPI service (REST API under /api/v1, OpenAPI at /docs)."""

from __future__ import annotations

import logging
import os
import secrets
import threading
import time
from pathlib import Path

import typer

from pipeline.errors import ParameterError
from pipeline.io.atomic import read_or_create_secret

logger = logging.getLogger(__name__)


def _admin_key(data_dir: Path) -> tuple[str, Path | None]:
    """TESSERA_ADMIN_KEY, else a key kept in ``data_dir/admin-key`` (made on first start)."""
    key = os.environ.get("TESSERA_ADMIN_KEY")
    if key:
        return key, None
    path = data_dir / "admin-key"
    return read_or_create_secret(path, lambda: secrets.token_urlsafe(32)), path


LOG_LEVELS = ("critical", "error", "warning", "info", "debug", "trace")
"""uvicorn's log levels (``uvicorn.config.LOG_LEVELS``)."""


def _log_level(value: str) -> str:
    """The ``--log-level`` value, lower-cased, if uvicorn knows it (else a usage error listing them)."""
    if value.lower() not in LOG_LEVELS:
        raise typer.BadParameter(f"{value!r} is not one of {', '.join(LOG_LEVELS)}")
    return value.lower()


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


def _check_database_url(url: str) -> None:
    """Refuse a database URL SQLAlchemy cannot parse, has no driver for, or cannot connect to."""
    from sqlalchemy import create_engine, make_url  # lazy: sqlalchemy, loaded when _check_database_url() runs, not at every command's start

    try:
        shown = make_url(url).render_as_string(hide_password=True)
    except Exception:
        shown = url
    try:
        engine = create_engine(make_url(url))
    except Exception as exc:  # ArgumentError (unparsable), NoSuchModuleError (no dialect), ImportError (no driver)
        raise ParameterError(f"--database-url {shown}: not usable ({_first_line(exc)}); "
                             "give a SQLAlchemy URL such as sqlite:///tessera.db or "
                             "postgresql+psycopg2://user:password@host/db") from None
    try:
        with engine.connect():
            pass
    except Exception as exc:
        raise ParameterError(f"--database-url {shown}: cannot connect ({_first_line(exc)}); "
                             "check the server, the database name and the credentials") from None
    finally:
        engine.dispose()


def register(app: typer.Typer) -> None:
    """Add ``serve`` to the Typer app."""

    @app.command("serve")
    def serve(
        host: str = typer.Option("127.0.0.1", "--host", help="Address to listen on."),
        port: int = typer.Option(8000, "--port", min=1, max=65535, help="Port to listen on."),
        database_url: str = typer.Option(None, "--database-url",
                                         help="SQLAlchemy URL (default: SQLite file tessera.db in --data-dir)."),
        data_dir: Path = typer.Option(Path("tessera-data"), "--data-dir", help="Uploads, results, SQLite file."),
        storage_url: str = typer.Option(None, "--storage-url",
                                        help="fsspec URL for the data files, e.g. s3://bucket/prefix "
                                             "(default: files under --data-dir)."),
        scheduler: str = typer.Option(None, "--scheduler",
                                      help="dask scheduler address (default: start a LocalCluster)."),
        cluster: str = typer.Option(None, "--cluster",
                                    help="Where jobs run: local (default), a scheduler address, slurm or kubernetes."),
        cluster_config: Path = typer.Option(None, "--cluster-config",
                                            help="YAML with the slurm:/kubernetes: parameters (deploy/cluster.yaml)."),
        cluster_workers: int = typer.Option(None, "--cluster-workers", min=1,
                                            help="LocalCluster workers (default: one per core)."),
        threads: bool = typer.Option(False, "--threads",
                                     help="LocalCluster with worker threads instead of processes."),
        cors_origin: list[str] = typer.Option([], "--cors-origin", help="Origin allowed by CORS (repeat)."),
        log_level: str = typer.Option("info", "--log-level", callback=_log_level,
                                      help=f"uvicorn log level: {', '.join(LOG_LEVELS)}."),
        demo: bool = typer.Option(False, "--demo", help="Once up, run a small simulated campaign through the "
                                                        "service and print its viewer link."),
    ) -> None:
        """Start the service: upload capture sets, run campaigns on dask, fetch IIIF results and the viewer.

        Institutions are created with the admin key (header X-Admin-Key): TESSERA_ADMIN_KEY, or the key
        kept in DATA_DIR/admin-key. Every other setting can also come from TESSERA_* variables.
        """
        from api.main import create_app  # lazy: api.main, loaded when serve() runs, not at every command's start
        from api.settings import Settings  # lazy: api.settings, loaded when serve() runs, not at every command's start

        data_dir = data_dir.resolve()
        if data_dir.exists() and not data_dir.is_dir():
            raise ParameterError(f"--data-dir {data_dir}: is a file, not a folder; give a folder (made if missing)")
        if database_url is not None:
            _check_database_url(database_url)
        key, key_file = _admin_key(data_dir)
        overrides = {"data_dir": data_dir, "admin_key": key}
        if cluster_config is not None:
            from workers.runtime.backends import load_cluster_config  # lazy: workers.runtime.backends, loaded when serve() runs, not at every command's start

            load_cluster_config(cluster_config)  # a bad file: one line, before starting
        for name, value in (("database_url", database_url), ("scheduler", scheduler), ("cluster", cluster),
                            ("cluster_config", cluster_config),
                            ("cluster_workers", cluster_workers), ("storage_url", storage_url)):
            if value is not None:
                overrides[name] = value
        if threads:
            overrides["cluster_processes"] = False
        if cors_origin:
            overrides["cors_origins"] = list(cors_origin)
        try:
            settings = Settings(**overrides)
        except ValueError as exc:
            raise ParameterError(f"tessera serve: bad setting: {exc}") from None
        if settings.storage_url:
            from storage.store import open_store  # lazy: fsspec, for `serve` with a store only

            open_store(settings.storage_url, settings.fsspec_options)  # a bad URL: one line, before starting
        shown = "localhost" if host in ("0.0.0.0", "::") else host
        typer.echo(f"tessera service on http://{shown}:{port}{settings.api_prefix} (docs: http://{shown}:{port}/docs)")
        typer.echo(f"data in {settings.storage_url or data_dir}; database {settings.sqlalchemy_url.split('@')[-1]}")
        typer.echo("admin key: " + (f"in {key_file}" if key_file else "from TESSERA_ADMIN_KEY"))
        if demo:
            _start_demo(f"http://{'127.0.0.1' if host in ('0.0.0.0', '::') else host}:{port}", key)
        from api.server import run  # lazy: api.server, loaded when serve() runs, not at every command's start

        run(create_app(settings), settings, host=host, port=port, log_level=log_level)


def _start_demo(url: str, admin_key: str) -> None:
    """A thread that waits for the service, runs :func:`api.demo.run_demo` and prints the viewer link."""
    import httpx  # lazy: httpx, loaded when _start_demo() runs, not at every command's start

    def go() -> None:
        from api.demo import run_demo  # lazy: api.demo, loaded when go() runs

        for _ in range(300):
            try:
                if httpx.get(f"{url}/api/v1/health", timeout=2).json().get("jobs") == "running":
                    break
            except (httpx.HTTPError, ValueError):
                pass
            time.sleep(0.5)
        try:
            link = run_demo(url, admin_key)
        except Exception as exc:  # the service stays up; say what went wrong
            typer.echo(f"demo failed: {type(exc).__name__}: {exc}", err=True)
            return
        typer.echo(f"demo ready: open the viewer at {link}")

    threading.Thread(target=go, name="tessera-demo", daemon=True).start()
