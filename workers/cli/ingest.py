"""`tessera ingest CAPTURE --out STORE`: a capture set into a chunked, compressed zarr v3 store."""

from __future__ import annotations

from pathlib import Path

import typer

from pipeline.options import FitOptions
from workers.cli.options import flag


def register(app: typer.Typer) -> None:
    """Add this subcommand to the Typer app."""

    @app.command("ingest")
    def ingest_cmd(
        capture: Path = typer.Argument(..., help="Capture folder (images + one .lp [+ capture.json])."),
        out: Path = typer.Option(..., "--out", "-o", help="Zarr store to write (resumed if interrupted)."),
        chunk: int = typer.Option(512, "--chunk", help="Spatial chunk size in pixels (whole light axis per chunk)."),
        codec: str = typer.Option("lz4", "--codec", help="Blosc compressor with shuffle: lz4, zstd, or none."),
        clevel: int = typer.Option(None, "--clevel", help="Compression level (default 5 for lz4, 1 for zstd)."),
        shard: bool = typer.Option(False, "--shard/--no-shard", help="One shard file per band of chunks."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out."),
        demosaic: str = flag(FitOptions, "demosaic"),
    ) -> None:
        """Ingest a capture set into zarr v3 (light, y, x, channel); an interrupted ingest resumes."""
        from workers.capture.ingest import ingest  # lazy: workers.capture.ingest, loaded when ingest_cmd() runs, not at every command's start
        from workers.runtime.progress import terminal_progress  # lazy: workers.runtime.progress, loaded when ingest_cmd() runs, not at every command's start

        demosaic = FitOptions(demosaic=demosaic).demosaic  # a bad name is refused before any work
        with terminal_progress("ingest") as progress:
            path = ingest(capture, out, chunk=chunk, codec=codec, clevel=clevel, shard=shard,
                          overwrite=overwrite, progress=progress, demosaic=demosaic)
        typer.echo(f"wrote {path}")
