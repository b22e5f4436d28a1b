"""`tessera ingest` (not yet implemented: registered by the module that implements it)."""


def register(app) -> None:
    """Add this subcommand to the Typer app."""
