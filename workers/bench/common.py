"""Helpers every benchmark shares: medians, a command's wall time, peak memory and CPU, the machine's
limits, and writing a BENCHMARKS.md section."""

from __future__ import annotations

import os
import platform
import re
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
from workers.runtime.children import end_with_parent

REPO = Path(__file__).resolve().parents[2]
BENCHMARKS_MD = REPO / "BENCHMARKS.md"


def median(values: Iterable[float | None]) -> float | None:
    """The median of the values that are not None; None when there are none (a table shows "-")."""
    kept = [v for v in values if v is not None]
    return float(statistics.median(kept)) if kept else None


def median_time(fn: Callable[[], object], repeats: int = 3) -> tuple[float, object]:
    """Median wall time of ``repeats`` calls of ``fn`` and the last call's result."""
    times, out = [], None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def held_out_lights() -> np.ndarray:
    """The 8 held-out light directions the accuracy benchmarks relight at: azimuths 22.5 + 45 k
    degrees, elevations 55 and 35 degrees in turn."""
    i = np.arange(8)
    az, el = np.radians(i * 45.0 + 22.5), np.radians(np.where(i % 2, 35.0, 55.0))
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)


def machine_line() -> str:
    return f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


class PeakRSS:
    """Sample the resident set of a process and its children; keep the peak (bytes) and the CPU
    seconds (user + system) each process of the tree was last seen to have used."""

    def __init__(self, pid: int, interval: float = 0.05):
        import psutil  # lazy: psutil, loaded when __init__() runs

        self._proc = psutil.Process(pid)
        self.peak = 0
        self._cpu: dict[int, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(interval,), daemon=True)

    @property
    def cpu(self) -> float:
        """CPU seconds of the tree (a process that ended between samples counts as last seen)."""
        return float(sum(self._cpu.values()))

    def _run(self, interval: float) -> None:
        import psutil  # lazy: psutil, loaded when _run() runs

        while not self._stop.is_set():
            try:
                procs = [self._proc] + self._proc.children(recursive=True)
                total = 0
                for p in procs:
                    try:
                        total += p.memory_info().rss
                        t = p.cpu_times()
                        self._cpu[p.pid] = t.user + t.system
                    except psutil.Error:
                        pass
                self.peak = max(self.peak, total)
            except psutil.Error:
                return
            self._stop.wait(interval)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


#: the ``tessera`` command as a user runs it (the console script's own module, in this interpreter)
TESSERA = [sys.executable, "-m", "workers.entry"]


def run_measured(cmd: list[str], *, env: dict | None = None) -> dict:
    """Run a command; return wall time (s), peak RSS (bytes) and CPU seconds of its process tree,
    and its stdout."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, **(env or {})}, preexec_fn=end_with_parent)
    with PeakRSS(proc.pid) as peak:
        out, err = proc.communicate()
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {err.strip()[-2000:]}")
    return {"wall": wall, "peak": peak.peak, "cpu": peak.cpu, "stdout": out}


def memory_bandwidth(nbytes: int = 1 << 29, repeats: int = 5) -> float:
    """Copy bandwidth of a large array, GB/s (read + write counted), median of ``repeats``."""
    a = np.ones(nbytes // 8)
    b = np.empty_like(a)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        np.copyto(b, a)
        times.append(time.perf_counter() - t0)
    return 2 * nbytes / statistics.median(times) / 1e9


def drop_cache(files: list[Path]) -> None:
    for f in files:
        fd = os.open(f, os.O_RDONLY)
        try:
            os.fsync(fd)
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def disk_read_rate(files: list[Path]) -> float:
    """MB/s reading the files with their pages dropped from the page cache first."""
    drop_cache(files)
    total = 0
    t0 = time.perf_counter()
    for f in files:
        with open(f, "rb", buffering=0) as fh:
            while True:
                chunk = fh.read(1 << 24)
                if not chunk:
                    break
                total += len(chunk)
    return total / (time.perf_counter() - t0) / 1e6


def write_section(name: str, markdown: str, path: Path = BENCHMARKS_MD) -> Path:
    """Replace the ``## name ...`` section of BENCHMARKS.md (up to the next ``## `` heading).

    The section heading line is kept as it is; ``markdown`` is its new body. A missing section is
    appended.
    """
    text = path.read_text(encoding="utf-8") if path.exists() else "# tessera benchmarks\n"
    pattern = re.compile(rf"^(## {re.escape(name)}(?:[ \t][^\n]*)?\n)(.*?)(?=^## |\Z)", re.S | re.M)
    body = markdown.strip() + "\n\n"
    if pattern.search(text):
        text = pattern.sub(lambda m: m.group(1) + "\n" + body, text, count=1)
    else:
        text = text.rstrip() + f"\n\n## {name}\n\n" + body
    path.write_text(text, encoding="utf-8")
    return path


def markdown_table(header: list[str], rows: list[list[object]]) -> str:
    def cell(v):
        if isinstance(v, float):
            return f"{v:.3g}"
        return str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)
