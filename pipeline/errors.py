"""One exception hierarchy for the whole project.

Every message is written for the user: what was wrong, in which file, line or parameter, and what
to do about it. The command line prints ``str(error)`` (one line per problem) and exits non-zero;
the service turns these into HTTP errors in :mod:`api` only.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


class TesseraError(Exception):
    """Base class of every error tessera raises on purpose (bad input, impossible request)."""

    exit_code = 2


class ParameterError(TesseraError, ValueError):
    """An option or argument has a value that cannot be used."""


class OutputExists(ParameterError):
    """The output path exists (or replacing it would delete ``holds``: the current folder, an input).

    The message names the path and the keyword ``overwrite``; the command line says ``--out`` and
    ``--overwrite`` instead (:func:`workers.cli.main`).
    """

    def __init__(self, path, holds: str | None = None):
        self.path, self.holds = path, holds
        super().__init__(self.explain("output", "overwrite=True"))

    def explain(self, out: str, overwrite: str) -> str:
        """The message with the names a caller gives the output path and the overwrite switch."""
        if self.holds:
            return (f"{out} {self.path}: is or holds {self.holds}, which {overwrite} would delete; "
                    f"choose another {out}")
        return f"{out} {self.path}: exists; choose a new output path or pass {overwrite}"


@dataclass(frozen=True)
class Problem:
    """One problem found in an input: the file, optionally the line, and the message."""

    path: Path | str
    message: str
    line: int | None = None

    def __str__(self) -> str:
        where = f"{self.path}:{self.line}" if self.line is not None else f"{self.path}"
        return f"{where}: {self.message}"


class CaptureError(TesseraError):
    """A capture set failed validation. Holds every problem found, not just the first."""

    def __init__(self, problems: list[Problem] | Problem | str, path: Path | str | None = None):
        if isinstance(problems, str):
            problems = [Problem(path or "capture", problems)]
        elif isinstance(problems, Problem):
            problems = [problems]
        self.problems: list[Problem] = list(problems)
        super().__init__("\n".join(str(p) for p in self.problems))


class CalibrationError(TesseraError):
    """Light or colour calibration could not be done from the images (no sphere, no highlight...)."""


class FitError(TesseraError):
    """A fit cannot be done with the given input and options (for example too few lights)."""


class FormatError(TesseraError):
    """A file tessera reads (a result, an export, a scene, a campaign) is malformed."""


class StitchError(TesseraError):
    """Tiles of a campaign cannot be registered or stitched."""


class DeviceError(TesseraError):
    """A USB device (dome controller, camera) is missing, refused, gone or not answering.

    ``kind`` says which: ``"no-device"``, ``"permission"``, ``"unplugged"``, ``"timeout"`` or
    ``"protocol"``; an acquisition stopped by one is left resumable.
    """

    def __init__(self, message: str, kind: str = "protocol"):
        super().__init__(message)
        self.kind = kind
