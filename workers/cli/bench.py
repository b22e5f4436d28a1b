"""``tessera bench NAME``: benchmarks. Each lives in ``workers/bench/<module>.py`` with ``register(bench_app)``;
NAME is the module's name with ``-`` for ``_``."""

from __future__ import annotations

import importlib

import typer

BENCHMARKS = ("scale", "accuracy", "lights", "stitch", "viewer", "api", "cluster", "cluster_stitch", "peer", "realdata",
              "realmosaic", "bigrun", "capacity")

bench_app = typer.Typer(help="Benchmarks; each writes its table into BENCHMARKS.md.", no_args_is_help=True)


def register(app: typer.Typer) -> None:
    for name in BENCHMARKS:
        importlib.import_module(f"workers.bench.{name}").register(bench_app)
    app.add_typer(bench_app, name="bench")
