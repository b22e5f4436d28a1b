"""The ``tessera`` console script's module.

multiprocessing starts every local worker by running the main script again (as ``__mp_main__``),
so whatever the script imports, each worker imports too. The script imports this module, which
imports nothing: the command line is loaded only when the script runs as the main program.
"""

from __future__ import annotations


def run() -> None:
    """Run the ``tessera`` command line (:func:`workers.cli.run`); a command that will start a local
    cluster first starts the server its workers are forked from (:mod:`workers.runtime.forkserver`), which
    then imports the fit on the other core while this process imports the command line, and stops
    it when the command is done."""
    import sys  # lazy: this module imports nothing at the top (above)

    from workers.runtime.forkserver import start_early, stop  # lazy: the standard library only, for the main process

    start_early(sys.argv[1:])
    from workers.cli import run as cli_run  # lazy: the command line's modules are for the main process only

    try:
        cli_run()
    finally:  # the command is done (its clusters closed): the workers' server goes now, not after this process
        stop()


if __name__ == "__main__":  # ``python -m workers.entry ...``: the console script in a given interpreter
    run()
