"""The ``tessera`` command line.

Each subcommand lives in its own module ``workers/cli/<name>.py`` exposing ``register(app)``.
Every command module is imported when the command line starts, so each imports the libraries only
its command needs (dask, zarr, the fit) inside the command.
Errors: a :class:`pipeline.errors.TesseraError` prints its message (one line per problem) on stderr
and exits with its ``exit_code``; any other exception prints one line and exits 1. ``--debug``
shows the traceback instead.
"""

from __future__ import annotations

import importlib
import logging
import os
import sys
import warnings

import typer
from pydantic import ValidationError

from pipeline.errors import OutputExists, ParameterError, TesseraError
from workers.cli.options import explain

COMMANDS = (
    "simulate",
    "check",
    "lights",
    "calibrate",
    "fit",
    "relight",
    "quality",
    "ingest",
    "export",
    "view",
    "stitch",
    "run",
    "job",
    "serve",
    "bench",
    "demo",
    "acquire",
)

app = typer.Typer(
    name="tessera",
    help="Enhanced RTI (eRTI) of mosaics and glossy surfaces: simulate, calibrate, fit, stitch, export, serve.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

_state = {"debug": False}


@app.callback()
def _main(
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks and debug logging."),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Log progress details."),
) -> None:
    _state["debug"] = debug
    level = logging.DEBUG if debug else (logging.INFO if verbose else logging.WARNING)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")


for _name in COMMANDS:
    importlib.import_module(f"{__name__}.{_name}").register(app)


def _error(message: str) -> None:
    for line in str(message).splitlines() or [""]:
        sys.stderr.write(f"tessera: error: {line}\n")


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """A library warning as one line on stderr (the file and source line only with --debug)."""
    sys.stderr.write(f"tessera: warning: {message}\n")


def _click_errors() -> tuple[type, ...]:
    """Usage-error classes: click's, and those of the click that typer >= 0.20 vendors (typer._click)."""
    import click  # lazy: click, loaded when _click_errors() runs, not at every command's start

    errors: tuple[type, ...] = (click.exceptions.ClickException,)
    try:
        from typer._click.exceptions import ClickException as TyperClickException  # lazy: typer >= 0.20 only
    except ImportError:  # typer that uses the click package itself
        return errors
    return errors + (TyperClickException,)


def _plain_out(args: list[str]) -> list[str]:
    """``--out x/..`` or ``--out .`` as the absolute folder they name: writers put their temporary
    sibling in ``out.parent``, which for such a path is inside ``out`` (and deleted with it)."""
    fixed = list(args)
    for i, a in enumerate(fixed):
        if a in ("--out", "-o") and i + 1 < len(fixed) and os.path.basename(fixed[i + 1].rstrip("/")) in ("", ".", ".."):
            fixed[i + 1] = os.path.abspath(fixed[i + 1])
        elif a.startswith("--out=") and os.path.basename(a[6:].rstrip("/")) in ("", ".", ".."):
            fixed[i] = "--out=" + os.path.abspath(a[6:])
    return fixed


def refuse_destructive_overwrite(args: list[str]) -> None:
    """``--overwrite`` must not replace the current folder, an input, or a folder holding one.

    Every command replaces an existing ``--out`` with ``--overwrite``; ``--out .``, ``--out x/..`` or
    ``--out`` = the input would delete the user's data (the inputs are any other path arguments).
    """
    if "--overwrite" not in args or "--help" in args:
        return
    outs, others, i = [], [], 0
    while i < len(args):
        if args[i] in ("--out", "-o") and i + 1 < len(args):
            outs.append(args[i + 1])
            i += 2
            continue
        if args[i].startswith("--out="):
            outs.append(args[i].removeprefix("--out="))
        elif not args[i].startswith("-"):
            others.append(args[i])
        i += 1
    held = [(os.path.realpath(os.getcwd()), "the current folder")]
    held += [(os.path.realpath(a), f"the input {a}") for a in others if os.path.exists(a)]
    for out in outs:
        target = os.path.realpath(out)
        if not os.path.exists(target):
            continue
        for path, what in held:
            if path == target or path.startswith(target.rstrip(os.sep) + os.sep):
                raise ParameterError(f"--out {out}: is or holds {what}, which --overwrite would delete; "
                                     "choose another --out")


def run() -> None:
    """The ``tessera`` console script: :func:`main`, and its exit code."""
    sys.exit(main())


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    args = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in args
    if debug:  # `--debug` is a global option; accept it after the subcommand too
        args = ["--debug", *(a for a in args if a != "--debug")]
    else:
        warnings.showwarning = _show_warning
    try:
        # typer (standalone_mode=False) returns the code of a typer.Exit, and 130 for Ctrl-C
        refuse_destructive_overwrite(args)
        code = app(args=_plain_out(args), prog_name="tessera", standalone_mode=False)
    except TesseraError as exc:
        if debug:
            raise
        _error(exc.explain("--out", "--overwrite") if isinstance(exc, OutputExists) else str(exc))
        return exc.exit_code
    except ValidationError as exc:  # an option model refused a value: name the flags typed
        if debug:
            raise ParameterError(explain(exc)) from exc
        _error(explain(exc))
        return ParameterError.exit_code
    except (typer.Exit, SystemExit) as exc:
        code = getattr(exc, "exit_code", None)
        if code is None:
            code = exc.code if isinstance(exc.code, int) else 0
        return int(code or 0)
    except typer.Abort:
        _error("aborted")
        return 130
    except KeyboardInterrupt:
        _error("interrupted")
        return 130
    except Exception as exc:  # click usage errors and the unexpected
        if isinstance(exc, _click_errors()):
            exc.show()
            return exc.exit_code
        if debug:
            raise
        _error(f"{type(exc).__name__}: {exc} (run with --debug for the traceback)")
        return 1
    if isinstance(code, int) and not isinstance(code, bool) and code != 0:
        if code == 130:
            _error("interrupted")
        return code
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
