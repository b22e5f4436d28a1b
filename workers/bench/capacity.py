"""``tessera bench capacity``: the wall time of a 1.2-gigapixel ceiling and a 10-gigapixel nave on 2 / 16 / 64 /
256 cores, from per-step rates given as inputs (or taken from a ``tessera bench bigrun`` record).

The rates are core-seconds of CPU (the job's and its workers' together): the fit per megapixel of tile and
per image (``--fit-rate``), the stitch (registration, gains, blend, pyramid) and the export (the IIIF
pyramids of every layer) per megapixel of mosaic, and the bytes through the store per megapixel of mosaic
(stitch and export, read and written). The model:

* fit: ``tiles x tile Mpx x images x fit-rate`` core-seconds shared out over the cores (a tile's fit is
  tasks over its blocks: a 24-Mpx tile has ~90 blocks of 512^2, so 256 cores stay busy on 100 tiles);
* stitch and export: ``(stitch-rate + export-rate) x mosaic Mpx`` core-seconds over the cores (tasks over
  output chunks and pairs: a 1.2-gigapixel mosaic has ~4600 chunks of 512^2);
* every step at ``--efficiency`` of linear scaling; the job's own solves (placement, gains) and the
  scheduler's start are left out;
* the store must deliver the bandwidth of the last column (its bytes per Mpx over the stitch and export's
  wall time).
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from workers.bench.common import markdown_table

#: the surfaces of every capacity table: (name, mosaic megapixels, tiles of 24 Mpx x 50 images)
SURFACES = (("1.2-gigapixel ceiling", 1200.0, 100), ("10-gigapixel nave", 10000.0, 834))
CORES = (2, 16, 64, 256)
#: the rates when none are given (the bigrun's: BENCHMARKS.md, section "bigrun")
DEFAULTS = {"fit": 1.83, "stitch": 2.36, "export": 3.99, "store_mb": 678.0}


def rates_of_record(record: dict, fitted_tiles: int | None = None) -> dict:
    """The rates of a ``tessera bench bigrun`` record (``bigrun.json``) whose campaign and export steps
    completed: the lights and fit phases' CPU per Mpx of tile per image (over ``fitted_tiles``, the tiles
    that step fitted: default every tile), the stitch phase's and the export's CPU and store bytes per
    Mpx of mosaic."""
    steps = record["steps"]
    for name in ("campaign", "export"):
        if not steps.get(name, {}).get("completed", False):
            raise typer.BadParameter(f"the record's {name} step did not complete; run it to its end first")
    phases = {p["step"]: p for p in steps["campaign"]["phases"]}
    phases["export"] = steps["export"]["phases"][0]
    scene = record["scene"]
    rows, cols = scene["campaign"]["tiles"]
    side = scene["campaign"]["tile_size"][0]
    tiles = fitted_tiles if fitted_tiles is not None else rows * cols
    mpx = record["mosaic"]["mpx"]

    def cpu(*names) -> float:
        return sum(phases[n]["job_cpu_s"] + phases[n]["workers_cpu_s"] for n in names if n in phases)

    def traffic(*names) -> float:
        return sum(phases[n]["read_mb"] + phases[n]["written_mb"] for n in names if n in phases)

    return {"fit": cpu("lights", "fit") / (tiles * side * side / 1e6 * scene["lights"]["count"]),
            "stitch": cpu("stitch") / mpx, "export": cpu("export") / mpx,
            "store_mb": traffic("stitch", "export") / mpx}


def capacity_rows(rates: dict, *, tile_mpx: float, images: int, efficiency: float) -> list[list]:
    """Per surface and core count: fit, stitch and export wall (min), total (min), store bandwidth (GB/s)."""
    rows = []
    for name, mpx, tiles in SURFACES:
        fit_core_s = tiles * tile_mpx * images * rates["fit"]
        stitch_core_s, export_core_s = rates["stitch"] * mpx, rates["export"] * mpx
        for cores in CORES:
            fit, stitch, export = (c / (cores * efficiency) for c in (fit_core_s, stitch_core_s, export_core_s))
            rows.append([name, cores, _minutes(fit, 1), _minutes(stitch, 2), _minutes(export, 2),
                         _minutes(fit + stitch + export, 1),
                         round(rates["store_mb"] * mpx / 1e3 / max(stitch + export, 1e-9), 2)])
    return rows


def _minutes(seconds: float, digits: int):
    """Minutes, whole from 100 on (the table's cells stay plain numbers)."""
    return round(seconds / 60) if seconds >= 6000 else round(seconds / 60, digits)


def render(rates: dict, *, tile_mpx: float, images: int, efficiency: float, source: str) -> str:
    """The table and its inputs, as markdown."""
    lines = [f"Inputs ({source}): fit {rates['fit']:.3f} core-s per Mpx of tile per image; stitch "
             f"{rates['stitch']:.2f} and export {rates['export']:.2f} core-s per Mpx of mosaic; store "
             f"{rates['store_mb']:.0f} MB per Mpx of mosaic; tiles of {tile_mpx:g} Mpx x {images} images; "
             f"{efficiency:.2f} of linear scaling.", "",
             markdown_table(["surface", "cores", "fit (min)", "stitch (min)", "export (min)", "total (min)",
                             "store bandwidth, stitch + export (GB/s)"],
                            capacity_rows(rates, tile_mpx=tile_mpx, images=images, efficiency=efficiency))]
    return "\n".join(lines)


def register(bench_app) -> None:
    @bench_app.command("capacity")
    def capacity_cmd(
        fit_rate: float | None = typer.Option(None, "--fit-rate", min=0.0,
                                              help="Fit (lights + fit) core-s per Mpx of tile per image "
                                                   f"[default: {DEFAULTS['fit']}, the bigrun's: BENCHMARKS.md 'bigrun']."),
        stitch_rate: float | None = typer.Option(None, "--stitch-rate", min=0.0,
                                                 help=f"Stitch core-s per Mpx of mosaic [default: {DEFAULTS['stitch']}]."),
        export_rate: float | None = typer.Option(None, "--export-rate", min=0.0,
                                                 help=f"Export core-s per Mpx of mosaic [default: {DEFAULTS['export']}]."),
        store_mb: float | None = typer.Option(None, "--store-mb", min=0.0,
                                              help="Store MB (read + written) per Mpx of mosaic, stitch and export "
                                                   f"[default: {DEFAULTS['store_mb']}]."),
        record: Path | None = typer.Option(None, "--record", exists=True, dir_okay=False,
                                           help="A `tessera bench bigrun` bigrun.json: its rates in place of the "
                                                "defaults (a rate option given still wins)."),
        fitted_tiles: int | None = typer.Option(None, "--fitted-tiles", min=1,
                                                help="Tiles the record's campaign step fitted (a resumed run)."),
        tile_mpx: float = typer.Option(24.0, "--tile-mpx", min=0.1, help="Megapixels of a tile."),
        images: int = typer.Option(50, "--images", min=1, help="Images (lights) per tile."),
        efficiency: float = typer.Option(1.0, "--efficiency", min=0.05, max=1.0, help="Fraction of linear scaling."),
    ) -> None:
        """The ceiling's and the nave's wall time on 2 / 16 / 64 / 256 cores from per-step rates."""
        given = {"fit": fit_rate, "stitch": stitch_rate, "export": export_rate, "store_mb": store_mb}
        base, source = dict(DEFAULTS), "the defaults"
        if record is not None:
            try:
                base = rates_of_record(json.loads(record.read_text()), fitted_tiles)
            except (ValueError, KeyError, TypeError) as exc:
                raise typer.BadParameter(f"{record}: not a complete `tessera bench bigrun` record ({exc})",
                                         param_hint="--record") from None
            source = f"measured in {record}"
        named = sorted(k for k, v in given.items() if v is not None)
        rates = {k: v if v is not None else base[k] for k, v in given.items()}
        source += f"; {', '.join(named)} given" if named else ""
        typer.echo(render(rates, tile_mpx=tile_mpx, images=images, efficiency=efficiency, source=source))
