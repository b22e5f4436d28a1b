"""The field's light file (``.lp``), as RTIBuilder, relight and OpenLIME read it.

Format: the first line holds the number of images; each following line is
``filename lu lv lw``, the unit vector from the surface towards the light with x right, y up and
z towards the camera. File names may carry directories (often absolute paths from the machine that
made the file); :func:`resolve_image` looks for the image beside the ``.lp`` when the path does not
exist as written.

Checks, each reported with the file and line (:class:`pipeline.errors.Problem`):

- the count line is a positive integer and agrees with the number of rows;
- each row has a name and three numbers, all finite;
- ``lw < -0.05`` is a light below the horizon (refused); ``-0.05 <= lw < 0`` is rounding, clamped
  to 0 with a warning;
- a vector whose length differs from 1 by more than ``1e-3`` is normalised with a warning (real
  sets have them); a zero vector is refused.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path, PureWindowsPath

import numpy as np

from pipeline.errors import CaptureError, Problem

HORIZON_TOLERANCE = 0.05
"""Lights with ``-HORIZON_TOLERANCE <= lw < 0`` are clamped to the horizon; lower ones are refused."""

MAX_LINE = 4096
"""The longest line of a ``.lp`` read (a row is a file name, often a path, and three numbers)."""

LENGTH_TOLERANCE = 1e-3
"""Vectors whose length is off by more than this are normalised (with a warning)."""


@dataclass
class LightFile:
    """A parsed ``.lp``: names as written, unit light vectors, and what was found on the way."""

    path: Path
    names: list[str]
    lights: np.ndarray  # (light, 3) float64
    lines: list[int]  # line number of each row, for messages
    problems: list[Problem] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def raise_problems(self) -> None:
        if self.problems:
            raise CaptureError(self.problems)


def _rows(path: Path, max_line: int):
    """``(line number, text)`` of the non-blank, non-comment lines, read one at a time (universal
    newlines), each at most ``max_line`` characters."""
    try:
        fh = open(path, encoding="utf-8", errors="replace", newline=None)
    except OSError as exc:
        raise CaptureError(Problem(path, f"cannot read the light file ({exc.strerror}); check the path"))
    with fh:
        for n, raw in enumerate(iter(lambda: fh.readline(max_line + 1), ""), 1):
            if len(raw) > max_line and not raw.endswith("\n"):
                raise CaptureError(Problem(path, f"line longer than {max_line} characters: a row is "
                                                 "'filename lu lv lw'", n))
            text = raw.strip()
            if text and not text.startswith("#"):
                yield n, text


def read_lp(path: str | Path, *, max_rows: int | None = None, max_line: int = MAX_LINE) -> LightFile:
    """Read and check a ``.lp`` light file, one line at a time.

    Parameters
    ----------
    path : str or Path
        The light file.
    max_rows : int, optional
        At most this many rows are read (the images there are): past them one problem says so and
        the rest of the file is not read.
    max_line : int
        The longest line accepted (a longer one is a problem and ends the reading).

    Returns
    -------
    LightFile
        ``lights`` is ``(N, 3)`` float64 of unit vectors (clamped and normalised where allowed).
        Problems are collected in ``problems`` rather than raised, so a caller can report them
        together with those of the images; call :meth:`LightFile.raise_problems` to raise.
    """
    path = Path(path)
    problems: list[Problem] = []
    warnings: list[str] = []
    rows_iter = _rows(path, max_line)
    first = next(rows_iter, None)
    if first is None:
        raise CaptureError(Problem(path, "the light file is empty; it needs a count line and one row per image", 1))
    numbered = [first]
    for row in rows_iter:
        if max_rows is not None and len(numbered) > max_rows:
            problems.append(Problem(path, f"more than {max_rows} light rows but the capture set holds {max_rows} "
                                          "images: give one row per image", row[0]))
            break
        numbered.append(row)
    rows_iter.close()
    truncated = bool(problems)

    count_line, count_text = numbered[0]
    count: int | None
    try:
        count = int(count_text.split()[0])
        if count <= 0 or len(count_text.split()) != 1:
            raise ValueError
    except ValueError:
        problems.append(
            Problem(path, f"the first line must be the number of images, found {count_text!r}", count_line)
        )
        count = None

    names: list[str] = []
    vectors: list[tuple[float, float, float]] = []
    lines: list[int] = []
    for lineno, line in numbered[1:]:
        parts = line.split()
        if len(parts) < 4:
            problems.append(Problem(path, f"expected 'filename lu lv lw', found {line!r}", lineno))
            continue
        name = " ".join(parts[:-3])
        try:
            lu, lv, lw = (float(p) for p in parts[-3:])
        except ValueError:
            problems.append(Problem(path, f"light of {name!r} is not three numbers: {' '.join(parts[-3:])!r}", lineno))
            continue
        vector, problem, warning = checked_light(name, (lu, lv, lw), fix="fix or remove the row")
        if warning:
            warnings.append(f"{path}:{lineno}: {warning}")
        if problem:
            problems.append(Problem(path, problem, lineno))
            continue
        vectors.append(vector)
        names.append(name)
        lines.append(lineno)

    rows = len(numbered) - 1
    if count is not None and count != rows and not truncated:
        problems.append(Problem(path, f"the count line says {count} images but {rows} rows follow", count_line))

    lights = np.asarray(vectors, dtype=np.float64).reshape(-1, 3)
    return LightFile(path=path, names=names, lights=lights, lines=lines, problems=problems, warnings=warnings)


def checked_light(name: str, vector, *, fix: str = "check the calibration"
                  ) -> tuple[tuple[float, float, float] | None, str | None, str | None]:
    """One light vector checked as every light of tessera is, from a ``.lp`` row or a calibration.

    Returns ``(unit vector or None, problem or None, warning or None)``: a non-finite, zero or
    below-the-horizon vector is a problem; ``-HORIZON_TOLERANCE <= lw < 0`` is clamped to 0 and a
    length off by more than ``LENGTH_TOLERANCE`` normalised, each with a warning.
    """
    lu, lv, lw = (float(c) for c in vector)
    if not all(math.isfinite(c) for c in (lu, lv, lw)):
        return None, f"light of {name!r} is not finite ({lu} {lv} {lw}); {fix}", None
    if lw < -HORIZON_TOLERANCE:
        return None, (f"light of {name!r} is below the horizon (lw = {lw:g} < -{HORIZON_TOLERANCE}); "
                      "check the sign convention (z towards the camera)"), None
    notes = []
    if lw < 0:
        notes.append(f"lw = {lw:g} of {name!r} clamped to 0 (rounding below the horizon)")
        lw = 0.0
    norm = math.sqrt(lu * lu + lv * lv + lw * lw)
    if norm == 0.0:
        return None, f"light of {name!r} is the zero vector", "; ".join(notes) or None
    if abs(norm - 1.0) > LENGTH_TOLERANCE:
        notes.append(f"light of {name!r} has length {norm:.4f}; normalised")
    return (lu / norm, lv / norm, lw / norm), None, "; ".join(notes) or None


def checked_lights(names: list[str], lights: np.ndarray, *, source: str | Path) -> tuple[np.ndarray, list[str]]:
    """Light directions a stage computed (not read from a file), checked as :func:`read_lp` checks
    its rows: ``(lights (N, 3) float64 unit vectors, warnings)``.

    Raises
    ------
    CaptureError
        Listing every light that is not finite, zero or below the horizon, each naming ``source``
        (what computed them) and the image.
    """
    lights = np.asarray(lights, dtype=np.float64)
    if lights.shape != (len(names), 3):
        raise CaptureError(Problem(Path(source), f"{len(names)} images but lights of shape {lights.shape}"))
    vectors, problems, warnings = [], [], []
    for name, vector in zip(names, lights):
        unit, problem, warning = checked_light(name, vector)
        if warning:
            warnings.append(f"{source}: {warning}")
        if problem:
            problems.append(Problem(Path(source), problem))
        vectors.append(unit)
    if problems:
        raise CaptureError(problems)
    return np.asarray(vectors, dtype=np.float64).reshape(-1, 3), warnings


def write_lp(path: str | Path, names: list[str], lights: np.ndarray) -> Path:
    """Write a ``.lp`` file: the count, then ``name lu lv lw`` per image (15 significant digits)."""
    path = Path(path)
    lights = np.asarray(lights, dtype=np.float64)
    if lights.ndim != 2 or lights.shape[1] != 3 or lights.shape[0] != len(names):
        raise ValueError(f"lights must be ({len(names)}, 3), got {lights.shape}")
    rows = [f"{len(names)}"] + [f"{n} {l[0]:.15g} {l[1]:.15g} {l[2]:.15g}" for n, l in zip(names, lights)]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(rows) + "\n", encoding="utf-8")
    tmp.replace(path)
    return path


def resolve_image(lp_dir: Path, name: str) -> Path:
    """Where the image named in a ``.lp`` is: as written (relative to the ``.lp``), else its base name.

    Light files made on another machine often carry absolute (even Windows) paths; the images are
    then expected beside the ``.lp``. A path as written is used only inside the ``.lp``'s folder
    (a capture set is one folder; a ``..`` or absolute path elsewhere is looked for beside the ``.lp``).
    """
    candidate = Path(name)
    if not candidate.is_absolute():
        candidate = lp_dir / candidate
    inside = Path(os.path.abspath(candidate)).is_relative_to(os.path.abspath(lp_dir))
    if inside and candidate.exists():
        return candidate
    base = PureWindowsPath(name).name if "\\" in name else Path(name).name
    beside = lp_dir / base
    return beside if beside.exists() or not inside else candidate
