"""`tessera simulate`: render a capture set (or a tiled campaign) from a scene preset or file."""

from __future__ import annotations

import sys
import time
import tomllib
from pathlib import Path

import typer

from pipeline.errors import ParameterError

STREAM_BYTES = 2 * 1024**3
"""Above this size of the images, ``simulate`` renders and writes one image at a time."""


def parse_set(items: list[str]) -> dict:
    """``key.sub=value`` pairs (values in TOML syntax, bare words as strings) -> nested dict."""
    out: dict = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ParameterError(f"--set {item!r}: expected KEY=VALUE, e.g. --set size=[64,64]")
        try:
            parsed = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            parsed = value
        node = out
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = parsed
    return out


def register(app) -> None:
    """Add ``simulate`` to the Typer app."""

    @app.command("simulate")
    def simulate(
        scene: str = typer.Option("mosaic", "--scene", "-s",
                                  help="Preset name (mosaic, leaf, coins, chart, ceiling, ...) or a .toml/.json scene file."),
        out: Path | None = typer.Option(None, "--out", "-o", help="Output folder (must not exist unless --overwrite)."),
        set_: list[str] = typer.Option([], "--set", help="Override a scene key, e.g. --set size=[64,64] "
                                       "--set effects.noise=true (repeatable)."),
        seed: int | None = typer.Option(None, "--seed", help="Random seed (overrides the scene's)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output folder."),
        stream: bool = typer.Option(False, "--stream", help="Render and write one image at a time "
                                    "(automatic when the images would take more than 2 GiB)."),
        list_: bool = typer.Option(False, "--list", help="List the presets and exit."),
    ) -> None:
        """Render a simulated capture set: uint16 TIFFs, lights.lp, capture.json and truth/."""
        from pipeline.simulate import list_presets, load_scene, render, write_simulation  # lazy: pipeline.simulate, loaded when simulate() runs, not at every command's start

        if list_:
            typer.echo("\n".join(list_presets()))
            return
        if out is None:
            raise ParameterError("--out is missing: give the folder to write the capture set to, e.g. --out sim/mosaic")
        overrides = parse_set(set_)
        if seed is not None:
            overrides["seed"] = seed
        sc = load_scene(scene, overrides or None)
        t0 = time.perf_counter()
        h, w = sc.size
        n_lights = {"broncolor-48": 48, "poly-58": 58, "flash-18": 18}[sc.lights.dome] if sc.lights.kind == "dome" \
            else (sc.lights.count if sc.lights.kind == "free-hand" else len(sc.lights.directions or []))
        stream = stream or n_lights * h * w * sc.channels * sc.bit_depth // 8 > STREAM_BYTES
        result = render(sc, lazy=stream)
        if hasattr(result, "tiles") and sys.stderr.isatty():
            from rich.progress import Progress  # lazy: rich.progress, loaded when simulate() runs, not at every command's start

            with Progress(transient=True) as bar:
                task = bar.add_task("rendering tiles", total=1.0)
                path = write_simulation(result, out, overwrite=overwrite,
                                        progress=lambda f, step: bar.update(task, completed=f, description=step))
        else:
            path = write_simulation(result, out, overwrite=overwrite)
        if hasattr(result, "tiles"):
            n = sum(len(t.simulation.images) for t in result.tiles)
            typer.echo(f"wrote campaign {sc.name!r}: {len(result.tiles)} tiles, {n} images -> {path} "
                       f"({time.perf_counter() - t0:.1f} s)")
        else:
            n, (h, w), c = len(result.lights), result.shape, sc.channels
            typer.echo(f"wrote {n} images {w}x{h}x{c} uint{sc.bit_depth} ({sc.encoding}) + lights.lp -> {path} "
                       f"({time.perf_counter() - t0:.1f} s)")
