"""The ``tessera`` console script's module.

multiprocessing starts every local worker by running the main script again (as ``__mp_main__``),
so whatever the script imports, each worker imports too. The script imports this module, which
imports nothing: the command line is loaded only when the script runs as the main program.
"""

from __future__ import annotations


def run() -> None:
    """Run the ``tessera`` command line (:func:`workers.cli.run`)."""
    from workers.cli import run as cli_run  # lazy: the command line's modules are for the main process only

    cli_run()
