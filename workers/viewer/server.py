"""A static file server for an export folder: what `tessera view` (and `make demo`) runs, and
what the browser tests and `tessera bench viewer` serve exports with.

It answers with ``Access-Control-Allow-Origin: *`` (IIIF clients such as Mirador load manifests
and ``info.json`` from other origins), the right content types for ``.json`` / ``.jpg`` / ``.png``,
and keeps a log of every request's status and path so a test can count the 404s.

IIIF ids are absolute: an export names the base URL it expects to be served at (its manifest's
``id``). When it is served elsewhere (another port, another host), every ``.json`` it answers has
that base rewritten to the one it is served at, so that a client follows the ids back to this
server and never to whatever else listens at the export's base.
"""

from __future__ import annotations

import contextlib
import functools
import http.server
import io
import json
import logging
import threading
from collections.abc import Iterator
from pathlib import Path

from pipeline.errors import ParameterError

logger = logging.getLogger(__name__)

__all__ = ["ExportHandler", "export_base", "make_server", "static_server"]


class ExportHandler(http.server.SimpleHTTPRequestHandler):
    """Static files with CORS; each request's (status, path) appended to ``self.server.requests``."""

    extensions_map = {**http.server.SimpleHTTPRequestHandler.extensions_map,
                      ".json": "application/json", ".js": "text/javascript", ".jpg": "image/jpeg",
                      ".png": "image/png", ".mjs": "text/javascript", ".ptm": "application/x-ptm",
                      ".dzi": "application/xml"}

    def send_head(self):
        moved = getattr(self.server, "moved", None)
        if moved is None or not self.path.split("?", 1)[0].endswith(".json"):
            return super().send_head()
        path = Path(self.translate_path(self.path))
        if not path.is_file():
            return super().send_head()
        served = moved[1] or f"http://{self.headers.get('Host', '')}/"  # a wildcard address: as the client asked
        body = path.read_bytes().replace(moved[0].encode(), served.encode())
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        return io.BytesIO(body)

    def end_headers(self) -> None:
        self.send_header("Access-Control-Allow-Origin", "*")
        super().end_headers()

    def log_request(self, code="-", size="-") -> None:
        requests = getattr(self.server, "requests", None)
        if requests is not None:
            requests.append((int(code) if str(code).isdigit() else 0, self.path))
        if getattr(self.server, "verbose", False):
            super().log_request(code, size)

    def log_message(self, format, *args) -> None:  # noqa: A002 - the base class's name
        if getattr(self.server, "verbose", False):
            logger.info("%s %s", self.address_string(), format % args)


def make_server(folder: str | Path, *, host: str = "127.0.0.1", port: int = 0,
                verbose: bool = False) -> http.server.ThreadingHTTPServer:
    """A threading HTTP server of ``folder`` (port 0: a free one); ``server.requests`` logs requests."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ParameterError(f"{folder}: not a folder; give the export folder (tessera export --format iiif --out)")
    handler = functools.partial(ExportHandler, directory=str(folder))
    server = http.server.ThreadingHTTPServer((host, int(port)), handler)
    server.requests = []
    server.verbose = verbose
    wildcard = host in ("", "0.0.0.0", "::")
    served = "" if wildcard else f"http://{host}:{server.server_address[1]}/"
    base = export_base(folder)
    server.moved = (base, served) if base and base != served else None
    return server


def export_base(folder: str | Path) -> str | None:
    """The base URL an export's ids name (its manifest's id less ``manifest.json``), or None."""
    try:
        manifest_id = json.loads((Path(folder) / "manifest.json").read_text()).get("id", "")
    except (OSError, ValueError, AttributeError):
        return None
    if not isinstance(manifest_id, str) or not manifest_id.endswith("/manifest.json"):
        return None
    return manifest_id[: -len("manifest.json")]


@contextlib.contextmanager
def static_server(folder: str | Path, *, port: int = 0) -> Iterator[tuple[str, list[tuple[int, str]]]]:
    """Serve ``folder`` on 127.0.0.1 in a thread; yields (base URL, the request log)."""
    server = make_server(folder, port=port)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/", server.requests
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)
