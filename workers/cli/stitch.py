"""`tessera stitch RESULTS... --out MOSAIC`: stitch tiles already fitted into one multiscale result."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from pipeline.errors import ParameterError
from pipeline.options import StitchOptions
from workers.cli.options import flag


def _hints(path: Path | None, results: list[Path]):
    """Hints from a campaign.json (tiles matched by name = result folder name without .zarr)."""
    if path is None:
        return None, None
    from pipeline.io.result import open_result  # lazy: pipeline.io.result, loaded when _hints() runs, not at every command's start
    from pipeline.io.campaign import load_campaign  # lazy: pipeline.io.campaign, loaded when _hints() runs, not at every command's start
    from stitching.align import tile_hint  # lazy: stitching.align, loaded when _hints() runs, not at every command's start

    _, campaign = load_campaign(path)
    by_name = {t.name: t for t in campaign.tiles}
    names, hints = [], []
    for p in results:
        name = p.name.removesuffix(".zarr")
        tile = by_name.get(name)
        if tile is None:
            raise ParameterError(f"{p}: no tile named {name!r} in {path}; name the results after the tiles")
        res = open_result(p)
        names.append(name)
        hints.append(tile_hint(tile.position, tile.rotation, (res.height, res.width)))
    return names, hints


def summary(path: Path) -> str:
    """What a stitch did, in a few lines (placed / unplaced tiles, pairs, threshold, layout)."""
    from pipeline.io.result import open_result  # lazy: pipeline.io.result, loaded when summary() runs, not at every command's start

    res = open_result(path)
    info = res.attrs.get("stitch", {})
    placed = [t["name"] for t in info.get("tiles", []) if t.get("placed")]
    pairs = info.get("pairs", [])
    accepted = [p for p in pairs if p.get("accepted")]
    residuals = [p["residual"] for p in accepted if p.get("residual") is not None]
    lines = [
        f"wrote {path} ({res.width} x {res.height} px, {res.levels(res.layers[0])} levels)",
        f"placed {len(placed)} of {len(info.get('tiles', []))} tiles; accepted {len(accepted)} of {len(pairs)} pairs "
        f"(threshold {info.get('threshold', float('nan')):.3f}"
        + (f", largest residual {max(residuals):.3f} px" if residuals else "") + ")",
        "unplaced: " + (", ".join(info.get("unplaced", [])) or "none"),
        f"layout: {Path(path).parent / info.get('layout', 'layout.png')}",
    ]
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    """Add this subcommand to the Typer app."""

    @app.command("stitch")
    def stitch_cmd(
        results: list[Path] = typer.Argument(..., help="Tile results (from `tessera fit`), two or more."),
        out: Path = typer.Option(..., "--out", "-o", help="Stitched result to write (zarr v3, multiscale layers)."),
        campaign: Path = typer.Option(None, "--campaign", help="campaign.json (or its folder) with approximate "
                                      "positions/rotations; results are matched to tiles by name."),
        chunk: int = flag(StitchOptions, "chunk"),
        min_overlap: int = flag(StitchOptions, "min_overlap"),
        max_residual: float = flag(StitchOptions, "max_residual"),
        no_gains: bool = typer.Option(False, "--no-gains", help="Do not equalise exposure between tiles."),
        scheduler: str = typer.Option(None, "--scheduler", help="Address of a dask scheduler (default: threads)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out."),
        report_json: bool = typer.Option(False, "--json", help="Print the stitch report as JSON."),
    ) -> None:
        """Register, harmonise and blend fitted tiles into one OME-Zarr multiscale result."""
        from workers.campaign.stitch import stitch_results  # lazy: workers.campaign.stitch, loaded when stitch_cmd() runs, not at every command's start
        from workers.runtime.progress import terminal_progress  # lazy: workers.runtime.progress, loaded when stitch_cmd() runs, not at every command's start

        options = StitchOptions(chunk=chunk, min_overlap=min_overlap, max_residual=max_residual,
                                gains=not no_gains)
        names, hints = _hints(campaign, results)
        with terminal_progress("stitch") as progress:
            path = stitch_results(results, out, names=names, hints=hints, options=options, scheduler=scheduler,
                                  progress=progress, overwrite=overwrite)
        if report_json:
            from pipeline.io.result import open_result  # lazy: pipeline.io.result, loaded when stitch_cmd() runs, not at every command's start

            typer.echo(json.dumps(open_result(path).attrs["stitch"], indent=2))
        else:
            typer.echo(summary(path))
