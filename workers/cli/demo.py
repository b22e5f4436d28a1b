"""`tessera demo --out DIR`: simulate the `ceiling` campaign, run it end to end, export IIIF + viewer."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import typer

from pipeline.errors import ParameterError
from pipeline.options import CampaignOptions
from workers.cli.stitch import summary

MARKER = ".tessera-demo"
#: the demo's scene: the `ceiling` preset made small enough to run in a couple of minutes on 2 cores
DEMO_OVERRIDES = {"campaign": {"tiles": [3, 3], "tile_size": [160, 160]}, "lights": {"count": 24}}


def run_demo(out: Path, *, overrides: dict | None = None, fit_chunk: int = 80, export: bool = True,
             progress=None) -> dict[str, Path]:
    """Simulate, run and export the demo campaign into ``out``; returns the paths written."""
    from pipeline.simulate import load_scene, render, write_simulation  # lazy: pipeline.simulate, loaded when run_demo() runs, not at every command's start

    from workers.campaign.run import run_campaign  # lazy: workers.campaign.run, loaded when run_demo() runs, not at every command's start
    from workers.campaign.stitch import side_files  # lazy: loaded with workers.campaign.run (above)

    out = Path(out)
    if out.exists() and any(out.iterdir()):
        if not (out / MARKER).exists():
            raise ParameterError(f"--out {out} exists and is not an earlier demo's folder; choose a new folder "
                                 "or remove it")
        shutil.rmtree(out)  # an earlier demo: start again
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER).write_text("written by `tessera demo`; the next demo into this folder replaces it\n")
    paths: dict[str, Path] = {}
    scene = load_scene("ceiling", overrides if overrides is not None else DEMO_OVERRIDES)
    campaign = write_simulation(render(scene), out / "campaign")
    paths["campaign"] = Path(campaign)
    options = CampaignOptions(fit_chunk=fit_chunk)
    paths["result"] = run_campaign(paths["campaign"], out / "mosaic.zarr", options=options, progress=progress)
    paths["layout"] = side_files(paths["result"])[0]
    if export:
        from pipeline.io.export_iiif import export_iiif  # lazy: pipeline.io.export_iiif, loaded when run_demo() runs, not at every command's start
        from pipeline.io.result import open_result  # lazy: pipeline.io.result, loaded when run_demo() runs, not at every command's start

        paths["iiif"] = Path(export_iiif(open_result(paths["result"]), out / "iiif", viewer=True))
        paths["viewer"] = paths["iiif"] / "index.html"
    return paths


def demo_scene(tiles: str | None, tile_size: int | None) -> tuple[dict, int]:
    """The demo's scene overrides and fit block for ``--tiles`` / ``--tile-size`` (defaults: the one-minute demo)."""
    scene = json.loads(json.dumps(DEMO_OVERRIDES))
    if tiles is not None:
        text = str(tiles).lower().strip()
        try:
            if "x" in text:
                rows, cols = (int(v) for v in text.split("x"))
            else:
                n = int(text)
                rows = max(r for r in range(1, int(n**0.5) + 1) if n % r == 0)
                rows, cols = rows, n // rows
        except ValueError:
            raise ParameterError(f"--tiles {tiles}: give a number of tiles (16) or ROWSxCOLS (4x4)") from None
        if rows < 1 or cols < 1 or rows * cols > 400:
            raise ParameterError(f"--tiles {tiles}: give between 1 and 400 tiles")
        scene["campaign"]["tiles"] = [rows, cols]
    size = tile_size or scene["campaign"]["tile_size"][0]
    scene["campaign"]["tile_size"] = [size, size]
    return scene, max(16, min(512, size // 2))


def register(app: typer.Typer) -> None:
    """Add this subcommand to the Typer app."""

    @app.command("demo")
    def demo_cmd(
        out: Path = typer.Option(..., "--out", "-o", help="Folder for the campaign, the result and the export."),
        no_export: bool = typer.Option(False, "--no-export", help="Stop after the stitched result."),
        tiles: str = typer.Option(None, "--tiles", help="A bigger campaign: N tiles (in a near-square grid) or "
                                                       "ROWSxCOLS (default 3x3)."),
        tile_size: int = typer.Option(None, "--tile-size", min=32, max=8192, help="Tile side in px (default 160)."),
    ) -> None:
        """Simulate a free-hand ceiling campaign (3 x 3 tiles), fit, stitch and export it with the viewer."""
        from pipeline.io.export_iiif import DEFAULT_BASE_URL  # lazy: pipeline.io.export_iiif, loaded when demo_cmd() runs, not at every command's start
        from workers.runtime.progress import terminal_progress  # lazy: workers.runtime.progress, loaded when demo_cmd() runs, not at every command's start

        t0 = time.perf_counter()
        overrides, fit_chunk = demo_scene(tiles, tile_size)
        with terminal_progress("demo") as progress:
            paths = run_demo(out, overrides=overrides, fit_chunk=fit_chunk, export=not no_export, progress=progress)
        typer.echo(summary(paths["result"]))
        typer.echo(f"campaign: {paths['campaign']}")
        if "viewer" in paths:
            typer.echo(f"viewer: {paths['viewer']} (serve the folder with `tessera view {paths['iiif']}`, "
                       f"then open {DEFAULT_BASE_URL}index.html; IIIF manifest: {DEFAULT_BASE_URL}manifest.json)")
        typer.echo(f"done in {time.perf_counter() - t0:.0f} s")
