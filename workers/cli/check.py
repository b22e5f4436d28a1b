"""``tessera check CAPTURE``: validate a capture set and summarise it, without doing any work."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer

from pipeline.io.capture import open_capture


def check(
    capture: Path = typer.Argument(..., help="Capture folder (images + one .lp, optional capture.json)."),
    headers_only: bool = typer.Option(False, "--headers-only", help="Read image headers only (faster; misses truncated JPEG/PNG)."),
) -> None:
    """Check a capture set: every problem is listed, one per line, with its file and .lp line."""
    cs = open_capture(capture, decode=not headers_only)
    for w in cs.warnings:
        typer.echo(f"warning: {w}", err=True)
    lw = cs.lights[:, 2]
    typer.echo(
        f"{cs.root}: {len(cs)} images {cs.width}x{cs.height}, {cs.channels} channel(s), {cs.bit_depth}-bit, "
        f"{cs.encoding}; source {cs.meta.source}; lights elevation {np.degrees(np.arcsin(lw.min())):.1f}"
        f"..{np.degrees(np.arcsin(lw.max())):.1f} deg; {len(cs.meta.spheres)} sphere(s)"
        + ("; near lights" if cs.meta.light_positions else "")
    )





def register(app: typer.Typer) -> None:
    app.command("check")(check)
