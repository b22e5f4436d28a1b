"""``tessera relight RESULT --light LU LV LW --out IMAGE``: render a result under a new light."""

from __future__ import annotations

from pathlib import Path

import typer

from pipeline.errors import ParameterError
from pipeline.render import RenderParams
from workers.cli.options import named_as_flags
from workers.cli.quality import parse_classes

#: the flag of each RenderParams field that tessera relight sets (its messages name the fields)
RENDER_FLAGS = {"mode": "--render", "gloss": "--gloss", "specular": "--specular", "kd": "--kd", "ks": "--ks",
                "ka": "--ka", "ambient": "--ambient", "alpha": "--alpha"}


def relight(
    result: Path = typer.Argument(..., help="Result folder written by `tessera fit` (a zarr group)."),
    light: tuple[float, float, float] | None = typer.Option(None, "--light", help="Light direction LU LV LW (x right, y up, z to camera); normalised."),
    position: tuple[float, float, float] | None = typer.Option(None, "--position", help="Instead of --light: a near light at X Y Z pixels (origin image centre, y up, Z above the surface)."),
    out: Path = typer.Option(..., "--out", help="Output image: .tif (16-bit for a 16-bit input), .png or .jpg (8-bit inputs)."),
    render: str = typer.Option("ptm", "--render", help="ptm (the default): the plain relighting f_matte * RGB, "
                               "what a photo under that light shows; erti: enhanced RTI (eq. 4.8, gloss and "
                               "kd/ks/ka/alpha), brighter or darker than a photo by design."),
    kd: float = typer.Option(1.0, "--kd", help="Diffuse coefficient kd (eRTI)."),
    ks: float = typer.Option(0.65, "--ks", help="Specular coefficient ks (eRTI)."),
    ka: float = typer.Option(0.0, "--ka", help="Ambient coefficient ka (eRTI), times --ambient."),
    ambient: float = typer.Option(1.0, "--ambient", help="Ambient luminance La (units of the luminance scale)."),
    alpha: float = typer.Option(75.0, "--alpha", help="Shininess exponent alpha (eRTI)."),
    gloss: str = typer.Option("g2", "--gloss", help="Gloss layer: g2, g3 or none."),
    specular: str = typer.Option("phong", "--specular", help="Specular function: phong (eq. 2.31) or blinn (eq. 2.32)."),
    gloss_classes: str | None = typer.Option(None, "--gloss-classes", help="Classes that get gloss, e.g. 0 or 0,1 (default: the result's gloss_classes; all pixels if unset)."),
    block_rows: int = typer.Option(512, "--block-rows", min=1, help="Rows rendered at a time (bounds memory)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out image."),
) -> None:
    """Relight a result under a new light: one image in the input's units and bit depth.

    The image has the result's size. By default (``--render ptm``) it is the plain relighting, which
    compares directly with the photo taken under that light; ``--render erti`` is the enhanced
    rendering of eq. 4.8 (its kd, ks, ka, alpha and gloss options apply to it only).
    Gloss is normalised by its largest value over the result (0..1, as the thesis displays it) and
    applied to the result's gloss classes."""
    from pipeline.io.result import open_result  # lazy: pipeline.io.result, loaded when relight() runs, not at every command's start
    from workers.quality.run import default_params  # lazy: workers.quality.run, loaded when relight() runs, not at every command's start
    from workers.fit.relight import check_relit_out, relight_result, write_relit  # lazy: workers.fit.relight, loaded when relight() runs, not at every command's start

    res = open_result(result)
    check_relit_out(out, int(res.attrs.get("bit_depth") or 8), overwrite=overwrite)  # before the rendering work
    try:
        RenderParams(mode=render, kd=kd, ks=ks, ka=ka, ambient=ambient, alpha=alpha, gloss=gloss, specular=specular)
    except ParameterError as exc:
        raise ParameterError(named_as_flags(str(exc), RENDER_FLAGS)) from None
    classes = parse_classes(gloss_classes)  # checked whatever the mode: a bad value is refused
    params = default_params(res, gloss=gloss if render == "erti" else "none", mode=render, kd=kd, ks=ks, ka=ka,
                            ambient=ambient, alpha=alpha, specular=specular,
                            gloss_classes=classes if render == "erti" else None)
    if render == "erti" and gloss != "none" and gloss not in res.layers:
        raise ParameterError(f"--gloss {gloss}: the result {result} has no {gloss!r} layer; use --gloss none")
    image = relight_result(res, light, params, position=position, block_rows=block_rows)
    path = write_relit(image, out)
    typer.echo(f"{path}: {image.shape[1]}x{image.shape[0]} {image.dtype.itemsize * 8}-bit, {render}"
               + (f" kd={kd:g} ks={ks:g} ka={ka:g} alpha={alpha:g} gloss={gloss} {specular}" if render == "erti" else ""))


def register(app: typer.Typer) -> None:
    """Add ``tessera relight`` to the app."""
    app.command("relight")(relight)
