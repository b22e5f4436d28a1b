"""``tessera calibrate``: dome gains from a white target, white balance, exposure check."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    """Add the ``calibrate`` group to the Typer app."""
    calib = typer.Typer(help="Colour and exposure calibration: dome gains, white balance, exposure check.",
                        no_args_is_help=True)

    @calib.command("dome")
    def dome(
        capture: Path = typer.Argument(..., help="Capture of a flat matte white target, one image per light (with its .lp)."),
        out: Path = typer.Option(None, "--out", "-o",
                                 help="The JSON to write (default: the dome store, $TESSERA_DOMES_DIR or ~/.config/tessera/domes)."),
        name: str = typer.Option(None, "--dome", help="The dome's name (default: capture.json's source 'dome:NAME')."),
        region: tuple[int, int, int, int] = typer.Option(None, "--region", metavar="X Y W H",
                                                         help="Target region (default: white_region, else the central half)."),
    ) -> None:
        """Measure per-light intensity and colour gains of a dome; reuse them for every set of that dome."""
        from workers.capture.calibrate import run_dome  # lazy: workers.capture.calibrate, loaded when dome() runs, not at every command's start

        cal, out = run_dome(capture, out, dome=name, region=region)
        g = cal.gains
        typer.echo(f"dome {cal.dome}: {len(cal.names)} lights, gains {g.min():.3f}..{g.max():.3f}, "
                   f"white balance {' '.join(f'{v:.3f}' for v in cal.white_balance)}")
        typer.echo(f"wrote {out}")

    @calib.command("apply")
    def apply(
        capture: Path = typer.Argument(..., help="A capture set of that dome."),
        dome_file: Path = typer.Option(None, "--dome",
                                       help="The dome calibration JSON (default: the stored one of capture.json's dome)."),
    ) -> None:
        """Write a dome calibration's gains into the set's capture.json (light_gains)."""
        from workers.capture.calibrate import apply_dome  # lazy: workers.capture.calibrate, loaded when apply() runs, not at every command's start

        res = apply_dome(capture, dome_file)
        typer.echo(f"light_gains {res.gains.min():.3f}..{res.gains.max():.3f} "
                   f"(lights agree with the dome's within {res.max_light_error_deg:.2f} deg); wrote {res.capture_json}")

    @calib.command("white")
    def white(
        capture: Path = typer.Argument(..., help="The capture set."),
        region: tuple[int, int, int, int] = typer.Option(None, "--region", metavar="X Y W H",
                                                         help="White patch (default: capture.json white_region)."),
        write: bool = typer.Option(False, "--write", help="Fold the white balance into capture.json light_gains."),
    ) -> None:
        """White balance from the white reference patch (eq. 3.3)."""
        from workers.capture.calibrate import run_white  # lazy: workers.capture.calibrate, loaded when white() runs, not at every command's start

        wb, path = run_white(capture, region=region, write=write)
        typer.echo("white balance " + " ".join(f"{v:.4f}" for v in wb))
        if path:
            typer.echo(f"wrote {path}")

    @calib.command("exposure")
    def exposure(
        capture: Path = typer.Argument(..., help="The capture set."),
        threshold: float = typer.Option(1 / 3, "--threshold", min=0.0, help="Flag images off by more than this many stops."),
        write: bool = typer.Option(False, "--write", help="Fold the corrections of flagged images into light_gains."),
    ) -> None:
        """Flag images whose exposure differs from the rest of the set."""
        from workers.capture.calibrate import run_exposure  # lazy: workers.capture.calibrate, loaded when exposure() runs, not at every command's start

        cs, check, path = run_exposure(capture, threshold_stops=threshold, write=write)
        flagged = [i for i in range(len(cs)) if check.outliers[i]]
        typer.echo(f"{len(cs)} images, spread {check.sigma:.3f} stops (robust), {len(flagged)} flagged")
        for i in flagged:
            typer.echo(f"  {cs.names[i]}: {check.stops[i]:+.2f} stops (correction x{check.correction[i]:.3f})")
        if path:
            typer.echo(f"wrote {path}")

    app.add_typer(calib, name="calibrate")
