"""``tessera acquire``: take capture sets: a dome over USB, or free hand with live coverage."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import typer

from pipeline.bases import get_basis
from pipeline.errors import ParameterError
from workers.cli.simulate import parse_set

acquire_app = typer.Typer(help="Take capture sets: fire a USB dome LED by LED, or watch a free-hand session.",
                          no_args_is_help=True)

FAULTS = ("permission", "timeout", "unplug:N", "stuck:N")


def _camera(spec: str, backend, timeout_s: float):
    from workers.acquire.folder import FolderCamera  # lazy: workers.acquire.folder, loaded when _camera() runs, not at every command's start
    from workers.acquire.ptp import PtpCamera  # lazy: workers.acquire.ptp, loaded when _camera() runs, not at every command's start

    if spec == "ptp":
        return PtpCamera(backend=backend, capture_timeout_s=timeout_s)
    if spec.startswith("folder:") and len(spec) > 7:
        return FolderCamera(spec[7:], timeout_s=timeout_s)
    raise ParameterError(f"--camera {spec!r}: use ptp (a camera on USB) or folder:PATH (its tethering software's folder)")


def _simulated(scene: str, set_: list[str], faults: list[str]):
    from workers.acquire.simusb import SimBackend  # lazy: workers.acquire.simusb, loaded when _simulated() runs, not at every command's start

    kw: dict = {"stuck": set()}
    for f in faults:
        name, _, value = f.partition(":")
        if name in ("permission", "timeout") and not value:
            kw["permission" if name == "permission" else "hang"] = True
        elif name in ("unplug", "stuck") and value.isdigit() and int(value) >= 1:
            if name == "unplug":
                kw["unplug_after"] = int(value)
            else:
                kw["stuck"].add(int(value) - 1)
        else:
            raise ParameterError(f"--simulate-fault {f!r}: use one of {', '.join(FAULTS)} (N counts from 1)")
    return SimBackend.dome_and_camera(scene, parse_set(set_) or None, **kw)


def _check_upload(url: str | None, api_key: str | None) -> None:
    """Refuse a bad --upload before the session starts."""
    if url is None:
        return
    from workers.acquire.upload import parse_target  # lazy: workers.acquire.upload, loaded when _check_upload() runs, not at every command's start

    parse_target(url)
    if not (api_key or os.environ.get("TESSERA_API_KEY")):
        raise ParameterError("--api-key is missing (or set TESSERA_API_KEY): --upload needs an institution key")


def _upload(out: Path, url: str | None, api_key: str | None) -> None:
    if url is None:
        return
    from workers.acquire.upload import upload_set  # lazy: workers.acquire.upload, loaded when _upload() runs, not at every command's start

    report = upload_set(out, url, api_key=api_key or os.environ.get("TESSERA_API_KEY", ""))
    typer.echo(f"uploaded {out.name} ({report.bytes} bytes, {report.attempts} attempt(s)) -> {url}")


UPLOAD_HELP = "Send the finished set to the service's tile URL (.../api/v1/campaigns/ID/tiles/NAME) as a resumable upload."
KEY_HELP = "Institution API key for --upload (default: $TESSERA_API_KEY)."


@acquire_app.command("dome")
def dome_cmd(
    dome: Path = typer.Option(None, "--dome", "-d", help="Dome file (TOML: name, calibration .lp, USB ids, brightness)."),
    out: Path = typer.Option(..., "--out", "-o", help="Capture set folder to write (an unfinished session there is resumed)."),
    camera: str = typer.Option("ptp", "--camera", help="ptp (a PTP camera on USB) or folder:PATH (tethering software's folder)."),
    retakes: int = typer.Option(1, "--retakes", help="How often a dark photograph is retaken before its LED is flagged."),
    encoding: str = typer.Option(None, "--encoding", help="srgb or linear: how the camera's files encode light (capture.json)."),
    timeout: float = typer.Option(30.0, "--timeout", help="Seconds to wait for each photograph."),
    upload: str = typer.Option(None, "--upload", help=UPLOAD_HELP),
    api_key: str = typer.Option(None, "--api-key", help=KEY_HELP),
    simulate: str = typer.Option(None, "--simulate", help="Drive a simulated dome and camera showing this scene "
                                 "(preset or file, as tessera simulate); writes --dome from the scene if missing."),
    set_: list[str] = typer.Option([], "--set", help="With --simulate: override a scene key (as tessera simulate)."),
    fault: list[str] = typer.Option([], "--simulate-fault",
                                    help="With --simulate: permission, timeout, unplug:N or stuck:N (tests)."),
) -> None:
    """Fire each LED of a USB dome in turn, photograph, check, and write the capture set as it goes."""
    from workers.acquire.dome import load_dome, write_dome  # lazy: workers.acquire.dome, loaded when dome_cmd() runs, not at every command's start
    from workers.acquire.session import run_dome_session  # lazy: workers.acquire.session, loaded when dome_cmd() runs, not at every command's start

    if encoding not in (None, "srgb", "linear"):
        raise ParameterError(f"--encoding {encoding!r}: use srgb or linear")
    if retakes < 0:
        raise ParameterError(f"--retakes {retakes}: must be 0 or more")
    if timeout <= 0:
        raise ParameterError(f"--timeout {timeout}: must be > 0 seconds")
    if camera != "ptp" and not (camera.startswith("folder:") and len(camera) > 7):
        raise ParameterError(f"--camera {camera!r}: use ptp (a camera on USB) or folder:PATH (its tethering software's folder)")
    if dome is None:
        raise ParameterError("--dome is missing: give the dome file (TOML), e.g. --dome domes/broncolor-48.toml")
    _check_upload(upload, api_key)
    backend = None
    if simulate is not None:
        backend = _simulated(simulate, set_, fault)
        if not dome.exists():
            lights = backend.bench.scene.lights
            write_dome(dome, lights.dome if lights.kind == "dome" else backend.bench.scene.name,
                       backend.bench.directions, settle_ms=0)
            typer.echo(f"wrote the simulated dome's file {dome} ({len(backend.bench.directions)} LEDs)")
        encoding = encoding or backend.bench.scene.encoding
    elif fault or set_:
        raise ParameterError("--set and --simulate-fault need --simulate SCENE")
    d = load_dome(dome)
    run = dict(driver=d.driver(backend), camera=_camera(camera, backend, timeout), retakes=retakes, encoding=encoding)
    if sys.stderr.isatty():
        from rich.progress import Progress  # lazy: rich.progress, loaded when dome_cmd() runs, not at every command's start

        with Progress(transient=True) as bar:
            task = bar.add_task(f"dome {d.name}", total=1.0)
            report = run_dome_session(d, out, **run, progress=lambda f, step: bar.update(task, completed=f,
                                                                                         description=step))
    else:
        report = run_dome_session(d, out, **run)
    for w in report.warnings:
        typer.echo(f"warning: {w}", err=True)
    resumed = f", resumed after {report.resumed_from}" if report.resumed_from else ""
    flagged = f"; flagged LEDs {', '.join(map(str, report.flagged))}" if report.flagged else ""
    typer.echo(f"wrote {report.kept} of {report.leds} photographs of dome {d.name!r} -> {report.out}"
               f" ({report.retakes} retaken{resumed}){flagged}")
    _upload(report.out, upload, api_key)


def _sphere(text: str | None):
    if text is None:
        return None
    from pipeline.lights import Sphere  # lazy: pipeline.lights, loaded when _sphere() runs, not at every command's start

    try:
        cx, cy, r = (float(v) for v in text.split(","))
    except ValueError:
        raise ParameterError(f"--sphere {text!r}: give CX,CY,R in pixels, e.g. --sphere 120,88,40") from None
    if r <= 0:
        raise ParameterError(f"--sphere {text!r}: the radius R must be > 0")
    return Sphere(cx, cy, r)


@acquire_app.command("watch")
def watch_cmd(
    folder: Path = typer.Argument(..., help="Folder the camera's software saves the photographs to."),
    out: Path = typer.Option(..., "--out", "-o", help="Capture set folder to write (an unfinished session there is resumed)."),
    basis: str = typer.Option("ptm", "--basis", help="Basis the set will be fitted with (ptm, drew, hsh2, hsh3)."),
    min_lights: int = typer.Option(30, "--min-lights", help="Stop once this many lights cover the hemisphere well."),
    max_gap: float = typer.Option(120.0, "--max-gap", help="Warn 'one-sided' when an azimuth sector this wide (deg) has no light."),
    max_condition: float = typer.Option(10.0, "--max-condition", help="Warn 'too sparse' above this condition number of the fit."),
    sphere: str = typer.Option(None, "--sphere", help="The calibration sphere CX,CY,R in pixels (default: found in the first images)."),
    max_images: int = typer.Option(None, "--max-images", help="Stop after this many new images."),
    idle: float = typer.Option(300.0, "--idle", help="Stop when no new image has come for this many seconds."),
    png: Path = typer.Option(None, "--png", help="Coverage picture, rewritten after each image (default: OUT.coverage.png)."),
    existing: bool = typer.Option(False, "--existing", help="Take the images already in the folder too."),
    keep_going: bool = typer.Option(False, "--keep-going", help="Do not stop when the coverage is enough."),
    encoding: str = typer.Option(None, "--encoding", help="srgb or linear: how the camera's files encode light (capture.json)."),
    upload: str = typer.Option(None, "--upload", help=UPLOAD_HELP),
    api_key: str = typer.Option(None, "--api-key", help=KEY_HELP),
) -> None:
    """Build a free-hand capture set from a folder, showing the light coverage live; stop when enough."""
    from workers.acquire.coverage import coverage_table  # lazy: workers.acquire.coverage, loaded when watch_cmd() runs, not at every command's start
    from workers.acquire.freehand import run_watch  # lazy: workers.acquire.freehand, loaded when watch_cmd() runs, not at every command's start

    try:
        get_basis(basis)
    except ParameterError as exc:
        raise ParameterError(f"--basis {basis!r}: {str(exc).split('; ', 1)[-1]}") from None
    if encoding not in (None, "srgb", "linear"):
        raise ParameterError(f"--encoding {encoding!r}: use srgb or linear")
    if min_lights < 1:
        raise ParameterError(f"--min-lights {min_lights}: must be at least 1")
    if not 0 < max_gap < 360:
        raise ParameterError(f"--max-gap {max_gap}: must be between 0 and 360 degrees")
    if max_condition <= 1:
        raise ParameterError(f"--max-condition {max_condition}: must be > 1")
    if max_images is not None and max_images < 1:
        raise ParameterError(f"--max-images {max_images}: must be at least 1")
    if idle <= 0:
        raise ParameterError(f"--idle {idle}: must be > 0 seconds")
    if not folder.is_dir():
        raise ParameterError(f"{folder}: no such folder to watch; give the folder the camera software writes to")
    _check_upload(upload, api_key)
    circle = _sphere(sphere)
    png = png or out.with_name(out.name + ".coverage.png")
    live = None
    if sys.stdout.isatty():
        from rich.live import Live  # lazy: rich.live, loaded when watch_cmd() runs, not at every command's start

        live = Live(refresh_per_second=4, transient=False)
        live.start()

    def show(cov, message):
        if live is not None:
            from rich.console import Group  # lazy: rich.console, loaded when show() runs, not at every command's start
            from rich.text import Text  # lazy: rich.text, loaded when show() runs, not at every command's start

            live.update(Group(coverage_table(cov), Text(message, style="dim")))
        else:
            typer.echo(f"{message} | {cov.summary()}")

    try:
        report = run_watch(folder, out, basis=basis, min_lights=min_lights, max_gap_deg=max_gap,
                           max_condition=max_condition, sphere=circle, max_images=max_images, idle_s=idle, png=png,
                           encoding=encoding, existing=existing, on_update=show, stop_when_enough=not keep_going)
    finally:
        if live is not None:
            live.stop()
    for w in report.warnings:
        typer.echo(f"warning: {w}", err=True)
    for w in report.coverage.warnings:
        typer.echo(f"warning: coverage: {w}", err=True)
    typer.echo(f"wrote {report.kept} images -> {report.out} (stopped: {report.stopped}); {report.coverage.summary()}; "
               f"coverage picture {png}")
    _upload(report.out, upload, api_key)


def register(app: typer.Typer) -> None:
    app.add_typer(acquire_app, name="acquire")
