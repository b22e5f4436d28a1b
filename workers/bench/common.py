"""Helpers every benchmark shares: timing medians, peak memory, and writing a BENCHMARKS.md section."""

from __future__ import annotations

import platform
import re
import statistics
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
BENCHMARKS_MD = REPO / "BENCHMARKS.md"


def median_time(fn: Callable[[], object], repeats: int = 3) -> tuple[float, object]:
    """Median wall time of ``repeats`` calls of ``fn`` and the last call's result."""
    times, out = [], None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def machine_line() -> str:
    import os

    return f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"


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
