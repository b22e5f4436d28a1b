"""``tessera lights CAPTURE --out lights.lp``: light directions (and near-light positions) from spheres."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import typer

from pipeline.errors import ParameterError
from pipeline.lens import CameraModel


def register(app: typer.Typer) -> None:
    """Add ``lights`` to the Typer app."""

    # the numbers after --sphere's first one (CY R, a negative R too) come as extra arguments
    @app.command("lights", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
    def lights(
        ctx: typer.Context,
        capture_arg: Path = typer.Argument(..., metavar="CAPTURE", show_default=False,
                                          help="Capture folder (images; a .lp is not needed)."),
        out: Path = typer.Option(..., "--out", "-o", help="The .lp light file to write."),
        sphere: list[str] = typer.Option(
            None, "--sphere", metavar="CX CY R",
            help="A sphere: centre column, row and radius in pixels (repeat for several). Default: capture.json, else found."),
        count: int = typer.Option(None, "--count", min=1, help="How many spheres to find (default: every dark round disc)."),
        skip_unlit: bool = typer.Option(False, "--skip-unlit", help="Leave out images with no highlight instead of refusing."),
        focal_length: float = typer.Option(None, "--focal-length", min=0.0, help="Focal length in pixels: perspective sphere model."),
        sphere_distance: float = typer.Option(None, "--sphere-distance", min=0.0,
                                              help="Known light distance from the sphere (pixels): near lights from one sphere."),
        sphere_height: float = typer.Option(0.0, "--sphere-height", help="Height of the sphere centres above the surface (pixels)."),
        lens: Path = typer.Option(None, "--lens", help="OpenCV camera parameters (JSON): undistort every image first."),
        sphere_free: bool = typer.Option(False, "--sphere-free",
                                         help="No sphere: estimate the directions from a matte region (a starting estimate)."),
        anchors: Path = typer.Option(None, "--anchors", help="With --sphere-free: a .lp with the known directions of 2+ images."),
        region: tuple[int, int, int, int] = typer.Option(None, "--region", metavar="X Y W H",
                                                         help="With --sphere-free: the matte region to use."),
        method: str = typer.Option("auto", "--method",
                                   help="Highlight localiser: auto, mirror, falloff or plateau (docs/CALIBRATION.md)."),
        max_uncertainty: float = typer.Option(None, "--max-uncertainty", min=0.0,
                                              help="Leave out the images whose direction is less sure (degrees)."),
        verbose: bool = typer.Option(False, "--verbose", "-v", help="Show the sphere candidates and why the spheres won."),
    ) -> None:
        """Find the black spheres, the highlight in every image, and write the light directions.

        With two or more spheres (or one and --sphere-distance) the lights' positions are
        triangulated and written to capture.json beside the .lp as light_positions.
        """
        from workers.lights.run import run_lights, run_sphere_free  # lazy: workers.lights.run, loaded when lights() runs, not at every command's start

        from workers.runtime.progress import terminal_progress  # lazy: workers.runtime.progress, loaded when lights() runs, not at every command's start

        capture, spheres = _split_args([str(capture_arg), *ctx.args], list(sphere or []))
        camera = None
        if lens is not None:
            try:
                data = json.loads(lens.read_text(encoding="utf-8"))
            except (OSError, ValueError) as exc:
                raise ParameterError(f"--lens {lens}: cannot read the camera parameters ({exc}); give a JSON file") from None
            camera = CameraModel.from_dict(data, source=f"--lens {lens}")
        if sphere_free:
            path, est = run_sphere_free(capture, out, anchors_lp=anchors, region=region, camera=camera)
            typer.echo(f"sphere-free estimate from {est.pixels} pixels; azimuth from {est.azimuth_method} "
                       f"(agreement {est.azimuth_fit:.2f}); assumptions:")
            for a in est.assumptions:
                typer.echo(f"  - {a}")
            typer.echo(f"wrote {path}, {path.with_suffix('.json')}")
            return
        with terminal_progress("lights") as progress:
            res = run_lights(capture, out, spheres=spheres or None, count=count, skip_unlit=skip_unlit,
                             focal_length=focal_length, sphere_distance=sphere_distance, sphere_height=sphere_height,
                             camera=camera, method=method, max_uncertainty=max_uncertainty, progress=progress)
        if verbose and res.search is not None and res.search.candidates:
            typer.echo(f"sphere search: {res.search.why}")
            for e in res.search.candidates:
                typer.echo(f"  candidate {e.reason()}")
        for w in res.warnings:
            typer.echo(f"warning: {w}", err=True)
        for s in res.spheres:
            typer.echo(f"sphere ({s.cx:.2f}, {s.cy:.2f}) r={s.r:.2f} px, rim rms {s.rim_rms:.2f} px")
        kept = int(res.kept.sum())
        unc = res.uncertainty[res.kept]
        typer.echo(f"{kept} of {len(res.names)} lights, uncertainty (90%) median {float(_median(unc)):.2f} deg, "
                   f"max {float(unc.max()):.2f} deg")
        if res.positions is not None:
            d = (res.positions[res.kept] ** 2).sum(axis=1) ** 0.5
            typer.echo(f"near lights: median distance {float(_median(d)):.0f} px, "
                       f"triangulation residual median {float(_median(res.residual[res.kept])):.2f} px")
        typer.echo(f"wrote {res.lp}, {res.report}, {res.capture_json}")


def _median(a):
    return np.median(a) if len(a) else float("nan")


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _split_args(args: list[str], sphere_values: list[str]) -> tuple[Path, list[tuple[float, float, float]]]:
    """``--sphere CX CY R``: click gives ``CX`` to the option and ``CY R`` to the positionals (in order).

    A value may also be one string ``"CX CY R"`` or ``CX,CY,R``. What is left is the capture folder.
    """
    unknown = [a for a in args if a.startswith("-") and not _is_number(a)]
    if unknown:
        raise ParameterError(f"{unknown[0]}: no such option of tessera lights; see tessera lights --help")
    spheres = []
    for value in sphere_values:
        if len(value.replace(",", " ").split()) == 1:
            nums = [a for a in args if _is_number(a)][:2]
            if len(nums) < 2:
                raise ParameterError(f"--sphere {value}: give three numbers 'CX CY R' in pixels")
            for n in nums:
                args.remove(n)
            value = " ".join([value, *nums])
        spheres.append(_parse_sphere(value))
    if len(args) != 1:
        raise ParameterError(f"give exactly one capture folder (got {' '.join(args) or 'none'})")
    return Path(args[0]), spheres


def _parse_sphere(text: str) -> tuple[float, float, float]:
    parts = text.replace(",", " ").split()
    try:
        cx, cy, r = (float(p) for p in parts)
    except ValueError:
        raise ParameterError(f"--sphere {text!r}: give three numbers 'CX CY R' in pixels") from None
    if r <= 0:
        raise ParameterError(f"--sphere {text!r}: the radius R must be > 0 (pixels)")
    return cx, cy, r
