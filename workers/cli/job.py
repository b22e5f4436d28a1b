"""`tessera job JOB.json`: run a job description the way the service runs a job's attempt."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    """Add this subcommand to the Typer app."""

    @app.command("job")
    def job_cmd(
        description: Path = typer.Argument(..., metavar="JOB", help="Job description (JSON): campaign, out, params, "
                                           "export, store; relative paths are taken from its folder."),
        scheduler: str = typer.Option(None, "--scheduler", help="Address of a dask scheduler (default: a local "
                                      "cluster for the whole job)."),
        cluster: str = typer.Option(None, "--cluster", envvar="TESSERA_CLUSTER",
                                    help="local (default), a scheduler address, slurm or kubernetes."),
        cluster_config: Path = typer.Option(None, "--cluster-config", envvar="TESSERA_CLUSTER_CONFIG",
                                            help="YAML with the slurm:/kubernetes: parameters (deploy/cluster.yaml)."),
    ) -> None:
        """Run a job description (stage, campaign, export) as the service does; print where its result is.

        The description is what the service gives each attempt of a job (docs/ARCHITECTURE.md, "A job
        as a library"): the campaign folder and the result (or their URLs in a store), the options of
        `tessera run`, whether to export. A finished result at `out` is reused, as a re-run attempt does.
        """
        from workers.runtime.backends import resolve_cluster  # lazy: workers.runtime.backends, loaded when job_cmd() runs, not at every command's start
        from workers.runtime.cluster import client_for, scheduler_for  # lazy: workers.runtime.cluster (dask), loaded when job_cmd() runs
        from workers.job import load_job, run_job  # lazy: workers.job (the campaign, the fit), loaded when job_cmd() runs
        from workers.runtime.progress import terminal_progress  # lazy: workers.runtime.progress, loaded when job_cmd() runs, not at every command's start

        job = load_job(description)
        with scheduler_for(resolve_cluster(cluster, scheduler), cluster_config) as address, \
                terminal_progress("job") as progress:
            if address is not None:
                result = run_job(job, scheduler=address, progress=progress)
            else:  # one local cluster for every step, as the service's
                with client_for(None, set_as_default=False) as client:
                    result = run_job(job, scheduler=client.scheduler.address, progress=progress)
        typer.echo(f"result {result}")
        for name in ("export", "export.zip") if job.export else ():
            if _exists(job, _beside(result, name)):
                typer.echo(f"{name} {_beside(result, name)}")


def _beside(result: str, name: str) -> str:
    return f"{result.rstrip('/').rsplit('/', 1)[0]}/{name}"


def _exists(job, path: str) -> bool:
    """Is ``path`` (the export beside the result, local or in the job's store) there?"""
    if job.store is None:
        return Path(path).exists()
    from storage.store import store_fs, store_path  # lazy: storage.store (fsspec), loaded when the job has a store

    return store_fs(job.store.mapping()).exists(store_path(path))
