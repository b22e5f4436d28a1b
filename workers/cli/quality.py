"""``tessera quality CAPTURE RESULT --sweep kd|ks|alpha``: MSE_eRTI and the thesis's parameter search."""

from __future__ import annotations

from pathlib import Path

import typer


def _grid(text: str, name: str) -> tuple[float, float, float]:
    from pipeline.errors import ParameterError

    try:
        start, stop, step = (float(v) for v in text.split(":"))
    except ValueError:
        raise ParameterError(f"{name} {text!r}: expected START:STOP:STEP, e.g. 0:2.5:0.05") from None
    if not start <= stop or not step > 0:
        raise ParameterError(f"{name} {text!r}: need START <= STOP and STEP > 0, e.g. 0:2.5:0.05")
    return start, stop, step


def parse_classes(text: str | None) -> list[int] | None:
    """``"0,2"`` -> ``[0, 2]``; None stays None."""
    from pipeline.errors import ParameterError

    if text is None:
        return None
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ParameterError(f"--gloss-classes {text!r}: expected comma-separated class numbers, e.g. 0,1") from None


def parse_lights(text: str | None, n: int) -> list[int] | None:
    """``"5::6"`` (a slice) or ``"0,3,7"`` (indices) -> light indices; None: all."""
    from pipeline.errors import ParameterError

    if text is None:
        return None
    try:
        if ":" in text:
            parts = [int(v) if v.strip() else None for v in text.split(":")]
            if len(parts) > 3:
                raise ValueError
            out = list(range(n))[slice(*parts)]
        else:
            out = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ParameterError(f"--lights {text!r}: expected START:STOP:STEP (e.g. 5::6) or indices (e.g. 0,3,7)") from None
    bad = [i for i in out if not 0 <= i < n]
    if bad:
        raise ParameterError(f"--lights {text!r}: gives {bad} light(s) outside 0..{n - 1}")
    if not out:
        raise ParameterError(f"--lights {text!r}: selects no light of 0..{n - 1}")
    return out


def quality(
    capture: Path = typer.Argument(..., help="Capture folder (the photos the MSE compares with)."),
    result: Path = typer.Argument(..., help="Result folder fitted from that capture."),
    sweep: str = typer.Option("kd", "--sweep", help="kd: MSE vs kd (PTM, eRTI ks=0, G2, G3); ks: kd then ks; alpha: ks per alpha."),
    out: Path | None = typer.Option(None, "--out", help="Folder for quality_<stage>.csv/.png and quality.json."),
    alpha: float = typer.Option(75.0, "--alpha", help="Shininess exponent held fixed (kd and ks sweeps)."),
    gloss: str = typer.Option("g2", "--gloss", help="Gloss model whose ks minimum is searched: g2 or g3."),
    specular: str = typer.Option("phong", "--specular", help="phong or blinn."),
    ka: float = typer.Option(0.0, "--ka", help="Ambient coefficient held fixed."),
    ks: float | None = typer.Option(None, "--ks", help="For --sweep kd: ks of the gloss curves (default: found by the procedure)."),
    kd_grid: str = typer.Option("0:2.5:0.05", "--kd-grid", help="kd values START:STOP:STEP."),
    ks_grid: str = typer.Option("0:3:0.05", "--ks-grid", help="ks values START:STOP:STEP (a minimum at the end of the grid is reported as such: widen it)."),
    alphas: str = typer.Option("50,75,100", "--alphas", help="For --sweep alpha: comma-separated alphas."),
    lights: str | None = typer.Option(None, "--lights", help="Capture lights to compare: START:STOP:STEP (e.g. 5::6, held-out lights) or 0,3,7 (default all)."),
    gloss_classes: str | None = typer.Option(None, "--gloss-classes", help="Classes that get gloss, e.g. 0 or 0,1 (default: the result's gloss_classes; all pixels if unset)."),
    block_rows: int = typer.Option(256, "--block-rows", min=1, help="Rows of result layers read at a time for big results."),
) -> None:
    """Measure MSE_eRTI (thesis eq. 5.2) over a kd / ks / alpha sweep; prints the minima.

    Follows the thesis (§5.3): alpha and the gloss model fixed, kd minimised at ks = 0, then ks at
    that kd."""
    from pipeline.errors import ParameterError
    from workers.quality import run_quality

    try:
        alpha_values = [float(a) for a in alphas.split(",") if a.strip()]
    except ValueError:
        raise ParameterError(f"--alphas {alphas!r}: expected comma-separated numbers, e.g. 50,75,100") from None
    from pipeline.io.capture import open_capture

    from workers.progress import terminal_progress

    if out is not None and out.exists() and not out.is_dir():
        raise ParameterError(f"--out {out}: exists and is not a folder; give a folder for the quality files")
    n_lights = len(open_capture(capture, decode=False))
    with terminal_progress("quality") as progress:  # a bar when stderr is a terminal
        report = run_quality(capture, result, sweep, lights=parse_lights(lights, n_lights), out_dir=out, alpha=alpha,
                             gloss=gloss, specular=specular, ka=ka, ks=ks, kd_grid=_grid(kd_grid, "--kd-grid"),
                             ks_grid=_grid(ks_grid, "--ks-grid"), alphas=alpha_values,
                             gloss_classes=parse_classes(gloss_classes), block_rows=block_rows, progress=progress)
    for line in report.lines():
        typer.echo(line)
    if out is not None:
        typer.echo(f"wrote {out}/quality_*.csv, quality_*.png, quality.json")


def register(app: typer.Typer) -> None:
    """Add ``tessera quality`` to the app."""
    app.command("quality")(quality)
