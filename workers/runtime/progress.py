"""Progress reporting: a fraction the service can read, and a bar on a terminal.

A progress callback is ``callable(fraction: float in [0, 1], step: str)`` (docs/ARCHITECTURE.md).
:class:`Phases` maps the progress of one phase of a job (ingest, luminance pass, fit, classes)
onto the job's overall fraction, so a caller sees one monotone number.
"""

from __future__ import annotations

import contextlib
import logging
import sys
import threading
from collections.abc import Callable, Iterator

logger = logging.getLogger(__name__)

ProgressCallback = Callable[[float, str], None]

__all__ = ["ProgressCallback", "FractionRecorder", "Phases", "terminal_progress", "null_progress"]


def null_progress(fraction: float, step: str) -> None:
    """A progress callback that does nothing."""


class FractionRecorder:
    """A progress callback that keeps the latest fraction and step (thread-safe).

    The service passes one to a job and reads :attr:`fraction` / :attr:`step` from another thread.
    """

    def __init__(self, on_update: ProgressCallback | None = None):
        self._lock = threading.Lock()
        self.fraction = 0.0
        self.step = ""
        self.history: list[tuple[float, str]] = []
        self._on_update = on_update

    def __call__(self, fraction: float, step: str) -> None:
        with self._lock:
            self.fraction = float(fraction)
            self.step = str(step)
            self.history.append((self.fraction, self.step))
        if self._on_update is not None:
            self._on_update(fraction, step)


class Phases:
    """Split one job's progress into weighted phases.

    Parameters
    ----------
    callback : callable or None
        The job's progress callback (``None``: report nothing).
    weights : dict of str to float
        Relative cost of each phase, in the order they run.

    Examples
    --------
    >>> seen = []
    >>> ph = Phases(lambda f, s: seen.append(round(f, 2)), {"scale": 1, "fit": 3})
    >>> ph.report("scale", 1.0); ph.report("fit", 0.5)
    >>> seen
    [0.25, 0.62]
    """

    def __init__(self, callback: ProgressCallback | None, weights: dict[str, float]):
        self._callback = callback
        total = float(sum(weights.values())) or 1.0
        self._start: dict[str, float] = {}
        self._width: dict[str, float] = {}
        acc = 0.0
        for name, w in weights.items():
            self._start[name] = acc / total
            self._width[name] = w / total
            acc += w
        self._last = 0.0

    def report(self, phase: str, fraction: float, detail: str = "") -> None:
        """Report that ``phase`` is ``fraction`` (0..1) done."""
        if self._callback is None:
            return
        f = self._start[phase] + self._width[phase] * min(max(float(fraction), 0.0), 1.0)
        f = max(f, self._last)  # monotone even if a phase is re-entered
        self._last = f
        self._callback(min(f, 1.0), f"{phase}: {detail}" if detail else phase)


@contextlib.contextmanager
def terminal_progress(description: str = "tessera", *, enabled: bool | None = None) -> Iterator[ProgressCallback]:
    """A rich progress bar on stderr when it is a terminal; otherwise log lines at INFO.

    Yields a progress callback.
    """
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        last = [-1]

        def log_only(fraction: float, step: str) -> None:
            pct = int(fraction * 100)
            if pct // 10 != last[0] // 10:
                logger.info("%s: %3d%% %s", description, pct, step)
                last[0] = pct

        yield log_only
        return

    from rich.console import Console  # lazy: rich.console, loaded when terminal_progress() runs
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn  # lazy: rich.progress, loaded when terminal_progress() runs

    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>5.1f}%"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[step]}"),
    )
    with Progress(*columns, console=Console(stderr=True), transient=False) as bar:
        task = bar.add_task(description, total=1.0, step="")

        def update(fraction: float, step: str) -> None:
            bar.update(task, completed=fraction, step=step)

        yield update
        bar.update(task, completed=1.0)
