"""A capture set written as a session goes: every file complete at every moment, and resumable.

After each photograph the set folder holds the images so far, a ``lights.lp`` listing exactly
them, ``capture.json`` and ``acquisition.json`` (the session's own record: which light gave which
file, what the checks found, what was flagged). Every file is written to a temporary sibling and
renamed, so an interruption at any point leaves a valid capture set of the images taken, and the
same command run again continues from ``acquisition.json``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline.errors import ParameterError
from pipeline.io.atomic import write_bytes_atomic, write_text_atomic
from pipeline.io.capture import CAPTURE_JSON, CaptureMeta
from pipeline.io.lp import write_lp

STATE = "acquisition.json"
LP = "lights.lp"
FORMAT = 1


class SessionSet:
    """The capture set of one session (dome or free hand) and its ``acquisition.json``.

    Parameters
    ----------
    out : Path
        The set folder. Created if missing; if it exists it must hold an ``acquisition.json`` of
        the same ``kind`` and ``key`` (a dome name, ``free-hand``): the session resumes. A new
        folder is made by the first :meth:`add_image` (a session refused before its first
        photograph leaves nothing behind).
    """

    def __init__(self, out: str | Path, *, kind: str, key: str):
        self.out = Path(out)
        self.kind, self.key = kind, key
        state_file = self.out / STATE
        if self.out.exists():
            if not state_file.is_file():
                raise ParameterError(f"--out {self.out}: exists and is not an acquisition session (no {STATE}): "
                                     "choose a new folder")
            try:
                self.state = json.loads(state_file.read_text(encoding="utf-8"))
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise ParameterError(f"{state_file}: unreadable ({exc}): move the folder aside and start again") from None
            if self.state.get("kind") != kind or self.state.get("key") != key:
                raise ParameterError(f"--out {self.out}: holds a {self.state.get('kind')} session of "
                                     f"{self.state.get('key')!r}, not {kind} {key!r}: choose another folder")
            self.resumed = True
        else:
            self.state = {"tessera_acquisition": FORMAT, "kind": kind, "key": key, "shots": [], "complete": False}
            self.resumed = False

    @property
    def shots(self) -> list[dict]:
        return self.state["shots"]

    def kept(self) -> list[dict]:
        """Shots whose image is in the set (in order)."""
        return [s for s in self.shots if s.get("file")]

    def save(self) -> None:
        """Write ``acquisition.json`` (once the folder exists)."""
        if not self.out.is_dir():
            return
        write_text_atomic(self.out / STATE, json.dumps(self.state, indent=1))

    def add_image(self, name: str, data: bytes | None = None, *, source: Path | None = None) -> Path:
        """Put an image file into the set (bytes as delivered, or a copy of ``source``)."""
        self.out.mkdir(parents=True, exist_ok=True)
        path = self.out / name
        if data is None:
            data = Path(source).read_bytes()
        write_bytes_atomic(path, data)
        return path

    def write(self, meta: dict) -> None:
        """Rewrite ``lights.lp`` from the kept shots (their ``direction``), ``capture.json`` and the state."""
        self.out.mkdir(parents=True, exist_ok=True)
        kept = self.kept()
        if kept:
            write_lp(self.out / LP, [s["file"] for s in kept], np.array([s["direction"] for s in kept]))
        else:
            (self.out / LP).unlink(missing_ok=True)
        text = CaptureMeta.model_validate(meta).model_dump_json(indent=2, exclude_defaults=True)
        write_text_atomic(self.out / CAPTURE_JSON, text)
        self.save()
