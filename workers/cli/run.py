"""`tessera run CAMPAIGN --out MOSAIC`: lights, fit every tile, stitch: one result for export/relight."""

from __future__ import annotations

from pathlib import Path

import typer

from pipeline.options import CAMPAIGN_BASIS, CampaignOptions
from workers.cli.options import flag
from workers.cli.stitch import summary


def register(app: typer.Typer) -> None:
    """Add this subcommand to the Typer app."""

    @app.command("run")
    def run_cmd(
        campaign: Path = typer.Argument(..., help="Campaign folder (campaign.json + one capture set per tile)."),
        out: Path = typer.Option(..., "--out", "-o", help="Stitched result to write; tile fits go to OUT.tiles/."),
        solver: str = flag(CampaignOptions, "fit.solver"),
        basis: str = flag(CampaignOptions, "fit.basis", default=CAMPAIGN_BASIS,
                          help_extra=f"Default {CAMPAIGN_BASIS}: one learnt basis for the whole campaign (BENCHMARKS "
                                     "realmosaic); rotated tiles: ptm or hsh."),
        demosaic: str = flag(CampaignOptions, "fit.demosaic"),
        relearn: bool = typer.Option(False, "--relearn-basis", help="Learn the campaign's basis again from every "
                                     "tile (else new tiles are projected onto the stored one)."),
        chunk: int = flag(CampaignOptions, "stitch.chunk"),
        fit_chunk: int = flag(CampaignOptions, "fit_chunk"),
        no_lights: bool = typer.Option(False, "--no-lights", help="Keep each tile's .lp; do not calibrate from spheres."),
        scheduler: str = typer.Option(None, "--scheduler", help="Address of a dask scheduler (default: local)."),
        cluster: str = typer.Option(None, "--cluster", envvar="TESSERA_CLUSTER",
                                    help="local (default), a scheduler address, slurm or kubernetes."),
        cluster_config: Path = typer.Option(None, "--cluster-config", envvar="TESSERA_CLUSTER_CONFIG",
                                            help="YAML with the slurm:/kubernetes: parameters (deploy/cluster.yaml)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out."),
    ) -> None:
        """Process a campaign end to end and print where the result and its layout picture are."""
        from workers.runtime.backends import resolve_cluster  # lazy: workers.runtime.backends, loaded when run_cmd() runs, not at every command's start
        from workers.runtime.cluster import scheduler_for  # lazy: workers.runtime.cluster, loaded when run_cmd() runs, not at every command's start
        from workers.campaign.run import run_campaign  # lazy: workers.campaign.run, loaded when run_cmd() runs, not at every command's start
        from workers.runtime.progress import terminal_progress  # lazy: workers.runtime.progress, loaded when run_cmd() runs, not at every command's start

        options = CampaignOptions.model_validate({"fit": {"basis": basis, "solver": solver, "demosaic": demosaic},
                                                  "stitch": {"chunk": chunk}, "fit_chunk": fit_chunk,
                                                  "calibrate_lights": not no_lights, "relearn_basis": relearn})
        with scheduler_for(resolve_cluster(cluster, scheduler), cluster_config) as scheduler, \
                terminal_progress("run") as progress:
            path = run_campaign(campaign, out, options=options, scheduler=scheduler, progress=progress,
                                overwrite=overwrite)
        typer.echo(summary(path))
