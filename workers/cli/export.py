"""``tessera export RESULT --format iiif|relight|ptm|tiff16 --out DIR``: viewer-ready layers."""

from __future__ import annotations

import enum
from pathlib import Path

import typer

from pipeline.errors import ParameterError


class ExportFormat(str, enum.Enum):
    iiif = "iiif"
    relight = "relight"
    ptm = "ptm"
    tiff16 = "tiff16"


def export(
    result: Path = typer.Argument(..., help="Result folder written by `tessera fit` / `tessera run`."),
    fmt: ExportFormat = typer.Option(..., "--format", "-f", help="iiif (tiles + manifest + viewer), relight "
                                     "(OpenLIME), ptm (HP PTM 1.2 LRGB file), tiff16 (the thesis's 16-bit layers)."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (a .ptm file for --format ptm)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUT if it exists."),
    tile_size: int = typer.Option(256, "--tile-size", help="iiif: tile size in pixels."),
    base_url: str = typer.Option(None, "--base-url", help="iiif: URL the folder will be served at (IIIF ids are "
                                 "absolute, under it); default http://127.0.0.1:8137/, where "
                                 "`tessera view OUT` serves it."),
    mask_spheres: bool = typer.Option(False, "--mask-spheres", help="iiif: treat a single capture's calibration "
                                      "spheres as no data (transparent); a mosaic's are already."),
    no_viewer: bool = typer.Option(False, "--no-viewer", help="iiif: do not copy the WebGL viewer."),
    image_format: str = typer.Option("jpg", "--image-format", help="relight: jpg (relight's default) or png "
                                     "(lossless; OpenLIME's image layout reads plane_k.jpg only, so not for OpenLIME)."),
    quality: int = typer.Option(95, "--quality", help="JPEG quality (iiif colour tiles, relight planes)."),
) -> None:
    """Export a fit result for viewers: IIIF + WebGL viewer, relight/OpenLIME, RTIViewer's .ptm, 16-bit TIFFs."""
    from pipeline.io.result import open_result

    if not 1 <= quality <= 100:
        raise ParameterError(f"--quality: {quality} is outside 1..100")
    res = open_result(result)
    if fmt is ExportFormat.iiif:
        from pipeline.io.export_iiif import export_iiif

        from pipeline.io.export_iiif import DEFAULT_BASE_URL

        path = export_iiif(res, out, tile_size=tile_size, base_url=base_url, viewer=not no_viewer,
                           quality=quality, mask_spheres=mask_spheres, overwrite=overwrite)
        typer.echo(f"{path}: IIIF tiles, manifest.json, erti.json" + ("" if no_viewer else ", index.html (viewer)"))
        if base_url is None:
            typer.echo(f"ids under {DEFAULT_BASE_URL}: serve it there with `tessera view {path}` "
                       "(or export again with --base-url)")
    elif fmt is ExportFormat.relight:
        from pipeline.io.export_relight import write_relight

        path = write_relight(res, out, fmt=image_format, quality=quality, overwrite=overwrite)
        typer.echo(f"{path}: relight/OpenLIME PTM (info.json + plane_0..5.{image_format})")
    elif fmt is ExportFormat.ptm:
        from pipeline.io.export_ptm import write_ptm

        target = out if out.suffix == ".ptm" else out / f"{Path(result).stem}.ptm"
        path = write_ptm(res, target, overwrite=overwrite)
        typer.echo(f"{path}: HP PTM 1.2 (PTM_FORMAT_LRGB)")
    else:
        from pipeline.io.layers16 import write_layers16

        path = write_layers16(res, out, overwrite=overwrite)
        typer.echo(f"{path}: 16-bit TIFF layers + layers16.json")


def register(app: typer.Typer) -> None:
    """Add this subcommand to the Typer app."""
    app.command("export")(export)
