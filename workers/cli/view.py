"""``tessera view EXPORT [--port 8137]``: serve an export folder to the browser and IIIF clients."""

from __future__ import annotations

from pathlib import Path

import typer

from pipeline.errors import ParameterError


def view(
    folder: Path = typer.Argument(..., help="An export folder (tessera export --format iiif, tessera demo)."),
    port: int = typer.Option(8137, "--port", help="Port; 8137 is where an export made without --base-url "
                             "expects to be served (on another, its ids are rewritten as they are served)."),
    host: str = typer.Option("127.0.0.1", "--host", help="Address to listen on."),
) -> None:
    """Serve an export over HTTP (with CORS, for Mirador and other IIIF clients) until Ctrl-C."""
    from workers.viewer.server import make_server  # lazy: workers.viewer.server, loaded when view() runs, not at every command's start

    if not 0 <= port <= 65535:
        raise ParameterError(f"--port {port}: not a port number; use 1..65535 (8137 by default)")
    if not (folder / "manifest.json").is_file():
        raise ParameterError(f"{folder}: no manifest.json; give a folder written by `tessera export --format iiif`")
    try:
        server = make_server(folder, host=host, port=port, verbose=True)
    except OSError as exc:
        raise ParameterError(f"--port {port}: cannot listen on {host}:{port} ({exc.strerror}); choose another "
                             "--port and export with a matching --base-url") from None
    base = f"http://{host}:{server.server_address[1]}/"
    if server.moved:
        typer.echo(f"the export's ids name {server.moved[0]}; its JSON is served with them rewritten to {base}")
    typer.echo(f"serving {folder} at {base}: viewer {base}index.html, IIIF manifest {base}manifest.json; "
               "Ctrl-C stops")
    try:
        server.serve_forever()
    finally:
        server.server_close()


def register(app: typer.Typer) -> None:
    """Add this subcommand to the Typer app."""
    app.command("view")(view)
