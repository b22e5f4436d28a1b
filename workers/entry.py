"""The ``tessera`` console script's module.

multiprocessing starts every local worker by running the main script again (as ``__mp_main__``),
so whatever the script imports, each worker imports too. The script imports this module, which
imports nothing: the command line is loaded only when the script runs as the main program.
"""

from __future__ import annotations


def run() -> None:
    """Run the ``tessera`` command line (:func:`workers.cli.main`) and exit with its code; a command
    that will start a local cluster first starts the server its workers are forked from
    (:mod:`workers.runtime.forkserver`), which then imports the fit on the other core while this
    process imports the command line, and stops it when the command is done.

    Once the command has returned, the process ends without tearing down its interpreter
    (:func:`_exit_after_atexit`)."""
    import sys  # lazy: this module imports nothing at the top (above)

    from workers.runtime.forkserver import start_early, stop  # lazy: the standard library only, for the main process

    finished = _exit_after_atexit()
    start_early(sys.argv[1:])
    from workers.cli import main  # lazy: the command line's modules are for the main process only

    try:
        code = main()
    finally:  # the command is done (its clusters closed): the workers' server goes now, not after this process
        stop()
    finished(code)
    sys.exit(code)


def _exit_after_atexit():
    """Register the last exit handler; return ``finished(code)``, which arms it.

    At exit, Python runs the exit handlers (logging's flush, multiprocessing's children, the
    libraries' own), then frees every module and object one by one: with dask, zarr and the fit
    loaded that teardown is a large share of a short command's time, and it frees nothing the
    operating system would not. Armed, the handler (registered first, so run after every other)
    flushes stdout and stderr and ends the process with the command's code. A command that raises
    instead of returning (``--debug``) leaves it unarmed: the interpreter exits as usual."""
    import atexit  # lazy: the standard library only, loaded when run() runs (module docstring)
    import os  # lazy: as atexit
    import sys  # lazy: as atexit

    armed: list[int] = []

    def exit_now() -> None:
        if not armed:
            return
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):  # a closed pipe or stream: nothing more can reach it
                pass
        os._exit(armed[0])

    atexit.register(exit_now)
    return armed.append


if __name__ == "__main__":  # ``python -m workers.entry ...``: the console script in a given interpreter
    run()
