"""Watching a folder that a camera's own tethering software writes into.

A file is taken once it is complete: its size and modification time have not changed for
``settle_s`` seconds and it decodes as an image (a JPEG or TIFF still being written does not).
Hidden files and the usual partial-download names are ignored until renamed.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import DeviceError, ParameterError
from pipeline.io.images import IMAGE_SUFFIXES, ImageReadError, probe_image
from workers.acquire.ptp import Shot

log = logging.getLogger(__name__)

PARTIAL_SUFFIXES = (".tmp", ".part", ".partial", ".crdownload", ".download", "~")


@dataclass
class _Seen:
    size: int
    mtime_ns: int
    since: float
    failed: int = 0


class FolderWatcher:
    """New complete image files of ``folder``, each reported once, oldest first.

    Parameters
    ----------
    folder : Path
    settle_s : float
        How long a file must stay unchanged before it is tried.
    ignore_existing : bool
        Files present when the watcher starts are not reported.
    give_up_s : float
        A file that stays unchanged this long and still does not decode is skipped with a warning.
    """

    def __init__(self, folder: str | Path, *, settle_s: float = 0.3, ignore_existing: bool = True,
                 give_up_s: float = 10.0):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise ParameterError(f"{self.folder}: no such folder to watch; give the folder the camera software writes to")
        self.settle_s, self.give_up_s = settle_s, give_up_s
        self._seen: dict[Path, _Seen] = {}
        self._done: set[Path] = set(self._candidates()) if ignore_existing else set()

    def _candidates(self) -> list[Path]:
        out = []
        for p in self.folder.iterdir():
            name = p.name
            if name.startswith(".") or name.lower().endswith(PARTIAL_SUFFIXES):
                continue
            if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file():
                out.append(p)
        return out

    def poll(self) -> list[Path]:
        """The files that became complete since the last call."""
        now = time.monotonic()
        ready = []
        for p in self._candidates():
            if p in self._done:
                continue
            try:
                st = p.stat()
            except FileNotFoundError:  # renamed away meanwhile
                continue
            seen = self._seen.get(p)
            if seen is None or (seen.size, seen.mtime_ns) != (st.st_size, st.st_mtime_ns):
                self._seen[p] = _Seen(st.st_size, st.st_mtime_ns, now)
                continue
            if now - seen.since < self.settle_s or st.st_size == 0:
                continue
            try:
                probe_image(p, decode=True)
            except (ImageReadError, OSError) as exc:
                if now - seen.since > self.give_up_s:
                    log.warning("%s: skipped: unchanged for %.0f s and still not a whole image (%s)", p,
                                self.give_up_s, exc)
                    self._done.add(p)
                continue
            ready.append((st.st_mtime_ns, p))
        ready.sort()
        for _, p in ready:
            self._done.add(p)
            self._seen.pop(p, None)
        return [p for _, p in ready]

    def wait(self, timeout_s: float, poll_s: float = 0.1) -> Path:
        """The next complete file; :class:`DeviceError` ``"timeout"`` when none within ``timeout_s``."""
        end = time.monotonic() + timeout_s
        pending: list[Path] = getattr(self, "_pending", [])
        while not pending:
            pending = self.poll()
            if pending:
                break
            if time.monotonic() > end:
                raise DeviceError(f"camera folder {self.folder}: no new image within {timeout_s:g} s (timeout): "
                                  "is the tethering software saving there?", "timeout")
            time.sleep(poll_s)
        self._pending = pending[1:]
        return pending[0]


class FolderCamera:
    """A tethered camera seen through its software's folder: :meth:`capture` waits for the next file.

    The shutter is released by the dome controller's camera trigger or by the tethering software;
    tessera only waits for the file.
    """

    def __init__(self, folder: str | Path, *, timeout_s: float = 60.0, settle_s: float = 0.3):
        self.folder = Path(folder)
        self.timeout_s, self.settle_s = timeout_s, settle_s
        self.watcher: FolderWatcher | None = None

    def open(self) -> None:
        self.watcher = FolderWatcher(self.folder, settle_s=self.settle_s)

    def capture(self) -> Shot:
        path = self.watcher.wait(self.timeout_s)
        return Shot(data=path.read_bytes(), filename=path.name)

    def close(self) -> None:
        self.watcher = None

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()
