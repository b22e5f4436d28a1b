"""``tessera export RESULT --format iiif|relight|ptm|tiff16 --out DIR``: viewer-ready layers."""

from __future__ import annotations

from pathlib import Path

import typer

from pipeline.options import ExportOptions
from workers.cli.options import flag


def export(
    result: Path = typer.Argument(..., help="Result folder written by `tessera fit` / `tessera run`."),
    fmt: str = flag(ExportOptions, "format", "--format", "-f"),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (a .ptm file for --format ptm)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUT if it exists."),
    tile_size: int = flag(ExportOptions, "tile_size"),
    base_url: str = flag(ExportOptions, "base_url"),
    mask_spheres: bool = flag(ExportOptions, "mask_spheres"),
    no_viewer: bool = typer.Option(False, "--no-viewer", help="iiif: do not copy the WebGL viewer."),
    image_format: str = flag(ExportOptions, "image_format"),
    quality: int = flag(ExportOptions, "quality"),
) -> None:
    """Export a fit result for viewers: IIIF + WebGL viewer, relight/OpenLIME, RTIViewer's .ptm, 16-bit TIFFs."""
    from pipeline.io.result import open_result  # lazy: pipeline.io.result, loaded when export() runs, not at every command's start

    opts = ExportOptions(format=fmt, tile_size=tile_size, base_url=base_url, viewer=not no_viewer,
                         image_format=image_format, quality=quality, mask_spheres=mask_spheres)
    res = open_result(result)
    if opts.format == "iiif":
        from pipeline.io.export_iiif import DEFAULT_BASE_URL, export_iiif  # lazy: pipeline.io.export_iiif, loaded when export() runs, not at every command's start

        path = export_iiif(res, out, tile_size=opts.tile_size, base_url=opts.base_url, viewer=opts.viewer,
                           quality=opts.quality or 95, mask_spheres=opts.mask_spheres, overwrite=overwrite)
        typer.echo(f"{path}: IIIF tiles, manifest.json, erti.json" + ("" if not opts.viewer else ", index.html (viewer)"))
        if opts.base_url is None:
            typer.echo(f"ids under {DEFAULT_BASE_URL}: serve it there with `tessera view {path}` "
                       "(or export again with --base-url)")
    elif opts.format == "relight":
        from pipeline.io.export_relight import write_relight  # lazy: pipeline.io.export_relight, loaded when export() runs, not at every command's start

        path = write_relight(res, out, fmt=opts.image_format, quality=opts.quality, overwrite=overwrite)
        if res.attrs.get("basis_model"):
            planes = len(list(path.glob(f"plane_*.{opts.image_format}")))
            typer.echo(f"{path}: relight/OpenLIME bilinear mrgb, the rbf basis tabulated for OpenLIME's "
                       f"interpolation (info.json + plane_0..{planes - 1}.{opts.image_format})")
        else:
            typer.echo(f"{path}: relight/OpenLIME PTM (info.json + plane_0..5.{opts.image_format})")
    elif opts.format == "ptm":
        from pipeline.io.export_ptm import ptm_arrays, write_ptm_arrays  # lazy: pipeline.io.export_ptm, loaded when export() runs, not at every command's start

        target = out if out.suffix == ".ptm" else out / f"{Path(result).stem}.ptm"
        coef, rgb, gain, info = ptm_arrays(res)
        path = write_ptm_arrays(coef, rgb, target, gain=gain, overwrite=overwrite)
        typer.echo(f"{path}: HP PTM 1.2 (PTM_FORMAT_LRGB)")
        if "loss_rms_codes" in info:
            typer.echo(f"fitted from the {res.attrs.get('basis')} result: {info['fitted_from']}; loss against its "
                       f"rendering {info['loss_mean_codes']:.2f} codes mean, {info['loss_rms_codes']:.2f} rms, "
                       f"{info['loss_p99_codes']:.1f} at the 99th percentile, {info['loss_max_codes']:.0f} at most")
    else:
        from pipeline.io.layers16 import write_layers16  # lazy: pipeline.io.layers16, loaded when export() runs, not at every command's start

        path = write_layers16(res, out, overwrite=overwrite)
        typer.echo(f"{path}: 16-bit TIFF layers + layers16.json")


def register(app: typer.Typer) -> None:
    """Add this subcommand to the Typer app."""
    app.command("export")(export)
