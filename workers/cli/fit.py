"""`tessera fit CAPTURE --out RESULT`: the chunked fit on dask (local cluster or --scheduler)."""

from __future__ import annotations

from pathlib import Path

import typer

from pipeline.errors import OutputExists, ParameterError
from pipeline.options import FitOptions
from workers.cli.options import flag


def _floats(text: str | None, name: str) -> tuple[float, ...] | None:
    if text is None or not text.strip():
        return None
    try:
        return tuple(float(v) for v in text.replace(",", " ").split())
    except ValueError:
        raise ParameterError(f"{name} {text!r}: give numbers separated by commas, e.g. 0.15,0.44") from None


def condition_report(attrs: dict) -> str:
    """The condition report of a result's attrs, as printed by ``tessera fit``."""
    cond = attrs.get("condition", {})
    lines = [
        f"basis {attrs.get('basis')} ({len(attrs.get('terms') or [])} terms), solver {attrs.get('solver')}, "
        f"{len(attrs.get('lights', []))} lights, {attrs.get('width')}x{attrs.get('height')} px",
        f"condition number {cond.get('condition', float('nan')):.3g} "
        f"(after conditioning {cond.get('condition_conditioned', float('nan')):.3g}), "
        f"effective rank {cond.get('effective_rank')} of {cond.get('terms')}",
        f"luminance scale {attrs.get('luminance_scale'):g}; MV thresholds "
        + (", ".join(f"{t:.3f}" for t in attrs.get("thresholds", [])) or "none"),
        f"flagged pixels {100 * cond.get('flagged_fraction', 0.0):.2f}%"
        + "".join(f"; {name} {100 * v:.2f}%" for name, v in sorted(cond.get("flagged", {}).items()) if v > 0),
    ]
    prof = attrs.get("profile", {})
    if prof:
        lines.append(f"time {prof.get('total', 0):.1f} s (scale {prof.get('scale', 0):.1f}, fit {prof.get('fit', 0):.1f}, "
                     f"classes {prof.get('classes', 0):.1f}); blocks fitted {prof.get('blocks_fitted')}, "
                     f"resumed {prof.get('blocks_resumed')}")
    return "\n".join(lines)


#: The basis `tessera fit` uses when none is named: chosen from `tessera bench realdata` (BENCHMARKS.md):
#: the learnt rbf basis relit icon-handheld's held-out photos best of every basis and of relight-cli's.
#: The library's FitOptions default stays the thesis's PTM.
DEFAULT_BASIS = "rbf"


def register(app: typer.Typer) -> None:
    """Add this subcommand to the Typer app."""

    @app.command("fit")
    def fit_cmd(
        capture: Path = typer.Argument(..., help="Capture folder, or a store written by `tessera ingest`."),
        out: Path = typer.Option(..., "--out", "-o", help="Result group to write (zarr v3)."),
        solver: str = flag(FitOptions, "solver"),
        basis: str = flag(FitOptions, "basis", default=DEFAULT_BASIS,
                          help_extra=f"Default {DEFAULT_BASIS}: the best on real glossy captures (README, BENCHMARKS realdata); "
                                     "ptm is the thesis's."),
        gamma: float = flag(FitOptions, "gamma"),
        classes: int = flag(FitOptions, "n_classes", "--classes", default=None,
                            help_extra="Default 3, or one more than the --thresholds given."),
        thresholds: str = flag(FitOptions, "thresholds", default=None, help_extra="Numbers separated by commas."),
        normals: str = flag(FitOptions, "normals"),
        dtype: str = flag(FitOptions, "dtype"),
        demosaic: str = flag(FitOptions, "demosaic"),
        scheduler: str = typer.Option(None, "--scheduler", help="Address of a dask scheduler (default: a local cluster)."),
        cluster: str = typer.Option(None, "--cluster", envvar="TESSERA_CLUSTER",
                                    help="local (default), a scheduler address, slurm or kubernetes."),
        cluster_config: Path = typer.Option(None, "--cluster-config", envvar="TESSERA_CLUSTER_CONFIG",
                                            help="YAML with the slurm:/kubernetes: parameters (deploy/cluster.yaml)."),
        chunk: int = typer.Option(512, "--chunk", help="Spatial block and result chunk size (pixels)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out."),
    ) -> None:
        """Fit PTM + gloss layers block by block on dask; prints the condition report."""
        from workers.runtime.backends import resolve_cluster  # lazy: workers.runtime.backends, loaded when fit_cmd() runs, not at every command's start
        from workers.runtime.cluster import client_started, scheduler_for  # lazy: workers.runtime.cluster, loaded when fit_cmd() runs, not at every command's start

        scheduler = resolve_cluster(cluster, scheduler)
        cuts = _floats(thresholds, "--thresholds")
        if classes is None:
            classes = len(cuts) + 1 if cuts else 3
        options = FitOptions(basis=basis, solver=solver, gamma=gamma, n_classes=classes,
                             thresholds=cuts, normals=normals, dtype=dtype, demosaic=demosaic)
        if out.exists() and not overwrite:
            raise OutputExists(out)  # before a cluster is started for nothing
        with scheduler_for(scheduler, cluster_config) as scheduler, client_started(scheduler) as client_future:
            # imported while the cluster starts in the background (a local one's workers import on the other core)
            from pipeline.io.result import open_result  # lazy: pipeline.io.result, loaded when fit_cmd() runs, not at every command's start
            from workers.fit.run import run_fit  # lazy: workers.fit.run, loaded when fit_cmd() runs, not at every command's start
            from workers.runtime.progress import terminal_progress  # lazy: workers.runtime.progress, loaded when fit_cmd() runs, not at every command's start

            with terminal_progress("fit") as progress:
                path = run_fit(capture, out, options=options, progress=progress, chunk=chunk, overwrite=overwrite,
                               client_future=client_future)
        typer.echo(f"wrote {path}")
        typer.echo(condition_report(open_result(path).attrs))
