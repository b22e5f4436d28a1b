"""``tessera quality CAPTURE RESULT --sweep kd|ks|alpha``: MSE_eRTI and the thesis's parameter search."""

from __future__ import annotations

from pathlib import Path

import typer

from pipeline.errors import ParameterError
from pipeline.io.capture import open_capture
from pipeline.options import QualityOptions
from workers.cli.options import flag


def _grid(text: str, name: str) -> tuple[float, float, float]:
    try:
        start, stop, step = (float(v) for v in text.split(":"))
    except ValueError:
        raise ParameterError(f"{name} {text!r}: expected START:STOP:STEP, e.g. 0:2.5:0.05") from None
    if not start <= stop or not step > 0:
        raise ParameterError(f"{name} {text!r}: need START <= STOP and STEP > 0, e.g. 0:2.5:0.05")
    return start, stop, step


def parse_classes(text: str | None) -> list[int] | None:
    """``"0,2"`` -> ``[0, 2]``; None stays None."""
    if text is None:
        return None
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ParameterError(f"--gloss-classes {text!r}: expected comma-separated class numbers, e.g. 0,1") from None


def parse_lights(text: str | None, n: int) -> list[int] | None:
    """``"5::6"`` (a slice) or ``"0,3,7"`` (indices) -> light indices; None: all."""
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
    sweep: str = flag(QualityOptions, "sweep"),
    out: Path | None = typer.Option(None, "--out", help="Folder for quality_<stage>.csv/.png and quality.json."),
    alpha: float = flag(QualityOptions, "alpha"),
    gloss: str = flag(QualityOptions, "gloss"),
    specular: str = flag(QualityOptions, "specular"),
    ka: float = flag(QualityOptions, "ka"),
    ks: float | None = flag(QualityOptions, "ks"),
    kd_grid: str = flag(QualityOptions, "kd_grid", default="0:2.5:0.05", help_extra="As START:STOP:STEP."),
    ks_grid: str = flag(QualityOptions, "ks_grid", default="0:3:0.05", help_extra="As START:STOP:STEP."),
    alphas: str = flag(QualityOptions, "alphas", default="50,75,100", help_extra="Comma-separated."),
    lights: str | None = flag(QualityOptions, "lights", default=None, help_extra="START:STOP:STEP (e.g. 5::6, "
                              "held-out lights) or 0,3,7."),
    gloss_classes: str | None = flag(QualityOptions, "gloss_classes", default=None, help_extra="E.g. 0 or 0,1."),
    block_rows: int = flag(QualityOptions, "block_rows"),
) -> None:
    """Measure MSE_eRTI (thesis eq. 5.2) over a kd / ks / alpha sweep; prints the minima.

    Follows the thesis (§5.3): alpha and the gloss model fixed, kd minimised at ks = 0, then ks at
    that kd."""
    from workers.quality.run import run_quality  # lazy: workers.quality.run, loaded when quality() runs, not at every command's start

    try:
        alpha_values = [float(a) for a in alphas.split(",") if a.strip()]
    except ValueError:
        raise ParameterError(f"--alphas {alphas!r}: expected comma-separated numbers, e.g. 50,75,100") from None

    from workers.runtime.progress import terminal_progress  # lazy: workers.runtime.progress, loaded when quality() runs, not at every command's start

    if out is not None and out.exists() and not out.is_dir():
        raise ParameterError(f"--out {out}: exists and is not a folder; give a folder for the quality files")
    n_lights = len(open_capture(capture, decode=False))
    options = QualityOptions(sweep=sweep, alpha=alpha, gloss=gloss, specular=specular, ka=ka, ks=ks,
                             kd_grid=_grid(kd_grid, "--kd-grid"), ks_grid=_grid(ks_grid, "--ks-grid"),
                             alphas=alpha_values, lights=parse_lights(lights, n_lights),
                             gloss_classes=parse_classes(gloss_classes), block_rows=block_rows)
    with terminal_progress("quality") as progress:  # a bar when stderr is a terminal
        report = run_quality(capture, result, options, out_dir=out, progress=progress)
    for line in report.lines():
        typer.echo(line)
    if out is not None:
        typer.echo(f"wrote {out}/quality_*.csv, quality_*.png, quality.json")


def register(app: typer.Typer) -> None:
    """Add ``tessera quality`` to the app."""
    app.command("quality")(quality)
