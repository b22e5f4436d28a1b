"""`tessera bench viewer` (registered by the module that implements it)."""


def register(bench_app) -> None:
    """Add this benchmark to the bench group."""
